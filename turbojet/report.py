"""Writing a run's outputs: metrics.json, trace.csv and the figures."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ecu.config import EcuConfig
from turbojet.metrics import compute_metrics
from turbojet.plots import plot_fd, plot_response
from turbojet.trace import CSV_COLUMNS, Trace
from turbojet_shared.scenario import Scenario

__all__ = ["thresholds_of", "write_outputs"]


def thresholds_of(config: EcuConfig) -> dict[str, float]:
    """Decision thresholds of the configured FD (for the figures)."""
    from ecu.fd.thresholds import resolved_thresholds

    return resolved_thresholds(config)


def write_trace(cols: dict[str, np.ndarray], path: Path) -> None:
    """trace.csv with the same columns whatever made ``cols`` (:data:`CSV_COLUMNS`, empty
    where the source has no value), then any others ``cols`` has."""
    n = len(cols["t"])
    names = CSV_COLUMNS + tuple(c for c in cols if c not in CSV_COLUMNS)
    tr = Trace(n, names)
    for c in names:
        if c in cols:
            tr[c][:] = cols[c]
    tr.write_csv(path)


def protection_limits(config: EcuConfig) -> dict[str, float] | None:
    """The limits the run is judged against when the ECU protects the engine (else None):
    in every design unless ``protection.enabled`` is false (as :class:`ecu.core.EcuCore`)."""
    c = config.resolved() if hasattr(config, "resolved") else config
    on = c.protection.enabled is not False
    if not on:
        return None
    from ecu.protection import load_limits

    return load_limits(c.protection.limits_path).summary()


def write_outputs(
    cols: dict[str, np.ndarray],
    scenario: Scenario,
    config: EcuConfig,
    seed: int,
    out: Path,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """metrics.json, trace.csv, response.png and fd_<target>.png into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    metrics = compute_metrics(
        cols,
        scenario=scenario.name,
        seed=seed,
        faults=list(scenario.faults),
        method=config.sensor_fd,
        controller=config.controller,
        ftc=config.ftc,
        limits=protection_limits(config),
    )
    if extra:
        metrics.update(extra)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    write_trace(cols, out / "trace.csv")
    title = f"{scenario.name} (seed {seed}, {config.controller.upper()}"
    title += ", FTC)" if config.ftc else ", no FTC)"
    plot_response(cols, list(scenario.faults), out / "response.png", title, metrics)
    if scenario.faults and "beta_hat" in cols and np.isfinite(cols["beta_hat"]).any():
        plot_fd(cols, list(scenario.faults), out, title, thresholds_of(config), metrics)
    return metrics
