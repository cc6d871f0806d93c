"""Plant core: the truth model of the engine as a pure step object (no I/O, no clock).

Per sample k the plant holds the deviation state x[k] and, given the fuel command u[k]
(absolute, g/s), does:

1. actuator: clip u to [fuel.min, fuel.max] and slew-limit it against the last applied value;
2. fault (paper Eq. 18): the engine receives the effective fuel (1 - beta) * u;
3. dynamics (paper Eq. 15): x[k+1] = Phi x[k] + Gamma du_eff[k] + w[k],
   du_eff = (1 - beta) u - u0,  w ~ N(0, diag(process_std * |x0|)^2);
4. sensors (paper Eq. 16 with Eq. 40): y[k+1] = y0 + C x[k+1] + D du_eff[k]
   + bias * y0 + v,  v ~ N(0, diag(measurement_std * |y0|)^2).

The feed-through uses the fuel applied over the interval that ends at the sample, matching the
paper's filters, which subtract D u[k-1] from y[k] (Eq. 25, 43). All values leaving the plant
are absolute physical units (rpm, hPa, degC). The random generator is passed in (seeded by the
caller), so equal seeds give equal traces.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from turbojet_shared.model import SENSORS, DiscreteModel, FuelLimits

__all__ = ["EngineFlags", "PlantBase", "PlantCore", "PlantSample"]

Array = NDArray[np.float64]


class EngineFlags(enum.IntFlag):
    """What the truth model says of the engine's health at a sample (``PLANT_TRUTH_ENGINE``)."""

    NONE = 0
    SURGE = 1  # surge margin K_p <= 1 (paper Eq. 1)
    FLAMEOUT = 2  # fuel-air ratio below the lean limit
    OVERSPEED = 4  # spool speed above the mechanical limit
    SOLVER_FAIL = 8  # the gas-path Newton iteration did not converge (last good one held)


@dataclass(slots=True)
class PlantSample:
    """What the plant emits at sample k (arrays are views into the plant's buffers: copy them
    if kept beyond the next step)."""

    k: int
    y_meas: Array  # (p,) measured sensors, absolute units
    x_true: Array  # (n,) true states, absolute units
    beta: float  # actuator loss in force over the interval ending at k
    bias: Array  # (p,) sensor biases in force at k, fraction of nominal
    fuel_applied: float  # fuel after limits, g/s (interval ending at k)
    fuel_effective: float  # fuel reaching the burner, (1 - beta) * fuel_applied (* b_scale, CLM)
    surge_margin: float = math.nan  # K_p of the component-level model; NaN: not modelled
    thrust_n: float = math.nan  # net thrust, N; NaN: not modelled
    flags: EngineFlags = EngineFlags.NONE


@dataclass(kw_only=True)
class PlantBase:
    """What every truth model shares: fault levels, the fuel actuator's limits, the trim fuel.

    Subclasses implement ``reset() -> PlantSample`` and ``step(fuel_cmd) -> PlantSample``.
    """

    beta: float = 0.0
    bias: Array = field(default_factory=lambda: np.zeros(len(SENSORS)))
    k: int = 0

    #: set by subclasses: actuator limits, sampling period, fuel at the start (trim)
    fuel: FuelLimits = field(init=False, repr=False)
    ts: float = field(init=False, repr=False)
    u_trim: float = field(init=False, repr=False)

    def set_actuator_loss(self, beta: float) -> None:
        """Loss of fuel-control effectiveness beta in [0, 1] (0: healthy, 1: no fuel)."""
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"actuator loss must be in [0, 1], got {beta}")
        self.beta = float(beta)

    def set_sensor_bias(self, sensor: str, fraction: float) -> None:
        """Additive bias on ``sensor`` as a fraction of its nominal value (0 clears)."""
        self.bias[SENSORS.index(sensor)] = float(fraction)

    def limit(self, fuel_cmd: float) -> float:
        """Actuator limits: range clip, then slew against the last applied fuel (a non-finite
        command holds the last applied fuel)."""
        if not math.isfinite(fuel_cmd):
            return self._u_applied
        return self.fuel.clamp(fuel_cmd, self._u_applied, self.ts)

    _u_applied: float = field(init=False, repr=False, default=0.0)


@dataclass
class PlantCore(PlantBase):
    """Pure step model of the linear engine with noise, actuator and sensor faults, fuel limits.

    Parameters
    ----------
    model:
        Discrete truth model (may differ from the ECU's design model).
    rng:
        Seeded generator for process and measurement noise.
    process_std, measurement_std:
        Noise standard deviations as fractions of each state's / sensor's nominal value.
    """

    model: DiscreteModel
    rng: np.random.Generator
    process_std: float = 0.0004
    measurement_std: float = 0.0004

    def __post_init__(self) -> None:
        m = self.model
        self.fuel, self.ts, self.u_trim = m.fuel, m.ts, m.u0
        self._phi, self._gamma = m.Phi, m.Gamma[:, 0].copy()
        self._c, self._d = m.C, m.D[:, 0].copy()
        self._x0, self._y0 = m.x0, m.y0
        self._w_std = self.process_std * np.abs(m.x0)
        self._v_std = self.measurement_std * np.abs(m.y0)
        self._x = np.zeros(m.n)
        self._xn = np.zeros(m.n)
        self._y = np.empty(m.p)
        self._xabs = np.empty(m.n)
        self._noise_w = np.empty(m.n)
        self._noise_v = np.empty(m.p)
        self._u_applied = m.u0
        self._u_eff = m.u0

    # -- stepping --------------------------------------------------------------------------
    def reset(self) -> PlantSample:
        """Start at the operating point in steady state; return the sample at k = 0."""
        self.k = 0
        self._x[:] = 0.0
        self._u_applied = self.model.u0
        self._u_eff = self.model.u0
        return self._measure()

    def step(self, fuel_cmd: float) -> PlantSample:
        """Apply ``fuel_cmd`` (g/s, absolute) over one period; return the sample at k + 1."""
        u = self.limit(float(fuel_cmd))
        self._u_applied = u
        self._u_eff = (1.0 - self.beta) * u
        du = self._u_eff - self.model.u0
        # x[k+1] = Phi x[k] + Gamma du + w   (in place, no allocation)
        np.matmul(self._phi, self._x, out=self._xn)
        self._xn += self._gamma * du
        self.rng.standard_normal(out=self._noise_w)
        self._noise_w *= self._w_std
        self._xn += self._noise_w
        self._x, self._xn = self._xn, self._x
        self.k += 1
        return self._measure()

    def _measure(self) -> PlantSample:
        du = self._u_eff - self.model.u0
        np.matmul(self._c, self._x, out=self._y)
        self._y += self._d * du
        self._y += self._y0 * (1.0 + self.bias)
        self.rng.standard_normal(out=self._noise_v)
        self._noise_v *= self._v_std
        self._y += self._noise_v
        np.add(self._x0, self._x, out=self._xabs)
        return PlantSample(
            k=self.k,
            y_meas=self._y,
            x_true=self._xabs,
            beta=self.beta,
            bias=self.bias,
            fuel_applied=self._u_applied,
            fuel_effective=self._u_eff,
        )
