"""The engine's learned health: the baseline of the fuel path and the components' health.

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

import numpy as np

__all__ = ["ComponentHealth", "HealthBaseline"]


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
                 limit: float, rollback_ticks: int = 10) -> None:
        self.ts, self.learn_s = ts, learn_s
        self._w_learn = 1.0 / tau_learn_s
        self._w = 1.0 / tau_s
        self.limit = limit
        self.beta_b = 0.0
        self.rate = 0.0  # d beta_b / dt of the tracker (the drift it follows)
        self.learning = True
        #: the last ``rollback_ticks`` (beta_b, rate): what the baseline was before a fault
        self._past = [(0.0, 0.0)] * max(rollback_ticks, 1)
        self._i = 0

    def update(self, beta_hat: float, t: float, *, frozen: bool) -> float:
        """Advance the baseline with this tick's beta_hat at time ``t``; returns beta_b."""
        self.learning = t < self.learn_s
        if self.learning or not frozen:
            w = self._w_learn if self.learning else self._w
            e = beta_hat - self.beta_b
            self.rate += w * w * e * self.ts
            self.beta_b += (self.rate + 2.0 * w * e) * self.ts
        self.beta_b = min(max(self.beta_b, -self.limit), self.limit)
        self._past[self._i] = (self.beta_b, self.rate)
        self._i = (self._i + 1) % len(self._past)
        return self.beta_b

    def rollback(self) -> None:
        """Back to the baseline of ``rollback_ticks`` ago: called when an actuator fault is
        detected, it gives back what the tracker absorbed of the loss between its onset and
        the detection (0.3 % of a 30 % loss in one tick; left in, it read as a T4 bias once
        the loss cleared and the baseline learned it out again)."""
        self.beta_b, self.rate = self._past[self._i]

    def relative(self, beta_hat: float) -> float:
        """The loss relative to the baseline: 1 - (1 - beta_hat) / (1 - beta_b)."""
        return 1.0 - (1.0 - beta_hat) / (1.0 - self.beta_b)


class ComponentHealth:
    """How the component health h is learned, and when it is annunciated.

    h (the tuner vector of Kobayashi & Simon's hybrid KF: fractional map scalars,
    :attr:`params`) is estimated as slowly varying states of the actuator filter
    (:class:`~ecu.fd.actuator.ActuatorFD` with ``n_health``): the on-board model predicts the
    engine of h_hat, so a worn engine is neither a loss of fuel effectiveness nor a sensor
    bias. This object sets their random walk tick by tick -- ``q_learn`` (std per tick) while
    the baseline is being learned (the first ``learn_s``, no decisions: 1-3 % of wear from
    the start is learned there), ``q`` after (a time constant of tens of seconds: wear is
    followed, a sensor bias -- abrupt, found by the GLR in ticks -- is not) -- and freezes
    them (the caller's ``frozen``: a fault, a hold, a transient). Beyond ``degraded`` on any
    parameter after learning the engine is annunciated as degraded: a slow change is
    degradation, never absorbed silently.

    Pure: no I/O, no clock (the caller passes the tick's time).
    """

    def __init__(self, params: tuple[str, ...], *, learn_s: float, q_learn: float, q: float,
                 degraded: float, start_s: float = 0.2) -> None:
        self.params = tuple(params)
        self.learn_s, self.start_s = learn_s, start_s
        self.q_learn, self.q = q_learn, q
        self.degraded_level = degraded
        self.degraded = False

    def policy(self, t: float, frozen: bool) -> tuple[float, bool]:
        """(random-walk std per tick, frozen) of the health states at time ``t``."""
        if t < self.start_s:  # the filter's own start-up transient is not wear
            return 0.0, True
        return (self.q_learn if t < self.learn_s else self.q), frozen

    def judge(self, h: np.ndarray, t: float) -> bool:
        """Whether the engine is degraded with the estimate ``h`` at time ``t``."""
        self.degraded = t >= self.learn_s and bool(np.max(np.abs(h)) > self.degraded_level)
        return self.degraded
