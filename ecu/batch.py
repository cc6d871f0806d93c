"""N runs of the ECU core at once: one batched step of the estimators, per-run decisions.

:class:`EcuBatch` holds N :class:`~ecu.core.EcuCore` objects -- the same class the live
processes run, one per run, each with its own supervisor, controller, plausibility and status
-- and one set of estimators batched along a leading axis (``batch=N``, :mod:`ecu.fd`). A tick
is the core's own three phases (:meth:`EcuCore.step`): every core prepares its estimators'
inputs into its row of the batch's input arrays, the estimators step once for all N runs,
every core concludes (supervisor, compensation, reconstruction, control, status). Each core
sees its estimators through *row views* (:class:`ActuatorRow` ...): the attributes and
re-arming methods of one run, read from and applied to its row of the batch. So a run's
result is the same whatever the batch it is in (tests/test_batch.py: to 1e-12), and there is
one implementation of everything.

What is batched: the estimators (the matrix work, most of a tick) and the plausibility checks
(:class:`FailureRow`). What is not yet: the supervisor, the controllers and the core's glue
run per run (their one-run code is what the 100 Hz process needs to be fast: as numpy over N
runs they cost ~10x more for one run); docs/campaigns.md. A batch runs the paper's design
model only (the envelope schedule is one run's).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ecu.config import EcuConfig
from ecu.core import EcuCore, make_estimators, make_failure
from ecu.fd.actuator import ActuatorFD
from ecu.fd.glr import GLRBank, RobustKF
from ecu.fd.pam import PAMFilter
from ecu.status import EcuStatus
from turbojet_shared.model import DiscreteModel
from turbojet_shared.scenario import Reference

__all__ = ["ActuatorRow", "EcuBatch", "FailureRow", "GLRRow", "PAMRow", "RobustKFRow"]

Array = NDArray[np.float64]


class _Row:
    """Run ``r`` of a batched estimator (``b``)."""

    __slots__ = ("b", "one", "r")

    def __init__(self, b, r: int) -> None:
        self.b, self.r = b, r
        self.one = np.zeros(b.batch, dtype=bool)  # the run as a mask of the batch
        self.one[r] = True


class ActuatorRow(_Row):
    """One run of a batched :class:`~ecu.fd.actuator.ActuatorFD`, as the core reads it."""

    __slots__ = ()
    beta_ref = 0.0  # no health baseline in a batch (paper mode)

    @property
    def beta_hat(self) -> float:
        return float(self.b.z[self.r, -1])

    @property
    def x_hat(self) -> Array:
        return self.b.z[self.r, : self.b.n]

    @property
    def d_beta(self) -> float:
        return float(self.b.d_beta[self.r])

    @property
    def p_beta(self) -> float:
        return float(self.b.P[self.r, -1, -1])

    def reset_beta(self) -> None:
        self.b.reset_beta(self.one)

    def predict_outputs(self, u_prev: float, out: Array) -> Array:
        return self.b.predict_outputs(u_prev, out, run=self.r)


class RobustKFRow(_Row):
    """One run of a batched :class:`~ecu.fd.glr.RobustKF`."""

    __slots__ = ()

    @property
    def x(self) -> Array:
        return self.b.x[self.r]

    @x.setter
    def x(self, value: Array) -> None:
        self.b.x[self.r] = value


class GLRRow(_Row):
    """One run of a batched :class:`~ecu.fd.glr.GLRBank`."""

    __slots__ = ()

    @property
    def ratio(self) -> Array:
        return self.b.ratio[self.r]

    @property
    def mu(self) -> Array:
        return self.b.mu[self.r]

    @property
    def e_stat(self) -> float:
        return float(self.b.e_stat[self.r])

    def restart(self) -> None:
        self.b.restart(self.one)

    def start_refinement(self, i: int) -> None:
        self.b.start_refinement(i, self.one)

    def stop_refinement(self, i: int) -> None:
        self.b.stop_refinement(i, self.one)

    def residual(self, out: Array) -> Array:
        out[:] = self.b.residual(np.zeros((self.b.batch, self.b.p)))[self.r]
        return out

    def state_signature(self, h: int) -> Array:
        return self.b.J[self.r, h, self.b.best_slot[self.r, h]]


class PAMRow(_Row):
    """One run of a batched :class:`~ecu.fd.pam.PAMFilter`."""

    __slots__ = ()

    @property
    def tau_hat(self) -> Array:
        return self.b.tau_hat[self.r]

    @property
    def d_tau(self) -> Array:
        return self.b.d_tau[self.r]

    def reset_tau(self, mask: Array) -> None:
        full = np.zeros((self.b.batch, self.b.p), dtype=bool)
        full[self.r] = mask
        self.b.reset_tau(full)

    def hold_bias(self, mask: Array) -> None:
        full = self.b._held.copy()
        full[self.r] = mask
        self.b.hold_bias(full)


class FailureRow(_Row):
    """One run of a batched :class:`~ecu.fd.failure.SensorFailure`. The batch judges all runs'
    samples at once (:meth:`EcuBatch.step` calls its ``check`` before the cores prepare), so a
    row's :meth:`check` returns that tick's judgement of its run; the bias check and the events
    are the run's own."""

    __slots__ = ("_bias",)

    def __init__(self, b, r: int) -> None:
        super().__init__(b, r)
        self._bias = np.zeros(b.failed.shape)

    @property
    def failed(self) -> Array:
        return self.b.failed[self.r]

    def check(self, y: Array) -> Array:
        return self.b.unused[self.r]

    def check_bias(self, bias: Array) -> None:
        self._bias[self.r] = bias  # the other rows stay 0: never beyond max_bias
        self.b.check_bias(self._bias)

    def newly_failed(self) -> list[int]:
        return [i for r, i in self.b.newly_failed() if r == self.r]


class EcuBatch:
    """N independent ECU cores stepped together (see the module docstring).

    Parameters
    ----------
    model:
        The design model (the paper's: ``ecu_model`` 'paper').
    references:
        One reference per run (or one for all).
    config:
        The ECU configuration, the same for every run.
    n:
        Number of runs.
    """

    def __init__(self, model: DiscreteModel, references: list[Reference] | Reference,
                 config: EcuConfig, n: int) -> None:
        if config.resolved().ecu_model != "paper":
            raise ValueError("a batch runs the paper's design model (ecu_model 'paper'): the "
                             "envelope schedule is one run's")
        fuel_lag, _, t4_lag, p_lag = config.dynamics.values()
        if t4_lag > 0.0 or p_lag > 0.0:
            raise ValueError("a batch runs no sensor lags (their completion is one run's: it "
                             "weights the measurement noise the runs share); run them one at "
                             "a time (batch 1)")
        if fuel_lag > 0.0:
            raise ValueError("a batch runs no fuel-system lag (its state in the actuator "
                             "filter is one run's); run them one at a time (batch 1)")
        if config.reading.enabled and config.reading.inflate:
            raise ValueError("a batch cannot inflate a noisy sensor's R (reading.inflate: the "
                             "runs share R); set reading.inflate false or run them one at a "
                             "time (batch 1)")
        if config.flameout.enabled:
            raise ValueError("a batch runs the paper's linear model, which has no combustor to "
                             "go out: set flameout.enabled false (or leave it None)")
        if config.resolved().glr.compensate_actuator_filter and config.sensor_fd == "glr":
            raise ValueError("a batch does not correct the actuator filter at a GLR acceptance "
                             "(glr.compensate_actuator_filter: its gain history is one run's); "
                             "set it false (or leave it None) or run them one at a time "
                             "(batch 1)")
        if isinstance(references, Reference):
            references = [references] * n
        if len(references) != n:
            raise ValueError(f"{len(references)} references for a batch of {n} runs")
        self.n = n
        self.estimators = make_estimators(model, config.resolved(), None, batch=n)
        act, kf, glr, pam = self.estimators
        self.failure = make_failure(model, config.resolved(), batch=n)
        self.cores = [
            EcuCore(model, ref, config, estimators=(ActuatorRow(act, r), RobustKFRow(kf, r),
                                                    GLRRow(glr, r), PAMRow(pam, r)),
                    failure=FailureRow(self.failure, r))
            for r, ref in enumerate(references)
        ]
        p = model.p
        self._y_fd, self._y_glr, self._y_dev = (np.zeros((n, p)) for _ in range(3))
        self._u_prev = np.zeros(n)
        self._du_eff = np.zeros(n)
        self.u = np.zeros(n)
        for r, c in enumerate(self.cores):  # each core prepares its inputs into its row
            c._y_fd, c._y_glr, c._y_dev = self._y_fd[r], self._y_glr[r], self._y_dev[r]

    @property
    def actuator_fd(self) -> ActuatorFD:
        return self.estimators[0]

    @property
    def rkf(self) -> RobustKF:
        return self.estimators[1]

    @property
    def glr(self) -> GLRBank:
        return self.estimators[2]

    @property
    def pam(self) -> PAMFilter:
        return self.estimators[3]

    def step(self, y: Array, t: float, u_applied: Array | None = None
             ) -> tuple[Array, list[EcuStatus]]:
        """One control period for every run: ``y`` (N, 5) measurements at sample time ``t``,
        ``u_applied`` (N,) the fuel each plant applied (None: each core's last command).
        Returns the commands (N,) and each run's status (the cores' own objects)."""
        cores = self.cores
        self.failure.check(y)  # every run's plausibility at once; each core reads its row
        used = [c.prepare(y[r], t, None if u_applied is None else u_applied[r])
                for r, c in enumerate(cores)]
        for r, c in enumerate(cores):
            self._u_prev[r] = c._u_in  # the estimators' fuel input (burner side)
            self._du_eff[r] = c._du_eff
        act, kf, glr, pam = self.estimators
        act.step(self._y_fd, self._u_prev)
        kf.step(self._y_glr, self._du_eff)
        glr.step(kf, self._u_prev)
        pam.step(self._y_dev, self._du_eff)
        status = []
        for r, c in enumerate(cores):
            self.u[r], st = c.conclude(used[r], t)
            status.append(st)
        return self.u, status
