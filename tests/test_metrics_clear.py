"""metrics.json sees faults that clear: wrongly_named_s, stuck_alarms, clears, alarms_total."""

from __future__ import annotations

import numpy as np
import pytest

from ecu.status import Isolated
from turbojet.metrics import GRACE_AFTER_CLEAR_S, compute_metrics, truly_faulty
from turbojet_shared.model import SENSORS, TS
from turbojet_shared.scenario import Fault, FaultSchedule

N = 1000  # 10 s of run


def _cols(faults: list[Fault], n: int = N) -> dict[str, np.ndarray]:
    """A run that tracks perfectly, with the true levels of ``faults`` and nothing named."""
    fs = FaultSchedule(faults)
    beta = np.zeros(n)
    bias = np.zeros((n, len(SENSORS)))
    for k in range(n):
        fs.advance(k)
        beta[k], bias[k] = fs.beta, fs.bias
    cols = {
        "t": np.arange(n) * TS,
        "rpm_ref": np.full(n, 27000.0),
        "rpm_true": np.full(n, 27000.0),
        "beta_true": beta,
        "beta_hat": beta.copy(),
        "act_detected": np.zeros(n),
        "sens_detected": np.zeros(n),
        "isolated": np.zeros(n),
    }
    for i, s in enumerate(SENSORS):
        cols[f"bias_true_{s}"] = bias[:, i].copy()
        cols[f"bias_hat_glr_{s}"] = bias[:, i].copy()
    return cols


def _name(cols: dict[str, np.ndarray], target: str, t0: float, t1: float | None = None) -> None:
    """The ECU names ``target`` faulty on ticks [t0, t1) (to the end if t1 is None)."""
    sl = slice(round(t0 / TS), None if t1 is None else round(t1 / TS))
    if target == "actuator":
        cols["act_detected"][sl] = 1.0
    else:
        cols["sens_detected"][sl] = 1.0
        cols["isolated"][sl] = int(Isolated.of(target))


def _metrics(cols: dict[str, np.ndarray], faults: list[Fault]) -> dict:
    return compute_metrics(cols, scenario="synthetic", seed=1, faults=faults)


LOSS_CLEARS = [
    Fault(target="actuator", kind="loss", onset_s=2.0, magnitude=0.5),
    Fault(target="actuator", kind="loss", onset_s=5.0, magnitude=0.0),
]


def test_grace_is_one_second():
    assert GRACE_AFTER_CLEAR_S == 1.0


def test_actuator_alarm_that_never_clears_is_one_stuck_alarm():
    cols = _cols(LOSS_CLEARS)
    _name(cols, "actuator", 2.1)  # named from detection to the end: no rising edge after the clear
    m = _metrics(cols, LOSS_CLEARS)
    assert m["false_alarms"] == 0  # the rising-edge count cannot see it ...
    assert m["stuck_alarms"] == [{"target": "actuator", "cleared_at_s": 5.0, "named_for_s": 5.0}]
    assert m["alarms_total"] == 1  # ... the total does
    assert m["wrongly_named_s"]["actuator"] == 4.0  # 5 s healthy and named, minus 1 s of grace
    assert m["clears"] == [{"target": "actuator", "t_s": 5.0, "cleared_after_s": None}]
    assert m["faults"][1]["cleared_after_s"] is None


def test_actuator_alarm_that_clears_late_is_stuck_for_its_duration():
    cols = _cols(LOSS_CLEARS)
    _name(cols, "actuator", 2.1, 8.0)
    m = _metrics(cols, LOSS_CLEARS)
    assert m["stuck_alarms"] == [{"target": "actuator", "cleared_at_s": 5.0, "named_for_s": 3.0}]
    assert m["wrongly_named_s"]["actuator"] == 2.0
    assert m["clears"][0]["cleared_after_s"] == 3.0 == m["faults"][1]["cleared_after_s"]
    assert m["alarms_total"] == 1


def test_alarm_that_clears_inside_the_grace_is_no_alarm():
    cols = _cols(LOSS_CLEARS)
    _name(cols, "actuator", 2.1, 5.8)
    m = _metrics(cols, LOSS_CLEARS)
    assert m["stuck_alarms"] == []
    assert m["alarms_total"] == 0
    assert m["wrongly_named_s"] == dict.fromkeys(("actuator", *SENSORS), 0.0)
    assert m["clears"] == [{"target": "actuator", "t_s": 5.0, "cleared_after_s": 0.8}]


@pytest.mark.parametrize(("t_off", "stuck", "wrong"), [(6.0, False, 0.0), (6.01, True, 0.01)])
def test_grace_boundary_is_exact(t_off, stuck, wrong):
    # named through the last grace tick (5.99 s) is fine; still named at 6.00 s is stuck
    cols = _cols(LOSS_CLEARS)
    _name(cols, "actuator", 2.1, t_off)
    m = _metrics(cols, LOSS_CLEARS)
    assert len(m["stuck_alarms"]) == int(stuck)
    assert m["wrongly_named_s"]["actuator"] == wrong


def test_healthy_t4_named_during_an_rpm_bias_is_misisolation():
    faults = [Fault(target="RPM", kind="bias", onset_s=3.0, magnitude=0.05)]
    cols = _cols(faults)
    _name(cols, "RPM", 3.2, 6.0)
    _name(cols, "T4", 6.0, 8.0)  # the supervisor switches to the wrong sensor for 2 s
    m = _metrics(cols, faults)
    assert m["wrongly_named_s"]["T4"] == 2.0
    assert m["wrongly_named_s"]["RPM"] == 0.0
    assert m["clears"] == [] and m["stuck_alarms"] == []
    assert m["false_alarms"] == 1 and m["alarms_total"] == 1


def test_gain_and_stuck_faults_are_truly_faulty():
    faults = [
        Fault(target="P2", kind="gain", onset_s=2.0, magnitude=0.1),
        Fault(target="T2", kind="stuck", onset_s=4.0, magnitude=1.0),
        Fault(target="T2", kind="stuck", onset_s=7.0, magnitude=0.0),
    ]
    cols = _cols(faults)
    _name(cols, "P2", 2.5, 4.0)
    _name(cols, "T2", 4.5, 7.5)  # clears 0.5 s after the release: inside the grace
    m = _metrics(cols, faults)
    # the level columns stay zero, but the rising edges are on faulty targets: no false alarm
    assert m["false_alarms"] == 0
    # ... and neither target was named while healthy
    assert m["wrongly_named_s"]["P2"] == 0.0
    assert m["wrongly_named_s"]["T2"] == 0.0
    assert m["clears"] == [{"target": "T2", "t_s": 7.0, "cleared_after_s": 0.5}]
    assert m["stuck_alarms"] == []
    assert m["alarms_total"] == 0


def test_cleared_after_s_for_every_kind_of_clear():
    faults = [
        Fault(target="actuator", kind="loss", onset_s=1.0, magnitude=0.3),
        Fault(target="actuator", kind="loss", onset_s=3.0, magnitude=0.0),
        Fault(target="actuator", kind="rate_limit", onset_s=3.5, magnitude=50.0),
        Fault(target="RPM", kind="bias", onset_s=2.0, magnitude=0.05),
        Fault(target="RPM", kind="bias", onset_s=4.0, magnitude=0.0),
        Fault(target="P4", kind="noise", onset_s=5.0, magnitude=0.02),
        Fault(target="P4", kind="noise", onset_s=6.0, magnitude=0.0),
        Fault(target="T4", kind="gain", onset_s=6.5, magnitude=0.1),
        Fault(target="T4", kind="gain", onset_s=7.0, magnitude=0.0),
    ]
    cols = _cols(faults)
    _name(cols, "actuator", 1.1)  # named across the clear up to the rate-limit onset and on
    _name(cols, "RPM", 2.2, 4.3)
    _name(cols, "T4", 6.8)  # P4 never named; T4 named to the end of the run
    m = _metrics(cols, faults)
    assert m["clears"] == [
        {"target": "actuator", "t_s": 3.0, "cleared_after_s": None},  # next onset first
        {"target": "RPM", "t_s": 4.0, "cleared_after_s": 0.3},
        {"target": "P4", "t_s": 6.0, "cleared_after_s": 0.0},
        {"target": "T4", "t_s": 7.0, "cleared_after_s": None},
    ]
    # the actuator's next onset comes inside the grace: not stuck; T4 is named 3 s after
    assert m["stuck_alarms"] == [{"target": "T4", "cleared_at_s": 7.0, "named_for_s": 3.0}]
    assert m["wrongly_named_s"] == {"actuator": 0.0, "RPM": 0.0, "P2": 0.0, "T2": 0.0,
                                    "P4": 0.0, "T4": 2.0}


def test_truly_faulty_mask_per_kind():
    faults = [
        Fault(target="actuator", kind="stuck", onset_s=1.0, magnitude=1.0),
        Fault(target="actuator", kind="stuck", onset_s=2.0, magnitude=0.0),
        Fault(target="actuator", kind="rate_limit", onset_s=3.0, magnitude=20.0),
        Fault(target="actuator", kind="rate_limit", onset_s=3.5, magnitude=0.0),
        # a drift that returns: 0.4 at 5 s, ramps back to 0 over 2 s (healthy again at 8 s)
        Fault(target="actuator", kind="loss", onset_s=5.0, magnitude=0.4),
        Fault(target="actuator", kind="loss", onset_s=6.0, magnitude=0.0, ramp_s=2.0),
        Fault(target="P2", kind="bias", onset_s=4.0, magnitude=0.02, ramp_s=1.0),
        Fault(target="T2", kind="noise", onset_s=9.0, magnitude=0.01),
    ]
    mask = truly_faulty(faults, N)
    act = mask["actuator"]
    assert int(act.sum()) == 100 + 50 + 300
    assert act[100] and not act[200] and act[300] and not act[350] and act[799] and not act[800]
    assert int(mask["P2"].sum()) == 599  # the drift starts at 0 on its onset tick
    assert int(mask["T2"].sum()) == 100
    assert not mask["RPM"].any() and not mask["P4"].any() and not mask["T4"].any()


def test_nominal_run_has_no_clears_and_an_alarm_from_tick_zero_counts():
    cols = _cols([])
    _name(cols, "P4", 0.0)  # named all run long
    m = _metrics(cols, [])
    assert m["clears"] == [] and m["stuck_alarms"] == []
    assert m["wrongly_named_s"]["P4"] == 10.0
    assert m["false_alarms"] == 1 and m["alarms_total"] == 1


def test_drift_and_other_kinds_are_scored_as_faults():
    """A ramped bias is detected when the estimate is half-way to where the level is at that
    tick (at the onset tick a ramp has not moved yet: it is no clear); a gain fault is
    detected when its target is named (no level column carries it)."""
    faults = [Fault(target="T4", kind="bias", onset_s=2.0, magnitude=0.02, ramp_s=2.0),
              Fault(target="P2", kind="gain", onset_s=6.0, magnitude=0.03)]
    cols = _cols(faults)
    k = np.arange(len(cols["t"]))
    ramp = np.clip((k - 200) / 200.0, 0.0, 1.0) * 0.02
    cols["bias_true_T4"] = ramp
    cols["bias_hat_glr_T4"] = np.where(k >= 250, ramp, 0.0)  # follows from 2.5 s
    _name(cols, "T4", 2.4, 5.0)
    _name(cols, "P2", 6.3, 8.0)
    m = _metrics(cols, faults)
    t4, p2 = m["faults"]
    assert t4["detected"] is True and t4["detection_delay_s"] == pytest.approx(0.5)
    assert p2["detected"] is True and p2["detection_delay_s"] == pytest.approx(0.3)
    assert p2["isolated_as"] == "P2"


def test_health_metrics_only_where_the_columns_are():
    cols = _cols([])
    assert "health" not in _metrics(cols, [])
    n = len(cols["t"])
    for p in ("etac", "flowc", "etat", "flowt"):
        cols[f"health_{p}"] = np.linspace(0.0, -0.02, n) if p == "etac" else np.zeros(n)
    cols["degraded"] = (np.arange(n) >= n - 150).astype(float)
    h = _metrics(cols, [])["health"]
    assert h["final"]["etac"] == pytest.approx(-0.02) and h["max_abs"]["etac"] == 0.02
    assert h["degraded_s"] == pytest.approx(1.5)
