"""One core, batched by construction: N runs along a leading axis give each run's own result.

Each estimator is stepped once as a batch of N runs and once per run alone (batch None: the
object the live processes use), on different noise, inputs and faults per run, with re-arming
and holding applied to some runs only; every statistic and state must agree to 1e-12.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from ecu.fd.actuator import ActuatorFD
from ecu.fd.glr import GLRBank, RobustKF
from ecu.fd.pam import PAMFilter
from turbojet_shared.model import TS, load_model

N = 4
TICKS = 160


@pytest.fixture(scope="module")
def dm():
    return load_model().discretize(TS)


def inputs(dm, seed=3):
    """Per run: measurements (noise, a bias on run 1, a loss-like step on run 2) and fuel."""
    rng = np.random.default_rng(seed)
    y = rng.standard_normal((TICKS, N, dm.p)) * 4e-4 * dm.y0
    y[60:, 1, 3] += 0.02 * dm.y0[3]
    y[80:, 2, 0] -= 30.0
    u = dm.u0 + 5.0 * np.sin(np.arange(TICKS)[:, None] / 9.0 + np.arange(N)) + \
        rng.standard_normal((TICKS, N))
    return y, u


def covs(dm):
    return np.diag((4e-4 * dm.x0) ** 2), np.diag((4e-4 * dm.y0) ** 2)


def close(a, b):
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * (np.max(np.abs(b)) + 1e-300))


def test_actuator_filter_batched_equals_each_run(dm):
    q, r = covs(dm)
    y, u = inputs(dm)
    kw = {"q_beta": 2.5e-3, "lam": 0.9, "window": 5}
    batch = ActuatorFD(dm, q, r, batch=N, **kw)
    alone = [ActuatorFD(dm, q, r, **kw) for _ in range(N)]
    rearm = np.array([False, True, False, True])
    ub = np.zeros(N)  # one input buffer, overwritten every tick
    for k in range(TICKS):
        ub[:] = u[k]
        batch.step(y[k], ub)
        for i, f in enumerate(alone):
            f.step(y[k, i], float(u[k, i]))
        if k == 100:
            batch.reset_beta(rearm)
            for i in np.flatnonzero(rearm):
                alone[i].reset_beta()
        close(batch.d_beta, [f.d_beta for f in alone])
    close(batch.z, np.array([f.z for f in alone]))
    close(batch.P, np.array([f.P for f in alone]))
    close(batch.beta_hat, [f.beta_hat for f in alone])
    out_b = np.zeros((N, dm.p))
    batch.predict_outputs(u[-1], out_b)
    for i, f in enumerate(alone):
        close(out_b[i], f.predict_outputs(float(u[-1, i]), np.zeros(dm.p)))


def test_robust_kf_and_glr_batched_equal_each_run(dm):
    q, r = covs(dm)
    y, u = inputs(dm, seed=5)
    y[90:, 3] *= 40.0  # run 3: innovations beyond the gate, so S_k != 1 on some ticks only
    gate = float(chi2.ppf(0.999, dm.p))
    kf_b = RobustKF(dm, q, r, scale_floor=1.0, gate=gate, batch=N)
    glr_b = GLRBank(dm, window=5, batch=N)
    kfs = [RobustKF(dm, q, r, scale_floor=1.0, gate=gate) for _ in range(N)]
    glrs = [GLRBank(dm, window=5) for _ in range(N)]
    restart = np.array([True, False, False, True])
    scaled = 0
    ub, dub = np.zeros(N), np.zeros(N)  # input buffers, overwritten every tick
    for k in range(TICKS):
        ub[:], dub[:] = u[k], u[k] - dm.u0
        kf_b.step(y[k], dub)
        glr_b.step(kf_b, ub)
        for i in range(N):
            kfs[i].step(y[k, i], float(u[k, i] - dm.u0))
            glrs[i].step(kfs[i], float(u[k, i]))
        scaled += int(np.sum(kf_b.scale != 1.0))
        close(kf_b.scale, [f.scale for f in kfs])
        close(kf_b.x, np.array([f.x for f in kfs]))
        close(glr_b.ratio, np.array([g.ratio for g in glrs]))
        close(glr_b.mu, np.array([g.mu for g in glrs]))
        close(glr_b.e_stat, [g.e_stat for g in glrs])
        if k == 70:  # a compensation on runs 0 and 3 restarts their windows only
            glr_b.restart(restart)
            for i in np.flatnonzero(restart):
                glrs[i].restart()
        if k == 120:
            glr_b.start_refinement(3, np.array([False, True, False, False]))
            glrs[1].start_refinement(3)
        if k > 120:
            close(glr_b.residual(np.zeros((N, dm.p))),
                  np.array([g.residual(np.zeros(dm.p)) for g in glrs]))
    assert 0 < scaled < N * TICKS  # the gate's branch was taken on some runs and ticks only
    h = np.array([1, 4, 0, 2])
    sig = glr_b.state_signature(h)
    for i in range(N):
        close(sig[i], glrs[i].state_signature(int(h[i])))
    close(kf_b.P, np.array([f.P for f in kfs]))


def test_pam_batched_equals_each_run(dm):
    q, r = covs(dm)
    y, u = inputs(dm, seed=7)
    kw = {"a_f": 0.45, "q_tau": 2.5e-3, "lam": 0.9, "window": 5}
    batch = PAMFilter(dm, q, r, batch=N, **kw)
    alone = [PAMFilter(dm, q, r, **kw) for _ in range(N)]
    hold = np.zeros((N, dm.p), dtype=bool)
    hold[1, 3] = True
    rearm = np.zeros((N, dm.p), dtype=bool)
    rearm[2, [0, 4]] = True
    du = np.zeros(N)  # one input buffer, overwritten every tick, as EcuBatch's
    for k in range(TICKS):
        du[:] = u[k] - dm.u0
        batch.step(y[k], du)
        for i, f in enumerate(alone):
            f.step(y[k, i], float(du[i]))
        if k == 90:
            batch.hold_bias(hold)
            for i, f in enumerate(alone):
                f.hold_bias(hold[i])
        if k == 110:
            batch.reset_tau(rearm)
            for i, f in enumerate(alone):
                f.reset_tau(rearm[i])
        close(batch.d_tau, np.array([f.d_tau for f in alone]))
    close(batch.z, np.array([f.z for f in alone]))
    close(batch.P, np.array([f.P for f in alone]))


@pytest.mark.parametrize("cls", ["actuator", "rkf", "glr", "pam"])
def test_the_envelope_schedule_is_refused_in_a_batch(dm, cls):
    from ecu.schedule import DesignSchedule
    from turbojet_shared.envelope import load_envelope

    bank, table = load_envelope(None, TS)
    sc = DesignSchedule(dm, bank, table, 27000.0)
    q, r = covs(dm)
    make = {
        "actuator": lambda: ActuatorFD(dm, q, r, q_beta=1e-3, lam=0.9, window=5, schedule=sc,
                                       batch=2),
        "rkf": lambda: RobustKF(dm, q, r, scale_floor=1.0, gate=20.0, schedule=sc, batch=2),
        "glr": lambda: GLRBank(dm, 5, schedule=sc, batch=2),
        "pam": lambda: PAMFilter(dm, q, r, a_f=0.45, q_tau=1e-3, lam=0.9, window=5,
                                 schedule=sc, batch=2),
    }[cls]
    with pytest.raises(ValueError, match="envelope schedule is one run's"):
        make()


def test_sensor_failure_batched_equals_each_run(dm):
    from ecu.fd.failure import SensorFailure

    lo, hi = dm.y0 * 0.5, dm.y0 * 1.5
    rate = dm.y0 * 0.2
    noise = 4e-4 * dm.y0
    kw = {"fail_ticks": 3, "max_bias": 0.1}
    batch = SensorFailure(lo, hi, rate, noise, TS, batch=N, **kw)
    alone = [SensorFailure(lo, hi, rate, noise, TS, **kw) for _ in range(N)]
    rng = np.random.default_rng(11)
    y = dm.y0 + rng.standard_normal((40, N, dm.p)) * noise
    y[10:, 1, 2] = np.nan  # run 1: T2 dropped for good -> failed after 3 ticks
    y[20, 2, 0] *= 1.3  # run 2: one spike on RPM -> implausible, not failed
    bias = np.zeros((N, dm.p))
    bias[3, 4] = 0.2  # run 3: a "bias" beyond max_bias on T4 -> failed
    for k in range(40):
        used_b = batch.check(y[k])
        if k == 30:
            batch.check_bias(bias)
        new_b = batch.newly_failed()
        new_1 = []
        for i, f in enumerate(alone):
            np.testing.assert_array_equal(used_b[i], f.check(y[k, i]))
            if k == 30:
                f.check_bias(bias[i])
            new_1 += [(i, s) for s in f.newly_failed()]
        assert new_b == new_1
    np.testing.assert_array_equal(batch.failed, [f.failed for f in alone])
    assert batch.failed[1, 2] and batch.failed[3, 4] and not batch.failed[2].any()
    assert batch.reason[(3, 4)] == alone[3].reason[4]


# -- the whole core and the closed loop ---------------------------------------------------------

def test_a_batch_of_runs_gives_each_run_its_own_trace():
    """Different scenarios (a sensor bias, an actuator loss, none) and seeds in one batch:
    every column of every run equals that run alone, to 1e-12 -- decisions, estimates,
    commands, ticks of detection."""
    from ecu.config import EcuConfig
    from turbojet.runs import offline_run, offline_runs
    from turbojet_shared.scenario import Fault, load_scenario

    def short(name):
        sc = load_scenario(name)
        return sc.model_copy(update={"duration_s": 12.0,
                                     "faults": [f for f in sc.faults if f.onset_s < 12.0]})

    # a P4 "bias" of 25 %: beyond what a bias may be (plausibility max_bias), so the sensor
    # fails in that run and the model stands in; an RPM step of 30 %: an implausible sample
    # (a jump faster than the rotor can), then a failure too (the batched plausibility checks)
    broken = short("nominal").model_copy(update={"name": "broken", "faults": [
        Fault(target="P4", kind="bias", onset_s=4.0, magnitude=0.25),
        Fault(target="RPM", kind="bias", onset_s=7.0, magnitude=0.3)]})
    scs = [short("paper-sensor-P2"), short("paper-actuator"), short("nominal"),
           short("paper-sensor-RPM"), broken]
    seeds = [3, 1, 7, 2, 5]
    for cfg in (EcuConfig(), EcuConfig(sensor_fd="pam", controller="pi")):
        batch = offline_runs(scs, cfg, seeds=seeds)
        for sc, seed, cols in zip(scs, seeds, batch):
            alone = offline_run(sc, cfg, seed=seed)
            assert cols.keys() == alone.keys()
            for c in alone:
                np.testing.assert_allclose(cols[c], alone[c], rtol=1e-12, atol=1e-9,
                                           equal_nan=True, err_msg=f"{sc.name} {c}")
        detected = batch[1]["act_detected"]
        assert np.nanmax(detected) == 1.0  # the loss was found in the batch, as alone
        assert np.nanmax(batch[4]["sensors_failed"]) == 1 | 1 << 3  # RPM, P4 failed in the batch
        assert np.nanmax(batch[0]["sensors_failed"]) == 0


def test_a_batch_refuses_the_envelope_model():
    from ecu.batch import EcuBatch
    from ecu.config import EcuConfig
    from turbojet_shared.scenario import load_scenario

    with pytest.raises(ValueError, match="paper's design model"):
        EcuBatch(load_model().discretize(TS), load_scenario("nominal").reference,
                 EcuConfig(ecu_model="envelope"), 2)


def test_montecarlo_batched_equals_one_by_one():
    from ecu.config import EcuConfig
    from turbojet.montecarlo import monte_carlo
    from turbojet_shared.scenario import load_scenario

    sc = load_scenario("paper-sensor-T4")
    sc = sc.model_copy(update={"duration_s": 10.0,
                               "faults": [f for f in sc.faults if f.onset_s < 10.0]})
    one = monte_carlo(3, EcuConfig(), scenario=sc, workers=1, progress=False)
    many = monte_carlo(3, EcuConfig(), scenario=sc, workers=1, progress=False, batch=3)
    for m in ("glr", "pam"):
        for ch in ("T4", "CFI"):
            for what in ("mean", "std"):
                assert many["J_est"][m][ch][what] == pytest.approx(
                    one["J_est"][m][ch][what], rel=1e-12, abs=0)
    assert many["batch"] == 3


def test_a_batch_refuses_the_actuator_filter_correction():
    """The actuator filter's Willsky-Jones correction (glr.compensate_actuator_filter) keeps a
    gain history per run: a batch refuses it by name rather than run it differently from one
    run at a time."""
    from ecu.batch import EcuBatch
    from ecu.config import EcuConfig
    from ecu.core import design_model
    from turbojet_shared.scenario import load_scenario

    cfg = EcuConfig.model_validate({"glr": {"compensate_actuator_filter": True}})
    with pytest.raises(ValueError, match="compensate_actuator_filter"):
        EcuBatch(design_model(cfg, TS), load_scenario("nominal").reference, cfg, 2)


def test_montecarlo_batch_needs_the_paper_model(capsys):
    from turbojet.cli import main

    assert main(["montecarlo", "--runs", "2", "--batch", "2", "--plant-model", "clm"]) == 2
    assert "--batch > 1 runs the paper's design model only" in capsys.readouterr().err
