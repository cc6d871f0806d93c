"""Sensor FD with a robust KF and the GLR (paper Eq. 41-56), with an actuator hypothesis.

Robust KF (Eq. 41-47) on the state-deviation model, driven by the effective fuel the ECU
believes in ((1 - beta_acc) u, beta_acc the accommodated actuator loss, 0 when none)::

    P- = Phi P Phi^T + Q,   x- = Phi x + Gamma du,   eps = y - C x- - D du_prev
    S_k = max(floor, (eps^T R^-1 eps - tr(C P- C^T R^-1)) / p)     (Eq. 44, whitened, see docs)
          only when eps^T (C P- C^T + R)^-1 eps exceeds its chi2_p(0.999) gate, else 1
    P_y = C P- C^T + M + S_k R,  K = P- C^T P_y^-1,  x = x- + K eps,  P = (I - K C) P-

M (``model_cov``, our addition, envelope with component health): the on-board model's own
uncertainty on the outputs this tick -- the learned health's in the directions steady running
cannot tell apart, seen off the operating line (ecu/core.py ``_health_cov``); 0 otherwise.

GLR (Eq. 49-56): for each hypothesis h and each hypothesised onset t in the moving window
[k - L, k] the fault signatures are propagated with the filter's own gain K_k::

    sensor i:  G_k(t) = f_i - C Phi J_{k-1}(t),   J_k(t) = Phi J_{k-1}(t) + K_k G_k(t)
               f_i = y0_i e_i  (a bias of one unit of "fraction of nominal")
    actuator:  nu_k = Phi nu_{k-1} - Gamma u_{k-1} (true-state signature of a unit beta step)
               G_k = C (nu_k - Phi J_{k-1}) - D u_{k-1},  J_k = Phi J_{k-1} + K_k G_k

with a(t) = sum G^T V^-1 G, b(t) = sum G^T V^-1 eps, l(t) = b^2 / a (Eq. 49-51), where
V = C P- C^T + M + R is the innovation covariance of the *nominal* filter (S_k = 1): under H0 that
is the innovation's covariance, so l is chi2(1); normalising by the robust P_y (S_k R) would
divide the fault out of its own test statistic (docs/fd.md).
mu_hat = b / a at k_hat = argmax_t l(t) (Eq. 55-56). The actuator hypothesis is our addition:
without it, the first ticks of an actuator fault look like sensor biases to a bank that knows
only sensors (Assumption 1 lets either occur; the bank must tell them apart).

Detect-estimate-compensate (Willsky-Jones): once the supervisor confirms sensor i, the estimate
is accepted (mu_acc[i] += mu_hat), the filter state is corrected by -mu_hat J_k(k_hat), the
measurement fed to the filter is y - mu_acc * y0 from then on and the window restarts. The
reported bias estimate is mu_acc (fractions of nominal), which also follows later changes
(e.g. 2 % -> 1 %) and clearing (-> 0) as new accepted increments.

The innovation statistic of Eq. 48, e = sum_{j=k-L..k} eps_j^T P_y,j^-1 eps_j, is kept too.

Refinement (our addition, envelope mode): an accepted estimate is the best of a window of L + 1
ticks only. After acceptance the bank keeps, per isolated sensor, one more onset that never
expires -- the acceptance tick -- with the same recursions (signature J_r, sums a_r, b_r); the
residual bias delta = b_r / a_r is the least-squares estimate over every tick since, so the
estimate mu_acc + delta keeps converging (as 1/sqrt(ticks)) instead of staying at the window's
first guess. A new acceptance on that sensor restarts it.

With an envelope schedule (:mod:`ecu.schedule`) both take each tick's matrices from it; the
robust KF moves its estimate into the tick's frame and predicts with the on-board model (hybrid
KF); the signatures are deviations and need no moving.

One run or a batch: with ``batch=N`` every state, covariance, signature and statistic carries
a leading axis of N independent runs, the data-dependent branches (the gate of S_k, a restart,
a refinement) are masks over the runs, and each run sees the arithmetic it would see alone
(:mod:`ecu.fd.linalg`). The envelope schedule is one run's (batch None only).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ecu.fd.linalg import inv, mm, mv, tr
from ecu.schedule import DesignSchedule
from turbojet_shared.model import DiscreteModel

__all__ = ["HYPOTHESES", "GLRBank", "RobustKF"]

Array = NDArray[np.float64]
#: Hypothesis order of the bank: 0 = actuator, 1..5 = sensors RPM..T4.
HYPOTHESES = ("actuator", "RPM", "P2", "T2", "P4", "T4")


class RobustKF:
    """Robust KF of Eq. 41-47 with the adaptive innovation-covariance scale S_k."""

    def __init__(
        self, model: DiscreteModel, q_x: Array, r: Array, *, scale_floor: float, gate: float,
        schedule: DesignSchedule | None = None, batch: int | None = None,
    ) -> None:
        self.model = model
        self.schedule = schedule if schedule is not None and schedule.scheduled else None
        if batch is not None and self.schedule is not None:
            raise ValueError("the envelope schedule is one run's: RobustKF(batch=None)")
        self.batch = batch
        lead = () if batch is None else (batch,)
        self.n, self.p = model.n, model.p
        self._phi, self._gamma = model.Phi, model.Gamma[:, 0].copy()
        self._c, self._d = model.C, model.D[:, 0].copy()
        self._q, self._r = q_x, r
        self._r_inv = np.linalg.inv(r)
        self.floor = scale_floor
        self.gate = gate
        self.x = np.zeros((*lead, self.n))
        self.P = np.zeros((*lead, self.n, self.n))
        self.P[...] = q_x * 10.0
        self.eps = np.zeros((*lead, self.p))
        self.py_inv = np.zeros((*lead, self.p, self.p))
        self.py_inv[...] = np.linalg.inv(r)
        self.v_inv = self.py_inv.copy()  # nominal innovation covariance, inverted
        self.K = np.zeros((*lead, self.n, self.p))
        self.scale = 1.0 if batch is None else np.ones(lead)
        self.nis = 0.0 if batch is None else np.zeros(lead)  # eps^T V^-1 eps
        self._eye = np.eye(self.n)
        self._d_off = np.zeros(self.n)
        #: the on-board model's own uncertainty on the outputs this tick (p x p, added to V
        #: and P_y): the component-health estimate's covariance seen through the prediction's
        #: sensitivity at its speed and fuel (ecu/core.py sets it; zero without health)
        self.model_cov = np.zeros((*lead, self.p, self.p))
        if self.schedule is not None:
            sc = self.schedule
            self._phi, self._gamma, self._d = sc.Phi, sc.Gamma, sc.D
        n, p = self.n, self.p  # work arrays of step(): nothing allocated per tick but solves
        self._a = np.zeros((*lead, n, n))
        self._pp = np.zeros((*lead, n, n))
        self._xp = np.zeros((*lead, n))
        self._tn = np.zeros((*lead, n))
        self._tp = np.zeros((*lead, p))
        self._cp = np.zeros((*lead, p, n))
        self._cpc = np.zeros((*lead, p, p))
        self._pct = np.zeros((*lead, n, p))
        self._ikc = np.zeros((*lead, n, n))

    def set_r_diagonal(self, idx: Array, values: Array) -> None:
        """Measurement variances of channels ``idx`` (R diagonal, one run): R is shared with
        the actuator filter; its inverse here follows."""
        self._r[idx, idx] = values
        self._r_inv[idx, idx] = 1.0 / np.asarray(values)

    def resync(self, x: Array) -> None:
        """Re-initialise the estimate to ``x`` (n,), in the last tick's frame, with the initial
        covariance and the nominal innovation scale (:meth:`ecu.core.EcuCore.resync`)."""
        if self.batch is not None:
            raise ValueError("resync is one run's: RobustKF(batch=None)")
        self.x[:] = x
        self.P[...] = self._q * 10.0
        self.scale = 1.0

    def step(self, y_dev: Array, du_prev: float | Array) -> None:
        """y_dev = y[k] - y0 - accepted biases; du_prev = effective fuel deviation over [k-1,k).

        (Products into preallocated arrays and LAPACK directly, :mod:`ecu.fd.linalg`: on these
        7 x 7 matrices the cost is the call overhead.)"""
        sc = self.schedule
        phi, c = self._phi, self._c
        if sc is not None:
            self.x += sc.dx0
        du = np.asarray(du_prev, dtype=float)[..., None]
        pp = self._pp
        mm(phi, self.P, out=self._a)  # Eq. 41
        mm(self._a, phi.T, out=pp)
        np.add(pp, self._q, out=pp)
        xp = self._xp
        mv(phi, self.x, out=xp)  # Eq. 42
        np.multiply(self._gamma, du, out=self._tn)
        np.add(xp, self._tn, out=xp)
        if sc is not None:  # the on-board model's prediction (hybrid KF)
            xp += sc.offset(self.x, float(du_prev) + sc.u0, xp, self._d_off)
        eps = self.eps  # Eq. 43
        mv(c, xp, out=eps)
        np.subtract(y_dev, eps, out=eps)
        np.multiply(self._d, du, out=self._tp)
        np.subtract(eps, self._tp, out=eps)
        cpc = self._cpc
        mm(c, pp, out=self._cp)
        mm(self._cp, c.T, out=cpc)
        np.add(cpc, self.model_cov, out=cpc)
        self.v_inv = inv(cpc + self._r)
        # Eq. 44, whitened so that RPM (rpm^2) does not drown the other channels; gated so that
        # the gain drops below the nominal filter's only for an innovation H0 cannot explain
        if self.batch is None:
            self.nis = float(eps @ self.v_inv @ eps)
            self.scale = 1.0
            if self.nis > self.gate:
                sk = (eps @ self._r_inv @ eps - np.trace(cpc @ self._r_inv)) / self.p
                self.scale = max(self.floor, float(sk))
            # Eq. 45; with S_k = 1 (almost every tick) P_y is the nominal V, already inverted
            if self.scale == 1.0:
                self.py_inv = self.v_inv
            else:
                self.py_inv = inv(cpc + self.scale * self._r)
        else:
            self.nis = np.einsum("np,npq,nq->n", eps, self.v_inv, eps)
            gated = self.nis > self.gate
            self.scale = np.ones(self.batch)
            self.py_inv = self.v_inv
            if gated.any():  # the same arithmetic for the gated runs only
                e, cg = eps[gated], cpc[gated]
                sk = (np.einsum("np,pq,nq->n", e, self._r_inv, e)
                      - np.einsum("npq,qp->n", cg, self._r_inv)) / self.p
                self.scale[gated] = np.maximum(self.floor, sk)
                scaled = self.scale != 1.0
                if scaled.any():
                    self.py_inv = self.v_inv.copy()
                    self.py_inv[scaled] = inv(cpc[scaled]
                                              + self.scale[scaled, None, None] * self._r)
        mm(pp, c.T, out=self._pct)
        mm(self._pct, self.py_inv, out=self.K)
        mv(self.K, eps, out=self._tn)  # Eq. 46
        np.add(xp, self._tn, out=self.x)
        mm(self.K, c, out=self._ikc)  # Eq. 47
        np.subtract(self._eye, self._ikc, out=self._ikc)
        mm(self._ikc, pp, out=self.P)
        np.add(self.P, tr(self.P), out=self._a)
        np.multiply(self._a, 0.5, out=self.P)


class GLRBank:
    """GLR over a moving window of hypothesised onsets for the actuator and each sensor."""

    def __init__(self, model: DiscreteModel, window: int,
                 schedule: DesignSchedule | None = None, batch: int | None = None) -> None:
        self.schedule = schedule if schedule is not None and schedule.scheduled else None
        if batch is not None and self.schedule is not None:
            raise ValueError("the envelope schedule is one run's: GLRBank(batch=None)")
        self.batch = batch
        lead = () if batch is None else (batch,)
        self._lead = lead
        self.L = window
        self.H = len(HYPOTHESES)
        self.n, self.p = model.n, model.p
        self._phi = model.Phi
        self._cphi = model.C @ model.Phi
        self._c = model.C
        self._gamma = model.Gamma[:, 0].copy()
        self._d = model.D[:, 0].copy()
        slots = window + 1
        # signatures: f (H, p) constant part of G for sensors
        self._f = np.zeros((self.H, self.p))
        for i in range(self.p):
            self._f[i + 1, i] = model.y0[i]
        self.J = np.zeros((*lead, self.H, slots, self.n))
        self.nu = np.zeros((*lead, slots, self.n))  # actuator true-state signature
        self.a = np.zeros((*lead, self.H, slots))
        self.b = np.zeros((*lead, self.H, slots))
        self.age = np.full((*lead, slots), -1)  # ticks since onset; -1 = slot unused
        self._next = 0
        self.ratio = np.zeros((*lead, self.H))  # l_h = max_t b^2/a
        self.mu = np.zeros((*lead, self.H))  # mu_hat at the best onset
        self.best_slot = np.zeros((*lead, self.H), dtype=int)
        self._e_ring = np.zeros((slots, *lead))
        self._e_i = 0
        self.e_stat = 0.0 if batch is None else np.zeros(lead)  # Eq. 48
        # refinement onsets, one per sensor (see the module docstring)
        self.refining = np.zeros((*lead, self.p), dtype=bool)
        self._jr = np.zeros((*lead, self.p, self.n))
        self._ar = np.zeros((*lead, self.p))
        self._br = np.zeros((*lead, self.p))
        #: the refinement's evidence is not summed while True (its signature runs on): ticks
        #: that are no evidence about a bias (the core's actuator transients; a batch: all
        #: its runs at once)
        self.refine_paused = False
        self._dar = np.zeros((*lead, self.p))  # the last tick's terms of a_r, b_r
        self._dbr = np.zeros((*lead, self.p))
        self._gr = np.zeros((*lead, self.p, self.p))
        self._fr = self._f[1:].copy()  # (p, p): unit bias of sensor i on the outputs
        if self.schedule is not None:
            sc = self.schedule
            self._phi, self._gamma, self._d = sc.Phi, sc.Gamma, sc.D
            self._cphi = sc.Phi[sc.sel].copy()
        # work arrays of step() (2-D views of the (H, slots, .) stacks for single BLAS calls)
        H, n, p = self.H, self.n, self.p
        self._g = np.zeros((*lead, H, slots, p))
        self._gp = np.zeros((*lead, H, slots, p))
        self._jn = np.zeros((*lead, H, slots, n))
        self._kg = np.zeros((*lead, H, slots, n))
        self._nu_n = np.zeros((*lead, slots, n))
        self._gs = np.zeros((*lead, slots, p))
        self._da = np.zeros((*lead, H, slots))
        self._db = np.zeros((*lead, H, slots))
        self._bb = np.zeros((*lead, H, slots))
        self._l = np.zeros((*lead, H, slots))
        self._tn = np.zeros((*lead, n))
        self._tp = np.zeros((*lead, p))
        # fancy indices of "each run's, each hypothesis's best slot"
        self._ix = ((np.arange(H),) if batch is None
                    else (np.arange(batch)[:, None], np.arange(H)[None, :]))

    def restart(self, runs: Array | None = None) -> None:
        """Forget every hypothesised onset (after a compensation); ``runs``: of these runs of a
        batch only (bool (N,))."""
        sel = ... if runs is None else runs
        self.J[sel] = 0.0
        self.nu[sel] = 0.0
        self.a[sel] = 0.0
        self.b[sel] = 0.0
        self.age[sel] = -1
        self.ratio[sel] = 0.0
        self.mu[sel] = 0.0

    def step(self, kf: RobustKF, u_prev: float | Array) -> None:
        """Update every hypothesis with the filter's innovation, gain and P_y of this tick.

        Every (hypothesis, onset) pair is updated at once through 2-D views of the stacks (one
        BLAS call each, per run); the masks of unused onset slots are applied only while some
        window is still filling (after L ticks every slot is in use)."""
        if self.schedule is not None:
            np.take(self._phi, self.schedule.sel, axis=0, out=self._cphi)
        n, p, lead = self.n, self.p, self._lead
        s = self._next
        self._next = (s + 1) % (self.L + 1)
        J, g, gp = self.J, self._g, self._gp
        J[..., :, s, :] = 0.0
        self.nu[..., s, :] = 0.0
        self.a[..., :, s] = 0.0
        self.b[..., :, s] = 0.0
        self.age[..., s] = 0
        used = self.age >= 0
        filling = not used.all()
        # actuator: true-state signature of a unit beta step
        u = np.asarray(u_prev, dtype=float)[..., None]
        np.multiply(self._gamma, u, out=self._tn)
        mm(self.nu, self._phi.T, out=self._nu_n)
        np.subtract(self._nu_n, self._tn[..., None, :], out=self._nu_n)
        if filling:
            np.copyto(self.nu, self._nu_n, where=used[..., None])
        else:
            self.nu, self._nu_n = self._nu_n, self.nu
        # G (H, slots, p) = f - C Phi J_prev  (+ actuator: C nu - D u_prev)
        g2 = g.reshape(*lead, -1, p)
        j2 = J.reshape(*lead, -1, n)
        mm(j2, self._cphi.T, out=g2)
        np.subtract(self._f[:, None, :], g, out=g)
        mm(self.nu, self._c.T, out=self._gs)
        np.multiply(self._d, u, out=self._tp)
        np.subtract(self._gs, self._tp[..., None, :], out=self._gs)
        g0 = g[..., 0, :, :]
        np.add(g0, self._gs, out=g0)
        if filling:
            g *= used[..., None, :, None]
        gp2 = gp.reshape(*lead, -1, p)
        mm(g2, kf.v_inv, out=gp2)
        np.einsum("...hsp,...hsp->...hs", gp, g, out=self._da)
        np.add(self.a, self._da, out=self.a)
        mv(gp2, kf.eps, out=self._db.reshape(*lead, -1))
        np.add(self.b, self._db, out=self.b)
        mm(j2, self._phi.T, out=self._jn.reshape(*lead, -1, n))
        mm(g2, tr(kf.K), out=self._kg.reshape(*lead, -1, n))
        np.add(self._jn, self._kg, out=J)
        if filling:
            self.age += used
        else:
            self.age += 1
        l_all = self._l
        np.multiply(self.b, self.b, out=self._bb)
        l_all.fill(0.0)
        np.divide(self._bb, self.a, out=l_all, where=self.a > 0)
        self.best_slot = l_all.argmax(axis=-1)
        best = (*self._ix, self.best_slot)
        self.ratio = l_all[best]
        a_best = self.a[best]
        self.mu = np.where(a_best > 0, self.b[best] / np.maximum(a_best, 1e-300), 0.0)
        self._e_ring[self._e_i] = kf.nis
        self._e_i = (self._e_i + 1) % (self.L + 1)
        if self.batch is None:
            self.e_stat = float(self._e_ring.sum())
        else:
            np.sum(self._e_ring, axis=0, out=self.e_stat)
        if self.refining.any():
            # G_r = f_i - C Phi J_r;  a_r += G V^-1 G;  b_r += G V^-1 eps;  J_r = Phi J_r + K G
            np.subtract(self._fr, self._jr @ self._cphi.T, out=self._gr)
            self._gr[~self.refining] = 0.0
            gv = self._gr @ kf.v_inv
            if self.refine_paused:
                self._dar.fill(0.0)
                self._dbr.fill(0.0)
            else:
                np.einsum("...ip,...ip->...i", gv, self._gr, out=self._dar)
                self._dbr[...] = gv @ kf.eps if self.batch is None else np.matvec(gv, kf.eps)
                self._ar += self._dar
                self._br += self._dbr
            self._jr = self._jr @ self._phi.T + self._gr @ tr(kf.K)

    def start_refinement(self, i: int, runs: Array | None = None) -> None:
        """Sensor i's estimate was just accepted: refine it from this tick on."""
        sel = ... if runs is None else runs
        self.refining[sel, i] = True
        self._jr[sel, i] = 0.0
        self._ar[sel, i] = 0.0
        self._br[sel, i] = 0.0
        self._dar[sel, i] = 0.0
        self._dbr[sel, i] = 0.0

    def unrefine_last_tick(self) -> None:
        """Take the last step's evidence out of the refinement sums again (its signature
        stays propagated): that tick turned out to be no evidence about a bias."""
        self._ar -= self._dar
        self._br -= self._dbr
        self._dar.fill(0.0)
        self._dbr.fill(0.0)

    def stop_refinement(self, i: int, runs: Array | None = None) -> None:
        sel = ... if runs is None else runs
        self.refining[sel, i] = False
        self._dar[sel, i] = 0.0
        self._dbr[sel, i] = 0.0

    def residual(self, out: Array) -> Array:
        """delta_i = b_r / a_r per refining sensor (0 elsewhere), fractions of nominal."""
        np.divide(self._br, self._ar, out=out, where=self._ar > 0)
        out[~(self.refining & (self._ar > 0))] = 0.0
        return out

    def state_signature(self, h: int | Array) -> Array:
        """J_k(k_hat) of hypothesis h: the filter state's response to a unit fault (a batch:
        ``h`` per run, (N,), and the signatures (N, n))."""
        if self.batch is None:
            return self.J[h, self.best_slot[h]]
        r = np.arange(self.batch)
        return self.J[r, h, self.best_slot[r, h]]
