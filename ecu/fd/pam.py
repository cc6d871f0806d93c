"""Sensor FD with the pseudo-actuator model and a modified KF (paper Eq. 58-63).

The sensor is modelled as a low-pass filter whose state x_f stands in for y (Eq. 58). We use
the unity-DC-gain form ``x_f[k+1] = A_f x_f[k] + (I - A_f) y[k]`` (the print's ``A_f y`` with
A_f = 0.45 I would scale the steady state by 0.82; docs/fd.md). With the sensor fault tau as a
random walk (Eq. 60) the augmented state z = [x; x_f; tau] (n + 2p) follows (Eq. 59, 61)::

    x[k+1]   = Phi x + Gamma du[k] + w
    x_f[k+1] = A_f x_f + (I - A_f)(C x + D du[k-1] + tau) + (I - A_f) v
    tau[k+1] = tau + w_tau

and the filter measures x_f itself (Eq. 62, C_p = [0 I 0]), which the ECU computes from the
measured y. The sensor fault thus enters the filter like an actuator fault of x_f: that is the
pseudo-actuator idea, and it costs one tick of lag (the paper's Remark 7).

The KF is modified as the actuator's (Eq. 22-26, lambda as divisor); d_tau,i of Eq. 63 is the
window sum of tau_hat_i^2 / P_tau,ii. tau is kept in fractions of nominal (tau_abs = tau y0).

Refinement (our addition, envelope mode): once sensor i is isolated its tau_i becomes a bias
*state* -- no random walk, no forgetting (:meth:`PAMFilter.hold_bias`) -- so its estimate keeps
converging on everything measured since, instead of tracking with the memory of lambda; it is
released when the sensor is cleared.

With an envelope schedule (:mod:`ecu.schedule`) the x-blocks take each tick's matrices, the
estimate and the low-pass x_f are moved into the tick's frame, and the prediction of x is the
on-board model's (hybrid KF); tau stays a fraction of the paper's nominal values.

One run or a batch: with ``batch=N`` every state, covariance and statistic carries a leading
axis of N independent runs; re-arming and holding act on the runs they are given (the
envelope schedule is one run's: batch None only).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ecu.fd.linalg import JosephWork, joseph_update, mm, mv, solve, tr
from ecu.schedule import DesignSchedule
from turbojet_shared.model import DiscreteModel

__all__ = ["PAMFilter"]

Array = NDArray[np.float64]


class PAMFilter:
    """Modified KF on [x; x_f; tau] with the per-sensor windowed statistics d_tau."""

    def __init__(
        self,
        model: DiscreteModel,
        q_x: Array,
        r: Array,
        *,
        a_f: float,
        q_tau: float,
        lam: float,
        window: int,
        schedule: DesignSchedule | None = None,
        batch: int | None = None,
    ) -> None:
        self.schedule = schedule if schedule is not None and schedule.scheduled else None
        if batch is not None and self.schedule is not None:
            raise ValueError("the envelope schedule is one run's: PAMFilter(batch=None)")
        self.batch = batch
        lead = () if batch is None else (batch,)
        n, p = model.n, model.p
        self.n, self.p, self.lam, self.window = n, p, lam, window
        self.a_f = a_f
        y0 = model.y0
        self._y0 = y0
        m = n + 2 * p
        af = a_f * np.eye(p)
        ia = (1.0 - a_f) * np.eye(p)
        A = np.zeros((m, m))
        A[:n, :n] = model.Phi
        A[n : n + p, :n] = ia @ model.C
        A[n : n + p, n : n + p] = af
        A[n : n + p, n + p :] = ia @ np.diag(y0)  # tau in fractions of nominal
        A[n + p :, n + p :] = np.eye(p)
        self._A = A
        self._bu = np.zeros(m)  # input of du[k] (state x)
        self._bu[:n] = model.Gamma[:, 0]
        self._bd = np.zeros(m)  # input of du[k-1] (feed-through into x_f)
        self._bd[n : n + p] = ia @ model.D[:, 0]
        Q = np.zeros((m, m))
        Q[:n, :n] = q_x
        Q[n : n + p, n : n + p] = ia @ r @ ia.T
        Q[n + p :, n + p :] = np.eye(p) * q_tau**2
        self._Q_free = Q  # Q with every tau a random walk
        self._Q = np.zeros((*lead, m, m))  # per run: a held tau has no random walk
        self._Q[...] = Q
        self._held = np.zeros((*lead, p), dtype=bool)  # tau_i held as a bias state
        self._fgt = np.full((*lead, m), 1.0 / np.sqrt(lam))  # per-state forgetting (held: 1)
        self._H = np.zeros((p, m))
        self._H[:, n : n + p] = np.eye(p)
        self._R = np.diag((1e-6 * y0) ** 2)  # x_f is computed exactly; a floor keeps S > 0
        self.z = np.zeros((*lead, m))
        self.P = np.zeros((*lead, m, m))
        self.P[...] = Q * 10.0
        self.xf = np.zeros((*lead, p))  # the ECU's low-pass of the measured y (deviation)
        self._ring = np.zeros((window, *lead, p))
        self._i = 0
        self.d_tau = np.zeros((*lead, p))
        self._du_prev = 0.0 if batch is None else np.zeros((batch, 1))
        self._d_off = np.zeros(n)
        # work arrays of step() (nothing allocated per tick but the gain's solve)
        self._zp = np.zeros((*lead, m))
        self._tm = np.zeros((*lead, m))
        self._am = np.zeros((*lead, m, m))
        self._pp = np.zeros((*lead, m, m))
        self._jw = JosephWork(m, p, lead)
        self._tp = np.zeros((*lead, p))

    @property
    def tau_hat(self) -> Array:
        """Sensor-fault estimate, fractions of nominal (view)."""
        return self.z[..., self.n + self.p :]

    def step(self, y_dev: Array, du_prev: float | Array) -> Array:
        """y_dev = y[k] - y0; du_prev = effective fuel deviation over [k-1, k).
        Returns d_tau (view)."""
        n, p = self.n, self.p
        sc = self.schedule
        if sc is not None:  # this tick's frame
            self._A[:n, :n] = sc.Phi
            self._bu[:n] = sc.Gamma
            self._bd[n : n + p] = (1.0 - self.a_f) * sc.D
            self.z[:n] += sc.dx0
            self.z[n : n + p] += sc.dy0
            self.xf += sc.dy0
        du = np.asarray(du_prev, dtype=float)[..., None]
        # predict z[k] from z[k-1] with du[k-1] and the feed-through du[k-2] (products into
        # preallocated arrays and LAPACK directly: the cost here is the call overhead)
        A, zp, pp = self._A, self._zp, self._pp
        mv(A, self.z, out=zp)
        np.multiply(self._bu, du, out=self._tm)
        np.add(zp, self._tm, out=zp)
        np.multiply(self._bd, self._du_prev, out=self._tm)
        np.add(zp, self._tm, out=zp)
        if sc is not None:  # the on-board model's prediction of x (hybrid KF)
            zp[:n] += sc.offset(self.z[:n], float(du_prev) + sc.u0, zp[:n], self._d_off)
        mm(A, self.P, out=self._am)
        mm(self._am, A.T, out=pp)
        if self._held.any():  # forgetting on every state but the held biases
            pp *= self._fgt[..., :, None]
            pp *= self._fgt[..., None, :]
        else:
            np.divide(pp, self.lam, out=pp)
        np.add(pp, self._Q, out=pp)
        # the measured pseudo-state x_f[k] = A_f x_f[k-1] + (I - A_f) y[k-1]
        eps = self.xf - zp[..., n : n + p]
        s = pp[..., n : n + p, n : n + p] + self._R
        k_gain = tr(solve(s, pp[..., n : n + p, :]))
        mv(k_gain, eps, out=self._tm)
        np.add(zp, self._tm, out=self.z)
        joseph_update(self.P, pp, k_gain, self._H, self._R, self._jw)
        # advance the ECU's low-pass with this tick's measurement (used next tick)
        np.multiply(self.xf, self.a_f, out=self.xf)
        np.multiply(y_dev, 1.0 - self.a_f, out=self._tp)
        np.add(self.xf, self._tp, out=self.xf)
        self._du_prev = du.copy() if self.batch is not None else float(du_prev)  # not a view
        var_tau = np.diagonal(self.P, axis1=-2, axis2=-1)[..., n + p :]
        self._ring[self._i] = self.tau_hat**2 / var_tau
        self._i = (self._i + 1) % self.window
        np.sum(self._ring, axis=0, out=self.d_tau)
        return self.d_tau

    def resync(self, x: Array, xf: Array, du: float) -> None:
        """Re-initialise x to ``x`` (n,) and the low-pass x_f (the ECU's and the filter's) to
        ``xf`` (p,), both in the last tick's frame, with their initial covariance and no
        correlation with tau, which keeps its estimate and variance; the feed-through's last
        fuel deviation is ``du`` (:meth:`ecu.core.EcuCore.resync`). One run only."""
        if self.batch is not None:
            raise ValueError("resync is one run's: PAMFilter(batch=None)")
        n, p = self.n, self.p
        b = slice(0, n + p)
        self.z[:n] = x
        self.z[n:n + p] = xf
        self.xf[:] = xf
        self.P[b, :] = 0.0
        self.P[:, b] = 0.0
        self.P[b, b] = self._Q_free[b, b] * 10.0
        self._du_prev = float(du)

    def _runs(self, mask: Array) -> list[tuple[object, Array]]:
        """(index, per-sensor mask) of each run ``mask`` ((p,) or (N, p)) concerns."""
        if self.batch is None:
            return [(..., mask)]
        return [(int(r), mask[r]) for r in np.flatnonzero(mask.any(axis=-1))]

    def hold_bias(self, mask: Array) -> None:
        """tau_i of the sensors in ``mask`` (bool, (p,) or (N, p)) become bias states
        (refinement); the others random walks again."""
        if np.array_equal(mask, self._held):
            return
        changed = mask != self._held
        idx = self.n + self.p + np.arange(self.p)
        for r, _ in self._runs(changed):
            row = mask[r]
            self._held[r] = row
            self._Q[r] = self._Q_free
            self._Q[r][idx[row], idx[row]] = 0.0
            self._fgt[r] = 1.0 / np.sqrt(self.lam)
            self._fgt[r][idx[row]] = 1.0

    def reset_tau(self, mask: Array) -> None:
        """Re-arm the sensors in ``mask`` (bool, (p,) or (N, p)): tau_hat back to 0, window
        cleared."""
        for r, row in self._runs(mask):
            idx = self.n + self.p + np.flatnonzero(row)
            z, P = self.z[r], self.P[r]
            z[idx] = 0.0
            P[idx, :] = 0.0
            P[:, idx] = 0.0
            P[idx, idx] = self._Q_free[idx, idx] * 10.0
            self._ring[:, r][:, row] = 0.0
