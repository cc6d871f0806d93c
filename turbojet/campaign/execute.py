"""One batch of a campaign's runs, executed where it lands: runs in, rows out (no I/O).

A row is one run: its grid point, scenario and seed, every field of the run's metrics.json
flattened (``tracking.rpm_rmse``, ``faults.0.detected``, ``protection.observed.t4_max_degC``
...; lists of events as JSON text), and what the campaign adds:

- ``engine_time_s``: the run's duration;
- ``faults.<j>.from_level``: the target's level before fault entry j (0: a fresh onset);
- ``j_est.<S>``: Table 1's J_est of each sensor the scenario biases, for the run's method
  (:func:`turbojet.montecarlo.j_est`, in the sensor's unit);
- ``cfi_kg_s``: with the scenario in ``paired_clean``, the RMS difference of the fuel command
  from that of the same run without its faults (:func:`turbojet.montecarlo.cfi`);
- ``code_version``: :func:`code_version` of the code that computed the row (where it ran).

The runs of a batch go through the same offline closed loop as ``turbojet simulate``
(:func:`turbojet.runs.offline_run`), so a row's metrics equal that command's metrics.json for
the same scenario, grid point and seed; on the paper's design model they step together through
the batched ECU core (:func:`turbojet.runs.offline_runs`), with the same rows (to 1e-12).
"""

from __future__ import annotations

import hashlib
import json
import time
from functools import cache
from pathlib import Path
from typing import Any

from ecu.config import EcuConfig
from plant_sim.build import PlantOptions
from turbojet.campaign.spec import RunSpec
from turbojet.metrics import compute_metrics
from turbojet.montecarlo import cfi, j_est
from turbojet.report import protection_limits
from turbojet.runs import offline_run, offline_runs
from turbojet_shared.model import load_model

__all__ = ["code_version", "flatten", "run_batch", "run_one"]

Row = dict[str, Any]


#: the packages whose files can move a run's result (their code and model data)
_RESULT_PACKAGES = ("ecu", "plant_sim", "turbojet_shared", "turbojet")
#: ... except what only parses arguments or prints, and the files a wheel copies in from the
#: repository's top level (hashed where they are found instead: an editable install and a
#: wheel of the same commit have the same version; a run's scenario is in its key already)
_NOT_RESULTS = ("turbojet/commands/", "turbojet/cli.py", "turbojet/__main__.py",
                "turbojet_shared/data/scenarios/", "turbojet_shared/data/campaigns/",
                "turbojet_shared/data/turbojet.dbc")


@cache
def code_version() -> str:
    """A short hash of every file of the packages that compute a run (``.py`` and model data;
    the command-line layer excepted) and of the DBC (the wire's quantisation), as installed
    where this runs. Two processes with the same value compute the same rows; a campaign keeps
    rows of one code version (:mod:`turbojet.campaign.runner`)."""
    import importlib

    from turbojet_shared.wire.codec import dbc_path

    h = hashlib.sha256()
    for pkg in _RESULT_PACKAGES:
        root = Path(importlib.import_module(pkg).__file__).parent
        for f in sorted(root.rglob("*")):
            rel = f"{pkg}/{f.relative_to(root).as_posix()}"
            if (not f.is_file() or "__pycache__" in f.parts or f.suffix == ".pyc"
                    or rel.startswith(_NOT_RESULTS)):
                continue
            h.update(rel.encode() + b"\0" + f.read_bytes() + b"\0")
    h.update(b"turbojet.dbc\0" + dbc_path().read_bytes())
    return h.hexdigest()[:12]


def config_of(run: RunSpec) -> EcuConfig:
    p = run.point
    return run.config.model_copy(update={"controller": p.controller, "ftc": p.ftc,
                                         "sensor_fd": p.sensor_fd, "ecu_model": p.ecu_model})


def plant_of(run: RunSpec) -> PlantOptions:
    p = run.point
    return PlantOptions(model=p.plant_model, b_scale=p.plant_b_scale,
                        b_drift_per_min=p.plant_b_drift)


def run_one(run: RunSpec) -> Row:
    """The row of one run (see the module docstring)."""
    t_start = time.perf_counter()
    cfg, plant = config_of(run), plant_of(run)
    cols = offline_run(run.scenario, cfg, seed=run.seed, plant=plant)
    clean = None
    if run.paired_clean and run.scenario.faults:
        clean = offline_run(_clean(run), cfg, seed=run.seed, plant=plant)
    return _row(run, cols, clean, time.perf_counter() - t_start)


def run_batch(runs: list[RunSpec]) -> list[Row]:
    """The rows of a batch, in its order (what a Dask worker executes). A batch on the paper's
    design model steps its runs together through the batched ECU core
    (:func:`turbojet.runs.offline_runs`); its rows equal those of :func:`run_one`."""
    cfg = config_of(runs[0])
    batchable = (len(runs) > 1 and cfg.resolved().ecu_model == "paper"
                 and all(r.point == runs[0].point and r.config == runs[0].config
                         and r.scenario.ticks == runs[0].scenario.ticks for r in runs))
    if not batchable:
        return [run_one(r) for r in runs]
    t_start = time.perf_counter()
    plant = plant_of(runs[0])
    seeds = [r.seed for r in runs]
    all_cols = offline_runs([r.scenario for r in runs], cfg, seeds=seeds, plant=plant)
    paired = [i for i, r in enumerate(runs) if r.paired_clean and r.scenario.faults]
    clean: dict[int, dict] = {}
    if paired:
        twins = offline_runs([_clean(runs[i]) for i in paired], cfg,
                             seeds=[seeds[i] for i in paired], plant=plant)
        clean = dict(zip(paired, twins))
    each = (time.perf_counter() - t_start) / len(runs)  # the batch's compute, shared out
    return [_row(r, c, clean.get(i), each) for i, (r, c) in enumerate(zip(runs, all_cols))]


def _clean(run: RunSpec):
    return run.scenario.model_copy(update={"faults": []})


def _row(run: RunSpec, cols: dict, clean: dict | None, compute_s: float) -> Row:
    sc, cfg = run.scenario, config_of(run)
    metrics = compute_metrics(cols, scenario=sc.name, seed=run.seed, faults=list(sc.faults),
                              method=cfg.sensor_fd, controller=cfg.controller, ftc=cfg.ftc,
                              limits=protection_limits(cfg))
    level: dict[str, float] = {}  # entries are in the scenario's order, levels in time order
    for j in sorted(range(len(sc.faults)), key=lambda j: sc.faults[j].onset_s):
        f = sc.faults[j]
        metrics["faults"][j]["from_level"] = level.get(f.target, 0.0)
        level[f.target] = f.magnitude
    row: Row = {"run_key": run.key, "scenario": sc.name, "seed": run.seed,
                **{f"grid.{k}": v for k, v in run.point.model_dump().items()},
                "engine_time_s": sc.duration_s}
    row.update(flatten(metrics))
    biased = [f for f in sc.faults if f.target != "actuator"]
    if biased:
        t0 = min(f.onset_s for f in biased)
        y0 = load_model(cfg.model_path).y0
        for s in dict.fromkeys(f.target for f in biased):
            row[f"j_est.{s}"] = j_est(cols, s, cfg.sensor_fd, t0, y0)
    if clean is not None:
        row["cfi_kg_s"] = cfi(cols, clean, min(f.onset_s for f in sc.faults))
    row["compute_s"] = compute_s
    row["code_version"] = code_version()
    return row


def flatten(d: dict[str, Any], prefix: str = "") -> Row:
    """Nested dicts to dotted keys; lists of dicts indexed (``faults.0.detected``, their
    length as ``faults.n``) except event lists (keys ending in ``_events``) and lists of
    scalars, which become JSON text."""
    out: Row = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, f"{key}."))
        elif isinstance(v, list):
            if k.endswith("_events") or not all(isinstance(x, dict) for x in v):
                out[key] = json.dumps(v)
            else:
                out[f"{key}.n"] = len(v)
                for i, x in enumerate(v):
                    out.update(flatten(x, f"{key}.{i}."))
        else:
            out[key] = v
    return out
