"""The engine's learned health baseline of the fuel path: mismatch is not a fault.

The actuator filter's beta_hat (paper Eq. 20-26) estimates the loss of fuel effectiveness
against the *design* model. An engine whose fuel path differs from the design by a few percent
from the start, or drifts slowly (wear, fuel properties, metering calibration), shows the same
signature as a loss -- but it is the engine's health, not a fault. As in NASA's hybrid Kalman
filter (Kobayashi & Simon: the health baseline is updated so that slow degradation is not
reported), the slow part is separated from the abrupt part:

* **learning** (the first ``learn_s`` seconds after start): beta_b follows beta_hat with the
  short time constant ``tau_learn_s``; the supervisor takes no decision meanwhile (status
  ``learning``);
* **tracking**: beta_b follows beta_hat with the long time constant ``tau_s`` -- a drift of
  10 % per minute lags by 10 %/60 s x tau_s (0.8 % for tau_s = 5 s), below what the detector
  calls a fault -- and is **frozen** while an actuator fault is detected or a transient is
  under way, so a fault is never learned away;
* the decisions test beta_hat - beta_b (the window statistic of Eq. 27 on the difference), and
  the loss reported is relative to the baseline: beta_rel = 1 - (1 - beta_hat) / (1 - beta_b).

Pure: no I/O, no clock (the caller passes the tick's time).
"""

from __future__ import annotations

__all__ = ["HealthBaseline"]


class HealthBaseline:
    """Learned fuel-path effectiveness loss beta_b (negative: the engine gets more than designed).

    Parameters
    ----------
    ts:
        Sampling period, s.
    learn_s, tau_learn_s, tau_s:
        Learning time after start, its time constant, and the tracking time constant.
    limit:
        |beta_b| is bounded by this (a baseline beyond it is a fault, not health).
    """

    def __init__(self, ts: float, *, learn_s: float, tau_learn_s: float, tau_s: float,
                 limit: float) -> None:
        self.ts, self.learn_s = ts, learn_s
        self._a_learn = min(ts / tau_learn_s, 1.0)
        self._a = min(ts / tau_s, 1.0)
        self.limit = limit
        self.beta_b = 0.0
        self.learning = True

    def update(self, beta_hat: float, t: float, *, frozen: bool) -> float:
        """Advance the baseline with this tick's beta_hat at time ``t``; returns beta_b."""
        self.learning = t < self.learn_s
        if self.learning:
            self.beta_b += self._a_learn * (beta_hat - self.beta_b)
        elif not frozen:
            self.beta_b += self._a * (beta_hat - self.beta_b)
        self.beta_b = min(max(self.beta_b, -self.limit), self.limit)
        return self.beta_b

    def relative(self, beta_hat: float) -> float:
        """The loss relative to the baseline: 1 - (1 - beta_hat) / (1 - beta_b)."""
        return 1.0 - (1.0 - beta_hat) / (1.0 - self.beta_b)
