"""The ECU's design model tick by tick: fixed (the paper's) or scheduled over the envelope.

``paper``: one linear model (``engine.toml``, paper Eq. 13-16) at one operating point; the
filters work in deviations from it exactly as the paper's.

``envelope`` -- a hybrid Kalman filter in the manner of Kobayashi & Simon (NASA): an on-board
engine model (OBEM, :class:`~turbojet_shared.envelope.QuasiSteadyTable`, tabulated from the
component-level model) supplies the nominal prediction of every filter, and a bank of linear
models (:class:`~turbojet_shared.envelope.ModelBank`, the CLM's Jacobians at steady states)
supplies the filters' matrices, interpolated at the estimated speed. Per tick k:

1. the frame: operating point (x0, u0) and matrices (Phi, Gamma, D) of the bank at
   rho = the speed estimated at k-1 (continuous in rho: no bump at a change of grid cell);
2. each filter moves its deviation estimate into the new frame (x_dev += x0_old - x0_new);
3. each filter predicts x_dev[k] = Phi x_dev + Gamma du + d with the *offset*
   d = OBEM(x_abs[k-1], u_eff) - x0 - (Phi x_dev + Gamma du): the prediction is the
   nonlinear model's, the linear model carries the covariance, the gains and the fault
   signatures (paper Eq. 22-26, 41-47, 52-54, 59-62 unchanged in form);
4. the OBEM is the engine of the estimated component health h_hat (:meth:`set_health`, the
   tuners of Kobayashi & Simon, estimated by :class:`~ecu.fd.health.ComponentHealth`): its
   prediction moves by S h_hat + S2 h_hat^2 / 2 + sum X_ab h_a h_b, S, S2 and X the first,
   second and mixed derivatives of the quasi-steady state by health at the prediction's speed
   and fuel
   (``health.toml``; the rotor's rows times Ts: one step of the acceleration); ``H_state`` =
   S + S2 diag(h_hat) of the last prediction is its Jacobian, with which the actuator filter
   propagates the covariance of its health states.

Why this scheme (docs/fd.md, "Over the envelope"): the CLM's gas path is strongly nonlinear in
fuel at a given speed (20 g/s off the operating line: 5-10 sigma of sensor noise of linear
error; 50 g/s: 30-50 sigma), so a bank of linear models alone -- as in the multiple-model
filters of Pourbabaee, Meskin & Khorasani -- would see every fuel transient as a fault; their
model bank is for *which* model, ours is for *where*: one engine, one hypothesis set, the GLR
on top as in the paper. The OBEM is data, not the plant's code: the ECU never imports it.

Everything here is pure (no I/O after construction, no clock).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from turbojet_shared.envelope import HealthSensitivity, ModelBank, QuasiSteadyTable
from turbojet_shared.model import DiscreteModel, FuelLimits

__all__ = ["DesignSchedule"]

Array = NDArray[np.float64]


class DesignSchedule:
    """The design model in force this tick (the buffers are updated in place).

    Parameters
    ----------
    nominal:
        The paper's model: its ``y0`` is the scale of sensor faults and noise ("fraction of
        nominal") in both modes; in ``paper`` mode it is also the model.
    bank, table:
        ``envelope`` mode: the linear bank and the OBEM (both or neither).
    rpm0:
        Speed of the first frame (envelope).
    """

    def __init__(self, nominal: DiscreteModel, bank: ModelBank | None = None,
                 table: QuasiSteadyTable | None = None, rpm0: float | None = None,
                 health: HealthSensitivity | None = None) -> None:
        if (bank is None) != (table is None):
            raise ValueError("an envelope schedule needs both the model bank and the table")
        self.scheduled = bank is not None
        self.bank, self.table = bank, table
        self.nominal = nominal
        self.y_nom = nominal.y0.copy()  # scale of faults and noise
        self.ts = nominal.ts
        self.fuel: FuelLimits = nominal.fuel
        self.C = nominal.C
        self.sel = np.array([int(np.flatnonzero(row)[0]) for row in nominal.C])
        n, p = nominal.n, nominal.p
        self.n, self.p = n, p
        self.Phi = nominal.Phi.copy()
        self.Gamma = nominal.Gamma[:, 0].copy()
        self.D = nominal.D[:, 0].copy()
        self.x0 = nominal.x0.copy()
        self.u0 = float(nominal.u0)
        self.y0 = nominal.y0.copy()
        self.dx0 = np.zeros(n)  # x0_old - x0_new of the last update
        self.dy0 = np.zeros(p)
        self.rho = float(nominal.x0[0])
        self._x0_old = np.zeros(n)
        self._lin = np.zeros(n)
        self._obem = np.zeros(n)
        #: component health: sensitivities at rho, the estimate, its shift of the prediction
        self.health = health if self.scheduled else None
        q = 0 if self.health is None else len(self.health.params)
        self.S_all = np.zeros((n, 0 if self.health is None else self.health.width))
        self.H_state = np.zeros((n, q))
        self.h_hat = np.zeros(q)
        #: per tick from h_hat: the coefficients [h; h^2 / 2; h_a h_b] of S_all, and the
        #: Jacobian's map [I; diag(h); d(h_a h_b)/dh] (S_all @ it = S + S2 diag(h) + X M(h))
        self._coef = np.zeros(self.S_all.shape[1])
        self._jmap = np.zeros((self.S_all.shape[1], q))
        if self.health is not None:
            self._jmap[:q] = np.eye(q)
            self._pa = np.array([a for a, _ in self.health.pairs], dtype=int)
            self._pb = np.array([b for _, b in self.health.pairs], dtype=int)
            self._rows = 2 * q + np.arange(len(self.health.pairs))
        self._dh = np.zeros(n)
        self._s_ss = np.zeros_like(self.S_all)
        self._s_now = np.zeros_like(self.S_all)
        self._h_now = np.zeros_like(self.H_state)
        if self.scheduled:
            self.fuel = bank.fuel
            self.update(float(rpm0 if rpm0 is not None else nominal.x0[0]))
            self.dx0[:] = 0.0
            self.dy0[:] = 0.0

    def update(self, rho: float) -> None:
        """Move the frame to speed ``rho`` (envelope); the paper's frame never moves."""
        if not self.scheduled or not np.isfinite(rho):
            return
        self._x0_old[:] = self.x0
        self.u0 = self.bank.interpolate(rho, self.Phi, self.Gamma, self.D, self.x0)
        np.subtract(self._x0_old, self.x0, out=self.dx0)
        np.take(self.dx0, self.sel, out=self.dy0)
        np.take(self.x0, self.sel, out=self.y0)
        self.rho = float(rho)

    def set_health(self, h: Array) -> None:
        """The component health the OBEM predicts with (fractions; 0: the healthy engine)."""
        if self.health is None:
            return
        self.h_hat[:] = h
        q = h.size
        c, j = self._coef, self._jmap
        c[:q] = h
        c[q:2 * q] = 0.5 * h * h
        c[2 * q:] = h[self._pa] * h[self._pb]
        j[q:2 * q] = np.diag(h)
        j[self._rows, self._pa] = h[self._pb]
        j[self._rows, self._pb] = h[self._pa]

    def _health_shift(self, rpm: float, u: float) -> Array:
        """S h + S2 h^2 / 2 + sum X_ab h_a h_b at (rpm, u), the rotor's row times Ts; sets
        ``H_state`` = S + S2 diag(h) + X dM/dh, its Jacobian."""
        s_all = self.health.at_all(rpm, u, self.S_all)
        np.matmul(s_all, self._coef, out=self._dh)
        np.matmul(s_all, self._jmap, out=self.H_state)
        self._dh[0] *= self.ts  # the rotor: one step of the change of acceleration
        return self._dh

    def health_off_line(self, rpm: float, u: float, out: Array) -> Array:
        """The prediction's health Jacobian at (``rpm``, ``u``) less the same at ``rpm`` on the
        operating line of the engine of h_hat -- the fuel that holds that speed with this
        health, u_ss + one Newton step on the rotor's rate (the healthy table's u_ss would be
        off the line of a worn engine, which holds its speed with 2-16 % more fuel): how much
        more the outputs see of a health error off the line than on it (zero in steady
        running, 7 x q)."""
        tb, hs = self.table, self.health
        u_ss = tb.steady_fuel(rpm)
        du = 0.02 * u_ss
        slope = (tb.rotor_rate(rpm, u_ss + du) - tb.rotor_rate(rpm, u_ss - du)) / (2.0 * du)
        s = hs.at_all(rpm, u_ss, self._s_ss)
        shift = float(s[0] @ self._coef)  # the rotor's dN/dt at u_ss with this health
        u_line = u_ss - shift / slope if slope > 0.0 else u_ss
        u_line = min(max(u_line, 0.7 * u_ss), 1.5 * u_ss)
        np.matmul(hs.at_all(rpm, u_line, self._s_ss), self._jmap, out=out)
        np.matmul(hs.at_all(rpm, u, self._s_now), self._jmap, out=self._h_now)
        np.subtract(self._h_now, out, out=out)
        return out

    def offset(self, x_dev: Array, u_eff: float, lin: Array, out: Array) -> Array:
        """d = OBEM(x0 + x_dev, u_eff) - x0 - lin, where ``lin`` is the filter's own linear
        prediction of the deviation (envelope); zero for the paper's model."""
        if not self.scheduled:
            out[:] = 0.0
            return out
        rpm = float(self.x0[0] + x_dev[0])
        self.table.predict(rpm, u_eff, self.ts, self._obem)
        if self.health is not None:
            self._obem += self._health_shift(rpm, u_eff)
        np.subtract(self._obem, self.x0, out=out)
        out -= lin
        return out
