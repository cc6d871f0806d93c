"""Scenario files: the shipped ones load, every bad field is named, fault schedules apply."""

import textwrap

import numpy as np
import pytest

from turbojet_shared.scenario import FaultSchedule, ScenarioError, builtin_scenarios, load_scenario

GOOD = """
name = "x"
duration_s = 10.0
seed = 3
[reference]
rpm = [[0.0, 27000.0], [2.0, 28000.0]]
[[faults]]
target = "actuator"
kind = "loss"
onset_s = 4.0
magnitude = 0.3
[noise]
process_std = 0.0004
measurement_std = 0.0004
"""


def write(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(textwrap.dedent(text))
    return p


def test_builtins_are_all_there():
    names = set(builtin_scenarios())
    want = {"nominal", "paper-actuator"} | {f"paper-sensor-{s}" for s in ("RPM", "P2", "T2", "P4", "T4")}
    assert want <= names
    for n in want:
        s = load_scenario(n)
        assert s.duration_s == 30.0 and s.reference.rpm == [(0.0, 27000.0), (2.0, 28000.0), (15.0, 27500.0)]


def test_paper_fault_entries():
    a = load_scenario("paper-actuator")
    assert [(f.target, f.kind, f.onset_s, f.magnitude) for f in a.faults] == [
        ("actuator", "loss", 7.0, 0.5), ("actuator", "loss", 23.0, 0.2)]
    s = load_scenario("paper-sensor-T4")
    assert [(f.target, f.magnitude) for f in s.faults] == [("T4", 0.02), ("T4", 0.01)]


def test_path_is_accepted(tmp_path):
    assert load_scenario(write(tmp_path, GOOD)).seed == 3


@pytest.mark.parametrize(
    "old,new,field,words",
    [
        ('target = "actuator"', 'target = "N2"', "faults.0.target", "'actuator'"),
        ('kind = "loss"', 'kind = "bias"', "faults.0", "takes kind 'loss'"),
        ("magnitude = 0.3", "magnitude = 1.3", "faults.0", "[0, 1]"),
        ("onset_s = 4.0", "onset_s = 40.0", "(top level)", "before duration_s"),
        ("onset_s = 4.0", "onset_s = -1.0", "faults.0.onset_s", "greater than or equal"),
        ("duration_s = 10.0", "duration_s = 0.0", "duration_s", "greater than 0"),
        ("[[0.0, 27000.0], [2.0, 28000.0]]", "[[1.0, 27000.0]]", "reference.rpm", "time 0.0"),
        ("[[0.0, 27000.0], [2.0, 28000.0]]", "[[0.0, 27000.0], [0.0, 1.0]]", "reference.rpm", "increasing"),
        ("process_std = 0.0004", "process_std = -1", "noise.process_std", "greater than or equal"),
        ("seed = 3", "seed = 3\ncolour = 1", "colour", "unknown field"),
    ],
)
def test_bad_fields_are_named(tmp_path, old, new, field, words):
    with pytest.raises(ScenarioError) as e:
        load_scenario(write(tmp_path, GOOD.replace(old, new)))
    msg = str(e.value)
    assert field in msg and words in msg


def test_sensor_bias_kind_and_range(tmp_path):
    bad = GOOD.replace('target = "actuator"', 'target = "P4"')
    with pytest.raises(ScenarioError, match="takes kind 'bias'"):
        load_scenario(write(tmp_path, bad))
    bad = bad.replace('kind = "loss"', 'kind = "bias"').replace("0.3", "0.5")
    with pytest.raises(ScenarioError, match=r"\[-0.3, 0.3\]"):
        load_scenario(write(tmp_path, bad))


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ScenarioError, match="unknown scenario"):
        load_scenario("no-such-scenario")
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(tmp_path / "missing.toml")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(write(tmp_path, "name = "))


def test_fault_schedule_levels_change_at_onset_and_zero_clears():
    s = load_scenario("paper-actuator")
    fs = FaultSchedule(list(s.faults) + [type(s.faults[0])(target="RPM", kind="bias", onset_s=9.005, magnitude=0.0)])
    seen = []
    for k in range(3000):
        fs.advance(k)
        seen.append(fs.beta)
    seen = np.array(seen)
    assert (seen[:700] == 0).all() and (seen[700:2300] == 0.5).all() and (seen[2300:] == 0.2).all()


def test_reference_steps():
    r = load_scenario("nominal").reference
    assert r.at(0.0) == 27000 and r.at(1.999) == 27000 and r.at(2.0) == 28000 and r.at(29.0) == 27500
