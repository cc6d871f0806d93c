"""The physical rotor (issue 25 item 5): the CLM with a rotor of this engine's size, its own
envelope data and design values, paired with the ECU by the rig."""

from __future__ import annotations

import numpy as np
import pytest

from ecu.config import EcuConfig
from ecu.core import EcuCore
from plant_sim.build import PlantOptions
from plant_sim.clm import ClmError, load_clm
from turbojet.commands.linearize import engine_file_dict
from turbojet.metrics import compute_metrics
from turbojet.runs import offline_run
from turbojet.sim import told_hardware
from turbojet_shared.envelope import DesignValues, ModelBank, physical_envelope_dir
from turbojet_shared.model import load_engine_data, load_model
from turbojet_shared.scenario import Fault, Reference, Scenario


def test_the_physical_rotor_is_eight_times_heavier_and_its_data_are_its_own():
    light, heavy = load_clm(), load_clm(rotor="physical")
    assert heavy.cfg.rotor.inertia == pytest.approx(8.0 * light.cfg.rotor.inertia, rel=1e-3)
    # the shipped folder is what `turbojet linearize --plant-model clm-physical` writes
    lp = heavy.linearize(27000.0)
    shipped = load_model(physical_envelope_dir() / "linear_27000.toml")
    fresh = engine_file_dict(lp, "x", load_engine_data().fuel.model_dump())
    assert np.allclose(np.array(fresh["A"]), shipped.A, rtol=1e-9, atol=1e-12)
    pole = max(np.linalg.eigvals(shipped.A).real)
    assert pole == pytest.approx(-2.6, abs=0.05)  # the light rotor's: -20.8
    assert ModelBank.load(physical_envelope_dir()).rpm.size == 31
    with pytest.raises(ClmError, match="unknown rotor"):
        load_clm(rotor="feather")


def test_the_rig_gives_the_ecu_that_engines_data_and_its_tuning():
    sc = Scenario(name="x", duration_s=1.0, reference=Reference(rpm=[(0.0, 27000.0)]))
    cfg = told_hardware(EcuConfig(ecu_model="envelope"), PlantOptions(model="clm-physical"), sc)
    assert cfg.envelope_dir == str(physical_envelope_dir())
    # this engine's fuel system (40 ms after 8 ms, on by default), which the ECU is told
    assert cfg.dynamics.values() == (0.04, 0.008, 0.0, 0.0)
    light_cfg = told_hardware(EcuConfig(ecu_model="envelope"), PlantOptions(model="clm"), sc)
    assert light_cfg.envelope_dir is None and light_cfg.dynamics.values() == (0.0,) * 4
    phi = DesignValues.load(physical_envelope_dir()).smc.phi
    assert phi == pytest.approx(-5.64)
    core = EcuCore(load_model().discretize(0.01), sc.reference, cfg)
    assert core.config.smc.phi == pytest.approx(phi)  # the folder's, the config kept the default
    mine = cfg.model_copy(update={"smc": cfg.smc.model_copy(update={"phi": -9.0})})
    assert EcuCore(load_model().discretize(0.01), sc.reference, mine).config.smc.phi == -9.0
    assert (core.config.pi.kp, core.config.pi.ki) == (0.064, 0.16)  # x 8: same bandwidth
    # an explicit choice is kept, even the paper's own values; the PI pair is one unit
    paper = cfg.model_copy(update={"smc": cfg.smc.model_copy(update={"phi": -45.0}),
                                   "pi": cfg.pi.model_copy(update={"kp": 0.008, "ki": 0.02})})
    c2 = EcuCore(load_model().discretize(0.01), sc.reference, paper).config
    assert (c2.smc.phi, c2.pi.kp, c2.pi.ki) == (-45.0, 0.008, 0.02)
    half = cfg.model_copy(update={"pi": cfg.pi.model_copy(update={"kp": 0.02})})
    c3 = EcuCore(load_model().discretize(0.01), sc.reference, half).config
    assert (c3.pi.kp, c3.pi.ki) == (0.02, 0.02)  # the other gain the paper's, not the folder's
    light = EcuCore(load_model().discretize(0.01), sc.reference, EcuConfig()).config
    assert (light.smc.phi, light.pi.kp, light.pi.ki) == (-45.0, 0.008, 0.02)
    assert DesignValues.load().smc.phi is None  # the light rotor's folder has none


def test_on_the_physical_rotor_the_smc_accommodates_smoothly_and_beats_a_tuned_pi():
    """A 20 % loss at 27 000 rpm (measured, seed 1; inside the accommodation cap's authority
    there, ~23 %: a 35 % loss is held at ~21 800 rpm by the cap, SMC and PI alike -- docs/ftc.md
    "Accommodation cap"), through this rotor's default fuel system (40 ms after 8 ms):
    SMC-FTC peak 81 rpm, no false alarm, a smooth fuel command (std of its second difference
    0.26 g/s; the light rotor's reaching rate chattered and named T4 noisy). The PI tuned for
    this rotor (design.toml, same nominal bandwidth) peaks at 349 rpm (0.23); the paper's
    untuned gains at 991 (0.08). (Without the fuel system: 70 / 275 / 950.)"""
    sc = Scenario(name="h", duration_s=9.0, seed=1, reference=Reference(rpm=[(0.0, 27000.0)]),
                  faults=[Fault(target="actuator", kind="loss", onset_s=5.0, magnitude=0.2)])
    peaks = {}
    for name, cfg in (("smc", {}), ("pi", {"controller": "pi"}),
                      ("paper-pi", {"controller": "pi", "pi": {"kp": 0.008, "ki": 0.02}})):
        c = offline_run(sc, EcuConfig(ecu_model="envelope", **cfg), seed=1,
                        plant=PlantOptions(model="clm-physical"))
        w = (c["t"] >= 5.0) & (c["t"] < 8.0)
        peaks[name] = float(np.max(np.abs(c["rpm_true"][w] - 27000.0)))
        m = compute_metrics(c, scenario="h", seed=1, faults=list(sc.faults), method="glr")
        assert m["faults"][0]["detected"]
        if name == "smc":
            assert m["false_alarms"] == 0
            u = c["fuel_cmd"][100:500]
            assert np.std(u[2:] - 2 * u[1:-1] + u[:-2]) < 1.0
    assert peaks["smc"] < 0.3 * peaks["pi"] and peaks["pi"] < 0.5 * peaks["paper-pi"]
