"""Plant core: the truth model of the engine as a pure step object (no I/O, no clock).

Per sample k the plant holds the deviation state x[k] and, given the fuel command u[k]
(absolute, g/s), does:

1. actuator: clip u to [fuel.min, fuel.max] and slew-limit it against the last applied value
   (then the valve faults: stuck, rate-limited; :mod:`plant_sim.hardware`);
2. fault (paper Eq. 18): the engine receives the effective fuel (1 - beta) * u (through the
   fuel system's delay and lag when the run has one: the interval's mean burner fuel; the loss
   is the valve's, upstream of the lag);
3. dynamics (paper Eq. 15): x[k+1] = Phi x[k] + Gamma du_eff[k] + w[k],
   du_eff = (1 - beta) u - u0,  w ~ N(0, diag(process_std * |x0|)^2);
4. sensors (paper Eq. 16 with Eq. 40): y[k+1] = y0 + C x[k+1] + D du_eff[k]
   + bias * y0 + v,  v ~ N(0, diag(measurement_std * |y0|)^2) (the sensors' own lags act on
   y0 + C x + D du_eff; gain, stuck and extra-noise faults on the reading).

The feed-through uses the fuel applied over the interval that ends at the sample, matching the
paper's filters, which subtract D u[k-1] from y[k] (Eq. 25, 43). All values leaving the plant
are absolute physical units (rpm, hPa, degC). The random generator is passed in (seeded by the
caller), so equal seeds give equal traces.
"""

from __future__ import annotations

import abc
import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from plant_sim.hardware import FuelSystem, SensorChain, valve
from turbojet_shared.model import SENSORS, STATES, DiscreteModel, FuelLimits
from turbojet_shared.scenario import FaultSchedule

__all__ = ["EngineFlags", "LinearPlantBatch", "PlantBase", "PlantBatch", "PlantCore", "PlantRows",
           "PlantSample"]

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
    #: the other fault levels (:class:`~turbojet_shared.scenario.FaultSchedule`)
    gain: Array = field(default_factory=lambda: np.zeros(len(SENSORS)))
    stuck: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(len(SENSORS), bool))
    noise: Array = field(default_factory=lambda: np.zeros(len(SENSORS)))
    valve_stuck: bool = False
    valve_rate: float = math.inf

    #: set by subclasses: actuator limits, sampling period, fuel at the start (trim)
    fuel: FuelLimits = field(init=False, repr=False)
    ts: float = field(init=False, repr=False)
    u_trim: float = field(init=False, repr=False)

    def resume(self, k0: int, rpm: float, beta: float = 0.0) -> PlantSample:
        """Start in steady state at ``rpm`` with the loss ``beta`` in force, at sample ``k0``
        (a restarted plant process resuming a run); return that sample."""
        raise NotImplementedError(f"{type(self).__name__} cannot resume a run")

    def set_actuator_loss(self, beta: float) -> None:
        """Loss of fuel-control effectiveness beta in [0, 1] (0: healthy, 1: no fuel)."""
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"actuator loss must be in [0, 1], got {beta}")
        self.beta = float(beta)

    def set_sensor_bias(self, sensor: str, fraction: float) -> None:
        """Additive bias on ``sensor`` as a fraction of its nominal value (0 clears)."""
        self.bias[SENSORS.index(sensor)] = float(fraction)

    def set_levels(self, fs: FaultSchedule) -> None:
        """Every fault level of a schedule (after its ``advance``) beyond the loss: biases,
        gains, stuck and noisy sensors, a stuck or rate-limited valve. The loss is set with
        :meth:`set_actuator_loss` (it acts over the interval that starts at the sample)."""
        self.bias[:] = fs.bias
        self.gain[:] = fs.gain
        self.stuck[:] = fs.stuck
        self.noise[:] = fs.noise
        self.valve_stuck, self.valve_rate = fs.valve_stuck, fs.valve_rate



class PlantBatch(abc.ABC):
    """N independent plant runs along a leading axis, as the offline loop steps them.

    The fault levels in force are ``beta`` (N,) and ``bias`` (N, p), and beyond the paper's
    ``gain``, ``stuck``, ``noise`` (N, p), ``valve_stuck`` and ``valve_rate`` (N,) (a
    :class:`~turbojet_shared.scenario.FaultSchedule`'s, :meth:`set_levels`), written by the
    caller before each :meth:`step`; after :meth:`reset` or :meth:`step` the sample of every run is in
    ``y_meas`` (N, p), ``x_true`` (N, n), ``fuel_applied``, ``fuel_effective``,
    ``surge_margin``, ``thrust_n`` (N,) and ``flags`` (N,) (buffers: copy what is kept beyond
    the next step). ``u_trim`` (N,): each run's fuel at the start.
    """

    n: int
    k: int
    beta: Array
    bias: Array
    y_meas: Array
    x_true: Array
    fuel_applied: Array
    fuel_effective: Array
    surge_margin: Array
    thrust_n: Array
    flags: NDArray[np.int64]
    u_trim: Array

    def _buffers(self, n: int, n_states: int) -> None:
        p = len(SENSORS)
        self.n, self.k = n, 0
        self.beta = np.zeros(n)
        self.bias = np.zeros((n, p))
        self.gain = np.zeros((n, p))
        self.stuck = np.zeros((n, p), dtype=bool)
        self.noise = np.zeros((n, p))
        self.valve_stuck = np.zeros(n, dtype=bool)
        self.valve_rate = np.full(n, math.inf)
        self.y_meas = np.empty((n, p))
        self.x_true = np.empty((n, n_states))
        self.fuel_applied = np.empty(n)
        self.fuel_effective = np.empty(n)
        self.surge_margin = np.full(n, math.nan)
        self.thrust_n = np.full(n, math.nan)
        self.flags = np.zeros(n, dtype=np.int64)

    def set_levels(self, r: int, fs: FaultSchedule) -> None:
        """Run ``r``'s levels beyond the loss from a schedule (as :meth:`PlantBase.set_levels`)."""
        self.bias[r] = fs.bias
        self.gain[r] = fs.gain
        self.stuck[r] = fs.stuck
        self.noise[r] = fs.noise
        self.valve_stuck[r], self.valve_rate[r] = fs.valve_stuck, fs.valve_rate

    def check_levels(self) -> None:
        """The loss levels in force must be in [0, 1] (as :meth:`PlantBase.set_actuator_loss`)."""
        ok = (self.beta >= 0.0) & (self.beta <= 1.0)
        if np.count_nonzero(ok) < self.n:
            raise ValueError(f"actuator loss must be in [0, 1], got {self.beta[~ok][0]}")

    @abc.abstractmethod
    def reset(self) -> None:
        """Every run at its start; the samples at k = 0."""

    @abc.abstractmethod
    def step(self, fuel_cmd: Array) -> None:
        """Apply ``fuel_cmd`` (N,) over one period; the samples at k + 1."""


class LinearPlantBatch(PlantBatch):
    """The linear engine with noise, actuator and sensor faults and fuel limits (the module
    docstring's steps 1-4) for N independent runs at once; :class:`PlantCore` is one run of it
    (the plant process's object), so there is one implementation of the physics.

    Parameters
    ----------
    model:
        Discrete truth model (may differ from the ECU's design model), the same for all runs.
    rngs:
        One seeded generator per run (each run draws exactly what it would draw alone).
    process_std, measurement_std:
        Noise standard deviations as fractions of each state's / sensor's nominal value (one
        for all runs, or one per run).
    fuel_lag_s, fuel_delay_s, sensor_lags:
        The fuel system's lag and delay and the sensors' time constants (p,) (0: none, the
        paper's plant; :mod:`plant_sim.hardware`), the same for all runs.
    """

    def __init__(self, model: DiscreteModel, rngs: Sequence[np.random.Generator],
                 process_std: float | Sequence[float] = 0.0004,
                 measurement_std: float | Sequence[float] = 0.0004, *,
                 fuel_lag_s: float = 0.0, fuel_delay_s: float = 0.0,
                 sensor_lags: Sequence[float] | None = None) -> None:
        m = self.model = model
        n = len(rngs)
        self._buffers(n, m.n)
        self.fuel_system = FuelSystem(n, m.ts, fuel_lag_s, fuel_delay_s)
        self.sensors = SensorChain(n, m.ts, [0.0] * m.p if sensor_lags is None else sensor_lags)
        self._y_abs = np.empty((n, m.p))
        self.rngs = list(rngs)
        self.fuel, self.ts = m.fuel, m.ts
        self.u_trim = np.full(n, m.u0)
        self._phi, self._gamma = m.Phi, m.Gamma[:, 0].copy()
        self._c, self._d = m.C, m.D[:, 0].copy()
        self._x0, self._y0 = m.x0, m.y0
        self._w_std = np.broadcast_to(process_std, n)[:, None] * np.abs(m.x0)
        self._v_std = np.broadcast_to(measurement_std, n)[:, None] * np.abs(m.y0)
        self._x = np.zeros((n, m.n))
        self._xn = np.zeros((n, m.n))
        self._noise_w = np.empty((n, m.n))
        self._noise_v = np.empty((n, m.p))
        self._tmp_x = np.empty((n, m.n))
        self._tmp_y = np.empty((n, m.p))
        self._du = np.empty(n)
        self._cmd = np.empty(n)
        self._ok = np.empty(n, dtype=bool)

    def reset(self) -> None:
        """Every run at the operating point in steady state; the samples at k = 0."""
        self.k = 0
        self._x[:] = 0.0
        self.fuel_applied[:] = self.model.u0
        self.fuel_effective[:] = self.model.u0
        self.fuel_system.reset(self.model.u0)
        self.sensors.reset()
        self._measure()

    def resume(self, k0: int, rpm: float, beta: float = 0.0) -> None:
        """Every run in steady state at ``rpm`` with the loss ``beta`` in force, at sample
        ``k0`` (a restarted plant process resuming a run): x = (I - Phi)^-1 Gamma du with du
        the effective fuel deviation whose steady speed is ``rpm`` (y_RPM = y0 + C x + D du),
        the valve at (u0 + du) / (1 - beta) within the fuel limits (clipped: then the steady
        state of the fuel the valve can give); the samples at k0."""
        m = self.model
        g = np.linalg.solve(np.eye(m.n) - self._phi, self._gamma)  # steady state per g/s
        gain_rpm = float(self._c[0] @ g + self._d[0])
        du = (float(rpm) - float(self._y0[0])) / gain_rpm
        keep = max(1.0 - float(beta), 1e-6)
        valve = min(max((m.u0 + du) / keep, m.fuel.min), m.fuel.max)
        effective = valve * (1.0 - float(beta))
        self.k = int(k0)
        self._x[:] = g * (effective - m.u0)
        self.fuel_applied[:] = valve
        self.fuel_effective[:] = effective
        self.fuel_system.reset(effective)
        self.sensors.reset()
        self._measure()

    def step(self, fuel_cmd: Array) -> None:
        """Apply ``fuel_cmd`` (N,) (g/s, absolute) over one period; the samples at k + 1."""
        self.check_levels()
        # 1. actuator limits (a non-finite command holds the last applied fuel)
        u = self.fuel_applied
        cmd = fuel_cmd
        np.isfinite(fuel_cmd, out=self._ok)
        if np.count_nonzero(self._ok) < self.n:
            cmd = np.where(self._ok, fuel_cmd, u)
        self.fuel.clamp_runs(cmd, u, self.ts, out=self._cmd)
        if np.count_nonzero(self.valve_stuck) or np.isfinite(self.valve_rate).any():
            valve(self._cmd, u, self.valve_stuck, self.valve_rate, self.ts, out=self._cmd)
        u[:] = self._cmd
        # 2. loss of effectiveness (Eq. 18): the valve's, upstream of the fuel lines' lag
        np.subtract(1.0, self.beta, out=self.fuel_effective)
        self.fuel_effective *= u
        if self.fuel_system.active:
            self.fuel_effective[:] = self.fuel_system.step(self.fuel_effective)
        # 3. x[k+1] = Phi x[k] + Gamma du + w   (in place, no allocation)
        np.subtract(self.fuel_effective, self.model.u0, out=self._du)
        np.matvec(self._phi, self._x, out=self._xn)
        np.multiply(self._gamma, self._du[:, None], out=self._tmp_x)
        self._xn += self._tmp_x
        for r, rng in enumerate(self.rngs):
            rng.standard_normal(out=self._noise_w[r])
        self._noise_w *= self._w_std
        self._xn += self._noise_w
        self._x, self._xn = self._xn, self._x
        self.k += 1
        self._measure()

    def _measure(self) -> None:
        """4. y = y0 + C x + D du_eff + bias y0 + v (Eq. 16, 40); x_true = x0 + x."""
        np.subtract(self.fuel_effective, self.model.u0, out=self._du)
        y, tmp = self.y_meas, self._tmp_y
        np.matvec(self._c, self._x, out=y)
        np.multiply(self._d, self._du[:, None], out=tmp)
        y += tmp
        self.sensors.lag(y)
        np.add(self._y0, y, out=self._y_abs)  # the (lagged) true reading, absolute
        np.add(1.0, self.bias, out=tmp)
        tmp *= self._y0
        y += tmp
        for r, rng in enumerate(self.rngs):
            rng.standard_normal(out=self._noise_v[r])
        faulty = (np.count_nonzero(self.gain) or np.count_nonzero(self.noise)
                  or np.count_nonzero(self.stuck) or self.sensors.stuck_before)
        draws = self._noise_v.copy() if faulty else None
        self._noise_v *= self._v_std
        y += self._noise_v
        if faulty:
            self.sensors.faults(y, self.gain, self.stuck, self.noise, self._y_abs, draws,
                                self._v_std, self._y0)
        np.add(self._x0, self._x, out=self.x_true)


class PlantRows(PlantBatch):
    """Single-run plant cores (any :class:`PlantBase`, e.g. the component-level model) in the
    shape of a batch, stepped one after the other."""

    def __init__(self, cores: Sequence[PlantBase]) -> None:
        self.cores = list(cores)
        self._buffers(len(self.cores), len(STATES))
        self.u_trim = np.array([c.u_trim for c in self.cores])

    def _take(self, r: int, s: PlantSample) -> None:
        self.y_meas[r] = s.y_meas
        self.x_true[r] = s.x_true
        self.fuel_applied[r] = s.fuel_applied
        self.fuel_effective[r] = s.fuel_effective
        self.surge_margin[r] = s.surge_margin
        self.thrust_n[r] = s.thrust_n
        self.flags[r] = int(s.flags)

    def _give(self, r: int, c: PlantBase) -> None:
        c.bias[:] = self.bias[r]
        c.gain[:] = self.gain[r]
        c.stuck[:] = self.stuck[r]
        c.noise[:] = self.noise[r]
        c.valve_stuck, c.valve_rate = bool(self.valve_stuck[r]), float(self.valve_rate[r])

    def reset(self) -> None:
        self.k = 0
        for r, c in enumerate(self.cores):
            self._give(r, c)
            self._take(r, c.reset())

    def step(self, fuel_cmd: Array) -> None:
        for r, c in enumerate(self.cores):
            c.set_actuator_loss(float(self.beta[r]))
            self._give(r, c)
            self._take(r, c.step(float(fuel_cmd[r])))
        self.k += 1


@dataclass
class PlantCore(PlantBase):
    """Pure step model of the linear engine with noise, actuator and sensor faults, fuel limits:
    one run of :class:`LinearPlantBatch` (the physics is there), with the one-run interface the
    plant process uses.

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
    fuel_lag_s: float = 0.0
    fuel_delay_s: float = 0.0
    sensor_lags: Sequence[float] | None = None

    def __post_init__(self) -> None:
        m = self.model
        self.fuel, self.ts, self.u_trim = m.fuel, m.ts, m.u0
        self._run = LinearPlantBatch(m, [self.rng], self.process_std, self.measurement_std,
                                     fuel_lag_s=self.fuel_lag_s, fuel_delay_s=self.fuel_delay_s,
                                     sensor_lags=self.sensor_lags)
        run = self._run
        run.bias[0], run.gain[0], run.stuck[0], run.noise[0] = (self.bias, self.gain,
                                                                self.stuck, self.noise)
        # views: writes to them are the run's levels
        self.bias, self.gain, self.stuck, self.noise = (run.bias[0], run.gain[0], run.stuck[0],
                                                        run.noise[0])
        self._cmd = np.empty(1)

    # -- stepping --------------------------------------------------------------------------
    def reset(self) -> PlantSample:
        """Start at the operating point in steady state; return the sample at k = 0."""
        self.k = 0
        self._run.reset()
        return self._sample()

    def resume(self, k0: int, rpm: float, beta: float = 0.0) -> PlantSample:
        """Steady state at ``rpm`` with the loss ``beta`` in force, at sample ``k0``
        (:meth:`LinearPlantBatch.resume`); return that sample."""
        self.k = int(k0)
        self.beta = float(beta)
        self._run.resume(k0, rpm, beta)
        return self._sample()

    def step(self, fuel_cmd: float) -> PlantSample:
        """Apply ``fuel_cmd`` (g/s, absolute) over one period; return the sample at k + 1."""
        self._run.beta[0] = self.beta
        self._run.valve_stuck[0], self._run.valve_rate[0] = self.valve_stuck, self.valve_rate
        self._cmd[0] = fuel_cmd
        self._run.step(self._cmd)
        self.k += 1
        return self._sample()

    def _sample(self) -> PlantSample:
        run = self._run
        return PlantSample(
            k=self.k,
            y_meas=run.y_meas[0],
            x_true=run.x_true[0],
            beta=self.beta,
            bias=self.bias,
            fuel_applied=float(run.fuel_applied[0]),
            fuel_effective=float(run.fuel_effective[0]),
        )
