"""Engine protection (issue 10): schedules, the min-max selection, authority, honest modes."""

from __future__ import annotations

import numpy as np
import pytest
import tomli_w

from ecu.config import EcuConfig
from ecu.protection import Limiter, Protection, load_limits
from ecu.status import Mode
from plant_sim.build import PlantOptions
from turbojet.runs import offline_run
from turbojet_shared.envelope import QuasiSteadyTable
from turbojet_shared.model import load_engine_data
from turbojet_shared.scenario import Fault, Reference, Scenario


@pytest.fixture(scope="module")
def prot():
    return Protection(load_limits(), QuasiSteadyTable.load(), load_engine_data().fuel)


def test_schedules_bracket_the_operating_line_with_the_documented_margins(prot):
    t, lim = prot.table, prot.limits
    ok = t.rpm <= lim.speed.rpm_max  # above the limit the T4 limit is under the steady fuel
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


def test_bounds_divide_by_the_effectiveness_so_an_accommodation_is_not_blocked(prot):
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
        assert np.nanmax(c["rpm_true"]) <= lim.speed.rpm_max
        assert np.nanmax(c["t4_true"]) <= lim.temperature.t4_max_degC
        assert np.nanmin(c["surge_margin"]) > 1.0
        used = set(np.unique(c["limiter"]).astype(int))
        assert {Limiter.SPEED, Limiter.ACCEL} <= used, used
        assert abs(np.mean((c["rpm_true"] - c["rpm_ref"])[c["t"] > 14.0])) < 30.0  # back on ref
        assert not np.any(c["act_detected"]) and not np.any(c["sens_detected"])


def test_an_unreachable_reference_is_saturated_with_the_achievable_speed():
    sc = Scenario(name="l70", duration_s=12.0, seed=1, reference=Reference(rpm=[(0.0, 28000.0)]),
                  faults=[Fault(target="actuator", kind="loss", onset_s=5.0, magnitude=0.7)])
    c = run(sc)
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


def _capped(prot, k: float = 1.0) -> Protection:
    lim = prot.limits
    return Protection(lim.model_copy(update={"schedules": lim.schedules.model_copy(
        update={"accommodation_k": k})}), prot.table, prot.fuel)


def test_the_accommodation_cap_bounds_the_valve_by_what_a_vanishing_loss_leaves_safe(prot):
    assert prot.limits.schedules.accommodation_k is None  # shipped: off (docs/ftc.md)
    cap = _capped(prot)
    _, acc = cap.schedule(27000.0)
    _, hi_free = prot.bounds(27000.0, float("nan"), 200.0, 0.5)
    _, hi = cap.bounds(27000.0, float("nan"), 200.0, 0.5)
    assert hi_free == pytest.approx(min(2 * acc, prot.fuel.max))  # 1 / (1 - beta) x accel
    assert hi == pytest.approx(acc) and cap.judge(300.0, hi) is Limiter.ACCOMMODATION
    _, hi = cap.bounds(27000.0, float("nan"), 100.0, 1.0)  # a healthy engine: nothing changes
    assert hi == pytest.approx(prot.bounds(27000.0, float("nan"), 100.0, 1.0)[1])
    # never below the fuel that holds idle at the believed effectiveness
    _, hi = cap.bounds(16000.0, float("nan"), 100.0, 0.3)
    assert hi == pytest.approx(max(cap.schedule(16000.0)[1], prot.table.u_ss[0] / 0.3))
    # the speed the capped fuel holds: the table's, down to idle (measured 24 900 rpm at 35 %)
    assert prot.achievable(0.65) == pytest.approx(prot.limits.speed.rpm_max)
    assert 24_000.0 < cap.achievable(0.65) < 26_000.0
    assert cap.achievable(0.3) == pytest.approx(prot.table.rpm[0])


def test_a_capped_accommodation_stays_inside_the_limits_when_the_loss_clears(tmp_path):
    """Issue 25's case: a 35 % loss at 26.8 krpm that clears. Uncapped the valve stands at
    1 / 0.65 of the steady fuel and the clear overshoots T4 (measured 1 044 degC in the issue);
    capped the engine runs slower while the loss lasts (SATURATED, the cap has the fuel) and
    the clear stays below the T4 limit with K_p > 1.1 (measured 965 degC, 1.16)."""
    text = load_limits().model_dump()
    text["schedules"]["accommodation_k"] = 1.0
    path = tmp_path / "limits.toml"
    path.write_bytes(tomli_w.dumps(text).encode())
    sc = Scenario(name="clear35", duration_s=16.0, seed=1,
                  reference=Reference(rpm=[(0.0, 26800.0)]),
                  faults=[Fault(target="actuator", kind="loss", onset_s=5.0, magnitude=0.35),
                          Fault(target="actuator", kind="loss", onset_s=11.0, magnitude=0.0)])
    free = run(sc)
    capped = run(sc, protection={"limits_path": str(path)})
    after = capped["t"] > 11.0
    lim = load_limits().temperature.t4_max_degC
    assert np.max(free["t4_true"][after]) > lim
    assert np.max(capped["t4_true"][after]) < lim - 10.0
    assert np.nanmin(capped["surge_margin"][capped["t"] > 5.0]) > 1.1
    held = (capped["t"] > 9.0) & (capped["t"] < 11.0)
    assert np.all(capped["mode"][held] == Mode.SATURATED)
    assert np.all(capped["limiter"][held] == Limiter.ACCOMMODATION)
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
    """The linear design's limit regulators (LinearProtection): a reference beyond the
    overspeed limit is held at the regulator's setpoint, SATURATED (measured: 29 746 rpm at
    most, 31 616 without protection); with the T4 limit lowered to 900 degC a 29.5 krpm hold is
    held near it by the T4 regulator (measured median 909 degC against 959 without)."""
    lim = load_limits()
    sc = Scenario(name="os", duration_s=10.0, seed=1,
                  reference=Reference(rpm=[(0.0, 27000.0), (3.0, 31500.0)]))
    on, off = _paper(sc), _paper(sc, enabled=False)
    assert np.max(off["rpm_true"]) > lim.speed.rpm_max + 1000.0
    assert np.max(on["rpm_true"]) <= lim.speed.rpm_max
    assert Limiter.OVERSPEED in set(on["limiter"].astype(int))
    late = on["t"] > 7.0
    assert np.all(on["mode"][late] == Mode.SATURATED)
    assert np.median(on["rpm_true"][late]) == pytest.approx(lim.speed.rpm_setpoint, abs=50.0)
    d = lim.model_dump(exclude_none=True)
    d["temperature"]["t4_max_degC"] = 900.0
    path = tmp_path / "limits.toml"
    path.write_bytes(tomli_w.dumps(d).encode())
    sc = Scenario(name="t4", duration_s=10.0, seed=1,
                  reference=Reference(rpm=[(0.0, 27000.0), (3.0, 29500.0)]))
    on = _paper(sc, limits_path=str(path))
    off = _paper(sc, enabled=False)
    late = on["t"] > 7.0
    assert np.median(off["t4_true"][late]) > 950.0
    assert np.median(on["t4_true"][late]) < 915.0
    assert Limiter.T4 in set(on["limiter"].astype(int))
    d["schedules"]["accommodation_k"] = 1.0  # the cap needs a schedule the paper has not
    path.write_bytes(tomli_w.dumps(d).encode())
    from turbojet_shared.model import ModelError
    with pytest.raises(ModelError, match="accommodation_k needs the envelope"):
        _paper(sc, limits_path=str(path))
