"""The scenario generator (turbojet/scengen.py) and one end-to-end run of the benchmark's
per-run evaluation (benchmarks/fd_generalise.py). No timing is judged here."""

from __future__ import annotations

import importlib.util
import itertools
from pathlib import Path

import pytest

from turbojet.scengen import OTHER_KINDS, PROFILES, SPEC, random_scenario
from turbojet_shared.model import SENSORS
from turbojet_shared.scenario import FaultSchedule, Scenario, onset_tick

ROOT = Path(__file__).resolve().parents[1]
SEEDS = range(200)
LAGS = ("fuel_lag_s", "fuel_delay_s", "t4_lag_s", "p_lag_s")


def _group(target: str) -> str:
    return "actuator" if target == "actuator" else "sensor"


@pytest.fixture(scope="module")
def mixed() -> list[Scenario]:
    return [random_scenario(s, duration_s=60.0) for s in SEEDS]


def test_scenarios_are_valid_in_every_profile():
    for profile, seed in itertools.product(PROFILES, range(30)):
        sc = random_scenario(seed, duration_s=30.0, profile=profile)
        assert Scenario.model_validate(sc.model_dump()) == sc
        assert str(seed) in sc.name and profile in sc.name
        assert sc.seed == seed


def test_same_seed_same_scenario_and_different_seeds_differ():
    assert random_scenario(7) == random_scenario(7)
    names_off = {repr(random_scenario(s).model_copy(
        update={"name": "", "description": "", "seed": 0})) for s in range(20)}
    assert len(names_off) == 20


def test_streams_are_independent_across_profiles():
    for seed in range(20):
        m, f = random_scenario(seed), random_scenario(seed, profile="faults-only")
        assert m.faults == f.faults
        refs = {random_scenario(seed, profile=p).reference.rpm.__repr__() for p in PROFILES}
        assert len(refs) == 1


def test_unknown_profile_is_refused():
    with pytest.raises(ValueError, match="profile"):
        random_scenario(1, profile="everything")


def test_each_profile_brings_its_perturbations_and_only_those():
    for profile, (faults, wear, lags) in PROFILES.items():
        scs = [random_scenario(s, duration_s=60.0, profile=profile) for s in range(40)]
        assert any(sc.faults for sc in scs) == faults, profile
        assert all(bool(sc.faults) <= faults for sc in scs), profile
        assert any(sc.plant.wear for sc in scs) == wear, profile
        assert all(sc.plant.wear <= wear for sc in scs), profile
        has_lag = [any(getattr(sc.plant, k) for k in LAGS) for sc in scs]
        assert any(has_lag) == lags and all(h <= lags for h in has_lag), profile
        for sc in scs:  # off means explicitly off, not the plant's default
            assert all(getattr(sc.plant, k) is not None for k in LAGS)
            for v in sc.plant.health.values():
                assert abs(v) <= SPEC.health
        if lags:
            assert max(sc.plant.fuel_lag_s for sc in scs) <= 0.06
            assert max(sc.plant.fuel_delay_s for sc in scs) <= 0.01
            assert max(sc.plant.t4_lag_s for sc in scs) <= 1.0


def test_every_kind_of_event_appears_over_200_seeds(mixed):
    seen = set()
    for sc in mixed:
        fs = sc.faults
        for f in fs:
            seen.add((_group(f.target), f.kind, "clear" if f.magnitude == 0.0 else "set"))
            if f.ramp_s > 0:
                seen.add(("drift", f.target == "actuator"))
            if f.kind == "bias" and f.magnitude:
                seen.add(("bias sign", f.magnitude > 0))
        for a, b in itertools.combinations(fs, 2):
            if a.onset_s == b.onset_s and {_group(a.target), _group(b.target)} == {
                    "actuator", "sensor"}:
                seen.add("pair")
            if (a.target, a.kind) == (b.target, b.kind) and a.magnitude and b.magnitude \
                    and a.kind in ("loss", "bias"):
                seen.add(("level", _group(a.target)))
        release = [f.target == "actuator" and f.kind == "stuck" and not f.magnitude for f in fs]
        seen.add(("events", len({f.onset_s for f, r in zip(fs, release, strict=True) if not r})))
    want = {("actuator", "loss", "set"), ("sensor", "bias", "set"), ("actuator", "loss", "clear"),
            ("sensor", "bias", "clear"), "pair", ("drift", True), ("drift", False),
            ("level", "actuator"), ("level", "sensor"), ("bias sign", True), ("bias sign", False),
            ("actuator", "stuck", "clear"), ("events", 0), ("events", 3)}
    want |= {(g, k, "set") for g, k in OTHER_KINDS}
    assert want <= seen, want - seen
    targets = {f.target for sc in mixed for f in sc.faults}
    assert targets == {"actuator", *SENSORS}


def test_references_stay_in_the_envelope_with_steps_ramps_and_holds(mixed):
    steps = ramps = 0
    for sc in mixed:
        ref = sc.reference
        assert ref.interpolate
        pts = ref.rpm
        assert all(19000.0 <= r <= 29000.0 for _, r in pts)
        assert SPEC.first_hold_s[0] - 1e-9 <= pts[1][0] <= SPEC.first_hold_s[1] + 1e-9
        for (t0, r0), (t1, r1) in itertools.pairwise(pts):
            if r0 == r1:  # a hold
                assert 1.0 - 0.011 <= t1 - t0 <= 6.0 + 0.011 or t0 == 0.0
            elif t1 - t0 <= 0.0100001:
                steps += 1
            else:
                ramps += 1
                assert 200.0 * 0.98 <= abs(r1 - r0) / (t1 - t0) <= 3000.0 * 1.02
        assert pts[-1][0] >= sc.duration_s - SPEC.hold_s[1] - 0.011  # the last hold ends it
    assert steps > 100 and ramps > 100


def test_faults_inside_the_duration_and_their_ranges(mixed):
    for sc in itertools.chain(mixed, (random_scenario(s, duration_s=12.0) for s in SEEDS)):
        last = sc.duration_s - SPEC.end_margin_s
        for f in sc.faults:
            assert f.onset_s < sc.duration_s
            assert f.onset_s >= SPEC.first_onset_s
            release = f.kind == "stuck" and f.target == "actuator" and f.magnitude == 0.0
            assert release or f.onset_s <= last + 1e-9
            assert release or f.onset_s + f.ramp_s <= last + 1e-9
            m = abs(f.magnitude)
            if m and f.kind == "bias":
                assert SPEC.bias[0] <= m <= SPEC.bias[1]
            if m and f.kind == "loss":
                assert SPEC.loss[0] <= m <= SPEC.loss[1]
            if f.ramp_s:
                assert SPEC.drift_ramp_s[0] <= f.ramp_s <= SPEC.drift_ramp_s[1]


def test_at_most_one_sensor_and_one_actuator_fault_at_a_time(mixed):
    for sc in mixed:
        fs = FaultSchedule(list(sc.faults))
        for k in sorted({onset_tick(f.onset_s) for f in sc.faults}):
            fs.advance(k)
            sens = (fs.bias != 0) | (fs.gain != 0) | fs.stuck | (fs.noise > 0)
            assert sens.sum() <= 1, sc.description
            act = [fs.beta > 0, fs.valve_stuck, fs.valve_rate != float("inf")]
            assert sum(act) <= 1, sc.description


def _benchmark():
    spec = importlib.util.spec_from_file_location(
        "fd_generalise", ROOT / "benchmarks" / "fd_generalise.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_one_short_run_end_to_end_gives_the_benchmark_fields():
    bench = _benchmark()
    seed = next(s for s in range(100)
                if random_scenario(s, duration_s=10.0, profile="faults-only").faults)
    sc = random_scenario(seed, duration_s=10.0, profile="faults-only")
    r = bench.evaluate_run(seed, "glr", "faults-only", 10.0)
    assert "error" not in r, r.get("traceback")
    assert r["scenario"] == sc.name and r["method"] == "glr"
    assert len(r["entries"]) == len(sc.faults)
    for e, f in zip(r["entries"], sc.faults, strict=True):
        assert (e["target"], e["kind"], e["onset_s"]) == (f.target, f.kind, f.onset_s)
        assert e["category"] in (*bench.CATEGORIES, "other", "clear")
        if e["category"] != "clear":
            assert isinstance(e["detected"], bool) and isinstance(e["in_time"], bool)
        if "above_floor" in e:
            assert {"previous", "deadline_s", "delay_s", "named"} <= set(e)
    for key in ("false_alarms", "false_alarm_events", "stuck_alarms", "clears",
                "wrongly_named_s", "alarms_total", "hold_err_median", "hold_err_max",
                "hold_err_ticks", "wall_s"):
        assert key in r, key
    assert r["hold_err_ticks"] > 0 and r["hold_err_max"] >= r["hold_err_median"] >= 0.0
    text = bench.table("glr", [r], "faults-only", 10.0)
    assert "ALL above floor" in text and "false alarms" in text
