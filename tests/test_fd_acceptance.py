"""Issue acceptance: detection, isolation, delay, accuracy and false alarms of the FD (GLR and
PAM) on the paper's scenarios and on others (times, magnitudes, signs, references)."""

import numpy as np
import pytest
from fdutil import make_scenario, run

PAPER = ["paper-actuator", *(f"paper-sensor-{s}" for s in ("RPM", "P2", "T2", "P4", "T4"))]
MAX_DELAY = {"actuator": 0.10, "sensor": 0.20}


def check_entries(cols, m, *, settle_s=0.5):
    """Every non-zero entry detected, isolated right, in time; estimate settles within 10 %."""
    assert m["false_alarms"] == 0, m["false_alarm_events"]
    t = cols["t"]
    entries = m["faults"]
    for j, f in enumerate(entries):
        if f["magnitude"] == 0.0:
            continue
        assert f["detected"], f
        assert f["isolated_as"] == f["target"], f
        limit = MAX_DELAY["actuator" if f["target"] == "actuator" else "sensor"]
        assert f["detection_delay_s"] <= limit, f
        # settled estimate: mean over [onset + settle_s, next change of this target)
        nxt = [g["onset_s"] for g in entries if g["target"] == f["target"] and g["onset_s"] > f["onset_s"]]
        end = min(nxt) if nxt else t[-1] + 0.01
        w = (t >= f["onset_s"] + settle_s) & (t < end)
        col = "beta_hat" if f["target"] == "actuator" else f"bias_hat_{m['sensor_fd']}_{f['target']}"
        est = cols[col][w].mean()
        assert abs(est - f["magnitude"]) <= 0.10 * abs(f["magnitude"]), (f, est)


@pytest.mark.parametrize("method", ["glr", "pam"])
@pytest.mark.parametrize("scenario", PAPER)
def test_paper_scenarios(scenario, method):
    cols, m = run(scenario, sensor_fd=method)
    check_entries(cols, m)


OTHER = [
    # (faults, reference)
    ([("actuator", 4.3, 0.3), ("actuator", 12.77, 0.6), ("actuator", 16.0, 0.0)],
     [[0.0, 27000.0], [9.0, 26500.0]]),
    ([("actuator", 3.0, 0.1)], [[0.0, 27000.0], [5.0, 27800.0], [11.0, 27200.0]]),
    ([("RPM", 5.55, -0.03), ("RPM", 14.0, 0.015)], [[0.0, 27000.0], [2.0, 27600.0]]),
    ([("P2", 3.21, -0.02), ("P2", 9.0, 0.0)], [[0.0, 27000.0], [6.0, 26800.0]]),
    ([("T2", 11.0, 0.05)], [[0.0, 27000.0]]),
    ([("P4", 2.5, -0.01)], [[0.0, 27000.0], [1.0, 28200.0]]),
    ([("T4", 8.88, -0.04), ("T4", 13.0, -0.015)], [[0.0, 27000.0], [4.0, 27400.0]]),
]


@pytest.mark.parametrize("method", ["glr", "pam"])
@pytest.mark.parametrize("case", range(len(OTHER)))
def test_other_times_magnitudes_signs_and_references(case, method):
    faults, ref = OTHER[case]
    sc = make_scenario(faults, ref=ref, duration=18.0, seed=11 + case)
    cols, m = run(sc, sensor_fd=method)
    check_entries(cols, m)


@pytest.mark.parametrize("method", ["glr", "pam"])
def test_clearing_entry_is_reported_and_the_target_released(method):
    sc = make_scenario([("P4", 3.0, 0.02), ("P4", 8.0, 0.0)], duration=14.0, seed=5)
    _cols, m = run(sc, sensor_fd=method)
    clear = m["faults"][1]
    assert clear["detected"] is None and clear["cleared_after_s"] is not None
    assert clear["cleared_after_s"] <= 1.0
    assert m["false_alarms"] == 0


def test_actuator_and_sensor_fault_together_both_named():
    """Outside Assumption 1 (docs/fd.md): an actuator loss, then a T4 bias while it persists.
    Both are detected and named; a spurious second sensor alarm may follow (known limit, so
    false alarms are not asserted here)."""
    sc = make_scenario([("actuator", 3.0, 0.4), ("T4", 8.0, 0.02)], duration=14.0, seed=2)
    cols, m = run(sc)
    a, s = m["faults"]
    assert a["detected"] and a["isolated_as"] == "actuator"
    assert s["detected"] and s["isolated_as"] == "T4"
    assert cols["act_detected"][-1] == 1.0


@pytest.mark.slow
@pytest.mark.parametrize("method", ["glr", "pam"])
def test_no_false_alarm_over_50_nominal_seeds(method):
    alarms = []
    for seed in range(50):
        _, m = run("nominal", seed=seed, sensor_fd=method)
        alarms += m["false_alarm_events"]
    assert alarms == []


def test_statistics_far_above_threshold_at_paper_faults():
    cols, _m = run("paper-sensor-P2")
    t = cols["t"]
    assert np.nanmax(cols["stat_glr_P2"][(t >= 7.0) & (t < 7.3)]) > 1000
