"""Engine protection (issue 10): schedules, the min-max selection, authority, honest modes."""

from __future__ import annotations

import numpy as np
import pytest
import tomli_w

from ecu.config import EcuConfig
from ecu.protection import Limiter, Protection, load_limits
from ecu.status import Mode
from plant_sim.build import PlantOptions
from turbojet.metrics import protection_metrics
from turbojet.runs import offline_run
from turbojet_shared.envelope import QuasiSteadyTable
from turbojet_shared.model import load_engine_data
from turbojet_shared.scenario import Fault, Reference, Scenario


@pytest.fixture(scope="module")
def _engine():
    return QuasiSteadyTable.load(), load_engine_data().fuel


@pytest.fixture
def prot(_engine):
    """A fresh protection per test: it carries state from tick to tick (the selection, the
    low-passed ``hot``), so one test's hot T4 must not tighten another's cap."""
    return Protection(load_limits(), *_engine)


@pytest.fixture
def free(prot):
    """The same protection without the accommodation cap (limits.toml [accommodation])."""
    lim = prot.limits
    return Protection(lim.model_copy(update={"accommodation": lim.accommodation.model_copy(
        update={"enabled": False})}), prot.table, prot.fuel)


def test_schedules_bracket_the_operating_line_with_the_documented_margins(prot):
    t, lim = prot.table, prot.limits
    steady_t4 = np.array([np.interp(1.0, t.ratio, t.gas[i, :, 5]) for i in range(t.rpm.size)])
    # where the steady EGT is above its limit (above ~29 700 rpm) the accel schedule is under
    # the steady fuel: those speeds are outside the engine's steady envelope
    ok = (t.rpm <= lim.speed.rpm_max) & (steady_t4 < lim.temperature.t4_max_degC)
    assert ok.sum() >= 25  # 16 000 ... 29 500 rpm
    assert np.all(prot.decel < t.u_ss) and np.all(t.u_ss[ok] < prot.accel[ok])
    for i in np.flatnonzero(ok):
        q = prot.accel[i] / t.u_ss[i]
        km = np.interp(q, t.ratio, t.surge_margin[i])
        t4 = np.interp(q, t.ratio, t.gas[i, :, 5])
        # the accel schedule stops at the first of: K_p margin, T4 limit
        assert km >= lim.schedules.surge_margin_min - 1e-3
        assert t4 <= lim.temperature.t4_max_degC + 1.0
        assert np.isclose(km, lim.schedules.surge_margin_min, atol=2e-3) or np.isclose(
            t4, lim.temperature.t4_max_degC, atol=1.0)
        far = np.interp(prot.decel[i] / t.u_ss[i], t.ratio, t.fuel_air_ratio[i])
        assert far == pytest.approx(lim.schedules.lean_far * lim.schedules.lean_far_margin,
                                    rel=2e-3)


def test_bounds_divide_by_the_effectiveness_so_an_accommodation_is_not_blocked(free):
    """The schedules themselves (the cap, which does bound an accommodation, is off here)."""
    prot = free
    t4_line = float(np.interp(27000, prot.table.rpm, prot.table.gas[:, 20, 5]))
    lo1, hi1 = prot.bounds(27000.0, float("nan"), 100.0, 1.0)
    lo2, hi2 = prot.bounds(27000.0, float("nan"), 200.0, 0.5)
    assert hi2 == pytest.approx(min(2 * hi1, prot.fuel.max)) and lo2 == pytest.approx(2 * lo1)
    assert prot.judge(300.0, hi2) in (Limiter.ACCEL, Limiter.METERING_MAX)
    assert prot.judge(100.0, 100.0) is Limiter.SPEED
    # a measured T4 that says the fuel at the burner is higher than believed wins
    _, hi3 = prot.bounds(27000.0, 990.0, 200.0, 0.5)
    assert hi3 < hi2
    assert t4_line < 990.0


def test_a_hot_t4_wins_over_the_flameout_floor(prot):
    """The decel floor divides by the believed effectiveness; an estimate gone wrong (beta_hat
    at its bound, 0.8) makes it 5 x the schedule. A T4 far above its limit says the burner is
    anything but lean: the ceiling (here the accel schedule at the effectiveness that T4 shows,
    or the T4 regulator) wins over the floor (measured before: a floor of 250 g/s held an
    engine at 34 500 rpm and 1 320 degC)."""
    lo_free, _ = prot.bounds(27000.0, float("nan"), 200.0, 0.2)
    assert lo_free == pytest.approx(min(5 * prot.schedule(27000.0)[0], prot.fuel.max), rel=1e-6)
    lo, hi = prot.bounds(27000.0, 1300.0, 200.0, 0.2)
    assert hi < lo_free and lo == pytest.approx(hi) and hi < 200.0
    assert prot.judge(250.0, hi) in (Limiter.T4, Limiter.ACCEL)
    # a normal tick is untouched: the floor stands below the ceiling
    lo, hi = prot.bounds(27000.0, 800.0, 100.0, 1.0)
    assert lo == pytest.approx(prot.schedule(27000.0)[0]) and hi > lo


def test_the_cap_floor_holds_the_engine_inside_its_table(prot):
    """The floor is the steady fuel IDLE_MARGIN_RPM above the table's lowest speed, so that a
    few % of error in the believed effectiveness leaves the engine in the table."""
    assert prot.idle_rpm == prot.table.rpm[0] + Protection.IDLE_MARGIN_RPM
    _, hi = prot.bounds(prot.idle_rpm, float("nan"), 200.0, 0.3)
    assert 0.3 * hi == pytest.approx(prot.steady_fuel(prot.idle_rpm))
    assert 0.3 * 0.97 * hi > prot.steady_fuel(prot.table.rpm[0])  # 3 % short: still inside


def test_the_t4_regulator_and_the_overspeed_regulator_cut_the_fuel(prot):
    # T4 100 degC over its limit: the fuel is cut below the last command, by the T4 regulator
    # or by the accel schedule at the effectiveness the hot T4 shows (whichever is lower)
    _, hi = prot.bounds(27000.0, 1100.0, 154.0, 1.0)
    assert hi < 0.95 * 154.0 and prot._hi_which in (Limiter.T4, Limiter.ACCEL)
    lim = prot.limits
    hard = lim.model_copy(update={"temperature": lim.temperature.model_copy(
        update={"t4_gain": 1.0})})  # a harder regulator takes over
    p2 = Protection(hard, prot.table, prot.fuel)
    _, hi2 = p2.bounds(27000.0, 1100.0, 154.0, 1.0)
    assert p2._hi_which is Limiter.T4 and hi2 < hi
    _, hi = prot.bounds(29900.0, float("nan"), 150.0, 1.0)
    assert prot._hi_which is Limiter.OVERSPEED and hi < prot.table.steady_fuel(29900.0)


def run(sc, **cfg):
    return offline_run(sc, EcuConfig(ecu_model="envelope", **cfg), seed=1,
                       plant=PlantOptions(model="clm"))


def test_big_steps_stay_within_every_limit_and_the_limiters_act():
    sc = Scenario(name="steps", duration_s=16.0, seed=1,
                  reference=Reference(rpm=[(0.0, 19000.0), (2.0, 29000.0), (8.0, 19000.0)]))
    lim = load_limits()
    for controller in ("smc", "pi"):
        c = run(sc, controller=controller)
        verdict = protection_metrics(c, lim.summary())["per_limit"]
        assert all(verdict[k]["allowance_held"] for k in ("rpm", "t4")) and verdict["surge"]["held"]
        assert np.nanmax(c["rpm_true"]) <= lim.speed.rpm_max
        # inside the steady EGT limit but for the measured T4's noise (sigma ~3 degC), which
        # the regulator acts on (measured: 900.6 degC for 0.02 s, the SMC)
        assert np.nanmax(c["t4_true"]) <= lim.temperature.t4_max_degC + 5.0
        # the accel schedule runs T4 at its limit: samples above it 0.12 s in all (one
        # excursion of 0.75 s, the dips between shorter than the 1 s that would end it)
        assert verdict["t4"]["time_above_steady_s"] <= 0.25
        assert np.nanmin(c["surge_margin"]) > 1.0
        used = set(np.unique(c["limiter"]).astype(int))
        assert {Limiter.SPEED, Limiter.ACCEL} <= used, used
        assert abs(np.mean((c["rpm_true"] - c["rpm_ref"])[c["t"] > 14.0])) < 30.0  # back on ref
        assert not np.any(c["act_detected"])
        if controller == "pi":  # the SMC's run: the known false alarm below
            assert not np.any(c["sens_detected"])


@pytest.mark.xfail(strict=True, reason="issue 24: the reading monitor learns each sensor's own "
                   "noise from what the engine shows in the first 3 s; under the 900 degC accel "
                   "schedule this run's T4 is quieter then (learned 4.3x the design variance, "
                   "12.8x under the old 1000 degC limit) and the 29 -> 19 krpm decel's ringing "
                   "is named T4 noise at 8.8 s (seeds 1 and 5 of 8)")
def test_big_steps_raise_no_sensor_alarm_with_the_smc():
    sc = Scenario(name="steps", duration_s=10.0, seed=1,
                  reference=Reference(rpm=[(0.0, 19000.0), (2.0, 29000.0), (8.0, 19000.0)]))
    c = run(sc)
    assert not np.any(c["sens_detected"])


def test_an_unreachable_reference_is_saturated_with_the_achievable_speed(uncapped_limits):
    """The metering maximum's authority (the accommodation cap off: with it on, a 70 % loss
    is held at idle, the cap's floor -- docs/ftc.md "Accommodation cap")."""
    sc = Scenario(name="l70", duration_s=12.0, seed=1, reference=Reference(rpm=[(0.0, 28000.0)]),
                  faults=[Fault(target="actuator", kind="loss", onset_s=5.0, magnitude=0.7)])
    c = run(sc, protection={"limits_path": str(uncapped_limits)})
    late = c["t"] > 9.0
    assert np.all(c["mode"][late] == Mode.SATURATED)
    fuel_max = 0.3 * load_engine_data().fuel.max  # what reaches the burner at full stroke
    achievable = float(np.interp(fuel_max, QuasiSteadyTable.load().u_ss,
                                 QuasiSteadyTable.load().rpm))
    assert np.nanmean(c["achievable_rpm"][late]) == pytest.approx(achievable, rel=0.02)
    assert abs(np.mean(c["rpm_true"][late]) - achievable) < 300.0  # holds the best safe speed
    assert np.all(c["limiter"][late] == Limiter.METERING_MAX)


def test_the_pi_never_claims_an_accommodation_and_integrates_the_raw_rpm():
    loss = Scenario(name="l", duration_s=9.0, seed=1, reference=Reference(rpm=[(0.0, 27000.0)]),
                    faults=[Fault(target="actuator", kind="loss", onset_s=5.0, magnitude=0.3)])
    c = run(loss, controller="pi")
    assert np.any(c["act_detected"])
    assert Mode.ACTUATOR_ACCOMMODATED not in set(c["mode"].astype(int))
    assert Mode.ACTUATOR_DETECTED in set(c["mode"].astype(int))
    s = run(loss)  # the SMC does accommodate
    assert Mode.ACTUATOR_ACCOMMODATED in set(s["mode"].astype(int))
    bias = Scenario(name="b", duration_s=10.0, seed=1, reference=Reference(rpm=[(0.0, 27000.0)]),
                    faults=[Fault(target="RPM", kind="bias", onset_s=5.0, magnitude=0.02)])
    raw = run(bias, controller="pi")
    rec = run(bias, controller="pi-rec")
    late = raw["t"] > 8.0
    # the baseline follows the biased sensor (true speed 2 % low); PI with reconstruction not
    assert np.mean(raw["rpm_true"][late]) == pytest.approx(27000.0 / 1.02 * 1.0, rel=2e-3) or \
        np.mean(raw["rpm_true"][late]) < 27000.0 - 400.0
    assert abs(np.mean(rec["rpm_true"][late]) - 27000.0) < 30.0
    assert Mode.SENSOR_RECONSTRUCTED not in set(raw["mode"].astype(int))


def _clear_t4_kp(prot, rpm: float, burner: float) -> tuple[float, float]:
    """The quasi-steady T4 and K_p at ``rpm`` with ``burner`` g/s, read off the table directly
    (bilinear: the two grid speeds around rpm, the ratio interpolated on each)."""
    t = prot.table
    i = int(np.searchsorted(t.rpm, rpm)) - 1
    w = (rpm - t.rpm[i]) / (t.rpm[i + 1] - t.rpm[i])
    out = []
    for col in (t.gas[:, :, 5], t.surge_margin):
        a = np.interp(burner / t.u_ss[i], t.ratio, col[i])
        b = np.interp(burner / t.u_ss[i + 1], t.ratio, col[i + 1])
        out.append((1 - w) * a + w * b)
    return out[0], out[1]


def test_the_accommodation_cap_bounds_the_valve_by_what_a_vanishing_loss_leaves_safe(prot,
                                                                                     free):
    """The cap (on by default in the envelope design): the valve never opens beyond the fuel
    that, the loss gone, keeps the quasi-steady T4 at the transient allowance less the margin
    and K_p above its clear margin -- judged here on the table itself, not the schedule."""
    lim = prot.limits
    assert prot.capped and lim.accommodation.enabled is None  # shipped: on where the table is
    t4_clear = lim.temperature.t4_transient_degC - lim.accommodation.t4_margin_degC
    for rpm in (19000.0, 23000.0, 26800.0, 28000.0):  # 30 %: above the idle floor here
        _, hi = prot.bounds(rpm, float("nan"), 200.0, 0.7)
        assert prot.judge(300.0, hi) is Limiter.ACCOMMODATION
        t4, kp = _clear_t4_kp(prot, rpm, hi)  # the loss vanishes: all of it reaches the burner
        assert t4 <= t4_clear + 2.0 and kp >= lim.accommodation.surge_margin - 2e-3
        t4_more, kp_more = _clear_t4_kp(prot, rpm, 1.03 * hi)  # and it is the bound, not less
        assert t4_more > t4_clear or kp_more < lim.accommodation.surge_margin
        # a fuel path that gives more than the design (b-scale 1.1, learned as beta -0.1):
        # the clear brings 1.1 x the valve, so the cap is 1 / 1.1 of it
        _, hi_b = prot.bounds(rpm, float("nan"), 200.0, 0.7, healthy=1.1)
        assert hi_b == pytest.approx(hi / 1.1)
    # a healthy engine: the cap is above the accel schedule, nothing changes
    _, hi = prot.bounds(27000.0, float("nan"), 100.0, 1.0)
    assert hi == pytest.approx(prot.schedule(27000.0)[1]) and prot.judge(200.0, hi) is Limiter.ACCEL
    off = free
    _, hi_free = off.bounds(27000.0, float("nan"), 200.0, 0.5)
    assert hi_free == pytest.approx(min(2 * prot.schedule(27000.0)[1], prot.fuel.max))
    # never below the fuel that holds idle (the floor) at the believed effectiveness ...
    _, hi = prot.bounds(17500.0, float("nan"), 100.0, 0.5)
    assert hi == pytest.approx(prot.steady_fuel(prot.idle_rpm) / 0.5)
    # ... and below idle a regulator towards it, the overspeed regulator's form mirrored
    gain = lim.speed.overspeed_gain
    assert prot.floor(16500.0) == pytest.approx(prot.steady_fuel(16500.0) + gain * 500.0)
    assert prot.floor(18000.0) == pytest.approx(prot.steady_fuel(prot.idle_rpm))
    # the speed the capped fuel holds (the largest whose steady fuel (1 - beta) x cap reaches)
    for g in (0.8, 0.75, 0.66):
        n = prot.achievable(g)
        assert g * prot.cap(n - 50.0, g) >= prot.steady_fuel(n - 50.0)
        assert g * prot.cap(n + 50.0, g) < prot.steady_fuel(n + 50.0)
    assert off.achievable(0.65) == pytest.approx(prot.top_rpm)  # uncapped: where steady T4 = 900
    assert prot.achievable(0.5) == pytest.approx(prot.idle_rpm, abs=5.0)  # idle, the floor


def test_the_achievable_speed_is_one_the_engine_can_get_to(prot):
    """Capped, a 35 % loss holds 19-21 800 rpm but not 17 500-18 500 (the clear schedule's
    ratio dips there): from 17 000 the engine cannot climb through, from above it falls to
    the band's top, not below it (a review: SATURATED toggled on 52 % of the ticks and the
    achievable speed jumped between 16 806 and 22 273 with the highest speed anywhere)."""
    assert prot.achievable(0.65) > 21_000.0  # the highest anywhere
    assert prot.achievable(0.65, rpm_now=17_000.0) == pytest.approx(prot.idle_rpm, abs=300.0)
    assert prot.achievable(0.65, rpm_now=21_000.0) == pytest.approx(prot.achievable(0.65))
    assert prot.achievable(0.65, rpm_now=28_000.0) == pytest.approx(prot.achievable(0.65))
    for g in (0.8, 0.7, 0.5):  # where the band is one piece, the start does not matter
        assert {round(prot.achievable(g, rpm_now=r)) for r in (16e3, 21e3, 28e3)} == {
            round(prot.achievable(g))}


def _clear_case(rpm: float, loss: float, *, onset: float = 5.0, health=None,
                duration: float = 16.0) -> dict:
    plant = {} if health is None else {"plant": {"health": health}}
    sc = Scenario.model_validate({
        "name": "clear", "duration_s": duration, "seed": 1, "reference": {"rpm": [[0.0, rpm]]},
        "faults": [{"target": "actuator", "kind": "loss", "onset_s": onset, "magnitude": loss},
                   {"target": "actuator", "kind": "loss", "onset_s": 11.0, "magnitude": 0.0}],
        **plant})
    return run(sc)


def test_the_cap_knows_a_worn_engine_runs_hot_and_needs_more_fuel():
    """Found by a review (3 % wear on the compressor's and turbine's efficiencies, and the
    generator's 3 % corner on four components): the table's clear schedule and floor are the
    healthy engine's. A 15 % loss at 27 000 rpm cleared at 951 degC (the worn engine 50-100
    degC hotter than the table, the margin 10); a 30 % loss at 23 000 rpm ran the engine to
    14 670 rpm, out of the table, and cleared at 1 003 degC. With the measured T4's excess over
    the table in the clear schedule and a regulator in the floor: 928 degC, and 16 775 rpm at
    the least (measured)."""
    summary = load_limits().summary()
    corner = {"etac": -0.03, "etat": -0.03, "flowc": -0.03, "flowt": 0.03}
    c = _clear_case(27000.0, 0.15, health=corner)
    assert protection_metrics(c, summary)["per_limit"]["t4"]["allowance_held"]
    c = _clear_case(23000.0, 0.30, health={"etac": -0.03, "etat": -0.03})
    assert np.min(c["rpm_true"]) > 16_000.0  # inside the table
    # (its clear from idle is 953 degC: 30 % on this worn engine is beyond what idle can hold
    # safely, the class docs/ftc.md "Accommodation cap" names)


def test_a_loss_learned_into_the_baseline_is_still_capped():
    """Found by a review: a loss that sets in during the baseline's learning (or ramps slowly)
    is learned as the fuel path's own beta_b (up to 30 %); with healthy = 1 - beta_b the cap
    stood 43 % too loose and the clear reached 1 054 degC. The cap never takes the healthy
    path below the design's (healthy >= 1): measured 913 degC."""
    c = _clear_case(28000.0, 0.30, onset=1.0)
    assert protection_metrics(c, load_limits().summary())["per_limit"]["t4"]["allowance_held"]
    assert np.nanmax(c["health_beta"]) > 0.2  # it was learned into the baseline


def test_a_loss_learned_on_top_of_a_strong_fuel_path_is_still_capped():
    """Found by a second review: on a b-scale 1.1 engine (learned beta_b -0.1) a 30 % loss
    ramped over 40 s is learned into the baseline (beta_b to +0.23) and healthy = max(1, 1 -
    beta_b) fell to 1, so the clear brought 1.1 x a valve capped for 1.0: 994 degC for a tick.
    healthy never comes down: measured 913 degC."""
    sc = Scenario.model_validate({
        "name": "ramp", "duration_s": 52.0, "seed": 1, "reference": {"rpm": [[0.0, 28000.0]]},
        "faults": [{"target": "actuator", "kind": "loss", "onset_s": 5.0, "magnitude": 0.3,
                    "ramp_s": 40.0},
                   {"target": "actuator", "kind": "loss", "onset_s": 48.0, "magnitude": 0.0}]})
    c = offline_run(sc, EcuConfig(ecu_model="envelope"), seed=1,
                    plant=PlantOptions(model="clm", b_scale=1.1))
    assert np.nanmax(c["health_beta"]) > 0.15  # learned into the baseline, no alarm
    assert protection_metrics(c, load_limits().summary())["per_limit"]["t4"]["allowance_held"]


def test_a_capped_accommodation_stays_inside_the_limits_when_the_loss_clears(uncapped_limits):
    """Issue 25's case: a 35 % loss at 26.8 krpm that clears. Uncapped the valve stands at
    1 / 0.65 of the steady fuel and the clear overshoots T4 beyond its transient allowance
    (measured 1 058 degC); capped (the default) the engine is held where a clear stays inside
    it while the loss lasts (SATURATED at ~21 800 rpm, the cap has the fuel) and the clear stays
    inside the allowance with K_p > 1.1 (measured 903 degC for one tick, 1.18)."""
    sc = Scenario(name="clear35", duration_s=16.0, seed=1,
                  reference=Reference(rpm=[(0.0, 26800.0)]),
                  faults=[Fault(target="actuator", kind="loss", onset_s=5.0, magnitude=0.35),
                          Fault(target="actuator", kind="loss", onset_s=11.0, magnitude=0.0)])
    free = run(sc, protection={"limits_path": str(uncapped_limits)})
    capped = run(sc)
    after = capped["t"] > 11.0
    summary = load_limits().summary()
    t4_free = protection_metrics({k: v[after] for k, v in free.items()}, summary)["per_limit"]
    t4_cap = protection_metrics({k: v[after] for k, v in capped.items()}, summary)["per_limit"]
    assert not t4_free["t4"]["allowance_held"]
    assert t4_cap["t4"]["allowance_held"] and t4_cap["t4"]["longest_above_steady_s"] <= 0.05
    assert np.nanmin(capped["surge_margin"][capped["t"] > 5.0]) > 1.1
    held = (capped["t"] > 9.0) & (capped["t"] < 11.0)
    assert np.all(capped["mode"][held] == Mode.SATURATED)
    assert np.all(capped["limiter"][held] == Limiter.ACCOMMODATION)
    achievable = np.median(capped["achievable_rpm"][held])
    assert 20_500.0 < achievable < 23_000.0
    assert np.mean(capped["rpm_true"][held]) == pytest.approx(achievable, abs=150.0)
    assert np.mean(capped["rpm_true"][capped["t"] > 15.0]) == pytest.approx(26800.0, abs=60.0)


def _paper(sc, **protection):
    return offline_run(sc, EcuConfig(protection=protection), seed=1)


@pytest.mark.parametrize("name", ["paper-actuator", "paper-sensor-RPM", "paper-sensor-T4"])
def test_protection_in_the_paper_design_leaves_the_papers_scenarios_alone(name):
    """Protection is on in every design; the paper's scenarios never reach a limit, so their
    commands are bit for bit those without it (Table 1's runs are the same scenarios)."""
    from turbojet_shared.scenario import load_scenario
    sc = load_scenario(name)
    on, off = _paper(sc), _paper(sc, enabled=False)
    assert np.array_equal(on["fuel_cmd"], off["fuel_cmd"])
    assert np.all(on["limiter"] == Limiter.SPEED) and np.all(np.isnan(off["limiter"]))
    assert Mode.SATURATED not in set(on["mode"].astype(int))


def test_the_paper_design_is_held_below_overspeed_and_its_t4_limit(tmp_path):
    """The linear design's limit regulators (LinearProtection). With the shipped limits the
    linear model's EGT reaches its 900 degC steady limit near 29 000 rpm, so a reference beyond
    the overspeed limit is held there by the T4 regulator, SATURATED; with the EGT limit raised
    out of the way the overspeed regulator holds it at its setpoint (measured: 29 746 rpm at
    most, 31 616 without protection). A 29.5 krpm hold is held near 900 degC by the T4
    regulator (measured median 909 degC against 959 without)."""
    lim = load_limits()
    sc = Scenario(name="os", duration_s=10.0, seed=1,
                  reference=Reference(rpm=[(0.0, 27000.0), (3.0, 31500.0)]))
    on, off = _paper(sc), _paper(sc, enabled=False)
    late = on["t"] > 7.0
    assert np.max(off["rpm_true"]) > lim.speed.rpm_max + 1000.0
    assert np.max(on["rpm_true"]) <= lim.speed.rpm_max
    assert np.median(on["rpm_true"][late]) < lim.speed.rpm_setpoint - 300.0  # T4 holds it
    assert Limiter.T4 in set(on["limiter"].astype(int))
    assert np.all(on["mode"][late] == Mode.SATURATED)
    d = lim.model_dump(exclude_none=True)
    d["temperature"].update(t4_max_degC=1300.0, t4_transient_degC=1350.0)
    path = tmp_path / "limits.toml"
    path.write_bytes(tomli_w.dumps(d).encode())
    hot = _paper(sc, limits_path=str(path))
    assert np.max(hot["rpm_true"]) <= lim.speed.rpm_max
    assert Limiter.OVERSPEED in set(hot["limiter"].astype(int))
    assert np.all(hot["mode"][late] == Mode.SATURATED)
    assert np.median(hot["rpm_true"][late]) == pytest.approx(lim.speed.rpm_setpoint, abs=50.0)
    d = lim.model_dump(exclude_none=True)
    sc = Scenario(name="t4", duration_s=10.0, seed=1,
                  reference=Reference(rpm=[(0.0, 27000.0), (3.0, 29500.0)]))
    on = _paper(sc)
    off = _paper(sc, enabled=False)
    late = on["t"] > 7.0
    assert np.median(off["t4_true"][late]) > 950.0
    assert np.median(on["t4_true"][late]) < 915.0
    assert Limiter.T4 in set(on["limiter"].astype(int))
    d["accommodation"]["enabled"] = True  # the cap needs a table the paper has not
    path.write_bytes(tomli_w.dumps(d).encode())
    from turbojet_shared.model import ModelError
    with pytest.raises(ModelError, match=r"\[accommodation\] enabled = true needs the"):
        _paper(sc, limits_path=str(path))


def test_limits_are_stated_steady_transient_and_for_how_long(tmp_path):
    """limits.toml states each limit as engines do; a file out of order is refused by name."""
    lim = load_limits()
    s = lim.summary()
    assert s["rpm_max"] < s["rpm_transient"] and s["t4_max_degC"] < s["t4_transient_degC"]
    assert s["rpm_transient_s"] > 0 and s["t4_transient_s"] > 0
    d = lim.model_dump(exclude_none=True)
    d["temperature"]["t4_transient_degC"] = d["temperature"]["t4_max_degC"] - 1.0
    bad = tmp_path / "limits.toml"
    bad.write_bytes(tomli_w.dumps(d).encode())
    from turbojet_shared.model import ModelError
    with pytest.raises(ModelError, match="t4_transient_degC"):
        load_limits(bad)
    d = lim.model_dump(exclude_none=True)
    d["speed"]["rpm_setpoint"] = d["speed"]["rpm_max"] + 1.0
    bad.write_bytes(tomli_w.dumps(d).encode())
    with pytest.raises(ModelError, match="rpm_setpoint < rpm_max"):
        load_limits(bad)


def test_metrics_judge_each_limit_by_its_allowance():
    """protection.per_limit: a short excursion inside the transient value holds the allowance;
    one too long, or one above the transient value, does not; a surge never holds."""
    s = load_limits().summary()
    n = 2000
    base = {"rpm_true": np.full(n, 27000.0), "t4_true": np.full(n, 800.0),
            "surge_margin": np.full(n, 1.2)}

    def verdict(**over):
        cols = {k: v.copy() for k, v in base.items()}
        for k, (sl, val) in over.items():
            cols[k][sl] = val
        return protection_metrics(cols, s)["per_limit"]

    v = verdict(t4_true=(slice(100, 150), 930.0))  # 0.5 s at 930 degC: allowed
    assert v["t4"]["allowance_held"] and v["t4"]["longest_above_steady_s"] == pytest.approx(0.5)
    assert v["t4"]["peak"] == pytest.approx(930.0) and v["rpm"]["allowance_held"]
    v = verdict(t4_true=(slice(100, 700), 930.0))  # 6 s: longer than the 5 s allowance
    assert not v["t4"]["allowance_held"]
    v = verdict(t4_true=(slice(100, 101), 960.0))  # one sample above the transient value
    assert not v["t4"]["allowance_held"] and v["t4"]["time_above_steady_s"] == pytest.approx(0.01)
    v = verdict(rpm_true=(slice(10, 20), 30200.0))
    assert v["rpm"]["allowance_held"] and v["rpm"]["time_above_steady_s"] == pytest.approx(0.1)
    v = verdict(rpm_true=(slice(10, 20), 30400.0))
    assert not v["rpm"]["allowance_held"]
    v = verdict(surge_margin=(slice(5, 6), 0.99))
    assert not v["surge"]["held"] and v["surge"]["min"] == pytest.approx(0.99)
    # two excursions: the longest one counts against the allowance, both in the total
    cols = {k: v.copy() for k, v in base.items()}
    cols["t4_true"][100:400] = 920.0
    cols["t4_true"][600:900] = 920.0
    v = protection_metrics(cols, s)["per_limit"]["t4"]
    assert v["time_above_steady_s"] == pytest.approx(6.0)
    assert v["longest_above_steady_s"] == pytest.approx(3.0) and v["allowance_held"]


def test_an_excursion_is_not_split_by_a_gap_or_a_dip():
    """Review findings: a missing sample continues the excursion; a dip below the steady limit
    shorter than 1 s (a regulator chattering about it) does not start a new one; one still
    open when the run ends says so."""
    s = load_limits().summary()
    n = 4000
    cols = {"rpm_true": np.full(n, 27000.0), "t4_true": np.full(n, 800.0),
            "surge_margin": np.full(n, 1.2)}
    cols["t4_true"][100:900] = 940.0  # 8 s ...
    cols["t4_true"][500] = np.nan  # ... with a gap
    v = protection_metrics(cols, s)["per_limit"]["t4"]
    assert v["longest_above_steady_s"] == pytest.approx(8.0) and not v["allowance_held"]
    cols["t4_true"][:] = 910.0  # 40 s at 910 with a 899 sample every 4 s
    cols["t4_true"][::400] = 899.0
    v = protection_metrics(cols, s)["per_limit"]["t4"]
    assert v["longest_above_steady_s"] > 39.0 and not v["allowance_held"] and v["open_at_end"]
    cols["t4_true"][:] = 800.0
    cols["t4_true"][100:300] = 920.0
    cols["t4_true"][450:650] = 920.0  # 1.5 s below between: two excursions of 2 s
    v = protection_metrics(cols, s)["per_limit"]["t4"]
    assert v["longest_above_steady_s"] == pytest.approx(2.0) and v["allowance_held"]
    assert v["time_above_steady_s"] == pytest.approx(4.0) and not v["open_at_end"]
