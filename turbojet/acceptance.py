"""Acceptance of the fault diagnosis over the envelope (issue 9): generated cases, one verdict each.

Cases, all on the component-level plant (``--plant-model clm``) with the envelope ECU:

* **fault** cases: the engine starts trimmed at an operating point, learns its health baseline,
  and at ``onset`` one fault appears -- an actuator loss or a sensor bias -- either at a steady
  reference or 0.05 s after a reference step of +-1 500 rpm (``during_step``). Verdict: the
  target is detected and isolated within the delay allowed (0.10 s actuator, 0.20 s sensors),
  the estimate 1 s after detection is within 10 % of the true level (mean over 0.2 s), and no
  false alarm.
* **nominal** cases: 60 s of busy references, a new step every 2-5 s anywhere in
  19 000 ... 29 000 rpm (seeded): verdict no false alarm.

``benchmarks/envelope_acceptance.py`` runs the whole sweep and prints the table; the test suite
runs a representative subset (tests/test_envelope_fd.py).
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from ecu.config import EcuConfig
from plant_sim.build import PlantOptions
from turbojet.metrics import compute_metrics
from turbojet.runs import offline_run
from turbojet_shared.model import TS
from turbojet_shared.scenario import Fault, Reference, Scenario

__all__ = ["Case", "busy_reference", "evaluate", "fault_case", "nominal_case", "run_cases"]

ENVELOPE = (19000.0, 29000.0)
ONSET_S = 6.0  # after the 3 s learning of the health baseline
DELAY_MAX_S = {"actuator": 0.10, "sensor": 0.20}
EST_TOL = 0.10  # relative error of the estimate 1 s after detection


@dataclass(frozen=True)
class Case:
    """One acceptance run."""

    scenario: Scenario
    sensor_fd: str = "glr"
    b_scale: float = 1.0
    seed: int = 1
    label: str = ""
    extra: dict = field(default_factory=dict)


def busy_reference(seed: int, duration_s: float, lo: float = ENVELOPE[0],
                   hi: float = ENVELOPE[1]) -> Reference:
    """A new step every 2-5 s to a speed drawn uniformly in [lo, hi] (seeded)."""
    rng = np.random.default_rng(10_000 + seed)
    steps = [(0.0, float(rng.uniform(lo, hi)))]
    t = float(rng.uniform(2.0, 5.0))
    while t < duration_s - 1.0:
        steps.append((round(t, 2), round(float(rng.uniform(lo, hi)), 1)))
        t += float(rng.uniform(2.0, 5.0))
    return Reference(rpm=steps)


def nominal_case(seed: int, b_scale: float, sensor_fd: str = "glr",
                 duration_s: float = 60.0) -> Case:
    sc = Scenario(name=f"busy-{seed}", description="busy references over the envelope",
                  duration_s=duration_s, seed=seed, reference=busy_reference(seed, duration_s))
    return Case(sc, sensor_fd, b_scale, seed, f"nominal seed {seed} b {b_scale:g} {sensor_fd}")


def fault_case(target: str, magnitude: float, rpm: float, *, during_step: bool = False,
               b_scale: float = 1.0, sensor_fd: str = "glr", seed: int = 1,
               duration_s: float = 9.0) -> Case:
    steps = [(0.0, rpm)]
    onset = ONSET_S
    if during_step:
        up = rpm + 1500.0 <= ENVELOPE[1]
        steps.append((ONSET_S, rpm + (1500.0 if up else -1500.0)))
        onset = ONSET_S + 0.05
    kind = "loss" if target == "actuator" else "bias"
    sc = Scenario(name=f"{target}-{magnitude:g}-{rpm:.0f}", duration_s=duration_s, seed=seed,
                  reference=Reference(rpm=steps),
                  faults=[Fault(target=target, kind=kind, onset_s=onset, magnitude=magnitude)])
    what = f"{target} {magnitude:+g} at {rpm:.0f}{' in a step' if during_step else ''}"
    return Case(sc, sensor_fd, b_scale, seed, f"{what} b {b_scale:g} {sensor_fd}")


def evaluate(case: Case, config: EcuConfig | None = None) -> dict:
    """Run one case and judge it (see the module docstring)."""
    cfg = (config or EcuConfig()).model_copy(
        update={"sensor_fd": case.sensor_fd, "ecu_model": "envelope"})
    plant = PlantOptions(model="clm", b_scale=case.b_scale)
    cols = offline_run(case.scenario, cfg, seed=case.seed, plant=plant)
    m = compute_metrics(cols, scenario=case.scenario.name, seed=case.seed,
                        faults=list(case.scenario.faults), method=case.sensor_fd,
                        controller=cfg.controller, ftc=cfg.ftc)
    out = {"label": case.label, "false_alarms": m["false_alarms"], "ok": m["false_alarms"] == 0,
           "false_alarm_events": m.get("false_alarm_events", [])}
    if case.scenario.faults:
        f = case.scenario.faults[0]
        entry = m["faults"][0]
        kind = "actuator" if f.target == "actuator" else "sensor"
        delay = entry.get("detection_delay_s")
        est_col = ("beta_hat" if f.target == "actuator"
                   else f"bias_hat_{case.sensor_fd}_{f.target}")
        est = None
        if delay is not None:
            k0 = round((f.onset_s + delay + 1.0) / TS)
            w = cols[est_col][k0:k0 + 20]
            est = float(np.nanmean(w)) if w.size else None
        est_ok = est is not None and abs(est - f.magnitude) <= EST_TOL * abs(f.magnitude)
        ok_detect = bool(entry["detected"]) and entry.get("isolated_as") == f.target
        ok_delay = delay is not None and delay <= DELAY_MAX_S[kind] + 1e-9
        out.update(detected=ok_detect, delay_s=delay, estimate_1s=est, estimate_ok=est_ok,
                   ok=out["ok"] and ok_detect and ok_delay and est_ok)
    out["rpm_max_abs_error"] = m["tracking"]["rpm_max_abs_error"]
    return out


def run_cases(cases: list[Case], workers: int = 2, config: EcuConfig | None = None) -> list[dict]:
    """Evaluate cases in parallel (results in the order of ``cases``)."""
    if workers <= 1:
        return [evaluate(c, config) for c in cases]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(evaluate, cases, [config] * len(cases), chunksize=1))
