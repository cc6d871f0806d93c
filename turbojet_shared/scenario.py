"""Scenario files: reference schedule, fault schedule and noise, validated by pydantic.

A scenario is a TOML file (see ``scenarios/*.toml``)::

    name = "paper-actuator"
    duration_s = 30.0
    seed = 1
    [reference]
    rpm = [[0.0, 27000.0], [2.0, 28000.0], [15.0, 27500.0]]
    [[faults]]
    target = "actuator"   # "actuator" | "RPM" | "P2" | "T2" | "P4" | "T4"
    kind = "loss"         # see FAULT_KINDS
    onset_s = 7.0
    magnitude = 0.5       # 0 clears the fault
    ramp_s = 0.0          # loss and bias: reach the magnitude linearly over this time (a drift)
    [noise]
    process_std = 0.0004      # fraction of each state's nominal value, per sample
    measurement_std = 0.0004  # fraction of each sensor's nominal value
    [plant]                   # optional: what a real engine and its hardware bring
    health = { etac = -0.02, flowc = -0.03 }   # component health, fractional (CLM only)
    health_drift_per_h = { etat = -0.01 }      # ... changing per hour of run time
    fuel_lag_s = 0.04         # fuel system: first-order lag ...
    fuel_delay_s = 0.008      # ... and transport delay (default: none)
    t4_lag_s = 1.0            # EGT thermocouple time constant (0: ideal)
    p_lag_s = 0.01            # P2 and P4 transducers' time constant (0: ideal)

Fault kinds (``FAULT_KINDS``): the actuator's ``loss`` (beta in [0, 1], paper Eq. 18),
``stuck`` (1: the valve freezes where it is; 0 releases it) and ``rate_limit`` (the valve
slews at most ``magnitude`` g/s per s; 0 lifts it); a sensor's ``bias`` (fraction of nominal,
paper Eq. 40), ``gain`` (the reading is (1 + magnitude) times the true value), ``stuck`` (1:
the reading freezes at its value at the onset; 0 releases it) and ``noise`` (extra noise of
standard deviation ``magnitude`` x nominal value, added in quadrature). A drift is a ``bias``
(or a ``loss``) with ``ramp_s``: the level moves linearly from where it is to ``magnitude``.

Each fault entry sets its target's level of its kind from ``onset_s`` on (until a later entry
of the same target and kind changes it); kinds of one target coexist. Loading errors are raised
as :class:`ScenarioError` whose message names the file, the field and what is allowed.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from turbojet_shared.cliargs import format_validation_error
from turbojet_shared.model import SENSORS, TS

__all__ = [
    "ACTUATOR_KINDS",
    "FAULT_KINDS",
    "HEALTH_PARAMS",
    "SENSOR_KINDS",
    "Fault",
    "FaultSchedule",
    "Noise",
    "PlantConditions",
    "Reference",
    "Scenario",
    "ScenarioError",
    "builtin_scenarios",
    "load_scenario",
    "onset_tick",
]

Target = Literal["actuator", "RPM", "P2", "T2", "P4", "T4"]
Kind = Literal["loss", "bias", "gain", "stuck", "noise", "rate_limit"]
#: The fault kinds each target takes.
ACTUATOR_KINDS = ("loss", "stuck", "rate_limit")
SENSOR_KINDS = ("bias", "gain", "stuck", "noise")
FAULT_KINDS = {"actuator": ACTUATOR_KINDS, **{s: SENSOR_KINDS for s in SENSORS}}
#: Largest |bias| a scenario may ask for (the wire carries biases as int16 * 1e-5).
MAX_BIAS = 0.3
#: drill magnitudes the plant accepts unless configured otherwise (``--drill-max-loss``,
#: ``--drill-max-bias``): a loss that leaves the valve 30 % of its effectiveness (the paper's
#: and the FTC table's largest, 70 %), a bias of 10 % (the ECU's largest estimate before it
#: fails the sensor): a total loss (1.0) or a 30 % bias only when the bench asks for it
DRILL_MAX_LOSS = 0.7
DRILL_MAX_BIAS = 0.1
#: Largest |gain error| and extra noise (fractions) a sensor fault may have.
MAX_GAIN = 0.3
MAX_NOISE = 0.1
#: The paper's RPM schedule, and the range the wire's RpmRef signal carries.
RPM_RANGE = (0.0, 60000.0)
#: Component health parameters of the CLM (fractional changes of the map scalars): compressor
#: efficiency and flow capacity, turbine efficiency and flow capacity.
HEALTH_PARAMS = ("etac", "flowc", "etat", "flowt")
HealthParam = Literal["etac", "flowc", "etat", "flowt"]


_M = TypeVar("_M", bound=BaseModel)


class ScenarioError(ValueError):
    """A scenario file is missing or invalid; the message says where and what is allowed."""


class Fault(BaseModel):
    """One fault entry: from ``onset_s`` on, ``target``'s level of ``kind`` is ``magnitude``
    (reached over ``ramp_s`` for the ramped kinds, ``loss`` and ``bias``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    target: Target
    kind: Kind
    onset_s: float = Field(ge=0.0, allow_inf_nan=False)
    magnitude: float = Field(allow_inf_nan=False)
    ramp_s: float = Field(default=0.0, ge=0.0, le=3600.0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _kind_fits_target(self) -> Fault:
        allowed = FAULT_KINDS[self.target]
        if self.kind not in allowed:
            what = "the actuator" if self.target == "actuator" else f"sensor target '{self.target}'"
            raise ValueError(f"{what} takes kind {' | '.join(map(repr, allowed))}, not "
                             f"{self.kind!r}")
        if self.ramp_s > 0.0 and self.kind not in ("loss", "bias"):
            raise ValueError(f"ramp_s is for kinds 'loss' and 'bias' (a drift), not {self.kind!r}")
        m = self.magnitude
        if self.kind == "loss" and not 0.0 <= m <= 1.0:
            raise ValueError(f"actuator loss magnitude must be in [0, 1], got {m}")
        if self.kind == "bias" and not abs(m) <= MAX_BIAS:
            raise ValueError(f"sensor bias magnitude must be in [-{MAX_BIAS}, {MAX_BIAS}] "
                             f"(fraction of nominal), got {m}")
        if self.kind == "gain" and not abs(m) <= MAX_GAIN:
            raise ValueError(f"sensor gain error must be in [-{MAX_GAIN}, {MAX_GAIN}] "
                             f"(the reading is (1 + magnitude) x true), got {m}")
        if self.kind == "noise" and not 0.0 <= m <= MAX_NOISE:
            raise ValueError(f"extra sensor noise must be in [0, {MAX_NOISE}] (standard "
                             f"deviation, fraction of nominal), got {m}")
        if self.kind == "stuck" and m not in (0.0, 1.0):
            raise ValueError(f"a stuck fault's magnitude is 1 (stuck) or 0 (released), got {m}")
        if self.kind == "rate_limit" and not 0.0 <= m <= 1e4:
            raise ValueError(f"a valve rate limit is in [0, 10000] g/s per s (0 lifts it), "
                             f"got {m}")
        return self


class PlantConditions(BaseModel):
    """What a real engine and its hardware bring to the plant (scenario ``[plant]``; the
    command-line options of the same names override it). ``None``: the plant model's own
    default (docs/plant.md, "Hardware dynamics and wear")."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    health: dict[HealthParam, Annotated[float, Field(ge=-0.1, le=0.1, allow_inf_nan=False)]] = {}
    health_drift_per_h: dict[HealthParam, Annotated[float, Field(ge=-0.2, le=0.2,
                                                                 allow_inf_nan=False)]] = {}
    fuel_lag_s: float | None = Field(default=None, ge=0.0, le=0.5, allow_inf_nan=False)
    fuel_delay_s: float | None = Field(default=None, ge=0.0, le=0.1, allow_inf_nan=False)
    t4_lag_s: float | None = Field(default=None, ge=0.0, le=5.0, allow_inf_nan=False)
    p_lag_s: float | None = Field(default=None, ge=0.0, le=0.5, allow_inf_nan=False)

    def over(self, base: PlantConditions | None) -> PlantConditions:
        """These conditions with ``base``'s wherever these leave a field unset."""
        if base is None:
            return self
        mine = self.model_dump(exclude_unset=True)
        return base.model_copy(update={k: v for k, v in mine.items() if v is not None})

    @property
    def wear(self) -> bool:
        """Any component health change, static or drifting."""
        return any(self.health.values()) or any(self.health_drift_per_h.values())


class Reference(BaseModel):
    """RPM reference: ``[[t0, rpm0], [t1, rpm1], ...]`` with t0 = 0, times increasing; steps
    (each value from its time on), or with ``interpolate = true`` straight lines between the
    points (a ramp is two points apart in time, a hold two points at one speed, and the last
    value holds after the last point)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rpm: list[tuple[float, float]] = Field(min_length=1)
    interpolate: bool = False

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
        if self.interpolate:
            for (t0, r0), (t1, r1) in itertools.pairwise(self.rpm):
                if t + 1e-9 < t1:
                    return r0 + (r1 - r0) * max(t - t0, 0.0) / (t1 - t0)
            return self.rpm[-1][1]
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
    plant: PlantConditions = PlantConditions()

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

    After ``advance(k)`` the levels in force at sample k are: ``beta`` (actuator loss),
    ``valve_stuck`` (bool), ``valve_rate`` (g/s per s; ``inf``: no limit), and per sensor
    (order :data:`SENSORS`) ``bias`` (fraction of nominal), ``gain`` (reading = (1 + gain) x
    true), ``stuck`` (bool) and ``noise`` (extra standard deviation, fraction of nominal). A
    ramped entry (``ramp_s``) moves its level linearly from the level in force at its onset
    to its magnitude over ``round(ramp_s / ts)`` ticks.
    """

    def __init__(self, faults: list[Fault], ts: float = TS) -> None:
        self.ts = ts
        self._events = sorted(
            ((onset_tick(f.onset_s, ts), i, f) for i, f in enumerate(faults)),
            key=lambda e: (e[0], e[1]),
        )
        p = len(SENSORS)
        self.bias = np.zeros(p)
        self.gain = np.zeros(p)
        self.stuck = np.zeros(p, dtype=bool)
        self.noise = np.zeros(p)
        #: running ramps: target -> (k_start, level at start, level at end, ticks)
        self._ramps: dict[str, tuple[int, float, float, int]] = {}
        self.reset()

    def reset(self) -> None:
        self._next, self.beta = 0, 0.0
        self.valve_stuck, self.valve_rate = False, math.inf
        for a in (self.bias, self.gain, self.noise):
            a[:] = 0.0
        self.stuck[:] = False
        self._ramps.clear()

    @property
    def ramping(self) -> bool:
        """A ramp is under way (the levels change every tick)."""
        return bool(self._ramps)

    def advance(self, k: int) -> bool:
        """Apply every entry whose onset tick is <= k and move the ramps to k; True when a
        level changed."""
        changed = False
        while self._next < len(self._events) and self._events[self._next][0] <= k:
            k0, _, f = self._events[self._next]
            self._set(f, k0)
            self._next += 1
            changed = True
        for target, (k0, a, b, n) in list(self._ramps.items()):
            x = min(max(k - k0, 0), n) / n
            self._level(target, a + (b - a) * x)
            if k - k0 >= n:
                del self._ramps[target]
            changed = True
        return changed

    def _set(self, f: Fault, k0: int) -> None:
        t, m = f.target, float(f.magnitude)
        if f.kind in ("loss", "bias"):
            self._ramps.pop(t, None)
            ticks = round(f.ramp_s / self.ts)
            if ticks > 0:
                self._ramps[t] = (k0, self._current(t), m, ticks)
            else:
                self._level(t, m)
        elif t == "actuator":
            if f.kind == "stuck":
                self.valve_stuck = m != 0.0
            else:
                self.valve_rate = m if m > 0.0 else math.inf
        else:
            i = SENSORS.index(t)
            if f.kind == "gain":
                self.gain[i] = m
            elif f.kind == "stuck":
                self.stuck[i] = m != 0.0
            else:
                self.noise[i] = m

    def _current(self, target: str) -> float:
        return self.beta if target == "actuator" else float(self.bias[SENSORS.index(target)])

    def _level(self, target: str, value: float) -> None:
        if target == "actuator":
            self.beta = value
        else:
            self.bias[SENSORS.index(target)] = value
