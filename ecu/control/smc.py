"""Integral sliding-mode controller with actuator-fault reconfiguration (Han 2023, Eq. 28-37).

Everything below is the discrete-time form of paper Sec. 3.1.2 / Appendix A-B, with q = m = 1
(one integrated output, RPM, and one input, fuel). docs/ftc.md maps each line to the paper.

Augmented discrete system (Eq. 28-29)
-------------------------------------
The paper writes ``A~ = [[0, -C_d], [0, Phi]]``, which mixes the continuous integrator
``de_r/dt = y_r - C_d x`` with the discrete plant. We use the consistent forward-Euler sampling
of the integrator (the error is sampled and held at Ts, like every other ECU signal)::

    e_r[k+1] = e_r[k] + Ts (y_r[k] - C_d x[k])            C_d = [1 0 ... 0]
    x[k+1]   = Phi x[k] + Gamma du[k]

    x~ = [e_r; x],   A~ = [[I_q, -Ts C_d], [0, Phi]],   B~ = [B~_r  B~_u] = [[Ts I_q, 0], [0, Gamma]]

``y_r`` is the reference *deviation* rpm_ref - x0[RPM]; in the ECU the sampled error
``y_r[k] - C_d x[k]`` is formed from the measured (or, when the RPM sensor is faulty,
reconstructed) RPM passed to :meth:`IntegralSMC.update`, not from the estimate x_hat.

Regular form (Eq. 30-31)
------------------------
``scipy.linalg.qr(B~)`` of the full (n+q) x (q+m) input matrix gives Q with Q^T B~ upper
triangular: row 0 of Q^T is +-e_r, row 1 is Gamma/|Gamma| (up to sign). ``T_r`` is Q^T with the
input row(s) moved last and signs fixed so that e_r keeps its sign and B2 > 0. Then
``T_r B~_u = [0; B2]`` and ``T_r B~_r = [B_r; 0]`` with ``B_r = [Ts I_q; 0]`` (the paper's
``[I_q 0]^T`` times Ts): the reference only drives x~1, as in Eq. 30.

Sliding surface (Eq. 32, Appendix A)
------------------------------------
``sigma = S x~ = S1 x~1 + x~2`` (S2 = I), surface ``sigma - S_r y_r = 0``. S1 minimises
``sum x~^T Q x~`` with x~2 treated as the input of x~1[k+1] = A~11 x~1 + A~12 x~2. Q (original
coordinates) = diag(q_integral, q_rpm, q_other, ..., q_other). With ``T_r Q T_r^T`` partitioned,
``A^ = A~11 - A~12 Q22^-1 Q21``, ``Q^ = Q11 - Q12 Q22^-1 Q21`` and P1 from the discrete algebraic
Riccati equation (the fixed point of Appendix A's recursion, ``scipy.linalg.solve_discrete_are``)::

    L  = (Q22 + A~12^T P1 A~12)^-1 A~12^T P1 A^,      S1 = L + Q22^-1 Q21

(the discrete counterpart of the paper's continuous ``S1 = Q22^-1 (A~12^T P1 + Q21)``). Then
``A-11 = A~11 - A~12 S1 = A^ - A~12 L`` is Schur stable; the design raises if it is not.
``S_r`` is the paper's ``K_r^-1 B_r^T A-11^-1 B_r``-choice in discrete form: the set point on
the surface whose integral state is zero in steady state,
``e1^T (I - A-11)^-1 (A~12 S_r + B_r) = 0`` (the continuous A-11^-1 is replaced by -(I-A-11)^-1
Ts; ``SMCDesign.Sr_paper``). Used (``SMCDesign.Sr``): the same condition for the measured RPM
C_d x + D_d du that the integrator sees, S_r = S [0; x_ss] with x_ss the steady state at which the
sensor reads the reference (identical to Sr_paper when D = 0). So the reference is carried by the
feed-forward, the integrator only removes model error and faults.

Control law (Eq. 35-37)
-----------------------
Discrete reaching law replacing ``ds/dt = phi (s - S_r y_r)``::

    sigma[k+1] - S_r y_r = Phi_s (sigma[k] - S_r y_r),   Phi_s = exp(phi Ts) in [0, 1)

With the nominal ``Lambda0 = S B~_u = B2`` and ``Lambda^ = Lambda0 (1 - beta^)`` (Eq. 29: B^ uses
Gamma (1 - beta^))::

    v_L = -Lambda0^-1 [ (S A~ - Phi_s S) x~ + (S B~_r - (1 - Phi_s) S_r) y_r ]
    v_N = -rho Lambda0^-1 sat((sigma - S_r y_r) / delta)
    u   = (u0 + v_L + v_N) / (1 - beta^)        (absolute fuel, g/s)

The loss of effectiveness acts on the absolute fuel ((1 - beta) u, as in the plant), so the
reconfigured command divides the whole flow, not only the deviation; written as the paper's
u = u0 + u_L + u_N::

    u_L = Lambda^-1 Lambda0 v_L + beta^ u0 / (1 - beta^),      u_N = -rho Lambda^-1 sat(...)

The unit vector of Eq. 37 (scalar s: sign, P1 drops out) is replaced by the saturation
``sat(z) = clip(z, -1, 1)`` with boundary layer delta, so the fault-free command does not chatter.
Inside the layer the reaching pole becomes Phi_s - rho/delta; the constructor requires
rho/delta <= Phi_s when Phi_s > 0.05 (no sign-alternating quasi-sliding), else rho/delta <= 1.

Optional state-dependent switching gain (``kappa``, default 0 = the paper's constant rho). Eq. 37
leaves rho_k "a scalar function to be chosen"; with

    rho(sigma~) = rho + kappa (|sigma~| - delta)_+,       0 <= kappa <= Phi_s

the reaching law is unchanged inside the layer (noise) and, outside it, becomes
sigma~[k+1] = (Phi_s - kappa) sigma~ + (kappa delta - rho) sign(sigma~): with kappa = Phi_s a
large sigma~ (fault onset, wrong beta^, reference step) is brought to the layer edge in one tick.
docs/ftc.md compares both settings.

Integral state, limits and anti-windup
--------------------------------------
``update`` computes u[k] with e_r[k] and only then advances e_r[k+1] = e_r[k] + Ts (r - rpm_meas)
(the order of the augmented model). The command is clipped to [fuel.min, fuel.max] and to the slew
window last_u +- rate_max Ts. Conditional integration: if the command was clipped and the
integrator step would push the unclipped command further into the limit, e_r is frozen.
beta^ is clipped to [0, beta_max] (beta_max < 1) so Lambda^ is never singular.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from turbojet_shared.model import DiscreteModel

__all__ = ["IntegralSMC", "SMCDesign", "SMCDesignError", "design_smc"]

Array = NDArray[np.float64]


class SMCDesignError(ValueError):
    """The sliding-surface design failed (unstable reduced dynamics, bad parameters)."""


@dataclass(frozen=True)
class SMCDesign:
    """Everything computed once by :func:`design_smc` (discrete, q = m = 1)."""

    ts: float
    A_aug: Array  # A~, (n+1, n+1)
    Bu_aug: Array  # B~_u, (n+1, 1)
    Br_aug: Array  # B~_r, (n+1, 1)
    Tr: Array  # orthogonal, (n+1, n+1)
    A11: Array
    A12: Array
    A21: Array
    A22: Array
    B2: float  # T_r B~_u = [0; B2]
    Br: Array  # T_r B~_r = [Br; 0], Br (n, 1)
    Q: Array  # cost weight in original augmented coordinates
    P1_riccati: Array  # DARE solution of Appendix A
    S1: Array  # (1, n)
    S: Array  # (1, n+1) = [S1 1] T_r
    Sr: float  # used (steady state with the sensor feed-through D)
    Sr_paper: float  # Appendix A form on Eq. 28 (D ignored)
    Abar11: Array  # A~11 - A~12 S1
    phi_s: float  # discrete reaching pole
    phi: float  # continuous reaching rate (rad/s), phi_s = exp(phi ts)
    lambda0: float  # S B~_u = B2 (fault free)

    @property
    def n_aug(self) -> int:
        return self.A_aug.shape[0]


def _regular_form(B_full: Array, q: int, m: int) -> Array:
    """T_r from QR of B~ = [B~_r B~_u]; input rows last, e_r and B2 signs kept positive."""
    Qm, _ = sla.qr(B_full)
    T = Qm.T.copy()
    N = T.shape[0]
    order = list(range(q)) + list(range(q + m, N)) + list(range(q, q + m))
    T = T[order]
    Br = T @ B_full[:, :q]
    Bu = T @ B_full[:, q:]
    for i in range(q):
        if Br[i, i] < 0.0:
            T[i] *= -1.0
    for j in range(m):
        if Bu[N - m + j, j] < 0.0:
            T[N - m + j] *= -1.0
    return T


def design_smc(
    model: DiscreteModel,
    *,
    phi: float,
    q_integral: float,
    q_rpm: float,
    q_other: float = 1e-6,
) -> SMCDesign:
    """Sliding surface and reaching dynamics (Eq. 28-34, Appendix A), see module docstring.

    Parameters
    ----------
    phi:
        Continuous reaching rate of sigma - S_r y_r in rad/s (< 0); Phi_s = exp(phi Ts).
    q_integral, q_rpm, q_other:
        Diagonal of Q in [e_r, RPM, P2, T2, P3, T3, P4, T4] coordinates (e_r in rpm s).
    """
    if not (phi < 0.0 and math.isfinite(phi)):
        raise SMCDesignError(f"phi must be a finite negative rate in rad/s, got {phi}")
    for name, v in (("q_integral", q_integral), ("q_rpm", q_rpm), ("q_other", q_other)):
        if not v > 0.0:
            raise SMCDesignError(f"{name} must be positive (Q > 0), got {v}")
    n, ts = model.n, model.ts
    q = m = 1
    Cd = np.zeros((q, n))
    Cd[0, 0] = 1.0
    A_aug = np.block([[np.eye(q), -ts * Cd], [np.zeros((n, q)), model.Phi]])
    Bu_aug = np.vstack([np.zeros((q, m)), model.Gamma])
    Br_aug = np.vstack([ts * np.eye(q), np.zeros((n, q))])
    Tr = _regular_form(np.hstack([Br_aug, Bu_aug]), q, m)
    N = n + q
    k = N - m  # dim of x~1 (= n for q = m)
    Ar = Tr @ A_aug @ Tr.T
    A11, A12, A21, A22 = Ar[:k, :k], Ar[:k, k:], Ar[k:, :k], Ar[k:, k:]
    Bur, Brr = Tr @ Bu_aug, Tr @ Br_aug
    if np.abs(Bur[:k]).max() > 1e-9 * np.abs(Bur).max() or np.abs(Brr[k:]).max() > 1e-12:
        raise SMCDesignError("regular form failed: T_r B~ is not [0; B2] / [B_r; 0]")
    B2 = float(Bur[k, 0])
    Br = Brr[:k]

    Qd = np.diag([q_integral, q_rpm] + [q_other] * (n - 1))
    Qr = Tr @ Qd @ Tr.T
    Q11, Q12, Q21, Q22 = Qr[:k, :k], Qr[:k, k:], Qr[k:, :k], Qr[k:, k:]
    Q22_inv_Q21 = np.linalg.solve(Q22, Q21)
    A_hat = A11 - A12 @ Q22_inv_Q21
    Q_hat = Q11 - Q12 @ Q22_inv_Q21
    Q_hat = 0.5 * (Q_hat + Q_hat.T)
    # Eq. 32 remark: (A~11, A~12) must be stabilisable (PBH rank test on |z| >= 1 only; the fast
    # plant modes are stable and need not be controllable)
    for z in np.linalg.eigvals(A11):
        if abs(z) >= 1.0 - 1e-9:
            pbh = np.hstack([z * np.eye(k) - A11, A12])
            if np.linalg.matrix_rank(pbh, tol=1e-9 * max(1.0, np.abs(pbh).max())) < k:
                raise SMCDesignError(f"(A~11, A~12) not stabilisable: mode z = {z:.6g}")
    try:
        P1 = sla.solve_discrete_are(A_hat, A12, Q_hat, Q22)
    except (np.linalg.LinAlgError, ValueError) as exc:  # pragma: no cover - data dependent
        raise SMCDesignError(f"Riccati equation of Appendix A has no stabilising solution: {exc}")
    L = np.linalg.solve(Q22 + A12.T @ P1 @ A12, A12.T @ P1 @ A_hat)
    S1 = L + Q22_inv_Q21
    Abar11 = A11 - A12 @ S1
    rad = float(np.abs(np.linalg.eigvals(Abar11)).max())
    if not rad < 1.0:
        raise SMCDesignError(f"reduced sliding dynamics A-11 unstable: spectral radius {rad:.6f}")
    S = np.hstack([S1, np.eye(m)]) @ Tr

    # S_r (Appendix A): the set point on the surface whose integral state is zero in steady
    # state. Paper form, discrete: e1^T (I - A-11)^-1 (A~12 S_r + B_r) = 0 (D ignored, Eq. 28).
    M = np.linalg.inv(np.eye(k) - Abar11)
    e1 = np.zeros((1, k))
    e1[0, 0] = 1.0
    Kr = (e1 @ M @ A12).item()
    if abs(Kr) < 1e-12:
        raise SMCDesignError("K_r is singular: the integral state cannot be set by the surface")
    Sr_paper = -(e1 @ M @ Br).item() / Kr
    # Used: the same condition with the measured RPM C_d x + D_d du (the integrator sees the
    # sensor, which has feed-through D): x_ss per unit reference, S_r = S [0; x_ss].
    # Equal to Sr_paper when D_d = 0 (tests/test_smc.py checks it).
    g_x = np.linalg.solve(np.eye(n) - model.Phi, model.Gamma)  # (n, 1) state per unit du
    dc_meas = (Cd @ g_x).item() + float(model.D[0, 0])
    x_ss = g_x / dc_meas
    Sr = (S[:, q:] @ x_ss).item()

    return SMCDesign(
        ts=ts, A_aug=A_aug, Bu_aug=Bu_aug, Br_aug=Br_aug, Tr=Tr,
        A11=A11, A12=A12, A21=A21, A22=A22, B2=B2, Br=Br, Q=Qd, P1_riccati=P1,
        S1=S1, S=S, Sr=Sr, Sr_paper=Sr_paper, Abar11=Abar11,
        phi_s=math.exp(phi * ts), phi=phi, lambda0=B2,
    )  # fmt: skip


#: Validated design values (docs/ftc.md, "Design values"). Integral pole ~ -sqrt(q_i/q_rpm) rad/s.
_DEFAULTS: dict[str, float] = {
    "phi": -45.0,
    "rho": 1.0,
    "boundary": 100.0,
    "q_integral": 1e-2,
    "q_rpm": 1e-2,
    "q_other": 1e-6,
    "beta_max": 0.8,
    "kappa": 0.0,
}


class IntegralSMC:
    """Integral SMC on RPM with reconfiguration by beta^ (see module docstring).

    ``IntegralSMC(model, config=None, **overrides)``: ``config`` is any object with some of the
    attributes phi, rho, boundary, q_integral, q_rpm, q_other, beta_max, kappa (e.g.
    :class:`ecu.config.SMCConfig`); keyword arguments override it; missing ones take the defaults
    of ``_DEFAULTS``.
    """

    def __init__(self, model: DiscreteModel, config: Any = None, **overrides: float) -> None:
        unknown = set(overrides) - set(_DEFAULTS)
        if unknown:
            raise TypeError(f"unknown SMC parameters: {sorted(unknown)}")
        p = dict(_DEFAULTS)
        if config is not None:
            for key in _DEFAULTS:
                if getattr(config, key, None) is not None:  # None: the default here
                    p[key] = float(getattr(config, key))
        p.update({k: float(v) for k, v in overrides.items()})
        if not 0.0 < p["beta_max"] < 1.0:
            raise SMCDesignError(f"beta_max must be in (0, 1), got {p['beta_max']}")
        if p["rho"] < 0.0 or not p["boundary"] > 0.0:
            raise SMCDesignError("rho must be >= 0 and boundary > 0")
        self.params = p
        self.model = model
        self.design = d = design_smc(
            model, phi=p["phi"], q_integral=p["q_integral"], q_rpm=p["q_rpm"], q_other=p["q_other"]
        )
        self.rho, self.delta, self.beta_max = p["rho"], p["boundary"], p["beta_max"]
        self.kappa = p["kappa"]
        if not 0.0 <= self.kappa <= d.phi_s + 1e-12:
            raise SMCDesignError(f"kappa must lie in [0, Phi_s = {d.phi_s:.4g}], got {self.kappa}")
        gain_in_layer = self.rho / self.delta
        limit = d.phi_s if d.phi_s > 0.05 else 1.0
        if gain_in_layer > limit + 1e-12:
            raise SMCDesignError(
                f"boundary layer too thin: rho/delta = {gain_in_layer:.4g} exceeds {limit:.4g}"
            )
        # per-tick constants (scalars and (n,) rows, no allocation in update)
        K = d.S @ d.A_aug - d.phi_s * d.S  # (1, n+1)
        self._k_er = float(K[0, 0])
        self._k_x = np.ascontiguousarray(K[0, 1:])
        self._k_r = float((d.S @ d.Br_aug)[0, 0] - (1.0 - d.phi_s) * d.Sr)
        self._s_er = float(d.S[0, 0])
        self._s_x = np.ascontiguousarray(d.S[0, 1:])
        self._lam0 = d.lambda0
        self._ts = d.ts
        self._x0_rpm = float(model.x0[0])
        self._u0 = float(model.u0)
        self._umin, self._umax = float(model.fuel.min), float(model.fuel.max)
        self._du_max = float(model.fuel.rate_max) * d.ts
        # state
        self.e_r = 0.0
        self.last_u = self._u0
        self.s = 0.0  # sigma = S x~
        self.s_tilde = 0.0  # sigma - S_r y_r
        self.u_l = 0.0
        self.u_n = 0.0
        self.beta_hat = 0.0
        self.saturated = False
        self.integrating = True
        self.demand = self._u0  # the command before the limits

    # -- properties ------------------------------------------------------------------------
    @property
    def phi_s(self) -> float:
        return self.design.phi_s

    def lambda_hat(self, beta_hat: float = 0.0) -> float:
        """Lambda^ = S B^_2 = Lambda0 (1 - beta^) with beta^ clipped to [0, beta_max]."""
        return self._lam0 * (1.0 - self._clip_beta(beta_hat))

    def _clip_beta(self, beta_hat: float) -> float:
        b = float(beta_hat)
        if math.isnan(b):  # no usable estimate: no reconfiguration
            return 0.0
        return min(max(b, 0.0), self.beta_max)

    # -- run-time --------------------------------------------------------------------------
    def reset(
        self, u: float | None = None, *, x_hat: Array | None = None, rpm_ref: float | None = None,
        beta_hat: float = 0.0,
    ) -> None:  # fmt: skip
        """Bumpless start: set e_r so that the next command with ``x_hat``/``rpm_ref`` is ``u``.

        Defaults: u = u0, x_hat = 0, rpm_ref = x0[RPM] -> e_r = 0 (the operating point).
        """
        target = self._u0 if u is None else float(u)
        target = min(max(target, self._umin), self._umax)
        self.last_u = target
        self.s = self.s_tilde = self.u_l = self.u_n = 0.0
        self.saturated, self.integrating = False, True
        self.e_r = 0.0
        if u is None and x_hat is None and rpm_ref is None:
            return
        xh = np.zeros(self.model.n) if x_hat is None else np.asarray(x_hat, dtype=float)
        r = 0.0 if rpm_ref is None else float(rpm_ref) - self._x0_rpm
        b = self._clip_beta(beta_hat)
        # (1 - b) u = u0 + v_L(e_r) + v_N(sigma~(e_r)) is piecewise linear and monotone in e_r:
        # Newton with the exact local slope lands on the right piece in a few steps.
        xs, xk = float(self._s_x @ xh), float(self._k_x @ xh)
        v_target = (1.0 - b) * target - self._u0
        e_r = 0.0
        for _ in range(20):
            st = self._s_er * e_r + xs - self.design.Sr * r
            v = -(self._k_er * e_r + xk + self._k_r * r) / self._lam0 + self._v_n(st)
            slope = -self._k_er / self._lam0
            if abs(st) < self.delta:
                slope -= self.rho / (self.delta * self._lam0) * self._s_er
            elif self.kappa > 0.0:
                slope -= self.kappa / self._lam0 * self._s_er
            if abs(v - v_target) <= 1e-12 * max(1.0, abs(v_target)):
                break
            e_r += (v_target - v) / slope
        self.e_r = e_r

    def _v_n(self, st: float) -> float:
        """Nominal-gain switching part: -rho(st) / Lambda0 * sat(st / delta) (see module doc)."""
        v = -self.rho / self._lam0 * min(max(st / self.delta, -1.0), 1.0)
        if self.kappa > 0.0 and abs(st) > self.delta:
            v -= self.kappa / self._lam0 * (st - math.copysign(self.delta, st))
        return v

    def update(self, x_hat: Array, rpm_meas: float, rpm_ref: float, beta_hat: float = 0.0,
               bounds: tuple[float, float] | None = None) -> float:
        """One control period; returns the absolute fuel command in g/s (within the limits).

        Parameters
        ----------
        x_hat:
            State-deviation estimate (7,) from the Kalman filter (x[k|k]).
        rpm_meas:
            Absolute RPM used by the integrator (the reconstructed RPM if the sensor is faulty).
        rpm_ref:
            Absolute RPM reference.
        beta_hat:
            Estimated loss of effectiveness; clipped to [0, beta_max].
        bounds:
            (lo, hi) of the protection's min-max selection (ecu/protection.py), applied with
            the metering range and the slew window; the integrator freezes against whichever
            holds the command (anti-windup consistent with the selection).
        """
        b = self._clip_beta(beta_hat)
        self.beta_hat = b
        r = float(rpm_ref) - self._x0_rpm
        xs = float(self._s_x @ x_hat)
        xk = float(self._k_x @ x_hat)
        sigma = self._s_er * self.e_r + xs
        st = sigma - self.design.Sr * r
        v_l = -(self._k_er * self.e_r + xk + self._k_r * r) / self._lam0
        v_n = self._v_n(st)
        g = 1.0 - b
        u = (self._u0 + v_l + v_n) / g
        self.s, self.s_tilde = sigma, st
        self.u_l = (v_l + b * self._u0) / g
        self.u_n = v_n / g
        self.demand = u
        if not math.isfinite(u):  # non-finite estimate in: hold the last command, no integration
            self.saturated, self.integrating = True, False
            return self.last_u
        lo = max(self._umin, self.last_u - self._du_max)
        hi = min(self._umax, self.last_u + self._du_max)
        if bounds is not None:
            lo = max(lo, min(bounds[0], hi))
            hi = min(hi, max(bounds[1], lo))
        u_cmd = min(max(u, lo), hi)
        self.saturated = u_cmd != u
        # conditional integration: freeze e_r when the step would push u further into the limit
        de = self._ts * (float(rpm_ref) - float(rpm_meas))
        du_from_int = -self._k_er * de / (self._lam0 * g)
        if math.isfinite(de) and not (
            (u > hi and du_from_int > 0.0) or (u < lo and du_from_int < 0.0)
        ):
            self.e_r += de
            self.integrating = True
        else:
            self.integrating = False
        self.last_u = u_cmd
        return u_cmd

    # -- analysis --------------------------------------------------------------------------
    def lyapunov_checks(self, rpm_ref_max_dev: float = 1000.0, gamma: float = 0.0) -> dict:
        """Discrete counterparts of Theorems 1-2 (Appendix B); see docs/ftc.md.

        - Theorem 1: P2 solves A-11^T P2 A-11 - P2 = -I (``solve_discrete_lyapunov``), P2 > 0.
          With x~1[k+1] = A-11 x~1 + b y_r on the surface (b = A~12 S_r + B_r), the difference
          dV = -|x~1|^2 + 2 x~1^T A-11^T P2 b y_r + b^T P2 b y_r^2 < 0 outside the ball of radius
          r1 |y_r|, r1 = a + sqrt(a^2 + c), a = |A-11^T P2 b|, c = b^T P2 b (the continuous
          statement |y_r| < |x~1| / (2 lambda_max(P2)), ``theorem1_paper_radius_per_yr`` =
          2 lambda_max(P2) |b|). The set point x~1_ss = (I - A-11)^-1 b y_r lies inside that
          ball (``x1_ss_per_yr``), as it must.
        - reaching law: P1 (scalar) solves Phi_s^2 P1 - P1 = -1 (the discrete form of
          P1 phi + phi^T P1 = -I).
        - Theorem 2: the paper's bound rho >= |s| |S_r y_r| / (2 |P s|) + gamma evaluated with the
          discrete P1 and |y_r| <= rpm_ref_max_dev (``rho_bound_paper``), and the discrete
          reaching condition for a matched disturbance d per tick:
          |sigma~[k+1]| < |sigma~[k]| outside the layer needs rho >= |d| + gamma, where a
          reference change Delta y_r gives d = S_r Delta y_r (``rho_bound_ref_step``).
        """
        d = self.design
        k = d.Abar11.shape[0]
        P2 = sla.solve_discrete_lyapunov(d.Abar11.T, np.eye(k))
        P2 = 0.5 * (P2 + P2.T)
        eig_P2 = np.linalg.eigvalsh(P2)
        bvec = d.A12 * d.Sr + d.Br
        a = float(np.linalg.norm(d.Abar11.T @ P2 @ bvec))
        c = float((bvec.T @ P2 @ bvec)[0, 0])
        r1 = a + math.sqrt(a * a + c)
        x1_ss = np.linalg.solve(np.eye(k) - d.Abar11, bvec)
        P1 = float(sla.solve_discrete_lyapunov(np.array([[d.phi_s]]), np.eye(1))[0, 0])
        sr_yr = abs(d.Sr) * rpm_ref_max_dev
        return {
            "spectral_radius_Abar11": float(np.abs(np.linalg.eigvals(d.Abar11)).max()),
            "P2": P2,
            "P2_eig_min": float(eig_P2[0]),
            "P2_eig_max": float(eig_P2[-1]),
            "P2_positive_definite": bool(eig_P2[0] > 0.0),
            "theorem1_radius_per_yr": r1,
            "theorem1_paper_radius_per_yr": 2.0 * float(eig_P2[-1]) * float(np.linalg.norm(bvec)),
            "x1_ss_per_yr": float(np.linalg.norm(x1_ss)),
            "P1": P1,
            "P1_positive": P1 > 0.0,
            "phi_s": d.phi_s,
            "rho": self.rho,
            "rho_bound_paper": sr_yr / (2.0 * P1) + gamma,
            "rho_bound_ref_step": sr_yr + gamma,
            "Sr_yr_max": sr_yr,
            "u_n_max_g_s": self.rho / self._lam0,  # |u_N| <= rho / Lambda0 fault-free
        }


def closed_loop_eigenvalues(smc: IntegralSMC, plant: DiscreteModel, beta: float = 0.0) -> Array:
    """Eigenvalues of the linear closed loop of ``smc`` (designed on its own model) with another
    model ``plant`` (a neighbour in the envelope's bank): x~ = [e_r; x] with the plant's A~, B~_u
    and the law's linear part inside the boundary layer, u = -(K + rho/delta S) x~ / Lambda0,
    reconfigured by beta on a plant that lost beta (docs/ftc.md, "Over the envelope"). Stable
    when every |lambda| < 1."""
    d = smc.design
    n = plant.n
    a = np.zeros((n + 1, n + 1))
    a[0, 0] = 1.0
    a[0, 1:] = -d.ts * plant.C[0]
    a[1:, 1:] = plant.Phi
    bu = np.zeros(n + 1)
    bu[1:] = plant.Gamma[:, 0]
    gain = (d.S @ d.A_aug - d.phi_s * d.S + (smc.rho / smc.delta) * d.S) / d.lambda0
    # the law divides by (1 - beta) and the plant multiplies by (1 - beta): the loop gain is kept
    a_cl = a - np.outer(bu, gain[0])
    return np.linalg.eigvals(a_cl)
