"""Known hardware dynamics as both sides model them: the fuel system between the metering
valve and the burner. The plant simulates it with the rig's true values (:mod:`plant_sim.
hardware`), the ECU's on-board model runs the same equations with the values it was given
(``EcuConfig.dynamics``). Pure, N runs along a leading axis.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["FuelSystem", "first_order_coefficient"]

Array = NDArray[np.float64]


def first_order_coefficient(ts: float, tau: float) -> float:
    """a = exp(-ts / tau) of a first-order lag sampled every ``ts`` (0 for tau = 0)."""
    return math.exp(-ts / tau) if tau > 0.0 else 0.0


def _segment(z: Array, v: Array, h: float, tau: float, mean: Array) -> None:
    """A first-order lag of time constant ``tau`` from state ``z`` under constant input ``v``
    for ``h`` seconds: ``z`` becomes the end state, ``mean`` += h x its mean over the segment."""
    if h <= 0.0:
        return
    if tau <= 0.0:
        z[:] = v
        mean += h * v
        return
    a = math.exp(-h / tau)
    d = z - v
    mean += h * v + tau * (1.0 - a) * d
    np.multiply(d, a, out=d)
    np.add(v, d, out=z)


class FuelSystem:
    """Transport delay ``delay_s`` then a first-order lag ``lag_s`` between the valve and the
    burner, for ``n`` runs sampled every ``ts``.

    :meth:`step` takes the valve position over [k, k+1) and returns the mean burner fuel over
    that interval: with the delay D = m Ts + r (0 <= r < Ts) the lag sees the valve position of
    interval k - m - 1 for the first r seconds and that of interval k - m for the rest.
    """

    def __init__(self, n: int, ts: float, lag_s: float = 0.0, delay_s: float = 0.0) -> None:
        if not (math.isfinite(lag_s) and lag_s >= 0.0):
            raise ValueError(f"fuel lag must be a finite time >= 0 s, got {lag_s}")
        if not (math.isfinite(delay_s) and delay_s >= 0.0):
            raise ValueError(f"fuel delay must be a finite time >= 0 s, got {delay_s}")
        self.n, self.ts, self.lag_s, self.delay_s = n, ts, float(lag_s), float(delay_s)
        self.active = lag_s > 0.0 or delay_s > 0.0
        m = math.floor(delay_s / ts + 1e-9)
        self._m, self._r = m, max(delay_s - m * ts, 0.0)
        if self._r < 1e-12:
            self._r = 0.0
        self._hist = np.zeros((m + 2, n))  # valve positions of intervals k, k-1, ..., k-m-1
        self._z = np.zeros(n)  # the lag's state (burner fuel) at the start of the interval
        self.mean = np.zeros(n)  # the burner fuel over the last interval (mean)

    def reset(self, u: Array | float) -> None:
        """Steady state at valve position ``u`` (every history slot and the lag)."""
        self._hist[:] = u
        self._z[:] = u
        self.mean[:] = u

    def free_response(self) -> tuple[float, float]:
        """(A_m, A_s): the mean over one interval and the end state of the lag from state 1
        under zero input (the lag's own decay; 0, 0 without a lag)."""
        if self.lag_s <= 0.0:
            return 0.0, 0.0
        a = math.exp(-self.ts / self.lag_s)
        return self.lag_s * (1.0 - a) / self.ts, a

    def zero_state_step(self, u: Array) -> tuple[Array, Array]:
        """The valve at ``u`` (N,) over [k, k+1), from a zero lag state: (B_m, B_s), the mean
        burner fuel over the interval and the lag's end state that the valve history alone
        brings (buffers). With :meth:`free_response` the lag is affine in its state z:
        mean = A_m z + B_m, z_next = A_s z + B_s -- the form a filter that carries z as a
        state needs (:class:`ecu.fd.actuator.ActuatorFD`)."""
        self._z[:] = 0.0
        mean = self.step(u)
        return mean, self._z

    def step(self, u: Array) -> Array:
        """The valve at ``u`` (N,) over [k, k+1); returns the mean burner fuel (a buffer)."""
        if not self.active:
            self.mean[:] = u
            return self.mean
        h = self._hist
        h[1:] = h[:-1]
        h[0] = u
        old, new = h[self._m + 1], h[self._m]
        acc = self.mean
        acc[:] = 0.0
        _segment(self._z, old, self._r, self.lag_s, acc)
        _segment(self._z, new, self.ts - self._r, self.lag_s, acc)
        acc /= self.ts
        return acc
