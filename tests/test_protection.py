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
def prot():
    return Protection(load_limits(), QuasiSteadyTable.load(), load_engine_data().fuel)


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
    # the speed the capped fuel holds: the table's, down to idle (measured 25 600 rpm at 25 %;
    # at 35 % no speed above idle is safe to accommodate under the 900 degC schedule)
    assert prot.achievable(0.65) == pytest.approx(prot.top_rpm)  # where steady T4 = 900
    assert 25_000.0 < cap.achievable(0.75) < 26_200.0
    assert cap.achievable(0.65) == pytest.approx(prot.table.rpm[0])
    assert cap.achievable(0.3) == pytest.approx(prot.table.rpm[0])


def test_a_capped_accommodation_stays_inside_the_limits_when_the_loss_clears(tmp_path):
    """Issue 25's case: a 35 % loss at 26.8 krpm that clears. Uncapped the valve stands at
    1 / 0.65 of the steady fuel and the clear overshoots T4 beyond its transient allowance
    (measured 1 044 degC, as in the issue); capped the engine runs at idle while the loss lasts
    (SATURATED, the cap has the fuel: no speed above idle is safe to accommodate 35 % under the
    900 degC schedule) and the clear stays inside the allowance with K_p > 1.1 (measured
    941 degC for one tick, 1.18)."""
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
    summary = load_limits().summary()
    t4_free = protection_metrics({k: v[after] for k, v in free.items()}, summary)["per_limit"]
    t4_cap = protection_metrics({k: v[after] for k, v in capped.items()}, summary)["per_limit"]
    assert not t4_free["t4"]["allowance_held"]
    assert t4_cap["t4"]["allowance_held"] and t4_cap["t4"]["longest_above_steady_s"] <= 0.05
    assert np.nanmin(capped["surge_margin"][capped["t"] > 5.0]) > 1.1
    held = (capped["t"] > 9.0) & (capped["t"] < 11.0)
    assert np.all(capped["mode"][held] == Mode.SATURATED)
    assert np.all(capped["limiter"][held] == Limiter.ACCOMMODATION)
    assert np.mean(capped["rpm_true"][held]) < 16_500.0  # idle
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
    d["schedules"]["accommodation_k"] = 1.0  # the cap needs a schedule the paper has not
    path.write_bytes(tomli_w.dumps(d).encode())
    from turbojet_shared.model import ModelError
    with pytest.raises(ModelError, match="accommodation_k needs the envelope"):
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
