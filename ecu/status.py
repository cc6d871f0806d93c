"""ECU status published every tick: mode, decisions, estimates, statistics, controller internals.

Health and modes are small integer enums (the wire's value tables in dbc/turbojet.dbc carry the
same numbers).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from turbojet_shared.model import SENSORS

__all__ = ["TARGETS", "EcuStatus", "Isolated", "Mode"]

#: Fault targets in the order of the wire's ``Isolated`` enum (after NONE).
TARGETS: tuple[str, ...] = ("actuator", *SENSORS)


class Mode(IntEnum):
    """What the controller is doing (ECU_STATUS.Mode)."""

    NOMINAL = 0
    ACTUATOR_ACCOMMODATED = 1
    SENSOR_RECONSTRUCTED = 2  # Isolated names the sensor
    ACTUATOR_AND_SENSOR = 3
    DEGRADED_STALE_INPUT = 4
    SENSOR_FAILED = 5  # a sensor failed (ecu/fd/failure.py): the model's estimate stands in
    SATURATED = 6  # the reference is beyond what the fuel can hold: best safe speed
    ACTUATOR_DETECTED = 7  # a loss is confirmed but not accommodated (PI, no FTC, beta <= 0)
    FLAMEOUT = 8  # the combustor is out (ecu/fd/flameout.py): fuel at the metering minimum


class Isolated(IntEnum):
    """Which target the supervisor names faulty (ECU_STATUS.Isolated)."""

    NONE = 0
    ACTUATOR = 1
    RPM = 2
    P2 = 3
    T2 = 4
    P4 = 5
    T4 = 6

    @classmethod
    def of(cls, target: str) -> Isolated:
        return cls(TARGETS.index(target) + 1)

    @property
    def target(self) -> str | None:
        return None if self is Isolated.NONE else TARGETS[self.value - 1]


def _vec() -> NDArray[np.float64]:
    return np.zeros(len(SENSORS))


@dataclass(slots=True)
class EcuStatus:
    """Status of one tick. The core updates one instance in place and returns it: copy what
    must outlive the next ``step``."""

    k: int = 0
    t: float = 0.0
    rpm_ref: float = 0.0
    fuel_cmd: float = 0.0
    mode: Mode = Mode.NOMINAL
    controller: str = "pi"
    ftc_enabled: bool = True
    sensor_fd: str = "glr"
    act_detected: bool = False
    sens_detected: bool = False
    isolated: Isolated = Isolated.NONE  # the sensor (or actuator) named faulty now
    beta_hat: float = 0.0  # envelope: relative to the learned baseline
    d_beta: float = 0.0
    health_beta: float = 0.0  # learned fuel-path baseline (envelope; ecu/fd/health.py)
    learning: bool = False  # the baseline is being learned: no decisions yet
    #: estimated component health [etac, flowc, etat, flowt], fractions (envelope; health.py)
    health: np.ndarray = field(default_factory=lambda: np.zeros(4))
    degraded: bool = False  # a health parameter beyond HealthConfig.degraded_level
    health_valid: bool = False  # component health is estimated (envelope with health data)
    sensor_hold: bool = False  # sensor decisions held (actuator transient)
    sensor_failed: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(len(SENSORS), bool))
    bias_glr: NDArray[np.float64] = field(default_factory=_vec)  # fraction of nominal
    stat_glr: NDArray[np.float64] = field(default_factory=_vec)
    bias_pam: NDArray[np.float64] = field(default_factory=_vec)
    stat_pam: NDArray[np.float64] = field(default_factory=_vec)
    innov_stat: float = 0.0  # Eq. 48 over the last L + 1 ticks (robust KF)
    innov_alarm: bool = False  # Eq. 48 above its chi2(p (L + 1)) threshold
    y_corrected: NDArray[np.float64] = field(default_factory=_vec)  # reconstructed sensors
    s: float = 0.0
    u_l: float = 0.0
    u_n: float = 0.0
    e_r: float = float("nan")  # the SMC's integral state (NaN with the PI)
    beta_used: float = 0.0  # the loss the controller divides by (after its clipping)
    limiter: int = 0  # ecu.protection.Limiter: which loop has the fuel
    saturated: bool = False
    achievable_rpm: float = float("nan")  # the fastest speed the fuel can hold (protection)
    events: list[tuple[str, str]] = field(default_factory=list)  # (event, target) this tick
