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

A slow attack stays under that rate: the same key's ``slow_threshold``-th failure (60) within
a ``slow_window_s`` window (60 s) raises one event too, unless the fast rule raised one in that
window already -- 9 forgeries a second are an event a minute, not silence.

What a process does with an event (``SECURITY_EVENT`` frames, its log, metrics.json
``security``) is its own: :mod:`ecu.process`, :mod:`plant_sim.process`,
:mod:`turbojet.logdecode`. The bounds (docs/can.md "Security events"): at most one event per
(message, reason) per window, so at most one event frame a second per message and reason a
process receives -- a flood on other IDs cannot use up the frames or the log lines of the one
under attack; the log lines are bounded per (event, message, reason) by
:class:`turbojet_shared.realtime.EventBudget`.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["EVENT_MESSAGES", "KIND_CODES", "SECURITY_REASONS", "SecurityEvent",
           "SecurityMonitor", "decode_event", "event_signals", "report_security_event"]

#: the rejection reasons that qualify (codec.Rejection.reason)
SECURITY_REASONS = ("mac", "freshness")
#: SECURITY_EVENT.Kind of each reason (0 is never sent)
KIND_CODES = {"mac": 1, "freshness": 2}
#: the event frames and the process that sends each
EVENT_MESSAGES = {"ECU_SECURITY_EVENT": "ecu", "PLANT_SECURITY_EVENT": "plant"}


@dataclass(frozen=True, slots=True)
class SecurityEvent:
    """One qualified security event."""

    message: str  # the message whose frames failed
    reason: str  # "mac" or "freshness"
    t: float  # the receive time of the failure that qualified it
    window_start: float  # the first failure of its window
    window_s: float  # the rule that qualified it: the fast window or the slow one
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

    def __init__(self, threshold: int = 10, window_s: float = 1.0, slow_threshold: int = 60,
                 slow_window_s: float = 60.0) -> None:
        for name, n in (("threshold", threshold), ("slow_threshold", slow_threshold)):
            if int(n) != n or n < 1:
                raise ValueError(f"security event {name} must be a whole number >= 1, got {n}")
        for name, w in (("window", window_s), ("slow window", slow_window_s)):
            if not w > 0:
                raise ValueError(f"security event {name} must be > 0 s, got {w}")
        self.threshold = int(threshold)
        self.window_s = float(window_s)
        self.slow_threshold = int(slow_threshold)
        self.slow_window_s = float(slow_window_s)
        # key -> [fast start, in fast window, slow start, in slow window, raised in slow window]
        self._window: dict[tuple[str, str], list] = {}
        self.failures: dict[tuple[str, str], int] = {}
        self.events = 0
        self.by: dict[str, int] = {}  # "reason:message" -> events

    def record(self, message: str, reason: str, t: float) -> SecurityEvent | None:
        """One rejected frame of ``message`` for ``reason`` received at ``t``; the event it
        qualifies, if any."""
        if reason not in KIND_CODES:
            return None
        key = (message, reason)
        self.failures[key] = self.failures.get(key, 0) + 1
        w = self._window.get(key)
        if w is None:
            w = self._window[key] = [float("-inf"), 0, float("-inf"), 0, False]
        if not t - w[0] < self.window_s:  # (a NaN time opens a window too)
            w[0], w[1] = t, 0
        if not t - w[2] < self.slow_window_s:
            w[2], w[3], w[4] = t, 0, False
        w[1] += 1
        w[3] += 1
        if w[1] == self.threshold:
            start, span = w[0], self.window_s
        elif w[3] == self.slow_threshold and not w[4]:
            start, span = w[2], self.slow_window_s
        else:
            return None
        w[4] = True
        self.events += 1
        name = f"{reason}:{message}"
        self.by[name] = self.by.get(name, 0) + 1
        return SecurityEvent(message, reason, t, start, span, self.failures[key], self.events)

    def summary(self) -> dict:
        """For a process's ``stopped`` event and metrics.json: events by reason and message,
        failures by reason and message, the qualification rule."""
        return {"events": self.events, "by": dict(sorted(self.by.items())),
                "failures": {f"{r}:{m}": n for (m, r), n in sorted(self.failures.items())},
                "threshold": self.threshold, "window_s": self.window_s,
                "slow_threshold": self.slow_threshold, "slow_window_s": self.slow_window_s}


def decode_event(signals) -> tuple[str | None, str]:
    """What a received ``*_SECURITY_EVENT`` says: the reason (None for a Kind this code does
    not know) and the failing message's name (its hex ID when the DBC has none)."""
    from turbojet_shared.wire.codec import load_database

    kind, cid = int(signals["Kind"]), int(signals["CanId"])
    reason = next((r for r, code in KIND_CODES.items() if code == kind), None)
    name = next((m.name for m in load_database().messages if m.frame_id == cid),
                f"0x{cid:03X}")
    return reason, name


def event_signals(ev: SecurityEvent) -> dict[str, int]:
    """The ``*_SECURITY_EVENT`` signals of ``ev`` (the DBC's; saturating counts)."""
    from turbojet_shared.wire.codec import load_database

    return {"Kind": KIND_CODES[ev.reason],
            "CanId": load_database().get_message_by_name(ev.message).frame_id,
            "Failures": min(ev.failures, 0xFFFF), "Events": min(ev.sequence, 0xFFFF)}


def report_security_event(ev: SecurityEvent, log, send) -> None:
    """What a process does with a qualified event: a ``security_event`` warning (its stream
    bounded per message and reason by the log's :class:`~turbojet_shared.realtime.EventBudget`)
    and a ``*_SECURITY_EVENT`` frame (``send(signals)``)."""
    log.warning("security_event", message=ev.message, reason=ev.reason,
                failures=ev.failures, events=ev.sequence, window_s=ev.window_s,
                window_start=round(ev.window_start, 6), t=round(ev.t, 6))
    send(event_signals(ev))
