"""The component-level model as the plant: its core, the commands built on it, the shipped data.

(The CLM's own physics: tests/test_clm.py.)
"""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from ecu.config import EcuConfig
from plant_sim.build import PlantOptions, build_plant
from plant_sim.clm import load_clm
from plant_sim.core import EngineFlags
from turbojet.cli import main as cli
from turbojet.runs import offline_run
from turbojet_shared.envelope import ModelBank, QuasiSteadyTable
from turbojet_shared.model import load_engine_data, load_model
from turbojet_shared.scenario import Reference, Scenario

QUIET = {"process_std": 0.0, "measurement_std": 0.0}


def scenario(rpm0=27000.0, steps=(), duration=3.0, **noise):
    return Scenario(name="t", duration_s=duration, seed=3,
                    reference=Reference(rpm=[(0.0, rpm0), *steps]), noise=noise or QUIET)


@pytest.fixture(scope="module")
def clm():
    return load_clm()


def test_plant_starts_trimmed_at_the_first_reference(clm):
    pc = build_plant(PlantOptions(model="clm"), scenario(22000.0), np.random.default_rng(0))
    _, fuel, out = clm.trim(22000.0)
    s0 = pc.reset()
    assert s0.x_true[0] == pytest.approx(22000.0)
    np.testing.assert_allclose(s0.x_true, out.x, rtol=1e-9)
    assert pc.u_trim == pytest.approx(fuel)
    for _ in range(50):  # holding the trim fuel holds the engine (no noise)
        s = pc.step(pc.u_trim)
    np.testing.assert_allclose(s.x_true, out.x, rtol=1e-6)
    assert s.surge_margin == pytest.approx(out.surge_margin, rel=1e-6)
    assert s.thrust_n == pytest.approx(out.thrust_N, rel=1e-6) and s.flags == EngineFlags.NONE


def test_b_scale_and_loss_scale_the_fuel_at_the_burner():
    pc = build_plant(PlantOptions(model="clm", b_scale=0.9), scenario(), np.random.default_rng(0))
    assert pc.u_trim == pytest.approx(100.0 / 0.9, rel=1e-6)  # the valve opens more for b < 1
    pc.reset()
    pc.set_actuator_loss(0.5)
    s = pc.step(pc.u_trim)
    assert s.fuel_applied == pytest.approx(pc.u_trim)
    assert s.fuel_effective == pytest.approx(0.9 * 0.5 * pc.u_trim)


def test_b_drift_changes_the_gain_over_time():
    pc = build_plant(PlantOptions(model="clm", b_drift_per_min=-0.06), scenario(),
                     np.random.default_rng(0))
    pc.reset()
    for _ in range(6000):  # one minute
        s = pc.step(pc.u_trim)
    assert s.fuel_effective == pytest.approx(0.94 * pc.u_trim, rel=1e-3)
    with pytest.raises(ValueError, match="component-level"):
        PlantOptions(model="linear", b_drift_per_min=0.1)


def test_sensors_carry_bias_and_noise_in_fractions_of_the_papers_nominal():
    sc = scenario(measurement_std=0.0004, process_std=0.0)
    y0 = np.array(load_engine_data().x0)[[0, 1, 2, 5, 6]]
    pc = build_plant(PlantOptions(model="clm"), sc, np.random.default_rng(5))
    pc.reset()
    pc.set_sensor_bias("P2", 0.02)
    ys = np.array([pc.step(pc.u_trim).y_meas.copy() - pc._x[[0, 1, 2, 5, 6]] for _ in range(3000)])
    want = np.array([0.0, 0.02 * y0[1], 0.0, 0.0, 0.0])
    assert np.all(np.abs(ys.mean(axis=0) - want) < 3e-5 * y0), ys.mean(axis=0)
    np.testing.assert_allclose(ys.std(axis=0), 0.0004 * y0, rtol=0.06)


def test_absurd_commands_are_flags_never_exceptions():
    pc = build_plant(PlantOptions(model="clm"), scenario(29000.0), np.random.default_rng(0))
    pc.reset()
    seen = EngineFlags.NONE
    for _ in range(300):  # full fuel at high speed: the rotor runs past its limit
        s = pc.step(250.0)
        seen |= s.flags
        assert np.all(np.isfinite(s.x_true)) and math.isfinite(s.surge_margin)
    assert EngineFlags.OVERSPEED in seen
    s = pc.step(float("nan"))  # a non-finite command holds the last applied fuel
    assert s.fuel_applied == 250.0
    for _ in range(100):  # fuel at its minimum: lean
        s = pc.step(30.0)
        assert np.all(np.isfinite(s.x_true))


def test_plant_refuses_a_start_the_fuel_limits_cannot_hold():
    with pytest.raises(ValueError, match="outside the fuel limits"):
        build_plant(PlantOptions(model="clm", b_scale=0.3), scenario(29000.0),
                    np.random.default_rng(0))


def test_trace_carries_surge_margin_thrust_and_flags():
    cols = offline_run(scenario(steps=[(1.0, 28000.0)]), EcuConfig(), seed=1,
                       plant=PlantOptions(model="clm"))
    sm = cols["surge_margin"]
    assert np.all(np.isfinite(sm)) and np.all(sm > 1.0)
    assert np.all(cols["thrust_n"] > 1000.0) and np.all(cols["engine_flags"] == 0)
    lin = offline_run(scenario(), EcuConfig(), seed=1)
    assert np.all(np.isnan(lin["surge_margin"]))  # the linear model has no compressor map


STEP = [(1.0, 28000.0)]


@pytest.mark.parametrize("controller", ["pi", "smc"])
def test_the_paper_ecu_holds_a_step_on_the_clm(controller):
    """Issue 8: the existing ECU (paper model) holds 27 000 -> 28 000 rpm on the CLM, stably.
    Its controllers on the raw RPM settle; with its FD on (FTC), the paper's one linear model
    is not the CLM and the FD reports faults that are not there (docs/fd.md) -- still stable,
    which is what the envelope ECU (next test) repairs."""
    sc = scenario(steps=STEP, duration=8.0, process_std=0.0004, measurement_std=0.0004)
    for ftc in (False, True):
        cfg = EcuConfig(controller=controller, ecu_model="paper", ftc=ftc)
        cols = offline_run(sc, cfg, seed=2, plant=PlantOptions(model="clm"))
        err = cols["rpm_true"] - cols["rpm_ref"]
        late = cols["t"] > 6.0
        assert np.abs(err[cols["t"] > 1.0]).max() < 1200.0  # no runaway
        assert np.std(cols["fuel_cmd"][late]) < 5.0 and np.std(err[late]) < 40.0  # steady
        if not ftc:
            assert np.abs(err[late]).mean() < 60.0  # settled on the new reference


@pytest.mark.parametrize("controller", ["pi", "smc"])
def test_the_envelope_ecu_holds_the_step_with_its_fd_on(controller):
    sc = scenario(steps=STEP, duration=8.0, process_std=0.0004, measurement_std=0.0004)
    cols = offline_run(sc, EcuConfig(controller=controller, ecu_model="envelope"), seed=2,
                       plant=PlantOptions(model="clm"))
    err = cols["rpm_true"] - cols["rpm_ref"]
    assert np.abs(err[cols["t"] > 6.0]).mean() < 60.0
    assert not np.any(cols["act_detected"]) and not np.any(cols["sens_detected"])


def test_linearize_writes_engine_files_that_match_the_clm(tmp_path, clm, capsys):
    assert cli(["linearize", "--plant-model", "clm", "--rpm", "27000", "--out",
                str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "reconstructed (engine.toml)" in printed and "eigenvalues" in printed
    m = load_model(tmp_path / "linear.toml")  # engine.toml's schema, validated on load
    lp = clm.linearize(27000.0)
    np.testing.assert_allclose(m.A, lp.A, rtol=1e-12)
    np.testing.assert_allclose(m.B[:, 0], lp.B, rtol=1e-12)
    assert m.u0 == pytest.approx(lp.u0) and np.all(m.state_dc_gain() > 0)
    # independently: the steady-state gain is the slope of the trims
    _, u1, o1 = clm.trim(26900.0)
    _, u2, o2 = clm.trim(27100.0)
    slope = (o2.x - o1.x) / (u2 - u1)
    np.testing.assert_allclose(m.state_dc_gain(), slope, rtol=5e-3)


def test_linearize_grid_writes_one_file_per_speed_and_the_table(tmp_path):
    assert cli(["linearize", "--plant-model", "clm", "--grid", "20000:21000:500", "--out",
                str(tmp_path), "--ratios", "0.8:1.2:0.2"]) == 0
    assert sorted(p.name for p in tmp_path.glob("linear_*.toml")) == [
        "linear_20000.toml", "linear_20500.toml", "linear_21000.toml"]
    table = QuasiSteadyTable.load(tmp_path)
    assert table.ratio.tolist() == [0.8, 1.0, 1.2] and table.gas.shape == (3, 3, 6)
    assert ModelBank.load(tmp_path).rpm.tolist() == [20000.0, 20500.0, 21000.0]


@pytest.mark.parametrize("bad", ["20000:19000:500", "a:b:c", "1:2"])
def test_linearize_refuses_a_bad_grid(tmp_path, bad, capsys):
    with pytest.raises(SystemExit) as e:
        cli(["linearize", "--grid", bad, "--out", str(tmp_path)])
    assert e.value.code == 2 and "--grid" in capsys.readouterr().err


def test_envelope_command_writes_a_physical_table(tmp_path):
    assert cli(["envelope", "--plant-model", "clm", "--out", str(tmp_path),
                "--rpm", "19000:29000:2000"]) == 0
    rows = list(csv.DictReader((tmp_path / "envelope.csv").open()))
    for c in ("rpm", "fuel", "P2", "T2", "P3", "T3", "P4", "T4", "surge_margin", "thrust_N"):
        assert c in rows[0]
    col = {c: np.array([float(r[c]) for r in rows]) for c in rows[0]}
    for c in ("fuel", "T3", "P2", "thrust_N"):
        assert np.all(np.diff(col[c]) > 0), c
    assert np.all(col["surge_margin"] > 1.0)
    assert abs(col["rotor_pole"][0]) < abs(col["rotor_pole"][-1])  # slower rotor at idle
    assert (tmp_path / "envelope.png").stat().st_size > 10_000


def test_shipped_envelope_data_is_the_clms(clm):
    """turbojet_shared/data/envelope must be regenerated when the CLM changes
    (turbojet linearize --plant-model clm --grid 16000:31000:500 --out ...)."""
    bank, table = ModelBank.load(), QuasiSteadyTable.load()
    for rpm in (19000.0, 27000.0):
        i = int(np.flatnonzero(bank.rpm == rpm)[0])
        lp = clm.linearize(rpm)
        np.testing.assert_allclose(bank.models[i].x0, lp.x0, rtol=1e-9)
        assert bank.u0[i] == pytest.approx(lp.u0, rel=1e-9)
        j = int(np.flatnonzero(np.isclose(table.ratio, 1.2))[0])
        _, out = clm.gas_path(clm.trim(rpm)[0], 1.2 * lp.u0)
        np.testing.assert_allclose(table.gas[np.flatnonzero(table.rpm == rpm)[0], j],
                                   out.x[1:], rtol=1e-7)
