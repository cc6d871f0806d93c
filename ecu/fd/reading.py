"""A sensor's reading judged by itself: frozen, or noisier than the sensor is.

Our addition (no equation of the paper). The paper's detectors (Eq. 27, 48-52, 63) see a
sensor fault as a *bias*: a reading off the model's prediction. Two faults of real sensors
are no bias and show in the reading itself, whatever the model says:

* **stuck** (frozen): a noisy sensor never repeats its reading. With measurement noise of
  standard deviation sigma (``noise``), the difference of two consecutive samples is
  N(0, 2 sigma^2) plus the engine's motion; it stays within ``stuck_tol`` x sigma for
  ``stuck_ticks`` ticks in a row with probability about (0.56 stuck_tol)^stuck_ticks (5e-12
  at 0.01 and 5 ticks) -- and always when the reading is frozen. The wire's resolution (0.01 rpm,
  0.001 hPa, 0.001 degC; docs/can.md) is far below 0.01 sigma for every sensor, so a frozen
  sensor repeats its frame value exactly. A stuck sample is not used (the caller substitutes the
  model's prediction, as for an implausible one); the sensor is *stuck* until its reading moves
  again (``clear_ticks`` moving samples in a row).
* **noisy**: the second difference d2 = y[k] - 2 y[k-1] + y[k-2] of white noise is
  N(0, 6 sigma^2), and removes the engine's speed and ramp. Per tick z = d2^2 / (6 sigma_b^2),
  sigma_b^2 the sensor's *own* noise as the engine shows it (process noise and fuel chatter
  pass into every reading: on the CLM T4 reads 5-9x the design variance, P2-P4 ~2.4x, RPM
  ~1.5x). It is learned as an exponential mean of z -- fast for ``learn_s``, slowly after,
  never while the sensor is noisy, and after learning only within [0.5, 2] x what was learned
  (a long noise fault that slips below the clear level is not learned as the sensor's own). A
  sensor learned noisier than ``max_baseline`` x the design (no healthy one is: the most
  measured is T4's 9) is judged against ``max_baseline`` and never learns beyond it: a sensor
  noisy from power-up is named when the learning ends if its std is above ~3 sqrt(max_baseline)
  x the design (15x at 25).

  The engine's transients are no evidence: a tick where two or more sensors exceed ``clip``
  sigmas at once, or three exceed 3 sigmas (the gas path and the rotor move together;
  independent noises coincide so with probability ~1e-11 and ~2e-7), and the ``hold_ticks``
  after it (a lagging channel -- a thermocouple, a pressure line -- rings on after the rotor and
  the gas path have settled) -- unless such ticks fill more than ``transient_share`` of the last
  ``transient_window`` (a transient is a burst of at most ~10; two noisy sensors at once, or a
  noisy speed the fuel chatters with, fill them all): then they are evidence again.

  Detection is Page's CUSUM of the log-likelihood ratio of variance rho (``noise_ratio``)
  against 1 for a Gaussian: S = max(0, S + (1 - 1/rho) z / 2 - ln(rho) / 2), each z clipped at
  ``clip``^2 (one tick adds at most ~(1 - 1/rho) clip^2 / 2); noisy when S exceeds ``noise_h``.
  The d2 are MA(2)-correlated, so the run length under no fault is shorter than the i.i.d.
  theory's (measured: benchmarks/reading_check.py, docs/fd.md). Clear when the window mean of
  the clipped z over ``window`` ticks stays below ``noise_clear`` for ``clear_ticks``;
  ``scale``, while noisy, the same window mean unclipped (>= 1): the variance ratio the caller
  inflates the channel's R by.

Both are judged on the sensor's raw reading (before any lag completion or substitution).
Neither latches: the sensor is named while its reading shows the fault. Pure: no I/O, no clock.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["ReadingMonitor"]

Array = NDArray[np.float64]


class ReadingMonitor:
    """Stuck and noise checks on each sensor's own reading, shape (p,) (module docstring)."""

    def __init__(self, noise: Array, *, stuck_tol: float, stuck_ticks: int, window: int,
                 clip: float, noise_ratio: float, noise_h: float, noise_clear: float,
                 clear_ticks: int, ts: float, learn_s: float, tau_learn_s: float,
                 tau_s: float, hold_ticks: int, max_baseline: float,
                 transient_share: float = 0.35, transient_window: int = 50) -> None:
        noise = np.asarray(noise, dtype=float)
        if noise.ndim != 1 or not np.all(noise > 0.0):
            raise ValueError("ReadingMonitor: noise must be a (p,) vector of positive stds")
        if min(stuck_ticks, window, clear_ticks) < 1:
            raise ValueError("ReadingMonitor: stuck_ticks, window and clear_ticks must be >= 1")
        if not 1.0 < noise_clear < noise_ratio:
            raise ValueError("ReadingMonitor: need 1 < noise_clear < noise_ratio")
        p = noise.size
        self.p = p
        self.tol = stuck_tol * noise
        self.stuck_ticks, self.clear = stuck_ticks, clear_ticks
        self.ratio_clear, self.h = noise_clear, noise_h
        self._llr_a = 0.5 * (1.0 - 1.0 / noise_ratio)  # CUSUM increment a z - b
        self._llr_b = 0.5 * np.log(noise_ratio)
        self._inv6 = 1.0 / (6.0 * noise * noise)
        self._clip2 = clip * clip
        self.window = window
        # the sensor's own noise as the engine shows it: variance ratio to the design's
        self.baseline = np.ones(p)
        self._learn_ticks = round(learn_s / ts)
        self._a_learn = ts / tau_learn_s
        self._a = ts / tau_s
        self._k = 0
        self.hold = hold_ticks
        self.max_baseline = max_baseline
        self._b_lo = np.zeros(p)  # the baseline's band after learning: [0.5, 2] x learned
        self._b_hi = np.full(p, np.inf)
        if self._learn_ticks == 0:  # nothing to learn: the design's noise, the same band
            self._b_lo[:], self._b_hi[:] = 0.5, 2.0
        # the engine's transients are bursts; common-mode ticks in more than transient_share of
        # the last transient_window are not one (several noisy sensors, a noisy speed the fuel
        # chatters with): then the ticks are evidence again
        self._cm_ring = np.zeros(transient_window, dtype=bool)
        self._cm_i = 0
        self._cm_n = 0
        self._cm_max = transient_share * transient_window
        self._quiet = 0  # ticks left without evidence after the engine's transient
        self._ring = np.zeros((window, p))  # clipped z: the clear
        self._ring_u = np.zeros((window, p))  # unclipped: the variance ratio
        self._sum = np.zeros(p)
        self._sum_u = np.zeros(p)
        self._i = 0
        self._y1 = np.full(p, np.nan)  # y[k-1], y[k-2]
        self._y2 = np.full(p, np.nan)
        self._same = np.zeros(p, dtype=int)  # samples in a row within tol of the last
        self._moving = np.zeros(p, dtype=int)
        self._lo = np.zeros(p, dtype=int)
        self._z = np.zeros(p)
        self._zu = np.zeros(p)
        self._w = np.zeros(p)
        self._d = np.zeros(p)
        #: per sensor: the reading is frozen / noisier than the sensor's own noise
        self.stuck = np.zeros(p, dtype=bool)
        self.noisy = np.zeros(p, dtype=bool)
        #: the CUSUM statistic S (noisy above ``noise_h``)
        self.cusum = np.zeros(p)
        #: window mean of the clipped z (about 1 for the sensor's own noise)
        self.stat = np.zeros(p)
        #: the variance ratio to inflate R by: the unclipped window mean while noisy, else 1
        self.scale = np.ones(p)
        self.faulty = np.zeros(p, dtype=bool)  # stuck or noisy

    def restart(self) -> None:
        """Forget the last two samples, as after a missing one: no difference across a gap in
        the samples (the stuck and noise evidence so far stands)."""
        self._y1[:] = np.nan
        self._y2[:] = np.nan

    def check(self, y: Array) -> Array:
        """Judge this tick's raw reading ``y`` (p,); returns the stuck mask (samples not to
        use). A non-finite sample (dropped, implausible by the other checks) counts as neither
        frozen nor moving and is no evidence about the noise; the differences restart after it."""
        y = np.asarray(y, dtype=float)
        ok = np.isfinite(y) & np.isfinite(self._y1)
        # -- stuck: consecutive samples within tol
        d = self._d
        with np.errstate(invalid="ignore"):
            np.subtract(y, self._y1, out=d)
            np.abs(d, out=d)
            same = ok & (d <= self.tol)
            moved = ok & ~same
        self._same += same  # a repeat counts on, a move restarts it, a gap leaves both
        self._same[moved] = 0
        self._moving += moved
        self._moving[same] = 0
        self.stuck |= self._same >= self.stuck_ticks
        self.stuck &= ~(self._moving >= self.clear)
        # -- noise: z = d2^2 / (6 sigma_b^2), no evidence where a sample is missing or frozen
        evidence = ok & np.isfinite(self._y2) & ~same
        z = self._z
        with np.errstate(invalid="ignore"):
            np.add(y, self._y2, out=z)
            z -= 2.0 * self._y1
            z *= z
            z *= self._inv6
        z /= self.baseline
        z[~evidence] = 1.0
        common = bool(np.count_nonzero(z > self._clip2) >= 2  # the engine moved, not one
                      or np.count_nonzero(z > 9.0) >= 3)     # sensor's noise
        self._cm_n += int(common) - int(self._cm_ring[self._cm_i])
        self._cm_ring[self._cm_i] = common
        self._cm_i = (self._cm_i + 1) % self._cm_ring.size
        if common and self._cm_n <= self._cm_max:
            self._quiet = self.hold  # ... and its slower channels ring a little longer
        elif self._cm_n > self._cm_max:
            self._quiet = 0
        if self._quiet > 0:
            self._quiet -= 1
            z[:] = 1.0
            evidence[:] = False
        self._zu[:] = z
        np.minimum(z, self._clip2, out=z)
        learning = self._k < self._learn_ticks
        self._k += 1
        # the baseline follows the quiet sensors (z = 1 in its units is no change)
        w = self._w
        np.subtract(z, 1.0, out=w)
        w *= (self._a_learn if learning else self._a) * (evidence & ~self.noisy)
        w += 1.0
        self.baseline *= w
        if self._k == self._learn_ticks:  # learned: a sensor noisier than any healthy one is
            np.minimum(self.baseline, self.max_baseline, out=self.baseline)  # judged against
            np.multiply(self.baseline, 0.5, out=self._b_lo)  # the most a healthy one has, and
            np.multiply(self.baseline, 2.0, out=self._b_hi)  # the baseline stays near what
            np.minimum(self._b_hi, self.max_baseline, out=self._b_hi)
        np.clip(self.baseline, self._b_lo, self._b_hi, out=self.baseline)  # was learned
        # the window of the clear and the scale
        self._sum += z - self._ring[self._i]
        self._ring[self._i] = z
        self._sum_u += self._zu - self._ring_u[self._i]
        self._ring_u[self._i] = self._zu
        self._i = (self._i + 1) % self.window
        np.divide(self._sum, self.window, out=self.stat)
        self._y2[:] = self._y1
        self._y1[:] = y  # a missing sample breaks the differences (no jump across a gap)
        if not learning:
            # Page's CUSUM on the evidence ticks
            np.multiply(z, self._llr_a, out=w)
            w -= self._llr_b
            w *= evidence
            self.cusum += w
            np.maximum(self.cusum, 0.0, out=self.cusum)
            self.noisy |= self.cusum > self.h
            self._lo += 1  # quiet ticks in a row while noisy
            self._lo *= self.noisy & (self.stat < self.ratio_clear)
            cleared = self._lo >= self.clear
            self.noisy &= ~cleared
            self.cusum[cleared] = 0.0
            np.minimum(self.cusum, 2.0 * self.h, out=self.cusum)  # no unbounded memory
        np.divide(self._sum_u, self.window, out=self.scale)
        np.maximum(self.scale, 1.0, out=self.scale)
        self.scale[~self.noisy] = 1.0
        np.logical_or(self.stuck, self.noisy, out=self.faulty)
        return self.stuck
