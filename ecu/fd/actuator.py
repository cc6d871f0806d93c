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

Component health (``n_health`` > 0, envelope): the health parameters h -- the tuners of
Kobayashi & Simon's hybrid KF -- are states too, random walks between x and beta,
z = [x; h; beta], with Phi_xhb = [[Phi, S_h, -Gamma u], [0, I, 0], [0, 0, 1]], S_h the
sensitivity of the prediction to health at the estimated speed (the schedule's ``H_state``,
the rotor's row times Ts); the on-board model predicts with h_hat (``DesignSchedule.
set_health``). Their random walk (``q_health``, std per tick) is the caller's to set tick by
tick (fast while learning, slow after), and ``health_frozen`` zeroes their rows of the gain
(the Joseph update stays exact for any gain): a fault is never learned as wear.

The fuel system (``fuel_lag_s`` > 0, envelope or paper model, one run): the loss is the
metering valve's (Eq. 18), upstream of the lines and manifold the lag stands for, so the burner
gets the lag of the *effective* valve (1 - beta) u. Its state s (the lag's, g/s) and the mean
burner fuel m of the last interval are states too, z = [x; h; s; m; beta]; with the lag affine
in its state over one interval (:meth:`turbojet_shared.dynamics.FuelSystem.free_response`,
``zero_state_step``: mean = A_m s + B_m[k], s' = A_s s + B_s[k], the B's the valve history's
through the transport delay)::

    mean[k] = A_m s[k] + (1 - beta) B_m[k]
    x[k+1]  = Phi x[k] + Gamma (mean[k] - u0),   s[k+1] = A_s s[k] + (1 - beta) B_s[k]
    m[k+1]  = mean[k],                           y[k+1] = C x[k+1] + D (m[k+1] - u0)

so beta's column in Phi_z is -Gamma B_m (x), -B_s (s), -B_m (m) and C_z = [C, 0, 0, D, 0]. A
change of beta reaches the burner through the lag, as the plant's (plant_sim: the loss before
the lag); the valve history before a change is taken at the current beta (the delay is
5-10 ms, under one tick). With the lag -> 0 (A = 0, B = u) it is the model above. The
valve position comes by :meth:`fuel_input` once a tick, before :meth:`predict_outputs` and
:meth:`step`, whose ``u_prev`` it replaces.

One filter or a batch: with ``batch=N`` the state, covariance and statistic carry a leading
axis of N independent runs (``z`` (N, n+1), ``P`` (N, n+1, n+1), ``d_beta`` (N,)), ``step``
takes ``y_dev`` (N, p) and ``u_prev`` (N,), and every run sees exactly the arithmetic it would
see alone (:mod:`ecu.fd.linalg`). The envelope schedule is one run's (batch None only).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ecu.fd.linalg import JosephWork, joseph_update, mm, mv, solve, tr
from ecu.schedule import DesignSchedule
from turbojet_shared.dynamics import FuelSystem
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
    batch:
        N independent runs along a leading axis (None: one run, no leading axis).
    n_health, p0_health:
        Component health parameters as states (envelope with the schedule's sensitivities;
        0: none) and their prior standard deviation.
    fuel_lag_s, fuel_delay_s:
        The fuel system between the valve and the burner (the ECU's known dynamics); a lag
        > 0 makes its state part of z (one run only).
    """

    def __init__(
        self, model: DiscreteModel, q_x: Array, r: Array, *, q_beta: float, lam: float,
        window: int, schedule: DesignSchedule | None = None, batch: int | None = None,
        n_health: int = 0, p0_health: float = 0.0, fuel_lag_s: float = 0.0,
        fuel_delay_s: float = 0.0,
    ) -> None:
        self.schedule = schedule if schedule is not None and schedule.scheduled else None
        if batch is not None and self.schedule is not None:
            raise ValueError("the envelope schedule is one run's: ActuatorFD(batch=None)")
        if n_health and (self.schedule is None or self.schedule.health is None):
            raise ValueError("health states need an envelope schedule with health sensitivities")
        self.lagged = fuel_lag_s > 0.0
        if batch is not None and self.lagged:
            raise ValueError("the fuel lag's state is one run's: ActuatorFD(batch=None) or "
                             "fuel_lag_s = 0")
        self.batch = batch
        lead = () if batch is None else (batch,)
        n, p = model.n, model.p
        nh = n_health
        nl = 2 if self.lagged else 0  # s and m: the fuel system's state, the last mean
        nz = n + nh + nl + 1
        self.n, self.p, self.lam, self.window = n, p, lam, window
        self.n_health = nh
        self._h = slice(n, n + nh)
        self.u0 = model.u0
        self._phi = np.zeros((*lead, nz, nz))  # per run: its last column is -Gamma u
        self._phi[..., :n, :n] = model.Phi
        self._phi[..., n:n + nh, n:n + nh] = np.eye(nh)
        self._phi[..., -1, -1] = 1.0
        self._gamma = model.Gamma[:, 0].copy()
        self._cz = np.zeros((*lead, p, nz))
        self._cz[..., :, :n] = model.C
        self._d = model.D[:, 0].copy()
        self._q = np.zeros((nz, nz))
        self._q[:n, :n] = q_x
        self._q[-1, -1] = q_beta**2
        self._r = r
        self.z = np.zeros((*lead, nz))
        self.P = np.zeros((*lead, nz, nz))
        self.P[...] = self._q * 10.0
        self.P[..., -1, -1] = 1e-4
        self._eye_h = np.eye(nh)
        self.P[..., self._h, self._h] = self._eye_h * p0_health**2
        self._ks, self._km = n + nh, n + nh + 1  # s and m (lagged only)
        if self.lagged:
            self._fuel = FuelSystem(1, model.ts, fuel_lag_s, fuel_delay_s)
            self._fuel.reset(model.u0)
            self._am, self._as = self._fuel.free_response()
            self._bm = self._bs = float(model.u0)  # this tick's valve-history terms
            self._buf1 = np.empty(1)
            self.z[self._ks] = self.z[self._km] = model.u0
            ls = slice(self._ks, self._km + 1)
            # known dynamics: their process noise only keeps P well-conditioned
            self._q[ls, ls] = np.eye(2) * (1e-4 * model.u0) ** 2
            self._p_lag = np.eye(2) * (1e-3 * model.u0) ** 2
            self.P[ls, ls] = self._p_lag
            self._phi[self._ks, self._ks] = self._as
            self._phi[self._km, self._ks] = self._am
            self._phi[:n, self._ks] = self._gamma * self._am
            self._cz[:, self._km] = self._d
        # the forgetting factor inflates x and beta, not the health states (slow by design)
        f = np.full(nz, 1.0 / np.sqrt(lam))
        f[self._h] = 1.0
        self._fscale = np.outer(f, f) if nh else None
        #: component health: random-walk std per tick, and whether the gain leaves h alone
        self.q_health = 0.0
        self.health_frozen = False
        self._ring = np.zeros((window, *lead))
        self._i = 0
        self.d_beta = 0.0 if batch is None else np.zeros(lead)
        self.innovation = np.zeros((*lead, p))
        self._d_off = np.zeros(n)
        # preallocated work arrays of step() (no allocation per tick but the gain's solve)
        self._zp = np.zeros((*lead, nz))
        self._tn = np.zeros((*lead, n))
        self._tz = np.zeros((*lead, nz))
        self._tp = np.zeros((*lead, p))
        self._a = np.zeros((*lead, nz, nz))
        self._pp = np.zeros((*lead, nz, nz))
        self._pc = np.zeros((*lead, nz, p))
        self._s = np.zeros((*lead, p, p))
        self._jw = JosephWork(nz, p, lead)
        #: the learned health baseline the statistic tests against (ecu/fd/health.py; 0: none)
        self.beta_ref = 0.0
        # the last ticks' Phi_z, C_z and gain, for bias_signature (record_gains; None: off)
        self._g_phi: Array | None = None
        self._g_cz = self._g_k = self._g_e = self.lag_signature = np.zeros(0)
        self._g_i = 0

    @property
    def beta_hat(self) -> float | Array:
        """beta_hat: a float (one run) or a view (N,)."""
        return float(self.z[-1]) if self.batch is None else self.z[:, -1]

    @property
    def x_hat(self) -> Array:
        """State-deviation estimate (view)."""
        return self.z[..., : self.n]

    @property
    def h_hat(self) -> Array:
        """Component health estimate (view; empty without health states)."""
        return self.z[..., self._h]

    @property
    def p_beta(self) -> float | Array:
        return float(self.P[-1, -1]) if self.batch is None else self.P[:, -1, -1]

    def step(self, y_dev: Array, u_prev: float | Array) -> float | Array:
        """One filter cycle with y_dev = y[k] - y0 (corrected for isolated sensor faults) and
        u_prev = u[k-1], the absolute fuel applied over [k-1, k). Returns d_beta[k]."""
        n = self.n
        sc = self.schedule
        if sc is not None:  # this tick's frame: matrices of the bank, estimate moved into it
            self._phi[:n, :n] = sc.Phi
            self._gamma, self._d, self.u0 = sc.Gamma, sc.D, sc.u0
            self.z[:n] += sc.dx0
        if self.n_health:  # the prediction's sensitivity to health, and the model's h_hat
            sc.set_health(self.z[self._h])
            self._q[self._h, self._h] = self._eye_h * self.q_health**2
        # Eq. 21: Phi_xb with Upsilon_f = -Gamma u[k-1]; Eq. 24 prediction. (Products into
        # preallocated arrays and LAPACK directly, ecu/fd/linalg.py: on these 8 x 8 matrices
        # the cost is the call overhead.)
        phi, cz, zp = self._phi, self._cz, self._zp
        if self.lagged:  # the fuel system's state: the valve history's terms B_m, B_s
            u_prev = self._bm
            ks, km = self._ks, self._km
            phi[:n, ks] = self._gamma * self._am
            phi[ks, -1], phi[km, -1] = -self._bs, -self._bm
        u = np.asarray(u_prev, dtype=float)[..., None]  # (1,) one run, (N, 1) a batch
        du = u - self.u0
        np.multiply(self._gamma, -u, out=phi[..., :n, -1])
        mv(phi, self.z, out=zp)
        np.multiply(self._gamma, du, out=self._tn)
        np.add(zp[..., :n], self._tn, out=zp[..., :n])
        if self.lagged:
            zp[ks] += self._bs
            zp[km] += self._bm
        if sc is not None:  # the on-board model's prediction (hybrid KF)
            u_eff = (self.burner_fuel() if self.lagged
                     else (1.0 - self.z[-1]) * float(u_prev))
            zp[:n] += sc.offset(self.z[:n], u_eff, zp[:n], self._d_off)
            if self.n_health:  # the prediction's Jacobian by health, at its speed and fuel
                hs = self._h
                phi[:n, hs] = sc.H_state
                phi[0, hs] *= sc.ts
        # Eq. 22 with lambda as divisor (docs/fd.md)
        pp = self._pp
        mm(phi, self.P, out=self._a)
        mm(self._a, tr(phi), out=pp)
        if self._fscale is None:
            np.divide(pp, self.lam, out=pp)
        else:
            np.multiply(pp, self._fscale, out=pp)
        np.add(pp, self._q, out=pp)
        eps = self.innovation
        if self.lagged:  # C_z = [C, 0, 0, D, 0]: the burner fuel is the state m
            cz[:, km] = self._d
            mv(cz, zp, out=eps)
            np.subtract(y_dev, eps, out=eps)
            eps += self._d * self.u0
        else:  # Eq. 21, 25: C_xb = [C, Theta_f], Theta_f = -D u[k-1]
            np.multiply(self._d, -u, out=cz[..., :, -1])
            mv(cz, zp, out=eps)
            np.subtract(y_dev, eps, out=eps)
            np.multiply(self._d, du, out=self._tp)
            np.subtract(eps, self._tp, out=eps)
        pc = self._pc
        mm(pp, tr(cz), out=pc)
        mm(cz, pc, out=self._s)
        np.add(self._s, self._r, out=self._s)
        k_gain = tr(solve(self._s, tr(pc)))  # Eq. 23
        if self.n_health and self.health_frozen:
            k_gain[..., self._h, :] = 0.0
        mv(k_gain, eps, out=self._tz)
        np.add(zp, self._tz, out=self.z)
        joseph_update(self.P, pp, k_gain, cz, self._r, self._jw)  # Eq. 26, Joseph form
        if self._g_phi is not None:
            i = self._g_i
            self._g_phi[i], self._g_cz[i], self._g_k[i] = phi, cz, k_gain
            self._g_i = (i + 1) % self._g_phi.shape[0]
        # Eq. 27
        self._ring[self._i] = (self.z[..., -1] - self.beta_ref) ** 2 / self.P[..., -1, -1]
        self._i = (self._i + 1) % self.window
        if self.batch is None:
            self.d_beta = float(self._ring.sum())
        else:
            np.sum(self._ring, axis=0, out=self.d_beta)
        return self.d_beta

    def record_gains(self, ticks: int) -> None:
        """Keep the last ``ticks`` ticks' transition Phi_z, output matrix C_z and gain K (one
        run): what :meth:`bias_signature` propagates a sensor bias through."""
        if self.batch is not None:
            raise ValueError("record_gains is one run's: ActuatorFD(batch=None)")
        nz, p = self.z.shape[-1], self.p
        self._g_phi = np.zeros((ticks, nz, nz))
        self._g_cz = np.zeros((ticks, p, nz))
        self._g_k = np.zeros((ticks, nz, p))
        self._g_e = np.zeros(nz)
        #: what the bias of the last bias_signature did to a lag completion's image s_hat (p,)
        self.lag_signature = np.zeros(p)
        self._g_i = 0

    def bias_signature(self, f: Array, ticks: int, lag_a: Array | None = None) -> Array:
        """The estimate's response (nz,) to an output bias ``f`` (p,) present over the last
        ``ticks`` steps -- the Willsky-Jones signature of this filter, with its own gains:
        e_k = Phi_k e_{k-1} + K_k (f - C_k Phi_k e_{k-1}), e = 0 before the onset (as the GLR's
        J, :mod:`ecu.fd.glr`, for the robust KF). Linear in the recorded matrices (the hybrid
        prediction's offset is taken as the tick's Phi). A view, valid until the next call.

        ``lag_a`` (p,): the channels completed from this filter's prediction (the core's
        y_c = y + y_hat - s_hat, s_hat its image through a first-order lag of coefficient a; 0:
        not completed). There the innovation is y - s_hat, so the state error reaches it through
        the image only: s_k = a s_{k-1} + (1 - a) C_k Phi_k e_{k-1}, the innovation's part
        f - s_k (s = C Phi e where a = 0); ``lag_signature`` is s at the end."""
        if self._g_phi is None:
            raise ValueError("bias_signature needs record_gains() first")
        m = self._g_phi.shape[0]
        e, es = self._g_e, self.lag_signature
        e.fill(0.0)
        es.fill(0.0)
        a = np.zeros(self.p) if lag_a is None else lag_a
        for j in range(min(max(ticks, 0), m), 0, -1):
            i = (self._g_i - j) % m
            pe = self._g_phi[i] @ e
            es[:] = a * es + (1.0 - a) * (self._g_cz[i] @ pe)
            e[:] = pe + self._g_k[i] @ (f - es)
        return e

    def fuel_input(self, valve: float) -> None:
        """The valve position over [k-1, k), once a tick before :meth:`predict_outputs` and
        :meth:`step` (with a fuel lag; without one the burner fuel comes as their ``u_prev``)."""
        self._buf1[0] = valve
        bm, bs = self._fuel.zero_state_step(self._buf1)
        self._bm, self._bs = float(bm[0]), float(bs[0])

    def burner_fuel(self) -> float:
        """The burner fuel over [k-1, k) this tick's prediction has (lag: A_m s + (1 - beta)
        B_m, from the last estimate)."""
        if not self.lagged:
            raise ValueError("burner_fuel() is the lagged filter's (fuel_lag_s > 0)")
        return float(self._am * self.z[self._ks] + (1.0 - self.z[-1]) * self._bm)

    def predict_outputs(self, u_prev: float | Array, out: Array, run: int | None = None
                        ) -> Array:
        """The outputs this tick's prediction expects (deviation in this tick's frame), from
        the last estimate and u[k-1]: what stands in for a sample that cannot be used
        (``run``: that run of a batch only, ``u_prev`` and ``out`` its own)."""
        n = self.n
        sc = self.schedule
        z = self.z if run is None else self.z[run]
        x = z[..., :n] + sc.dx0 if sc is not None else z[..., :n].copy()
        beta = z[..., -1:]
        phi = (sc.Phi if sc is not None else
               self._phi[..., :n, :n] if run is None else self._phi[run, :n, :n])
        gamma, d, u0 = (sc.Gamma, sc.D, sc.u0) if sc is not None else (self._gamma, self._d,
                                                                         self.u0)
        if self.lagged:  # the burner fuel of the lag's state (u_prev is not used)
            u_eff = self.burner_fuel()
            du_eff = np.array([u_eff - u0])
        else:
            u = np.asarray(u_prev, dtype=float)[..., None]
            du_eff = u - u0 - beta * u
            u_eff = (1.0 - float(beta[0])) * float(u_prev) if sc is not None else 0.0
        x_pred = np.matvec(phi, x) + gamma * du_eff
        if sc is not None:
            x_pred += sc.offset(x, u_eff, x_pred, self._d_off)
        cz = self._cz if run is None else self._cz[run]
        np.matvec(cz[..., :, :n], x_pred, out=out)
        out += d * du_eff
        return out

    def resync_fuel(self, u: float) -> None:
        """The fuel lag's state at the steady state of valve position ``u`` (absolute, g/s)
        less the estimated loss, with its initial covariance: after a gap in the samples the filter's valve history is
        seconds old (:meth:`ecu.core.EcuCore.resync`; before :meth:`fuel_input`). No lag: no-op."""
        if not self.lagged:
            return
        ls = slice(self._ks, self._km + 1)
        self._fuel.reset(u)
        self.z[ls] = (1.0 - self.z[-1]) * u  # the lag's state is of the fuel after the loss
        self.P[ls, :] = 0.0
        self.P[:, ls] = 0.0
        self.P[ls, ls] = self._p_lag

    def resync(self, x: Array) -> None:
        """Re-initialise the state deviation to ``x`` (n,), in the frame of the last tick (the
        step moves it into this tick's), with its initial covariance and no correlation with
        the rest; beta and component health keep their estimates and variances
        (:meth:`ecu.core.EcuCore.resync`). One run only."""
        if self.batch is not None:
            raise ValueError("resync is one run's: ActuatorFD(batch=None)")
        n = self.n
        self.z[:n] = x
        self.P[:n, :] = 0.0
        self.P[:, :n] = 0.0
        self.P[:n, :n] = self._q[:n, :n] * 10.0

    def reset_beta(self, runs: Array | None = None) -> None:
        """Re-arm after a transient that was not an actuator fault: beta_hat back to the
        baseline (0 without one); ``runs``: of these runs of a batch only (bool (N,))."""
        sel = ... if runs is None else runs
        self.z[sel, -1] = self.beta_ref if np.ndim(self.beta_ref) == 0 else self.beta_ref[sel]
        self.P[sel, -1, :-1] = 0.0
        self.P[sel, :-1, -1] = 0.0
        if runs is None:
            self._ring[:] = 0.0
        else:
            self._ring[:, runs] = 0.0
