"""The engine over its envelope as data: a bank of linear models and a quasi-steady table.

Both are produced from the component-level model by ``turbojet linearize --grid`` and shipped
in ``turbojet_shared/data/envelope/``; the ECU reads them as data (it never imports the plant).

* :class:`ModelBank` -- linear models (engine.toml schema, one file per steady-state speed,
  ``linear_<rpm>.toml``) discretised at Ts; :meth:`ModelBank.interpolate` gives the model at
  any speed by linear interpolation between the two neighbouring grid models (continuous in
  the speed, so a scheduled filter changes model without a bump).
* :class:`QuasiSteadyTable` -- the on-board engine model (OBEM) of the hybrid Kalman filter
  (Kobayashi & Simon): the rotor acceleration dN/dt and the six gas-path states as functions
  of speed and fuel, tabulated on a grid of speeds x fuel ratios r = u / u_ss(N)
  (``quasi_steady.toml``), bilinear in between. :meth:`QuasiSteadyTable.predict` is one step of
  the engine from (N, u): RK4 on the rotor, the gas path quasi-steady at the new speed -- the
  same singular-perturbation reading of the paper's Eq. 8-10 as the plant's CLM.

Everything here is pure (no I/O after loading, no clock).
"""

from __future__ import annotations

import itertools
import tomllib
from bisect import bisect_right
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from turbojet_shared.model import TS, DiscreteModel, ModelError, load_model

__all__ = [
    "DesignValues",
    "HealthSensitivity",
    "ModelBank",
    "QuasiSteadyTable",
    "default_envelope_dir",
    "load_envelope",
    "physical_envelope_dir",
]

Array = NDArray[np.float64]
N_GAS = 6  # P2, T2, P3, T3, P4, T4


def default_envelope_dir() -> Path:
    """The shipped envelope data (``turbojet_shared/data/envelope``)."""
    return Path(str(resources.files("turbojet_shared") / "data" / "envelope"))


def physical_envelope_dir() -> Path:
    """The envelope data of the 'clm-physical' engine (``turbojet_shared/data/envelope-physical``:
    the CLM with a rotor of this engine's size, docs/plant.md "Rotor inertia")."""
    return Path(str(resources.files("turbojet_shared") / "data" / "envelope-physical"))


class _DesignSMC(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    phi: float | None = Field(default=None, lt=0.0)


class _DesignPI(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    kp: float | None = Field(default=None, ge=0.0)
    ki: float | None = Field(default=None, ge=0.0)


class DesignValues(BaseModel):
    """``design.toml`` of an envelope folder: ECU design values tuned for that engine, used
    where the ECU config keeps its defaults (optional; the shipped light-rotor folder has none)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    smc: _DesignSMC = _DesignSMC()
    pi: _DesignPI = _DesignPI()

    @classmethod
    def load(cls, folder: str | Path | None = None) -> DesignValues:
        d = Path(folder) if folder is not None else default_envelope_dir()
        p = d / "design.toml"
        if not p.is_file():
            return cls()
        try:
            return cls.model_validate(tomllib.loads(p.read_text(encoding="utf-8")))
        except (tomllib.TOMLDecodeError, ValidationError) as exc:
            raise ModelError(f"invalid design values {p}: {exc}") from None


class ModelBank:
    """Linear design models at grid speeds, interpolated in speed.

    Parameters
    ----------
    models:
        Discrete models sorted by their operating speed ``x0[0]`` (at least two).
    """

    def __init__(self, models: list[DiscreteModel]) -> None:
        if len(models) < 2:
            raise ModelError("a model bank needs at least two grid models")
        models = sorted(models, key=lambda m: m.x0[0])
        self.models = models
        self.rpm = np.array([m.x0[0] for m in models])
        if np.any(np.diff(self.rpm) <= 0):
            raise ModelError("the bank's grid speeds must differ")
        self.Phi = np.stack([m.Phi for m in models])
        self.Gamma = np.stack([m.Gamma[:, 0] for m in models])
        self.C = models[0].C
        self.D = np.stack([m.D[:, 0] for m in models])
        self.x0 = np.stack([m.x0 for m in models])
        self.u0 = np.array([m.u0 for m in models])
        self.fuel = models[0].fuel
        self.ts = models[0].ts

    @classmethod
    def load(cls, folder: str | Path | None = None, ts: float = TS) -> ModelBank:
        d = Path(folder) if folder is not None else default_envelope_dir()
        files = sorted(d.glob("linear_*.toml"))
        if not files:
            raise ModelError(f"no linear_*.toml model files in {d} (turbojet linearize --grid)")
        return cls([load_model(f).discretize(ts) for f in files])

    def weights(self, rpm: float) -> tuple[int, float]:
        """Lower grid index i and weight w of grid i + 1 (clamped to the grid's ends)."""
        g = self.rpm
        r = min(max(rpm, g[0]), g[-1])
        i = min(int(np.searchsorted(g, r, side="right")) - 1, len(g) - 2)
        return i, (r - g[i]) / (g[i + 1] - g[i])

    def at(self, rpm: float) -> DiscreteModel:
        """The model at ``rpm`` as a DiscreteModel (interpolated; allocates: not for the tick)."""
        n = self.Phi.shape[1]
        phi, gamma, d, x0 = np.zeros((n, n)), np.zeros(n), np.zeros(self.D.shape[1]), np.zeros(n)
        u0 = self.interpolate(rpm, phi, gamma, d, x0)
        m = self.models[0]
        return DiscreteModel(Phi=phi, Gamma=gamma[:, None].copy(), C=m.C, D=d[:, None].copy(),
                             ts=self.ts, x0=x0, u0=u0, fuel=self.fuel, name=f"bank@{rpm:.0f}")

    def interpolate(self, rpm: float, phi: Array, gamma: Array, d: Array, x0: Array) -> float:
        """Write the model at ``rpm`` into the given buffers; return its u0 (g/s)."""
        i, w = self.weights(rpm)
        np.multiply(self.Phi[i], 1.0 - w, out=phi)
        phi += w * self.Phi[i + 1]
        np.multiply(self.Gamma[i], 1.0 - w, out=gamma)
        gamma += w * self.Gamma[i + 1]
        np.multiply(self.D[i], 1.0 - w, out=d)
        d += w * self.D[i + 1]
        np.multiply(self.x0[i], 1.0 - w, out=x0)
        x0 += w * self.x0[i + 1]
        return float((1.0 - w) * self.u0[i] + w * self.u0[i + 1])


def _cell(lists, rpm: float, u: float) -> tuple[int, float, int, float]:
    """The bilinear cell of (rpm, u) on a speed x fuel-ratio grid ``lists`` = (speeds, u_ss
    per speed, ratios, ...): lower indices and weights (i, w) in speed, (j, v) in u / u_ss
    (clamped to the grid)."""
    g, u_ss, ratio = lists[0], lists[1], lists[2]
    r = min(max(rpm, g[0]), g[-1])
    i = min(bisect_right(g, r) - 1, len(g) - 2)
    w = (r - g[i]) / (g[i + 1] - g[i])
    uss = (1.0 - w) * u_ss[i] + w * u_ss[i + 1]
    q = min(max(u / uss, ratio[0]), ratio[-1])
    j = min(bisect_right(ratio, q) - 1, len(ratio) - 2)
    v = (q - ratio[j]) / (ratio[j + 1] - ratio[j])
    return i, w, j, v


def _blend(t: Array, cell: tuple[int, float, int, float], out: Array) -> Array:
    """The bilinear blend of a table ``t`` (speeds, ratios, ...) in ``cell`` into ``out``."""
    i, w, j, v = cell
    np.multiply(t[i, j], (1 - w) * (1 - v), out=out)
    out += ((1 - w) * v) * t[i, j + 1]
    out += (w * (1 - v)) * t[i + 1, j]
    out += (w * v) * t[i + 1, j + 1]
    return out


class _TableFile(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    description: str = ""
    rpm: list[float]
    u_ss: list[float]
    ratio: list[float]
    ndot: list[list[float]]
    gas: list[list[list[float]]]  # [rpm][ratio][P2, T2, P3, T3, P4, T4]
    surge_margin: list[list[float]]  # K_p (paper Eq. 1)
    fuel_air_ratio: list[list[float]]

    @model_validator(mode="after")
    def _shapes(self) -> _TableFile:
        n, m = len(self.rpm), len(self.ratio)
        if n < 2 or m < 2:
            raise ValueError("rpm and ratio need at least two grid values each")
        if (len(self.u_ss) != n or np.shape(self.ndot) != (n, m)
                or np.shape(self.gas) != (n, m, N_GAS) or np.shape(self.surge_margin) != (n, m)
                or np.shape(self.fuel_air_ratio) != (n, m)):
            raise ValueError(f"u_ss ({n},), ndot, surge_margin, fuel_air_ratio ({n}, {m}), "
                             f"gas ({n}, {m}, {N_GAS}) expected")
        if np.any(np.diff(self.rpm) <= 0) or np.any(np.diff(self.ratio) <= 0):
            raise ValueError("rpm and ratio must increase")
        if not np.all(np.isfinite(self.ndot)) or not np.all(np.isfinite(self.gas)):
            raise ValueError("table values must be finite")
        return self


@dataclass(frozen=True)
class QuasiSteadyTable:
    """dN/dt and the gas path of the engine as functions of (N, u), tabulated (the OBEM)."""

    rpm: Array  # (n,)
    u_ss: Array  # (n,) steady fuel at each grid speed, g/s
    ratio: Array  # (m,) fuel / u_ss
    ndot: Array  # (n, m) rpm/s
    gas: Array  # (n, m, 6) P2, T2, P3, T3, P4, T4
    surge_margin: Array  # (n, m) K_p
    fuel_air_ratio: Array  # (n, m)
    #: the grids and dN/dt as Python lists: the table is read a few times a tick with scalar
    #: arguments, where a numpy call or scalar costs ~1 us and a list index ~30 ns (the same
    #: IEEE arithmetic, so the same values to the bit)
    _lists: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_lists", (self.rpm.tolist(), self.u_ss.tolist(),
                                            self.ratio.tolist(), self.ndot.tolist()))

    @classmethod
    def load(cls, folder: str | Path | None = None) -> QuasiSteadyTable:
        d = Path(folder) if folder is not None else default_envelope_dir()
        p = d / "quasi_steady.toml"
        try:
            raw = _TableFile.model_validate(tomllib.loads(p.read_text(encoding="utf-8")))
        except FileNotFoundError:
            raise ModelError(f"quasi-steady table {p} does not exist (turbojet linearize --grid)"
                             ) from None
        except (tomllib.TOMLDecodeError, ValidationError) as exc:
            raise ModelError(f"invalid quasi-steady table {p}: {exc}") from None
        return cls(np.array(raw.rpm), np.array(raw.u_ss), np.array(raw.ratio),
                   np.array(raw.ndot), np.array(raw.gas), np.array(raw.surge_margin),
                   np.array(raw.fuel_air_ratio))

    def _cell(self, rpm: float, u: float) -> tuple[int, float, int, float]:
        return _cell(self._lists, rpm, u)

    def rotor_rate(self, rpm: float, u: float) -> float:
        """dN/dt (rpm/s) at speed ``rpm`` and fuel ``u`` (bilinear; clamped to the table)."""
        i, w, j, v = self._cell(float(rpm), float(u))
        t0, t1 = self._lists[3][i], self._lists[3][i + 1]
        return ((1 - w) * ((1 - v) * t0[j] + v * t0[j + 1])
                + w * ((1 - v) * t1[j] + v * t1[j + 1]))

    def gas_path(self, rpm: float, u: float, out: Array) -> Array:
        """The six gas-path states at (rpm, u) into ``out`` (bilinear; clamped to the table)."""
        return _blend(self.gas, self._cell(float(rpm), float(u)), out)

    def predict(self, rpm: float, u: float, ts: float, out: Array) -> Array:
        """The engine's state one period on from speed ``rpm`` with fuel ``u`` over it:
        RK4 on the rotor, the gas path quasi-steady at the new speed. ``out``: (7,)."""
        k1 = self.rotor_rate(rpm, u)
        k2 = self.rotor_rate(rpm + 0.5 * ts * k1, u)
        k3 = self.rotor_rate(rpm + 0.5 * ts * k2, u)
        k4 = self.rotor_rate(rpm + ts * k3, u)
        n1 = max(rpm + ts / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4), 0.0)
        out[0] = n1
        self.gas_path(n1, u, out[1:])
        return out

    def steady_fuel(self, rpm: float) -> float:
        """u_ss at ``rpm`` (linear in the grid; clamped)."""
        return float(np.interp(rpm, self.rpm, self.u_ss))


class _HealthFile(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    description: str = ""
    params: list[str]
    rpm: list[float]
    u_ss: list[float]
    ratio: list[float]
    state: list[list[list[list[float]]]]
    state2: list[list[list[list[float]]]]
    cross: list[list[list[list[float]]]]
    steady: list[list[list[float]]]

    @model_validator(mode="after")
    def _shapes(self) -> _HealthFile:
        n, m, q = len(self.rpm), len(self.ratio), len(self.params)
        for name, grid in (("rpm", self.rpm), ("ratio", self.ratio)):
            if len(grid) < 2 or any(b <= a for a, b in itertools.pairwise(grid)):
                raise ValueError(f"{name} must have at least two increasing values")
        if len(self.u_ss) != n:
            raise ValueError(f"u_ss must have {n} values")
        for name in ("state", "state2"):
            if np.shape(getattr(self, name)) != (n, m, 7, q):
                raise ValueError(f"{name} must be {n} x {m} x 7 x {q}")
        if np.shape(self.cross) != (n, m, 7, q * (q - 1) // 2):
            raise ValueError(f"cross must be {n} x {m} x 7 x {q * (q - 1) // 2}")
        if np.shape(self.steady) != (n, 4, q):
            raise ValueError(f"steady must be {n} x 4 x {q}")
        return self


class HealthSensitivity:
    """The on-board model's sensitivity to component health (``health.toml``, written by
    ``turbojet linearize --grid``): ``state`` (7 x q) d[dN/dt, P2, T2, P3, T3, P4, T4]/dh at
    constant speed and fuel, ``state2`` its second derivatives parameter by parameter and
    ``cross`` the mixed ones of the pairs (a, b) in order (0, 1), (0, 2), ... (the shift of a
    prediction is S h + S2 h^2 / 2 + sum X_ab h_a h_b), tabulated over speed x fuel ratio
    u / u_ss
    and bilinear in between as the OBEM; ``steady`` (4 x q) d[P2, T2, P4, T4]/dh of the
    steady state at the speed. q = len(``params``)."""

    def __init__(self, f: _HealthFile) -> None:
        self.params = tuple(f.params)
        self.rpm = np.array(f.rpm)
        self.ratio = np.array(f.ratio)
        self._lists = (f.rpm, f.u_ss, f.ratio)
        q = len(self.params)
        self.pairs = tuple((a, b) for a in range(q) for b in range(a + 1, q))
        #: [state | state2 | cross] side by side: one blend a lookup (7, 2q + pairs)
        self._all = np.concatenate([np.array(f.state), np.array(f.state2),
                                    np.array(f.cross)], axis=-1)
        self.width = self._all.shape[-1]

    @classmethod
    def load(cls, folder: str | Path | None = None) -> HealthSensitivity | None:
        """The folder's ``health.toml``; None when it has none (an older envelope)."""
        d = Path(folder) if folder is not None else default_envelope_dir()
        path = d / "health.toml"
        if not path.is_file():
            return None
        try:
            return cls(_HealthFile.model_validate(tomllib.loads(path.read_text("utf-8"))))
        except (tomllib.TOMLDecodeError, ValidationError) as exc:
            raise ModelError(f"health sensitivity {path}: {exc}") from None

    def at_all(self, rpm: float, u: float, out: Array) -> Array:
        """[state | state2 | cross] (7, 2q + pairs) at speed ``rpm`` and fuel ``u`` into
        ``out`` (bilinear; clamped to the table)."""
        return _blend(self._all, _cell(self._lists, rpm, u), out)


def load_envelope(folder: str | Path | None = None, ts: float = TS
                  ) -> tuple[ModelBank, QuasiSteadyTable]:
    """The shipped (or given) bank and table."""
    return ModelBank.load(folder, ts), QuasiSteadyTable.load(folder)


