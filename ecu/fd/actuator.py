"""Actuator fault diagnosis: modified KF on the state augmented with beta (paper Eq. 18-27).

Fault model (Eq. 18-19) with the multiplicative loss on the *absolute* fuel u (g/s)::

    x[k+1] = Phi x[k] + Gamma (u[k] - u0) + Upsilon_f[k] beta[k] + w[k],  Upsilon_f = -Gamma u[k]
    y[k]   = C x[k] + D (u[k-1] - u0) + Theta_f[k] beta[k] + v[k],         Theta_f  = -D u[k-1]

(the sign follows from (1 - beta) u - u0 = (u - u0) - beta u). beta is a random walk
(Eq. 20), so with z = [x; beta] (Eq. 21)::

    Phi_xb[k] = [[Phi, -Gamma u[k]], [0, 1]],   C_xb[k] = [C, -D u[k-1]]

rebuilt every tick from the fuel command. The modified KF (Eq. 22-26) uses the forgetting factor
lambda as a *divisor*: P[k|k-1] = Phi P Phi^T / lambda + Q (docs/fd.md: the printed lambda*...
with lambda = 0.9 would shrink the covariance, the opposite of "tuned to forget").

The test statistic (Eq. 27) is d_beta[k] = sum_{j=k-L+1..k} beta_hat[j]^2 / P_beta[j|j].

With an envelope schedule (:mod:`ecu.schedule`) the matrices are the bank's at the estimated
speed, the estimate is moved into each tick's frame and the prediction of x is the on-board
model's from the estimate with the effective fuel (1 - beta_hat) u[k-1] (hybrid KF).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ecu.fd.linalg import JosephWork, joseph_update
from ecu.fd.linalg import solve as _solve
from ecu.schedule import DesignSchedule
from turbojet_shared.model import DiscreteModel

__all__ = ["ActuatorFD"]

Array = NDArray[np.float64]


class ActuatorFD:
    """Modified Kalman filter on [x; beta] with the windowed chi-square statistic.

    Parameters
    ----------
    model:
        Design model (deviation form, fuel in g/s).
    q_x:
        Process noise covariance of the states (n x n).
    r:
        Measurement noise covariance (p x p).
    q_beta:
        Standard deviation of beta's random walk per tick.
    lam:
        Forgetting factor lambda in (0, 1]; 1 is the plain KF.
    window:
        L of Eq. 27.
    schedule:
        Envelope mode: the design model of each tick (None: ``model``, fixed).
    """

    def __init__(
        self, model: DiscreteModel, q_x: Array, r: Array, *, q_beta: float, lam: float,
        window: int, schedule: DesignSchedule | None = None,
    ) -> None:
        self.schedule = schedule if schedule is not None and schedule.scheduled else None
        n, p = model.n, model.p
        self.n, self.p, self.lam, self.window = n, p, lam, window
        self.u0 = model.u0
        self._phi = np.zeros((n + 1, n + 1))
        self._phi[:n, :n] = model.Phi
        self._phi[n, n] = 1.0
        self._gamma = model.Gamma[:, 0].copy()
        self._cz = np.zeros((p, n + 1))
        self._cz[:, :n] = model.C
        self._d = model.D[:, 0].copy()
        self._q = np.zeros((n + 1, n + 1))
        self._q[:n, :n] = q_x
        self._q[n, n] = q_beta**2
        self._r = r
        self.z = np.zeros(n + 1)
        self.P = self._q.copy() * 10.0
        self.P[n, n] = 1e-4
        self._ring = np.zeros(window)
        self._i = 0
        self.d_beta = 0.0
        self.innovation = np.zeros(p)
        self._d_off = np.zeros(n)
        # preallocated work arrays of step() (no allocation per tick but the gain's solve)
        self._zp = np.zeros(n + 1)
        self._tn = np.zeros(n)
        self._tz = np.zeros(n + 1)
        self._tp = np.zeros(p)
        self._a = np.zeros((n + 1, n + 1))
        self._pp = np.zeros((n + 1, n + 1))
        self._pc = np.zeros((n + 1, p))
        self._s = np.zeros((p, p))
        self._jw = JosephWork(n + 1, p)
        #: the learned health baseline the statistic tests against (ecu/fd/health.py; 0: none)
        self.beta_ref = 0.0

    @property
    def beta_hat(self) -> float:
        return float(self.z[-1])

    @property
    def x_hat(self) -> Array:
        """State-deviation estimate (view)."""
        return self.z[: self.n]

    @property
    def p_beta(self) -> float:
        return float(self.P[-1, -1])

    def step(self, y_dev: Array, u_prev: float) -> float:
        """One filter cycle with y_dev = y[k] - y0 (corrected for isolated sensor faults) and
        u_prev = u[k-1], the absolute fuel applied over [k-1, k). Returns d_beta[k]."""
        n = self.n
        sc = self.schedule
        if sc is not None:  # this tick's frame: matrices of the bank, estimate moved into it
            self._phi[:n, :n] = sc.Phi
            self._gamma, self._d, self.u0 = sc.Gamma, sc.D, sc.u0
            self.z[:n] += sc.dx0
        # Eq. 21: Phi_xb with Upsilon_f = -Gamma u[k-1]; Eq. 24 prediction. (np.dot into
        # preallocated arrays and LAPACK's dgesv directly: on these 8 x 8 matrices the cost is
        # the call overhead, which np.matmul and np.linalg.solve have several times over.)
        phi, cz, zp, dot = self._phi, self._cz, self._zp, np.dot
        du = u_prev - self.u0
        np.multiply(self._gamma, -u_prev, out=phi[:n, n])
        dot(phi, self.z, out=zp)
        np.multiply(self._gamma, du, out=self._tn)
        np.add(zp[:n], self._tn, out=zp[:n])
        if sc is not None:  # the on-board model's prediction (hybrid KF)
            u_eff = (1.0 - self.z[n]) * u_prev
            zp[:n] += sc.offset(self.z[:n], u_eff, zp[:n], self._d_off)
        # Eq. 22 with lambda as divisor (docs/fd.md)
        pp = self._pp
        dot(phi, self.P, out=self._a)
        dot(self._a, phi.T, out=pp)
        np.divide(pp, self.lam, out=pp)
        np.add(pp, self._q, out=pp)
        # Eq. 21, 25: C_xb = [C, Theta_f], Theta_f = -D u[k-1]
        np.multiply(self._d, -u_prev, out=cz[:, n])
        eps = self.innovation
        dot(cz, zp, out=eps)
        np.subtract(y_dev, eps, out=eps)
        np.multiply(self._d, du, out=self._tp)
        np.subtract(eps, self._tp, out=eps)
        pc = self._pc
        dot(pp, cz.T, out=pc)
        dot(cz, pc, out=self._s)
        np.add(self._s, self._r, out=self._s)
        k_gain = _solve(self._s, pc.T).T  # Eq. 23
        dot(k_gain, eps, out=self._tz)
        np.add(zp, self._tz, out=self.z)
        joseph_update(self.P, pp, k_gain, cz, self._r, self._jw)  # Eq. 26, Joseph form
        # Eq. 27
        self._ring[self._i] = (self.z[-1] - self.beta_ref) ** 2 / self.P[-1, -1]
        self._i = (self._i + 1) % self.window
        self.d_beta = float(self._ring.sum())
        return self.d_beta

    def predict_outputs(self, u_prev: float, out: Array) -> Array:
        """The outputs this tick's prediction expects (deviation in this tick's frame), from
        the last estimate and u[k-1]: what stands in for a sample that cannot be used."""
        n = self.n
        sc = self.schedule
        x = self.z[:n] + sc.dx0 if sc is not None else self.z[:n].copy()
        beta = float(self.z[n])
        phi = sc.Phi if sc is not None else self._phi[:n, :n]
        gamma, d, u0 = (sc.Gamma, sc.D, sc.u0) if sc is not None else (self._gamma, self._d,
                                                                         self.u0)
        x_pred = phi @ x + gamma * (u_prev - u0 - beta * u_prev)
        if sc is not None:
            x_pred += sc.offset(x, (1.0 - beta) * u_prev, x_pred, self._d_off)
        np.matmul(self._cz[:, :n], x_pred, out=out)
        out += d * (u_prev - u0 - beta * u_prev)
        return out

    def reset_beta(self) -> None:
        """Re-arm after a transient that was not an actuator fault: beta_hat back to the
        baseline (0 without one)."""
        self.z[-1] = self.beta_ref
        self.P[-1, :-1] = 0.0
        self.P[:-1, -1] = 0.0
        self._ring[:] = 0.0
