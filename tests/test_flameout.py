"""A flameout that extinguishes (issue 25 item 4): the CLM's combustor goes out and stays out;
the ECU annunciates it and never diagnoses it as a sensor fault."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from ecu.config import EcuConfig, FlameoutConfig
from ecu.fd.flameout import FlameoutMonitor
from ecu.status import Mode
from plant_sim.build import PlantOptions
from plant_sim.core import EngineFlags
from turbojet.metrics import compute_metrics
from turbojet.runs import offline_run
from turbojet_shared.scenario import Fault, Reference, Scenario


def _monitor(**kw) -> FlameoutMonitor:
    c = FlameoutConfig(**kw)
    return FlameoutMonitor(dt_lit=c.dt_lit, confirm_ticks=c.confirm_ticks, drop_rpm=c.drop_rpm,
                           sub_idle_rpm=c.sub_idle_rpm)


def _y(rpm: float, t2: float, t4: float) -> np.ndarray:
    return np.array([rpm, 3000.0, t2, 1500.0, t4])


def test_a_cold_turbine_with_the_speed_falling_is_a_flameout():
    m = _monitor()
    for _ in range(5):
        assert not m.check(_y(19000.0, 120.0, 640.0)) and not m.suspect
    seen = []
    for k, rpm in enumerate((17800.0, 16400.0, 15000.0, 13800.0)):
        seen.append(m.check(_y(rpm, 110.0, 100.0 - k)))
        if not seen[-1]:
            assert m.suspect  # the fault diagnosis is held meanwhile
    assert seen == [False, False, True, True]  # confirm_ticks = 3
    assert m.check(_y(25000.0, 120.0, 700.0))  # latched: no relight


def test_a_t4_reading_low_with_the_speed_held_is_no_flameout():
    """A T4 sensor reading low (no modelled fault gets there, but a gain fault could): the
    speed does not confirm it, the suspicion ends after 2 x confirm_ticks and is not raised
    again until T4 - T2 has been above dt_lit -- the fault diagnosis judges the sensor."""
    m = _monitor()
    m.check(_y(19000.0, 120.0, 640.0))
    flags = []
    for _ in range(12):
        flags.append((m.check(_y(19000.0 + np.random.default_rng(0).normal(0, 50), 120.0,
                                 150.0)), m.suspect))
    assert not any(f for f, _ in flags)
    assert [s for _, s in flags][:6] == [True] * 5 + [False]
    assert not any(s for _, s in flags[6:])
    assert not m.check(_y(19000.0, 120.0, 640.0))  # T4 back: armed again
    assert not m.check(_y(18900.0, 120.0, 100.0)) and m.suspect
    # while refuted, a speed below sub-idle still confirms a flameout
    m2 = _monitor()
    m2.check(_y(19000.0, 120.0, 640.0))
    for _ in range(7):
        m2.check(_y(19000.0, 120.0, 150.0))
    assert not m2.flameout and not m2.suspect
    assert m2.check(_y(9000.0, 60.0, 70.0))


def test_missing_samples_and_bad_settings():
    m = _monitor()
    assert not m.check(np.full(5, np.nan)) and not m.suspect
    with pytest.raises(ValidationError, match="confirm_ticks"):
        FlameoutConfig(confirm_ticks=0)
    with pytest.raises(ValueError, match="dt_lit"):
        FlameoutMonitor(dt_lit=0.0, confirm_ticks=3, drop_rpm=300.0, sub_idle_rpm=0.0)


def _loss70(ctl: str, duration: float = 6.0, clear: bool = False):
    faults = [Fault(target="actuator", kind="loss", onset_s=3.0, magnitude=0.7)]
    if clear:
        faults.append(Fault(target="actuator", kind="loss", onset_s=4.0, magnitude=0.0))
    sc = Scenario(name="fo", duration_s=duration, seed=1,
                  reference=Reference(rpm=[(0.0, 19000.0)]), faults=faults)
    return sc, offline_run(sc, EcuConfig(ecu_model="envelope", controller=ctl), seed=1,
                           plant=PlantOptions(model="clm"))


@pytest.mark.parametrize("ctl", ["smc", "pi"])
def test_a_lean_blowout_goes_out_is_annunciated_and_is_no_sensor_fault(ctl):
    """A 70 % loss at 19 000 rpm puts the fuel-air ratio at 0.3 x 0.0164 = 0.0049, below the
    lean limit 0.006: the combustor goes out in that sample and stays out -- even when the loss
    clears a second later (no relight); the rotor runs down. The ECU says FLAMEOUT within
    0.05 s (measured 0.03), takes the fuel to the metering minimum, and names no sensor and
    fails none at any tick."""
    sc, c = _loss70(ctl, clear=True)
    out = (c["engine_flags"].astype(int) & int(EngineFlags.FLAMEOUT)) > 0
    first = int(np.argmax(out))
    assert c["t"][first] == pytest.approx(3.01) and np.all(out[first:])
    assert c["t4_true"][-1] - c["t2_true"][-1] < 50.0  # cold turbine to the end
    assert c["rpm_true"][-1] < 3000.0  # the rotor ran down, loss cleared or not
    fo = np.flatnonzero(c["mode"] == Mode.FLAMEOUT)
    assert fo.size and c["t"][fo[0]] - c["t"][first] <= 0.05
    assert np.all(c["mode"][fo[0]:] == Mode.FLAMEOUT)
    assert not np.any(c["sens_detected"]) and np.nanmax(c["sensors_failed"]) == 0
    assert np.all(c["isolated"][fo[0]:] == 0)
    assert c["fuel_cmd"][-1] == pytest.approx(30.0)  # engine.toml [fuel] min
    m = compute_metrics(c, scenario=sc.name, seed=1, faults=list(sc.faults), method="glr")
    assert m["flameout"]["plant_s"] == pytest.approx(3.01)
    assert 0.0 < m["flameout"]["delay_s"] <= 0.05
    assert m["faults"][0]["detected"]  # the loss that blew it out was found first (3.01 s)


def test_no_flameout_in_the_paper_design_and_none_without_one():
    """The paper's linear model has no combustor: no monitor there, and a batch refuses one; a
    healthy envelope run never suspects a flameout (no metrics block)."""
    from ecu.batch import EcuBatch
    from turbojet_shared.model import load_model
    with pytest.raises(ValueError, match="no combustor"):
        EcuBatch(load_model(), Reference(rpm=[(0.0, 27000.0)]),
                 EcuConfig(flameout={"enabled": True}), n=2)
    sc = Scenario(name="ok", duration_s=3.0, seed=1, reference=Reference(rpm=[(0.0, 19000.0)]))
    c = offline_run(sc, EcuConfig(ecu_model="envelope"), seed=1, plant=PlantOptions(model="clm"))
    assert Mode.FLAMEOUT not in set(c["mode"].astype(int))
    assert "flameout" not in compute_metrics(c, scenario="ok", seed=1, faults=[], method="glr")


def test_a_distrusted_sensor_is_no_evidence_and_a_refuted_latch_is_left():
    """Review findings: a T4 the FD distrusts starts no suspicion; the speed a suspicion is
    measured from is the tick before it, not one from long ago; a latched FLAMEOUT whose engine
    shows it burns (hot again, the speed not falling) is left."""
    m = _monitor()
    m.check(_y(19000.0, 120.0, 640.0))
    for _ in range(5):
        assert not m.check(_y(15000.0, 110.0, 50.0), trusted=False) and not m.suspect
    m = _monitor()
    m.check(_y(21000.0, 120.0, 640.0))
    for _ in range(7):  # refuted: cold, speed steady
        m.check(_y(21000.0, 120.0, 150.0))
    rpm = 21000.0
    for _ in range(20):  # a slow decel, warm again
        rpm -= 5.0
        m.check(_y(rpm, 120.0, 640.0))
    seen = [m.check(_y(rpm - 5.0 * k, 120.0, 150.0)) for k in range(1, 4)]
    assert not any(seen)  # 15 rpm over the suspicion, not 500 since the refutation
    m = _monitor()
    m.check(_y(19000.0, 120.0, 640.0))
    for r in (17000.0, 15000.0, 13000.0):
        m.check(_y(r, 110.0, 90.0))
    assert m.flameout
    for _ in range(14):
        assert m.check(_y(13000.0, 110.0, 500.0))
    assert not m.check(_y(13000.0, 110.0, 500.0))  # 15 hot ticks with the speed held


def test_a_t4_biased_low_and_failed_is_no_flameout_on_a_decel():
    """A review's case: a T4 bias drifting to -30 % (failed by the FD at 8.4 s), then a step
    from 26 000 to 19 000 rpm: the lit engine's T4 - T2 falls to ~270 K in the decel, 45 K as
    read, and the speed falls fast -- before, a FLAMEOUT was declared on the burning engine and
    the fuel cut to the minimum (8 000 rpm at the end). The FD distrusts T4: no FLAMEOUT."""
    c = _t4_low_run()
    assert Mode.FLAMEOUT not in set(c["mode"].astype(int))
    assert np.min(c["rpm_true"][c["t"] > 13.0]) > 17000.0  # the fuel was not cut (8 000 rpm)


def _t4_low_run():
    sc = Scenario(name="t4low", duration_s=16.0, seed=1,
                  reference=Reference(rpm=[(0.0, 26000.0), (12.0, 19000.0)]),
                  faults=[Fault(target="T4", kind="bias", onset_s=2.0, magnitude=-0.3,
                                ramp_s=10.0)])
    return offline_run(sc, EcuConfig(ecu_model="envelope"), seed=1,
                       plant=PlantOptions(model="clm"))


@pytest.mark.xfail(strict=True, reason="issue 24 item 7: with T4 failed (the model stands in), "
                   "the GLR accepts the mismatch as biases of RPM, P2, T2, P4 (+4-6 %) and the "
                   "speed loop runs on the biased RPM: 1.2 krpm (75b33f3) / 1.7 krpm (2c68e58) "
                   "above the reference")
def test_a_failed_t4_leaves_the_other_sensors_healthy():
    """The same run: once T4 is failed, no other sensor is biased by the residual it leaves
    and the engine holds its reference."""
    c = _t4_low_run()
    assert abs(np.mean(c["rpm_true"][c["t"] > 15.0]) - 19000.0) < 300.0


def test_the_rig_logs_a_flameout_and_decodes_mode_8(tmp_path):
    """Both processes on the broker (lockstep): the plant logs the flag change (before, its log
    call passed 'event' twice and the plant process died at the first engine-flag change); the
    bus log decodes to FLAMEOUT and metrics.json has the flameout block."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    scn = tmp_path / "fo.toml"
    scn.write_text('name = "fo-rig"\nduration_s = 5.0\nseed = 1\n[reference]\n'
                   'rpm = [[0.0, 19000.0]]\n[[faults]]\ntarget = "actuator"\nkind = "loss"\n'
                   'onset_s = 3.0\nmagnitude = 0.7\n')
    out = tmp_path / "rig"
    proc = subprocess.run([sys.executable, "-m", "turbojet", "run", "--scenario", str(scn),
                           "--bus", "remote", "--mode", "lockstep", "--plant-model", "clm",
                           "--out", str(out)], cwd=Path(__file__).resolve().parents[1],
                          capture_output=True, text=True, timeout=240, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["flameout"]["plant_s"] == pytest.approx(3.01)
    assert 0.0 < m["flameout"]["delay_s"] <= 0.05
    plant_log = [json.loads(ln) for ln in (out / "plant.log").read_text().splitlines()
                 if ln.startswith("{")]
    assert any(e.get("event") == "engine_event" and e.get("flag") == "flameout"
               for e in plant_log)


def test_a_refuted_flameout_resumes_control_and_says_so(monkeypatch):
    """The core's side of the latch's exit: a FLAMEOUT forced on a burning engine (the monitor
    told so directly) is left when T4 - T2 stays hot with the speed held; the event says it and
    the speed loop takes the engine back to its reference."""
    from ecu.core import EcuCore
    from turbojet.sim import run_closed_loop

    cores: list[EcuCore] = []
    orig = EcuCore.__init__

    def grab(self, *a, **kw):
        orig(self, *a, **kw)
        cores.append(self)

    monkeypatch.setattr(EcuCore, "__init__", grab)
    events = []

    def on_tick(k, st):
        if k == 200:
            cores[0].flameout.flameout = True  # a false annunciation
        events.extend(e for e in st.events if e[0].startswith("flameout"))

    sc = Scenario(name="r", duration_s=6.0, seed=1, reference=Reference(rpm=[(0.0, 19000.0)]))
    tr = run_closed_loop(sc, EcuConfig(ecu_model="envelope"), plant=PlantOptions(model="clm"),
                         on_tick=on_tick).as_dict()
    assert ("flameout", "burner") in events and ("flameout_refuted", "burner") in events
    fo = np.flatnonzero(tr["mode"] == Mode.FLAMEOUT)
    assert fo.size and fo.size <= 30  # left within 15 hot ticks (+ the annunciation's)
    assert abs(np.mean(tr["rpm_true"][tr["t"] > 5.0]) - 19000.0) < 100.0
