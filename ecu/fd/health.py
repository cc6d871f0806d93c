"""The engine's learned health baseline of the fuel path: mismatch is not a fault.

The actuator filter's beta_hat (paper Eq. 20-26) estimates the loss of fuel effectiveness
against the *design* model. An engine whose fuel path differs from the design by a few percent
from the start, or drifts slowly (wear, fuel properties, metering calibration), shows the same
signature as a loss -- but it is the engine's health, not a fault. As in NASA's hybrid Kalman
filter (Kobayashi & Simon: the health baseline is updated so that slow degradation is not
reported), the slow part is separated from the abrupt part:

* **learning** (the first ``learn_s`` seconds after start): beta_b follows beta_hat through the
  same tracker with the short time constant ``tau_learn_s`` (its drift rate too); the supervisor takes no decision meanwhile (status
  ``learning``);
* **tracking**: beta_b follows beta_hat through a critically damped second-order tracker
  (natural frequency 1/``tau_s``) -- type 2, so a steady drift is followed without lag (a
  first-order filter lags a drift of 10 %/min by 10 %/60 s x tau_s: 0.8 % for 5 s, enough for
  the T4 channel's GLR to see 5 sigma of "bias", since T4 moves with the burner fuel) -- and is
  **frozen** while an actuator fault is detected or a transient is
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
        self._w_learn = 1.0 / tau_learn_s
        self._w = 1.0 / tau_s
        self.limit = limit
        self.beta_b = 0.0
        self.rate = 0.0  # d beta_b / dt of the tracker (the drift it follows)
        self.learning = True

    def update(self, beta_hat: float, t: float, *, frozen: bool) -> float:
        """Advance the baseline with this tick's beta_hat at time ``t``; returns beta_b."""
        self.learning = t < self.learn_s
        if self.learning or not frozen:
            w = self._w_learn if self.learning else self._w
            e = beta_hat - self.beta_b
            self.rate += w * w * e * self.ts
            self.beta_b += (self.rate + 2.0 * w * e) * self.ts
        self.beta_b = min(max(self.beta_b, -self.limit), self.limit)
        return self.beta_b

    def relative(self, beta_hat: float) -> float:
        """The loss relative to the baseline: 1 - (1 - beta_hat) / (1 - beta_b)."""
        return 1.0 - (1.0 - beta_hat) / (1.0 - self.beta_b)
