"""Plant core: fault semantics, noise statistics, limits and determinism."""

import numpy as np
import pytest

from plant_sim.core import PlantCore
from turbojet_shared.model import TS, load_model


@pytest.fixture(scope="module")
def dm():
    return load_model().discretize(TS)


def quiet(dm, seed=0):
    return PlantCore(dm, np.random.default_rng(seed), process_std=0.0, measurement_std=0.0)


def settle(p, u, n=200):
    s = None
    for _ in range(n):
        s = p.step(u)
    return s


def test_steady_state_at_operating_point(dm):
    p = quiet(dm)
    s0 = p.reset()
    np.testing.assert_allclose(s0.y_meas, dm.y0)
    s = settle(p, dm.u0)
    np.testing.assert_allclose(s.y_meas, dm.y0, atol=1e-9)


def test_fuel_step_reaches_dc_gain(dm):
    p = quiet(dm)
    p.reset()
    s = settle(p, dm.u0 + 5.0)
    np.testing.assert_allclose(s.y_meas - dm.y0, 5.0 * dm.dc_gain(), rtol=1e-6)


def test_actuator_loss_scales_effective_fuel(dm):
    p = quiet(dm)
    p.reset()
    p.set_actuator_loss(0.5)
    s = settle(p, 2 * dm.u0)
    assert s.fuel_effective == pytest.approx(dm.u0)
    np.testing.assert_allclose(s.y_meas, dm.y0, atol=1e-6)  # (1 - 0.5) * 2 u0 = u0
    p.set_actuator_loss(0.0)  # 0 clears
    s = settle(p, dm.u0)
    np.testing.assert_allclose(s.y_meas, dm.y0, atol=1e-6)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        p.set_actuator_loss(1.5)


@pytest.mark.parametrize("i,name", list(enumerate(["RPM", "P2", "T2", "P4", "T4"])))
def test_sensor_bias_is_fraction_of_nominal_on_that_sensor_only(dm, i, name):
    p = quiet(dm)
    p.reset()
    p.set_sensor_bias(name, -0.02)
    s = p.step(dm.u0)
    expect = dm.y0.copy()
    expect[i] *= 0.98
    np.testing.assert_allclose(s.y_meas, expect, atol=1e-9)
    np.testing.assert_allclose(s.x_true, dm.x0, atol=1e-9)  # a sensor fault leaves the engine
    p.set_sensor_bias(name, 0.0)
    np.testing.assert_allclose(p.step(dm.u0).y_meas, dm.y0, atol=1e-9)


def test_measurement_noise_statistics(dm):
    p = PlantCore(dm, np.random.default_rng(3), process_std=0.0, measurement_std=0.0004)
    p.reset()
    ys = np.array([p.step(dm.u0).y_meas.copy() for _ in range(20000)])
    rel = (ys - dm.y0) / dm.y0
    np.testing.assert_allclose(rel.std(axis=0), 0.0004, rtol=0.03)
    np.testing.assert_allclose(rel.mean(axis=0), 0.0, atol=3e-5)
    assert np.abs(np.corrcoef(rel.T) - np.eye(5)).max() < 0.05


def test_process_noise_statistics(dm):
    # x[k+1] = Phi x + w: the RPM state's stationary variance solves the Lyapunov equation
    from scipy.linalg import solve_discrete_lyapunov

    p = PlantCore(dm, np.random.default_rng(4), process_std=0.0004, measurement_std=0.0)
    p.reset()
    xs = np.array([p.step(dm.u0).x_true.copy() for _ in range(40000)])[1000:]
    W = np.diag((0.0004 * dm.x0) ** 2)
    X = solve_discrete_lyapunov(dm.Phi, W)
    np.testing.assert_allclose(xs.std(axis=0), np.sqrt(np.diag(X)), rtol=0.06)


def test_same_seed_same_trace_other_seed_differs(dm):
    def run(seed):
        p = PlantCore(dm, np.random.default_rng(seed))
        p.reset()
        return np.array([p.step(dm.u0 + np.sin(k / 10)).y_meas.copy() for k in range(100)])

    np.testing.assert_array_equal(run(7), run(7))
    assert not np.array_equal(run(7), run(8))


def test_fuel_limits_clip_and_slew(dm):
    p = quiet(dm)
    p.reset()
    f = dm.fuel
    assert p.step(1e6).fuel_applied == pytest.approx(dm.u0 + f.rate_max * TS)
    s = settle(p, 1e6, 50)
    assert s.fuel_applied == f.max
    s = settle(p, -5.0, 50)
    assert s.fuel_applied == f.min
    s = p.step(float("nan"))  # a non-finite command holds the last fuel
    assert s.fuel_applied == f.min


def test_a_batch_of_runs_equals_each_run_alone(dm):
    """LinearPlantBatch is the physics of N runs at once: every run's samples equal its own
    PlantCore's bit for bit (seeds, per-run noise, faults, limits and held non-finite
    commands included)."""
    from plant_sim.core import LinearPlantBatch

    seeds, p_std, m_std = [5, 6, 7], [4e-4, 0.0, 1e-3], [4e-4, 2e-4, 0.0]
    alone = [PlantCore(dm, np.random.default_rng(s), process_std=a, measurement_std=b)
             for s, a, b in zip(seeds, p_std, m_std)]
    batch = LinearPlantBatch(dm, [np.random.default_rng(s) for s in seeds], p_std, m_std)
    rng = np.random.default_rng(0)
    samples = [p.reset() for p in alone]
    batch.reset()
    for k in range(300):
        for r, s in enumerate(samples):
            np.testing.assert_array_equal(batch.y_meas[r], s.y_meas)
            np.testing.assert_array_equal(batch.x_true[r], s.x_true)
            assert batch.fuel_applied[r] == s.fuel_applied
            assert batch.fuel_effective[r] == s.fuel_effective
        u = dm.u0 + 80.0 * rng.standard_normal(3)  # beyond the slew and range limits too
        if k % 50 == 7:
            u[k % 3] = np.nan
        beta = np.where(rng.random(3) < 0.3, rng.random(3), 0.0)
        bias = np.where(rng.random((3, 5)) < 0.1, 0.02 * rng.standard_normal((3, 5)), 0.0)
        batch.beta[:], batch.bias[:] = beta, bias
        batch.step(u)
        for r, p in enumerate(alone):
            p.set_actuator_loss(beta[r])
            p.bias[:] = bias[r]
            samples[r] = p.step(u[r])
    assert batch.k == alone[0].k == 300


def test_batch_levels_are_checked(dm):
    from plant_sim.core import LinearPlantBatch

    batch = LinearPlantBatch(dm, [np.random.default_rng(1), np.random.default_rng(2)])
    batch.beta[1] = 1.2
    with pytest.raises(ValueError, match=r"\[0, 1\], got 1.2"):
        batch.check_levels()


def test_fuel_clamp_of_runs_equals_clamp(dm):
    f = dm.fuel
    rng = np.random.default_rng(3)
    u = dm.u0 + 200.0 * rng.standard_normal(1000)
    u_prev = np.clip(dm.u0 + 100.0 * rng.standard_normal(1000), f.min, f.max)
    out = f.clamp_runs(u, u_prev, TS, out=np.empty(1000))
    np.testing.assert_array_equal(out, [f.clamp(a, b, TS) for a, b in zip(u, u_prev)])


def test_clm_rows_equal_the_clm_cores():
    """PlantRows steps single cores (the CLM) in the shape of a batch: the same samples."""
    from plant_sim.build import PlantOptions, build_plant, build_plants
    from turbojet_shared.scenario import load_scenario

    sc = load_scenario("paper-actuator")
    opts = PlantOptions(model="clm", b_scale=1.05)
    rows = build_plants(opts, [sc, sc], [np.random.default_rng(1), np.random.default_rng(2)])
    alone = [build_plant(opts, sc, np.random.default_rng(s)) for s in (1, 2)]
    samples = [p.reset() for p in alone]
    rows.reset()
    for k in range(40):
        for r, s in enumerate(samples):
            np.testing.assert_array_equal(rows.y_meas[r], s.y_meas)
            assert rows.surge_margin[r] == s.surge_margin
        u = rows.u_trim + 3.0 * k
        rows.beta[:] = [0.0, 0.3 if k > 20 else 0.0]
        rows.step(u)
        for r, p in enumerate(alone):
            p.set_actuator_loss(float(rows.beta[r]))
            samples[r] = p.step(float(u[r]))


@pytest.mark.parametrize("model", ["linear", "clm"])
def test_a_resumed_plant_starts_in_steady_state_at_the_reference_with_the_loss(model):
    """PlantLoop start_k (plant_sim --start-tick, a restarted plant resuming the run): the
    faults in force at k0, the engine trimmed at that time's reference with the loss in
    force -- holding the valve holds the speed -- and the Ticks going on from k0."""
    from plant_sim.build import PlantOptions
    from plant_sim.process import PlantLoop
    from turbojet_shared.scenario import load_scenario

    sc = load_scenario("paper-actuator")  # 28 000 rpm from 2 s, a 50 % loss from 7 s
    before = PlantLoop(sc, 1, plant=PlantOptions(model=model), start_k=600).start()
    u_healthy = before.fuel_applied
    loop = PlantLoop(sc, 1, plant=PlantOptions(model=model), start_k=1400)
    s = loop.start()
    assert loop.k == 1400 and loop.beta == 0.5
    assert s.x_true[0] == pytest.approx(28000.0, abs=5.0)
    assert before.x_true[0] == pytest.approx(28000.0, abs=5.0)
    u = s.fuel_applied
    assert u == pytest.approx(2.0 * u_healthy, rel=1e-3)  # the valve holds the loss
    for _ in range(100):
        s = loop.step(u)
    assert loop.k == 1500 and abs(s.x_true[0] - 28000.0) < 150.0  # steady: noise only
    with pytest.raises(ValueError, match="start_k"):
        PlantLoop(sc, 1, start_k=-1)
