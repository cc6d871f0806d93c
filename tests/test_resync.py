"""Recovery after a gap in the samples (issue "Real time under faults" item 2; docs/fd.md
"Re-synchronisation"): a stalled or restarted ECU re-synchronises its core with the engine --
no false alarm, no healthy sensor failed, the speed loop bumpless from the fuel applied -- and
while the plant applies its own fuel the integrator tracks it. Behaviour only; the sweep over
generated scenarios is benchmarks/gap_recovery.py."""

from __future__ import annotations

import numpy as np
import pytest

from ecu.config import EcuConfig
from ecu.core import EcuCore, design_model
from plant_sim.build import PlantOptions
from plant_sim.process import PlantLoop
from turbojet.sim import told_hardware
from turbojet_shared.model import SENSORS, TS
from turbojet_shared.scenario import Scenario, load_scenario

IDLE = 30.0


def _stall(scenario: str | Scenario, at_s: float, gap_s: float, *, resync: bool,
           restart: bool = False, duration_s: float = 14.0,
           plant: PlantOptions | None = None) -> dict:
    """The core silent for ``gap_s`` from ``at_s`` while the plant holds 0.1 s and then ramps
    to idle at 50 g/s^2 (plant_sim's fail-safe); then it steps again (a new core: ``restart``)."""
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    plant = plant or PlantOptions()
    cfg = told_hardware(EcuConfig(ecu_model="envelope") if plant.is_clm else EcuConfig(),
                        plant, sc)
    model = design_model(cfg, TS)
    core = EcuCore(model, sc.reference, cfg)
    loop = PlantLoop(sc, sc.seed, plant=plant)
    loop.start()
    g0, g1 = round(at_s / TS), round((at_s + gap_s) / TS)
    u, commanded, silent = float(loop.sample.fuel_applied), True, 0
    err, events, failed = [], [], set()
    for k in range(round(duration_s / TS)):
        s = loop.sample
        if k >= g1:
            err.append(float(s.x_true[0] - sc.reference.at(k * TS)))
        if g0 <= k < g1:
            silent += 1
            if silent > 10:
                u, commanded = max(IDLE, u - 0.5), False
            loop.step(u)
            continue
        if k == g1:
            core = EcuCore(model, sc.reference, cfg) if restart else core
            if resync:
                core.resync()
        u, st = core.step(s.y_meas.copy(), k * TS, float(s.fuel_applied), commanded=commanded)
        commanded = True
        if k >= g1:
            events += [(round(k * TS, 2), e, t) for e, t in st.events]
            failed |= {SENSORS[i] for i in np.flatnonzero(st.sensor_failed)}
        loop.step(u)
    err = np.array(err)
    ref = abs(sc.reference.at(g1 * TS))
    out = np.flatnonzero(np.abs(err) > 0.02 * ref)
    return {"alarms": [e for e in events if e[1] == "fault_detected"], "failed": failed,
            "events": [e[1] for e in events], "over": float(err.max()),
            "back_s": (out[-1] + 1) * TS if out.size else 0.0}


@pytest.mark.parametrize("gap_s", [0.5, 3.0])
def test_a_stalled_core_resynchronises_without_false_alarms(gap_s):
    """Measured before: a stall of 0.5 s raised 4 false alarms, one of 3 s 4 and failed a
    healthy sensor. Re-synchronised: none, the speed back within 2 % of the reference in
    3 s of the resume (from fail-safe idle after 3 s), no overshoot beyond 1 000 rpm."""
    plain = _stall("nominal", 5.0, gap_s, resync=False)
    assert plain["alarms"]  # what the gap did without re-synchronisation
    r = _stall("nominal", 5.0, gap_s, resync=True)
    assert r["alarms"] == [] and r["failed"] == set()
    assert r["events"][:1] == ["resync"] and "resync_settled" in r["events"]
    assert r["back_s"] <= 3.0 and r["over"] <= 1000.0


def test_a_lagging_thermocouple_is_waited_for():
    """Generated seed 2008 (mixed, no fault events: a worn CLM, a 0.55 s thermocouple): after
    its 1.4 s stall T4's reading catches up with the recovery for three of its time constants,
    and the decisions wait for it -- with a 0.3 s hold-off alone T4 was named at 13.17 s."""
    from turbojet.scengen import random_scenario

    sc = random_scenario(2008, duration_s=30.0, profile="mixed")
    assert sc.faults == [] and sc.plant.t4_lag_s > 0.5
    plant = PlantOptions(model="clm")
    r = _stall(sc, 9.62, 1.39, resync=True, duration_s=16.0, plant=plant)
    assert r["alarms"] == [] and r["failed"] == set()


@pytest.mark.parametrize("at_s, gap_s, until_s", [(6.48, 0.96, 14.0), (8.42, 3.05, 19.0)])
def test_a_bias_that_changed_in_the_gap_is_decided_alone(at_s, gap_s, until_s):
    """Generated seed 102 (mixed: a worn CLM, a 0.78 s thermocouple, a 30 ms fuel lag; a
    -2.15 % P2 bias from 7.40 s to 12.5 s). A stall of 6.48-7.44 s: the bias begins unseen
    and is there through the whole hold-off (3.8 s: the reference ramps down); it is found as
    the hold-off ends -- and nothing else: the estimators had taken it in for seconds, beyond
    what the GLR's correction over its window undoes, and their residual named T4 0.06 s
    later. A stall of 8.42-11.47 s (as a live rig's SIGSTOP of 3 s gave): the bias, found
    before, clears in the 5 s hold-off; its refinement ran on through it to -4.5 % (the
    re-converging filter taken for the bias), and at its end the clear re-armed beta_hat
    (-5.6 % through the hold-off) and the jump of the predicted T4 went into the completed
    reading: T4 named. Re-based at every step of the compensation just after a hold-off, the
    refinement held through it, the completion moved by an estimate reset's own effect on
    the prediction: the bias alone, found and cleared (the clear refined on to nothing:
    accepted at 0.11 % it stopped refining below the floor and named P2 for the rest of the
    run)."""
    from turbojet.scengen import random_scenario

    sc = random_scenario(102, duration_s=30.0, profile="mixed")
    assert [(f.target, f.onset_s) for f in sc.faults] == [("P2", 7.4), ("P2", 12.5)]
    r = _stall(sc, at_s, gap_s, resync=True, duration_s=until_s,
               plant=PlantOptions(model="clm"))
    alarms = [t for _, e, t in r["alarms"]]
    assert set(alarms) <= {"P2"} and r["failed"] == set()
    assert "rebase" in r["events"]
    assert r["events"].index("fault_cleared") > r["events"].index("rebase")


def test_a_slow_thermocouple_completed_through_a_long_recovery_names_nothing():
    """Generated seed 103 (mixed, 25 s, no fault: a worn CLM, a 0.96 s thermocouple): a 3 s
    stall from 8.0 s runs the engine from 23.8 to 7.2 krpm; through the recovery the on-board
    model is far from its envelope and the T4 completion (reading + what the lag holds back,
    by the model) swung by -200 ... +450 degC; the lag kept that memory, still 17 degC (the
    engine's own lag: 5) as the 5 s hold-off ended, and T4 was named. As a hold-off ends what
    the completion adds is trusted not at all: nothing is named."""
    from turbojet.scengen import random_scenario

    sc = random_scenario(103, duration_s=25.0, profile="mixed")
    assert sc.faults == [] and sc.plant.t4_lag_s > 0.9
    r = _stall(sc, 8.0, 3.0, resync=True, duration_s=19.0, plant=PlantOptions(model="clm"))
    assert r["alarms"] == [] and r["failed"] == set()
    assert "resync_settled" in r["events"]


def test_a_re_armed_loss_estimate_moves_the_completion_by_its_own_effect_only():
    """Generated seed 304 (mixed, no gap at all): when an RPM bias is accepted the loss
    estimate is re-armed, and keeping the whole next-tick change of the T4 prediction (the
    filter's reaction to the bias it had not compensated yet too) swung the completion to
    -9 degC and named T4 at 5.16 s for the rest of the run (attack review). Moved by the
    re-arm's own effect only, T4 is never named."""
    from turbojet.scengen import random_scenario

    sc = random_scenario(304, duration_s=30.0, profile="mixed")
    assert "T4" not in {f.target for f in sc.faults} and sc.plant.t4_lag_s > 0.0
    r = _stall(sc, 0.0, 0.0, resync=False, duration_s=8.0, plant=PlantOptions(model="clm"))
    assert not [a for a in r["alarms"] if a[2] == "T4"]


def test_a_fault_found_before_the_gap_stands_after_it():
    """paper-actuator: the 50 % loss of 7 s is known when the core stalls at 10 s; after the
    re-synchronisation it is still the loss in use -- not re-detected, no other alarm."""
    r = _stall("paper-actuator", 10.0, 1.0, resync=True, duration_s=16.0)
    assert r["alarms"] == [] and r["failed"] == set()


def test_a_restarted_core_learns_from_its_own_start():
    """A restarted ECU joins a running worn engine (the CLM, etac -3 %): its health baseline is
    learned from its first step, not from the engine's -- before, a core started at t = 10 s
    took t > learn_s as learned and named the wear as faults."""
    plant = PlantOptions(model="clm", conditions={"health": {"etac": -0.03}})
    r = _stall("nominal", 10.0, 0.5, resync=True, restart=True, duration_s=18.0, plant=plant)
    assert r["alarms"] == [] and r["failed"] == set()


def test_the_integrator_tracks_the_fuel_the_plant_applies_itself():
    """While the valve applies the plant's fail-safe fuel (``commanded`` False), the speed
    loop's output is that fuel: its first command when the plant obeys again is within one
    rate-limited step of it. Told it was its own fuel, the SMC's demand winds far above."""
    sc = load_scenario("nominal")
    cfg = EcuConfig()
    demands = {}
    for tell in (True, False):
        core = EcuCore(design_model(cfg, TS), sc.reference, cfg)
        loop = PlantLoop(sc, 1)
        loop.start()
        u = float(loop.sample.fuel_applied)
        for k in range(800):
            s = loop.sample
            own = 500 <= k
            u_c, _ = core.step(s.y_meas.copy(), k * TS, float(s.fuel_applied),
                               commanded=not (own and tell))
            u = max(IDLE, u - 0.5) if own else u_c
            loop.step(u)
        demands[tell] = (core._smc.demand, float(loop.sample.fuel_applied))
    demand, applied = demands[True]
    assert applied == IDLE and abs(demand - applied) < 1.0
    assert demands[False][0] > applied + 50.0


def test_resync_is_a_single_cores():
    """A batch row's core shares its estimators: re-synchronising one row is refused."""
    from ecu.core import make_estimators

    cfg = EcuConfig().resolved()
    model = design_model(cfg, TS)
    sc = load_scenario("nominal")
    est = make_estimators(model, cfg, None)
    core = EcuCore(model, sc.reference, cfg, estimators=est)
    with pytest.raises(ValueError, match="own estimators"):
        core.resync()


# -- regressions of the review of the resync path (each failed on the code before) ------------


def _steady_core(cfg: EcuConfig, ticks: int = 100) -> EcuCore:
    """A core stepped at the design point (measured y0, the trim fuel) for ``ticks``."""
    model = design_model(cfg, TS)
    core = EcuCore(model, load_scenario("nominal").reference, cfg)
    for k in range(ticks):
        core.step(model.y0.copy(), k * TS, float(model.u0))
    return core


def test_resync_completes_a_lagging_reading_from_the_new_estimate():
    """A 0.55 s thermocouple and an engine steady 20 g/s below trim after the gap: the reading
    is the truth, the completion adds nothing (before: 21 K low for ticks, the old
    prediction's lagged image decaying with the lag)."""
    cfg = EcuConfig(dynamics={"t4_lag_s": 0.55})
    core = _steady_core(cfg)
    model = core.model
    u = float(model.u0) - 20.0
    y = model.y0 + model.dc_gain() * (u - model.u0)
    core.resync()
    for k in range(100, 106):
        core.step(y.copy(), (k + 200) * TS, u)
        assert abs(core._y_lag[4] - y[4]) < 2.0, k


def test_resync_keeps_the_loss_in_the_fuel_lag_state():
    """The actuator filter's fuel-lag state is of the fuel after the loss: with beta 0.2 and
    100 g/s at the valve the burner gets 80 (before: 97.7)."""
    from ecu.fd.actuator import ActuatorFD

    model = design_model(EcuConfig(), TS)
    q = np.diag((1e-3 * model.x0) ** 2)
    r = np.diag((1e-3 * model.y0) ** 2)
    fd = ActuatorFD(model, q, r, q_beta=1e-3, lam=0.99, window=5, fuel_lag_s=0.04)
    fd.z[-1] = 0.2
    fd.resync_fuel(100.0)
    fd.fuel_input(100.0)
    assert fd.burner_fuel() == pytest.approx(80.0, abs=1e-6)


def test_the_pi_restarts_at_the_applied_fuel():
    """PI bumpless: 60 g/s applied, the engine 8 000 rpm below the reference -- the next command
    is 60 g/s, not the slew window around the integral (before: 46 g/s, kp e = 64 beyond the
    50 g/s a tick the valve can move)."""
    core = _steady_core(EcuConfig(controller="pi"), ticks=5)
    core._u_prev = 60.0
    core._track_applied(20_000.0, 28_000.0, 0.0)
    assert core._pi.update(28_000.0, 20_000.0) == pytest.approx(60.0)


def test_the_frames_jump_at_resync_is_no_acceleration():
    """Over the envelope the frame moves to the measured speed at the resync: the speed-rate
    filter (the supervisor's "fast", the hold-off's clock) restarts there instead of reading the
    jump from the old estimate as 5 x its size in rpm/s."""
    plant = PlantOptions(model="clm")
    sc = load_scenario("nominal")
    cfg = told_hardware(EcuConfig(ecu_model="envelope"), plant, sc)
    model = design_model(cfg, TS)
    core = EcuCore(model, sc.reference, cfg)
    loop = PlantLoop(sc, sc.seed, plant=plant)
    loop.start()
    for k in range(100):
        u, _ = core.step(loop.sample.y_meas.copy(), k * TS, float(loop.sample.fuel_applied))
        loop.step(u)
    stale = core.schedule.rho
    for _ in range(300):  # the core silent for 3 s, the engine running down to idle
        loop.step(IDLE)
    core.resync()
    core.step(loop.sample.y_meas.copy(), 400 * TS, float(loop.sample.fuel_applied),
              commanded=False)
    assert abs(core.schedule.rho - stale) > 2000.0  # the frame did jump
    assert abs(core._rpm_rate) < 500.0


def test_the_loss_in_use_is_held_while_the_estimate_reconverges():
    """benchmarks/gap_recovery.py seed 2011 (CLM, wear, lags, a loss ramping to 24 % from 14 s,
    confirmed at 15.3 s): a 1.9 s stall ran the engine down to 6 700 rpm, below idle; from
    there the re-synchronised actuator filter's beta_hat ran to 9 within 0.1 s, the
    accommodation opened the valve to its limit and the engine blew out (13 800 rpm short of
    the run without the gap for the 8 s observed). The loss in use before the gap is held
    through the hold-off: back within 2 % of the run without the gap in under 4 s."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import gap_recovery as gr

    plant = PlantOptions(model="clm")
    draw = gr.draw_gap
    try:
        gr.draw_gap = lambda seed, d: ("stall", *draw(seed, d)[1:])
        run = gr.run_gap(2011, "mixed", 30.0, plant, True)
    finally:
        gr.draw_gap = draw
    assert (run["start_s"], run["length_s"]) == (19.61, 1.88)
    assert run["rpm"][run["g1"]] < 8000.0  # the gap's run-down: below idle
    back = gr.recovery(run, gr.run_gap(2011, "mixed", 30.0, plant, True, gap=False))
    assert back["back_s"] < 4.0 and back["false_alarms"] == 0
