"""PI baseline on RPM (paper Sec. 4.1) with anti-windup against the fuel limits.

    u[k] = u_i[k] + Kp e[k],          e = rpm_ref - rpm_meas
    u_i[k+1] = u_i[k] + Ki Ts e[k]    unless u is saturated and e pushes it further (clamping)

"Saturated" means outside this tick's admissible range: the fuel range intersected with the
slew window [u[k-1] - rate_max Ts, u[k-1] + rate_max Ts], so the integrator does not wind up
while the command is slew-limited either.

The paper's gains, Kp = 8.0e-6 and Ki = 2.0e-5, act on a fuel command in kg/s; our fuel is in
g/s, so the defaults are 8.0e-3 g/s per rpm and 2.0e-2 g/s per (rpm s) (docs/ftc.md).
The integrator starts at the operating-point fuel u0, so the loop starts bumpless.
"""

from __future__ import annotations

from dataclasses import dataclass

from turbojet_shared.model import FuelLimits

__all__ = ["PIController"]


@dataclass
class PIController:
    """RPM PI controller with integrator clamping at the fuel range and the slew window."""

    kp: float
    ki: float
    ts: float
    fuel: FuelLimits
    u0: float
    integral: float = 0.0
    last_u: float = 0.0
    saturated: bool = False
    demand: float = 0.0  # the command before the limits

    def __post_init__(self) -> None:
        self.reset()

    def reset(self, u: float | None = None) -> None:
        """Set the integrator so that the next command with zero error is ``u`` (default u0)."""
        self.integral = self.u0 if u is None else u
        self.last_u = self.integral
        self.saturated = False

    def update(self, rpm_ref: float, rpm_meas: float,
               bounds: tuple[float, float] | None = None) -> float:
        """One control step; returns the absolute fuel command in g/s (within the range and
        the protection's ``bounds`` (lo, hi), if given: the integrator is clamped against
        whichever holds the command)."""
        e = rpm_ref - rpm_meas
        u = self.integral + self.kp * e
        self.demand = u
        du_max = self.fuel.rate_max * self.ts
        lo = max(self.fuel.min, self.last_u - du_max)
        hi = min(self.fuel.max, self.last_u + du_max)
        if bounds is not None:
            lo = max(lo, min(bounds[0], hi))
            hi = min(hi, max(bounds[1], lo))
        sat_hi, sat_lo = u > hi, u < lo
        self.saturated = sat_hi or sat_lo
        if not ((sat_hi and e > 0.0) or (sat_lo and e < 0.0)):
            self.integral += self.ki * self.ts * e
            self.integral = min(max(self.integral, self.fuel.min), self.fuel.max)
        self.last_u = min(max(u, lo), hi)
        return self.last_u
