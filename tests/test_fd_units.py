"""FD estimators one by one, against independent computations and noise-free truths."""

import numpy as np
import pytest
from scipy.stats import chi2

from ecu.config import ActuatorFDConfig, EcuConfig, GLRConfig
from ecu.fd.actuator import ActuatorFD
from ecu.fd.glr import GLRBank, RobustKF
from ecu.fd.pam import PAMFilter
from ecu.fd.supervisor import Supervisor
from ecu.fd.thresholds import chi2_threshold, resolved_thresholds
from turbojet_shared.dynamics import FuelSystem
from turbojet_shared.model import TS, load_model


@pytest.fixture(scope="module")
def dm():
    return load_model().discretize(TS)


def covs(dm, q=0.0004, r=0.0004):
    return np.diag((q * dm.x0) ** 2), np.diag((r * dm.y0) ** 2)


def simulate(dm, n, *, beta_at=None, bias_at=None, u_of_k=lambda k: 100.0):
    """Noise-free plant in deviation form: returns y_dev[k] and u[k-1] per k."""
    x = np.zeros(dm.n)
    u_prev = dm.u0
    ys, us = [], []
    for k in range(n):
        beta = beta_at[1] if beta_at and k >= beta_at[0] else 0.0
        du_prev_eff = (1 - (beta_at[1] if beta_at and k - 1 >= beta_at[0] else 0.0)) * u_prev - dm.u0
        y = dm.C @ x + dm.D[:, 0] * du_prev_eff
        if bias_at and k >= bias_at[0]:
            y = y.copy()
            y[bias_at[1]] += bias_at[2] * dm.y0[bias_at[1]]
        ys.append(y)
        us.append(u_prev)
        u = u_of_k(k)
        x = dm.Phi @ x + dm.Gamma[:, 0] * ((1 - beta) * u - dm.u0)
        u_prev = u
    return np.array(ys), np.array(us)


def test_thresholds_are_chi2_quantiles():
    t = resolved_thresholds(EcuConfig())
    a = ActuatorFDConfig()
    assert t["actuator"] == pytest.approx(chi2.ppf(1 - a.alpha, a.window))
    g = GLRConfig()
    assert t["glr"] == pytest.approx(chi2.ppf(1 - g.alpha / (6 * (g.window + 1)), 1))
    assert chi2_threshold(None, 5, 1000.0) == 1000.0  # the paper's direct value
    with pytest.raises(ValueError, match="alpha or a threshold"):
        chi2_threshold(None, 5, None)


@pytest.mark.parametrize("beta", [0.5, 0.2, 0.05])
def test_actuator_kf_estimates_beta_noise_free(dm, beta):
    q, r = covs(dm)
    fd = ActuatorFD(dm, q, r, q_beta=2.5e-3, lam=0.9, window=5)
    ys, us = simulate(dm, 300, beta_at=(100, beta), u_of_k=lambda k: 100.0 + 5 * np.sin(k / 7))
    for y, u in zip(ys, us):
        fd.step(y, u)
    assert fd.beta_hat == pytest.approx(beta, abs=1e-4)


def test_forgetting_factor_divides(dm):
    """Our reading of Eq. 22: P/lambda inflates the covariance (forgets), lambda*P would shrink
    it; with noise, the dividing filter follows a small new beta sooner (docs/fd.md)."""
    q, r = covs(dm)
    rng = np.random.default_rng(0)
    ys, us = simulate(dm, 400, beta_at=(300, 0.02))
    noisy = ys + rng.standard_normal(ys.shape) * 0.0004 * dm.y0

    def run(lam):
        fd = ActuatorFD(dm, q, r, q_beta=1e-4, lam=lam, window=5)
        reached = None
        for k, (y, u) in enumerate(zip(noisy, us)):
            fd.step(y, u)
            if k == 299:
                p_beta = fd.p_beta
            if k >= 300 and reached is None and fd.beta_hat > 0.01:
                reached = k - 300
        return p_beta, 999 if reached is None else reached

    p_div, t_div = run(0.9)  # P / 0.9
    p_one, t_one = run(1.0)
    p_mul, t_mul = run(1 / 0.9)  # == 0.9 * P
    assert p_div > p_one > p_mul
    assert t_div <= t_one <= t_mul and t_div < t_mul


def test_glr_recovers_bias_and_onset_exactly_noise_free(dm):
    """Independent check of Eq. 49-56: for a noise-free bias the GLR's mu_hat is the bias and
    k_hat the onset (the regression is exact); the ratio of the right sensor dominates."""
    q, r = covs(dm)
    kf = RobustKF(dm, q, r, scale_floor=1.0, gate=chi2.ppf(0.999, 5))
    bank = GLRBank(dm, window=5)
    onset, sensor, bias = 200, 3, 0.013  # P4, +1.3 %
    ys, us = simulate(dm, onset + 4, bias_at=(onset, sensor, bias))
    for y, u in zip(ys, us):
        kf.step(y, u - dm.u0)
        bank.step(kf, u)
    h = sensor + 1
    assert bank.mu[h] == pytest.approx(bias, rel=1e-6)
    assert int(np.argmax(bank.ratio)) == h
    assert bank.age[bank.best_slot[h]] == 4  # onset 4 ticks ago: the true one


def test_glr_actuator_hypothesis_wins_for_an_actuator_fault(dm):
    q, r = covs(dm)
    kf = RobustKF(dm, q, r, scale_floor=1.0, gate=chi2.ppf(0.999, 5))
    bank = GLRBank(dm, window=5)
    ys, us = simulate(dm, 203, beta_at=(199, 0.3))
    for y, u in zip(ys, us):
        kf.step(y, u - dm.u0)
        bank.step(kf, u)
    assert int(np.argmax(bank.ratio)) == 0
    assert bank.mu[0] == pytest.approx(0.3, rel=1e-6)


def test_glr_refinement_takes_nothing_in_while_paused(dm):
    """``GLRBank.refine_paused`` (the core's actuator transients): the refinement's estimate
    stands through paused ticks whatever their innovations, ``unrefine_last_tick`` takes the
    last step's evidence out again, and unpaused it goes on from what it had."""
    q, r = covs(dm)
    kf = RobustKF(dm, q, r, scale_floor=1.0, gate=chi2.ppf(0.999, 5))
    bank = GLRBank(dm, window=5)
    ys, us = simulate(dm, 230, bias_at=(100, 3, 0.01))
    out = np.zeros(dm.p)
    for k in range(230):
        y = ys[k].copy()
        if k == 101:
            bank.start_refinement(3)  # refined from here on (no compensation: delta -> bias)
        if 150 <= k < 160:
            y[3] += 0.05 * dm.y0[3]  # ten ticks that are no evidence about the bias
        bank.refine_paused = 151 <= k < 160
        kf.step(y, us[k] - dm.u0)
        bank.step(kf, us[k])
        if k == 149:
            before = bank.residual(out)[3]
        if k == 150:
            bank.unrefine_last_tick()  # the first disturbed tick, decided after its step
        if 150 <= k < 160:
            assert bank.residual(out)[3] == pytest.approx(before, rel=1e-12)
    assert before == pytest.approx(0.01, rel=1e-3)
    assert bank.residual(out)[3] == pytest.approx(0.01, rel=1e-3)  # the bias, still


def test_pam_estimates_bias_noise_free(dm):
    q, r = covs(dm)
    pam = PAMFilter(dm, q, r, a_f=0.45, q_tau=2.5e-3, lam=0.9, window=5)
    ys, us = simulate(dm, 300, bias_at=(100, 1, -0.02))
    for y, u in zip(ys, us):
        pam.step(y, u - dm.u0)
    np.testing.assert_allclose(pam.tau_hat, [0, -0.02, 0, 0, 0], atol=1e-5)
    assert int(np.argmax(pam.d_tau)) == 1


def _sup(method="glr", confirm=2, clear=3):
    thr = {"actuator": 50.0, "glr": 40.0, "pam": 50.0}
    return Supervisor(thresholds=thr, method=method, confirm_ticks=confirm, clear_ticks=clear,
                      holdoff=2, bias_floor=0.002)


def test_supervisor_actuator_confirm_latch_clear():
    s = _sup()
    low, acc0, tau0 = np.zeros(6), np.zeros(5), np.zeros(5)
    assert not s.step(60.0, low, acc0, tau0).act_detected  # one tick: not yet
    d = s.step(60.0, low, acc0, tau0)
    assert d.act_detected and ("fault_detected", "actuator") in d.events
    for _ in range(2):
        assert s.step(10.0, low, acc0, tau0).act_detected  # latched through a dip
    d = s.step(10.0, low, acc0, tau0)
    assert not d.act_detected and ("fault_cleared", "actuator") in d.events


def test_supervisor_sensor_beats_actuator_when_glr_says_sensor():
    s = _sup()
    ratio = np.array([5.0, 0, 0, 900.0, 0, 0])  # T2 explains it
    for _ in range(3):
        d = s.step(80.0, ratio, np.zeros(5), np.zeros(5))
        assert not d.act_detected
    assert d.accept_glr == -1 or d.accept_glr == 2


def test_supervisor_glr_accept_and_pam_latch():
    s = _sup()
    ratio = np.array([0, 0, 0, 0, 900.0, 0])
    s.step(0.0, ratio, np.zeros(5), np.zeros(5))
    d = s.step(0.0, ratio, np.zeros(5), np.zeros(5))
    assert d.accept_glr == 3
    d = s.step(0.0, np.zeros(6), np.array([0, 0, 0, 0.02, 0]), np.zeros(5))
    assert d.sensor_faulty[3] and d.isolated_sensor == 3
    p = _sup("pam")
    tau = np.array([0, 200.0, 0, 0, 0])
    p.step(0.0, np.zeros(6), np.zeros(5), tau)
    assert p.step(0.0, np.zeros(6), np.zeros(5), tau).isolated_sensor == 1
    for _ in range(3):
        d = p.step(0.0, np.zeros(6), np.zeros(5), np.zeros(5))
    assert not d.sensor_faulty.any() and ("fault_cleared", "P2") in d.events


def test_supervisor_holds_sensor_decisions_during_actuator_transient():
    s = _sup()
    act = np.array([900.0, 500.0, 0, 0, 0, 0])  # input hypothesis strongest
    for _ in range(3):
        d = s.step(0.0, act, np.zeros(5), np.zeros(5))
        assert d.act_transient and d.accept_glr == -1


def _lagged_plant(dm, n, lag, delay, onset, clear, beta):
    """Noise-free plant whose loss is the valve's, upstream of the fuel system's lag
    (plant_sim's order): y[k] and the valve u[k] per k."""
    fs = FuelSystem(1, TS, lag, delay)
    fs.reset(dm.u0)
    x, mean_prev = np.zeros(dm.n), dm.u0
    ys, us = np.zeros((n, dm.p)), np.zeros(n)
    for k in range(n):
        ys[k] = dm.C @ x + dm.D[:, 0] * (mean_prev - dm.u0)
        us[k] = 100.0 + 5 * np.sin(k / 7)
        b = beta if onset <= k < clear else 0.0
        mean_prev = fs.step(np.array([(1 - b) * us[k]]))[0]
        x = dm.Phi @ x + dm.Gamma[:, 0] * (mean_prev - dm.u0)
    return ys, us


def test_actuator_kf_with_the_fuel_lag_follows_a_loss_as_fast_as_the_burner(dm):
    """The fuel system's state in z (docs/fd.md "Known dynamics"): a 30 % loss before a 50 ms
    lag and its clear are followed within 6 ticks; the filter that puts the loss after the lag
    (the burner fuel of the valve, times 1 - beta) lags the estimate by the lag's own dynamics."""
    q, r = covs(dm)
    lag, delay = 0.05, 0.008
    ys, us = _lagged_plant(dm, 600, lag, delay, 200, 400, 0.3)
    new = ActuatorFD(dm, q, r, q_beta=2.5e-3, lam=0.9, window=5, fuel_lag_s=lag,
                     fuel_delay_s=delay)
    old = ActuatorFD(dm, q, r, q_beta=2.5e-3, lam=0.9, window=5)
    burner = FuelSystem(1, TS, lag, delay)
    burner.reset(dm.u0)
    b_new, b_old = np.zeros(600), np.zeros(600)
    u_prev = dm.u0
    for k in range(600):
        new.fuel_input(u_prev)
        new.step(ys[k], np.nan)  # the lagged filter's fuel is fuel_input's
        old.step(ys[k], burner.step(np.array([u_prev]))[0])
        b_new[k], b_old[k] = new.beta_hat, old.beta_hat
        u_prev = us[k]
    assert np.all(np.abs(b_new[:200]) < 1e-6)
    assert np.all(np.abs(b_new[206:400] - 0.3) < 0.02)  # 0.06 s after the valve's onset
    assert np.all(np.abs(b_new[406:]) < 0.02)  # and after its clear
    assert abs(b_old[206] - 0.3) > 0.08 and abs(b_old[406]) > 0.08  # the loss-after-lag model
    assert b_old[599] == pytest.approx(0.0, abs=1e-3)  # (which gets there in the end)


def test_actuator_kf_with_a_vanishing_lag_is_the_plain_filter(dm):
    """Lag -> 0: A = 0, B = u, the states s and m are (1 - beta) u -- Eq. 21 again."""
    q, r = covs(dm)
    ys, us = simulate(dm, 300, beta_at=(100, 0.2), u_of_k=lambda k: 100.0 + 5 * np.sin(k / 7))
    plain = ActuatorFD(dm, q, r, q_beta=2.5e-3, lam=0.9, window=5)
    lagged = ActuatorFD(dm, q, r, q_beta=2.5e-3, lam=0.9, window=5, fuel_lag_s=1e-9)
    for y, u in zip(ys, us):
        plain.step(y, u)
        lagged.fuel_input(u)
        lagged.step(y, np.nan)
        assert lagged.beta_hat == pytest.approx(plain.beta_hat, abs=2e-3)
        assert np.allclose(lagged.x_hat, plain.x_hat, atol=1e-3 * np.abs(dm.x0))
    assert lagged.beta_hat == pytest.approx(0.2, abs=1e-4)
    with pytest.raises(ValueError, match="one run"):
        ActuatorFD(dm, q, r, q_beta=2.5e-3, lam=0.9, window=5, batch=2, fuel_lag_s=0.05)


@pytest.mark.parametrize("complete", [False, True])
@pytest.mark.parametrize("lag", [0.0, 0.04])
@pytest.mark.parametrize("sensor,ticks", [(0, 1), (0, 4), (4, 6), (1, 6)])
def test_actuator_filter_bias_signature_is_what_the_bias_did_to_it(dm, lag, sensor, ticks,
                                                                    complete):
    """The Willsky-Jones signature of the actuator filter (ecu/fd/actuator.py
    ``bias_signature``, used when a GLR estimate is accepted): on the fixed model the filter is
    linear in the data and its gains do not depend on them, so the state of a run whose sensor
    carried a bias b for the last ``ticks`` steps differs from the run without it by exactly
    b times the signature -- checked against that independent second run. ``complete``: T4 is
    completed from the filter's own prediction as the core does (y + y_hat - s_hat, s_hat
    through a 0.5 s lag): the innovation there is y - s_hat, and the image's own error is
    ``lag_signature``."""
    q, r = covs(dm)
    rng = np.random.default_rng(24)
    n = 40
    ys, us = simulate(dm, n, u_of_k=lambda k: 100.0 + 5 * np.sin(k / 7))
    ys = ys + rng.normal(0.0, 1e-3, ys.shape) * dm.y0
    kw = {"q_beta": 2.5e-3, "lam": 0.9, "window": 5, "fuel_lag_s": lag,
          "fuel_delay_s": 0.005 if lag else 0.0}
    clean, biased = ActuatorFD(dm, q, r, **kw), ActuatorFD(dm, q, r, **kw)
    clean.record_gains(8)
    b = 0.02
    a4 = float(np.exp(-TS / 0.5))
    s_img = {}  # each run's lagged image of the predicted T4
    yh = np.zeros(dm.p)
    for k in range(n):
        y = ys[k].copy()
        yb = y.copy()
        if k >= n - ticks:
            yb[sensor] += b * dm.y0[sensor]
        for fd, yy in ((clean, y), (biased, yb)):
            if lag:
                fd.fuel_input(us[k])
            if complete:
                fd.predict_outputs(us[k], yh)
                s_img[id(fd)] = (yh[4] if k == 0
                                 else a4 * s_img[id(fd)] + (1.0 - a4) * yh[4])
                yy = yy.copy()
                yy[4] += yh[4] - s_img[id(fd)]
            fd.step(yy, us[k])
    f = np.zeros(dm.p)
    f[sensor] = dm.y0[sensor]
    lag_a = np.array([0.0, 0.0, 0.0, 0.0, a4]) if complete else None
    sig = clean.bias_signature(f, ticks, lag_a)
    scale = np.maximum(np.abs(biased.z - clean.z).max(), 1e-12)
    assert np.abs(sig).max() > 0.0
    np.testing.assert_allclose(b * sig, biased.z - clean.z, atol=1e-9 * scale, rtol=1e-7)
    if complete:
        ds = s_img[id(biased)] - s_img[id(clean)]
        assert b * clean.lag_signature[4] == pytest.approx(ds, rel=1e-7, abs=1e-9 * abs(ds))
    with pytest.raises(ValueError, match="record_gains"):
        biased.bias_signature(f, ticks)
