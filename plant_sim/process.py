"""The plant-simulator process: :class:`~plant_sim.core.PlantCore` on a CAN bus.

:class:`PlantLoop` is the pure part and does, per sample, exactly what
:func:`turbojet.sim.run_closed_loop` does (so a lockstep run equals the offline one):

1. at k: the levels in force at k (schedule, overridden by drills) are published with
   sample y[k] (sensor and truth frames);
2. the fuel command u[k] (the decoded ``ECU_FUEL_CMD.FuelCmd``) is applied over [k, k+1) with
   the actuator loss published at k; the schedule advances to k+1, the sensor biases in force
   at k+1 act on y[k+1]. Drill frames received meanwhile take effect at this boundary.

:class:`PlantProcess` is the shell:

**lockstep**: waits until the ECU is there (ECU_HEARTBEAT; the plant's INIT heartbeats ask
for one), then per k publishes the sample and waits for the ECU_FUEL_CMD whose Tick answers k
(other Ticks are ignored). While it waits, once every ``handover_s``, if an ECU of another
session is heard (heartbeats), the sample's set goes out again (``sample_republished``): a
second ECU started while the first is frozen can then answer it and take over. No answer within ``lockstep_timeout`` -> ``lockstep_timeout`` error
event, the plant stops (exit 3): a lockstep run is only meaningful complete.

**realtime**: a :class:`~turbojet_shared.realtime.Ratekeeper` on absolute 10 ms deadlines; between
deadlines it receives, at each deadline it applies the latest valid command (CmdValid = 1,
authentic, fresh, in range) over the coming interval and publishes the next sample, then
``PLANT_TIMING``. ``CmdValid = 0`` is never applied (a hold's FailSafe = 1 request, which
carries the ECU's last Tick, is obeyed whenever it is authentic and fresh). A command is
applied only before its deadline: its Tick answers one of the last ``cmd_deadline_periods`` + 1
samples (default 2) and is not older than the command in force; others are refused as ``late``
(``command_late``, counted apart from replays), so a bus that delays commands is, to the
plant, one whose commands stopped (hold, then fail-safe). Only the ECU's set (``PLANT_APPLIED``
and the five sensors) goes out at the deadline; the truth frames and ``PLANT_TIMING`` follow
once the command answering the sample is in (or at the next deadline, before the next sample).

What the valve applied over each interval is reported with the next sample (``PLANT_APPLIED``:
the fuel, the command's Tick as an age, :class:`~plant_sim.frames.Applied`): COMMAND when the
command answering the interval's own sample had arrived before the interval ended, LATE when an
older one had to be used. The ECU predicts with that fuel, so a late command is a known delay.

Timing (HdrHistograms, logged in ``stopped`` as ``timing``): the wake-up lateness, ``apply_us``
(from an interval's start, the deadline at which its first sample went out, to the receipt of
the command that answers it: below 10 ms it was applied in its own interval),
``frame_to_cmd_us`` (from the sample's last sensor frame sent to that command's receipt: the
ECU's round trip as the bus shows it), the model step's compute time, and
``applied_late_fraction`` (intervals not driven by their own command / intervals).

**Fail-safe** (the fallback when fuel commands stop):

1. no valid command for more than ``stale_periods`` periods (30 ms): it *holds* the last one
   (initially the trim fuel u0) and sets FuelCmdStale in the sensor frames;
2. no valid command for ``failsafe_s`` (0.1 s), or an ``ECU_FUEL_CMD`` with FailSafe = 1 (the
   ECU has no usable input): ``fail_safe`` event, FailSafe = 1 in every sensor frame, and the
   fuel follows the *safe schedule*: from the held value towards the idle fuel (the model's
   lower fuel limit, 30 g/s) at ``failsafe_rate`` (50 g/s per s), then stays at idle
   (``fail_safe_idle`` event);
3. valid commands again: ``fail_safe_cleared`` / ``fuel_cmd_live``, normal operation.

In lockstep the plant waits for each command by design; when the ECU is gone (its STOPPING
heartbeat, or no answer within ``lockstep_timeout``) it runs the same fail-safe on the wall
clock until idle is reached (+0.5 s), then stops with exit code 3.

Both: **one controller in charge** (:mod:`plant_sim.control`): every authentic
``ECU_FUEL_CMD`` is first judged by its ``SessionTag``; the valve obeys the session of the
first command, refuses another's while that one is active (``command_refused``, counted as
``session``; the ``second_controller`` alarm) and hands over after ``handover_s`` (0.5 s) of
its silence (``control_handover``); ``PLANT_CONTROL`` says which session is obeyed. Only the
ECU in charge saying STOPPING ends a lockstep run.

Both: drills answered with PLANT_DRILL_ACK (see :class:`~plant_sim.frames.DrillState`);
refusals (and drill frames that fail the MAC or freshness check: forged or replayed) logged as
``drill_refused`` and counted. ``TESTER_DRILL`` frames are authenticated with the *drill key*;
their alive counter is not sequence-checked (every ``turbojet drill`` call is a new sender whose
counter starts at 0): the SecOC freshness value is what refuses a replay. PLANT_HEARTBEAT at 1
Hz with this run's ``Session``; structlog JSON events on stderr.
"""

from __future__ import annotations

import datetime
import json
import time
from typing import TextIO

import can
import numpy as np
import structlog

from plant_sim.build import DEFAULT_PLANT, PlantOptions, build_plant
from plant_sim.control import HANDOVER_S, ControlLock, Verdict
from plant_sim.core import EngineFlags, PlantSample
from plant_sim.frames import (
    CMD_AGE_NONE,
    DRILL_TARGETS,
    SET_FRAME_COUNT,
    Applied,
    Command,
    DrillResult,
    DrillState,
    Result,
    ack_frame,
    control_frame,
    heartbeat_frame,
    plant_timing_frame,
    sample_frames,
)
from turbojet_shared.bus import Sender, monotonic_us, synchronise_at_start
from turbojet_shared.keys import new_session_id, session_tag
from turbojet_shared.realtime import (
    DT,
    TICK_MODULUS,
    QuietWatch,
    Ratekeeper,
    RateLimited,
    StopFlag,
)
from turbojet_shared.scenario import FaultSchedule, Scenario
from turbojet_shared.timing import UsHistogram
from turbojet_shared.wire.codec import (
    ECU_STREAMS,
    SYNC_MESSAGES,
    Frame,
    Parser,
    Rejection,
    frame_counts,
    load_database,
)
from turbojet_shared.wire.fvm import ReceiverFvm
from turbojet_shared.wire.ids import SecurityMonitor, report_security_event
from turbojet_shared.wire.secoc import KeyRing

__all__ = ["CMD_DEADLINE_PERIODS", "LockstepTimeout", "PlantLoop", "PlantProcess",
           "receive_ids"]

HB_INIT, HB_RUNNING, HB_STOPPING, HB_FAULT = 0, 1, 2, 3
#: a command answering a sample more than this many periods old is refused (late)
CMD_DEADLINE_PERIODS = 2
_RECEIVES = ("ECU_FUEL_CMD", "TESTER_DRILL", "ECU_HEARTBEAT")


def _utc_now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="milliseconds")


def _enum_name(enum, value: int) -> str | None:
    try:
        return enum(int(value)).name
    except ValueError:
        return None


def _receives(drill_receiver: bool = True) -> tuple[str, ...]:
    return _RECEIVES if drill_receiver else tuple(n for n in _RECEIVES if n != "TESTER_DRILL")


def receive_ids(drill_receiver: bool = True) -> list[int]:
    """What the plant listens to (bus filters); without the drill receiver (``--no-drill-
    receiver``) not ``TESTER_DRILL``."""
    db = load_database()
    return [db.get_message_by_name(n).frame_id
            for n in (*_receives(drill_receiver), *sorted(SYNC_MESSAGES))]


class LockstepTimeout(RuntimeError):
    """No fuel command answered a sample in time (lockstep)."""


class PlantLoop:
    """Pure per-sample stepping of the plant with the scenario's fault schedule and drills."""

    def __init__(self, scenario: Scenario, seed: int | None = None,
                 drills: DrillState | None = None, *,
                 plant: PlantOptions = DEFAULT_PLANT, start_k: int = 0) -> None:
        if start_k < 0:
            raise ValueError(f"start_k must be >= 0, got {start_k}")
        self.scenario = scenario
        self.start_k = int(start_k)  # > 0: a restarted plant resuming the run (start())
        seed = scenario.seed if seed is None else seed
        # a resumed run draws its own noise (not the run's first samples' again)
        rng = np.random.default_rng(seed if not start_k else [seed, int(start_k)])
        # the plant's truth model, configured apart from the ECU's design model
        self.core = build_plant(plant, scenario, rng)
        self.faults = FaultSchedule(scenario.faults)
        self.drills = drills or DrillState()
        self.k = 0
        self.beta = 0.0  # actuator loss published at k (acts over [k, k+1))
        self.bias = np.zeros(len(DRILL_TARGETS) - 1)  # biases in force at k
        self.sample: PlantSample | None = None
        self.flags = EngineFlags.NONE  # engine flags of the current sample
        #: flags that rose or fell, oldest first; the shell logs and empties it
        self.engine_events: list[dict] = []

    def _apply(self) -> None:
        """The schedule's levels (and the drills' biases over them) into the core."""
        self.core.set_levels(self.faults)
        self.drills.effective_bias(self.faults.bias, self.core.bias)

    def start(self) -> PlantSample:
        """Sample 0 of the run, trimmed where the scenario starts; or, ``start_k`` k0 > 0, a
        restarted plant resuming the run at sample k0: the faults in force then, the engine
        trimmed at the reference of that time with the loss in force (``core.resume``)."""
        k0 = self.start_k
        self.faults.advance(k0)
        self._apply()
        if k0:
            beta = self.drills.effective_beta(self.faults.beta)
            self.sample = self.core.resume(k0, self.scenario.reference.at(k0 * DT), beta)
        else:
            self.sample = self.core.reset()
        self.k = k0
        self._levels()
        return self.sample

    def _levels(self) -> None:
        self.beta = self.drills.effective_beta(self.faults.beta)
        self.bias[:] = self.core.bias

    def frames(self, fuel_cmd_stale: bool = False, fail_safe: bool = False,
               source: Applied = Applied.HOLD, cmd_age: int = CMD_AGE_NONE) -> list:
        """The frames of sample k (values of the current sample; ``source``/``cmd_age``: what
        was applied over [k-1, k))."""
        s = self.sample
        assert s is not None, "start() first"
        return sample_frames(self.k, s, self.beta, self.bias, fuel_cmd_stale,
                             self.drills.active, fail_safe, source, cmd_age)

    def step(self, fuel_cmd: float) -> PlantSample:
        """Apply u[k] over [k, k+1); return sample k+1 (run_closed_loop's order)."""
        self.core.set_actuator_loss(self.beta)
        self.faults.advance(self.k + 1)
        self._apply()
        self.sample = self.core.step(fuel_cmd)
        self.k += 1
        self._levels()
        if self.sample.flags != self.flags:
            self._engine_changed(self.sample)
        return self.sample

    def _engine_changed(self, s: PlantSample) -> None:
        """Each engine flag that rose or fell at this sample: one ``engine_event``."""
        for flag in EngineFlags:
            if flag and (flag in s.flags) != (flag in self.flags):
                self.engine_events.append({
                    # "flag", not "event": structlog's event is the message ("engine_event")
                    "k": self.k, "flag": flag.name.lower(), "active": flag in s.flags,
                    "rpm": round(float(s.x_true[0]), 1),
                    "surge_margin": round(s.surge_margin, 4), "fuel": s.fuel_effective})
        self.flags = s.flags


class PlantProcess:
    """Bus shell around :class:`PlantLoop`."""

    def __init__(
        self,
        loop: PlantLoop,
        bus: can.BusABC,
        *,
        mode: str = "realtime",
        ticks: int | None = None,
        lockstep_timeout: float = 5.0,
        startup_timeout: float = 60.0,
        stale_periods: float = 3.0,
        log: structlog.BoundLogger | None = None,
        keys: KeyRing | None = None,
        failsafe_s: float = 0.1,
        failsafe_rate: float = 50.0,
        freshness_window_s: float = 2.0,
        cmd_deadline_periods: int = CMD_DEADLINE_PERIODS,
        bus_quiet_periods: int = 10,
        handover_s: float = HANDOVER_S,
        start_at: float | None = None,
        drill_receiver: bool = True,
        drill_key_id: str | None = None,
        drill_audit: TextIO | None = None,
    ) -> None:
        self.loop = loop
        #: False (``--no-drill-receiver``): no drill is ever parsed, answered or logged; a
        #: TESTER_DRILL frame that reaches the plant anyway (a bus without filters) is dropped
        #: unread and counted (``drill_frames_ignored``)
        self.drill_receiver = bool(drill_receiver)
        if not self.drill_receiver and loop.drills.enabled:
            raise ValueError("drills enabled without a drill receiver")
        self.drill_key_id = drill_key_id  # the drill key's public name (audit "key_id")
        self.drill_audit = drill_audit  # a JSON-lines stream: every accepted drill
        #: realtime, a resumed run: the wall-clock time (s since the epoch) its start sample
        #: was the run's; the plant resumes that many periods later (its own start-up time)
        self.start_at = start_at
        self.bus = bus
        self.mode = mode
        self.ticks = ticks
        self.lockstep_timeout = lockstep_timeout
        self.startup_timeout = startup_timeout
        self.stale_periods = stale_periods
        self.log = log or structlog.get_logger()
        self.authenticated = keys is not None and keys.has_bus_key
        self.parser = Parser(names=_receives(self.drill_receiver),
                             keys=keys if self.authenticated else None,
                             window_us=round(freshness_window_s * 1e6), on_reject=self._on_reject,
                             fvm=ReceiverFvm("PLANT", peers=["ECU", *(
                                 ["TESTER"] if self.drill_receiver and keys is not None
                                 and keys.has_drill_key else [])],
                                 window_us=round(freshness_window_s * 1e6))
                             if self.authenticated else None,
                             streams=ECU_STREAMS)  # two ECUs: two senders
        self.session = new_session_id()  # the heartbeat's Session: the FV's trip
        self.sender = Sender(bus, on_fix=self._on_fix, keys=keys if self.authenticated else None,
                             trip=self.session)
        self.ecu_session: int | None = None  # the latest heard of the ECU in charge
        self.control = ControlLock(handover_s=handover_s)
        self._control_sent: tuple | None = None
        self._next_control = 0.0
        self._ecu_sessions: set[int] = set()  # every ECU Session heard (bounded)
        self.failsafe_s = failsafe_s
        self.failsafe_rate = failsafe_rate
        if not 0 <= cmd_deadline_periods < TICK_MODULUS // 2:
            raise ValueError(f"cmd_deadline_periods must be 0..{TICK_MODULUS // 2 - 1}, "
                             f"got {cmd_deadline_periods}")
        self.cmd_deadline_periods = int(cmd_deadline_periods)
        self.late_commands = 0  # authentic ECU_FUEL_CMD frames past the deadline: refused
        self.quiet = QuietWatch(bus_quiet_periods * DT)
        self.cmd_age_max = 0  # the oldest command seen, in periods (unsaturated)
        self.idle_fuel = float(loop.core.fuel.min) if hasattr(loop.core, "fuel") else 30.0
        self.fail_safe = False
        self.fail_safe_idle = False
        self.fail_safe_requested = False
        self.fail_safe_ticks = 0
        self.ecu_stopping = False
        self.drill_frames_refused = 0
        self.drill_frames_ignored = 0
        self._drill_id = load_database().get_message_by_name("TESTER_DRILL").frame_id
        self._drill_check = (self.parser.state("TESTER_DRILL").counter_check
                             if self.drill_receiver else None)
        self._started = time.monotonic()
        self._next_hb = 0.0
        self._hb_state = HB_INIT
        self._limited = RateLimited()  # every rejection's log: bounded
        self.ids = SecurityMonitor()  # rejections qualified into security events
        self._fixes: set[tuple[str, str]] = set()
        self.ecu_seen = False
        self.u = float(loop.core.u_trim)  # fuel applied when no command ever came (the trim)
        self.cmd_tick: int | None = None  # Tick of the latest valid command
        self.last_cmd_t: float | None = None
        self.stale = False
        self.stale_ticks = 0
        self.published = 0
        self.republished = 0  # lockstep: sets sent again for an ECU that joined
        # what the valve applied over the interval that ends at the current sample
        self.source = Applied.HOLD
        self.cmd_age = CMD_AGE_NONE
        self.intervals = 0
        self.late_intervals = 0
        self.h_lateness = UsHistogram()
        self.h_apply = UsHistogram()
        self.h_frame_to_cmd = UsHistogram()
        self.h_step = UsHistogram()
        self._starts: dict[int, tuple[float, float]] = {}  # tick -> (interval start, last sent)
        self._answered: int | None = None  # Tick of the latest command that answered in time
        self._apply_s = float("inf")  # apply time of the latest interval's command
        self._step_s = 0.0
        self._deferred: list = []  # truth/timing frames of the current sample not yet sent

    # -- callbacks -------------------------------------------------------------------------
    def _on_reject(self, rej: Rejection) -> None:
        if rej.reason == "unsynced" and rej.name != "TESTER_DRILL":  # before a challenge's
            if self._limited("unsynced:" + rej.name):                 # answer: a start
                self.log.info("frame_unsynced", message=rej.name)
            return
        if rej.name == "TESTER_DRILL":  # a forged, replayed or corrupted drill: refused
            self.drill_frames_refused += 1
            if self._limited("drill_refused"):  # (a flood on 0x500 wrote 32 727 lines)
                self.log.warning("drill_refused", reason=f"frame {rej.reason}",
                                 data=rej.data.hex(), refused_frames=self.drill_frames_refused)
        if self._limited("frame_rejected"):
            self.log.warning("frame_rejected", message=rej.name, reason=rej.reason,
                             data=rej.data.hex(), rejected=self._limited.counts["frame_rejected"])
        if (ev := self.ids.record(rej.name, rej.reason, rej.t)) is not None:
            report_security_event(ev, self.log,
                                  lambda v: self.sender.send("PLANT_SECURITY_EVENT", v))

    def _on_fix(self, message: str, signal: str, value: float) -> None:
        if (message, signal) not in self._fixes:
            self._fixes.add((message, signal))
            self.log.warning("value_fixed", message=message, signal=signal, value=repr(value))

    # -- frames ----------------------------------------------------------------------------
    def heartbeat(self, now: float, state: int | None = None, force: bool = False) -> None:
        if state is not None:
            self._hb_state = state
        if force or now >= self._next_hb:
            self.sender.send(*heartbeat_frame(self._hb_state, now - self._started,
                                              self.loop.drills.enabled, self.session))
            self._next_hb = now + (0.5 if self._hb_state == HB_INIT else 1.0)
        self.announce(now)

    def publish(self, t_start: float | None = None, defer: bool = False) -> None:
        """Send the current sample's frames; ``t_start`` (monotonic): the start of the
        interval that begins with it, for the apply time of the command answering it. With
        ``defer`` only the ECU's set (PLANT_APPLIED, the five sensors) goes out now, the truth
        frames at :meth:`flush` (once the command is in: nothing but the set and its answer
        is on the bus in between)."""
        frames = self.loop.frames(self.stale, self.fail_safe, self.source, self.cmd_age)
        for name, values in frames[:SET_FRAME_COUNT]:
            self.sender.send(name, values)
        self.published += 1
        if t_start is not None:
            starts = self._starts
            starts[self.loop.k % TICK_MODULUS] = (t_start, time.monotonic())
            if len(starts) > 16:
                del starts[next(iter(starts))]
        self._deferred.extend(frames[SET_FRAME_COUNT:])
        if not defer:
            self.flush()

    def republish(self) -> None:
        """Lockstep: send the current sample's set again (PLANT_APPLIED and the five sensors,
        not the truth frames), for an ECU that joined while the plant waited."""
        for name, values in self.loop.frames(self.stale, self.fail_safe, self.source,
                                             self.cmd_age)[:SET_FRAME_COUNT]:
            self.sender.send(name, values)
        self.republished += 1
        self.log.info("sample_republished", k=self.loop.k, republished=self.republished)

    def flush(self) -> None:
        """Send the deferred truth (and timing) frames of the current sample."""
        while self._deferred:
            self.sender.send(*self._deferred.pop(0))

    def _answer(self, tick: int, now: float) -> None:
        """A valid command for ``tick`` arrived at ``now``: its apply and round-trip times."""
        start = self._starts.pop(tick, None)
        if start is None:
            return
        self.h_apply.record_s(now - start[0])
        self.h_frame_to_cmd.record_s(now - start[1])
        if tick == self.loop.k % TICK_MODULUS:  # answers the interval now running
            self._answered = tick
            self._apply_s = now - start[0]

    def _interval(self, fail_safe: bool) -> None:
        """What the valve applies over [k, k+1), decided at its start (the deadline)."""
        k = self.loop.k % TICK_MODULUS
        if fail_safe:
            src, age = Applied.FAIL_SAFE, CMD_AGE_NONE
        elif self.cmd_tick is None or self.stale:
            src = Applied.HOLD
            age = CMD_AGE_NONE if self.cmd_tick is None else (k - self.cmd_tick) % TICK_MODULUS
        else:  # an older command within the deadline is LATE; beyond it the valve holds it
            age = (k - self.cmd_tick) % TICK_MODULUS
            src = (Applied.COMMAND if age == 0 else Applied.LATE
                   if age <= self.cmd_deadline_periods else Applied.HOLD)
        self.source, self.cmd_age = src, min(age, CMD_AGE_NONE)
        self.intervals += 1
        self.late_intervals += src is not Applied.COMMAND
        if self._answered != k:
            self._apply_s = float("inf")

    def timing(self) -> dict:
        """The timing summary of the run so far (the ``stopped`` event's ``timing``)."""
        n = self.intervals
        return {"lateness_us": self.h_lateness.summary(), "apply_us": self.h_apply.summary(),
                "frame_to_cmd_us": self.h_frame_to_cmd.summary(),
                "step_us": self.h_step.summary(), "intervals": n,
                "late_intervals": self.late_intervals,
                "applied_late_fraction": round(self.late_intervals / n, 6) if n else None}

    def receive(self, msg: can.Message, now: float) -> Frame | None:
        """Check one frame; drills are handled here; returns accepted fuel-command frames."""
        if self._drill_check is None:
            if msg.arbitration_id == self._drill_id:  # no drill receiver: dropped unread,
                self.drill_frames_ignored += 1    # before anything notices it (not even the
                return None                       # bus-quiet watch)
        else:
            self._drill_check.reset()  # any counter accepted on drills (MAC + freshness)
        if (ev := self.quiet.heard(now)) is not None:
            self.log.info(ev[0], **ev[1], k=self.loop.k)
        frame = self.parser.update(msg, now, monotonic_us())
        self.sender.service(self.parser)  # challenges it raised, answers to challenges
        if frame is None:
            return None
        if frame.name == "ECU_FUEL_CMD":
            verdict = self.control.admit(int(frame.signals["SessionTag"]), now)
            self.announce(now)
            if verdict is Verdict.ADMIT:
                return frame
            if self._limited("command_refused"):
                self.log.warning("command_refused", reason=verdict.name.lower(),
                                 tag=int(frame.signals["SessionTag"]),
                                 in_charge=self.control.in_charge, k=self.loop.k,
                                 refused=self.session_refused)
            return None
        if frame.name == "ECU_HEARTBEAT":
            sg = frame.signals
            session, state = int(sg["Session"]), int(sg["State"])
            if session not in self._ecu_sessions and len(self._ecu_sessions) < 64:
                self._ecu_sessions.add(session)
                if not self.ecu_seen:
                    self.log.info("ecu_seen", state=state, session=session)
                else:  # a restarted ECU, or a second one
                    self.log.warning("ecu_restart", previous_session=self.ecu_session,
                                     session=session, sessions=len(self._ecu_sessions))
            self.ecu_seen = True
            self.control.heartbeat(session, now)
            in_charge = self.control.in_charge
            if in_charge is None or session_tag(session) == in_charge:
                # only the ECU in charge stopping means the valve has lost its controller
                self.ecu_session = session
                self.ecu_stopping = state == HB_STOPPING
            self.announce(now)
        elif frame.name == "TESTER_DRILL":
            self._drill(frame, now)
        return None

    @property
    def session_refused(self) -> int:
        """Authentic commands refused because another session is in charge (or a tag
        collision): the ``session`` rejections."""
        return self.control.refused

    def announce(self, now: float) -> None:
        """Log what the control lock decided and send ``PLANT_CONTROL``: at once on a change,
        else at 1 Hz (10 Hz while the alarm or a collision stands)."""
        lock = self.control
        lock.check(now)
        while lock.events:
            event, fields = lock.events.pop(0)
            level = (self.log.info if event in ("control_locked", "second_controller_cleared",
                                                "session_tag_collision_cleared")
                     else self.log.error if event == "session_tag_collision"
                     else self.log.warning)
            level(event, **fields, k=self.loop.k)
        if lock.in_charge is None:
            return
        state = lock.state()
        if state != self._control_sent or now >= self._next_control:
            self.sender.send(*control_frame(lock.signals()))
            self._control_sent = state
            self._next_control = now + (0.1 if lock.alarm or lock.collision else 1.0)

    def _drill(self, frame: Frame, now: float) -> None:
        sg = frame.signals
        d = self.loop.drills
        before = d.snapshot()
        res = d.handle(int(sg["Command"]), int(sg["Target"]), int(sg["Kind"]),
                       float(sg["Magnitude"]), now)
        fields = {"command": int(sg["Command"]), "target": int(sg["Target"]), "kind": int(sg["Kind"]),
                      "magnitude": float(sg["Magnitude"]), "result": res.result.name,
                      "reason": res.reason, "armed": d.armed, "k": self.loop.k}
        accepted = res.result is Result.ACCEPTED
        shown = accepted or self._limited("drill_refused")  # refusals: at the log's rate
        if shown and not self._audit(frame, fields) and accepted:
            d.restore(before)  # no drill without its audit line: undone, refused
            d.refused += 1
            res = DrillResult(Result.REFUSED_INVALID, res.command,
                              "the drill audit trail cannot be written")
            fields.update(result=res.result.name, reason=res.reason, armed=d.armed)
            accepted = False
        self.sender.send(*ack_frame(res.result, res.command, d.armed))
        if accepted:
            self.log.info("drill", **fields, key_id=self.drill_key_id)
        elif shown:
            self.log.warning("drill_refused", **fields, key_id=self.drill_key_id)

    def _audit(self, frame: Frame, fields: dict) -> bool:
        """One JSON line in the drill audit trail (``--drill-audit``): who (the drill key's
        :func:`~turbojet_shared.keys.key_id`), what (the command as decoded -- the raw values
        and their names -- and the plant's answer), when (UTC wall clock, the plant's sample
        k, the frame's freshness value). Every accepted drill; refused ones at the rate the
        log allows. Flushed per line; False when the line could not be written (a full disk:
        the caller refuses the drill rather than run one nobody can account for)."""
        if self.drill_audit is None:
            return True
        target = fields["target"]
        rec = {"utc": _utc_now(), "key_id": self.drill_key_id, "freshness": frame.fv,
               "plant_session": self.session, **fields,
               "command_name": _enum_name(Command, fields["command"]),
               "target_name": DRILL_TARGETS[target] if 0 <= target < len(DRILL_TARGETS) else None,
               "injects_left": self.loop.drills.injects_left}
        try:
            self.drill_audit.write(json.dumps(rec, sort_keys=True) + "\n")
            self.drill_audit.flush()
        except (OSError, ValueError) as exc:  # ValueError: a closed stream
            if self._limited("drill_audit_failed"):
                self.log.error("drill_audit_failed", error=str(exc), k=self.loop.k)
            return False
        return True

    def tick_age(self, tick: int) -> int:
        """How many periods ago the sample that ``tick`` answers was published (0: the
        current one); negative for a Tick the plant has not published yet."""
        age = (self.loop.k - int(tick)) % TICK_MODULUS
        return age - TICK_MODULUS if age >= TICK_MODULUS // 2 else age

    def _late(self, tick: int) -> bool:
        """True (and counted, logged at a bounded rate) if a command for ``tick`` is past
        the deadline: it answers a sample more than ``cmd_deadline_periods`` old, one not yet
        published, or one older than the command in force while that is itself within the
        deadline (an older one says nothing: after 327 s without commands its Tick reads as
        the future)."""
        age = self.tick_age(tick)
        self.cmd_age_max = max(self.cmd_age_max, age)
        held = None if self.cmd_tick is None else self.tick_age(self.cmd_tick)
        if not (held is not None and 0 <= held <= self.cmd_deadline_periods):
            held = None
        if 0 <= age <= self.cmd_deadline_periods and (held is None or age <= held):
            return False
        self.late_commands += 1
        if self._limited("command_late"):
            self.log.warning("command_late", tick=int(tick), k=self.loop.k, age_periods=age,
                             deadline_periods=self.cmd_deadline_periods,
                             late_commands=self.late_commands)
        return True

    def _accept_cmd(self, frame: Frame, now: float) -> bool:
        """A command is applied only with CmdValid = 1 (CmdValid = 0 never is); FailSafe = 1
        asks for the fail-safe schedule at once. A command past its deadline (:meth:`_late`)
        is not applied: it says nothing about now. A hold (CmdValid = 0) carries the Tick of
        the ECU's last step, by design older than the deadline: it is judged by its
        authenticated freshness only, and a fail-safe request -- the safe direction -- is
        obeyed whenever it comes."""
        sg = frame.signals
        if not int(sg["CmdValid"]):
            if int(sg.get("FailSafe", 0)) and not self.fail_safe_requested:
                self.fail_safe_requested = True
            return False
        if self._late(int(sg["Tick"])):
            return False
        self.fail_safe_requested = False
        self.u = float(sg["FuelCmd"])
        self.cmd_tick = int(sg["Tick"])
        self.last_cmd_t = now
        self._answer(self.cmd_tick, now)
        if self.fail_safe:
            self.fail_safe = self.fail_safe_idle = False
            self.log.info("fail_safe_cleared", k=self.loop.k, fuel=self.u)
        return True

    def quiet_check(self, now: float) -> None:
        """Say once when the bus has gone quiet (:class:`QuietWatch`): no frame from anyone,
        which is more than commands that stopped."""
        if (ev := self.quiet.check(now)) is not None:
            (self.log.info if self.ecu_stopping else self.log.warning)(
                ev[0], **ev[1], k=self.loop.k, ecu_stopping=self.ecu_stopping)

    def _enter_fail_safe(self, reason: str, age_s: float | None) -> None:
        self.fail_safe = True
        self.fail_safe_idle = False
        self.log.warning("fail_safe", k=self.loop.k, reason=reason,
                         command_age_s=None if age_s is None else round(age_s, 3),
                         held_fuel=round(self.u, 4), idle_fuel=self.idle_fuel,
                         rate_g_s2=self.failsafe_rate)

    def _fail_safe_fuel(self) -> float:
        """One tick of the safe schedule: towards idle at ``failsafe_rate``."""
        step = self.failsafe_rate * DT
        if self.u > self.idle_fuel:
            self.u = max(self.idle_fuel, self.u - step)
        else:
            self.u = min(self.idle_fuel, self.u + step)
        if self.u == self.idle_fuel and not self.fail_safe_idle:
            self.fail_safe_idle = True
            self.log.info("fail_safe_idle", k=self.loop.k, fuel=self.u)
        self.fail_safe_ticks += 1
        return self.u

    def _step(self, u: float) -> None:
        """One plant step; the engine's surge, flameout, overspeed and solver failures are
        logged as they start and end (never silent, never an exception out of the loop)."""
        t0 = time.perf_counter()
        self.loop.step(u)
        self._step_s = time.perf_counter() - t0
        self.h_step.record_s(self._step_s)
        events = self.loop.engine_events
        while events:
            ev = events.pop(0)
            (self.log.warning if ev["active"] else self.log.info)("engine_event", **ev)

    # -- loops -----------------------------------------------------------------------------
    def run(self, stop: StopFlag | None = None) -> int:
        stop = stop or StopFlag()
        sc = self.loop.scenario
        self.log.info("started", mode=self.mode, scenario=sc.name, ticks=self.ticks,
                      start_k=self.loop.start_k,
                      drills_enabled=self.loop.drills.enabled, session=self.session,
                      authenticated=self.authenticated)
        rc = 0
        try:
            if self.mode == "lockstep":
                rc = self._run_lockstep(stop)
            else:
                rc = self._run_realtime(stop)
        finally:
            self.heartbeat(time.monotonic(), HB_STOPPING, force=True)
            d = self.loop.drills
            self.log.info("stopped", samples=self.published, k=self.loop.k,
                          stale_ticks=self.stale_ticks, fail_safe_ticks=self.fail_safe_ticks,
                          signal=stop.signal, session=self.session,
                          drills={"receiver": self.drill_receiver, "accepted": d.accepted,
                                  "refused": d.refused,
                                  "frames_refused": self.drill_frames_refused,
                                  "frames_ignored": self.drill_frames_ignored},
                          frames=frame_counts(self.parser.stats(), late=self.late_commands,
                                              session=self.session_refused),
                          late_commands=self.late_commands, security=self.ids.summary(),
                          control=self.control.summary(), republished=self.republished,
                          bus_quiet=self.quiet.summary(time.monotonic()),
                          cmd_age_max_periods=self.cmd_age_max,
                          parser=self.parser.stats(), timing=self.timing())
        return rc

    def _wait_for_ecu(self, stop: StopFlag) -> bool:
        deadline = time.monotonic() + self.startup_timeout
        while not self.ecu_seen and not stop.set:
            now = time.monotonic()
            if now > deadline:
                self.log.error("ecu_not_seen", waited_s=self.startup_timeout)
                return False
            self.heartbeat(now)
            msg = self.bus.recv(timeout=0.05)
            if msg is not None:
                self.receive(msg, time.monotonic())
        return self.ecu_seen

    def _start_loop(self) -> int | None:
        """The run's first sample (a resumed run's at ``start_k``) and the valve where it
        stands; an exit code instead when there is nothing to run: 0 the resume is past the
        run's end, 2 no steady state to resume at."""
        loop = self.loop
        if self.ticks is not None and loop.start_k >= self.ticks:
            self.log.warning("resume_too_late", start_k=loop.start_k, ticks=self.ticks)
            return 0
        try:
            loop.start()
        except ValueError as exc:  # (ClmError is one)
            self.log.error("resume_failed", start_k=loop.start_k, reason=str(exc))
            return 2
        if loop.start_k:
            self.log.info("resumed", start_k=loop.start_k)
        self.u = float(loop.sample.fuel_applied)  # a resumed plant's valve: where it stands
        return None

    def sync_start(self, stop: StopFlag) -> None:
        """Challenge the peers, saying Hello, and wait (wire/fvm.py START_WAIT_US, 0.2 s)
        until they answered and this plant answered their challenge back: before its first
        frame, so a restarted plant's frames verify at once at a running ECU."""
        synchronise_at_start(self.parser, self.sender, self.bus, self.receive, stop)

    def _run_lockstep(self, stop: StopFlag) -> int:
        self.sync_start(stop)
        self.heartbeat(time.monotonic(), HB_INIT, force=True)
        if not self._wait_for_ecu(stop):
            return 0 if stop.set else 3
        self.heartbeat(time.monotonic(), HB_RUNNING, force=True)
        loop, bus = self.loop, self.bus
        if (rc := self._start_loop()) is not None:
            return rc
        n = self.ticks
        while not stop.set:
            self.publish(time.monotonic())
            want = loop.k % TICK_MODULUS
            deadline = time.monotonic() + self.lockstep_timeout
            sent = time.monotonic()
            while True:
                msg = bus.recv(timeout=0.1)
                now = time.monotonic()
                if now - sent >= self.control.handover_s and self.control.other_heard(now):
                    # the ECU in charge is silent and another is there: it can only answer
                    # (and take over) a sample it has seen, so the set goes out again
                    self.republish()
                    sent = now
                if msg is not None:
                    frame = self.receive(msg, now)
                    if frame is not None and int(frame.signals["Tick"]) == want \
                            and self._accept_cmd(frame, now):
                        break
                if stop.set:
                    return 0
                self.quiet_check(now)
                if now > deadline or self.ecu_stopping or self.fail_safe_requested:
                    if now > deadline:
                        self.log.error("lockstep_timeout", k=loop.k,
                                       waited_s=self.lockstep_timeout)
                    reason = ("no fuel command within the lockstep timeout" if now > deadline
                              else "the ECU is stopping" if self.ecu_stopping
                              else "the ECU requested the fail-safe")
                    self._fail_safe_tail(stop, reason, now - self.last_cmd_t
                                         if self.last_cmd_t is not None else None)
                    return 3
                self.heartbeat(now)
            self.heartbeat(now)
            if n is not None and loop.k + 1 >= n:
                break
            self._interval(False)
            self._step(self.u)
        return 0

    def _fail_safe_tail(self, stop: StopFlag, reason: str, age_s: float | None) -> None:
        """Lockstep without an ECU: the fail-safe schedule on the wall clock until idle fuel
        is reached (+0.5 s), sending samples with FailSafe = 1."""
        self._enter_fail_safe(reason, age_s)
        rk = Ratekeeper(DT)
        after_idle = round(0.5 / DT)
        while not stop.set and after_idle > 0:
            while (left := rk.remaining) > 0:
                msg = self.bus.recv(timeout=left)
                if msg is not None:
                    self.receive(msg, time.monotonic())
            rk.keep_time()
            self._interval(True)
            self._step(self._fail_safe_fuel())
            self.publish()
            self.heartbeat(time.monotonic())
            if self.fail_safe_idle:
                after_idle -= 1

    def _run_realtime(self, stop: StopFlag) -> int:
        loop, bus = self.loop, self.bus
        self.sync_start(stop)
        self.heartbeat(time.monotonic(), HB_RUNNING, force=True)
        rk = Ratekeeper(DT)
        stale_after = self.stale_periods * DT
        self.last_cmd_t = time.monotonic()
        if self.start_at is not None and loop.start_k:  # the run went on while we started
            loop.start_k += max(0, round((time.time() - self.start_at) / DT))
        if (rc := self._start_loop()) is not None:
            return rc
        self.publish(time.monotonic(), defer=True)
        n = self.ticks
        reported = 0
        while not stop.set and (n is None or loop.k + 1 < n):
            while (left := rk.remaining) > 0:
                msg = bus.recv(timeout=left)
                if msg is not None:
                    now = time.monotonic()
                    frame = self.receive(msg, now)
                    if frame is not None and self._accept_cmd(frame, now) \
                            and self._answered == loop.k % TICK_MODULUS:
                        self.flush()  # the sample is answered: its truth frames now
            self.flush()
            lateness = rk.keep_time()
            now = time.monotonic()
            self.h_lateness.record_s(lateness)
            overrun = rk.overruns != reported
            if overrun:
                reported = rk.overruns
                self.log.warning("overrun", lateness_ms=round(lateness * 1e3, 3),
                                 overruns=rk.overruns, k=loop.k)
            self.quiet_check(now)
            age = now - self.last_cmd_t
            stale = age > stale_after
            if stale != self.stale:
                (self.log.warning if stale else self.log.info)(
                    "fuel_cmd_stale" if stale else "fuel_cmd_live", k=loop.k,
                    last_cmd_tick=self.cmd_tick)
                self.stale = stale
            self.stale_ticks += stale
            if not self.fail_safe and (age >= self.failsafe_s or self.fail_safe_requested):
                self._enter_fail_safe("the ECU requested the fail-safe"
                                      if self.fail_safe_requested and age < self.failsafe_s
                                      else "no valid fuel command", age)
            self._interval(self.fail_safe)
            apply_s = self._apply_s
            self._step(self._fail_safe_fuel() if self.fail_safe else self.u)
            self.publish(now, defer=True)
            self._deferred.append(plant_timing_frame(lateness, apply_s, self._step_s, overrun))
            self.heartbeat(now)
        self.flush()
        return 0
