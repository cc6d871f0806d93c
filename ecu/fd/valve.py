"""Metering-valve monitoring: does the valve deliver the fuel the ECU commands?

Our addition (no equation of the paper): every estimator predicts with the fuel the valve
applied (``PLANT_APPLIED.FuelApplied``, the metering valve's position as a FADEC reads its
LVDT), so a valve that sticks or slews slower than its rating leaves no residual for the
actuator filter, the GLR or PAM to see -- the engine does what the applied fuel says. What
shows is the servo error: the applied fuel is none of the commands that could be in force.

Per tick, with ``u_applied`` over [k-1, k) and the last ``window`` commands (a late command
is an older one, :data:`plant_sim` ``Applied.LATE``: any of them may be what the valve
applied): mismatch when ``|u_applied - c| > tol_abs + tol_rel * |c|`` for every command c of
the window. ``confirm`` mismatched ticks in a row: the valve has failed (an event); ``clear``
matching ticks in a row: it follows again. A valve that holds still while the command holds
still shows nothing -- there is nothing to see -- and neither does a rate limit the commands
stay inside. Pure: no I/O, no clock.
"""

from __future__ import annotations

import math
from collections import deque

__all__ = ["ValveMonitor"]


class ValveMonitor:
    """The metering valve's servo error, debounced (module docstring)."""

    def __init__(self, *, tol_abs: float, tol_rel: float, window: int, confirm: int,
                 clear: int) -> None:
        if window < 1 or confirm < 1 or clear < 1:
            raise ValueError("ValveMonitor: window, confirm and clear must be >= 1")
        self.tol_abs, self.tol_rel = tol_abs, tol_rel
        self.confirm, self.clear = confirm, clear
        self._cmds: deque[float] = deque(maxlen=window)
        self.failed = False
        self.error = 0.0  # applied - the nearest command of the window, g/s
        self._bad = 0
        self._good = 0

    def command(self, u: float) -> None:
        """The command sent this tick (it may be applied over the next interval or later)."""
        self._cmds.append(float(u))

    def check(self, u_applied: float | None) -> tuple[bool, bool]:
        """Judge the fuel applied over the last interval; returns (failed now, failed before).
        ``None`` (not reported) or no command yet: nothing is judged."""
        was = self.failed
        if u_applied is None or not self._cmds or not math.isfinite(u_applied):
            return self.failed, was
        err = min((u_applied - c for c in self._cmds), key=abs)
        self.error = err
        nearest = u_applied - err
        if abs(err) > self.tol_abs + self.tol_rel * abs(nearest):
            self._bad, self._good = self._bad + 1, 0
            if self._bad >= self.confirm:
                self.failed = True
        else:
            self._bad, self._good = 0, self._good + 1
            if self._good >= self.clear:
                self.failed = False
        return self.failed, was
