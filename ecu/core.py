"""The ECU core: estimators -> supervisor -> controller (paper Fig. 2) as one pure step.

``EcuCore.step(y, t)`` takes the five measured sensors (absolute units) at sample time ``t`` and
returns the absolute fuel command and the tick's :class:`~ecu.status.EcuStatus`. No I/O, no
clock: the offline simulator, the Monte Carlo and the 100 Hz CAN process all drive this object.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ecu.config import EcuConfig
from ecu.control.pi import PIController
from ecu.status import EcuStatus, Mode
from turbojet.model import DiscreteModel, load_model
from turbojet.scenario import Reference

__all__ = ["EcuCore", "design_model"]


def design_model(config: EcuConfig, ts: float) -> DiscreteModel:
    """The ECU's design model (its own copy, configured apart from the plant's truth model)."""
    return load_model(config.model_path).discretize(ts)


class EcuCore:
    """Pure ECU step: measurement and time in, fuel command and status out.

    Parameters
    ----------
    model:
        The design model the estimators and the SMC are built on.
    reference:
        RPM reference schedule (the ECU evaluates it at each tick's time).
    config:
        Controller and FD configuration.
    """

    def __init__(self, model: DiscreteModel, reference: Reference, config: EcuConfig) -> None:
        self.model = model
        self.reference = reference
        self.config = config
        self.status = EcuStatus(
            controller=config.controller, ftc_enabled=config.ftc, sensor_fd=config.sensor_fd
        )
        self._pi = PIController(
            kp=config.pi.kp, ki=config.pi.ki, ts=model.ts, fuel=model.fuel, u0=model.u0
        )
        self._k = 0
        self._u_prev = model.u0

    def reset(self) -> None:
        self._pi.reset()
        self._k = 0
        self._u_prev = self.model.u0

    def step(self, y: NDArray[np.float64], t: float) -> tuple[float, EcuStatus]:
        """One control period at sample time ``t`` with measurement ``y`` (shape (5,))."""
        st = self.status
        st.events.clear()
        st.k, st.t = self._k, t
        st.rpm_ref = self.reference.at(t)
        st.y_corrected[:] = y
        u = self._pi.update(st.rpm_ref, float(y[0]))
        if not np.isfinite(u):  # never let a non-finite command leave the core
            u = self._u_prev
        st.mode = Mode.NOMINAL
        st.fuel_cmd = u
        self._u_prev = u
        self._k += 1
        return u, st
