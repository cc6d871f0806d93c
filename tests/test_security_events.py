"""Qualified security events (issue 23 item 3): a threshold on MAC/freshness failures raises
an event -- a SECURITY_EVENT frame, a log line, metrics.json ``security`` -- with every log
bounded."""

from __future__ import annotations

import json

import can
import pytest
import structlog
from fvmutil import answered_at_once, sync

from turbojet_shared.bus import open_bus
from turbojet_shared.wire.codec import Packer, Parser
from turbojet_shared.wire.ids import SecurityMonitor
from turbojet_shared.wire.secoc import KeyRing

BUS_KEY = bytes(range(16))
RATE = 3000  # frames/s, the flood


def test_a_flood_raises_one_event_per_window_and_a_lone_failure_none():
    m = SecurityMonitor(threshold=10, window_s=1.0)
    events = [ev for i in range(10 * RATE)
              if (ev := m.record("ECU_FUEL_CMD", "mac", i / RATE)) is not None]
    assert len(events) == 10  # 10 s: one per window, however many frames
    assert [round(e.window_start, 6) for e in events] == [float(s) for s in range(10)]
    assert [e.sequence for e in events] == list(range(1, 11))
    assert events[-1].failures == 9 * RATE + 10
    quiet = SecurityMonitor()
    assert all(quiet.record("PLANT_SENS_RPM", "mac", t) is None for t in range(50))  # 1/s
    assert all(quiet.record("PLANT_SENS_RPM", "mac", 200 + t / 10) is None for t in range(9))
    assert quiet.events == 0
    for reason in ("crc", "counter_repeated", "range", "late"):  # the E2E layer's, not security
        assert all(quiet.record("ECU_FUEL_CMD", reason, i / RATE) is None for i in range(100))
    both = SecurityMonitor()
    hits = [both.record(msg, why, i / RATE) for i in range(RATE)
            for msg, why in (("A", "mac"), ("B", "mac"), ("A", "freshness"))]
    assert sum(h is not None for h in hits) == 3 and both.by == {
        "freshness:A": 1, "mac:A": 1, "mac:B": 1}
    with pytest.raises(ValueError):
        SecurityMonitor(threshold=0)
    with pytest.raises(ValueError):
        SecurityMonitor(window_s=0.0)


def test_a_slow_attack_under_the_rate_is_an_event_a_minute():
    """9 forgeries a second never reach 10 in a 1 s window; the slow rule (60 in 60 s) makes
    them an event a minute -- and a fast flood, already an event each second, adds none."""
    m = SecurityMonitor()
    slow = [ev for i in range(9 * 180) if (ev := m.record("ECU_FUEL_CMD", "mac", i / 9))]
    assert len(slow) == 3 and {e.window_s for e in slow} == {60.0}
    fast = SecurityMonitor()
    assert sum(fast.record("X", "mac", i / RATE) is not None for i in range(60 * RATE)) == 60


def _forged(name: str, values: dict, n: int) -> list[can.Message]:
    """Frames with a right CRC and counter but the trailer of no key (a flood's)."""
    p = Packer()
    return [p.pack(name, values) for _ in range(n)]


def _flood(receive, frames, now0: float = 100.0) -> None:
    for i, msg in enumerate(frames):
        receive(msg, now0 + i / RATE)


def _events_on(bus, name: str, sender) -> list[dict]:
    """The event frames ``sender`` (its Sender) sent on ``bus``: read under its trip."""
    from turbojet_shared.wire.fvm import ReceiverFvm

    fvm = ReceiverFvm(log=True)  # (no time window: a test's clock is its own)
    fvm.assume(name.split("_")[0], sender.fvm.trip)
    parser = Parser(names=[name], keys=KeyRing(BUS_KEY), fvm=fvm, window_us=None)
    out = []
    while (msg := bus.recv(0)) is not None:
        f = parser.update(msg, 0.0)
        if f is not None and f.name == name:
            out.append(f.signals)
    return out


def _genuine(node: str, now_us: int):
    """A genuine sender of ``node``, its clock at ``now_us``."""
    from turbojet_shared.bus import Sender

    return Sender(None, keys=KeyRing(BUS_KEY, node=node), clock_us=lambda: now_us)


def _log_bytes(logs: list[dict]) -> int:
    return sum(len(json.dumps(e, default=str)) for e in logs)


def test_the_ecu_under_a_mac_flood_sends_one_event_per_window_and_logs_bounded():
    from ecu.process import EcuProcess
    from ecu.settings import load_settings

    bus, cleanup = open_bus("virtual")
    listener, cleanup2 = open_bus("virtual")
    try:
        ecu = EcuProcess(load_settings(None), bus, keys=KeyRing(BUS_KEY))
        plant = _genuine("PLANT", 0)
        sync(ecu.parser, plant, now_us=round(99.9e6))  # the plant is known
        answered_at_once(ecu, plant)  # and answers every challenge the forgeries raise
        frames = _forged("PLANT_SENS_RPM", {"Tick": 1, "Rpm": 25000.0, "FuelCmdStale": 0,
                                            "DrillActive": 0, "FailSafe": 0}, 10 * RATE)
        with structlog.testing.capture_logs() as logs:
            _flood(lambda m, t: ecu.receive(m, t, round(t * 1e6)), frames)
        events = _events_on(listener, "ECU_SECURITY_EVENT", ecu.sender)
    finally:
        cleanup2()
        cleanup()
    assert len(events) == 10, events  # 30 000 forged frames in 10 s
    assert {e["Kind"] for e in events} == {1} and {e["CanId"] for e in events} == {0x110}
    assert [e["Events"] for e in events] == list(range(1, 11))
    kinds = [e["event"] for e in logs]
    assert kinds.count("security_event") == 10
    assert kinds.count("frame_rejected") == 20 + 30  # the first 20, then every 1000th
    assert _log_bytes(logs) < 20_000  # stated: docs/can.md "Security events"
    assert ecu.ids.summary()["by"] == {"mac:PLANT_SENS_RPM": 10}


def test_a_flood_on_other_ids_cannot_hide_the_one_under_attack():
    """The attack review's masking: decoy bursts on four other IDs ahead of a flood on
    PLANT_SENS_RPM each window. Every ID still gets its own event frame each window."""
    from ecu.process import EcuProcess
    from ecu.settings import load_settings

    decoys = {name: _forged(name, vals, 10 * 5) for name, vals in (
        ("PLANT_SENS_P2", {"Tick": 1, "P2": 1000.0, "FuelCmdStale": 0, "DrillActive": 0,
                           "FailSafe": 0}),
        ("PLANT_SENS_T2", {"Tick": 1, "T2": 288.0, "FuelCmdStale": 0, "DrillActive": 0,
                           "FailSafe": 0}),
        ("PLANT_HEARTBEAT", {"State": 1, "UptimeS": 1, "DrillsEnabled": 0, "Session": 5}),
        ("PLANT_CONTROL", {"Alarm": 0, "Collision": 0, "InCharge": 1, "Other": 0,
                           "Refused": 0, "Handovers": 0}))}
    target = _forged("PLANT_SENS_RPM", {"Tick": 1, "Rpm": 25000.0, "FuelCmdStale": 0,
                                        "DrillActive": 0, "FailSafe": 0}, 5 * RATE)
    bus, cleanup = open_bus("virtual")
    listener, cleanup2 = open_bus("virtual")
    try:
        ecu = EcuProcess(load_settings(None), bus, keys=KeyRing(BUS_KEY))
        plant = _genuine("PLANT", 0)
        sync(ecu.parser, plant, now_us=round(99.9e6))
        answered_at_once(ecu, plant)
        for w in range(5):  # each window: 10 forged frames on each decoy first, then the flood
            t0 = 100.0 + w
            for frames in decoys.values():
                for i, m in enumerate(frames[w * 10:(w + 1) * 10]):
                    ecu.receive(m, t0 + i * 1e-5, round((t0 + i * 1e-5) * 1e6))
            for i, m in enumerate(target[w * RATE:(w + 1) * RATE]):
                t = t0 + 0.001 + i / RATE * 0.99
                ecu.receive(m, t, round(t * 1e6))
        events = _events_on(listener, "ECU_SECURITY_EVENT", ecu.sender)
    finally:
        cleanup2()
        cleanup()
    assert sum(e["CanId"] == 0x110 for e in events) == 5
    assert len(events) == 5 * 5


def test_every_log_stream_is_bounded_per_kind():
    """EventBudget: at most 30 lines a minute per (event, message, reason, target); the next
    line says how many were dropped; a flood on one message leaves another's lines alone."""
    import structlog

    from turbojet_shared.realtime import EventBudget

    now = [0.0]
    budget = EventBudget(per_window=30, window_s=60.0, clock=lambda: now[0])
    kept = []
    for i in range(10_000):
        now[0] = i * 0.01  # 100 s of flapping at 100 lines a second
        for ev in ({"event": "fail_safe"}, {"event": "security_event", "message": "A",
                                            "reason": "mac"}):
            try:
                kept.append(budget(None, "warning", dict(ev)))
            except structlog.DropEvent:
                pass
    assert sum(e["event"] == "fail_safe" for e in kept) == 60  # two windows of 30
    second = [e for e in kept if e["event"] == "fail_safe"][30]
    assert second["suppressed"] == 6000 - 30
    assert budget(None, "info", {"event": "stopped"}) == {"event": "stopped"}
    for _ in range(100):  # an accepted drill is an audit record: never dropped
        assert budget(None, "info", {"event": "drill", "target": 0})
    now[0] = 1000.0
    assert budget(None, "info", {"event": "security_event", "message": "B",
                                 "reason": "mac"})  # another message: its own budget


def test_the_plant_under_a_forged_command_flood_does_the_same():
    from plant_sim.process import PlantLoop, PlantProcess
    from turbojet_shared.scenario import load_scenario

    bus, cleanup = open_bus("virtual")
    listener, cleanup2 = open_bus("virtual")
    try:
        sc = load_scenario("nominal")
        proc = PlantProcess(PlantLoop(sc, sc.seed), bus=bus, mode="realtime",
                            keys=KeyRing(BUS_KEY))
        ecu = _genuine("ECU", 0)
        sync(proc.parser, ecu)  # (the plant reads its own monotonic clock)
        answered_at_once(proc, ecu)
        frames = _forged("ECU_FUEL_CMD", {"Tick": 1, "FuelCmd": 80.0, "CmdValid": 1,
                                          "FailSafe": 0, "SessionTag": 7}, 5 * RATE)
        with structlog.testing.capture_logs() as logs:
            _flood(proc.receive, frames)
        events = _events_on(listener, "PLANT_SECURITY_EVENT", proc.sender)
    finally:
        cleanup2()
        cleanup()
    assert len(events) == 5 and {e["CanId"] for e in events} == {0x200}
    assert [e["event"] for e in logs].count("security_event") == 5
    assert _log_bytes(logs) < 20_000


def test_metrics_carry_the_reported_events_and_the_logs_own(tmp_path):
    """metrics.json ``security``: the events the processes sent, decoded from bus.log, and
    those the log's own rejections qualify (the recorder saw the flood too)."""
    import time

    from turbojet.logdecode import decode_bus_log
    from turbojet_shared.wire.ids import event_signals

    t0 = time.time()  # the log's time base (a log's reader judges the trips' chains)
    plant, ecu = _genuine("PLANT", 0), _genuine("ECU", 0)
    ev = SecurityMonitor(threshold=1).record("ECU_FUEL_CMD", "mac", 0.0)
    # a run's log: each process's first heartbeat (its trip), then the traffic
    lines = [(t0, plant.pack("PLANT_HEARTBEAT", {"State": 0, "UptimeS": 0, "DrillsEnabled": 0,
                                                  "Session": plant.fvm.trip})),
             (t0, ecu.pack("ECU_HEARTBEAT", {"State": 0, "UptimeS": 0,
                                             "Session": ecu.fvm.trip})),
             (t0, plant.pack("PLANT_SECURITY_EVENT", event_signals(ev)))]
    lines += [(t0 + i / RATE, m) for i, m in enumerate(_forged(
        "ECU_FUEL_CMD", {"Tick": 1, "FuelCmd": 80.0, "CmdValid": 1, "FailSafe": 0,
                         "SessionTag": 7}, 2 * RATE))]
    path = tmp_path / "bus.log"
    path.write_text("".join(f"({t:.6f}) vcan0 {m.arbitration_id:03X}##0"
                            f"{bytes(m.data).hex().upper()}\n" for t, m in lines))
    dec = decode_bus_log(path, keys=KeyRing(BUS_KEY))
    sec = dec.security
    assert sec["events_total"] == 1 and sec["events"][0]["sender"] == "plant"
    assert sec["events"][0]["message"] == "ECU_FUEL_CMD" and sec["events"][0]["reason"] == "mac"
    assert sec["in_log"]["events"] == 2 and sec["in_log"]["by"] == {"mac:ECU_FUEL_CMD": 2}


def test_the_monitor_shows_a_security_event():
    from turbojet.monitor import MonitorState, render_text

    st = MonitorState()
    st.add("PLANT_SENS_RPM", {"Rpm": 25000.0, "Tick": 700, "FailSafe": 0, "DrillActive": 0}, 7.0)
    st.add("ECU_SECURITY_EVENT", {"Kind": 1, "CanId": 0x110, "Failures": 10, "Events": 1}, 7.0)
    assert "SECURITY EVENT (ecu): MAC failures on PLANT_SENS_RPM (10 so far, event 1)" in \
        st.events[-1]
    assert "1 security event(s)" in render_text(st, {}, "test")


def test_every_test_the_threat_model_names_exists():
    """docs/threat-model.md points each control at a test: each must be there (a renamed or
    removed test would leave a claim without its proof)."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    text = (root / "docs" / "threat-model.md").read_text()
    refs = re.findall(r"(test_\w+\.py)(?:::(test_\w+\*?))?", text)
    assert len(refs) >= 15
    for path, name in refs:
        src = (root / "tests" / path).read_text()
        if name:
            pattern = rf"def {re.escape(name.rstrip('*'))}" + (r"\w*" if name.endswith("*") else r"\(")
            assert re.search(pattern, src), f"{path}::{name} named in docs/threat-model.md"
    # the bare names in a row ("`test_x`, `test_y`" after a file) are tests of that file too
    for row in text.splitlines():
        files = re.findall(r"(test_\w+\.py)", row)
        for bare in re.findall(r"`(test_\w+\*?)`", row):
            assert files and any(re.search(rf"def {re.escape(bare.rstrip('*'))}",
                                           (root / "tests" / f).read_text()) for f in files), bare
