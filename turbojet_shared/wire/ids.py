"""Qualified security events, in the manner of AUTOSAR IdsM (issue 23 item 3; pure: no clock,
no I/O).

Every receiver counts its rejected frames by reason; a count is not a response. A
:class:`SecurityMonitor` *qualifies* them: per message and per security-relevant reason
(:data:`SECURITY_REASONS`: a MAC that fails -- a forgery, a frame sealed with another key --
or a freshness value refused -- a replay, a recording, a sender off the clock) it opens a
window of ``window_s`` at the first failure; the ``threshold``-th failure inside that window
raises **one** :class:`SecurityEvent`, the rest of the window is counted only, and the next
failure after the window opens a new one. A 3 000 frames/s forgery flood on one ID thus
raises exactly one event per second however long it lasts; a lone corrupted frame none.
CRC and counter errors are the E2E layer's (a noisy bus), not qualified here.

What a process does with an event (``SECURITY_EVENT`` frames, its log, metrics.json
``security``) is its own: :mod:`ecu.process`, :mod:`plant_sim.process`,
:mod:`turbojet.logdecode`. The bounds (docs/can.md "Security events"): one event per (message,
reason) per window; a process sends at most :data:`FRAMES_PER_WINDOW` event frames per window
and logs events at its rate limit.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["FRAMES_PER_WINDOW", "KIND_CODES", "SECURITY_REASONS", "SecurityEvent",
           "SecurityMonitor", "event_signals", "report_security_event"]

#: the rejection reasons that qualify (codec.Rejection.reason)
SECURITY_REASONS = ("mac", "freshness")
#: SECURITY_EVENT.Kind of each reason (0 is never sent)
KIND_CODES = {"mac": 1, "freshness": 2}
#: SECURITY_EVENT frames one process sends per window at most (events beyond: counted, and the
#: next frame's ``Events`` sequence shows how many were not sent)
FRAMES_PER_WINDOW = 4


@dataclass(frozen=True, slots=True)
class SecurityEvent:
    """One qualified security event."""

    message: str  # the message whose frames failed
    reason: str  # "mac" or "freshness"
    t: float  # the receive time of the failure that qualified it
    window_start: float  # the first failure of its window
    failures: int  # failures of this message and reason since the monitor started
    sequence: int  # events this monitor has raised, this one included (1, 2, ...)


class SecurityMonitor:
    """Qualifies rejections into :class:`SecurityEvent` (module docstring).

    Parameters
    ----------
    threshold : int
        Failures of one message and reason within one window that raise an event (>= 1).
    window_s : float
        The window, seconds of the caller's clock (the receive times it passes).
    """

    def __init__(self, threshold: int = 10, window_s: float = 1.0) -> None:
        if int(threshold) != threshold or threshold < 1:
            raise ValueError(f"security event threshold must be a whole number >= 1, got "
                             f"{threshold}")
        if not window_s > 0:
            raise ValueError(f"security event window must be > 0 s, got {window_s}")
        self.threshold = int(threshold)
        self.window_s = float(window_s)
        self._window: dict[tuple[str, str], tuple[float, int]] = {}  # -> (start, in window)
        self.failures: dict[tuple[str, str], int] = {}
        self.events = 0
        self.by: dict[str, int] = {}  # "reason:message" -> events
        self._frame_window = (float("-inf"), 0)  # (start, frames sent in it)

    def record(self, message: str, reason: str, t: float) -> SecurityEvent | None:
        """One rejected frame of ``message`` for ``reason`` received at ``t``; the event it
        qualifies, if any."""
        if reason not in KIND_CODES:
            return None
        key = (message, reason)
        self.failures[key] = self.failures.get(key, 0) + 1
        start, n = self._window.get(key, (float("-inf"), 0))
        if not t - start < self.window_s:  # (a NaN time opens a window too)
            start, n = t, 0
        n += 1
        self._window[key] = (start, n)
        if n != self.threshold:
            return None
        self.events += 1
        name = f"{reason}:{message}"
        self.by[name] = self.by.get(name, 0) + 1
        return SecurityEvent(message, reason, t, start, self.failures[key], self.events)

    def may_send(self, t: float) -> bool:
        """Whether a process may send one more SECURITY_EVENT frame at ``t`` (at most
        :data:`FRAMES_PER_WINDOW` a window); counts it when it may."""
        start, n = self._frame_window
        if not t - start < self.window_s:
            start, n = t, 0
        if n >= FRAMES_PER_WINDOW:
            return False
        self._frame_window = (start, n + 1)
        return True

    def summary(self) -> dict:
        """For a process's ``stopped`` event and metrics.json: events by reason and message,
        failures by reason and message, the qualification rule."""
        return {"events": self.events, "by": dict(sorted(self.by.items())),
                "failures": {f"{r}:{m}": n for (m, r), n in sorted(self.failures.items())},
                "threshold": self.threshold, "window_s": self.window_s}


def event_signals(ev: SecurityEvent) -> dict[str, int]:
    """The ``*_SECURITY_EVENT`` signals of ``ev`` (the DBC's; saturating counts)."""
    from turbojet_shared.wire.codec import load_database

    return {"Kind": KIND_CODES[ev.reason],
            "CanId": load_database().get_message_by_name(ev.message).frame_id,
            "Failures": min(ev.failures, 0xFFFF), "Events": min(ev.sequence, 0xFFFF)}


def report_security_event(ev: SecurityEvent, monitor: SecurityMonitor, log, limited,
                          send) -> None:
    """What a process does with a qualified event: a ``security_event`` warning at the log's
    rate limit (``limited``: :class:`turbojet_shared.realtime.RateLimited`) and, within
    :data:`FRAMES_PER_WINDOW`, a ``*_SECURITY_EVENT`` frame (``send(signals)``)."""
    if limited("security_event"):
        log.warning("security_event", message=ev.message, reason=ev.reason,
                    failures=ev.failures, events=ev.sequence,
                    window_s=monitor.window_s, threshold=monitor.threshold,
                    window_start=round(ev.window_start, 6), t=round(ev.t, 6))
    if monitor.may_send(ev.t):
        send(event_signals(ev))
