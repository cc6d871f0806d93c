"""Helpers for the FD/FTC acceptance tests: scenarios made on the fly, runs, metrics."""

from __future__ import annotations

from ecu.config import EcuConfig
from turbojet.metrics import compute_metrics
from turbojet.runs import offline_run
from turbojet_shared.scenario import Scenario, load_scenario

PAPER_REF = [[0.0, 27000.0], [2.0, 28000.0], [15.0, 27500.0]]


def make_scenario(faults, *, ref=PAPER_REF, duration=30.0, seed=1, name="custom") -> Scenario:
    return Scenario.model_validate(
        {
            "name": name,
            "duration_s": duration,
            "seed": seed,
            "reference": {"rpm": ref},
            "faults": [
                {"target": t, "kind": "loss" if t == "actuator" else "bias", "onset_s": o,
                 "magnitude": m}
                for t, o, m in faults
            ],
        }
    )


def run(scenario: Scenario | str, *, seed=None, **cfg):
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    config = EcuConfig(**cfg)
    s = sc.seed if seed is None else seed
    cols = offline_run(sc, config, seed=s)
    m = compute_metrics(cols, scenario=sc.name, seed=s, faults=list(sc.faults),
                        method=config.sensor_fd, controller=config.controller, ftc=config.ftc)
    return cols, m
