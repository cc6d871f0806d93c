"""Plant core on the component-level model (CLM, :mod:`plant_sim.clm`): the engine as a
nonlinear gas path instead of the ECU's linear design model. Pure step object (no I/O, no clock).

Per sample k, given the fuel command u[k] (absolute, g/s), the same order as the linear
:class:`~plant_sim.core.PlantCore`:

1. actuator: clip u to the fuel limits and slew-limit it against the last applied value, then
   the valve faults (stuck, rate-limited; :mod:`plant_sim.hardware`);
2. fault (paper Eq. 18), fuel system and fuel-path gain: the burner receives b u_b, where u_b
   is the effective valve fuel (1 - beta) u through the fuel system's transport delay and
   first-order lag (the interval's mean: the loss is the metering valve's, upstream of the
   lines and manifold the lag stands for, so a loss and its clear reach the burner through
   the lag), b the plant's ``b_scale`` (a metering gain unlike the ECU's design
   model; 1 by default), drifting by ``b_drift_per_s`` per second if given (b = b_scale +
   drift t: a slow change of the fuel path); the components' health (``health``, drifting by
   ``health_drift_per_h``) scales the CLM's map scalars (:meth:`~plant_sim.clm.
   ComponentLevelModel.set_health`);
3. dynamics: one CLM step over Ts (gas path solved by Newton, rotor integrated; paper Sec.
   2.1-2.2), then process noise: the rotor speed receives w_N ~ N(0, (process_std RPM0)^2)
   in its state (so it is carried on, as the linear model's slow mode carries it) and the
   gas-path states white noise of the same relative size (the linear model's gas-path modes
   forget theirs within one step too);
4. sensors: y[k+1] = s(x[k+1][RPM, P2, T2, P4, T4]) + bias y0 + v,
   v ~ N(0, diag(measurement_std y0)^2), s the sensors' own dynamics (``sensor_lags``); then
   the gain, stuck and extra-noise faults.

Noise and biases are fractions of the *paper's* nominal values (``engine.toml`` x0, y0), as for
the linear plant, so a 2 % bias is the same number of hPa whatever the truth model. The plant
starts trimmed (steady state) at ``rpm0``, the scenario's first reference value.
Surge, flameout, overspeed and a gas path that did not converge are flags of the sample, never
an exception: the CLM holds its last good gas path and keeps the state finite.

A flameout extinguishes (issue 25 item 4): once a converged step ends with the burner outside
its stability limits (fuel-air ratio below ``burner.lean_far`` or above ``rich_far``, or its
efficiency below ``eta_flameout``), the combustor is out -- ``lit`` False, the flag FLAMEOUT set
on every later sample -- and the fuel that still reaches it releases no heat: the CLM is stepped
with zero burner fuel (it solves the unlit gas path; the rotor runs down on the compressor's
drag). Relight rule: none. A relight needs the igniters and a start sequence that neither
the plant nor the ECU models, so the engine stays out until the plant is reset (a new run or a
restarted plant process); docs/plant.md "Flameout".
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from plant_sim.clm import HEALTH_PARAMS, ClmOutputs, ComponentLevelModel
from plant_sim.core import Array, EngineFlags, PlantBase, PlantSample
from plant_sim.hardware import FuelSystem, SensorChain
from turbojet_shared.model import SENSORS, TS, FuelLimits

__all__ = ["SENSOR_STATES", "ClmPlantCore"]

#: state index of each sensor (y = [RPM, P2, T2, P4, T4] = states 1, 2, 3, 6, 7; paper Eq. 12)
SENSOR_STATES = np.array([0, 1, 2, 5, 6])


def engine_flags(out: ClmOutputs) -> EngineFlags:
    f = EngineFlags.NONE
    if out.surge:
        f |= EngineFlags.SURGE
    if out.flameout:
        f |= EngineFlags.FLAMEOUT
    if out.overspeed:
        f |= EngineFlags.OVERSPEED
    if not out.converged:
        f |= EngineFlags.SOLVER_FAIL
    return f


@dataclass(kw_only=True)
class ClmPlantCore(PlantBase):
    """The CLM as the plant's truth, with noise, faults and the fuel actuator's limits.

    Parameters
    ----------
    clm:
        The component-level model.
    rng:
        Seeded generator for process and measurement noise.
    fuel:
        The fuel actuator's limits (``engine.toml [fuel]``, as the linear plant's).
    x_nominal:
        The paper's operating point (engine.toml x0): the scale of noise and biases.
    rpm0:
        Speed at which the plant starts trimmed.
    b_scale:
        Fuel-path gain of this plant (1: as designed).
    b_drift_per_s:
        Change of that gain per second (0: constant).
    health, health_drift_per_h:
        Component health (fractional map scalars: etac, flowc, etat, flowt; 0: as calibrated)
        and its change per hour of run time.
    fuel_lag_s, fuel_delay_s, sensor_lags:
        The fuel system's lag and delay, the sensors' time constants (p,) (0: none).
    """

    clm: ComponentLevelModel
    rng: np.random.Generator
    fuel: FuelLimits
    x_nominal: Array
    rpm0: float = 27000.0
    b_scale: float = 1.0
    b_drift_per_s: float = 0.0
    health: dict[str, float] = dataclasses.field(default_factory=dict)
    health_drift_per_h: dict[str, float] = dataclasses.field(default_factory=dict)
    fuel_lag_s: float = 0.0
    fuel_delay_s: float = 0.0
    sensor_lags: Sequence[float] | None = None
    process_std: float = 0.0004
    measurement_std: float = 0.0004
    ts: float = TS

    def __post_init__(self) -> None:
        if not (math.isfinite(self.b_scale) and self.b_scale > 0.0):
            raise ValueError(f"b_scale must be a finite number > 0, got {self.b_scale}")
        for name in (*self.health, *self.health_drift_per_h):
            if name not in HEALTH_PARAMS:
                raise ValueError(f"unknown health parameter {name!r} (one of "
                                 f"{', '.join(HEALTH_PARAMS)})")
        self._wear = any(self.health.values()) or any(self.health_drift_per_h.values())
        self._drifting = any(self.health_drift_per_h.values())
        self._set_health(0.0)
        self._state0, fuel0, self._out0 = self.clm.trim(self.rpm0)
        #: the valve position that holds the trim: b u = fuel at the burner
        self.u_trim = fuel0 / self.b_scale
        if not self.fuel.min <= self.u_trim <= self.fuel.max:
            raise ValueError(
                f"the engine needs {self.u_trim:.1f} g/s at {self.rpm0:g} rpm (b_scale "
                f"{self.b_scale:g}), outside the fuel limits [{self.fuel.min:g}, {self.fuel.max:g}]")
        y0 = self.x_nominal[SENSOR_STATES]
        self._w_std = self.process_std * np.abs(self.x_nominal)
        self._v_std = self.measurement_std * np.abs(y0)
        self._y0 = y0
        self._y = np.empty(len(SENSORS))
        self._x = np.empty(len(self.x_nominal))
        self._noise_w = np.empty(len(self.x_nominal))
        self._noise_v = np.empty(len(SENSORS))
        self._state = self._state0
        self._u_applied = self.u_trim
        self._u_eff = fuel0
        self.fuel_system = FuelSystem(1, self.ts, self.fuel_lag_s, self.fuel_delay_s)
        self.sensors = SensorChain(1, self.ts, [0.0] * len(SENSORS) if self.sensor_lags is None
                                   else self.sensor_lags)
        self._one = np.empty(1)
        self._y2 = self._y.reshape(1, -1)
        #: the combustor burns (False after a flameout, until :meth:`reset`; module docstring)
        self.lit = True

    def _set_health(self, t: float) -> None:
        """The components' health at run time ``t`` (s) into the CLM."""
        if not self._wear and t > 0.0:
            return
        h = {name: self.health.get(name, 0.0) + self.health_drift_per_h.get(name, 0.0) * t / 3600.0
             for name in HEALTH_PARAMS}
        self.clm.set_health(**h)

    def limit(self, fuel_cmd: float) -> float:
        """Actuator limits: range clip, then slew against the last applied fuel (a non-finite
        command holds the last applied fuel): the same limits as the linear plant's
        (:meth:`~turbojet_shared.model.FuelLimits.clamp`)."""
        if not math.isfinite(fuel_cmd):
            return self._u_applied
        u = self.fuel.clamp(fuel_cmd, self._u_applied, self.ts)
        if self.valve_stuck:
            return self._u_applied
        if self.valve_rate < math.inf:
            step = self.valve_rate * self.ts
            u = min(max(u, self._u_applied - step), self._u_applied + step)
        return u

    def path_gain(self) -> float:
        """The fuel-path gain over the interval starting at sample k (never below 0.05)."""
        return max(self.b_scale + self.b_drift_per_s * self.k * self.ts, 0.05)

    def reset(self) -> PlantSample:
        """Start trimmed at ``rpm0``; return the sample at k = 0."""
        self.k = 0
        self._set_health(0.0)
        self._state = self._state0
        self._u_applied = self.u_trim
        self._u_eff = self.u_trim * self.b_scale
        self.fuel_system.reset(self.u_trim)
        self.sensors.reset()
        self.lit = True
        return self._measure(self._out0, self._out0.x)

    def resume(self, k0: int, rpm: float, beta: float = 0.0) -> PlantSample:
        """Start trimmed at ``rpm`` at sample ``k0`` with the loss ``beta`` in force and the
        health and fuel-path gain of that time (a restarted plant process resuming a run):
        the valve at the trim's burner fuel / (b (1 - beta)), within the fuel limits (else
        ValueError); return the sample at k0."""
        self.k = int(k0)
        self._set_health(self.k * self.ts)
        state, fuel, out = self.clm.trim(rpm)
        b = self.path_gain()
        keep = 1.0 - float(beta)
        valve = fuel / (b * keep) if keep > 0.0 else math.inf
        if not self.fuel.min <= valve <= self.fuel.max:
            raise ValueError(
                f"the engine needs {valve:.1f} g/s at {rpm:g} rpm (path gain {b:g}, loss "
                f"{beta:g}), outside the fuel limits [{self.fuel.min:g}, {self.fuel.max:g}]")
        self.beta = float(beta)
        self._state = state
        self._u_applied = valve
        self._u_eff = fuel
        self.fuel_system.reset(valve * keep)
        self.sensors.reset()
        self.lit = True
        return self._measure(out, out.x)

    def step(self, fuel_cmd: float) -> PlantSample:
        """Apply ``fuel_cmd`` (g/s, absolute) over one period; return the sample at k + 1."""
        u = self.limit(float(fuel_cmd))
        self._u_applied = u
        u *= 1.0 - self.beta  # the loss is the valve's (Eq. 18), upstream of the fuel lines
        if self.fuel_system.active:
            self._one[0] = u
            u = float(self.fuel_system.step(self._one)[0])
        self._u_eff = self.path_gain() * u
        if self._drifting:
            self._set_health(self.k * self.ts)
        # an extinguished combustor releases no heat from the fuel that still reaches it
        state, out = self.clm.step(self._state, self._u_eff if self.lit else 0.0, self.ts)
        if self.lit and out.flameout and out.converged:
            self.lit = False  # blown out: stays out (no relight, module docstring)
        out.flameout = out.flameout or not self.lit
        self.rng.standard_normal(out=self._noise_w)
        self._noise_w *= self._w_std
        # the rotor carries its noise on; the gas path's is white (see the module docstring)
        self._state = dataclasses.replace(state, rpm=max(state.rpm + self._noise_w[0], 0.0))
        np.add(out.x, self._noise_w, out=self._x)
        self._x[0] = self._state.rpm
        self.k += 1
        return self._measure(out, self._x)

    def _faulty(self) -> bool:
        return bool(np.count_nonzero(self.gain) or np.count_nonzero(self.noise)
                    or np.count_nonzero(self.stuck) or self.sensors.stuck_before)

    def _measure(self, out: ClmOutputs, x: Array) -> PlantSample:
        np.take(x, SENSOR_STATES, out=self._y)
        self.sensors.lag(self._y2)
        y_abs = self._y2.copy() if self._faulty() else None
        self._y += self._y0 * self.bias
        self.rng.standard_normal(out=self._noise_v)
        draws = self._noise_v.copy() if y_abs is not None else None
        self._noise_v *= self._v_std
        self._y += self._noise_v
        if y_abs is not None:
            self.sensors.faults(self._y2, self.gain[None], self.stuck[None], self.noise[None],
                                y_abs, draws[None], self._v_std[None], self._y0[None])
        if x is not self._x:
            self._x[:] = x
        return PlantSample(
            k=self.k,
            y_meas=self._y,
            x_true=self._x,
            beta=self.beta,
            bias=self.bias,
            fuel_applied=self._u_applied,
            fuel_effective=self._u_eff,
            surge_margin=float(out.surge_margin),
            thrust_n=float(out.thrust_N),
            flags=engine_flags(out),
        )
