"""Linearised turbojet model (Han 2023, Sec. 2.3 and 4) loaded from data and discretised.

The continuous deviation model is paper Eq. 13-14::

    dx/dt = A dx + B du,     dy = C dx + D du

and its zero-order-hold discretisation at ``Ts`` is paper Eq. 15-16::

    x[k+1] = Phi x[k] + Gamma u[k] + w[k],    y[k] = C x[k] + D u[k] + v[k]

with ``Phi = e^{A Ts}`` and ``Gamma = int_0^Ts e^{A tau} d tau B`` (computed by
:func:`scipy.signal.cont2discrete`, method ``"zoh"``).

The numbers live in ``turbojet_shared/data/engine.toml``; docs/model.md records every choice made
while reconstructing them from the garbled print. Both the ECU's design model and the plant's
truth model are built by :func:`load_model`; they are configured separately (a plant may load
another file or scale its input gain) so that a drill can run a plant that differs from the ECU.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

__all__ = [
    "SENSORS",
    "STATES",
    "TS",
    "ContinuousModel",
    "DiscreteModel",
    "EngineData",
    "FuelLimits",
    "ModelError",
    "default_model_path",
    "load_engine_data",
    "load_model",
]

#: Sampling period of the ECU loop and the plant (paper Sec. 4: 0.01 s).
TS: float = 0.01
#: Sensor names in output order (paper Eq. 12: y = [RPM, P2, T2, P4, T4]).
SENSORS: tuple[str, ...] = ("RPM", "P2", "T2", "P4", "T4")
#: State names in state order (paper Eq. 11).
STATES: tuple[str, ...] = ("RPM", "P2", "T2", "P3", "T3", "P4", "T4")

Array = NDArray[np.float64]


class FuelLimits(BaseModel):
    """Absolute fuel metering limits in g/s (and g/s per s for the slew rate)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    min: float = Field(gt=0.0)
    max: float = Field(gt=0.0)
    rate_max: float = Field(gt=0.0)

    def clamp(self, u: float, u_prev: float, ts: float) -> float:
        """The actuator's limits: range [min, max], then the slew window around ``u_prev``.
        Applied by the plant (physics) and by the ECU (so that command = applied fuel)."""
        u = min(max(u, self.min), self.max)
        du = self.rate_max * ts
        return min(max(u, u_prev - du), u_prev + du)

    def clamp_runs(self, u: Array, u_prev: Array, ts: float, out: Array) -> Array:
        """:meth:`clamp` for N runs at once (``u``, ``u_prev``, ``out``: shape (N,)), the same
        arithmetic elementwise; into ``out``."""
        np.maximum(u, self.min, out=out)
        np.minimum(out, self.max, out=out)
        du = self.rate_max * ts
        np.maximum(out, u_prev - du, out=out)
        return np.minimum(out, u_prev + du, out=out)

    @model_validator(mode="after")
    def _ordered(self) -> FuelLimits:
        if not self.min < self.max:
            raise ValueError(f"fuel.min ({self.min}) must be below fuel.max ({self.max})")
        return self


class EngineData(BaseModel):
    """Contents of an engine model file (see ``turbojet_shared/data/engine.toml``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    description: str = ""
    state_names: list[str]
    state_units: list[str]
    output_names: list[str]
    input_name: str
    input_unit: str
    x0: list[float]
    u0: float = Field(gt=0.0)
    A: list[list[float]]
    B: list[float]
    C: list[list[float]]
    D: list[float]
    fuel: FuelLimits
    reconstruction: dict[str, str] = {}

    @field_validator("state_names")
    @classmethod
    def _states(cls, v: list[str]) -> list[str]:
        if tuple(v) != STATES:
            raise ValueError(f"state_names must be {list(STATES)}")
        return v

    @field_validator("output_names")
    @classmethod
    def _outputs(cls, v: list[str]) -> list[str]:
        if tuple(v) != SENSORS:
            raise ValueError(f"output_names must be {list(SENSORS)}")
        return v

    @model_validator(mode="after")
    def _shapes(self) -> EngineData:
        n, p = len(STATES), len(SENSORS)
        checks = {
            "A": (np.shape(self.A), (n, n)),
            "B": (np.shape(self.B), (n,)),
            "C": (np.shape(self.C), (p, n)),
            "D": (np.shape(self.D), (p,)),
            "x0": (np.shape(self.x0), (n,)),
            "state_units": ((len(self.state_units),), (n,)),
        }
        for key, (got, want) in checks.items():
            if got != want:
                raise ValueError(f"{key} has shape {got}, expected {want}")
        if not self.fuel.min < self.u0 < self.fuel.max:
            raise ValueError(f"u0 ({self.u0}) must lie inside the fuel limits")
        return self


def default_model_path() -> Path:
    """Path of the engine model shipped with the package."""
    return Path(str(resources.files("turbojet_shared") / "data" / "engine.toml"))


class ModelError(ValueError):
    """An engine model file is missing or invalid; the message names the file and field."""


def load_engine_data(path: str | Path | None = None) -> EngineData:
    """Read and validate an engine model TOML file (default: the shipped one).

    Raises
    ------
    ModelError
        Missing file, bad TOML, or a field that breaks the schema (named in the message).
    """
    p = Path(path) if path is not None else default_model_path()
    try:
        with p.open("rb") as fh:
            raw = tomllib.load(fh)
        return EngineData.model_validate(raw)
    except FileNotFoundError:
        raise ModelError(f"engine model file {p} does not exist") from None
    except OSError as exc:  # a directory (model_path = ""), no permission...
        raise ModelError(f"engine model file {p} cannot be read ({exc.strerror or exc}); "
                         "core.model_path must name an engine TOML file") from None
    except UnicodeDecodeError:
        raise ModelError(f"engine model file {p} is not a text (TOML) file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(f"engine model file {p} is not valid TOML: {exc}") from None
    except ValidationError as exc:
        from turbojet_shared.cliargs import format_validation_error

        raise ModelError(format_validation_error(f"invalid engine model {p}:", exc)) from None


@dataclass(frozen=True)
class ContinuousModel:
    """Continuous deviation model (paper Eq. 13-14) with its operating point."""

    A: Array
    B: Array  # (n, 1)
    C: Array
    D: Array  # (p, 1)
    x0: Array  # operating point of the states, absolute units
    u0: float  # fuel flow at the operating point, g/s
    fuel: FuelLimits
    name: str = ""

    @property
    def y0(self) -> Array:
        """Nominal sensor values (absolute units), C x0 (C selects states)."""
        return self.C @ self.x0

    def dc_gain(self) -> Array:
        """Steady-state output gain dy/du = C (-A)^-1 B + D, per g/s (shape (p,))."""
        return (self.C @ np.linalg.solve(-self.A, self.B) + self.D).ravel()

    def state_dc_gain(self) -> Array:
        """Steady-state state gain dx/du = (-A)^-1 B, per g/s (shape (n,))."""
        return np.linalg.solve(-self.A, self.B).ravel()

    def discretize(self, ts: float = TS) -> DiscreteModel:
        """Zero-order-hold discretisation (paper Eq. 15-16) via scipy."""
        from scipy.signal import cont2discrete  # here: the command line starts without scipy

        phi, gamma, c, d, _ = cont2discrete((self.A, self.B, self.C, self.D), ts, method="zoh")
        return DiscreteModel(
            Phi=np.ascontiguousarray(phi),
            Gamma=np.ascontiguousarray(gamma),
            C=np.ascontiguousarray(c),
            D=np.ascontiguousarray(d),
            ts=ts,
            x0=self.x0,
            u0=self.u0,
            fuel=self.fuel,
            name=self.name,
        )


@dataclass(frozen=True)
class DiscreteModel:
    """Discrete deviation model (paper Eq. 15-16) at sampling period ``ts``."""

    Phi: Array
    Gamma: Array  # (n, 1)
    C: Array
    D: Array  # (p, 1)
    ts: float
    x0: Array
    u0: float
    fuel: FuelLimits
    name: str = ""

    @property
    def n(self) -> int:
        return self.Phi.shape[0]

    @property
    def p(self) -> int:
        return self.C.shape[0]

    @cached_property
    def y0(self) -> Array:
        """Nominal sensor values (absolute units)."""
        return self.C @ self.x0

    def dc_gain(self) -> Array:
        """Steady-state gain of the discrete model, C (I - Phi)^-1 Gamma + D (shape (p,))."""
        eye = np.eye(self.n)
        return (self.C @ np.linalg.solve(eye - self.Phi, self.Gamma) + self.D).ravel()

    def observability_matrix(self) -> Array:
        """[C; C Phi; ...; C Phi^(n-1)]."""
        blocks, m = [], self.C
        for _ in range(self.n):
            blocks.append(m)
            m = m @ self.Phi
        return np.vstack(blocks)

    def controllability_matrix(self) -> Array:
        """[Gamma, Phi Gamma, ..., Phi^(n-1) Gamma]."""
        blocks, m = [], self.Gamma
        for _ in range(self.n):
            blocks.append(m)
            m = self.Phi @ m
        return np.hstack(blocks)


def load_model(path: str | Path | None = None, *, b_scale: float = 1.0) -> ContinuousModel:
    """Build the continuous model from an engine file.

    Parameters
    ----------
    path:
        Engine model TOML; default the shipped reconstruction.
    b_scale:
        Multiplies B (and D): a plant whose fuel gain differs from the ECU's design model.
    """
    if not b_scale > 0.0:
        raise ModelError(f"b_scale must be > 0, got {b_scale}")
    data = load_engine_data(path)
    return ContinuousModel(
        A=np.array(data.A, dtype=float),
        B=b_scale * np.array(data.B, dtype=float).reshape(-1, 1),
        C=np.array(data.C, dtype=float),
        D=b_scale * np.array(data.D, dtype=float).reshape(-1, 1),
        x0=np.array(data.x0, dtype=float),
        u0=float(data.u0),
        fuel=data.fuel,
        name=data.name,
    )
