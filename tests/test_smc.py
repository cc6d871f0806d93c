"""Integral SMC (ecu/control/smc.py): design checks and closed-loop figures against the PI.

The closed loop is a small loop of its own (turbojet.sim is not used), with the plant's timing:

    y[k]   = C x[k] + D du_eff[k-1] + v[k]                 (feed-through of the last interval)
    u[k]   = controller(x_hat[k|k], y[k], ref(t_k), beta_hat[k])   (absolute g/s)
    u[k]   clipped to [fuel.min, fuel.max] and the slew window (the plant enforces them too)
    x[k+1] = Phi x[k] + Gamma du_eff[k] + w[k],       du_eff = (1 - beta) u - u0

w, v ~ N(0, (0.0004 x nominal)^2). x_hat is a steady-state Kalman filter on the deviation model
fed with the input the ECU believes, (1 - beta_hat) u - u0. Its Q is diag((0.0004 x0)^2) plus
(1 g/s)^2 Gamma Gamma^T, i.e. a little fuel-metering uncertainty along the input direction;
without that term the filter explains a sudden fuel loss by the fast states and the SMC loses
~700 rpm at a fault onset (docs/ftc.md), with it the nominal noise figures do not change.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
import scipy.linalg as sla

from ecu.config import SMCConfig
from ecu.control.pi import PIController
from ecu.control.smc import IntegralSMC, SMCDesignError, design_smc
from turbojet_shared.model import load_model

TS = 0.01
NOISE = 4e-4
REF_STEPS = ((0.0, 27000.0), (2.0, 28000.0), (15.0, 27500.0))
FAULT = (7.0, 0.5)  # onset s, beta
BAND = 100.0  # settling band (turbojet.metrics.SETTLING_BAND_RPM)
#: alternative tuning (docs/ftc.md): state-dependent switching gain, kappa = Phi_s
KAPPA_KW = {"phi": -30.0, "kappa": math.exp(-30.0 * TS), "boundary": 100.0, "q_integral": 4e-2}


@pytest.fixture(scope="module")
def model():
    return load_model().discretize(TS)


@pytest.fixture(scope="module")
def kf_gain(model):
    return _kf_gain(model)


def _kf_gain(m, su: float = 1.0):
    qw = np.diag((NOISE * np.abs(m.x0)) ** 2) + su**2 * (m.Gamma @ m.Gamma.T)
    rv = np.diag((NOISE * np.abs(m.y0)) ** 2)
    p = sla.solve_discrete_are(m.Phi.T, m.C.T, qw, rv)
    return p @ m.C.T @ np.linalg.inv(m.C @ p @ m.C.T + rv)


def _ref(t: float, steps=REF_STEPS) -> float:
    r = steps[0][1]
    for ts, v in steps:
        if t >= ts - 1e-9:
            r = v
    return r


def simulate(
    model, kf_gain, ctrl, *, duration=20.0, seed=0, noise=True, fault=None, beta_delay=None,
    steps=REF_STEPS, true_state=False,
):  # fmt: skip
    """Closed loop; ``ctrl`` is an IntegralSMC or a PIController. Returns columns."""
    m = model
    rng = np.random.default_rng(seed)
    n, nk = m.n, round(duration / m.ts)
    wstd = NOISE * np.abs(m.x0) * float(noise)
    vstd = NOISE * np.abs(m.y0) * float(noise)
    gam, dvec, y0_rpm = m.Gamma.ravel(), m.D.ravel(), float(m.y0[0])
    x, xp = np.zeros(n), np.zeros(n)
    u_app, du_eff_prev, du_bel_prev = m.u0, 0.0, 0.0
    k_fault = None if fault is None else round(fault[0] / m.ts)
    cols = {c: np.zeros(nk) for c in ("t", "rpm", "ref", "u", "s_tilde", "u_n", "beta_hat")}
    for k in range(nk):
        t = k * m.ts
        beta = fault[1] if (k_fault is not None and k >= k_fault) else 0.0
        bh = fault[1] if (beta_delay is not None and k >= k_fault + beta_delay) else 0.0
        y = m.C @ x + dvec * du_eff_prev + rng.standard_normal(m.p) * vstd
        xh = xp + kf_gain @ (y - m.C @ xp - dvec * du_bel_prev)
        r = _ref(t, steps)
        if isinstance(ctrl, PIController):
            u = ctrl.update(r, y[0] + y0_rpm)
        else:
            u = ctrl.update(x if true_state else xh, y[0] + y0_rpm, r, bh)
            cols["s_tilde"][k], cols["u_n"][k] = ctrl.s_tilde, ctrl.u_n
        u = min(max(u, m.fuel.min), m.fuel.max)
        u = min(max(u, u_app - m.fuel.rate_max * m.ts), u_app + m.fuel.rate_max * m.ts)
        u_app = u
        du_eff, du_bel = (1.0 - beta) * u - m.u0, (1.0 - bh) * u - m.u0
        cols["t"][k], cols["rpm"][k], cols["ref"][k], cols["u"][k] = t, x[0] + m.x0[0], r, u
        cols["beta_hat"][k] = bh
        x = m.Phi @ x + gam * du_eff + rng.standard_normal(n) * wstd
        xp = m.Phi @ xh + gam * du_bel
        du_eff_prev, du_bel_prev = du_eff, du_bel
    return cols


def smc(model, **kw):
    return IntegralSMC(model, **kw)


def pi(model):
    return PIController(kp=8e-3, ki=2e-2, ts=model.ts, fuel=model.fuel, u0=model.u0)


def total_variation(u):
    return float(np.abs(np.diff(u)).sum())


def fault_figures(c, onset=FAULT[0], t_next=15.0):
    """Peak |e| within 3 s after onset; settling = until |e| stays inside BAND up to t_next."""
    t, e = c["t"], c["rpm"] - c["ref"]
    peak = float(np.abs(e[(t >= onset) & (t < onset + 3.0)]).max())
    w = (t >= onset) & (t < t_next)
    bad = np.flatnonzero(w & (np.abs(e) >= BAND))
    settle = 0.0 if bad.size == 0 else float(t[bad[-1]] + TS - onset)
    return peak, settle


def slew_limited_bound(model, beta=FAULT[1], rpm_ref=28000.0) -> float:
    """Smallest peak any controller can reach: full slew up from the first tick after onset.

    Starts in steady state at rpm_ref; the loss hits the interval after tick k0 (where the
    command still is the steady value), from k0 + 1 on the fuel rises at rate_max to fuel.max.
    """
    m = model
    du = (rpm_ref - m.x0[0]) / m.dc_gain()[0]
    x = np.linalg.solve(np.eye(m.n) - m.Phi, m.Gamma.ravel() * du)
    x_ref, u, worst = x[0], m.u0 + du, 0.0
    for k in range(100):
        if k >= 1:
            u = min(m.fuel.max, u + m.fuel.rate_max * m.ts)
        x = m.Phi @ x + m.Gamma.ravel() * ((1.0 - beta) * u - m.u0)
        worst = min(worst, x[0] - x_ref)
        if x[0] >= x_ref:
            break
    return -worst


# -- 1. design checks ----------------------------------------------------------------------------
def test_design_regular_form_and_stability(model):
    c = smc(model)
    d = c.design
    n1 = d.n_aug
    assert np.allclose(d.Tr @ d.Tr.T, np.eye(n1), atol=1e-12)
    bu, br = d.Tr @ d.Bu_aug, d.Tr @ d.Br_aug
    assert np.abs(bu[:-1]).max() < 1e-12 and bu[-1, 0] == pytest.approx(d.B2) and d.B2 > 0
    assert br[0, 0] == pytest.approx(TS) and np.abs(br[1:]).max() < 1e-15  # B_r = [Ts; 0]
    assert d.B2 == pytest.approx(np.linalg.norm(model.Gamma))
    chk = c.lyapunov_checks()
    assert chk["spectral_radius_Abar11"] < 1.0
    assert chk["P2_positive_definite"] and chk["P2_eig_min"] > 0.0
    # discrete Lyapunov equation actually solved
    p2 = chk["P2"]
    assert np.allclose(d.Abar11.T @ p2 @ d.Abar11 - p2, -np.eye(n1 - 1), atol=1e-8)
    assert chk["x1_ss_per_yr"] <= chk["theorem1_radius_per_yr"]
    assert chk["P1"] == pytest.approx(1.0 / (1.0 - d.phi_s**2)) and chk["P1_positive"]
    assert 0.0 <= d.phi_s < 1.0 and d.phi_s == pytest.approx(math.exp(d.phi * TS))


def test_lambda_hat_scales_with_one_minus_beta(model):
    c = smc(model)
    lam0 = c.lambda_hat(0.0)
    assert lam0 != 0.0 and lam0 == pytest.approx((c.design.S @ c.design.Bu_aug).item())
    for b in (0.2, 0.5, 0.8):
        assert c.lambda_hat(b) == pytest.approx(lam0 * (1.0 - b))
    assert c.lambda_hat(1.5) == pytest.approx(lam0 * (1.0 - c.beta_max))  # clipped


def test_design_rejects_bad_parameters(model):
    with pytest.raises(SMCDesignError):
        smc(model, phi=6000.0)  # the paper's printed sign: not a stable reaching rate
    with pytest.raises(SMCDesignError):
        smc(model, rho=100.0, boundary=10.0)  # layer too thin: rho/delta > Phi_s
    with pytest.raises(SMCDesignError):
        smc(model, q_rpm=0.0)
    with pytest.raises(TypeError):
        smc(model, gain=3.0)
    # a plant whose RPM the fuel cannot move: the integrator mode is not stabilisable
    gam = np.zeros_like(model.Gamma)
    gam[1, 0] = 1.0
    m0 = dataclasses.replace(model, Phi=np.diag(np.linspace(0.9, 0.1, model.n)), Gamma=gam)
    with pytest.raises(SMCDesignError, match="stabilisable"):
        design_smc(m0, phi=-45.0, q_integral=1e-2, q_rpm=1e-2)


def test_accepts_config_object(model):
    c = IntegralSMC(model, SMCConfig(), q_integral=1e-2)  # config fields + keyword override
    assert c.params["phi"] == -45.0 and c.params["q_integral"] == 1e-2  # phi None: -45
    assert c.design.phi_s == pytest.approx(math.exp(-45.0 * TS))
    assert IntegralSMC(model, SMCConfig(phi=-20.0)).params["phi"] == -20.0


# -- 2. nominal tracking ------------------------------------------------------------------------
def _step_figures(c, t_step=2.0, t_next=15.0, step=1000.0):
    t, e = c["t"], c["rpm"] - c["ref"]
    w = (t >= t_step) & (t < t_next)
    overshoot = max(0.0, float((c["rpm"][w] - c["ref"][w]).max())) / step
    bad = np.flatnonzero(w & (np.abs(e) >= 50.0))
    t50 = 0.0 if bad.size == 0 else float(t[bad[-1]] + TS - t_step)
    return overshoot, t50


def test_nominal_tracking_noise_free(model, kf_gain):
    c = simulate(model, kf_gain, smc(model), noise=False)
    overshoot, t50 = _step_figures(c)
    print(f"\nSMC noise-free step: overshoot {overshoot:.2%}, |e|<50 after {t50:.2f} s")
    assert t50 < 0.5  # requirement 1.0 s
    assert overshoot < 0.035  # requirement 5 %
    cp = simulate(model, kf_gain, pi(model), noise=False)
    print("PI noise-free step: overshoot {:.2%}, |e|<50 after {:.2f} s".format(*_step_figures(cp)))
    # second (downward) step too
    t, e = c["t"], c["rpm"] - c["ref"]
    assert np.abs(e[(t >= 16.0) & (t < 20.0)]).max() < 50.0


def test_nominal_tracking_with_noise(model, kf_gain):
    """Noisy loop (error noise ~15 rpm rms per tick, the process noise alone is 10.8 rpm/tick).

    Per run: the 0.1 s trailing mean of the error stays inside 50 rpm from 1 s after the step.
    Overshoot and settling are judged on the 0.1 s trailing mean of the four runs' mean error
    (noise averaged out; a trailing mean cannot hide an overshoot, it only delays it).
    """
    runs = [simulate(model, kf_gain, smc(model), seed=seed) for seed in range(4)]
    t = runs[0]["t"]
    w = (t >= 3.0) & (t < 15.0)
    for c in runs:
        e = c["rpm"] - c["ref"]
        e_avg = np.convolve(e, np.ones(10) / 10.0, mode="full")[: e.size]  # trailing mean
        assert np.abs(e_avg[w]).max() < 50.0
        assert np.sqrt(np.mean(e[w] ** 2)) < 25.0
    e_mean = np.mean([c["rpm"] - c["ref"] for c in runs], axis=0)
    e_mean = np.convolve(e_mean, np.ones(10) / 10.0, mode="full")[: e_mean.size]
    mean = {"t": t, "ref": runs[0]["ref"], "rpm": runs[0]["ref"] + e_mean}
    overshoot, t50 = _step_figures(mean)
    print(
        f"\nSMC noisy (mean of 4, 0.1 s mean): overshoot {overshoot:.2%}, |e|<50 after {t50:.2f} s"
    )
    assert overshoot < 0.045 and t50 < 1.0


def test_bumpless_start(model, kf_gain):
    c = smc(model)
    u = c.update(np.zeros(model.n), 27000.0, 27000.0)
    assert u == model.u0 and c.u_l == 0.0 and c.u_n == 0.0 and c.s == 0.0
    run = simulate(model, kf_gain, smc(model), duration=0.5)
    assert abs(run["u"][0] - model.u0) < 0.5  # first tick with measurement noise


def test_reset_bumpless_transfer(model):
    c = smc(model)
    xh = np.linspace(-3.0, 3.0, model.n)
    c.reset(123.0, x_hat=xh, rpm_ref=27400.0)
    assert c.update(xh, 27000.0 + xh[0], 27400.0) == pytest.approx(123.0, abs=1e-9)
    c.reset(u=None)
    assert c.e_r == 0.0 and c.last_u == model.u0


# -- 3. no chattering ---------------------------------------------------------------------------
def test_total_variation_against_pi(model, kf_gain):
    ratios = []
    for seed in range(3):
        cs = simulate(model, kf_gain, smc(model), duration=10.0, seed=seed)
        cp = simulate(model, kf_gain, pi(model), duration=10.0, seed=seed)
        tv_s, tv_p = total_variation(cs["u"]), total_variation(cp["u"])
        ratios.append(tv_s / tv_p)
        print(
            f"\nseed {seed}: TV fuel SMC {tv_s:.1f} g/s, PI {tv_p:.1f} g/s, ratio {tv_s / tv_p:.2f}"
        )
        # the switching term never switches in the fault-free loop: sigma~ stays in the layer
        t = cs["t"]
        inside = np.abs(cs["s_tilde"][t >= 2.5]) < smc(model).delta
        assert inside.mean() > 0.995
    assert max(ratios) <= 1.2  # requirement 1.5


# -- 4. actuator fault --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fault_runs(model, kf_gain):
    return {
        "pi": simulate(model, kf_gain, pi(model), fault=FAULT),
        "smc": simulate(model, kf_gain, smc(model), fault=FAULT, beta_delay=2),
        "smc_nr": simulate(model, kf_gain, smc(model), fault=FAULT),
    }


def test_half_pi_peak_is_within_the_slew_limit(model, fault_runs):
    """The fuel slew limit decides whether half of the PI's peak is reachable at all: with the
    shipped 5000 g/s^2 the best possible (slewing at the limit from the first tick) is well
    below it (with 2500 g/s^2 it was 0.515x, docs/model.md "Fuel limits")."""
    pk_pi, _ = fault_figures(fault_runs["pi"])
    bound = slew_limited_bound(model)
    print(f"\nslew-limited lower bound on the peak {bound:.0f} rpm, PI peak {pk_pi:.0f} rpm")
    assert bound < 0.45 * pk_pi


def test_fault_reconfiguration_beats_pi(model, fault_runs):
    pk_pi, st_pi = fault_figures(fault_runs["pi"])
    pk_s, st_s = fault_figures(fault_runs["smc"])
    pk_n, st_n = fault_figures(fault_runs["smc_nr"])
    bound = slew_limited_bound(model)
    print(f"\nbeta=0.5 at 7 s: PI peak {pk_pi:.0f} rpm settle {st_pi:.2f} s;"
          f" SMC+reconf peak {pk_s:.0f} settle {st_s:.2f} s;"
          f" SMC beta_hat=0 peak {pk_n:.0f} settle {st_n:.2f} s; bound {bound:.0f}")  # fmt: skip
    assert pk_s <= 0.5 * pk_pi
    assert pk_s <= 1.3 * bound
    assert st_s < 0.5 and st_s < st_pi
    # without reconfiguration: still stabilised by the integral action, but a larger peak
    assert pk_n > pk_s * 1.2
    t, e = fault_runs["smc_nr"]["t"], fault_runs["smc_nr"]["rpm"] - fault_runs["smc_nr"]["ref"]
    assert np.abs(e[(t >= 14.0) & (t < 15.0)]).max() < BAND
    assert st_n < 8.0
    # the reconfigured command carries u0 / (1 - beta) in steady state
    u = fault_runs["smc"]["u"]
    ts = fault_runs["smc"]["t"]
    u_ss = (model.u0 + 1000.0 / model.dc_gain()[0]) / 0.5
    assert abs(u[(ts > 12.0) & (ts < 15.0)].mean() - u_ss) < 1.0


# -- 5. beta bound and anti-windup --------------------------------------------------------------
def test_beta_hat_is_clipped(model):
    xh = np.zeros(model.n)
    for b in (1.0, 1.0 + 1e-12, 5.0, float("inf")):
        c = smc(model)
        c.last_u = 200.0  # away from the slew window for the comparison below
        u = c.update(xh, 27000.0, 27000.0, beta_hat=b)
        assert math.isfinite(u) and model.fuel.min <= u <= model.fuel.max
        assert c.beta_hat == c.beta_max
    c, c2 = smc(model), smc(model)
    c.last_u = c2.last_u = 200.0
    assert c.update(xh, 27000.0, 27000.0, 3.0) == c2.update(xh, 27000.0, 27000.0, c.beta_max)
    c = smc(model)
    assert math.isfinite(c.update(xh, 27000.0, 27000.0, beta_hat=float("nan")))
    assert c.beta_hat == 0.0  # a non-finite estimate is ignored
    c = smc(model)
    assert c.update(xh, 27000.0, 27000.0, beta_hat=-0.3) == model.u0


def test_anti_windup_unreachable_reference(model, kf_gain):
    steps = ((0.0, 27000.0), (1.0, 60000.0), (6.0, 27000.0))
    ctrl = smc(model)
    c = simulate(model, kf_gain, ctrl, duration=9.0, steps=steps)
    t, u, e = c["t"], c["u"], c["rpm"] - c["ref"]
    sat = (t >= 1.2) & (t < 6.0)
    assert np.all(u[sat] == model.fuel.max)
    # the integral state did not wind up: back at 27000 the fuel leaves the limit at once
    k6 = round(6.0 / TS)
    assert u[k6] < model.fuel.max
    after = t >= 7.0
    assert np.abs(e[after]).max() < BAND  # recovered within 1 s
    # with the integrator running through the saturation the recovery would take much longer
    assert abs(ctrl.e_r) < 50.0


def test_anti_windup_keeps_integral_during_saturation(model):
    c = smc(model)
    xh = np.zeros(model.n)
    for _ in range(500):
        u = c.update(xh, 27000.0, 60000.0)
    assert u == model.fuel.max and not c.integrating and c.e_r == 0.0
    # reference back near the operating point: the slew window still clips the command from
    # below, and a positive error (pulling it up, out of that limit) is integrated again
    c.update(xh, 27000.0, 27100.0)
    assert c.saturated and c.integrating and c.e_r > 0.0


# -- 6. independent check of S1 and S_r ---------------------------------------------------------
def test_s1_matches_riccati_recursion_and_is_optimal(model):
    d = smc(model).design
    k = d.A11.shape[0]
    qr = d.Tr @ d.Q @ d.Tr.T
    q11, q12, q21, q22 = qr[:k, :k], qr[:k, k:], qr[k:, :k], qr[k:, k:]
    a_hat = d.A11 - d.A12 @ np.linalg.solve(q22, q21)
    q_hat = q11 - q12 @ np.linalg.solve(q22, q21)
    # Appendix A's recursion iterated to its fixed point (no solve_discrete_are)
    p = np.zeros((k, k))
    for _ in range(20000):
        lk = np.linalg.solve(q22 + d.A12.T @ p @ d.A12, d.A12.T @ p @ a_hat)
        acl = a_hat - d.A12 @ lk
        p_new = acl.T @ p @ acl + q_hat + lk.T @ q22 @ lk
        if np.abs(p_new - p).max() <= 1e-13 * np.abs(p_new).max():
            p = p_new
            break
        p = p_new
    else:
        pytest.fail("Riccati recursion did not converge")
    lk = np.linalg.solve(q22 + d.A12.T @ p @ d.A12, d.A12.T @ p @ a_hat)
    s1_rec = lk + np.linalg.solve(q22, q21)
    assert np.allclose(s1_rec, d.S1, rtol=1e-6, atol=1e-9)
    assert np.allclose(p, d.P1_riccati, rtol=1e-6, atol=1e-9)

    # cost of the policy x~2 = -S1 x~1 on the original (cross-weighted) quadratic cost
    def cost(s1):
        abar = d.A11 - d.A12 @ s1
        if np.abs(np.linalg.eigvals(abar)).max() >= 1.0:
            return np.inf, None
        qcl = q11 - q12 @ s1 - s1.T @ q21 + s1.T @ q22 @ s1
        x = sla.solve_discrete_lyapunov(abar.T, qcl)
        return float(np.trace(x)), x

    j0, x0 = cost(d.S1)
    assert np.allclose(x0, d.P1_riccati, rtol=1e-6, atol=1e-9)  # value function = P1
    rng = np.random.default_rng(3)
    for _ in range(20):
        ds = rng.standard_normal(d.S1.shape) * 1e-3 * np.abs(d.S1).max()
        assert cost(d.S1 + ds)[0] >= j0 * (1.0 - 1e-12)


def test_sr_paper_formula_and_steady_state_route_agree(model):
    d = smc(model).design
    # with the sensor feed-through removed, the two routes are the same number
    m0 = dataclasses.replace(model, D=np.zeros_like(model.D))
    d0 = design_smc(m0, phi=d.phi, q_integral=d.Q[0, 0], q_rpm=d.Q[1, 1], q_other=d.Q[2, 2])
    assert d0.Sr == pytest.approx(d0.Sr_paper, rel=1e-9)
    assert d.Sr == pytest.approx(d.Sr_paper, rel=0.01)  # D changes it by ~0.3 %
    # on the surface at the set point the integral state is zero (what S_r is for)
    g = np.linalg.solve(np.eye(model.n) - model.Phi, model.Gamma)
    x_ss = g / ((g[0, 0]) + model.D[0, 0])
    sig = (d.S @ np.vstack([[0.0], x_ss])).item()
    assert sig == pytest.approx(d.Sr, rel=1e-12)


@pytest.mark.parametrize("kw", [{}, KAPPA_KW], ids=["paper-rho", "kappa"])
def test_reaching_law_holds_on_the_model(model, kw):
    """Off the limits: sigma~[k+1] = Phi_s sigma~ - rho sat(sigma~/delta) - kappa (|sigma~|-delta)_+."""
    c = smc(model, **kw)
    d = c.design
    rng = np.random.default_rng(0)
    x = rng.standard_normal(model.n) * np.array([5.0, 0.5, 0.1, 0.5, 0.2, 0.5, 0.2])
    c.e_r = 0.3
    outside = 0
    for beta, ref in ((0.0, 27030.0), (0.4, 27030.0), (0.0, 27200.0)):
        c.last_u = model.u0 / (1.0 - beta) + (5.0 if ref > 27100.0 else 0.0)
        e_r0 = c.e_r
        u = c.update(x, 27000.0 + x[0], ref, beta_hat=beta)
        assert not c.saturated
        st0 = c.s_tilde
        du_eff = (1.0 - beta) * u - model.u0
        x1 = model.Phi @ x + model.Gamma.ravel() * du_eff
        e_r1 = e_r0 + TS * (ref - 27000.0 - x[0])  # integrated with rpm_meas = C_d x
        assert c.e_r == pytest.approx(e_r1)
        st1 = (d.S @ np.concatenate([[e_r1], x1])).item() - d.Sr * (ref - 27000.0)
        z = min(max(st0 / c.delta, -1.0), 1.0)
        extra = c.kappa * math.copysign(max(abs(st0) - c.delta, 0.0), st0)
        assert st1 == pytest.approx(d.phi_s * st0 - c.rho * z - extra, rel=1e-9, abs=1e-9)
        if kw and abs(st0) > c.delta:  # kappa = Phi_s: one tick to the layer edge
            assert abs(st1) == pytest.approx(d.phi_s * c.delta - c.rho, rel=1e-9)
        outside += abs(st0) > c.delta
        x = x1
    assert outside >= 1  # the last case (200 rpm step) starts outside the layer


# -- optional state-dependent switching gain (kappa) --------------------------------------------
def test_kappa_validation_and_bumpless_reset(model):
    with pytest.raises(SMCDesignError, match="kappa"):
        smc(model, phi=-30.0, kappa=0.9)
    c = smc(model, **KAPPA_KW)
    xh = np.array([40.0, 2.0, 0.5, 3.0, 1.0, 4.0, 1.0])  # sigma~ far outside the layer
    c.reset(140.0, x_hat=xh, rpm_ref=27800.0, beta_hat=0.3)
    assert c.update(xh, 27000.0 + xh[0], 27800.0, 0.3) == pytest.approx(140.0, abs=1e-9)


def test_kappa_variant_figures(model, kf_gain, fault_runs):
    """The alternative tuning of docs/ftc.md: fault peak near the slew limit even without FD."""
    st_pi = fault_figures(fault_runs["pi"])[1]
    bound = slew_limited_bound(model)
    rec = simulate(model, kf_gain, smc(model, **KAPPA_KW), fault=FAULT, beta_delay=2)
    nor = simulate(model, kf_gain, smc(model, **KAPPA_KW), fault=FAULT)
    (pk_r, st_r), (pk_n, st_n) = fault_figures(rec), fault_figures(nor)

    def iae(c):
        t, e = c["t"], c["rpm"] - c["ref"]
        return float(np.abs(e[(t >= 7.0) & (t < 10.0)]).sum() * TS)

    tv_k = total_variation(simulate(model, kf_gain, smc(model, **KAPPA_KW), duration=10.0)["u"])
    tv_p = total_variation(simulate(model, kf_gain, pi(model), duration=10.0)["u"])
    ov, t50 = _step_figures(simulate(model, kf_gain, smc(model, **KAPPA_KW), noise=False))
    print(
        f"\nkappa variant: step overshoot {ov:.2%} t50 {t50:.2f} s, TV {tv_k:.1f} (PI {tv_p:.1f});"
        f" reconf peak {pk_r:.0f} settle {st_r:.2f} IAE {iae(rec):.0f};"
        f" beta_hat=0 peak {pk_n:.0f} settle {st_n:.2f} IAE {iae(nor):.0f};"
        f" PI IAE {iae(fault_runs['pi']):.0f}"
    )
    # (with the 5000 g/s^2 slew limit the faster variant uses ~4 % more fuel variation than PI)
    assert ov < 0.02 and t50 < 0.5 and tv_k <= 1.1 * tv_p
    assert pk_r <= 1.05 * bound and pk_n <= 1.2 * bound
    assert st_r < 0.2 and st_n < 3.0 and st_n < st_pi
    assert iae(nor) > 3.0 * iae(rec)  # reconfiguration still pays, in the recovery


def test_theorem2_bound_and_reaching_condition(model):
    """Theorem 2 numerically: the bounds are what the formulas give, and with rho above the
    discrete bound for a reference step the sliding variable shrinks every tick outside the
    boundary layer; with the shipped rho = 1 (inside the paper's "adjusted within the design
    limits", docs/ftc.md) the check reports the bound as not met."""
    c = smc(model)
    chk = c.lyapunov_checks(rpm_ref_max_dev=1000.0)
    sr_yr = abs(c.design.Sr) * 1000.0
    assert chk["rho_bound_paper"] == pytest.approx(sr_yr * (1.0 - c.design.phi_s**2) / 2.0)
    assert chk["rho_bound_ref_step"] == pytest.approx(sr_yr)
    assert c.rho < chk["rho_bound_ref_step"]  # shipped tuning: linear part does the work

    rho = 1.05 * chk["rho_bound_ref_step"]
    strong = smc(model, rho=rho, boundary=rho / c.design.phi_s * 1.01)
    strong.reset(model.u0, rpm_ref=27000.0)
    x = np.zeros(model.n)
    x[0] = -4000.0  # start far below the set point: sigma~ well outside the layer
    u_prev = model.u0
    sig = []
    for k in range(200):
        ref = 27000.0 if k < 20 else 28000.0
        rpm = model.x0[0] + x[0] + model.D[0, 0] * (u_prev - model.u0)
        u = strong.update(x, rpm, ref)
        sig.append((abs(strong.s_tilde), strong.saturated))
        x = model.Phi @ x + model.Gamma[:, 0] * (u - model.u0)
        u_prev = u
    outside = [(a, b) for (a, sat), (b, _) in itertools.pairwise(sig)
               if a > strong.delta and not sat]
    assert len(outside) >= 1, "the start must put sigma~ outside the layer"
    assert all(b < a for a, b in outside)
    # once inside, the reference step (a matched disturbance S_r dy_r < rho) never leaves it
    first_in = next(i for i, (a, _) in enumerate(sig) if a <= strong.delta)
    assert all(a <= strong.delta for a, _ in sig[first_in:])


def test_one_smc_design_is_stable_against_every_model_of_the_envelope_bank():
    """Issue 10 item 1: the SMC designed once on the CLM at 27 000 rpm, its closed loop with
    every grid model and every half-way model of the bank (scripts/smc_envelope_stability.py)."""
    import importlib.util
    from pathlib import Path

    from ecu.control.smc import closed_loop_eigenvalues
    from turbojet_shared.envelope import ModelBank

    path = Path(__file__).resolve().parents[1] / "scripts" / "smc_envelope_stability.py"
    spec = importlib.util.spec_from_file_location("smc_env", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    radii = {rpm: rad for rpm, rad, _ in mod.rows()}
    assert len(radii) >= 50 and max(radii.values()) < 1.0
    # the check can fail: a plant whose fuel acts the other way round is unstable in this loop
    bank = ModelBank.load()
    from ecu.config import EcuConfig

    smc = IntegralSMC(bank.at(27000.0), EcuConfig().smc)
    good = bank.at(27000.0)
    bad = dataclasses.replace(good, Gamma=-good.Gamma)
    assert np.abs(closed_loop_eigenvalues(smc, bad)).max() > 1.0
