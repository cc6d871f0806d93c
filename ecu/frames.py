"""What the ECU reads from and writes to the bus, as pure functions (no bus, no clock).

Receive: :class:`SensorAssembler` collects the five ``PLANT_SENS_*`` frames and the
``PLANT_APPLIED`` frame of one ``Tick`` into a :class:`SensorSet` (the measurement vector in
:data:`~turbojet_shared.model.SENSORS` order, exactly the decoded values, and the fuel the valve
applied over the interval that ended at the sample).

Per control step: :func:`step_frames` builds ``ECU_STATUS`` (Tick), ``ECU_FUEL_CMD`` (Tick),
``ECU_ACT_FD``, ``ECU_PROTECT``, ``ECU_HEALTH``, ``ECU_GLR_RPM..T4``, ``ECU_PAM_RPM..T4``; the process sends
``ECU_FUEL_CMD`` first (the command is out at once), then the others in this order and
``ECU_TIMING`` (see :func:`timing_frame`) last. The order is part of the contract: a log
decoder associates the frames without a ``Tick`` with the ``ECU_STATUS`` before them.

A hold batch (realtime, stale input) is ``ECU_STATUS`` with Mode DEGRADED_STALE_INPUT and the
last step's Tick, ``ECU_FUEL_CMD`` with the held command and CmdValid = 0 (and FailSafe = 1
once the input has been missing for the fail-safe time: the plant then runs its fail-safe
fuel schedule at once), ``ECU_TIMING``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ecu.status import EcuStatus, Mode
from turbojet_shared.keys import session_tag
from turbojet_shared.model import SENSORS
from turbojet_shared.realtime import TICK_MODULUS
from turbojet_shared.timing import us_field
from turbojet_shared.wire.codec import Frame
from turbojet_shared.wire.view import CONTROLLERS, HEALTH_SIGNALS, SENSOR_SIGNALS

__all__ = [
    "APPLIED_MESSAGE",
    "SENSOR_MESSAGES",
    "SET_MESSAGES",
    "SensorAssembler",
    "SensorSet",
    "Values",
    "command_tag",
    "heartbeat_frame",
    "hold_frames",
    "step_frames",
    "timing_frame",
]

Values = tuple[str, dict[str, float | int]]

SENSOR_MESSAGES: tuple[str, ...] = tuple(m for m, _ in SENSOR_SIGNALS)
#: The fuel the valve applied over [k-1, k): part of every sample's set.
APPLIED_MESSAGE = "PLANT_APPLIED"
#: Everything one sample's set is made of (the ECU steps once all have arrived).
SET_MESSAGES: tuple[str, ...] = (APPLIED_MESSAGE, *SENSOR_MESSAGES)
_SENSOR_INDEX = {m: (i, sig) for i, (m, sig) in enumerate(SENSOR_SIGNALS)}
_APPLIED_BIT = 1 << len(SENSORS)
_CONTROLLER = {c: i for i, c in enumerate(CONTROLLERS)}  # ECU_STATUS.Controller
_SENSOR_FD = {"glr": 0, "pam": 1}
_FAILED_BITS = 1 << np.arange(len(SENSORS))
_HEALTH_MAX = 0.2  # ECU_HEALTH's range (12 bits x 1e-4); the estimate is bounded to 0.1


@dataclass(slots=True)
class SensorSet:
    """The five sensor values of one plant Tick and the fuel applied before it, as decoded."""

    tick: int
    y: NDArray[np.float64]
    t_first: float  # receive time of the first of the five frames
    t_last: float  # ... and of the last
    fuel_cmd_stale: bool = False
    drill_active: bool = False
    sent_us: int | None = None  # when the plant sent its newest frame, on this ECU's clock, us
    u_applied: float = float("nan")  # PLANT_APPLIED.FuelApplied: the valve over [k-1, k), g/s
    applied_source: int = 0  # PLANT_APPLIED.Source: 0 COMMAND, 1 LATE, 2 HOLD, 3 FAIL_SAFE
    cmd_age: int = 0  # PLANT_APPLIED.CmdAge: samples the applied command is older than due
    fail_safe: bool = False  # a sensor frame's FailSafe bit: the plant runs its fail-safe

    @property
    def commanded(self) -> bool:
        """The valve applied one of the ECU's commands (Source COMMAND or LATE), not the
        plant's own HOLD or FAIL_SAFE fuel; a sensor frame's FailSafe bit says the same as
        Source FAIL_SAFE and is honoured whatever Source says."""
        return self.applied_source <= 1 and not self.fail_safe


@dataclass
class _Pending:
    y: NDArray[np.float64] = field(default_factory=lambda: np.full(len(SENSORS), np.nan))
    have: int = 0  # bit mask of sensors received
    t_first: float = 0.0
    stale: bool = False
    drill: bool = False
    fail_safe: bool = False
    sent_us: int | None = None
    u_applied: float = float("nan")
    source: int = 0
    cmd_age: int = 0


class SensorAssembler:
    """Collects a sample's frames per Tick; a set is complete when the five sensor frames and
    ``PLANT_APPLIED`` have arrived.

    Frames must already have passed the Parser's CRC/counter checks. At most ``keep``
    incomplete ticks are held; older ones are dropped (counted in ``incomplete``).
    """

    FULL = (1 << (len(SENSORS) + 1)) - 1

    def __init__(self, keep: int = 8) -> None:
        self.keep = keep
        self._pending: dict[int, _Pending] = {}
        self.incomplete = 0

    def add(self, frame: Frame) -> SensorSet | None:
        """Add one accepted sensor frame; return the set if this frame completed it."""
        slot = _SENSOR_INDEX.get(frame.name)
        if slot is None and frame.name != APPLIED_MESSAGE:
            return None
        sg = frame.signals
        tick = int(sg["Tick"])
        p = self._pending.get(tick)
        if p is None:
            if len(self._pending) >= self.keep:
                oldest = next(iter(self._pending))
                del self._pending[oldest]
                self.incomplete += 1
            p = self._pending[tick] = _Pending(t_first=frame.t)
        if slot is None:  # PLANT_APPLIED
            p.u_applied = float(sg["FuelApplied"])
            p.source = int(sg["Source"])
            p.cmd_age = int(sg["CmdAge"])
            p.have |= _APPLIED_BIT
        else:
            i, sig = slot
            p.y[i] = sg[sig]
            p.have |= 1 << i
            p.stale |= bool(sg["FuelCmdStale"])
            p.drill |= bool(sg["DrillActive"])
            p.fail_safe |= bool(sg["FailSafe"])
        if frame.sent_us is not None:
            p.sent_us = frame.sent_us if p.sent_us is None else max(p.sent_us, frame.sent_us)
        if p.have != self.FULL:
            return None
        del self._pending[tick]
        # ticks before this one that never completed will not complete now
        for old in [t for t in self._pending if (tick - t) % TICK_MODULUS < TICK_MODULUS // 2]:
            del self._pending[old]
            self.incomplete += 1
        return SensorSet(tick, p.y, p.t_first, frame.t, p.stale, p.drill, p.sent_us, p.u_applied,
                         p.source, p.cmd_age, p.fail_safe)


def _tick(tick: int) -> int:
    return int(tick) % TICK_MODULUS


def command_tag(session: int) -> int:
    """``ECU_FUEL_CMD.SessionTag`` of this ECU's ``Session``: its low 8 bits, never 0
    (the ECU draws its Session with ``new_session_id(tagged=True)``)."""
    tag = session_tag(session)
    if tag == 0:
        raise ValueError(f"session {session:#x} has SessionTag 0, which no command may carry")
    return tag


def step_frames(tick: int, fuel_cmd: float, st: EcuStatus, session: int) -> list[Values]:
    """The frames of one control step except ECU_TIMING, in contract order; ``session``:
    this ECU's Session, whose tag every command carries (one controller in charge)."""
    tk = _tick(tick)
    out: list[Values] = [
        ("ECU_STATUS", {
            "Tick": tk,
            "Mode": int(st.mode),
            "RpmRef": st.rpm_ref,
            "ActFaultDetected": int(bool(st.act_detected)),
            "SensFaultDetected": int(bool(st.sens_detected)),
            "Isolated": int(st.isolated),
            "Controller": _CONTROLLER[st.controller],
            "FtcEnabled": int(bool(st.ftc_enabled)),
            "SensorFdMethod": _SENSOR_FD.get(st.sensor_fd, 0),
        }),
        ("ECU_FUEL_CMD", {"Tick": tk, "FuelCmd": fuel_cmd, "CmdValid": 1, "FailSafe": 0,
                          "SessionTag": command_tag(session)}),
        ("ECU_ACT_FD", {"BetaHat": st.beta_hat, "DBeta": st.d_beta}),
        ("ECU_PROTECT", {
            "Limiter": int(st.limiter),
            "Learning": int(bool(st.learning)),
            "HealthBeta": float(st.health_beta),
            "AchievableRpm": (float(st.achievable_rpm) if np.isfinite(st.achievable_rpm)
                              else 0.0),
            "SensorHold": int(bool(st.sensor_hold)),
            "Saturated": int(bool(st.saturated)),
            "SensorsFailed": int(np.dot(st.sensor_failed, _FAILED_BITS)),
        }),
        ("ECU_HEALTH", {
            "Degraded": int(bool(st.degraded)), "HealthValid": int(bool(st.health_valid)),
            **{sig: float(np.clip(v, -_HEALTH_MAX, _HEALTH_MAX))
               for sig, v in zip(HEALTH_SIGNALS, st.health, strict=True)},
        }),
    ]
    for i, s in enumerate(SENSORS):
        out.append((f"ECU_GLR_{s}", {"BiasHat": float(st.bias_glr[i]),
                                      "Stat": float(st.stat_glr[i])}))
    for i, s in enumerate(SENSORS):
        out.append((f"ECU_PAM_{s}", {"BiasHat": float(st.bias_pam[i]),
                                      "Stat": float(st.stat_pam[i])}))
    return out


def hold_frames(tick: int, fuel_cmd: float, st: EcuStatus, session: int,
                fail_safe: bool = False) -> list[Values]:
    """Stale input: status in DEGRADED_STALE_INPUT for the last Tick, the held command
    flagged invalid (the plant never applies it; it holds its last valid command) and, with
    ``fail_safe``, the request for the plant's fail-safe fuel schedule."""
    status, fuel, *_ = step_frames(tick, fuel_cmd, st, session)
    status[1]["Mode"] = int(Mode.DEGRADED_STALE_INPUT)
    fuel[1]["CmdValid"] = 0
    fuel[1]["FailSafe"] = int(bool(fail_safe))
    return [status, fuel]


def timing_frame(lateness_s: float, latency_s: float, compute_s: float,
                 overrun: bool = False) -> Values:
    """ECU_TIMING in microseconds: the watchdog's wake-up lateness, sample -> command latency
    and the core's compute time, each with its saturation flag (65535 us and more)."""
    late, late_sat = us_field(lateness_s)
    lat, lat_sat = us_field(latency_s)
    comp, comp_sat = us_field(compute_s)
    return ("ECU_TIMING", {
        "LatenessUs": late, "LatenessSat": late_sat,
        "LatencyUs": lat, "LatencySat": lat_sat,
        "ComputeUs": comp, "ComputeSat": comp_sat,
        "Overrun": int(bool(overrun)),
    })


def heartbeat_frame(state: int, uptime_s: float, session: int = 1) -> Values:
    """ECU_HEARTBEAT: State 0 INIT, 1 RUNNING, 2 STOPPING, 3 FAULT; Session: this run's id."""
    return ("ECU_HEARTBEAT", {"State": int(state), "UptimeS": int(uptime_s) % 65536,
                              "Session": int(session)})


def names(values: Iterable[Values]) -> list[str]:
    return [n for n, _ in values]
