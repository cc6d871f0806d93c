"""The ECU process: the 100 Hz loop around :class:`~ecu.core.EcuCore` on a CAN bus.

Modes:

**lockstep** (frame-driven, deterministic): the core steps as soon as the sample's set (the five
``PLANT_SENS_*`` frames and ``PLANT_APPLIED`` of a Tick) has arrived (CRC and counter good); there is no time
freshness check (time is the Tick). A Tick whose set never completes is skipped (the plant,
waiting for the answer, times out). Older or repeated Ticks are ignored.

Every frame is authenticated (SecOC MAC + freshness, :mod:`turbojet_shared.wire.secoc`) before
anything else looks at it. A plant restart is recognised from the authenticated ``Session`` of
``PLANT_HEARTBEAT`` (a new value: ``plant_restart`` event; Ticks unwrapped afresh from the
next set: a plant resuming the run -- its Tick ahead of the last step, ``plant_resumed`` -- is
a gap to the core, which keeps its decisions and learned health and re-synchronises; a new run
-- the Tick went back -- gets a fresh core, ``plant_new_run``), never from a Tick jump. A
sensor set whose Tick is not ahead of the last step, or further ahead than the time since then
allows (``Tick window``: 10 + 2 x elapsed/10 ms), is
rejected (``stale``): a spoofed or replayed Tick can neither reset the core nor move it. The
elapsed time is the plant's own, from the authenticated freshness values of the sets (so a
backlog arriving at once after a delay on the bus is not refused), else the receive times.

Each accepted set goes through the plausibility check (:mod:`ecu.plausibility`): an implausible
sample is dropped (NaN, counted as ``range``).

**realtime** (sample -> compute -> actuate, as a FADEC's cycle): the core steps on sample k as
soon as k's complete, fresh set has arrived, and the command goes out at once, so it reaches the
plant well before sample k+1 whatever the two processes' start times (the phase of the plant's
clock does not matter). A backlog (sets that arrived together after a stall) is stepped oldest
first, at most ``max_catchup``; older ones are dropped and counted as ``skipped``. A set whose
samples the plant sent more than ``sample_deadline_periods`` ago (its authenticated freshness
value against this ECU's clock) is not stepped at all (``late``, ``set_late``): a command
from it would answer a sample past the plant's deadline.
The ECU's own 10 ms clock (a :class:`~turbojet_shared.realtime.Ratekeeper` on absolute
deadlines) is the **watchdog** for missing or late sets. It is phased half a period away from
the sets' arrival (re-phased whenever a set lands within a quarter period of it: ``watchdog_phased``
events), so its wake-up never waits behind a step and its lateness is the OS's alone. At each
watchdog deadline: when no new set has arrived for more than ``stale_periods`` periods, it sends
a hold batch (Mode
DEGRADED_STALE_INPUT, the last command with CmdValid = 0) until sets arrive again; once the
input has been missing for ``failsafe_s`` (0.1 s) those frames carry FailSafe = 1 (a
``fail_safe`` event), asking the plant for its fail-safe fuel schedule.

Either way the core gets exactly the decoded sensor values at t = k * 0.01 s, with k the
unwrapped Tick, and the fuel the plant's valve applied over [k-1, k) (``PLANT_APPLIED``), so
lockstep results equal the offline simulator's, and a command that reached the plant late is
a known delay to the estimators, not a fault. Every step sends ``ECU_FUEL_CMD`` at once, then
the rest of the batch of :mod:`ecu.frames` (``ECU_STATUS`` first, ``ECU_TIMING`` last): in
lockstep right after it, in realtime at the next watchdog wake-up (half a period later, so that
nothing but the command is on the bus between a sample and its answer). ECU_TIMING carries the watchdog's wake-up lateness (realtime; 0 in
lockstep), the sample -> command latency (first frame of the set received -> ECU_FUEL_CMD sent),
the compute time of ``EcuCore.step`` and an overrun flag (realtime: a watchdog deadline missed by
more than a period; lockstep: a step whose compute time exceeded 10 ms). The same three are
kept in HdrHistograms and logged in ``stopped`` (``timing``) with ``ticks_per_s`` over the
running span and the count of sets whose fuel was not the command for their interval
(``applied_late``).

structlog JSON events: ``started``, ``fault_detected`` / ``fault_isolated`` / ``fault_cleared``
(whatever the supervisor reports in ``status.events``), ``mode_changed``, ``overrun``,
``frame_rejected``, ``value_fixed`` (a non-finite or out-of-range value made sendable),
``sample_dropped`` (plausibility), ``tick_rejected``, ``set_late``, ``sample_gap`` (then the
core's ``resync`` / ``resync_settled``), ``plant_restart`` (then ``plant_resumed`` or
``plant_new_run``), ``not_in_charge`` / ``in_charge``
(the plant's ``PLANT_CONTROL`` names another session / this one again: a standby's commands
carry its own ``SessionTag`` and are refused by the plant, its integrator tracks the valve, it
sends no tester frames), ``session_tag_collision``,
``fail_safe``,
``development_key`` / ``key_loaded``, ``stopped`` (with counts: ``frames`` =
``{rx, accepted, rejected: {unknown_id, dlc, crc, mac, freshness, late, counter, range,
stale}}``).
"""

from __future__ import annotations

import contextlib
import math
import time

import can
import numpy as np
import structlog

from ecu import nvm
from ecu.core import EcuCore, design_model
from ecu.frames import (
    SENSOR_MESSAGES,
    SET_MESSAGES,
    SensorAssembler,
    SensorSet,
    command_tag,
    heartbeat_frame,
    hold_frames,
    step_frames,
    timing_frame,
)
from ecu.plausibility import PlausibilityChecker
from ecu.settings import EcuSettings
from ecu.status import Mode
from turbojet_shared.bus import Sender, monotonic_us, synchronise_at_start
from turbojet_shared.keys import new_session_id
from turbojet_shared.model import TS
from turbojet_shared.realtime import (
    DT,
    TICK_MODULUS,
    QuietWatch,
    Ratekeeper,
    RateLimited,
    StopFlag,
)
from turbojet_shared.scenario import Scenario, load_scenario
from turbojet_shared.timing import UsHistogram
from turbojet_shared.wire.codec import (
    SYNC_MESSAGES,
    Parser,
    Rejection,
    frame_counts,
    load_database,
)
from turbojet_shared.wire.fvm import ReceiverFvm
from turbojet_shared.wire.ids import SecurityMonitor, report_security_event
from turbojet_shared.wire.secoc import KeyRing

__all__ = ["HB_INIT", "HB_RUNNING", "HB_STOPPING", "EcuProcess", "receive_ids"]

HB_INIT, HB_RUNNING, HB_STOPPING, HB_FAULT = 0, 1, 2, 3
_PLANT_HB = "PLANT_HEARTBEAT"
_PLANT_CONTROL = "PLANT_CONTROL"
#: Tick window: a set may be at most JUMP_TICKS + 2 x (elapsed / 10 ms) ahead of the last step.
JUMP_TICKS = 10


def receive_ids() -> list[int]:
    """What the ECU listens to (bus filters): a sample's set, the plant heartbeat and
    control, and the freshness synchronisation."""
    db = load_database()
    return [db.get_message_by_name(n).frame_id
            for n in (*SET_MESSAGES, _PLANT_HB, _PLANT_CONTROL, *sorted(SYNC_MESSAGES))]



class EcuProcess:
    """ECU loop on ``bus`` with ``settings``; :meth:`run` until stopped or the duration ends."""

    def __init__(
        self,
        settings: EcuSettings,
        bus: can.BusABC,
        log: structlog.BoundLogger | None = None,
        scenario: Scenario | None = None,
        keys: KeyRing | None = None,
    ) -> None:
        self.settings = settings
        self.bus = bus
        self.log = log or structlog.get_logger()
        self._limited = RateLimited()
        self.ids = SecurityMonitor()  # rejections qualified into security events
        scenario = scenario or load_scenario(settings.scenario)
        cfg = settings.core
        self.core = EcuCore(design_model(cfg, TS), scenario.reference, cfg)
        self.u_hold = float(self.core.model.u0)
        keys = keys if keys is not None else KeyRing(None)
        self.authenticated = keys.has_bus_key
        self.parser = Parser(names=[*SET_MESSAGES, _PLANT_HB, _PLANT_CONTROL], keys=keys if
                             keys.has_bus_key else None,
                             window_us=round(settings.freshness_window_s * 1e6),
                             fvm=ReceiverFvm("ECU", peers=["PLANT"], window_us=round(
                                 settings.freshness_window_s * 1e6)) if keys.has_bus_key
                             else None,
                             unchecked_ranges=SENSOR_MESSAGES, on_reject=self._on_reject)
        self.session = new_session_id(tagged=True)  # the heartbeat's Session: the FV's trip
        self.sender = Sender(bus, on_fix=self._on_fix, keys=keys if keys.has_bus_key else None,
                             trip=self.session)
        self.plant_session: int | None = None
        #: what the plant's PLANT_CONTROL last said: True (it obeys this ECU), False (another
        #: session is in charge: this one is a standby whose commands are refused), None
        #: (not said yet)
        self.in_charge: bool | None = None
        self.standby_steps = 0  # steps while another session was in charge
        self._collision = False  # PLANT_CONTROL says another ECU shares this tag
        self.assembler = SensorAssembler()
        self.plausibility = PlausibilityChecker()
        self.stale_sets = 0
        self.stale_frames = 0
        self.late_sets = 0  # sets whose samples were past the deadline when they came
        self.resyncs = 0  # re-synchronisations of the core with the engine (after gaps)
        self.quiet = QuietWatch(settings.bus_quiet_periods * DT)
        self.plant_stopping = False  # its STOPPING heartbeat: a quiet bus is then expected
        self.unusable = 0
        self.fail_safe = False
        self.last_sent_us: int | None = None
        self.last_k: int | None = None
        self.last_tick = 0
        self.last_set_t: float | None = None
        self.mode: Mode | None = None
        self.steps = 0
        self.skipped = 0
        self.holds = 0
        self.restarts = 0
        #: (last_k, last_tick) before the plant restarted, until its first set; that set
        #: resumed the run (:meth:`_join_plant`)
        self._before_restart: tuple[int, int] | None = None
        self._resumed = False
        self.overruns = 0
        self._started = time.monotonic()
        self._next_hb = 0.0
        self._hb_state = HB_INIT
        self._ready: list[SensorSet] = []
        #: steps whose command went out but whose status frames wait for the watchdog
        self._deferred: list[tuple[list, float, float]] = []
        self.h_lateness = UsHistogram()
        self.h_latency = UsHistogram()
        self.h_compute = UsHistogram()
        self.h_set = UsHistogram()  # a set's first frame -> its last: the bus's share
        self.applied_late = 0  # sets whose interval was not driven by its own command
        self.watchdog_phased = 0
        self._lateness = 0.0  # the watchdog's latest wake-up lateness (realtime)
        self._overrun_flag = False  # an overrun not yet reported in an ECU_TIMING frame
        self._t_first_step: float | None = None
        self._t_last_step: float | None = None
        # -- non-volatile memory (ecu/nvm.py): a predecessor's core, applied at once; the
        # plant's heartbeat then says whether it is this run's. Saves while in charge
        self.keys = keys
        self.nvm_saves = 0
        self.nvm_restored: dict | None = None
        #: the plant session the applied record was saved in, until a heartbeat confirms it
        self._nvm_check: int | None = None
        self._nvm_next = 0.0
        self._nvm_saved_k: int | None = None
        if settings.state_file is not None and settings.state_file.exists():
            self._nvm_restore(settings.state_file)

    # -- logging callbacks --------------------------------------------------------------
    def _on_reject(self, rej: Rejection) -> None:
        if rej.reason == "unsynced":  # before the sender answered a challenge: a start
            if self._limited("unsynced:" + rej.name):
                self.log.info("frame_unsynced", message=rej.name)
            return
        if self._limited("reject:" + rej.name + rej.reason):
            self.log.warning("frame_rejected", message=rej.name, reason=rej.reason,
                             data=rej.data.hex())
        if (ev := self.ids.record(rej.name, rej.reason, rej.t)) is not None:
            report_security_event(ev, self.log,
                                  lambda v: self._send("ECU_SECURITY_EVENT", v))

    def _on_fix(self, message: str, signal: str, value: float) -> None:
        if self._limited("fix:" + message + signal):
            self.log.warning("value_fixed", message=message, signal=signal, value=repr(value))

    # -- frames -------------------------------------------------------------------------
    def _send(self, name: str, values: dict) -> None:
        self.sender.send(name, values)

    def heartbeat(self, now: float, state: int | None = None, force: bool = False) -> None:
        if state is not None:
            self._hb_state = state
        if force or now >= self._next_hb:
            self._send(*heartbeat_frame(self._hb_state, now - self._started, self.session))
            self._next_hb = now + self.settings.heartbeat_s

    def receive(self, msg: can.Message, now: float, now_us: int | None = None) -> None:
        """Check one received frame; completed sensor sets are queued for stepping."""
        if (ev := self.quiet.heard(now)) is not None:
            self.log.info(ev[0], **ev[1])
        frame = self.parser.update(msg, now, monotonic_us() if now_us is None else now_us)
        self.sender.service(self.parser)  # challenges it raised, answers to challenges
        if frame is None:
            return
        if frame.name == _PLANT_HB:
            session = int(frame.signals["Session"])
            if self.plant_session is not None and session != self.plant_session:
                self._restart(session)
            self.plant_session = session
            if self._nvm_check is not None:
                self._nvm_apply(session)
            self.plant_stopping = int(frame.signals["State"]) == HB_STOPPING
            if int(frame.signals["State"]) == HB_INIT:  # a plant waiting for us: answer now
                self.heartbeat(now, force=True)
            return
        if frame.name == _PLANT_CONTROL:
            self._control(frame.signals)
            return
        sset = self.assembler.add(frame)
        if sset is not None:
            self._ready.append(sset)

    def _control(self, sg: dict) -> None:
        """PLANT_CONTROL: which session the plant obeys. Not this one: a ``not_in_charge``
        warning, and the core takes the valve's fuel as not its own (its integrator tracks
        it, as in the plant's fail-safe), so it can take over bumplessly; it sends its
        commands only (no tester frames). A collision on this ECU's tag is said once."""
        tag = int(sg["InCharge"])
        now_in = None if tag == 0 else tag == command_tag(self.session)
        collision = bool(sg["Collision"]) and now_in is True
        if collision and not self._collision:
            self.log.error("session_tag_collision", tag=tag, session=self.session,
                           action="another ECU shares this SessionTag: the plant obeys "
                           "neither; restart one of them (it draws a new Session)")
        self._collision = collision
        if now_in is False and self.in_charge is not False:
            self.log.warning("not_in_charge", in_charge_tag=tag,
                             tag=command_tag(self.session), session=self.session,
                             alarm=bool(sg["Alarm"]), collision=bool(sg["Collision"]),
                             k=self.last_k)
        elif now_in is True and self.in_charge is False:
            self.log.info("in_charge", tag=tag, session=self.session, k=self.last_k)
        self.in_charge = now_in

    # -- stepping -----------------------------------------------------------------------
    def _tick_window(self, tick: int, now: float, sent_us: int | None = None) -> int | None:
        """The sample index k of ``tick`` if it is inside the Tick window, else None."""
        if self.last_k is None:
            if self._before_restart is not None:  # a restarted plant's first set
                return self._join_plant(tick, now, sent_us)
            base = None if self.nvm_restored is None else self.nvm_restored["saved_k"]
            if base is not None:  # a restored core: its run's k, past any Tick wrap
                d = (int(tick) - base) % TICK_MODULUS
                if d < TICK_MODULUS // 2:
                    return base + d
            return int(tick) % TICK_MODULUS
        d = (int(tick) - self.last_tick) % TICK_MODULUS
        if 0 < d <= self._allowed_jump(now, sent_us):
            return self.last_k + d
        return None

    def _allowed_jump(self, now: float, sent_us: int | None) -> int:
        """How far ahead of the last step a set's Tick may be: JUMP_TICKS + 2 x the periods
        since it (the plant's authenticated clock when both sets carry one -- across a plant
        restart too: the freshness value is wall-clock time --, else the receive times), at
        most half the Tick range."""
        if sent_us is not None and self.last_sent_us is not None:
            elapsed = max(0.0, (sent_us - self.last_sent_us) * 1e-6)
        else:
            elapsed = 0.0 if self.last_set_t is None else max(0.0, now - self.last_set_t)
        return min(JUMP_TICKS + 2 * math.ceil(elapsed / DT), TICK_MODULUS // 2 - 1)

    def _measurement(self, y: np.ndarray, k: int) -> np.ndarray | None:
        """The plausibility-checked measurement for the core, or None if it is unusable."""
        checked = self.plausibility.check(y, k)
        dropped = np.isnan(checked)
        if dropped.any():
            for i in np.flatnonzero(dropped):
                if self._limited("drop:" + SENSOR_MESSAGES[i]):
                    self.log.warning("sample_dropped", message=SENSOR_MESSAGES[i], k=k,
                                     value=repr(float(y[i])))
        # a dropped sample goes to the core as NaN: the model's prediction stands in for it,
        # and a sensor that keeps being dropped is failed there (ecu/fd/failure.py). With more
        # channels dropped at once than the model can stand in for, the input is unusable
        # (degraded mode, then the fail-safe request).
        if int(dropped.sum()) > self.settings.max_dropped_sensors:
            return None
        return checked

    def step(self, sset: SensorSet, now: float) -> bool:
        """Step the core on one sensor set and send the batch; False if the set is outside
        the Tick window (``stale``) or its measurement is unusable."""
        k = self._tick_window(sset.tick, now, sset.sent_us)
        if k is None:
            self.stale_sets += 1
            self.stale_frames += len(SET_MESSAGES)
            if self._limited("stale"):
                self.log.warning("tick_rejected", tick=sset.tick, last_tick=self.last_tick,
                                 last_k=self.last_k)
            return False
        y = self._measurement(sset.y, k)
        if y is None:
            self.unusable += 1
            return False
        gap = k - (-1 if self.last_k is None else self.last_k) - 1  # samples not stepped
        if gap >= self.settings.resync_gap_periods:
            self.core.resync()
            self.resyncs += 1
            self.log.warning("sample_gap", k=k, gap_periods=gap,  # the core then logs resync
                             reason="joined" if self.last_k is None else
                             "plant_resumed" if self._resumed else "gap")
        self._resumed = False
        t0 = time.perf_counter()
        standby = self.in_charge is False
        self.standby_steps += standby
        u, st = self.core.step(y, k * TS, sset.u_applied,
                               commanded=sset.commanded and not standby)
        compute = time.perf_counter() - t0
        if self.settings.mode == "lockstep" and compute > DT:
            self.overruns += 1
            self._overrun_flag = True
        self.applied_late += sset.applied_source != 0
        for event, target in st.events:
            self.log.info(event, target=target, k=k, t=round(k * TS, 2))
        if st.mode != self.mode:
            self.log.info("mode_changed", mode=st.mode.name,
                          previous=None if self.mode is None else self.mode.name, k=k)
            self.mode = st.mode
        self.u_hold = float(u)
        self.last_k, self.last_tick, self.last_set_t = k, int(sset.tick) % TICK_MODULUS, now
        self.last_sent_us = sset.sent_us
        if self.fail_safe:
            self.log.info("fail_safe_cleared", k=k)
            self.fail_safe = False
        frames = step_frames(sset.tick, u, st, self.session)
        self._send(*frames[1])  # ECU_FUEL_CMD first: the command is out
        t_sent = time.monotonic()
        latency = t_sent - sset.t_first
        self.h_compute.record_s(compute)
        self.h_latency.record_s(latency)
        self.h_set.record_s(sset.t_last - sset.t_first)
        # the rest of the batch (ECU_STATUS ... ECU_TIMING) is for the tester: in realtime it
        # goes out at the next watchdog wake-up, half a period later, off the command's path.
        # A standby sends none: those frames carry no session, and the tester must see the
        # ECU in charge's (its commands, refused, keep telling the plant it is there)
        if not standby:
            self._deferred.append((frames[:1] + frames[2:], latency, compute))
        if self.settings.mode != "realtime":
            self.flush()
        if self._t_first_step is None:
            self._t_first_step = t_sent
        self._t_last_step = t_sent
        self.steps += 1
        return True

    def flush(self) -> None:
        """Send the deferred rest of each step's batch, oldest first: ECU_STATUS, ECU_ACT_FD,
        ECU_PROTECT, ECU_HEALTH, ECU_GLR_*, ECU_PAM_*, then ECU_TIMING (with the watchdog's lateness now)."""
        while self._deferred:
            frames, latency, compute = self._deferred.pop(0)
            for name, values in frames:
                self._send(name, values)
            self._send(*timing_frame(self._lateness, latency, compute, self._overrun_flag))
            self._overrun_flag = False

    def _restart(self, session: int) -> None:
        """The plant's heartbeat names a new session: a restarted plant. Plausibility
        history and the Tick window start afresh from its first set; what that set's Tick
        says decides the core (:meth:`_join_plant`)."""
        self.log.warning("plant_restart", last_k=self.last_k, previous_session=self.plant_session,
                         session=session)
        self.in_charge = None  # the new plant locks afresh (its PLANT_CONTROL says to whom)
        self.flush()
        if self.last_k is not None:
            self._before_restart = (self.last_k, self.last_tick)
        self.plausibility.reset()
        self.assembler = SensorAssembler()
        self._ready.clear()
        self.last_k = None
        self.mode = None
        self.restarts += 1

    def _fresh_core(self) -> EcuCore:
        """A new core of this ECU's design (its model, reference and configuration)."""
        return EcuCore(self.core.model, self.core.reference, self.settings.core)

    def _join_plant(self, tick: int, now: float, sent_us: int | None) -> int:
        """The first set of a restarted plant: its sample index k. A plant that resumes the
        run (``plant_sim --start-tick``: its Tick ahead of the last one stepped by no more
        than the Tick window allows for the time since then) is a gap to the core -- it keeps
        its decisions and learned health and re-synchronises (``sample_gap`` reason
        ``plant_resumed``); any other (a new run from Tick 0, whatever Tick the last one had
        reached) gets a fresh core (estimators, controller)."""
        last_k, last_tick = self._before_restart
        self._before_restart = None
        d = (int(tick) - last_tick) % TICK_MODULUS
        if 0 < d <= self._allowed_jump(now, sent_us):
            self.log.info("plant_resumed", k=last_k + d, last_k=last_k)
            self.last_k = last_k  # the gap (and its resync) is counted from here
            self._resumed = True
            return last_k + d
        self.core = self._fresh_core()
        self.log.info("plant_new_run", tick=int(tick), last_k=last_k)
        return int(tick) % TICK_MODULUS

    # -- non-volatile memory ------------------------------------------------------------
    def _nvm_restore(self, path) -> None:
        """A predecessor's record at ``path``: its core replaces the fresh one at once if the
        record is usable here (same code, design and key, recent: ``nvm_restored``), else
        why not (``nvm_rejected``; the file stays until this ECU saves its own). The first
        set then joins the engine (a gap: the core re-synchronises)."""
        try:
            rec = nvm.load(path, self.keys, self.settings.state_max_age_s)
            why = nvm.design_mismatch(rec.core, self.core)
        except nvm.NvmError as exc:
            rec, why = None, str(exc)
        if why is not None:
            self.log.warning("nvm_rejected", path=str(path), reason=why)
            return
        self.core = rec.core
        self._nvm_check = -1 if rec.plant_session is None else int(rec.plant_session)
        self.nvm_restored = {"saved_k": rec.last_k, "age_s": round(nvm.age_s(rec), 3),
                             "plant_session": rec.plant_session}
        self.log.info("nvm_restored", path=str(path), **self.nvm_restored)

    def _nvm_apply(self, session: int) -> None:
        """The plant's first heartbeat: the restored core was saved in this session
        (``nvm_confirmed``) or in another run (``nvm_discarded``: a fresh core, re-synchronised
        if sets were stepped meanwhile)."""
        saved, self._nvm_check = self._nvm_check, None
        if saved == session:
            self.log.info("nvm_confirmed", session=session)
            return
        self.core = self._fresh_core()
        if self.last_k is not None:
            self.core.resync()
            self.resyncs += 1
        self.log.warning("nvm_discarded", reason="another plant session", steps=self.steps,
                         saved_session=None if saved == -1 else saved, session=session)
        self.nvm_restored = None

    def nvm_tick(self, now: float) -> None:
        """Save the core every ``state_save_s`` while this ECU is in charge (the plant's
        PLANT_CONTROL said so: not a standby, nor one not yet told) and stepping, not before
        a restored record has been confirmed."""
        path = self.settings.state_file
        if path is None or now < self._nvm_next:
            return
        self._nvm_next = now + self.settings.state_save_s
        if (self._nvm_check is not None or self.in_charge is not True or self.last_k is None
                or self.last_k == self._nvm_saved_k or self.keys is None
                or not self.keys.has_bus_key):
            return
        try:
            size = nvm.save(path, self.keys, nvm.Record(self.core, self.plant_session,
                                                        self.last_k, time.time()))
        except (OSError, nvm.NvmError) as exc:
            if self._limited("nvm_save_failed"):
                self.log.warning("nvm_save_failed", path=str(path), reason=str(exc))
            return
        if self.nvm_saves == 0:
            self.log.info("nvm_saved", path=str(path), k=self.last_k, bytes=size)
        self.nvm_saves += 1
        self._nvm_saved_k = self.last_k

    def hold(self, now: float | None = None) -> None:
        """Realtime, stale input: hold the last command (CmdValid = 0), report
        DEGRADED_STALE_INPUT; after ``failsafe_s`` without input, request the fail-safe."""
        now = time.monotonic() if now is None else now
        age = None if self.last_set_t is None else now - self.last_set_t
        if self.mode is not Mode.DEGRADED_STALE_INPUT:
            self.log.warning("mode_changed", mode=Mode.DEGRADED_STALE_INPUT.name,
                             previous=None if self.mode is None else self.mode.name,
                             k=self.last_k, input_age_s=None if age is None else round(age, 3))
            self.mode = Mode.DEGRADED_STALE_INPUT
        if not self.fail_safe and (age is None or age >= self.settings.failsafe_s):
            self.fail_safe = True
            self.log.warning("fail_safe", k=self.last_k,
                             input_age_s=None if age is None else round(age, 3),
                             reason="no usable sensor input")
        self.flush()
        status, fuel = hold_frames(self.last_tick, self.u_hold, self.core.status,
                                   self.session, self.fail_safe)
        if self.in_charge is False:  # a standby: the command only (see step)
            self._send(*fuel)
        else:
            self._send(*status)
            self._send(*fuel)
            self._send(*timing_frame(self._lateness, 0.0, 0.0, self._overrun_flag))
            self._overrun_flag = False
        self.holds += 1

    # -- loops --------------------------------------------------------------------------
    def _sync_start(self, stop: StopFlag) -> None:
        """Challenge the plant, saying Hello, and wait (wire/fvm.py START_WAIT_US, 0.2 s)
        until it answered and this ECU answered its challenge back: before the first frame,
        so a restarted ECU's frames verify at once at a running plant."""
        synchronise_at_start(self.parser, self.sender, self.bus, self.receive, stop)

    def run(self, stop: StopFlag | None = None) -> int:
        stop = stop or StopFlag()
        s = self.settings
        c = self.core.config  # as the core runs it (the envelope folder's design values in)
        self.log.info("started", mode=s.mode, bus=s.bus, scenario=s.scenario,
                      controller=c.controller, ftc=c.ftc, sensor_fd=c.sensor_fd,
                      ecu_model=c.ecu_model, envelope_dir=c.envelope_dir, smc_phi=c.smc.phi,
                      pi_kp=c.pi.kp, pi_ki=c.pi.ki,
                      session=self.session, authenticated=self.authenticated)
        if s.mode == "realtime":
            self.log.info("warmed_up", seconds=round(self.warm_up(), 3))
        self._sync_start(stop)
        self.heartbeat(time.monotonic(), HB_INIT, force=True)  # its Session: this trip
        try:
            if s.mode == "lockstep":
                self._run_lockstep(stop)
            else:
                self._run_realtime(stop)
        finally:
            with contextlib.suppress(Exception):  # a dead bus must not hide the stop event
                self.flush()
            self.heartbeat(time.monotonic(), HB_STOPPING, force=True)
            self.log.info("stopped", steps=self.steps, skipped=self.skipped, holds=self.holds,
                          overruns=self.overruns, plant_restarts=self.restarts,
                          incomplete_ticks=self.assembler.incomplete,
                          stale_sets=self.stale_sets, late_sets=self.late_sets,
                          resyncs=self.resyncs,
                          nvm={"saves": self.nvm_saves, "restored": self.nvm_restored},
                          control={"in_charge": self.in_charge,
                                   "standby_steps": self.standby_steps,
                                   "tag": command_tag(self.session)},
                          bus_quiet=self.quiet.summary(time.monotonic()),
                          unusable_sets=self.unusable,
                          samples_dropped=self.plausibility.drops,
                          signal=stop.signal, frames=self.frames(),
                          security=self.ids.summary(),
                          parser=self.parser.stats(), timing=self.timing())
        return 0

    def timing(self) -> dict:
        """The timing summary of the run so far (the ``stopped`` event's ``timing``):
        HdrHistogram percentiles in us; ``ticks_per_s`` from the first to the last step."""
        span = (None if self._t_first_step is None
                else self._t_last_step - self._t_first_step)
        return {
            "lateness_us": self.h_lateness.summary(), "latency_us": self.h_latency.summary(),
            "compute_us": self.h_compute.summary(), "set_us": self.h_set.summary(),
            "overruns": self.overruns,
            "ticks_per_s": round((self.steps - 1) / span, 2) if span else None,
            "applied_late": self.applied_late,
            "applied_late_fraction": (round(self.applied_late / self.steps, 6)
                                      if self.steps else None),
            "watchdog_phased": self.watchdog_phased,
            # HdrHistogram's standard compressed form, for plots and merging
            "histograms": {"lateness_us": self.h_lateness.encode(),
                           "latency_us": self.h_latency.encode(),
                           "compute_us": self.h_compute.encode()},
        }

    def warm_up(self, ticks: int = 100) -> float:
        """Step a scratch copy of the core ``ticks`` times at the design point before the loop
        starts (first calls into numpy, LAPACK and every nominal code path are slow: one took
        13 ms at the 9th live step); the live core is untouched. Returns the seconds spent."""
        t0 = time.perf_counter()
        core = self._fresh_core()
        y = np.array(self.core.model.y0, dtype=float)
        u = float(self.core.model.u0)
        for k in range(ticks):
            u, _ = core.step(y, k * TS, u)
        return time.perf_counter() - t0

    def frames(self) -> dict:
        """Frame counts in the shape of metrics.json's ``frames``."""
        return frame_counts(self.parser.stats(), stale=self.stale_frames,
                            range_samples=self.plausibility.drops,
                            late=self.late_sets * len(SET_MESSAGES))

    def _max_steps(self) -> int | None:
        d = self.settings.duration_s
        return None if d is None else round(d / DT)

    def quiet_check(self, now: float) -> None:
        """Say once when the bus has gone quiet (:class:`QuietWatch`)."""
        if (ev := self.quiet.check(now)) is not None:
            (self.log.info if self.plant_stopping else self.log.warning)(
                ev[0], **ev[1], last_k=self.last_k, plant_stopping=self.plant_stopping)

    def _run_lockstep(self, stop: StopFlag) -> None:
        bus, max_steps = self.bus, self._max_steps()
        while not stop.set:
            msg = bus.recv(timeout=0.1)
            now = time.monotonic()
            self.quiet_check(now)
            if msg is not None:
                self.receive(msg, now)
                while self._ready:
                    sset = self._ready.pop(0)
                    if self._hb_state != HB_RUNNING:
                        self.heartbeat(now, HB_RUNNING, force=True)
                    if not self.step(sset, now):
                        self.skipped += 1
            if max_steps is not None and self.steps >= max_steps:
                break
            self.heartbeat(now)
            self.nvm_tick(now)

    def _run_realtime(self, stop: StopFlag) -> None:
        s, bus = self.settings, self.bus
        rk = Ratekeeper(DT)  # the watchdog
        stale_after = s.stale_periods * DT
        fresh_s = self.parser.state(SENSOR_MESSAGES[0]).timeout_s or stale_after
        deadline_s = None if s.duration_s is None else time.monotonic() + s.duration_s
        reported_overruns = 0
        while not stop.set:
            while (left := rk.remaining) > 0:
                msg = bus.recv(timeout=left)
                if msg is None:
                    continue
                now = time.monotonic()
                self.receive(msg, now)
                if self._ready and self._step_ready(now, fresh_s):
                    self._phase(rk, now)
            self._lateness = lateness = rk.keep_time()
            now = time.monotonic()
            self.h_lateness.record_s(lateness)
            if rk.overruns != reported_overruns:
                self.log.warning("overrun", lateness_ms=round(lateness * 1e3, 3),
                                 overruns=rk.overruns, frame=rk.frame)
                reported_overruns = rk.overruns
                self._overrun_flag = True
            self.overruns = rk.overruns
            self.quiet_check(now)
            self.flush()
            if (self.last_set_t is not None and now - self.last_set_t > stale_after) or (
                    self.last_set_t is None and now - self._started > stale_after
                    and self.unusable):
                self.hold(now)
            self.heartbeat(now)
            self.nvm_tick(now)
            if deadline_s is not None and now >= deadline_s:
                break

    def _step_ready(self, now: float, fresh_s: float) -> bool:
        """Step the sets that are ready (normally exactly one, at once); True if one stepped."""
        ready, self._ready = self._ready, []
        current = [x for x in ready if not self._late(x)]
        fresh = [x for x in current if now - x.t_last <= fresh_s]
        self.skipped += len(current) - len(fresh)
        if len(fresh) > self.settings.max_catchup:
            self.skipped += len(fresh) - self.settings.max_catchup
            fresh = fresh[-self.settings.max_catchup:]
        stepped = False
        for sset in fresh:
            if self.step(sset, now):
                stepped = True
            else:
                self.skipped += 1
        if stepped and self._hb_state != HB_RUNNING:
            self.heartbeat(now, HB_RUNNING, force=True)
        return stepped

    def _late(self, sset: SensorSet, now_us: int | None = None) -> bool:
        """True (counted, logged at a bounded rate) if ``sset``'s samples were taken more
        than ``sample_deadline_periods`` ago: the plant's authenticated send time (the set's
        newest freshness value) against this ECU's wall clock. A command computed from them
        would answer a sample the plant no longer applies commands for. Unauthenticated sets
        carry no send time: only their arrival is judged (``fresh_s``)."""
        if sset.sent_us is None:
            return False
        now_us = monotonic_us() if now_us is None else now_us
        age_s = (now_us - sset.sent_us) * 1e-6
        if age_s <= self.settings.sample_deadline_periods * DT:
            return False
        self.late_sets += 1
        if self._limited("late"):
            self.log.warning("set_late", tick=sset.tick, age_ms=round(age_s * 1e3, 3),
                             deadline_periods=self.settings.sample_deadline_periods,
                             late_sets=self.late_sets)
        return True

    def _phase(self, rk: Ratekeeper, t_set: float) -> None:
        """Keep the watchdog half a period away from the sets' arrival: when a set arrived
        within a quarter period of the next watchdog deadline, move the deadlines to
        ``t_set + DT / 2 + n * DT``."""
        left = rk.deadline - t_set
        if DT / 4 <= left <= 3 * DT / 4:
            return
        rk.rephase(t_set + DT / 2)
        self.watchdog_phased += 1
        if self._limited("watchdog_phased"):
            self.log.info("watchdog_phased", k=self.last_k, offset_ms=round(left * 1e3, 3),
                          count=self.watchdog_phased)
