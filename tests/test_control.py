"""One controller in charge (issue 22 item 3): every command carries its ECU's SessionTag,
the plant obeys one session, refuses and counts another's, raises the alarm at once, and
hands over only after the one in charge has been silent for the handover time."""

from __future__ import annotations

import pytest
from rigutil import run_killing

from plant_sim.control import HANDOVER_S, ControlLock, Verdict
from plant_sim.process import PlantLoop, PlantProcess
from turbojet_shared.bus import open_bus
from turbojet_shared.keys import new_session_id, session_tag
from turbojet_shared.scenario import load_scenario
from turbojet_shared.wire.codec import Packer, Parser, frame_counts

A, B = 0x0A0A01, 0x0B0B02  # two ECU Sessions: tags 0x01, 0x02


def _events(lock: ControlLock) -> list[str]:
    out = [e for e, _ in lock.events]
    lock.events.clear()
    return out


def test_the_first_session_locks_a_second_is_refused_with_an_alarm_then_hands_over():
    lock = ControlLock()
    assert lock.admit(1, 0.00) is Verdict.ADMIT and _events(lock) == ["control_locked"]
    assert lock.admit(1, 0.01) is Verdict.ADMIT
    # a second session while the first is active: refused, alarm at its first command
    assert lock.admit(2, 0.02) is Verdict.REFUSE
    assert _events(lock) == ["second_controller"] and lock.alarm and lock.alarms == 1
    assert lock.admit(1, 0.03) is Verdict.ADMIT  # the one in charge keeps the valve
    for i in range(10):
        assert lock.admit(2, 0.04 + 0.01 * i) is Verdict.REFUSE
    assert lock.refused == 11 and lock.refused_by == {2: 11} and lock.alarms == 1
    assert lock.signals() == {"Alarm": 1, "Collision": 0, "InCharge": 1, "Other": 2,
                              "Refused": 11, "Handovers": 0}
    # the second stops: the alarm clears after the handover time, not before
    lock.check(0.13 + HANDOVER_S - 0.01)
    assert lock.alarm
    lock.check(0.13 + HANDOVER_S)
    assert not lock.alarm and _events(lock) == ["second_controller_cleared"]
    # the first freezes; the second, only once the first has been silent long enough
    assert lock.admit(2, 0.03 + HANDOVER_S - 0.001) is Verdict.REFUSE  # a new alarm
    assert _events(lock) == ["second_controller"] and lock.alarms == 2
    assert lock.admit(2, 0.03 + HANDOVER_S + 0.001) is Verdict.ADMIT
    assert lock.in_charge == 2 and lock.handovers == 1
    # the refused one took over: one active, the alarm clears with the handover
    assert _events(lock) == ["control_handover", "second_controller_cleared"]
    assert not lock.alarm
    # the first resumes: now it is the other one, refused, the alarm at once
    assert lock.admit(1, 1.0) is Verdict.REFUSE and lock.alarm and lock.alarms == 3
    assert lock.summary()["refused_by_tag"] == {"2": 12, "1": 1}


def test_two_ecus_sharing_a_tag_are_a_collision_nobody_is_obeyed():
    lock = ControlLock()
    s1, s2 = 0x111101, 0x222201  # different Sessions, one tag
    assert session_tag(s1) == session_tag(s2) == 1
    lock.heartbeat(s1, 0.0)
    assert lock.admit(1, 0.01) is Verdict.ADMIT
    lock.heartbeat(s2, 0.5)  # a second ECU drew the same tag
    assert lock.collision and "session_tag_collision" in _events(lock)
    assert lock.admit(1, 0.51) is Verdict.COLLISION  # refused: the plant falls to fail-safe
    for t in (1.0, 2.0, 3.0, 3.4):
        lock.heartbeat(s2, t)  # only the second keeps beating
    lock.check(3.45)
    assert not lock.collision and "session_tag_collision_cleared" in _events(lock)
    assert lock.admit(1, 3.46) is Verdict.ADMIT


def test_a_collision_does_not_hold_the_valve_against_a_healthy_ecu():
    """Commands of a colliding tag are obeyed by nobody, so they are no sign of a controller:
    a third ECU with its own tag takes over after the handover time."""
    lock = ControlLock()
    lock.heartbeat(0x111101, 0.0)
    lock.admit(1, 0.0)
    lock.heartbeat(0x222201, 0.1)
    assert lock.collision
    for i in range(100):
        assert lock.admit(1, 0.11 + 0.01 * i) is Verdict.COLLISION
    assert lock.admit(3, 0.2) is Verdict.REFUSE  # the lock's own 0.5 s from its last admit
    assert lock.admit(3, 0.6) is Verdict.ADMIT and lock.in_charge == 3
    assert not lock.collision  # tag 3 is one ECU's
    assert lock.admit(1, 0.61) is Verdict.REFUSE and lock.alarm  # the colliding pair: refused
    assert lock.other_heard(0.7)  # they are still there (heartbeats)
    for n in range(100):  # many Sessions on one tag: a few remembered, enough for a collision
        lock.heartbeat(0x100000 + (n << 8) + 5, 1.0 + n * 1e-3)
    assert len(lock.sessions[5]) <= 4


@pytest.mark.parametrize("bad", [0, -1.0, float("inf"), float("nan")])
def test_bad_handover_time_is_refused(bad):
    with pytest.raises(ValueError, match="handover_s"):
        ControlLock(handover_s=bad)


def test_an_ecu_session_always_has_a_tag():
    assert all(session_tag(new_session_id(tagged=True)) for _ in range(2000))


def test_parser_checks_counter_and_freshness_per_session():
    """Two ECUs on 0x200 are two streams: neither's alive counter nor freshness value makes
    the other's frames errors (they did: the plant's restart detection broke on them)."""
    a, b = Packer(), Packer()
    mixed = Parser(names=["ECU_FUEL_CMD"])
    streams = Parser(names=["ECU_FUEL_CMD"], streams={"ECU_FUEL_CMD": "SessionTag"})
    # the two counters are 7 apart: interleaved, every frame breaks the other's sequence
    for _ in range(7):
        b.pack("ECU_FUEL_CMD", {"SessionTag": 2, "Tick": 0, "FuelCmd": 90.0, "CmdValid": 1,
                                "FailSafe": 0})
    got_mixed = got_streams = 0
    for i in range(40):
        for p, tag in ((a, 1), (b, 2)):
            m = p.pack("ECU_FUEL_CMD", {"SessionTag": tag, "Tick": i, "FuelCmd": 90.0,
                                        "CmdValid": 1, "FailSafe": 0})
            got_mixed += mixed.update(m, 0.0) is not None
            got_streams += streams.update(m, 0.0) is not None
    assert got_streams == 80 and streams.stats()["counter_errors"] == 0
    assert got_mixed < 60 and mixed.stats()["counter_errors"] > 20
    # one-shot senders do not push out one that keeps sending (the sender forgotten is the
    # one silent longest, not the first seen): right after the 16th other sender, a replay of
    # the active one's first frame still meets its counter state and is refused
    lru = Parser(names=["ECU_FUEL_CMD"], streams={"ECU_FUEL_CMD": "SessionTag"})
    p1 = Packer()

    def cmd(p, tag):
        return p.pack("ECU_FUEL_CMD", {"SessionTag": tag, "Tick": 0, "FuelCmd": 90.0,
                                       "CmdValid": 1, "FailSafe": 0})

    first = cmd(p1, 1)
    assert lru.update(first, 0.0) is not None
    for tag in range(2, 18):
        assert lru.update(cmd(Packer(), tag), 0.0) is not None
        if tag < 17:
            assert lru.update(cmd(p1, 1), 0.0) is not None
    assert lru.update(first, 0.0) is None and lru.stats()["counter_errors"] == 1
    with pytest.raises(ValueError, match="unsigned"):
        Parser(streams={"PLANT_SENS_RPM": "Rpm"})


_PACKERS: dict[int, Packer] = {}  # one sender per tag: its own alive counter


def _cmd(proc: PlantProcess, tag: int, tick: int, fuel: float, now: float):
    msg = _PACKERS.setdefault(tag, Packer()).pack("ECU_FUEL_CMD", {"SessionTag": tag, "Tick": tick, "FuelCmd": fuel,
                                         "CmdValid": 1, "FailSafe": 0})
    return proc.receive(msg, now)


class _Log:
    def __init__(self) -> None:
        self.events: list[tuple[str, dict]] = []

    def _add(self, event, **kw):
        self.events.append((event, kw))

    info = warning = error = debug = _add


def test_plant_obeys_one_session_and_announces_the_alarm_on_the_bus():
    """Two ECUs' commands interleaved on the plant's bus: only the first's are applied;
    the second's are refused (counted as ``session``), the alarm is a log event and a
    PLANT_CONTROL frame at once; after the first stops, the second takes over."""
    bus, cleanup = open_bus("virtual")
    rx, cleanup_rx = open_bus("virtual")
    try:
        sc = load_scenario("nominal")
        log = _Log()
        proc = PlantProcess(PlantLoop(sc, sc.seed), bus=bus, mode="realtime", log=log)
        _PACKERS.clear()
        proc.loop.start()
        proc.publish(t_start=0.0)
        applied = []
        for k in range(6):
            now = 0.01 * k
            frame = _cmd(proc, 1, k, 100.0 + k, now + 0.002)
            assert frame is not None and proc._accept_cmd(frame, now + 0.002)
            assert _cmd(proc, 2, k, 200.0, now + 0.003) is None  # refused, never applied
            applied.append(proc.u)
            proc._interval(False)
            proc._step(proc.u)
            proc.publish(t_start=now + 0.01)
        assert applied == [100.0 + k for k in range(6)]
        names = [e for e, _ in log.events]
        assert names.count("second_controller") == 1
        assert names.index("control_locked") < names.index("second_controller")
        refused = [kw for e, kw in log.events if e == "command_refused"]
        assert len(refused) == 6 and refused[0]["reason"] == "refuse" and refused[0]["tag"] == 2
        counts = frame_counts(proc.parser.stats(), late=proc.late_commands,
                              session=proc.session_refused)
        assert counts["rejected"]["session"] == 6 and counts["accepted"] == 6
        assert proc.parser.stats()["counter_errors"] == 0  # two streams, no counter errors
        # on the bus: PLANT_CONTROL at the lock and at the alarm
        parser = Parser(names=["PLANT_CONTROL"])
        ctl = []
        while (m := rx.recv(timeout=0.05)) is not None:
            if (f := parser.update(m, 0.0)) is not None:
                ctl.append((f.signals["InCharge"], f.signals["Alarm"], f.signals["Other"]))
        assert ctl[:2] == [(1, 0, 0), (1, 1, 2)]
        # two refused sessions taking turns: PLANT_CONTROL at 10 Hz, not at every flip of Other
        for i in range(50):
            _cmd(proc, 3 + i % 2, 5, 200.0, 0.06 + i * 1e-3)
        n = 0
        while (m := rx.recv(timeout=0.05)) is not None:
            n += parser.update(m, 0.0) is not None
        assert n <= 2
        # the first goes silent: the second's commands take over after the handover time
        t = 0.06 + HANDOVER_S + 0.01
        frame = _cmd(proc, 2, proc.loop.k % 65536, 150.0, t)
        assert frame is not None and proc._accept_cmd(frame, t) and proc.u == 150.0
        assert "control_handover" in [e for e, _ in log.events]
        assert proc.control.summary()["handovers"] == 1
    finally:
        cleanup()
        cleanup_rx()


def test_only_the_ecu_in_charge_stopping_stops_the_plant():
    """A second ECU's STOPPING heartbeat is not the controller leaving."""
    bus, cleanup = open_bus("virtual")
    try:
        sc = load_scenario("nominal")
        proc = PlantProcess(PlantLoop(sc, sc.seed), bus=bus, mode="lockstep", log=_Log())
        _PACKERS.clear()
        p = Packer()

        def hb(session, state, now):
            proc.receive(p.pack("ECU_HEARTBEAT", {"State": state, "UptimeS": 1,
                                                  "Session": session}), now)

        hb(A, 1, 0.0)
        assert _cmd(proc, session_tag(A), 0, 100.0, 0.01) is not None
        hb(B, 2, 0.02)  # the other ECU stops
        assert not proc.ecu_stopping
        hb(A, 2, 0.03)  # the one in charge stops
        assert proc.ecu_stopping
    finally:
        cleanup()


def test_ecu_that_is_not_in_charge_tracks_the_valve(monkeypatch):
    """PLANT_CONTROL naming another session: the ECU says so once and steps its core with
    commanded=False (its integrator follows the valve, ready to take over)."""
    from ecu.process import EcuProcess
    from ecu.settings import load_settings

    bus, cleanup = open_bus("virtual")
    rx, cleanup_rx = open_bus("virtual")
    try:
        log = _Log()
        ecu = EcuProcess(load_settings(None, bus="virtual", mode="lockstep"), bus, log=log)
        mine = session_tag(ecu.session)
        other = mine % 255 + 1
        p = Packer()

        def control(tag, alarm=0):
            ecu.receive(p.pack("PLANT_CONTROL", {"Alarm": alarm, "Collision": 0,
                                                 "InCharge": tag, "Other": 0, "Refused": 0,
                                                 "Handovers": 0}), 0.0)

        control(mine)
        assert ecu.in_charge is True
        control(other, alarm=1)
        control(other, alarm=1)
        assert ecu.in_charge is False
        assert [e for e, _ in log.events].count("not_in_charge") == 1
        seen = []
        real_step = ecu.core.step
        monkeypatch.setattr(ecu.core, "step", lambda *a, **kw: (seen.append(kw["commanded"]),
                                                               real_step(*a, **kw))[1])
        from ecu.frames import SensorSet

        y = ecu.core.model.y0.copy()
        sset = SensorSet(0, y, 0.0, 0.0, False, False, None, float(ecu.core.model.u0), 0,
                         0, False)
        while rx.recv(timeout=0.01) is not None:
            pass
        assert ecu.step(sset, 0.0)
        assert seen == [False] and ecu.standby_steps == 1
        ecu.hold(1.0)  # a standby's hold batch: its command only, too
        sent = []
        while (m := rx.recv(timeout=0.05)) is not None:
            sent.append(m.arbitration_id)
        assert sent == [0x200, 0x200]  # commands only: the tester sees the ECU in charge's
        control(mine)
        assert ecu.in_charge is True and "in_charge" in [e for e, _ in log.events]
        ecu.receive(p.pack("PLANT_CONTROL", {"Alarm": 0, "Collision": 1, "InCharge": mine,
                                             "Other": 0, "Refused": 0, "Handovers": 0}), 0.0)
        assert [e for e, _ in log.events].count("session_tag_collision") == 1
    finally:
        cleanup()
        cleanup_rx()


def _defaults(name: str) -> dict:
    from turbojet_shared.wire.codec import SECOC_SIGNALS, load_database

    m = load_database().get_message_by_name(name)
    return {s.name: (0 if s.minimum is None else s.minimum) for s in m.signals
            if s.name not in ("Crc", "Counter", *SECOC_SIGNALS)}


def test_the_log_shows_who_drove_each_interval(tmp_path):
    """metrics.json ``control`` from bus.log alone: commands per tag, the alarm, the handover,
    and -- from PLANT_APPLIED against the commands on the bus -- which session drove each
    interval (a second controller that drove the valve would show as a switch)."""
    import can

    from turbojet.logdecode import decode_bus_log

    packers: dict[str, Packer] = {}
    msgs: list[can.Message] = []
    t = [0.0]

    def send(name: str, key: str | None = None, **values):
        t[0] += 1e-4
        p = packers.setdefault(key or name, Packer())
        m = p.pack(name, {**_defaults(name), **values}, timestamp=t[0])
        msgs.append(m)

    def control(in_charge: int, alarm: int, other: int = 0):
        send("PLANT_CONTROL", InCharge=in_charge, Alarm=alarm, Other=other)

    # tag 1 in charge for ticks 0..19; tag 2 commands too from tick 5 (refused: the alarm);
    # tag 1 stops at 19, tag 2 takes over from tick 30; the valve follows only the one in charge
    fuel = {1: 100.0, 2: 140.0}
    driver = None
    for k in range(40):
        t[0] = k * 0.01
        applied_fuel = fuel[driver] if driver else 90.0
        send("PLANT_APPLIED", Tick=k, Source=0 if driver else 2, FuelApplied=applied_fuel,
             CmdAge=0 if driver else 63)
        for s in ("RPM", "P2", "T2", "P4", "T4"):
            send(f"PLANT_SENS_{s}")
        send("PLANT_TRUTH_RPM", Tick=k, RpmTrue=28000.0)
        driver = None
        for tag in (1, 2):
            if (tag == 1 and k < 20) or (tag == 2 and k >= 5):
                send("ECU_FUEL_CMD", key=f"cmd{tag}", Tick=k, FuelCmd=fuel[tag], CmdValid=1,
                     FailSafe=0, SessionTag=tag)
        if k == 0:
            control(1, 0)
        if k == 5:
            control(1, 1, 2)
        if k == 30:
            control(2, 0)
        send("ECU_STATUS", Tick=k, RpmRef=28000.0)
        driver = 1 if k < 20 else 2 if k >= 30 else None  # 20..29: fail-safe (no command)
    path = tmp_path / "bus.log"
    with can.CanutilsLogWriter(path, channel="vcan0") as w:
        for m in msgs:
            w.on_message_received(m)
    ctl = decode_bus_log(path).control
    assert ctl["commands_by_tag"] == {"1": 20, "2": 35} and ctl["sessions"] == 2
    assert ctl["alarms"] == 1 and ctl["in_charge"] == 2
    assert [(h["tag"], h["previous"]) for h in ctl["handovers"]] == [(2, 1)]
    assert ctl["ignored_commands"] == 25  # tag 2's, 5..29 (at 30 it answers after the frame)
    assert ctl["applied_by_tag"] == {"1": 20, "2": 9} and ctl["applied_switches"] == 1
    assert ctl["applied_unattributed"] == 0
    # tag 2 started commanding at tick 5 while tag 1 was in charge; the alarm came after it
    assert ctl["second_sessions"] == [{"tag": 2, "t": pytest.approx(0.05, abs=0.005),
                                       "alarm_after_s": pytest.approx(0.0, abs=0.005)}]


def test_a_killed_ecu_restarted_by_the_rig_takes_over_in_lockstep(tmp_path):
    """kill -9 of the ECU in a lockstep rig with --restart-ecu: the plant waits, hears the new
    ECU, sends its sample again, the new ECU answers it and the valve is handed over -- the run
    completes every tick, one controller at every tick (from bus.log)."""
    import json
    import sys
    from pathlib import Path

    out = tmp_path / "restart"
    repo = Path(__file__).resolve().parents[1]
    rc, stdout, stderr = run_killing(
        [sys.executable, "-m", "turbojet", "run", "--scenario", "nominal", "--mode", "lockstep",
         "--bus", "remote", "--duration", "12", "--lockstep-timeout", "120",
         "--restart-ecu", "0.5", "--out", str(out)], out, 1.0, repo)
    assert rc == 0, stderr
    assert "restarting it in 0.5 s" in stderr and "Traceback" not in stderr
    summary = json.loads(stdout)
    assert summary["ecu_restarts"] == 1 and summary["ecu_exits"] == [-9]
    assert summary["ticks"] == 1200  # every sample answered
    plant = (out / "plant.log").read_text()
    assert "sample_republished" in plant and "control_handover" in plant
    # the new ECU resumed with its predecessor's memory (ecu/nvm.py), in the same plant session
    assert '"nvm_saved"' in (out / "ecu.log").read_text()
    assert '"nvm_restored"' in (out / "ecu.1.log").read_text()
    assert "lockstep_timeout" not in plant
    ctl = json.loads((out / "metrics.json").read_text())["control"]
    assert ctl["sessions"] == 2 and len(ctl["handovers"]) == 1
    assert ctl["applied_switches"] == 1 and ctl["alarms"] == 0  # the dead one never resumed
    print("\nrestart in lockstep:", json.dumps({k: summary[k] for k in
                                                ("false_alarms", "tracking", "ecu_exits")}))


def test_lockstep_rig_restarts_a_killed_plant_and_the_ecu_resumes_with_it(tmp_path):
    """`turbojet run --restart-plant`: the plant killed, started again resuming the run at
    the sample reached (plant_sim --start-tick); the ECU sees a new plant Session whose Tick
    is ahead, keeps its core (``plant_resumed``); the record has every sample, no rejected
    frame (the new plant's counters restart after its silence: ``counter_restarts``)."""
    import csv
    import json
    import sys
    from pathlib import Path

    import numpy as np

    out = tmp_path / "plant-restart"
    repo = Path(__file__).resolve().parents[1]
    rc, stdout, stderr = run_killing(
        [sys.executable, "-m", "turbojet", "run", "--scenario", "nominal", "--mode", "lockstep",
         "--bus", "remote", "--duration", "20", "--lockstep-timeout", "120",
         "--restart-plant", "0.5", "--out", str(out)], out, 2.5, repo, module="plant_sim")
    assert rc == 0, stderr
    assert "restarting it in 0.5 s (plant.1.log)" in stderr and "Traceback" not in stderr
    summary = json.loads(stdout)
    assert summary["plant_restarts"] == 1 and summary["plant_exits"] == [-9]
    k0 = summary["plant_resumed_at"][0]
    # killed 2.5 s after the plant started: past the 2 s reference step on this host's
    # lockstep pace (~150-400 samples/s). A kill inside the step's transient (CI: k 202 with
    # 1 s) resumes a steady plant under an ECU expecting the transient: its FD then alarms
    assert 0 < k0 < 2000 and summary["ticks"] == 2000
    m = json.loads((out / "metrics.json").read_text())
    assert sum(m["frames"]["rejected"].values()) == 0 and m["frames"]["counter_restarts"] > 0
    assert m["recorder"]["samples_missed"] == 0 and m["false_alarms"] == 0
    ecu_log = (out / "ecu.log").read_text()
    assert "plant_restart" in ecu_log and "plant_resumed" in ecu_log
    assert "plant_new_run" not in ecu_log
    from turbojet.proclog import last_event

    assert last_event(out / "plant.1.log", "started")["start_k"] == k0
    with open(out / "trace.csv") as f:
        rows = [r for r in csv.DictReader(f) if int(r["k"]) >= k0]
    ref = np.array([float(r["rpm_ref"]) for r in rows])
    err = np.array([float(r["rpm_true"]) for r in rows]) - ref
    steps = np.flatnonzero(np.diff(ref) != 0.0)  # up to the next reference step (its own
    end = int(steps[0]) + 1 if steps.size else len(rows)  # transient is no recovery)
    assert np.nanmax(np.abs(err[:end]), initial=0.0) < 300.0
    assert m["tracking"]["rpm_max_abs_error"] < 1100.0  # nominal's 1 000 rpm step and no more
