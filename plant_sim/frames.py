"""What the plant writes to and reads from the bus, and the drill state machine (pure: no bus,
no clock).

Per sample k the plant sends, in this order (a log decoder relies on it: the truth fault frames
carry no Tick and belong to the ``PLANT_TRUTH_RPM`` before them):

``PLANT_APPLIED`` (Tick, the fuel the valve applied over [k-1, k), which command it was:
:class:`Applied`), ``PLANT_SENS_RPM, _P2, _T2, _P4, _T4`` (Tick = k mod 65536, FuelCmdStale,
DrillActive),
``PLANT_TRUTH_RPM`` (Tick, true RPM), ``PLANT_TRUTH_FAULT_A``, ``PLANT_TRUTH_FAULT_B`` (the
actuator loss and sensor biases in force at k: the ``beta_true`` / ``bias_true_<S>`` columns of
the offline trace), ``PLANT_TRUTH_ENGINE`` (Tick, surge margin, true T4, the engine flags of
:class:`~plant_sim.core.EngineFlags`: the ``surge_margin``, ``t4_true``, ``engine_flags``
columns); in realtime then ``PLANT_TIMING`` (:func:`plant_timing_frame`).

Drills (``TESTER_DRILL`` -> ``PLANT_DRILL_ACK``), see :class:`DrillState`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from plant_sim.core import EngineFlags, PlantSample
from turbojet_shared.model import SENSORS
from turbojet_shared.realtime import TICK_MODULUS
from turbojet_shared.scenario import DRILL_MAX_BIAS, DRILL_MAX_LOSS, MAX_BIAS
from turbojet_shared.timing import us_field
from turbojet_shared.wire.view import SENSOR_SIGNALS

__all__ = [
    "CMD_AGE_NONE",
    "SET_FRAME_COUNT",
    "Applied",
    "Command",
    "DrillResult",
    "DrillState",
    "Result",
    "Values",
    "ack_frame",
    "control_frame",
    "heartbeat_frame",
    "plant_timing_frame",
    "sample_frames",
]

Values = tuple[str, dict[str, float | int]]


#: The first frames of :func:`sample_frames`: what the ECU needs for its step (PLANT_APPLIED and
#: the five sensors). The truth frames after them are for the tester only.
SET_FRAME_COUNT = 1 + len(SENSOR_SIGNALS)

#: PLANT_APPLIED.CmdAge when no command of the ECU's was applied (or one 63 samples old or more).
CMD_AGE_NONE = 63


class Applied(IntEnum):
    """PLANT_APPLIED.Source: what the metering valve applied over an interval."""

    COMMAND = 0  # the ECU's command for the interval's own sample, in time
    LATE = 1  # an older command: the interval's own had not arrived
    HOLD = 2  # the held command, or the trim (none yet, or none for the stale time)
    FAIL_SAFE = 3  # the fail-safe schedule


class Command(IntEnum):
    """TESTER_DRILL.Command."""

    ARM = 1
    INJECT = 2
    CLEAR = 3
    DISARM = 4


class Result(IntEnum):
    """PLANT_DRILL_ACK.Result."""

    ACCEPTED = 0
    REFUSED_DRILLS_DISABLED = 1
    REFUSED_NOT_ARMED = 2
    REFUSED_INVALID = 3


#: TESTER_DRILL.Target -> fault target (0 actuator, 1..5 the sensors).
DRILL_TARGETS: tuple[str, ...] = ("actuator", *SENSORS)
KIND_LOSS, KIND_BIAS = 0, 1


def sample_frames(
    tick: int,
    sample: PlantSample,
    beta: float,
    bias: NDArray[np.float64],
    fuel_cmd_stale: bool,
    drill_active: bool,
    fail_safe: bool = False,
    source: Applied = Applied.HOLD,
    cmd_age: int = CMD_AGE_NONE,
) -> list[Values]:
    """The ten frames of one sample, in contract order (``beta``, ``bias``: the levels in
    force at k, which the sample's own fields do not all carry; ``source``, ``cmd_age``: what
    the valve applied over [k-1, k), ``sample.fuel_applied``)."""
    tk = int(tick) % TICK_MODULUS
    flags = {"FuelCmdStale": int(bool(fuel_cmd_stale)), "DrillActive": int(bool(drill_active)),
             "FailSafe": int(bool(fail_safe))}
    y_meas = sample.y_meas
    out: list[Values] = [("PLANT_APPLIED", {
        "Tick": tk, "Source": int(source), "FuelApplied": float(sample.fuel_applied),
        "CmdAge": min(max(int(cmd_age), 0), CMD_AGE_NONE)})]
    out += [
        (msg, {"Tick": tk, **flags, sig: float(y_meas[i])})
        for i, (msg, sig) in enumerate(SENSOR_SIGNALS)
    ]
    out.append(("PLANT_TRUTH_RPM", {"Tick": tk, "RpmTrue": float(sample.x_true[0])}))
    out.append(("PLANT_TRUTH_FAULT_A", {"BetaTrue": float(beta), "BiasRPM": float(bias[0]),
                                        "BiasP2": float(bias[1])}))
    out.append(("PLANT_TRUTH_FAULT_B", {"BiasT2": float(bias[2]), "BiasP4": float(bias[3]),
                                        "BiasT4": float(bias[4])}))
    out.append(("PLANT_TRUTH_ENGINE", engine_signals(tk, sample)))
    return out


def engine_signals(tick: int, sample: PlantSample) -> dict[str, float | int]:
    """``PLANT_TRUTH_ENGINE`` of a sample (a linear model: ComponentModel 0, no margin)."""
    modelled = math.isfinite(sample.surge_margin)
    f = sample.flags
    return {
        "Tick": tick,
        "Surge": int(EngineFlags.SURGE in f),
        "Flameout": int(EngineFlags.FLAMEOUT in f),
        "Overspeed": int(EngineFlags.OVERSPEED in f),
        "SolverFail": int(EngineFlags.SOLVER_FAIL in f),
        "SurgeMargin": min(max(sample.surge_margin, 0.0), 6.5535) if modelled else 0.0,
        "T4True": min(max(float(sample.x_true[6]), 0.0), 3276.7),
        "ComponentModel": int(modelled),
    }


def plant_timing_frame(lateness_s: float, apply_s: float, step_s: float,
                       overrun: bool = False) -> Values:
    """PLANT_TIMING in microseconds, each field with its saturation flag (65535 us and more;
    ``apply_s`` = inf: the interval's command had not arrived when it ended)."""
    late, late_sat = us_field(lateness_s)
    app, app_sat = us_field(apply_s)
    step, step_sat = us_field(step_s)
    return ("PLANT_TIMING", {"LatenessUs": late, "LatenessSat": late_sat, "ApplyUs": app,
                             "ApplySat": app_sat, "StepUs": step, "StepSat": step_sat,
                             "Overrun": int(bool(overrun))})


def ack_frame(result: Result, command: int, armed: bool) -> Values:
    return ("PLANT_DRILL_ACK", {"Result": int(result), "EchoCommand": int(command) & 0xF,
                                "Armed": int(bool(armed))})


def control_frame(signals: dict[str, int]) -> Values:
    """PLANT_CONTROL: the ECU session the valve obeys (``ControlLock.signals``)."""
    return ("PLANT_CONTROL", dict(signals))


def heartbeat_frame(state: int, uptime_s: float, drills_enabled: bool, session: int = 1
                    ) -> Values:
    """PLANT_HEARTBEAT: State 0 INIT, 1 RUNNING, 2 STOPPING, 3 FAULT; Session: this run's id
    (a new value tells the ECU the plant restarted)."""
    return ("PLANT_HEARTBEAT", {"State": int(state), "UptimeS": int(uptime_s) % 65536,
                                "DrillsEnabled": int(bool(drills_enabled)),
                                "Session": int(session)})


@dataclass(frozen=True, slots=True)
class DrillResult:
    result: Result
    command: int
    reason: str  # human-readable, for the log
    changed: bool = False  # the effective fault levels may have changed


@dataclass
class DrillState:
    """Drill handling: enabled at start (``--drills``), armed/disarmed over the bus.

    * ARM: arms (accepted whenever drills are enabled) for ``arm_window_s`` (60 s) and
      ``injects_per_arm`` INJECTs (1: one ARM per INJECT); a new ARM re-arms afresh.
    * INJECT target/kind/magnitude: only while armed, within the window and with an INJECT
      left; sets an override of that target's fault level (actuator: kind LOSS,
      0..``max_loss``; sensors: kind BIAS, ``|m| <= max_bias``), else REFUSED_INVALID.
      Overrides win over the scenario's schedule until cleared.
    * CLEAR: removes all overrides (the schedule's levels apply again): only while armed and
      within the window, as an INJECT (it changes the plant's fault levels too), but it uses
      no INJECT.
    * DISARM: clears and disarms, armed or not: the one command that only ever ends a drill is
      never refused (a bench must always be able to stop one; it is audited like the others).
    * Drills disabled: every command is answered REFUSED_DRILLS_DISABLED and changes nothing.

    Every frame reaching :meth:`handle` was authenticated with the drill key (SecOC, fresh):
    the ARM proves the drill key, a replayed drill never gets here. ``now`` is the caller's
    clock (seconds).
    """

    enabled: bool = False
    armed: bool = False
    beta: float | None = None
    bias: dict[int, float] = field(default_factory=dict)
    arm_window_s: float = 60.0
    injects_per_arm: int = 1
    max_loss: float = DRILL_MAX_LOSS
    max_bias: float = DRILL_MAX_BIAS
    #: accepted drills per second at most (each is an audit line: a drill-key holder's flood
    #: of ARMs must not fill the disk); more in one second are refused, at the log's rate
    max_per_s: int = 5
    armed_at: float | None = None
    injects_left: int = 0
    accepted: int = 0
    refused: int = 0
    _rate: tuple[float, int] = (float("-inf"), 0)  # (second's start, drills accepted in it)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.arm_window_s) and 0 < self.arm_window_s <= 3600):
            raise ValueError(f"arm window must be in (0, 3600] s, got {self.arm_window_s}")
        if int(self.max_per_s) != self.max_per_s or self.max_per_s < 1:
            raise ValueError(f"drills per second must be a whole number >= 1, got "
                             f"{self.max_per_s}")
        if int(self.injects_per_arm) != self.injects_per_arm or self.injects_per_arm < 1:
            raise ValueError(f"INJECTs per ARM must be a whole number >= 1, got "
                             f"{self.injects_per_arm}")
        if not 0.0 <= self.max_loss <= 1.0:
            raise ValueError(f"largest drill loss must be in [0, 1], got {self.max_loss}")
        if not 0.0 <= self.max_bias <= MAX_BIAS:
            raise ValueError(f"largest drill bias must be in [0, {MAX_BIAS}], got "
                             f"{self.max_bias}")

    @property
    def active(self) -> bool:
        return self.beta is not None or bool(self.bias)

    def snapshot(self) -> tuple:
        """What :meth:`handle` may change, to :meth:`restore` a drill the caller cannot
        account for (its audit line failed)."""
        return (self.armed, self.beta, dict(self.bias), self.armed_at, self.injects_left,
                self.accepted, self.refused, self._rate)

    def restore(self, snap: tuple) -> None:
        (self.armed, self.beta, bias, self.armed_at, self.injects_left, self.accepted,
         self.refused, self._rate) = snap
        self.bias = dict(bias)

    def handle(self, command: int, target: int, kind: int, magnitude: float,
               now: float = 0.0) -> DrillResult:
        """Apply one decoded TESTER_DRILL; return what to acknowledge (counted)."""
        start, n = self._rate
        if not now - start < 1.0:
            start, n = now, 0
        if self.enabled and n >= self.max_per_s and int(command) != Command.DISARM:
            self.refused += 1
            return DrillResult(Result.REFUSED_INVALID, command,
                               f"more than {self.max_per_s} drills in one second")
        res = self._handle(command, target, kind, magnitude, now)
        if res.result is Result.ACCEPTED:
            self.accepted += 1
            self._rate = (start, n + 1)
        else:
            self.refused += 1
        return res

    def _arm_refusal(self, cmd: Command, now: float) -> DrillResult | None:
        """Why ``cmd`` may not use the arm now (None: it may)."""
        if not self.armed:
            return DrillResult(Result.REFUSED_NOT_ARMED, cmd, "not armed (send ARM first)")
        if self.armed_at is not None and now - self.armed_at > self.arm_window_s:
            self.armed = False
            return DrillResult(Result.REFUSED_NOT_ARMED, cmd,
                               f"arm expired ({self.arm_window_s:g} s after ARM; send ARM again)")
        if cmd is Command.INJECT and self.injects_left <= 0:
            return DrillResult(Result.REFUSED_NOT_ARMED, cmd,
                               f"this ARM's {self.injects_per_arm} INJECT(s) are spent (send "
                               "ARM again)")
        return None

    def _handle(self, command: int, target: int, kind: int, magnitude: float,
                now: float) -> DrillResult:
        if not self.enabled:
            return DrillResult(Result.REFUSED_DRILLS_DISABLED, command,
                               "drills are disabled (start the plant with --drills)")
        try:
            cmd = Command(int(command))
        except ValueError:
            return DrillResult(Result.REFUSED_INVALID, command, f"unknown command {command}")
        if cmd is Command.ARM:
            self.armed = True
            self.armed_at = now
            self.injects_left = int(self.injects_per_arm)
            return DrillResult(Result.ACCEPTED, cmd, f"armed for {self.arm_window_s:g} s and "
                               f"{self.injects_per_arm} INJECT(s)")
        if cmd is Command.DISARM:
            had = self.active
            self.clear()
            self.armed = False
            self.injects_left = 0
            return DrillResult(Result.ACCEPTED, cmd, "disarmed (drill faults cleared)", had)
        if (refusal := self._arm_refusal(cmd, now)) is not None:
            return refusal
        if cmd is Command.CLEAR:
            had = self.active
            self.clear()
            return DrillResult(Result.ACCEPTED, cmd, "drill faults cleared", had)
        # INJECT
        if not 0 <= int(target) < len(DRILL_TARGETS):
            return DrillResult(Result.REFUSED_INVALID, cmd, f"unknown target {target}")
        name = DRILL_TARGETS[int(target)]
        m = float(magnitude)
        if not math.isfinite(m):
            return DrillResult(Result.REFUSED_INVALID, cmd, "magnitude not finite")
        if name == "actuator":
            if int(kind) != KIND_LOSS or not 0.0 <= m <= self.max_loss + 1e-12:
                return DrillResult(Result.REFUSED_INVALID, cmd,
                                   f"actuator takes kind LOSS with magnitude in "
                                   f"[0, {self.max_loss:g}] (--drill-max-loss)")
            self.beta = m
        else:
            if int(kind) != KIND_BIAS or abs(m) > self.max_bias + 1e-12:
                return DrillResult(Result.REFUSED_INVALID, cmd,
                                   f"sensor {name} takes kind BIAS with |magnitude| <= "
                                   f"{self.max_bias:g} (--drill-max-bias)")
            self.bias[int(target) - 1] = m
        self.injects_left -= 1
        return DrillResult(Result.ACCEPTED, cmd, f"injected {name} {m:g}", True)

    def clear(self) -> None:
        self.beta = None
        self.bias.clear()

    def effective_beta(self, scheduled: float) -> float:
        return scheduled if self.beta is None else self.beta

    def effective_bias(self, scheduled: NDArray[np.float64], out: NDArray[np.float64]) -> None:
        out[:] = scheduled
        for i, v in self.bias.items():
            out[i] = v
