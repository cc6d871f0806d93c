"""A campaign's spec (TOML): which scenarios, which seeds, which grid -- and its expansion.

A spec names the scenarios (built-in names or paths, relative to the spec file), the seeds
``[first, last]`` (both included) and a ``[grid]`` of lists; every combination of the grid's
values is run on every scenario with every seed (docs/campaigns.md)::

    name = "nominal-envelope"
    scenarios = ["nominal"]
    seeds = [1, 100]
    reference = "busy"          # each run's reference: a seeded busy schedule over the envelope
    duration_s = 60.0           # every scenario is run this long (default: its own duration)
    batch_size = 16             # runs per batch (the unit of distribution and of restart)

    [grid]
    plant_model = ["clm"]
    plant_b_scale = [0.9, 1.0, 1.1]
    ecu_model = ["envelope"]
    sensor_fd = ["glr", "pam"]
    controller = ["smc"]
    fault_scale = [1.0]         # every fault magnitude of the scenario times this
    noise_scale = [1.0]         # the plant's process and measurement noise times this

A run is a :class:`RunSpec`: grid point, scenario and seed, everything it needs to be run
anywhere (a worker of a remote cluster included) and nothing else. Its ``key`` is a hash of
that content, so a batch's file names exactly the runs in it and a restarted campaign finds
the batches it has already done.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ecu.config import EcuConfig
from plant_sim.build import CLM_ROTORS, PLANT_MODELS  # the plant's own model names
from turbojet_shared.cliargs import format_validation_error
from turbojet_shared.scenario import (
    MAX_BIAS,
    Scenario,
    ScenarioError,
    load_scenario,
    load_toml_model,
)

__all__ = ["CampaignSpec", "Grid", "GridPoint", "RunSpec", "batches", "expand", "load_spec"]

ECU_MODELS = ("paper", "envelope")
SENSOR_FD = ("glr", "pam")
CONTROLLERS = ("smc", "pi", "pi-rec")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Grid(_Strict):
    """Every key a list of the values to combine (one value: a fixed setting)."""

    plant_model: list[str] = Field(default=["linear"], min_length=1,
                                   description="'linear', 'clm' or a path to an engine TOML")
    plant_b_scale: list[float] = Field(default=[1.0], min_length=1)
    plant_b_drift: list[float] = Field(default=[0.0], min_length=1,
                                       description="clm only: fuel-path gain drift per minute")
    ecu_model: list[Literal["paper", "envelope"]] = Field(default=["paper"], min_length=1)
    sensor_fd: list[Literal["glr", "pam"]] = Field(default=["glr"], min_length=1)
    controller: list[Literal["smc", "pi", "pi-rec"]] = Field(default=["smc"], min_length=1)
    ftc: list[bool] = Field(default=[True], min_length=1)
    fault_scale: list[float] = Field(default=[1.0], min_length=1)
    noise_scale: list[float] = Field(default=[1.0], min_length=1)

    @field_validator("plant_b_scale", "fault_scale", "noise_scale")
    @classmethod
    def _nonnegative(cls, v: list[float]) -> list[float]:
        for x in v:
            if not (math.isfinite(x) and x >= 0.0):
                raise ValueError(f"every value must be a finite number >= 0, got {x}")
        return v

    @field_validator("plant_b_scale")
    @classmethod
    def _positive(cls, v: list[float]) -> list[float]:
        if any(x <= 0.0 for x in v):
            raise ValueError("every plant_b_scale must be > 0")
        return v

    @field_validator("plant_model", "plant_b_scale", "plant_b_drift", "ecu_model", "sensor_fd",
                     "controller", "ftc", "fault_scale", "noise_scale")
    @classmethod
    def _distinct(cls, v: list) -> list:
        if len(set(v)) != len(v):
            raise ValueError(f"values repeat: {v}")
        return v

    def points(self) -> list[GridPoint]:
        """Every combination, in the order of the keys and their values."""
        keys = list(type(self).model_fields)
        return [GridPoint(**dict(zip(keys, combo)))
                for combo in itertools.product(*(getattr(self, k) for k in keys))]


class GridPoint(_Strict):
    """One combination of the grid."""

    plant_model: str = "linear"
    plant_b_scale: float = 1.0
    plant_b_drift: float = 0.0
    ecu_model: Literal["paper", "envelope"] = "paper"
    sensor_fd: Literal["glr", "pam"] = "glr"
    controller: Literal["smc", "pi", "pi-rec"] = "smc"
    ftc: bool = True
    fault_scale: float = 1.0
    noise_scale: float = 1.0

    @property
    def label(self) -> str:
        return ",".join(f"{k}={v}" for k, v in self.model_dump().items())


class CampaignSpec(_Strict):
    """The whole spec file (see the module docstring)."""

    name: str = Field(min_length=1)
    description: str = ""
    scenarios: list[str] = Field(min_length=1)
    seeds: tuple[int, int]
    grid: Grid = Grid()
    reference: Literal["scenario", "busy"] = Field(
        "scenario", description="'busy': each run's reference is a seeded busy schedule over "
        "the envelope (a new step every 2-5 s in 19 000 ... 29 000 rpm)")
    duration_s: float | None = Field(None, gt=0.0, le=3600.0)
    batch_size: int = Field(16, ge=1, le=10_000)
    paired_clean: bool | list[str] = Field(
        False, description="also run each faulty run (true: of every scenario; a list: of these "
        "scenarios) without its faults on the same seed: CFI, the RMS difference of the fuel "
        "command (Table 1)")
    ecu_config: str | None = Field(None, description="ECU core config TOML (relative to the "
                                   "spec file); the grid's keys override its values")

    @field_validator("seeds")
    @classmethod
    def _seed_range(cls, v: tuple[int, int]) -> tuple[int, int]:
        if v[0] < 0 or v[1] < v[0]:
            raise ValueError(f"seeds must be [first, last] with 0 <= first <= last, got {list(v)}")
        return v

    @model_validator(mode="after")
    def _unique_scenarios(self) -> CampaignSpec:
        if len(set(self.scenarios)) != len(self.scenarios):
            raise ValueError(f"scenarios repeat: {self.scenarios}")
        if isinstance(self.paired_clean, list):
            unknown = [s for s in self.paired_clean if s not in self.scenarios]
            if unknown:
                raise ValueError(f"paired_clean names {unknown}, which are not in scenarios")
        return self

    def pairs(self, entry: str) -> bool:
        """Whether the runs of scenario entry ``entry`` get a fault-free twin."""
        return entry in self.paired_clean if isinstance(self.paired_clean, list) \
            else self.paired_clean

    @property
    def n_seeds(self) -> int:
        return self.seeds[1] - self.seeds[0] + 1


class RunSpec(_Strict):
    """Everything one run needs, and nothing else (it travels to a worker as it is)."""

    point: GridPoint
    scenario: Scenario
    seed: int
    config: EcuConfig = EcuConfig()
    paired_clean: bool = False

    @property
    def key(self) -> str:
        return hashlib.sha256(self.model_dump_json().encode()).hexdigest()[:16]


def load_spec(path: str | Path) -> tuple[CampaignSpec, list[Scenario], EcuConfig]:
    """The spec, its scenarios and the ECU config, every problem named (file, field, value)
    before any run."""
    path = Path(path)
    spec = load_toml_model(CampaignSpec, path, "campaign spec", "campaign spec")
    scenarios = []
    for s in spec.scenarios:
        rel = path.parent / s
        try:
            scenarios.append(load_scenario(rel if rel.is_file() else s))
        except ScenarioError as exc:
            raise ScenarioError(f"campaign spec {path}: scenarios: {exc}") from None
    for p in spec.grid.points():  # a grid point the plant cannot be built for fails here
        _check_point(p, path)
    config = EcuConfig()
    if spec.ecu_config is not None:
        from turbojet.runs import load_ecu_config

        rel = path.parent / spec.ecu_config
        config = load_ecu_config(rel if rel.is_file() else Path(spec.ecu_config))
    return spec, scenarios, config


def _check_point(p: GridPoint, path: Path) -> None:
    if p.plant_model not in PLANT_MODELS and not Path(p.plant_model).is_file():
        raise ScenarioError(f"campaign spec {path}: grid.plant_model: {p.plant_model!r} is "
                            f"neither one of {', '.join(PLANT_MODELS)} nor an engine TOML file")
    if p.plant_b_drift != 0.0 and p.plant_model not in CLM_ROTORS:
        raise ScenarioError(f"campaign spec {path}: grid.plant_b_drift needs plant_model 'clm' "
                            f"(got drift {p.plant_b_drift} with {p.plant_model!r})")


def scaled(scenario: Scenario, point: GridPoint, spec: CampaignSpec, seed: int) -> Scenario:
    """The scenario a run of ``point`` plays: faults and noise scaled, reference and duration as
    the spec says. A scaled fault beyond its range (loss > 1, |bias| > MAX_BIAS) is an error
    that names it, not a silent clip."""
    from turbojet.acceptance import busy_reference

    duration = spec.duration_s or scenario.duration_s
    faults = []
    for i, f in enumerate(scenario.faults):
        if f.onset_s >= duration:
            continue  # the run ends before it
        m = f.magnitude * point.fault_scale
        if f.target == "actuator" and m > 1.0 or f.target != "actuator" and abs(m) > MAX_BIAS:
            raise ScenarioError(
                f"scenario {scenario.name!r} faults[{i}]: magnitude {f.magnitude} x fault_scale "
                f"{point.fault_scale} = {m:g} is beyond the range of a {f.kind}")
        faults.append(f.model_copy(update={"magnitude": m}))
    noise = scenario.noise.model_copy(update={
        "process_std": scenario.noise.process_std * point.noise_scale,
        "measurement_std": scenario.noise.measurement_std * point.noise_scale})
    reference = (busy_reference(seed, duration) if spec.reference == "busy"
                 else scenario.reference)
    try:
        return Scenario.model_validate({**scenario.model_dump(), "duration_s": duration,
                                        "faults": [f.model_dump() for f in faults],
                                        "noise": noise.model_dump(),
                                        "reference": reference.model_dump(), "seed": seed})
    except ValidationError as exc:
        raise ScenarioError(format_validation_error(
            f"scenario {scenario.name!r} scaled for {point.label}:", exc)) from None


def expand(spec: CampaignSpec, scenarios: list[Scenario],
           config: EcuConfig | None = None) -> list[RunSpec]:
    """Every run of the campaign: grid point x scenario x seed (in that nesting)."""
    runs = []
    config = config or EcuConfig()
    for point in spec.grid.points():
        for entry, sc in zip(spec.scenarios, scenarios):
            pair = spec.pairs(entry)
            for seed in range(spec.seeds[0], spec.seeds[1] + 1):
                runs.append(RunSpec(point=point, scenario=scaled(sc, point, spec, seed),
                                    seed=seed, config=config, paired_clean=pair))
    return runs


def batches(runs: list[RunSpec], size: int) -> list[tuple[str, list[RunSpec]]]:
    """Consecutive runs in batches of ``size`` (one grid point and scenario per batch, so a
    batch is homogeneous), each with a key naming exactly its runs."""
    out = []
    for _, group in itertools.groupby(runs, key=lambda r: (r.point, r.scenario.name)):
        group = list(group)
        for i in range(0, len(group), size):
            chunk = group[i:i + size]
            h = hashlib.sha256(json.dumps([r.key for r in chunk]).encode()).hexdigest()[:16]
            out.append((h, chunk))
    return out
