"""Engine protection: the FADEC's limit loops and min-max selection (issue 10).

The standard layout (NASA C-MAPSS40k's controller, Csank et al.): the speed controller asks for
a fuel flow; acceleration and deceleration schedules and limit regulators bound it, and a
min-max selection picks what reaches the valve::

    u = max(decel, min(demand, accel, overspeed, T4))      then the metering range and slew

with one exception of ours: where the ceiling falls below the decel floor while T4 is above its
steady limit or the overspeed regulator holds it, the ceiling wins (the engine's integrity
before the flameout margin; see ``bounds``).

Here the bounds are handed *to* the speed controller (:meth:`Protection.bounds`), which clamps
its command between them and freezes its integrator when the clamp holds it -- so the anti-windup
is the selection's, whichever loop has the fuel. Per tick, all as fuel at the burner, divided by
the effectiveness (1 - beta) the ECU believes in, so that protection never blocks an
accommodation of a confirmed loss:

* **accel**: the fuel at which the quasi-steady surge margin K_p (paper Eq. 1) falls to
  ``surge_margin_min`` or T4 reaches ``t4_max`` at the estimated speed (from the CLM's table);
* **decel**: the fuel at which the fuel-air ratio falls to ``lean_far_margin`` x the lean
  flameout limit;
* **overspeed**: u_ss(N) + ``overspeed_gain`` (rpm_setpoint - N) (proportional regulator: the
  steady fuel of the present speed at its setpoint -- 1 % below the limit -- more below, less
  above);
* **T4**: a one-step regulator on the measured EGT. At a given speed T4 is close to linear in
  the burner fuel, T4 = T4_0(N) + s(N) u_b (the table), so the valve command that brings T4 back
  to the limit is u_prev (T4_max - T4_0) / (T4 - T4_0), whatever the effectiveness;
* **accommodation cap** (limits.toml ``[accommodation]``; docs/ftc.md "Accommodation cap"):
  were the loss the ECU accommodates to vanish in one sample, the burner would get the valve
  command times the *healthy* effectiveness -- so the command never exceeds clear(N) /
  healthy, clear(N) the burner fuel at which the quasi-steady T4 reaches the transient
  allowance less ``t4_margin_degC`` (less, too, what the measured T4 shows the engine running
  hotter than the table: wear) or K_p falls to ``surge_margin``, whichever is less (the *clear
  schedule*, from the CLM's table as accel is). Floor (:meth:`Protection.floor`): the fuel that
  holds :attr:`Protection.idle_rpm` (the table's lowest speed + 1 000 rpm) at the believed
  effectiveness, a regulator towards it below: a loss beyond the cap is not fully accommodated
  -- the engine runs slower (SATURATED with the achievable speed, :meth:`Protection.achievable`)
  -- but it is held at idle, not run out of its table. On a plant whose burner gets the valve's
  fuel within the sample, a loss beyond what idle can hold safely (~32 %: clear / u_ss = 1.47
  there) has no safe operating point and a clear at idle exceeds the allowance; through a fuel
  system's lag (the loss at the valve, before it) up to 50 % clears safely from idle, 70 % does
  not -- the valve's slew cannot close it in time (docs/ftc.md "Accommodation cap");
* **metering**: engine.toml's [fuel] range (the controller applies the slew).

The effectiveness the schedules divide by is the larger of the one the ECU believes and the one
the measured T4 shows (u_b = (T4 - T4_0) / s against the valve command): when a loss clears the
fuel at the burner jumps before the FD has seen it, and the schedules must hold at once.

Which bound holds the command is the tick's ``limiter``: 0 speed (none), 1 accel, 2 decel,
3 overspeed, 4 T4, 5 metering max, 6 metering min, 7 the accommodation cap. Pure: no I/O, no
clock.
"""

from __future__ import annotations

import enum
import math
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from turbojet_shared.envelope import QuasiSteadyTable
from turbojet_shared.model import DiscreteModel, FuelLimits, ModelError

__all__ = ["Limiter", "Limits", "LinearProtection", "Protection", "default_limits_path",
           "load_limits"]


class Limiter(enum.IntEnum):
    """Which loop has the fuel (trace ``limiter``)."""

    SPEED = 0
    ACCEL = 1
    DECEL = 2
    OVERSPEED = 3
    T4 = 4
    METERING_MAX = 5
    METERING_MIN = 6
    ACCOMMODATION = 7


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SpeedLimits(_Strict):
    rpm_max: float = Field(gt=0.0, description="steady (maximum continuous) speed limit")
    rpm_transient: float = Field(gt=0.0, description="transient allowance: the speed a "
                                 "transient may reach, for at most rpm_transient_s")
    rpm_transient_s: float = Field(gt=0.0, description="longest excursion above rpm_max")
    rpm_setpoint: float = Field(gt=0.0)
    overspeed_gain: float = Field(gt=0.0)

    @model_validator(mode="after")
    def _ordered(self) -> SpeedLimits:
        if not self.rpm_setpoint < self.rpm_max < self.rpm_transient:
            raise ValueError(f"speed limits must be ordered rpm_setpoint < rpm_max < "
                             f"rpm_transient (got {self.rpm_setpoint}, {self.rpm_max}, "
                             f"{self.rpm_transient})")
        return self


class TemperatureLimits(_Strict):
    t4_max_degC: float = Field(gt=0.0, description="steady (maximum continuous) EGT limit")
    t4_transient_degC: float = Field(gt=0.0, description="transient allowance: the EGT a "
                                     "transient may reach, for at most t4_transient_s")
    t4_transient_s: float = Field(gt=0.0, description="longest excursion above t4_max_degC")
    t4_gain: float = Field(gt=0.0, le=1.0)

    @model_validator(mode="after")
    def _ordered(self) -> TemperatureLimits:
        if not self.t4_max_degC < self.t4_transient_degC:
            raise ValueError(f"t4_transient_degC ({self.t4_transient_degC}) must be above the "
                             f"steady limit t4_max_degC ({self.t4_max_degC})")
        return self


class Schedules(_Strict):
    surge_margin_min: float = Field(gt=1.0)
    lean_far_margin: float = Field(ge=1.0)
    lean_far: float = Field(gt=0.0)


class AccommodationLimits(_Strict):
    """The accommodation cap (module docstring): what a loss that vanishes now may leave."""

    enabled: bool | None = Field(default=None, description="None: on where the design has the "
                                 "quasi-steady table (envelope), off in the paper's design; "
                                 "true there is refused (the cap needs the table)")
    t4_margin_degC: float = Field(ge=0.0, description="the clear schedule keeps the "
                                  "quasi-steady T4 this far below t4_transient_degC")
    surge_margin: float = Field(gt=1.0, description="... and K_p at least this (surge at 1)")


class Limits(_Strict):
    """``turbojet_shared/data/limits.toml``."""

    speed: SpeedLimits
    temperature: TemperatureLimits
    schedules: Schedules
    accommodation: AccommodationLimits

    def summary(self) -> dict[str, float]:
        """The limits a run is judged against (metrics.json ``protection.limits``): the steady
        limits, the transient allowances and their durations; the surge margin has none."""
        sp, te = self.speed, self.temperature
        return {"rpm_max": sp.rpm_max, "rpm_transient": sp.rpm_transient,
                "rpm_transient_s": sp.rpm_transient_s,
                "t4_max_degC": te.t4_max_degC, "t4_transient_degC": te.t4_transient_degC,
                "t4_transient_s": te.t4_transient_s,
                "surge_margin_min": 1.0, "surge_margin_schedule": self.schedules.surge_margin_min}


def default_limits_path() -> Path:
    return Path(str(resources.files("turbojet_shared") / "data" / "limits.toml"))


def load_limits(path: str | Path | None = None) -> Limits:
    p = Path(path) if path is not None else default_limits_path()
    try:
        return Limits.model_validate(tomllib.loads(p.read_text(encoding="utf-8")))
    except FileNotFoundError:
        raise ModelError(f"limits file {p} does not exist") from None
    except (tomllib.TOMLDecodeError, ValidationError) as exc:
        raise ModelError(f"invalid limits file {p}: {exc}") from None


def _crossing(ratios: np.ndarray, values: np.ndarray, level: float) -> float:
    """The fuel ratio at which ``values`` (rising with the ratio; made monotone) reaches
    ``level``, linear in between; the table's end where it never does."""
    v = np.maximum.accumulate(values)
    return float(np.interp(level, v, ratios))


def _top_speed(rpm: np.ndarray, margin: np.ndarray) -> float:
    """The largest speed of the grid ``rpm`` at which ``margin`` (>= 0 allowed) is still >= 0,
    linear between grid points; the grid's ends when it never or always is."""
    ok = np.flatnonzero(margin >= 0.0)
    if not ok.size:
        return float(rpm[0])
    if ok[-1] == margin.size - 1:
        return float(rpm[-1])
    i = int(ok[-1])  # margin crosses zero between i and i + 1
    f = margin[i] / (margin[i] - margin[i + 1])
    return float(rpm[i] + f * (rpm[i + 1] - rpm[i]))


def _reachable_top(rpm: np.ndarray, margin: np.ndarray, start: float) -> float:
    """The highest speed reachable from ``start`` through speeds whose ``margin`` is >= 0, linear
    between grid points; where the margin at ``start`` is < 0, the highest speed below it whose
    margin is >= 0 (the speed the engine falls to); the grid's ends where there is none."""
    s = min(max(start, float(rpm[0])), float(rpm[-1]))
    m0 = float(np.interp(s, rpm, margin))
    if m0 >= 0.0:
        j = np.flatnonzero((rpm > s) & (margin < 0.0))
        if not j.size:
            return float(rpm[-1])
        k = int(j[0])
        r_lo, m_lo = (float(rpm[k - 1]), float(margin[k - 1])) if rpm[k - 1] > s else (s, m0)
        return r_lo + m_lo / (m_lo - float(margin[k])) * (float(rpm[k]) - r_lo)
    j = np.flatnonzero((rpm < s) & (margin >= 0.0))
    if not j.size:
        return float(rpm[0])
    k = int(j[-1])
    r_hi, m_hi = (float(rpm[k + 1]), float(margin[k + 1])) if rpm[k + 1] < s else (s, m0)
    return float(rpm[k]) + float(margin[k]) / (float(margin[k]) - m_hi) * (r_hi - float(rpm[k]))


class Protection:
    """Fuel bounds per tick from the schedules and limit regulators (see module docstring)."""

    #: the cap's floor holds this far above the table's lowest speed (:attr:`idle_rpm`)
    IDLE_MARGIN_RPM = 1000.0
    #: the share of the new sample in :attr:`hot` per tick (a time constant of 0.5 s: wear is
    #: slow, the T4 sensor's noise is not)
    HOT_GAIN = 0.02

    def __init__(self, limits: Limits, table: QuasiSteadyTable, fuel: FuelLimits) -> None:
        self.limits, self.table, self.fuel = limits, table, fuel
        sc, t4max = limits.schedules, limits.temperature.t4_max_degC
        am = limits.accommodation
        t4_clear = limits.temperature.t4_transient_degC - am.t4_margin_degC
        acc, dec, t40, slope, clr_surge = [], [], [], [], []
        q = table.ratio
        for i in range(len(table.rpm)):
            r_surge = _crossing(q, -table.surge_margin[i], -sc.surge_margin_min)
            r_t4 = _crossing(q, table.gas[i, :, 5], t4max)
            r_lean = _crossing(q, table.fuel_air_ratio[i], sc.lean_far * sc.lean_far_margin)
            acc.append(min(r_surge, r_t4) * table.u_ss[i])
            dec.append(r_lean * table.u_ss[i])
            clr_surge.append(_crossing(q, -table.surge_margin[i], -am.surge_margin))
            # T4 ~ T4_0 + s u_b at this speed: a least-squares line over the table's ratios
            s_i, t0_i = np.polyfit(q * table.u_ss[i], table.gas[i, :, 5], 1)
            slope.append(max(s_i, 0.5))  # degC per g/s (>= 0.5: never divide by ~0)
            t40.append(t0_i)
        self.accel = np.array(acc)  # burner fuel, g/s, at table.rpm
        self.decel = np.array(dec)
        # the clear schedule's pieces: per grid speed the fuel ratio of the K_p bound, and T4
        # over the ratios made monotone (its T4 bound is found at a level that moves, cap())
        self._t4_clear = t4_clear
        self._clear_surge = np.array(clr_surge)
        self._t4_rows = np.maximum.accumulate(table.gas[:, :, 5], axis=1)
        self._gas = np.zeros(table.gas.shape[-1])
        #: the clear schedule of the table's engine (burner fuel, g/s, at table.rpm)
        self.clear = np.array([self._clear_at(i, t4_clear) for i in range(len(table.rpm))])
        self.capped = am.enabled is not False
        #: the top of the steady envelope: the fastest speed whose steady fuel the accel
        #: schedule still allows (steady T4 at its limit or K_p at its margin beyond it)
        self.top_rpm = _top_speed(table.rpm, self.accel - table.u_ss)
        self._t4_0 = np.array(t40)
        self._t4_s = np.array(slope)
        #: the cap's floor holds IDLE_MARGIN_RPM above the table's lowest speed (at the edge
        #: itself, a few % error in the believed effectiveness ran the engine out of the table,
        #: where the estimates it is held by mean nothing), by a regulator (floor())
        self.idle_rpm = float(table.rpm[0]) + self.IDLE_MARGIN_RPM
        self._idle_fuel = table.steady_fuel(self.idle_rpm)
        self._floor_grid = np.array([self.floor(n) for n in table.rpm])  # at table.rpm
        self._start_selection()

    def _start_selection(self) -> None:
        """The min-max selection before its first tick: the metering range, the speed loop."""
        #: degC the engine runs hotter than the table at the same burner fuel (low-passed)
        self.hot = 0.0
        self.limiter = Limiter.SPEED
        self.lo, self.hi = self.fuel.min, self.fuel.max
        self._lo_which = Limiter.METERING_MIN
        self._hi_which = Limiter.METERING_MAX

    def steady_fuel(self, rpm: float) -> float:
        """The burner fuel that holds ``rpm`` steady (g/s)."""
        return self.table.steady_fuel(rpm)

    def _t4_line(self, rpm: float, t4: float, u_prev: float) -> tuple[float, float]:
        """T4 ~ T4_0 + s u_b at this speed: (T4_0, s) from the table."""
        g = self.table.rpm
        return float(np.interp(rpm, g, self._t4_0)), float(np.interp(rpm, g, self._t4_s))

    def _seen(self, t4: float, u_prev: float, t4_0: float, s: float, believed: float) -> float:
        """The effectiveness the measured T4 shows (the believed one without a T4)."""
        if np.isfinite(t4) and u_prev > 1e-6:
            return min(max((t4 - t4_0) / s / u_prev, 0.05), 1.5)
        return believed

    def schedule(self, rpm: float) -> tuple[float, float]:
        """(decel, accel) burner-fuel schedules at ``rpm`` (g/s)."""
        g = self.table.rpm
        return float(np.interp(rpm, g, self.decel)), float(np.interp(rpm, g, self.accel))

    def _clear_at(self, i: int, level: float) -> float:
        """The clear schedule at grid speed ``i`` for a T4 bound at ``level``: burner g/s."""
        r_t4 = float(np.interp(level, self._t4_rows[i], self.table.ratio))
        return min(r_t4, float(self._clear_surge[i])) * float(self.table.u_ss[i])

    def floor(self, rpm: float) -> float:
        """The burner fuel the cap never goes below: the steady fuel of :attr:`idle_rpm` and,
        below it, a proportional regulator towards it, u_ss(N) + overspeed_gain (idle - N)
        (the overspeed regulator's form and gain, mirrored): an engine that needs more fuel
        than the table says (wear) settles a few hundred rpm below idle, not out of the table."""
        u = self._idle_fuel
        if rpm < self.idle_rpm:
            u = max(u, self.table.steady_fuel(rpm)
                    + self.limits.speed.overspeed_gain * (self.idle_rpm - rpm))
        return u

    def cap(self, rpm: float, effectiveness: float, healthy: float = 1.0,
            hot: float = 0.0) -> float:
        """The accommodation cap at the valve (g/s; module docstring): clear(N) / ``healthy``,
        not below the floor (:meth:`floor`) at ``effectiveness``. ``healthy``: the
        effectiveness were the loss to vanish; ``hot``: how much hotter than the table the
        engine runs at the same fuel (degC, >= 0; :attr:`hot`), by which the clear schedule's
        T4 bound comes down."""
        level = self._t4_clear - max(float(hot), 0.0)
        g_b = max(float(effectiveness), 0.05)
        g = self.table.rpm
        r = min(max(float(rpm), float(g[0])), float(g[-1]))
        i = min(int(np.searchsorted(g, r, side="right")) - 1, len(g) - 2)
        w = (r - g[i]) / (g[i + 1] - g[i])
        clear = (1.0 - w) * self._clear_at(i, level) + w * self._clear_at(i + 1, level)
        return max(clear / max(float(healthy), 0.05), self.floor(rpm) / g_b)

    def bounds(self, rpm: float, t4: float, u_prev: float, effectiveness: float,
               healthy: float = 1.0) -> tuple[float, float]:
        """The command bounds (lo, hi) for this tick, g/s at the valve.

        ``rpm``: estimated speed; ``t4``: measured (or reconstructed) T4; ``u_prev``: last
        tick's valve command; ``effectiveness``: 1 - beta the ECU believes in; ``healthy``:
        the one it would be were the loss to vanish (:meth:`ecu.core.EcuCore._healthy`)."""
        lim = self.limits
        t4_0, s = self._t4_line(rpm, t4, u_prev)
        g_believed = max(float(effectiveness), 0.05)
        g_seen = self._seen(t4, u_prev, t4_0, s, g_believed)
        g_hi, g_lo = max(g_believed, g_seen), min(g_believed, g_seen)
        dec, acc = self.schedule(rpm)
        os_ = (self.steady_fuel(rpm)
               + lim.speed.overspeed_gain * (lim.speed.rpm_setpoint - rpm))
        hi_b, which = acc, Limiter.ACCEL
        if os_ < hi_b:
            hi_b, which = os_, Limiter.OVERSPEED
        hi = hi_b / g_hi
        # safe were the loss to clear now (but never below what holds idle); a worn engine is
        # 30-100 degC hotter than the table at the same fuel, more than the margin: what the
        # measured T4 shows over the table's at the believed burner fuel, low-passed (HOT_GAIN)
        if self.capped and np.isfinite(t4) and u_prev > 1e-6:
            modelled = float(self.table.gas_path(rpm, g_believed * u_prev, self._gas)[5])
            self.hot += self.HOT_GAIN * (max(float(t4) - modelled, 0.0) - self.hot)
        if self.capped:
            cap = self.cap(rpm, g_believed, healthy, self.hot)
            if hi > cap:
                hi, which = cap, Limiter.ACCOMMODATION
        t4max = lim.temperature.t4_max_degC
        if np.isfinite(t4) and t4 > t4max and t4 > t4_0 + 1.0:
            t4b = u_prev * (1.0 - lim.temperature.t4_gain * (t4 - t4max) / (t4 - t4_0))
            if t4b < hi:
                hi, which = t4b, Limiter.T4
        lo, lo_which = dec / g_lo, Limiter.DECEL
        if hi > self.fuel.max:
            hi, which = self.fuel.max, Limiter.METERING_MAX
        if lo < self.fuel.min:
            lo, lo_which = self.fuel.min, Limiter.METERING_MIN
        t4_over = bool(np.isfinite(t4) and t4 > t4max)
        if hi < lo and (t4_over or which is Limiter.OVERSPEED):
            # the engine's integrity before the flameout floor: a T4 above its limit is no
            # lean burner, and a rotor past its overspeed setpoint is cut even at the risk of a
            # blow-out (the floor divides by the believed effectiveness, which an estimate gone
            # wrong can make tiny: measured, 250 g/s held at 34 500 rpm)
            lo, lo_which = max(hi, self.fuel.min), which
        hi = max(hi, lo)
        self.lo, self.hi = lo, hi
        self._lo_which, self._hi_which = lo_which, which
        return lo, hi

    def achievable(self, effectiveness: float, healthy: float = 1.0,
                   rpm_now: float | None = None) -> float:
        """The fastest speed the fuel can hold at ``effectiveness`` (1 - beta): where
        effectiveness x min(metering max, the cap at N (:meth:`cap`, ``healthy``)) >= u_ss(N),
        the highest such N the engine can get to from ``rpm_now`` (through speeds that hold;
        where ``rpm_now`` itself does not, the highest below it, where the engine will fall;
        None: the highest anywhere), and never above the top of the steady envelope
        (:attr:`top_rpm`: the steady EGT limit) or the overspeed limit. (Capped, a loss of
        34-35 % holds 19-22 000 rpm but not 17 500-18 500: from below it cannot climb there.)
        The table is the healthy engine's: a worn one reaches its EGT limit sooner, which the
        core sees as a limit loop holding the speed short (:meth:`ecu.core.EcuCore._authority`)."""
        t = self.table
        g = max(float(effectiveness), 0.05)
        g_h = max(float(healthy), 0.05)
        valve = np.full(t.u_ss.shape, self.fuel.max)
        if self.capped:
            np.minimum(valve, np.maximum(self.clear / g_h, self._floor_grid / g), out=valve)
        margin = g * valve - t.u_ss  # burner fuel to spare at each speed of the table
        top = (_top_speed(t.rpm, margin) if rpm_now is None
               else _reachable_top(t.rpm, margin, float(rpm_now)))
        return min(top, self.top_rpm, self.limits.speed.rpm_max)

    def judge(self, demand: float, command: float) -> Limiter:
        """Which loop had the fuel: the demand if it passed, else the bound that held it."""
        if command < demand - 1e-9 and command >= self.hi - 1e-9:
            self.limiter = self._hi_which
        elif command > demand + 1e-9 and command <= self.lo + 1e-9:
            self.limiter = self._lo_which
        else:
            self.limiter = Limiter.SPEED
        return self.limiter


class LinearProtection(Protection):
    """The limit loops of a design without the CLM's quasi-steady table (the paper's one linear
    model): the overspeed regulator and the T4 regulator on the measured values, and the
    metering range -- no acceleration or deceleration schedule (there is no surge or flameout
    model to schedule from) and no accommodation cap (it needs the table's T4 and K_p).

    The steady fuel of a speed is the model's DC line, u_ss(N) = u0 + (N - N0) / G_N; the T4
    regulator is the table's in the same form through the model's DC slope G_T4 = dT4/du,
    u = u_prev - LINEAR_T4_SHARE t4_gain (T4 - T4_max) / G_T4 (T4 - T4_0 = G_T4 u_prev /
    LINEAR_T4_SHARE). The effectiveness is the believed one (a linear T4 has no instantaneous
    relation to the burner fuel to see it by). A limits file with ``[accommodation] enabled =
    true`` is refused: the cap needs the table.
    """

    #: the share of the T4 regulator's correction taken per tick relative to the table's:
    #: the linear model's T4 follows the fuel through its gas-path modes over several ticks,
    #: not within the sample as the CLM's quasi-steady gas path does, so the one-step
    #: correction would overshoot and chatter against the speed loop
    LINEAR_T4_SHARE = 0.2

    def __init__(self, limits: Limits, model: DiscreteModel) -> None:
        if limits.accommodation.enabled:
            raise ModelError("[accommodation] enabled = true needs the envelope's quasi-steady "
                             "table (ecu_model 'envelope'); the paper's design has none: leave "
                             "it unset or false in the limits file")
        self.limits, self.table, self.fuel = limits, None, model.fuel
        dc = model.dc_gain()
        self._rpm0, self._u0 = float(model.y0[0]), float(model.u0)
        self._g_rpm = float(dc[0])  # rpm per g/s
        self._g_t4 = max(float(dc[4]), 0.5)  # degC per g/s (>= 0.5: never divide by ~0)
        if self._g_rpm <= 0.0:
            raise ModelError("LinearProtection: the design model's RPM DC gain must be > 0")
        self.accel = None
        self.decel = None
        self.capped = False
        self._idle_fuel = model.fuel.min
        self._start_selection()

    def steady_fuel(self, rpm: float) -> float:
        # the DC line, never below the metering minimum (it is a line far from N0)
        return max(self._u0 + (rpm - self._rpm0) / self._g_rpm, self.fuel.min)

    def _t4_line(self, rpm: float, t4: float, u_prev: float) -> tuple[float, float]:
        # the slope the regulator divides by: the DC slope / LINEAR_T4_SHARE (above)
        s = self._g_t4 / self.LINEAR_T4_SHARE
        return t4 - s * u_prev, s

    def _seen(self, t4: float, u_prev: float, t4_0: float, s: float, believed: float) -> float:
        return believed

    def schedule(self, rpm: float) -> tuple[float, float]:
        return 0.0, math.inf

    def achievable(self, effectiveness: float, healthy: float = 1.0,
                   rpm_now: float | None = None) -> float:
        g = max(float(effectiveness), 0.05)
        # no top of the steady envelope here: the DC lines put the EGT limit (28 818 rpm) ~300
        # rpm below where the T4 regulator holds the linear plant, so it would call a reachable
        # speed SATURATED; the core's held-by-a-limit-loop rule bounds it at the speed held
        n = self._rpm0 + self._g_rpm * (g * self.fuel.max - self._u0)
        return min(max(n, 0.0), self.limits.speed.rpm_max)
