"""Sensor failure: what a sensor cannot physically read is not a bias (analytical redundancy).

A bias (paper Eq. 39-40) is a sensor that reads a little off; a sensor that reads what the
engine cannot do -- outside its physical range, changing faster than the engine can, missing,
or "biased" by more than any bias the FD is built for -- has *failed*. Per sensor and tick:

* a sample is **implausible** when it is missing (NaN: dropped by the wire's checks), outside
  ``[lo, hi]``, or differs from the previous sample by more than ``rate`` x Ts plus
  ``noise_sigmas`` of its noise (a spike costs two samples, a genuine step one); an implausible sample is never given to the estimators: the
  model's prediction of that output stands in for it (the caller substitutes);
* ``fail_ticks`` implausible samples in a row, or an estimated bias beyond ``max_bias``
  (fraction of nominal), declare the sensor **failed**: latched -- it never returns silently
  (only a restart of the ECU clears it) -- reported in the status (mode SENSOR_FAILED) and as a
  ``sensor_failed`` event; from then on its value is the model's estimate for the estimators
  and the controller alike.

Pure: no I/O, no clock. One run (arrays (p,)) or a batch of N runs (``batch=N``: (N, p)),
the same elementwise rules.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from turbojet_shared.model import SENSORS

__all__ = ["SensorFailure"]

Array = NDArray[np.float64]


class SensorFailure:
    """Plausibility of each sample and the failed-sensor latch.

    Parameters
    ----------
    lo, hi, rate:
        Physical range and largest rate of change (per second) of each sensor, (p,).
    noise:
        One standard deviation of each sensor's noise, (p,) (absolute units).
    ts:
        Sampling period.
    fail_ticks:
        Consecutive implausible samples that declare a failure.
    max_bias:
        Largest |bias| (fraction of nominal) that is still a bias.
    noise_sigmas:
        Margin of the rate check, in noise standard deviations.
    """

    def __init__(self, lo: Array, hi: Array, rate: Array, noise: Array, ts: float, *,
                 fail_ticks: int, max_bias: float, noise_sigmas: float = 8.0,
                 batch: int | None = None) -> None:
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        self.step_max = np.asarray(rate, float) * ts + noise_sigmas * np.asarray(noise, float)
        self.fail_ticks = fail_ticks
        self.max_bias = max_bias
        self.batch = batch
        shape = (len(SENSORS),) if batch is None else (batch, len(SENSORS))
        self.failed = np.zeros(shape, dtype=bool)
        self.implausible = np.zeros(shape, dtype=bool)  # this tick's sample was not used
        #: why each failed sensor failed: by sensor index (one run) or (run, sensor)
        self.reason: dict = {}
        self._run = np.zeros(shape, dtype=int)
        self._last = np.full(shape, np.nan)  # previous sample
        self._bad = np.zeros(shape, dtype=bool)
        self._jump = np.zeros(shape)
        self._new = np.zeros(shape, dtype=bool)
        #: the mask the last :meth:`check` returned (failed or implausible)
        self.unused = np.zeros(shape, dtype=bool)

    def check(self, y: Array) -> Array:
        """Judge this tick's samples; returns the mask of samples not to be used (failed or
        implausible). Events of newly failed sensors: :meth:`newly_failed`."""
        bad = self._bad
        np.logical_not(np.isfinite(y), out=bad)
        with np.errstate(invalid="ignore"):
            bad |= (y < self.lo) | (y > self.hi)
            np.subtract(y, self._last, out=self._jump)
            np.abs(self._jump, out=self._jump)
            bad |= self._jump > self.step_max  # NaN last (first tick): no rate check
        self._run += 1  # consecutive implausible samples: +1, or back to 0
        self._run *= bad
        self._last[:] = y
        self.implausible[:] = bad
        self._new = (self._run >= self.fail_ticks) & ~self.failed
        if np.count_nonzero(self._new):
            for i in self._where(self._new):
                self.reason[i] = "implausible samples"
            self.failed |= self._new
        np.logical_or(self.failed, bad, out=self.unused)
        return self.unused

    def restart_rate(self) -> None:
        """Forget the previous sample: the next one gets no rate check (after a gap in the
        samples the engine has moved on; failures stand)."""
        self._last[:] = np.nan

    def _where(self, mask: Array) -> list:
        """Sensor indices (one run) or (run, sensor) pairs of a mask."""
        if self.batch is None:
            return [int(i) for i in np.flatnonzero(mask)]
        return [(int(r), int(i)) for r, i in zip(*np.nonzero(mask))]

    def check_bias(self, bias: Array) -> None:
        """An estimated bias beyond ``max_bias`` is a failure, not a bias."""
        new = (np.abs(bias) > self.max_bias) & ~self.failed
        if not np.count_nonzero(new):
            return
        for i in self._where(new):
            self.reason[i] = f"bias estimate {bias[i]:+.3f} beyond {self.max_bias:g}"
        self._new = self._new | new
        self.failed |= new

    def newly_failed(self) -> list:
        """Sensors that failed at this tick (after :meth:`check` and :meth:`check_bias`):
        indices (one run) or (run, sensor) pairs (a batch)."""
        return self._where(self._new) if np.count_nonzero(self._new) else []
