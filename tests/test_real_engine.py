"""Fault diagnosis on a real engine (issue 24), on the CLM with the envelope ECU: worn
components, lagging hardware, faults that come and go. Where the failure the issue measured
shows on the case (wear, lags), the test runs the old setting too and asserts the failure; the
other cases guard the behaviour the issue asked for (on these cases the old logic happens to
pass: the issue's hold-out references that broke it are not reproduced here)."""

from __future__ import annotations

import numpy as np
import pytest

from ecu.config import EcuConfig, HealthConfig, SupervisorConfig
from ecu.status import Mode
from plant_sim.build import PlantOptions
from turbojet.metrics import compute_metrics
from turbojet.runs import offline_run
from turbojet_shared.scenario import Fault, PlantConditions, Reference, Scenario

WEAR = {"etac": -0.02, "flowc": -0.03, "etat": -0.02}


def _run(sc: Scenario, *, fd: str = "glr", conditions: PlantConditions | None = None,
         config: EcuConfig | None = None, seed: int = 3):
    cfg = (config or EcuConfig()).model_copy(update={"sensor_fd": fd, "ecu_model": "envelope"})
    plant = PlantOptions(model="clm", conditions=conditions or PlantConditions())
    cols = offline_run(sc, cfg, seed=seed, plant=plant)
    m = compute_metrics(cols, scenario=sc.name, seed=seed, faults=list(sc.faults), method=fd)
    return cols, m


def _steps(points, duration: float, faults=(), name: str = "case") -> Scenario:
    return Scenario(name=name, duration_s=duration, reference=Reference(rpm=points),
                    faults=list(faults))


def _steady_error(cols, settle_s: float = 1.5) -> np.ndarray:
    ref = cols["rpm_ref"]
    k = np.arange(ref.size)
    change = np.zeros(ref.size, bool)
    change[1:] = ref[1:] != ref[:-1]
    last = np.maximum.accumulate(np.where(change, k, 0))
    held = (k - last) * 0.01 > settle_s
    return np.abs(cols["rpm_true"] - ref)[held]


def test_worn_engine_is_learned_not_diagnosed():
    """3 % of wear on three components: before, the ECU learned only a fuel-path scalar and the
    GLR took the rest as biases of every sensor (measured: 6 false alarms and ~1 000 rpm of
    steady speed error in 40 s); with component health as states of the hybrid KF the wear is
    estimated, reported and neither a fault nor a bias."""
    sc = _steps([(0.0, 26000.0), (5.0, 22500.0), (10.0, 25000.0), (15.0, 21000.0)], 20.0)
    old = EcuConfig(health=HealthConfig(components=False))
    cols_old, m_old = _run(sc, conditions=PlantConditions(health=WEAR), config=old)
    assert m_old["false_alarms"] >= 2 or np.median(_steady_error(cols_old)) > 200.0
    cols, m = _run(sc, conditions=PlantConditions(health=WEAR))
    assert m["false_alarms"] == 0, m["false_alarm_events"]
    assert np.median(_steady_error(cols)) < 50.0
    h = np.array([cols[f"health_{p}"][-1] for p in ("etac", "flowc", "etat", "flowt")])
    assert h[0] == pytest.approx(-0.02, abs=0.004) and h[2] == pytest.approx(-0.02, abs=0.005)
    assert h[1] == pytest.approx(-0.03, abs=0.008) and abs(h[3]) < 0.005
    assert cols["degraded"][-1] == 1.0  # annunciated, never absorbed silently
    assert np.nanmax(np.abs(cols["health_beta"][400:])) < 0.01  # not a fuel-path "loss"


def test_a_healthy_engine_learns_no_wear():
    sc = _steps([(0.0, 27000.0), (4.0, 23000.0), (8.0, 28000.0)], 12.0)
    cols, m = _run(sc, fd="pam")
    assert m["false_alarms"] == 0
    h = np.array([cols[f"health_{p}"][-1] for p in ("etac", "flowc", "etat", "flowt")])
    assert np.max(np.abs(h)) < 0.002 and cols["degraded"][-1] == 0.0


def test_lags_the_ecu_is_told_are_no_faults():
    """A 50 ms fuel system after 8 ms and a 1 s thermocouple: told to the ECU's model (the rig
    gives the plant's data), reference steps raise no alarm and a T4 bias is found; not told
    (the ECU config states none), the healthy engine is diagnosed (measured: 11 false alarms
    and both T4 biases missed in 30 s)."""
    sc = _steps([(0.0, 26000.0), (3.5, 24000.0)], 9.0,
                [Fault(target="T4", kind="bias", onset_s=6.0, magnitude=0.015)])
    lags = PlantConditions(fuel_lag_s=0.05, fuel_delay_s=0.008, t4_lag_s=1.0)
    deaf = EcuConfig.model_validate({"dynamics": {"fuel_lag_s": 0.0, "fuel_delay_s": 0.0,
                                                  "t4_lag_s": 0.0}})
    _, m_old = _run(sc, conditions=lags, config=deaf)
    assert m_old["false_alarms"] > 0 or not m_old["faults"][0]["detected"]
    _, m = _run(sc, conditions=lags)
    assert m["false_alarms"] == 0, m["false_alarm_events"]
    f = m["faults"][0]
    assert f["detected"] and f["isolated_as"] == "T4" and f["detection_delay_s"] <= 0.2


def test_an_actuator_alarm_clears_when_the_loss_does():
    """A 30 % loss that clears at high power on a worn engine: the alarm ends within the grace
    and the mode is nominal again (the issue measured the old clear, d_beta below 0.2 l_beta
    only, holding it for good when a residual mismatch kept d_beta between the two levels), and
    no sensor is named afterwards (before the baseline's rollback at detection, the 0.3 % it
    had absorbed of the loss read as a T4 bias 2 s after the clear)."""
    sc = _steps([(0.0, 26500.0)], 12.0,
                [Fault(target="actuator", kind="loss", onset_s=4.0, magnitude=0.3),
                 Fault(target="actuator", kind="loss", onset_s=7.0, magnitude=0.0)])
    cols, m = _run(sc, conditions=PlantConditions(health={"etac": -0.015}))
    assert m["faults"][0]["detected"] and m["faults"][0]["detection_delay_s"] <= 0.1
    assert m["stuck_alarms"] == [] and m["wrongly_named_s"]["actuator"] == 0.0
    assert m["faults"][1]["cleared_after_s"] is not None
    assert cols["mode"][-1] == Mode.NOMINAL
    assert m["false_alarms"] == 0, m["false_alarm_events"]


def test_pam_follows_a_bias_that_clears_and_isolates_the_next_fault():
    """PAM's isolated tau became a bias state for good: after a +2 % P4 bias cleared, the
    estimate decayed over 18 s and the next fault (T4) was named P4. The GLR's finding the
    same sensor change again lets tau move."""
    sc = _steps([(0.0, 25000.0)], 14.0,
                [Fault(target="P4", kind="bias", onset_s=4.0, magnitude=0.02),
                 Fault(target="P4", kind="bias", onset_s=7.0, magnitude=0.0),
                 Fault(target="T4", kind="bias", onset_s=10.0, magnitude=-0.015)])
    cols, m = _run(sc, fd="pam")
    p4, clear, t4 = m["faults"]
    assert p4["detected"] and p4["isolated_as"] == "P4"
    assert clear["cleared_after_s"] is not None and clear["cleared_after_s"] <= 1.0
    assert t4["detected"] and t4["isolated_as"] == "T4", t4
    assert abs(cols["bias_hat_pam_P4"][950]) < 0.004  # followed the clear
    assert m["stuck_alarms"] == []


def test_a_loss_in_a_reference_step_is_not_vetoed():
    """PAM mode, a 45 % loss 0.05 s after a step: d_beta is hundreds of times its threshold from
    the first tick while the GLR's sensor ratios are large too (the step); the issue measured
    the old veto holding the actuator back 18 ticks."""
    sc = _steps([(0.0, 23000.0), (4.0, 25500.0)], 7.0,
                [Fault(target="actuator", kind="loss", onset_s=4.05, magnitude=0.45)])
    _, m = _run(sc, fd="pam")
    f = m["faults"][0]
    assert f["detected"] and f["isolated_as"] == "actuator" and f["detection_delay_s"] <= 0.1


def test_no_cascade_to_no_sensors():
    """PI baseline, a 70 % loss at 19 000 rpm: the engine runs down and the deviations are the
    actuator's (the issue measured the bias estimates passing the 10 % limit and all five
    sensors failed one after another). No sensor is failed on what the loss explains, never
    more than two, never the controlled variable's own on a bias estimate during the fault."""
    sc = _steps([(0.0, 19000.0)], 8.0,
                [Fault(target="actuator", kind="loss", onset_s=3.0, magnitude=0.7)])
    cfg = EcuConfig(controller="pi")
    cols, m = _run(sc, config=cfg)
    failed = int(np.nanmax(cols["sensors_failed"]))
    assert failed.bit_count() <= 2
    assert not failed & 1  # never the controlled variable's own sensor
    assert m["faults"][0]["detected"]


def test_supervisor_config_defaults_by_design():
    paper = EcuConfig().resolved().supervisor
    env = EcuConfig(ecu_model="envelope").resolved().supervisor
    assert (paper.clear_beta, paper.act_veto_max, paper.max_failed, paper.dominance) == (
        0.0, float("inf"), 5, 1.0)
    assert (env.clear_beta, env.act_veto_max, env.max_failed, env.dominance) == (
        0.01, 20.0, 2, 2.0)
    assert SupervisorConfig(max_failed=3).max_failed == 3


def _sup(**kw):
    from ecu.fd.supervisor import Supervisor

    thr = {"actuator": 50.0, "glr": 40.0, "pam": 50.0}
    return Supervisor(thresholds=thr, method="glr", confirm_ticks=2, act_confirm_ticks=1,
                      clear_ticks=3, holdoff=2, bias_floor=0.002, **kw)


def test_supervisor_actuator_alarm_has_a_way_out_of_the_deadlock():
    """d_beta stuck between 0.2 l_beta and l_beta after a loss clears: the old rule never
    clears; with beta_hat back at the baseline it clears after clear_ticks."""
    low, acc0, tau0 = np.zeros(6), np.zeros(5), np.zeros(5)
    for kw, expect in (({}, True), ({"clear_beta": 0.01}, False)):
        s = _sup(**kw)
        s.step(500.0, low, acc0, tau0, beta_rel=0.3)
        assert s.out.act_detected
        for _ in range(20):
            d = s.step(25.0, low, acc0, tau0, beta_rel=0.004)
        assert d.act_detected is expect
    s = _sup(clear_beta=0.01)  # a real loss still held (beta_rel far from the baseline)
    s.step(500.0, low, acc0, tau0, beta_rel=0.3)
    for _ in range(20):
        d = s.step(25.0, low, acc0, tau0, beta_rel=0.2)
    assert d.act_detected


def test_supervisor_overwhelming_d_beta_is_not_vetoed_by_a_comparable_sensor():
    acc0, tau0 = np.zeros(5), np.zeros(5)
    step = np.array([60.0, 80.0, 10.0, 10.0, 10.0, 10.0])  # a step: RPM a bit above actuator
    assert not _sup().step(30000.0, step, acc0, tau0).act_detected  # vetoed
    assert _sup(act_veto_max=20.0).step(30000.0, step, acc0, tau0).act_detected
    mad = np.array([60.0, 5e6, 10.0, 10.0, 10.0, 10.0])  # a sensor gone mad explains it
    assert not _sup(act_veto_max=20.0).step(30000.0, mad, acc0, tau0).act_detected


def test_supervisor_sensor_must_dominate_in_a_fast_transient():
    acc0, tau0 = np.zeros(5), np.zeros(5)
    together = np.array([5.0, 63.0, 50.0, 1.0, 19.0, 41.0])
    bias = np.array([5.0, 900.0, 50.0, 1.0, 19.0, 41.0])
    for ratios, fast, named in ((together, False, True), (together, True, False),
                                (bias, True, True)):
        s = _sup(dominance=2.0)
        for _ in range(2):
            d = s.step(0.0, ratios, acc0, tau0, fast=fast)
        assert (d.accept_glr == 0) is named, (ratios, fast)


def test_supervisor_pam_names_no_second_sensor_in_the_first_ones_transient():
    """Measured (generated seed 124, PAM): a 2.6 % RPM bias named in 0.03 s, then the SMC's
    answer to the biased speed moved T4's tau past its threshold and the status named T4 for
    0.1 s. With pam_settle no other sensor is newly named for holdoff ticks after one."""
    from ecu.fd.supervisor import Supervisor

    thr = {"actuator": 50.0, "glr": 40.0, "pam": 50.0}
    rpm, t4 = np.array([900.0, 0, 0, 0, 0]), np.array([900.0, 0, 0, 0, 1500.0])
    zeros6, acc0 = np.zeros(6), np.zeros(5)
    for settle, t4_named in ((False, True), (True, False)):
        s = Supervisor(thresholds=thr, method="pam", confirm_ticks=2, clear_ticks=50,
                       holdoff=4, bias_floor=0.01, pam_settle=settle)
        for _ in range(2):
            d = s.step(0.0, zeros6, acc0, rpm)
        assert d.isolated_sensor == 0
        for _ in range(3):
            d = s.step(0.0, zeros6, acc0, t4)
        assert bool(d.sensor_faulty[4]) is t4_named
    for _ in range(3):  # after the settle a second fault is named as ever
        d = s.step(0.0, zeros6, acc0, t4)
    assert d.sensor_faulty[4] and d.isolated_sensor == 4


def test_paper_mode_keeps_failing_a_sensor_during_an_actuator_fault():
    """The paper design keeps the paper's logic: a 25 % P4 "bias" (beyond any bias) fails the
    sensor even while an actuator fault is latched (the envelope ECU's rule that a deviation
    the actuator explains fails no sensor is not the paper's)."""
    from turbojet.sim import run_closed_loop

    sc = _steps([(0.0, 27000.0)], 9.0,
                [Fault(target="actuator", kind="loss", onset_s=3.0, magnitude=0.3),
                 Fault(target="P4", kind="bias", onset_s=5.0, magnitude=0.25)])
    cols = run_closed_loop(sc, EcuConfig(), seed=4).as_dict()
    assert cols["act_detected"][480] == 1.0
    assert int(cols["sensors_failed"][-1]) & (1 << 3)  # P4


def test_a_batch_refuses_sensor_lags():
    from ecu.batch import EcuBatch
    from ecu.core import design_model

    cfg = EcuConfig.model_validate({"dynamics": {"t4_lag_s": 1.0}})
    with pytest.raises(ValueError, match="no sensor lags"):
        EcuBatch(design_model(cfg, 0.01), Reference(rpm=[(0.0, 27000.0)]), cfg, 2)
    cfg = EcuConfig.model_validate({"reading": {"enabled": True}})  # R shared by the runs
    with pytest.raises(ValueError, match="reading.inflate"):
        EcuBatch(design_model(cfg, 0.01), Reference(rpm=[(0.0, 27000.0)]), cfg, 2)


def test_plausibility_judges_the_sensor_not_the_lag_completion():
    """A generated mixed run (seed 139: wear, a 0.8 s thermocouple, a 47 % loss at 7.26 s),
    PAM: the completion of the T4 reading jumps with the model's prediction at the loss, which
    is no implausible sample of the sensor. Judged on the completed value, T4 was failed and
    the EGT limiter then ran on the model alone, starving the engine to 5 000 rpm."""
    from turbojet.scengen import random_scenario

    sc = random_scenario(139, duration_s=30.0, profile="mixed")
    sc = sc.model_copy(update={"duration_s": 10.0,
                               "faults": [f for f in sc.faults if f.onset_s < 10.0]})
    cols, _ = _run(sc, fd="pam", seed=139)
    assert int(np.nanmax(cols["sensors_failed"])) == 0


def _generated(seed: int, profile: str, config: EcuConfig | None = None):
    """A scenario of the generator (turbojet.scengen), none written for a fix, on the CLM with
    the envelope ECU as benchmarks/fd_generalise.py runs it."""
    from turbojet.scengen import random_scenario
    sc = random_scenario(seed, duration_s=30.0, profile=profile)
    cfg = (config or EcuConfig()).model_copy(update={"sensor_fd": "glr",
                                                     "ecu_model": "envelope"})
    cols = offline_run(sc, cfg, seed=sc.seed, plant=PlantOptions(model="clm"))
    return compute_metrics(cols, scenario=sc.name, seed=sc.seed, faults=list(sc.faults),
                           method="glr")


@pytest.mark.parametrize("seed", [108, 110])
def test_wear_off_the_operating_line_is_no_sensor_fault(seed):
    """Generated wear on four components (flowt too): the health learned in steady running is
    off in directions steady data cannot tell apart, and in a fast transient those show as a
    few kelvin of T4 or T2 -- the GLR took them as biases (measured on these seeds: 2 and 1
    false alarms without the model uncertainty off the operating line, glr.health_uncertainty
    0). With it: none. (Not none everywhere: on wear-only seeds 100-123 under the 900 degC
    limits, 11 false alarms in 6 runs without it, 8 in 4 with it; docs/fd.md.)"""
    old = EcuConfig.model_validate({"glr": {"health_uncertainty": 0.0}})
    assert _generated(seed, "wear-only", old)["false_alarms"] >= 1
    m = _generated(seed, "wear-only")
    assert m["false_alarms"] == 0, m["false_alarm_events"]


@pytest.mark.parametrize("seed", [105, 108])
def test_a_thermocouple_residual_is_coloured_not_a_fault(seed):
    """A 0.7-0.8 s thermocouple: the completed reading's innovation is the model's error
    low-passed by the lag (std ~1 K against 0.45 assumed, lag-1 autocorrelation 0.8-0.9), which
    the GLR's window sums into T4 'biases'. Without the slow lag's variance
    (dynamics.slow_lag_std 0; measured: 1 and 3 false alarms on these seeds, 4 and 3 with the
    longer sensor hold of 30 ticks). With it: none."""
    old = EcuConfig.model_validate({"dynamics": {"slow_lag_std": 0.0}})
    assert _generated(seed, "lags-only", old)["false_alarms"] >= 1
    m = _generated(seed, "lags-only")
    assert m["false_alarms"] == 0, m["false_alarm_events"]


@pytest.mark.parametrize("seed, target", [(1035, "RPM"), (1082, "P2")])
def test_an_accepted_bias_is_taken_out_of_every_filter_that_saw_it(seed, target):
    """Generated hold-out seeds (mixed) with a thermocouple of 0.5-1 s: a +2.8 % RPM bias
    (1035), a +2.3 % P2 gain (1082). The actuator filter took the fault in for the ticks
    before the GLR's acceptance and undid it after -- its prediction swung, the T4 completion
    with it (26 degC for two ticks on 1035), and a healthy T4 was named for seconds (1035: the
    23 s left; 1082: 8.7 s). Corrected by its own Willsky-Jones signature at the acceptance
    (glr.compensate_actuator_filter): the faulty sensor alone is named."""
    old = EcuConfig.model_validate({"glr": {"compensate_actuator_filter": False}})
    before = _generated(seed, "mixed", old)
    assert before["wrongly_named_s"]["T4"] > 5.0
    m = _generated(seed, "mixed")
    assert sum(m["wrongly_named_s"].values()) == 0.0, m["wrongly_named_s"]
    assert m["false_alarms"] == 0, m["false_alarm_events"]
    found = [f for f in m["faults"] if f["target"] == target and f["magnitude"] != 0.0]
    assert found and all(f["isolated_as"] == target and f["detection_delay_s"] <= 0.2
                         for f in found), found


@pytest.mark.parametrize("seed, target", [(1240, "T2"), (1222, "T2"), (1040, "P2")])
def test_a_bias_accepted_as_a_loss_begins_is_not_refined_on_the_losss_residual(seed, target):
    """Generated hold-out seeds (mixed): a 35-42 % loss and a 1.7-2.2 % sensor bias in one
    tick. The bias is accepted first (its ratio leads in the onset tick), then the actuator
    hypothesis leads and the sensor decisions are held -- but the refinement ran on through the
    hold and took the loss's residual for the bias (1240: T2 accepted at -1.86 %, refined to
    -4.8 % within 0.14 s), and the compensation's error named other sensors for the rest of
    the run (19-24 s: T4, RPM). The refinement paused through the hold: the two faults
    alone, the bias estimate within 0.5 % of nominal of the truth while it stands."""
    m = _generated(seed, "mixed")
    assert sum(m["wrongly_named_s"].values()) < 0.5, m["wrongly_named_s"]
    found = [f for f in m["faults"] if f["target"] == target and f["magnitude"] != 0.0]
    assert found and all(f["isolated_as"] == target and f["detection_delay_s"] <= 0.2
                         and f["estimate_rmse"] < 0.005 for f in found), found


def test_valve_monitor_judges_the_servo_error_not_a_late_command():
    from ecu.fd.valve import ValveMonitor
    v = ValveMonitor(tol_abs=0.5, tol_rel=0.01, window=3, confirm=3, clear=4)
    assert v.check(None) == (False, False)  # nothing commanded yet: nothing judged
    for u in (60.0, 70.0, 80.0):
        v.command(u)
    assert v.check(70.0) == (False, False)  # a late command is an older one: no fault
    assert v.check(float("nan")) == (False, False)  # not reported: not judged
    for _ in range(2):
        assert not v.check(50.0)[0]  # stuck below every command of the window...
        v.command(90.0)
    assert v.check(50.0) == (True, False) and v.error == pytest.approx(-30.0)  # ... 3 in a row
    for k in range(4):
        assert v.check(90.0)[0] is (k < 3)  # follows again: cleared after 4 matching ticks


@pytest.mark.parametrize("kind, magnitude", [("stuck", 1.0), ("rate_limit", 40.0)])
def test_a_failed_valve_is_named_and_clears(kind, magnitude):
    """The estimators predict with the fuel the valve applied, so a stuck or slow valve leaves
    them no residual (measured before the valve monitor: never named, in either design). The
    servo error names it as soon as a command moves away from what the valve does (the
    reference step at 6 s) and clears when it follows again."""
    sc = _steps([(0.0, 24000.0), (6.0, 27000.0)], 10.0,
                [Fault(target="actuator", kind=kind, onset_s=5.0, magnitude=magnitude),
                 Fault(target="actuator", kind=kind, onset_s=8.0, magnitude=0.0)])
    blind = EcuConfig.model_validate({"valve": {"enabled": False}})
    cols, m = _run(sc, config=blind)
    assert not np.any(cols["act_detected"] > 0)
    cols, m = _run(sc)
    t, named = cols["t"], cols["act_detected"] > 0
    assert named.any() and 6.0 < t[named].min() <= 6.15 and t[named].max() < 8.4
    assert np.all(cols["mode"][named] == float(Mode.ACTUATOR_DETECTED))
    assert m["false_alarms"] == 0 and not m["stuck_alarms"]


@pytest.mark.parametrize("fd", ["glr", "pam"])
def test_the_issues_worn_lagging_engine_is_no_fault(fd):
    """The issue's combined case: 3 % wear, a 60 ms fuel system after 8 ms and a 1 s
    thermocouple, told to the ECU as the rig tells it: no false alarm, the wear learned, the
    held speed on its reference (median; the tails are the light rotor's overshoot after a
    step, issue "The engine a FADEC protects")."""
    sc = _steps([(0.0, 26000.0), (5.0, 22500.0), (10.0, 25000.0), (15.0, 21000.0)], 20.0)
    hw = PlantConditions(health=WEAR, fuel_lag_s=0.06, fuel_delay_s=0.008, t4_lag_s=1.0)
    cols, m = _run(sc, fd=fd, conditions=hw)
    assert m["false_alarms"] == 0, m["false_alarm_events"]
    assert np.median(_steady_error(cols)) < 50.0
    h = np.array([cols[f"health_{p}"][-1] for p in ("etac", "flowc", "etat", "flowt")])
    np.testing.assert_allclose(h, [-0.02, -0.03, -0.02, 0.0], atol=0.008)


def test_fuel_nobody_commanded_is_no_valve_fault():
    """Measured on a realtime rig with the ECU stopped 1 s (SIGSTOP): the plant ran its
    fail-safe fuel, and once the ECU ran again the valve monitor named the valve for 2.4 s.
    What the plant applies by its own HOLD or FAIL_SAFE (PLANT_APPLIED.Source) is not judged."""
    from ecu.core import EcuCore, design_model
    from turbojet_shared.model import TS

    cfg = EcuConfig()
    for commanded, named in ((True, True), (False, False)):
        model = design_model(cfg, TS)
        core = EcuCore(model, Reference(rpm=[(0.0, float(model.x0[0]))]), cfg)
        y = model.y0.copy()
        events = []
        for k in range(20):  # the plant's fail-safe fuel: 30 g/s, whatever the ECU commands
            _, st = core.step(y, k * TS, 30.0 if k >= 5 else None,
                              commanded=commanded or k < 5)
            events += st.events
        assert core.valve.failed is named
        assert (("fault_detected", "valve") in events) is named


def _monitor(p: int = 5):
    """The shipped reading checks, their noise learned in 0.5 s, on unit-noise sensors."""
    from ecu.config import ReadingConfig
    from ecu.core import make_reading
    return make_reading(np.ones(p), ReadingConfig(learn_s=0.5, tau_learn_s=0.1), 0.01)


def test_reading_monitor_names_a_frozen_reading_until_it_moves():
    rng = np.random.default_rng(7)
    mon = _monitor()
    y = rng.standard_normal((400, 5))
    y[100:200, 3] = y[100, 3]  # P4 frozen for 1 s
    stuck_at = []
    for k in range(400):
        unused = mon.check(y[k])
        if unused[3]:
            stuck_at.append(k)
        assert not unused[[0, 1, 2, 4]].any()
    # the 5th repeat (tick 105) names it; moving again for clear_ticks (20) clears it
    assert stuck_at[0] == 105 and stuck_at[-1] == 218 and len(stuck_at) == 114
    assert not mon.noisy.any()


def test_reading_monitor_names_a_noisy_sensor_and_not_an_engine_transient():
    rng = np.random.default_rng(8)
    mon = _monitor()
    n = 20_000
    y = rng.standard_normal((n, 5)) * [1.0, 1.5, 1.0, 1.0, 2.5]  # the engine's own noise
    y[:, :4] += np.where(np.arange(n) % 500 < 6, 40.0, 0.0)[:, None] * \
        np.sin(np.arange(n) % 500)[:, None]  # a transient every 5 s: four sensors at once
    y[15_100:16_100, 4] *= 5.0  # T4 five times noisier for 10 s, between two transients
    noisy = np.zeros((n, 5), bool)
    scale = np.zeros(n)
    for k in range(n):
        mon.check(y[k])
        noisy[k] = mon.noisy
        scale[k] = mon.scale[4]
    assert not noisy[:15_100].any()  # neither its own noise nor the transients
    first = np.flatnonzero(noisy[:, 4])[0]
    assert 15_100 < first <= 15_120  # within 0.2 s
    assert noisy[15_120:16_100, 4].all() and not noisy[16_160:, 4].any()  # cleared in 0.6 s
    assert not noisy[:, :4].any()
    assert np.median(scale[15_200:16_100]) == pytest.approx(25.0, rel=0.35)  # variance ratio
    np.testing.assert_allclose(mon.baseline, [1.0, 2.25, 1.0, 1.0, 6.25], rtol=0.35)


def test_reading_config_names_a_clear_level_above_the_alarm():
    with pytest.raises(ValueError, match="noise_clear .* must be below reading.noise_ratio"):
        EcuConfig.model_validate({"reading": {"noise_ratio": 4.0, "noise_clear": 5.0}})


def _noisy_runs(mon, y):
    noisy = np.zeros(y.shape, bool)
    for k in range(y.shape[0]):
        mon.check(y[k])
        noisy[k] = mon.noisy
    return noisy


def test_reading_monitor_names_two_noisy_sensors_and_one_noisy_from_power_up():
    """The attack's cases: two sensors 10x noisier at once looked like the engine's transient
    every tick (named 2 % of the time); a sensor noisy from power-up was learned as its own."""
    rng = np.random.default_rng(9)
    y = rng.standard_normal((3000, 5))
    y[1000:, [1, 4]] *= 10.0  # P2 and T4 at once
    noisy = _noisy_runs(_monitor(), y)
    assert noisy[1100:, [1, 4]].mean() > 0.95 and not noisy[:, [0, 2, 3]].any()
    y = rng.standard_normal((3000, 5))
    y[:, 3] *= 20.0  # P4 noisy before the learning ends (0.5 s here), 4x the noisiest own
    noisy = _noisy_runs(_monitor(), y)  # noise a healthy sensor may have (max_baseline 25)
    assert noisy[100:, 3].all() and not noisy[:, [0, 1, 2, 4]].any()


def test_reading_monitor_does_not_learn_a_long_noise_fault_as_the_sensors_own():
    """A 3x noisier sensor for 60 s: named throughout, its learned noise where it was."""
    rng = np.random.default_rng(10)
    y = rng.standard_normal((8000, 5))
    y[1000:7000, 2] *= 3.0
    mon = _monitor()
    noisy = _noisy_runs(mon, y)
    assert noisy[1300:7000, 2].mean() > 0.9 and not noisy[7200:, 2].any()
    assert mon.baseline[2] < 2.0


def test_reading_config_refuses_a_stuck_test_a_healthy_sensor_fails():
    with pytest.raises(ValueError, match="reading.stuck_tol .* reading.stuck_ticks"):
        EcuConfig.model_validate({"reading": {"stuck_tol": 0.1, "stuck_ticks": 2}})
    with pytest.raises(ValueError, match="tau_s"):
        EcuConfig.model_validate({"reading": {"tau_s": 0.005}})


@pytest.mark.parametrize("fd", ["glr", "pam"])
def test_a_noisy_pressure_sensor_is_named_not_read_as_other_faults(fd):
    """P4 noise x10 (0.4 % of nominal) on a worn engine through reference steps (generated
    seed 1211 in miniature: PAM read it as T4, P2, T2 and RPM faults). Named within 0.2 s,
    cleared with the noise, nothing else named; without the reading checks the methods name
    P4 late, intermittently or not at all, or name other targets."""
    sc = _steps([(0.0, 24000.0), (7.0, 27000.0), (10.0, 23000.0)], 14.0,
                [Fault(target="P4", kind="noise", onset_s=5.0, magnitude=0.004),
                 Fault(target="P4", kind="noise", onset_s=12.0, magnitude=0.0)])
    cond = PlantConditions(health=WEAR)
    cols, m = _run(sc, fd=fd, conditions=cond)
    t = cols["t"]
    named = (cols["sens_detected"] > 0) & (cols["isolated"] == 5)
    assert 5.0 < t[named].min() <= 5.2 and t[named].max() < 12.7
    during = (t > 5.2) & (t < 12.0)
    assert named[during].mean() > 0.95  # named throughout, not flickering
    assert m["false_alarms"] == 0, m["false_alarm_events"]
    blind, mb = _run(sc, fd=fd, conditions=cond,
                     config=EcuConfig.model_validate({"reading": {"enabled": False}}))
    named_b = (blind["sens_detected"] > 0) & (blind["isolated"] == 5)
    # measured blind: GLR names it 59 % of the fault time (the bias test flickers on noise)
    assert (not named_b.any() or t[named_b].min() > 5.2 or mb["false_alarms"] > 0
            or named_b[during].mean() < 0.9)


@pytest.mark.parametrize("target", ["RPM", "T4"])
def test_a_stuck_sensor_is_named_at_once_and_not_used(target):
    """A frozen reading (generated seeds 1042 RPM, 1236 T4: named 0.19 s / 1.15 s late or
    never before, the engine moving under it): named within 0.1 s, the model stands in for it
    while frozen (the engine followed its reference), released when it moves again."""
    i = ["RPM", "P2", "T2", "P4", "T4"].index(target)
    sc = _steps([(0.0, 25000.0), (6.0, 21500.0)], 10.0,
                [Fault(target=target, kind="stuck", onset_s=5.0, magnitude=1.0),
                 Fault(target=target, kind="stuck", onset_s=8.0, magnitude=0.0)])
    cols, m = _run(sc)
    t = cols["t"]
    named = (cols["sens_detected"] > 0) & (cols["isolated"] == i + 2)
    assert 5.0 < t[named].min() <= 5.1 and t[named].max() < 8.3
    assert m["false_alarms"] == 0, m["false_alarm_events"]
    # the speed follows the reference as the fault-free engine does (the step's own settling
    # is issue "The engine a FADEC protects"): measured within 6 rpm at 6.5-10 s
    healthy, _ = _run(_steps([(0.0, 25000.0), (6.0, 21500.0)], 10.0))
    late = t > 6.5
    err = np.abs(cols["rpm_true"] - cols["rpm_ref"])[late]
    err_ok = np.abs(healthy["rpm_true"] - healthy["rpm_ref"])[late]
    assert np.median(err) < np.median(err_ok) + 30.0 and err.max() < err_ok.max() + 100.0
    meas = cols[f"{target.lower()}_meas"]
    held = (t > 6.5) & (t < 7.9)
    assert np.ptp(meas[held]) == 0.0  # frozen ...
    rec = cols[f"{target.lower()}_rec"]
    assert np.ptp(rec[held]) > 0.0  # ... and the model's estimate used instead
