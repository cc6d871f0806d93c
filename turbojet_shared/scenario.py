"""Scenario files: reference schedule, fault schedule and noise, validated by pydantic.

A scenario is a TOML file (see ``scenarios/*.toml``)::

    name = "paper-actuator"
    duration_s = 30.0
    seed = 1
    [reference]
    rpm = [[0.0, 27000.0], [2.0, 28000.0], [15.0, 27500.0]]
    [[faults]]
    target = "actuator"   # "actuator" | "RPM" | "P2" | "T2" | "P4" | "T4"
    kind = "loss"         # actuator: "loss" (beta in [0, 1]); sensors: "bias" (fraction of nominal)
    onset_s = 7.0
    magnitude = 0.5       # 0 clears the fault
    [noise]
    process_std = 0.0004      # fraction of each state's nominal value, per sample
    measurement_std = 0.0004  # fraction of each sensor's nominal value

Each fault entry sets its target's level from ``onset_s`` on (until a later entry of the same
target changes it). Loading errors are raised as :class:`ScenarioError` whose message names the
file, the field and what is allowed.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Literal, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from turbojet_shared.cliargs import format_validation_error
from turbojet_shared.model import SENSORS, TS

__all__ = [
    "Fault",
    "FaultSchedule",
    "Noise",
    "Reference",
    "Scenario",
    "ScenarioError",
    "builtin_scenarios",
    "load_scenario",
    "onset_tick",
]

Target = Literal["actuator", "RPM", "P2", "T2", "P4", "T4"]
#: Largest |bias| a scenario may ask for (the wire carries biases as int16 * 1e-5).
MAX_BIAS = 0.3
#: The paper's RPM schedule, and the range the wire's RpmRef signal carries.
RPM_RANGE = (0.0, 60000.0)


_M = TypeVar("_M", bound=BaseModel)


class ScenarioError(ValueError):
    """A scenario file is missing or invalid; the message says where and what is allowed."""


class Fault(BaseModel):
    """One fault entry: from ``onset_s`` on, ``target``'s fault level is ``magnitude``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    target: Target
    kind: Literal["loss", "bias"]
    onset_s: float = Field(ge=0.0)
    magnitude: float

    @model_validator(mode="after")
    def _kind_fits_target(self) -> Fault:
        if self.target == "actuator":
            if self.kind != "loss":
                raise ValueError("target 'actuator' takes kind 'loss' (sensors take 'bias')")
            if not 0.0 <= self.magnitude <= 1.0:
                raise ValueError(f"actuator loss magnitude must be in [0, 1], got {self.magnitude}")
        else:
            if self.kind != "bias":
                raise ValueError(f"sensor target '{self.target}' takes kind 'bias', not 'loss'")
            if not abs(self.magnitude) <= MAX_BIAS:
                raise ValueError(
                    f"sensor bias magnitude must be in [-{MAX_BIAS}, {MAX_BIAS}] "
                    f"(fraction of nominal), got {self.magnitude}"
                )
        return self


class Reference(BaseModel):
    """RPM reference as steps: ``[[t0, rpm0], [t1, rpm1], ...]`` with t0 = 0, times increasing."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rpm: list[tuple[float, float]] = Field(min_length=1)

    @field_validator("rpm")
    @classmethod
    def _steps(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        if v[0][0] != 0.0:
            raise ValueError("the first step must start at time 0.0")
        times = [t for t, _ in v]
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ValueError("step times must be strictly increasing")
        for t, r in v:
            if not (RPM_RANGE[0] < r < RPM_RANGE[1]) or not math.isfinite(t):
                raise ValueError(f"rpm {r} at t={t} outside ({RPM_RANGE[0]}, {RPM_RANGE[1]})")
        return v

    def at(self, t: float) -> float:
        """Reference RPM in force at time ``t`` (steps take effect at their time)."""
        value = self.rpm[0][1]
        for ts, r in self.rpm:
            if t + 1e-9 >= ts:
                value = r
            else:
                break
        return value


class Noise(BaseModel):
    """Noise levels as fractions of nominal values (paper Sec. 4: 0.0004, read as 0.04 %)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    process_std: float = Field(default=0.0004, ge=0.0, le=0.1)
    measurement_std: float = Field(default=0.0004, ge=0.0, le=0.1)


class Scenario(BaseModel):
    """A whole scenario file."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1)
    description: str = ""
    duration_s: float = Field(gt=0.0, le=3600.0)
    seed: int = Field(default=1, ge=0)
    reference: Reference
    faults: list[Fault] = []
    noise: Noise = Noise()

    @model_validator(mode="after")
    def _faults_inside(self) -> Scenario:
        for i, f in enumerate(self.faults):
            if f.onset_s >= self.duration_s:
                raise ValueError(
                    f"faults[{i}].onset_s ({f.onset_s}) must be before duration_s ({self.duration_s})"
                )
        return self

    @property
    def ticks(self) -> int:
        """Number of samples k = 0..ticks-1 in the run."""
        return round(self.duration_s / TS)


def builtin_dir() -> Path:
    """Folder of the shipped scenarios (the repo's scenarios/, or the wheel's copy)."""
    packaged = Path(str(resources.files("turbojet_shared") / "data" / "scenarios"))
    if packaged.is_dir():
        return packaged
    return Path(__file__).resolve().parents[1] / "scenarios"


def builtin_scenarios() -> list[str]:
    """Names ``turbojet`` accepts directly (file stems in the scenarios folder)."""
    return sorted(p.stem for p in builtin_dir().glob("*.toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name, or any scenario file by path.

    Raises
    ------
    ScenarioError
        The file does not exist, is not TOML, or breaks the schema (the message names the field).
    """
    s = str(name_or_path)
    path = Path(s)
    if not (s.endswith(".toml") or path.exists()):
        candidate = builtin_dir() / f"{s}.toml"
        if not candidate.exists():  # names are case-insensitive: paper-sensor-rpm works
            folded = {n.casefold(): n for n in builtin_scenarios()}
            if s.casefold() in folded:
                candidate = builtin_dir() / f"{folded[s.casefold()]}.toml"
        if not candidate.exists():
            raise ScenarioError(
                f"unknown scenario {s!r}: not a file, and not one of {', '.join(builtin_scenarios())}"
            )
        path = candidate
    return load_toml_model(Scenario, path, "scenario file", "scenario")


def load_toml_model(model: type[_M], path: Path, file_noun: str, noun: str) -> _M:
    """A TOML file validated into ``model``; a missing file, bad TOML or a schema violation is
    a :class:`ScenarioError` naming the file (``file_noun``) and each field that is wrong."""
    if not path.is_file():
        raise ScenarioError(f"{file_noun} {path} does not exist")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{file_noun} {path} is not valid TOML: {exc}") from None
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        msg = format_validation_error(
            f"invalid {noun} {path}:", exc, unknown=f"unknown field (not part of the {noun} schema)"
        )
        raise ScenarioError(msg) from None


def onset_tick(onset_s: float, ts: float = TS) -> int:
    """First sample index k with k*ts >= onset_s (tolerant to float round-off)."""
    return math.ceil(onset_s / ts - 1e-6)


class FaultSchedule:
    """Fault levels per tick, from a scenario's fault entries.

    ``levels(k)`` returns ``(beta, bias)``: the actuator loss and the sensor biases (fractions of
    nominal, order :data:`SENSORS`) in force at sample k.
    """

    def __init__(self, faults: list[Fault], ts: float = TS) -> None:
        self._events = sorted(
            ((onset_tick(f.onset_s, ts), i, f) for i, f in enumerate(faults)),
            key=lambda e: (e[0], e[1]),
        )
        self._next = 0
        self.beta = 0.0
        self.bias = np.zeros(len(SENSORS))

    def reset(self) -> None:
        self._next, self.beta = 0, 0.0
        self.bias[:] = 0.0

    def advance(self, k: int) -> bool:
        """Apply every entry whose onset tick is <= k; True when a level changed."""
        changed = False
        while self._next < len(self._events) and self._events[self._next][0] <= k:
            _, _, f = self._events[self._next]
            if f.target == "actuator":
                self.beta = f.magnitude
            else:
                self.bias[SENSORS.index(f.target)] = f.magnitude
            self._next += 1
            changed = True
        return changed
