"""Process plumbing of the 100 Hz processes (openpilot style): realtime setup, rate keeping,
JSON logging, stop signals.

* :func:`config_realtime_process` -- garbage collector frozen and disabled; optionally
  ``SCHED_FIFO`` at a priority and a CPU affinity. Where the OS does not permit it (no
  CAP_SYS_NICE, a container), the failure is logged and the process runs on.
* :class:`Ratekeeper` -- absolute next-frame deadlines (``deadline[n] = t0 + n * period``, no
  drift), ``keep_time()`` sleeps to the deadline and returns how late the frame started.
* :func:`configure_logging` -- structlog JSON lines on stderr.
* :class:`StopFlag` -- SIGINT/SIGTERM set a flag the loops poll (so every tick's batch of frames
  is finished before a process stops).
"""

from __future__ import annotations

import gc
import logging
import os
import signal
import sys
import time
from collections.abc import Callable

import structlog

__all__ = [
    "DT",
    "TICK_MODULUS",
    "QuietWatch",
    "RateLimited",
    "Ratekeeper",
    "StopFlag",
    "TickUnwrapper",
    "config_realtime_process",
    "configure_logging",
]

#: Control period of the ECU and the plant (s): 100 Hz.
DT = 0.01

_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING,
           "error": logging.ERROR}


class EventBudget:
    """A structlog processor that bounds every log stream: per event kind -- the event's name
    with its ``message``, ``reason`` and ``target`` fields where it has them (so a flood on one
    ID cannot spend another's budget) -- at most ``per_window`` lines a ``window_s`` window of
    the monotonic clock; the rest are dropped and counted, and the kind's next line carries
    ``suppressed`` (how many were dropped since its last line). Measured before it: a 20 s
    forgery flood on a realtime rig wrote 99 kB of fail-safe / stale / mode-change flapping
    (~18 MB an hour); now at most ``per_window`` lines a minute per kind. ``stopped``,
    ``started`` and ``drill`` (an accepted drill is an audit record; the plant accepts at
    most 5 a second) are never dropped."""

    ALWAYS = frozenset({"started", "stopped", "drill"})

    def __init__(self, per_window: int = 30, window_s: float = 60.0,
                 clock=time.monotonic) -> None:
        self.per_window, self.window_s, self.clock = per_window, window_s, clock
        self._state: dict[tuple, list] = {}  # kind -> [window start, lines in it, dropped]
        self.dropped = 0

    def __call__(self, _logger, _method: str, event_dict: dict) -> dict:
        name = event_dict.get("event")
        if name in self.ALWAYS:
            return event_dict
        kind = (name, event_dict.get("message"), event_dict.get("reason"),
                event_dict.get("target"))
        now = self.clock()
        st = self._state.get(kind)
        if st is None:
            if len(self._state) >= 4096:  # (kinds are bounded by the code and the DBC)
                self._state.clear()
            st = self._state[kind] = [now, 0, 0]
        if now - st[0] >= self.window_s:
            st[0], st[1] = now, 0
        if st[1] >= self.per_window:
            st[2] += 1
            self.dropped += 1
            raise structlog.DropEvent
        st[1] += 1
        if st[2]:
            event_dict["suppressed"] = st[2]
            st[2] = 0
        return event_dict


def configure_logging(level: str = "info", process: str | None = None) -> structlog.BoundLogger:
    """structlog: one JSON object per line on stderr (``event``, ``level``, ``timestamp``,
    ``process`` and the event's keys), every stream bounded (:class:`EventBudget`). Returns a
    logger bound to ``process``."""
    lvl = _LEVELS.get(level.lower())
    if lvl is None:
        raise ValueError(f"log level must be one of {', '.join(_LEVELS)}, got {level!r}")
    structlog.configure(
        processors=[
            EventBudget(),
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info,
            structlog.processors.JSONRenderer(),
        ],
        wrapper_class=structlog.make_filtering_bound_logger(lvl),
        logger_factory=structlog.PrintLoggerFactory(sys.stderr),
        cache_logger_on_first_use=False,
    )
    log = structlog.get_logger()
    return log.bind(process=process) if process else log


def config_realtime_process(
    cores: list[int] | None,
    priority: int | None,
    log: structlog.BoundLogger | None = None,
) -> dict[str, object]:
    """Prepare this process for a periodic loop; returns what was applied.

    The garbage collector is frozen (everything allocated so far is never scanned) and
    disabled: the loops allocate no reference cycles, and a collection pause in the middle of a
    tick is what this avoids. ``priority`` (1..99) asks for ``SCHED_FIFO`` (and ``mlockall``
    where the memlock limit is unlimited); ``cores`` pins the process. Each is skipped with a
    logged warning when the OS refuses (no privilege).
    """
    log = log or structlog.get_logger()
    gc.collect()
    gc.freeze()
    gc.disable()
    applied: dict[str, object] = {"gc": "frozen+disabled", "sched_fifo": None, "cpus": None,
                                  "mlockall": False}
    if priority is not None:
        applied["mlockall"] = _mlockall(log)
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
            applied["sched_fifo"] = int(priority)
        except (OSError, AttributeError, ValueError) as exc:
            log.warning("realtime_priority_not_applied", priority=priority, error=str(exc))
    if cores:
        try:
            os.sched_setaffinity(0, set(cores))
            applied["cpus"] = sorted(cores)
        except (OSError, AttributeError, ValueError) as exc:
            log.warning("cpu_affinity_not_applied", cpus=cores, error=str(exc))
    log.info("realtime_config", **applied)
    return applied


def _mlockall(log: structlog.BoundLogger) -> bool:
    """Lock current and future pages (no page faults in the loop), only where the memlock
    limit is unlimited (systemd LimitMEMLOCK=infinity): with a finite limit MCL_FUTURE would
    make later allocations fail."""
    try:
        import ctypes
        import resource

        if resource.getrlimit(resource.RLIMIT_MEMLOCK)[0] != resource.RLIM_INFINITY:
            log.info("mlockall_skipped", reason="RLIMIT_MEMLOCK is not unlimited")
            return False
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(1 | 2) != 0:  # MCL_CURRENT | MCL_FUTURE
            log.warning("mlockall_failed", errno=ctypes.get_errno())
            return False
        return True
    except (OSError, AttributeError, ImportError, ValueError) as exc:
        log.warning("mlockall_failed", error=str(exc))
        return False


class Ratekeeper:
    """Keeps a loop on absolute deadlines ``t0 + n * period``.

    ``keep_time()`` sleeps until the current frame's deadline (if it is still ahead), advances
    to the next one and returns the lateness of the frame start (s, >= 0). A frame that starts
    more than one period after its deadline is an **overrun**: it is counted and the deadlines
    skip forward by whole periods (the grid's phase is kept, no burst of catch-up frames).

    ``remaining`` is the time left until the current deadline (negative when late), for a loop
    that waits on the bus instead of sleeping: ``while rk.remaining > 0: bus.recv(rk.remaining)``.
    Clock and sleep are injectable for tests.
    """

    def __init__(
        self,
        period: float = DT,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not period > 0:
            raise ValueError(f"period must be > 0, got {period}")
        self.period = float(period)
        self._clock = clock
        self._sleep = sleep
        self.t0 = clock()
        self._next = self.t0 + self.period
        self.frame = 0
        self.overruns = 0
        self.lateness = 0.0

    @property
    def deadline(self) -> float:
        """Absolute (clock) time of the current frame's deadline."""
        return self._next

    @property
    def remaining(self) -> float:
        """Seconds until the current deadline (negative when past it)."""
        return self._next - self._clock()

    def rephase(self, t_next: float) -> None:
        """Move the deadline grid so that the next deadline is at ``t_next`` (or the first of
        ``t_next + n * period`` still ahead of the clock); the period is kept."""
        now = self._clock()
        if t_next <= now:
            t_next += ((now - t_next) // self.period + 1) * self.period
        self._next = t_next
        self.t0 = t_next - (self.frame + 1) * self.period

    def keep_time(self) -> float:
        """Sleep to the deadline; return the frame start's lateness (s)."""
        left = self._next - self._clock()
        if left > 0:
            self._sleep(left)
        now = self._clock()
        lateness = max(0.0, now - self._next)
        if lateness > self.period:
            self.overruns += 1
            self._next += (lateness // self.period) * self.period
        self._next += self.period
        self.frame += 1
        self.lateness = lateness
        return lateness


class StopFlag:
    """Set by SIGINT/SIGTERM (installed by :meth:`install`); loops poll ``flag.set``."""

    def __init__(self) -> None:
        self.set = False
        self.signal: int | None = None

    def __call__(self, signum: int, _frame: object) -> None:
        self.set = True
        self.signal = signum

    def install(self) -> StopFlag:
        signal.signal(signal.SIGTERM, self)
        signal.signal(signal.SIGINT, self)
        return self


TICK_MODULUS = 65536


class RateLimited:
    """Whether to log an occurrence of a kind: the first ``first`` of each, then every
    ``every``-th -- a flood of rejections leaves a bounded log (the counts are kept)."""

    def __init__(self, first: int = 20, every: int = 1000) -> None:
        self.first, self.every = first, every
        self.counts: dict[str, int] = {}

    def __call__(self, key: str) -> bool:
        n = self.counts.get(key, 0) + 1
        self.counts[key] = n
        return n <= self.first or n % self.every == 0


class TickUnwrapper:
    """Unwrap the wire's 16-bit ``Tick`` into the sample index k.

    The first tick seen is taken as is (a run starts at 0); after that each tick is placed at
    the signed distance (-32768..32767) from the last unwrapped one, so late frames of an
    earlier tick and the 65535 -> 0 wrap both come out right.
    """

    __slots__ = ("last",)

    def __init__(self) -> None:
        self.last: int | None = None

    def __call__(self, tick: int) -> int:
        tick = int(tick) % TICK_MODULUS
        if self.last is None:
            k = tick
        else:
            d = (tick - self.last) % TICK_MODULUS
            if d >= TICK_MODULUS // 2:
                d -= TICK_MODULUS
            k = self.last + d
        if self.last is None or k > self.last:
            self.last = k
        return k


class QuietWatch:
    """Notices a bus that went quiet: no frame at all (accepted or not) for ``quiet_s`` after
    the first one (before it the receiver is waiting, not deaf). Pure: the caller passes its
    monotonic clock. :meth:`heard` on every frame, :meth:`check` at every deadline; each
    returns an event to log once per episode -- ``("bus_quiet", {"since_s": ...})`` when the
    silence passes ``quiet_s``, ``("bus_active", {"quiet_s": ...})`` when frames come again.
    ``episodes`` and ``quiet_total_s`` sum them (the ``stopped`` summaries)."""

    __slots__ = ("_last", "_quiet_since", "episodes", "quiet_s", "quiet_total_s")

    def __init__(self, quiet_s: float) -> None:
        if not quiet_s > 0.0:
            raise ValueError(f"quiet_s must be > 0, got {quiet_s}")
        self.quiet_s = float(quiet_s)
        self._last: float | None = None
        self._quiet_since: float | None = None
        self.episodes = 0
        self.quiet_total_s = 0.0

    @property
    def quiet(self) -> bool:
        return self._quiet_since is not None

    def heard(self, now: float) -> tuple[str, dict] | None:
        self._last = now
        if self._quiet_since is None:
            return None
        gap = now - self._quiet_since
        self._quiet_since = None
        self.quiet_total_s += gap
        return "bus_active", {"quiet_s": round(gap, 3), "episodes": self.episodes}

    def check(self, now: float) -> tuple[str, dict] | None:
        if self._last is None or self._quiet_since is not None:
            return None
        if now - self._last <= self.quiet_s:
            return None
        self._quiet_since = self._last
        self.episodes += 1
        return "bus_quiet", {"since_s": round(now - self._last, 3), "episodes": self.episodes}

    def summary(self, now: float) -> dict:
        """``{episodes, quiet_s}``: the silences so far (one still going counted to ``now``)."""
        going = 0.0 if self._quiet_since is None else now - self._quiet_since
        return {"episodes": self.episodes, "quiet_s": round(self.quiet_total_s + going, 3)}
