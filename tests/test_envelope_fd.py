"""Fault diagnosis over the envelope (issue 9) on the CLM plant with the envelope ECU.

A representative subset of ``benchmarks/envelope_acceptance.py`` (the whole sweep prints its
figures there and in docs/fd.md), plus the mechanisms one by one: health baseline, capped holds,
refined estimates, failed sensors.
"""

from __future__ import annotations

import numpy as np
import pytest

from ecu.config import EcuConfig
from ecu.fd.supervisor import Supervisor
from ecu.status import Mode
from plant_sim.build import PlantOptions
from turbojet.acceptance import evaluate, fault_case, nominal_case
from turbojet.runs import offline_run
from turbojet.sim import run_closed_loop
from turbojet_shared.scenario import Fault, Reference, Scenario

ENV = EcuConfig(ecu_model="envelope")


def run(sc, *, b=1.0, drift=0.0, fd="glr", on_tick=None, seed=1):
    cfg = ENV.model_copy(update={"sensor_fd": fd})
    plant = PlantOptions(model="clm", b_scale=b, b_drift_per_min=drift)
    return run_closed_loop(sc, cfg, seed=seed, plant=plant, on_tick=on_tick).as_dict()


def steady(rpm=27000.0, duration=10.0, faults=()):
    return Scenario(name="s", duration_s=duration, seed=1,
                    reference=Reference(rpm=[(0.0, rpm), (5.0, rpm + 800.0)]), faults=list(faults))


@pytest.mark.parametrize("b", [0.9, 1.1])
def test_a_fuel_gain_mismatch_is_learned_as_health_not_a_fault(b):
    seen = {}

    def grab(k, st):
        if k == 500:
            seen["beta_b"], seen["learning"] = st.health_beta, st.learning
        if k == 100:
            seen["learning_at_1s"] = st.learning

    cols = run(steady(), b=b, on_tick=grab)
    assert seen["learning_at_1s"] and not seen["learning"]  # learned within 5 s
    assert seen["beta_b"] == pytest.approx(1.0 - b, abs=0.01)
    assert not np.any(cols["act_detected"]) and not np.any(cols["sens_detected"])
    assert np.all(np.abs(cols["beta_hat"][300:]) < 0.01)  # relative to the baseline


def test_a_slow_drift_is_followed_an_abrupt_two_percent_loss_is_a_fault():
    sc = Scenario(name="drift", duration_s=60.0, seed=4,
                  reference=Reference(rpm=[(0.0, 24000.0), (20.0, 26000.0), (40.0, 22000.0)]),
                  faults=[Fault(target="actuator", kind="loss", onset_s=50.0, magnitude=0.02)])
    cols = run(sc, drift=-0.1)  # -10 % per minute
    k_on = 5000
    assert not np.any(cols["act_detected"][:k_on]) and not np.any(cols["sens_detected"])
    k_det = k_on + int(np.argmax(cols["act_detected"][k_on:] > 0))
    assert cols["act_detected"][k_det] and (k_det - k_on) * 0.01 <= 0.10
    assert np.mean(cols["beta_hat"][k_det + 50:k_det + 150]) == pytest.approx(0.02, abs=0.004)


def test_a_hold_of_the_sensor_decisions_never_lasts_longer_than_its_cap():
    sv = Supervisor(thresholds={"actuator": 50.0, "glr": 40.0, "pam": 50.0}, method="glr",
                    confirm_ticks=2, clear_ticks=50, holdoff=30, bias_floor=0.002,
                    hold_max=30)
    ratio = np.array([100.0, 1, 1, 1, 1, 1])  # the actuator hypothesis leads, tick after tick
    held, events = [], []
    for _ in range(120):
        d = sv.step(0.0, ratio, np.zeros(5), np.zeros(5))
        held.append(d.act_transient)
        events += d.events
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, held, 0])))[::2]
    assert runs.max() <= 30 and sum(held) == 30  # capped, and not re-armed while it leads
    assert events == [("sensor_hold", "sensors"), ("sensor_release", "sensors")]


@pytest.mark.parametrize("fd", ["glr", "pam"])
def test_an_isolated_bias_keeps_converging_and_the_rpm_has_no_lasting_offset(fd):
    sc = Scenario(name="rpm2", duration_s=12.0, seed=2,
                  reference=Reference(rpm=[(0.0, 27000.0)]),
                  faults=[Fault(target="RPM", kind="bias", onset_s=5.0, magnitude=0.02)])
    cols = run(sc, fd=fd, seed=3)
    est = cols[f"bias_hat_{fd}_RPM"]
    k_det = 500 + int(np.argmax(cols["sens_detected"][500:] > 0))
    assert (k_det - 500) * 0.01 <= 0.20
    assert abs(np.mean(est[k_det + 100:k_det + 120]) - 0.02) <= 0.001  # 0.1 % of nominal
    err = cols["rpm_true"] - cols["rpm_ref"]
    assert abs(np.mean(err[k_det + 200:])) < 10.0


def test_absurd_samples_fail_the_sensor_for_good_and_the_model_stands_in():
    sc = steady(duration=9.0)
    modes, events = [], []
    from ecu import core

    orig = core.EcuCore.step

    def step(self, y, t, u_applied=None):
        k = round(t / 0.01)
        if 600 <= k < 610:  # ten ticks of an RPM sensor gone mad
            y = y.copy()
            y[0] = 39000.0 + 50.0 * (k - 600)
        u, st = orig(self, y, t, u_applied)
        modes.append(st.mode)
        events.extend(st.events)
        return u, st

    core.EcuCore.step = step
    try:
        cols = run(sc)
    finally:
        core.EcuCore.step = orig
    assert ("sensor_failed", "RPM") in events
    k_fail = next(i for i, m in enumerate(modes) if m == Mode.SENSOR_FAILED)
    assert 600 <= k_fail <= 612 and all(m == Mode.SENSOR_FAILED for m in modes[k_fail:])
    err = cols["rpm_true"] - cols["rpm_ref"]
    assert np.abs(err[620:]).max() < 400.0  # controlled on the model's estimate of RPM
    assert abs(np.mean(err[750:])) < 60.0


@pytest.fixture(scope="module")
def uncapped(uncapped_limits):
    """The ECU config with the shipped limits but the accommodation cap off: the FD's own
    acceptance (issue 9) judges the diagnosis with the loss accommodated at the reference; with
    the cap a 50 % loss at 29 000 rpm is held at idle instead (docs/ftc.md "Accommodation
    cap"), a different run -- its run-down is the next test's."""
    return EcuConfig(protection={"limits_path": str(uncapped_limits)})


@pytest.mark.parametrize("case", [
    fault_case("actuator", 0.2, 19000.0, b_scale=1.1),
    fault_case("actuator", 0.5, 29000.0, during_step=True, b_scale=0.9, sensor_fd="pam"),
    fault_case("T4", 0.01, 19000.0, b_scale=0.9, sensor_fd="pam"),
    fault_case("P2", -0.02, 24000.0, during_step=True, b_scale=1.1),
    fault_case("RPM", 0.01, 21500.0, b_scale=0.9, sensor_fd="pam"),
    fault_case("T2", -0.02, 29000.0, during_step=True, sensor_fd="pam"),
    fault_case("P4", 0.01, 26500.0, b_scale=1.1),
], ids=lambda c: c.label)
def test_acceptance_subset_faults(case, uncapped):
    r = evaluate(case, uncapped)
    assert r["ok"], r


@pytest.mark.xfail(strict=True, reason="issue 25: the accommodation cap holds a 50 % loss at "
                   "29 000 rpm at idle; in the 12 krpm run-down PAM names T4 at 7.3 s (b 0.9)")
def test_the_caps_run_down_raises_no_false_alarm():
    case = fault_case("actuator", 0.5, 29000.0, during_step=True, b_scale=0.9, sensor_fd="pam")
    r = evaluate(case)
    assert r["false_alarms"] == 0, r


@pytest.mark.parametrize("b,fd", [(0.9, "glr"), (1.1, "pam")])
def test_acceptance_subset_busy_references_no_false_alarm(b, fd):
    r = evaluate(nominal_case(7, b, fd))
    assert r["false_alarms"] == 0, r["false_alarm_events"]


def test_paper_mode_is_the_paper_on_the_linear_plant():
    """--ecu-model paper on the linear plant: the mode-dependent tuning stays the paper's."""
    cfg = EcuConfig().resolved()
    assert cfg.pam.window == 5 and cfg.glr.refine is False
    env = ENV.resolved()
    assert env.pam.window == 10 and env.glr.refine is True
    cols = offline_run(Scenario(name="n", duration_s=2.0, seed=1,
                                reference=Reference(rpm=[(0.0, 27000.0)])), EcuConfig(), seed=1)
    assert not np.any(cols["sens_detected"])
