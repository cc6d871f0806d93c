"""What a real engine brings to the plant: fuel-system and sensor dynamics, component health, the
fault kinds beyond loss and bias (plant_sim/hardware.py, turbojet_shared/dynamics.py), and the
ECU's model of the known dynamics (ecu/core.py)."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
from scipy import signal

from plant_sim.build import PlantOptions, build_plant
from plant_sim.clm import load_clm
from plant_sim.hardware import SensorChain
from turbojet_shared.cliargs import health_arg
from turbojet_shared.dynamics import FuelSystem
from turbojet_shared.model import SENSORS, TS
from turbojet_shared.scenario import (
    Fault,
    FaultSchedule,
    PlantConditions,
    Reference,
    Scenario,
    ScenarioError,
    load_scenario,
)


def _interval_means_lsim(u: np.ndarray, lag: float, delay: float, u_init: float) -> np.ndarray:
    """Independent computation: scipy's lsim of 1/(lag s + 1) on a fine grid of the delayed
    piecewise-constant valve signal, averaged over each 10 ms interval."""
    fine = 400
    t = np.arange(len(u) * fine) * (TS / fine) + TS / (2 * fine)
    k = np.floor((t - delay) / TS + 1e-12).astype(int)
    v = np.where(k < 0, u_init, u[np.clip(k, 0, None)])
    _, z, _ = signal.lsim(([1.0], [lag, 1.0]), v - u_init, t, interp=False)
    return (z + u_init).reshape(len(u), fine).mean(axis=1)


@pytest.mark.parametrize("lag,delay", [(0.04, 0.008), (0.03, 0.0), (0.05, 0.023)])
def test_fuel_system_means_equal_an_independent_simulation(lag, delay):
    rng = np.random.default_rng(5)
    u = 60.0 + 25.0 * rng.standard_normal(30)
    fs = FuelSystem(1, TS, lag, delay)
    fs.reset(60.0)
    ours = np.array([fs.step(np.array([x]))[0] for x in u])
    ref = _interval_means_lsim(u, lag, delay, 60.0)
    assert np.max(np.abs(ours - ref)) < 0.02  # the fine grid's own error is ~1e-2 g/s
    assert np.max(np.abs(ours - u)) > 5.0  # and the lag is not a pass-through


@pytest.mark.parametrize("lag,delay", [(0.05, 0.008), (0.02, 0.0)])
def test_fuel_system_is_affine_in_its_state(lag, delay):
    """mean = A_m z + B_m, z' = A_s z + B_s (the form the actuator filter carries): a second
    fuel system fed the same valve from another lag state differs by exactly A x the state's
    difference; B is the response from a zero state."""
    rng = np.random.default_rng(3)
    u = 60.0 + 25.0 * rng.standard_normal(20)
    a, b, affine = (FuelSystem(1, TS, lag, delay) for _ in range(3))
    a.reset(60.0), b.reset(60.0), affine.reset(60.0)
    am, as_ = affine.free_response()
    assert as_ == pytest.approx(np.exp(-TS / lag)) and am == pytest.approx(lag * (1 - as_) / TS)
    for fs in (a, b, affine):  # one valve history for all three
        fs.step(np.array([95.0]))
    b._z[:] = a._z + 7.0  # b's lag state 7 g/s above a's
    for x in u:
        za = float(a._z[0])
        ma, mb = a.step(np.array([x]))[0], b.step(np.array([x]))[0]
        bm, bs = affine.zero_state_step(np.array([x]))
        assert mb - ma == pytest.approx(am * (float(b._z[0]) - float(a._z[0])) / as_)
        assert ma == pytest.approx(am * za + bm[0]) and a._z[0] == pytest.approx(as_ * za + bs[0])
    assert FuelSystem(1, TS).free_response() == (0.0, 0.0)


def test_fuel_system_pure_delay_and_none():
    fs = FuelSystem(2, TS, 0.0, 0.015)  # 1.5 samples: half of u[k-2], half of u[k-1]
    fs.reset(np.array([10.0, 10.0]))
    out = [fs.step(np.array([20.0, 30.0])).copy() for _ in range(3)]
    assert np.allclose(out[0], [10.0, 10.0])
    assert np.allclose(out[1], [15.0, 20.0])
    assert np.allclose(out[2], [20.0, 30.0])
    off = FuelSystem(1, TS)
    assert not off.active and off.step(np.array([42.0]))[0] == 42.0
    with pytest.raises(ValueError, match="fuel lag"):
        FuelSystem(1, TS, -0.1)


def test_sensor_chain_lags_and_faults():
    ch = SensorChain(1, TS, [0.0, 0.0, 0.0, 0.0, 1.0])
    y = np.array([[1.0, 2.0, 3.0, 4.0, 100.0]])
    ch.lag(y)
    assert y[0, 4] == 100.0  # the first sample sets the steady state
    for _ in range(100):  # 1 s of a step to 200 degC: 1 - e^-1 of the way
        y = np.array([[1.0, 2.0, 3.0, 4.0, 200.0]])
        ch.lag(y)
    assert y[0, 4] == pytest.approx(100.0 + 100.0 * (1.0 - math.exp(-1.0)), rel=1e-9)
    assert y[0, :4].tolist() == [1.0, 2.0, 3.0, 4.0]
    # gain, stuck, extra noise on the reading
    z = np.zeros((1, 5))
    draws = np.ones((1, 5))
    v = np.full((1, 5), 0.1)
    y_nom = np.full((1, 5), 10.0)
    gain = np.array([[0.1, 0, 0, 0, 0]])
    extra = np.array([[0, 0.01, 0, 0, 0]])
    stuck = np.array([[False, False, True, False, False]])
    reading = np.array([[5.0, 5.0, 7.0, 5.0, 5.0]])
    ch.faults(reading, gain, stuck, extra, reading.copy(), draws, v, y_nom)
    assert reading[0, 0] == pytest.approx(5.5)
    assert reading[0, 1] == pytest.approx(5.0 + math.sqrt(0.01 + 0.01) - 0.1)
    assert reading[0, 2] == 7.0
    later = np.array([[5.0, 5.0, 9.0, 5.0, 5.0]])
    ch.faults(later, z, stuck, z, later.copy(), draws, v, y_nom)
    assert later[0, 2] == 7.0  # frozen at the reading of the onset
    released = np.array([[5.0, 5.0, 9.0, 5.0, 5.0]])
    ch.faults(released, z, np.zeros((1, 5), bool), z, released.copy(), draws, v, y_nom)
    assert released[0, 2] == 9.0


def test_fault_schedule_ramps_kinds_and_clears():
    fs = FaultSchedule([
        Fault(target="T4", kind="bias", onset_s=1.0, magnitude=0.02, ramp_s=1.0),
        Fault(target="T4", kind="bias", onset_s=3.0, magnitude=0.0),
        Fault(target="P2", kind="gain", onset_s=0.5, magnitude=-0.05),
        Fault(target="RPM", kind="stuck", onset_s=0.5, magnitude=1.0),
        Fault(target="RPM", kind="stuck", onset_s=0.8, magnitude=0.0),
        Fault(target="P4", kind="noise", onset_s=0.2, magnitude=0.004),
        Fault(target="actuator", kind="rate_limit", onset_s=0.1, magnitude=50.0),
        Fault(target="actuator", kind="loss", onset_s=2.0, magnitude=0.3, ramp_s=0.5),
    ])
    seen = {}
    for k in range(400):
        fs.advance(k)
        seen[k] = (fs.beta, fs.bias[4], fs.gain[1], bool(fs.stuck[0]), fs.noise[3],
                   fs.valve_rate)
    assert seen[150][1] == pytest.approx(0.01)  # half-way up the ramp
    assert seen[250][1] == pytest.approx(0.02)
    assert seen[300][1] == 0.0  # the clear ends it at once
    assert seen[225][0] == pytest.approx(0.15) and seen[399][0] == pytest.approx(0.3)
    assert seen[60][2] == -0.05 and seen[60][3] and not seen[90][3]
    assert seen[30][4] == 0.004 and seen[5][5] == math.inf and seen[30][5] == 50.0


def test_scenario_schema_names_what_is_wrong(tmp_path):
    def bad(text: str, words: str) -> None:
        p = tmp_path / "s.toml"
        p.write_text('name = "x"\nduration_s = 5.0\n[reference]\nrpm = [[0.0, 27000.0]]\n'
                     + text)
        with pytest.raises(ScenarioError, match=words):
            load_scenario(p)

    bad('[[faults]]\ntarget = "RPM"\nkind = "loss"\nonset_s = 1.0\nmagnitude = 0.1\n',
        "takes kind 'bias' | 'gain' | 'stuck' | 'noise'")
    bad('[[faults]]\ntarget = "T4"\nkind = "gain"\nonset_s = 1.0\nmagnitude = 0.1\n'
        'ramp_s = 2.0\n', "ramp_s is for kinds")
    bad('[[faults]]\ntarget = "T4"\nkind = "stuck"\nonset_s = 1.0\nmagnitude = 0.5\n',
        "1 \\(stuck\\) or 0")
    bad('[plant]\nhealth = { etac = -0.5 }\n', "health.etac")
    bad('[plant]\nhealth = { efficiency = -0.01 }\n', "health.efficiency")
    bad('[plant]\nt4_lag_s = -1.0\n', "t4_lag_s")
    ok = tmp_path / "ok.toml"
    ok.write_text('name = "x"\nduration_s = 5.0\n[reference]\nrpm = [[0.0, 27000.0], '
                  '[2.0, 28000.0]]\ninterpolate = true\n[plant]\nhealth = { etac = -0.02 }\n'
                  'fuel_lag_s = 0.04\n')
    sc = load_scenario(ok)
    assert sc.plant.health == {"etac": -0.02} and sc.plant.fuel_lag_s == 0.04
    assert sc.reference.at(1.0) == pytest.approx(27500.0)


def test_health_option_parsing():
    assert health_arg("etac=-0.02, flowc=-0.03") == {"etac": -0.02, "flowc": -0.03}
    for text, words in (("etac", "name=fraction"), ("eta=-0.1", "name=fraction"),
                        ("etac=x", "expected a number"), ("etac=nan", "finite")):
        with pytest.raises(argparse.ArgumentTypeError, match=words):
            health_arg(text)


def test_component_health_moves_the_steady_engine():
    """The CLM's map scalars as health parameters: a worn compressor needs more fuel for the
    same speed and runs hotter; healthy again gives back the calibrated engine."""
    clm = load_clm()
    _, fuel0, out0 = clm.trim(27000.0)
    clm.set_health(etac=-0.02)
    _, fuel1, out1 = clm.trim(27000.0)
    assert fuel1 > fuel0 * 1.03 and out1.x[6] > out0.x[6] + 20.0  # T4 (degC)
    clm.set_health()
    _, fuel2, _ = clm.trim(27000.0)
    assert fuel2 == pytest.approx(fuel0, rel=1e-9)
    with pytest.raises(ValueError, match="health etat"):
        clm.set_health(etat=0.7)


def _scenario(**plant) -> Scenario:
    return Scenario(name="hw", duration_s=1.0, reference=Reference(rpm=[(0.0, 27000.0)]),
                    plant=PlantConditions(**plant))


def test_plant_conditions_command_line_over_scenario_and_clm_only_health():
    from turbojet_shared.model import ModelError

    sc = _scenario(fuel_lag_s=0.05, t4_lag_s=1.0)
    opts = PlantOptions(model="clm", conditions=PlantConditions(t4_lag_s=0.3))
    from plant_sim.build import hardware

    _, lag, delay, lags = hardware(opts, sc)
    assert (lag, delay, lags[4]) == (0.05, 0.0, 0.3)
    with pytest.raises(ModelError, match="component-level"):
        build_plant(PlantOptions(), _scenario(health={"etat": -0.01}), np.random.default_rng(1))


def test_worn_clm_plant_starts_trimmed_and_stuck_valve_holds():
    sc = _scenario(health={"etac": -0.02, "etat": -0.01})
    p = build_plant(PlantOptions(model="clm"), sc, np.random.default_rng(1))
    s0 = p.reset()
    healthy = build_plant(PlantOptions(model="clm"), _scenario(), np.random.default_rng(1))
    assert p.u_trim > healthy.u_trim * 1.02  # the worn engine needs more fuel at 27 krpm
    assert abs(s0.x_true[0] - 27000.0) < 1e-6
    s = None
    for _ in range(20):
        s = p.step(p.u_trim)
    assert abs(s.x_true[0] - 27000.0) < 50.0  # ... and holds its speed on it
    p.valve_stuck = True
    s = p.step(p.u_trim * 2.0)
    assert s.fuel_applied == pytest.approx(p.u_trim)


def test_linear_plant_unchanged_without_hardware_and_lagged_t4_with():
    """No condition set: the paper's plant, bit for bit. A thermocouple lag slows the T4
    reading of a fuel step and nothing else."""
    from plant_sim.core import PlantCore
    from turbojet_shared.model import load_model

    m = load_model().discretize(TS)
    a = PlantCore(m, np.random.default_rng(3))
    b = build_plant(PlantOptions(), _scenario(), np.random.default_rng(3))
    c = build_plant(PlantOptions(), _scenario(t4_lag_s=1.0), np.random.default_rng(3))
    ya, yb, yc = [], [], []
    for p, out in ((a, ya), (b, yb), (c, yc)):
        p.reset()
        for k in range(50):
            out.append(p.step(m.u0 * (1.2 if k >= 10 else 1.0)).y_meas.copy())
    ya, yb, yc = map(np.array, (ya, yb, yc))
    assert np.array_equal(ya, yb)
    t4 = SENSORS.index("T4")
    assert np.array_equal(ya[:, :t4], yc[:, :t4])
    jump_fast = ya[15, t4] - ya[5, t4]
    jump_lagged = yc[15, t4] - yc[5, t4]
    assert jump_fast > 10.0 and jump_lagged < 0.2 * jump_fast
