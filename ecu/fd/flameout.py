"""Flameout annunciation (issue 25 item 4): the combustor is out, not a sensor.

A lit burner heats the gas: the turbine exit is hotter than the compressor exit by at least
~165 K anywhere the engine can burn (the CLM's table at its lean limit, fuel-air ratio 0.006:
T4 - T2 = 168-196 K over 16 000-31 000 rpm; 300-600 K on the operating line). Unlit, the turbine
exit is at or below the compressor exit (the CLM's unlit gas path at 27 000 rpm: T4 - T2 =
-29 K) and the rotor runs down on the compressor's drag. Two independent signs, so:

* **suspect**: the raw T4 - T2 below ``dt_lit`` (100 K, half-way between the leanest lit and
  the unlit value). While suspect, the caller holds the fault diagnosis' decisions: the
  collapse of T4 is no bias to name.
* **flameout**: suspect for ``confirm_ticks`` in a row *and* the speed down: the measured RPM
  fell by more than ``drop_rpm`` over them, or is below ``sub_idle_rpm`` (no lit engine of
  this class runs there). Latched: the plant models no relight (docs/plant.md "Flameout"),
  so neither does the ECU.
* A suspicion the speed does not confirm within ``2 confirm_ticks`` ends, and is not raised
  again until T4 - T2 has been above ``dt_lit`` once: a T4 (or T2) sensor reading low is the
  fault diagnosis' case (a bias fault of at most 30 % of nominal never gets there: 743 - 223 -
  167 = 353 K at the design point). Meanwhile a speed below ``sub_idle_rpm`` still confirms a
  flameout.

Judged on the raw readings (before plausibility or lag completion), and only while the fault
diagnosis trusts RPM, T2 and T4 (none failed or isolated): a T4 the FD has found reading low is
no flameout (a review drove a -30 % T4 bias, failed at 8.4 s, to a false FLAMEOUT on a decel:
a lit engine's T4 - T2 falls to ~270 K there, 45 K with the bias). A missing sample, or a
distrusted one, leaves the state as it was (a suspicion restarts). The latch is left only if
the engine shows it burns: T4 - T2 above 2 ``dt_lit`` for 5 ``confirm_ticks`` with the speed
not falling (a false annunciation; the plant never relights). Not seen: a flameout while the
FD distrusts one of the three (a stuck T4, a failed RPM) or behind a slow thermocouple (a
1 s lag delays it ~1.8 s, 3 s past the rundown). Pure: no I/O, no clock.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["FlameoutMonitor"]

#: sensor order of y (turbojet_shared.model.SENSORS): RPM, P2, T2, P4, T4
_RPM, _T2, _T4 = 0, 2, 4


class FlameoutMonitor:
    """The module docstring's rule on one engine."""

    #: the sensors it reads (indices of y): the ones the fault diagnosis must trust
    READS = np.array([_RPM, _T2, _T4])

    def __init__(self, *, dt_lit: float, confirm_ticks: int, drop_rpm: float,
                 sub_idle_rpm: float) -> None:
        if confirm_ticks < 1:
            raise ValueError("FlameoutMonitor: confirm_ticks must be >= 1")
        if not (dt_lit > 0.0 and drop_rpm > 0.0 and sub_idle_rpm >= 0.0):
            raise ValueError("FlameoutMonitor: dt_lit and drop_rpm must be > 0, "
                             "sub_idle_rpm >= 0")
        self.dt_lit, self.confirm = dt_lit, confirm_ticks
        self.drop_rpm, self.sub_idle_rpm = drop_rpm, sub_idle_rpm
        self._n = 0  # suspect ticks in a row
        self._rpm_before = math.nan  # the speed on the last tick before the suspicion
        self._rpm_last = math.nan
        self._refuted = False  # a suspicion the speed did not confirm, T4 - T2 still low
        self._lit_n = 0  # ticks a latched flameout's engine showed it burns
        #: T4 - T2 says the burner may be out (the caller holds its fault decisions)
        self.suspect = False
        #: the combustor is out (latched)
        self.flameout = False

    def check(self, y: NDArray[np.float64], trusted: bool = True) -> bool:
        """Judge this tick's raw reading ``y`` (5,); returns :attr:`flameout`. ``trusted``:
        the fault diagnosis has not failed or isolated RPM, T2 or T4 -- a reading it judges
        faulty is no evidence of a flameout (nor of a relight), so the check then waits."""
        rpm, t2, t4 = float(y[_RPM]), float(y[_T2]), float(y[_T4])
        if not (trusted and math.isfinite(t2) and math.isfinite(t4)):
            self._n, self.suspect, self._lit_n = 0, False, 0
            return self.flameout
        rpm_last = self._rpm_last
        if math.isfinite(rpm):
            self._rpm_last = rpm
        if self.flameout:  # latched -- unless the engine shows it burns after all (a false
            # annunciation): hot again for 5 confirm_ticks and the speed not falling
            hot = t4 - t2 > 2.0 * self.dt_lit and not (math.isfinite(rpm_last)
                                                        and rpm < rpm_last - self.drop_rpm)
            self._lit_n = self._lit_n + 1 if hot else 0
            if self._lit_n >= 5 * self.confirm:
                self.flameout, self._lit_n, self._n = False, 0, 0
            return self.flameout
        cold = t4 - t2 < self.dt_lit
        if self._refuted:
            self._refuted = cold
            if cold and math.isfinite(rpm) and rpm < self.sub_idle_rpm:
                self.flameout = True
            return self.flameout
        if cold:
            if self._n == 0:
                self._rpm_before = rpm_last
            self._n += 1
        else:
            self._n = 0
        self.suspect = self._n > 0
        if self._n >= self.confirm and math.isfinite(rpm):
            fell = math.isfinite(self._rpm_before) and rpm < self._rpm_before - self.drop_rpm
            if fell or rpm < self.sub_idle_rpm:
                self.flameout = True
                self.suspect = False
            elif self._n >= 2 * self.confirm:  # the speed does not confirm it: a sensor's
                self._n = 0  # case, for the fault diagnosis
                self.suspect = False
                self._refuted = True
        return self.flameout
