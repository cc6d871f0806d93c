"""turbojet_shared.bus (bus specs, broker, safe sending) and turbojet_shared.realtime (Ratekeeper, ticks),
plus the pure pieces of the processes: sensor assembly, frames, settings."""

from __future__ import annotations

import contextlib
import json
import math
import signal
import socket
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from ecu.frames import SENSOR_MESSAGES, SensorAssembler, hold_frames, step_frames, timing_frame
from ecu.settings import SettingsError, load_settings
from ecu.status import EcuStatus, Mode
from turbojet_shared.bus import (
    BusSpec,
    BusSpecError,
    CandumpLogWriter,
    Sender,
    free_port,
    open_bus,
    parse_bus_spec,
    resolve_spec,
    start_broker,
    vcan_up,
)
from turbojet_shared.realtime import Ratekeeper, TickUnwrapper
from turbojet_shared.timing import UsHistogram, summarize_us, us_field
from turbojet_shared.wire.codec import Packer, Parser

PY = sys.executable


def _frame(i: int = 0x123, data: bytes = b"\x01\x02\x03") -> can.Message:
    return can.Message(arbitration_id=i, data=data, is_extended_id=False)


# --- specs ---------------------------------------------------------------------------------


@pytest.mark.parametrize("spec, parsed", [
    ("socketcan:vcan0", BusSpec("socketcan", "vcan0")),
    ("socketcan:can1", BusSpec("socketcan", "can1")),
    ("remote", BusSpec("remote")),
    ("remote:ws://127.0.0.1:54701", BusSpec("remote", "ws://127.0.0.1:54701")),
    ("virtual", BusSpec("virtual")),
    ("auto", BusSpec("auto")),
])
def test_parse_bus_spec(spec, parsed):
    assert parse_bus_spec(spec) == parsed
    assert str(parse_bus_spec(spec)) == spec


@pytest.mark.parametrize("spec", ["udp_multicast", "udp_multicast:239.0.0.1", "socketcan",
                                  "socketcan:", "remote:http://x", "remote:ws://", "kvaser:0",
                                  "", "vcan0"])
def test_bad_spec_is_a_clear_error(spec):
    with pytest.raises(BusSpecError) as exc:
        open_bus(spec)
    assert repr(spec) in str(exc.value)
    assert "socketcan:CHANNEL" in str(exc.value)  # says what is accepted


def test_auto_falls_back_to_remote_without_vcan0():
    if vcan_up("vcan0"):
        assert resolve_spec("auto") == BusSpec("socketcan", "vcan0")
    else:
        assert resolve_spec("auto") == BusSpec("remote")


# --- buses ---------------------------------------------------------------------------------


def test_virtual_bus_exchanges_a_frame():
    a, ca = open_bus("virtual")
    b, cb = open_bus("virtual")
    try:
        a.send(_frame())
        got = b.recv(1.0)
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02\x03"
        assert a.recv(0.05) is None  # no own messages
    finally:
        ca()
        cb()


def test_remote_broker_two_clients_exchange_a_frame():
    a, cleanup = open_bus("remote")  # the shared broker: started here (none was running)
    url = a.channel
    assert url == "ws://127.0.0.1:54701" and a.turbojet_owns_broker
    b, cb = open_bus(f"remote:{url}")
    try:
        a.send(_frame(0x110, bytes(range(8))))
        got = b.recv(2.0)
        assert got is not None and got.arbitration_id == 0x110
        assert bytes(got.data) == bytes(range(8))
        b.send(_frame(0x200))
        back = a.recv(2.0)
        assert back is not None and back.arbitration_id == 0x200
    finally:
        cb()
        cleanup()
    # the broker started by open_bus is gone with the cleanup
    port = int(url.rsplit(":", 1)[1])
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()


def test_remote_filters_apply_in_the_broker():
    broker = start_broker()
    try:
        tx, ctx = open_bus(broker.spec)
        rx, crx = open_bus(broker.spec, receive=[0x200, 0x500])
        try:
            for i in (0x110, 0x200, 0x300, 0x500):
                tx.send(_frame(i))
            got = []
            while (m := rx.recv(0.5)) is not None:
                got.append(m.arbitration_id)
            assert got == [0x200, 0x500]
        finally:
            ctx()
            crx()
    finally:
        broker.stop()
    assert broker.proc.poll() is not None


def test_candump_writer_lines_read_back(tmp_path):
    path = tmp_path / "x.log"
    w = CandumpLogWriter(path, channel="vcan0")
    msgs = [Packer().pack("ECU_FUEL_CMD", {"SessionTag": 1, "Tick": i, "FuelCmd": 100.0 + i, "CmdValid": 1,
                                           "FailSafe": 0}) for i in range(3)]
    t0 = round(w.clock(), 6) - 0.5  # received half a second ago: the stamp is kept
    for i, m in enumerate(msgs):
        m.timestamp = t0 + i * 0.01
        w.on_message_received(m)
    w.stop()
    lines = path.read_text().splitlines()
    assert lines[0].startswith(f"({t0:.6f}) vcan0 200##0")  # CAN FD, no BRS/ESI
    assert w.replaced == 0
    back = list(can.LogReader(str(path)))
    assert [bytes(m.data) for m in back] == [bytes(m.data) for m in msgs]


def test_candump_writer_stamps_with_its_own_clock(tmp_path):
    """Issue "Real time under faults" item 5: a receive stamp that is not a time near the
    recorder's own (+100 s, inf, NaN, an hour old) is replaced by the recorder's clock, the
    log's times never go backwards, and an error frame is recorded as candump does."""
    path = tmp_path / "x.log"
    w = CandumpLogWriter(path, channel="vcan0")
    now = w.clock()
    stamps = [now, now + 100.0, math.inf, math.nan, now - 3600.0, -math.inf, now + 0.01]
    for i, ts in enumerate(stamps):
        m = Packer().pack("ECU_FUEL_CMD", {"SessionTag": 1, "Tick": i, "FuelCmd": 100.0, "CmdValid": 1,
                                           "FailSafe": 0})
        m.timestamp = ts
        w.on_message_received(m)
    w.on_message_received(can.Message(timestamp=now, is_error_frame=True,  # bus error, ctrl
                                      arbitration_id=0x084, data=bytes(8)))
    w.stop()
    assert w.replaced == 5 and w.error_frames == 1 and w.count == len(stamps) + 1
    back = list(can.LogReader(str(path)))
    times = [m.timestamp for m in back]
    assert all(math.isfinite(t) for t in times)
    assert times == sorted(times)  # never backwards
    assert times[0] == pytest.approx(now, abs=1e-6)
    assert max(times) - now < 1.0  # the +100 s stamp did not carry the log forward
    assert back[-1].is_error_frame  # can.LogReader knows one with the bus-error class set
    assert path.read_text().splitlines()[-1].split()[2] == "20000084#0000000000000000"
    assert sum(not m.is_error_frame for m in back) == len(stamps)


@pytest.mark.parametrize("ts", [math.inf, -math.inf, math.nan])
def test_parser_rejects_a_frame_stamped_with_no_time(ts):
    """A receive time of inf/NaN (a hand-edited log, a transport's stamp) is a rejected frame
    (freshness: nothing to judge it by), never a crash, and the next frame is decoded."""
    p = Parser()
    bad = Packer().pack("ECU_FUEL_CMD", {"SessionTag": 1, "Tick": 1, "FuelCmd": 100.0, "CmdValid": 1,
                                         "FailSafe": 0})
    bad.timestamp = ts
    assert p.update(bad, ts) is None
    good = Packer().pack("ECU_FUEL_CMD", {"SessionTag": 1, "Tick": 2, "FuelCmd": 100.0, "CmdValid": 1,
                                          "FailSafe": 0})
    good.timestamp = 1700000000.0
    assert p.update(good, good.timestamp) is not None
    assert p.stats()["freshness_errors"] == 1


# --- safe sending --------------------------------------------------------------------------


def test_sender_makes_values_sendable():
    fixes = []
    s = Sender(None, on_fix=lambda m, sig, v: fixes.append((m, sig)))
    v = s.safe("ECU_ACT_FD", {"BetaHat": float("nan"), "DBeta": float("inf")})
    assert v["BetaHat"] == 0.0 and math.isfinite(v["DBeta"])
    v = s.safe("ECU_GLR_P4", {"BiasHat": -0.8, "Stat": -float("inf")})
    assert v["BiasHat"] == -0.32 and math.isfinite(v["Stat"])
    v = s.safe("PLANT_APPLIED", {"Tick": 3, "Source": 0, "FuelApplied": 300.0, "CmdAge": 99})
    assert v["FuelApplied"] == 250.0 and v["CmdAge"] == 63
    assert ("ECU_ACT_FD", "BetaHat") in fixes and ("PLANT_APPLIED", "CmdAge") in fixes
    # in-range values pass unchanged (what the offline quantisation assumes)
    assert s.safe("PLANT_SENS_RPM", {"Tick": 7, "FuelCmdStale": 0, "DrillActive": 1,
                                     "Rpm": 27000.123}) == {
        "Tick": 7, "FuelCmdStale": 0, "DrillActive": 1, "Rpm": 27000.123}
    msg = s.pack("ECU_ACT_FD", {"BetaHat": float("nan"), "DBeta": 1e300})
    frame = Parser().update(msg, 0.0)
    assert frame is not None and math.isfinite(frame.signals["DBeta"])


# --- realtime ------------------------------------------------------------------------------


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


def test_ratekeeper_absolute_deadlines_and_overruns():
    c = FakeClock()
    rk = Ratekeeper(0.01, clock=c, sleep=c.sleep)
    t0 = c.t
    for n in range(1, 6):  # work of 3 ms per frame: wakes exactly on the grid
        c.t += 0.003
        assert rk.keep_time() == pytest.approx(0.0, abs=1e-12)
        assert c.t == pytest.approx(t0 + n * 0.01)
    assert rk.remaining == pytest.approx(0.01)
    c.t += 0.015  # a late frame, less than a period behind: late, no overrun
    assert rk.keep_time() == pytest.approx(0.005)
    assert rk.overruns == 0
    c.t += 0.035  # more than a period behind: an overrun, the grid skips forward (no burst)
    late = rk.keep_time()
    assert late > 0.01 and rk.overruns == 1
    assert (rk.deadline - t0) / 0.01 == pytest.approx(round((rk.deadline - t0) / 0.01))
    assert 0 < rk.remaining <= 0.01
    assert rk.frame == 7


def test_ratekeeper_real_clock_runs_at_rate():
    rk = Ratekeeper(0.01)
    t0 = time.monotonic()
    late = [rk.keep_time() for _ in range(20)]
    assert 0.18 <= time.monotonic() - t0 < 0.6
    assert all(x >= 0 for x in late)


def test_tick_unwrapper_wraps_and_tolerates_late_frames():
    u = TickUnwrapper()
    assert [u(t) for t in (65534, 65535, 0, 1)] == [65534, 65535, 65536, 65537]
    assert u(65535) == 65535  # a late frame of an earlier tick
    assert u(2) == 65538


def test_us_histogram_against_numpy():
    rng = np.random.default_rng(5)
    v = rng.lognormal(5.0, 1.0, 20000)  # us
    h = UsHistogram()
    for x in v:
        h.record_us(x)
    s = h.summary()
    assert s["n"] == v.size
    r = np.round(v)
    for key, q in (("p50", 50), ("p99", 99), ("p999", 99.9)):
        # within HdrHistogram's 3 digits of the samples' ranks around the quantile
        lo, hi = np.percentile(r, [q - 0.05, min(q + 0.05, 100)])
        assert lo * (1 - 1e-3) <= s[key] <= hi * (1 + 1e-3), (key, s[key], lo, hi)
    assert s["max"] == pytest.approx(r.max(), rel=1e-3)
    assert summarize_us([]) == {"n": 0, "p50": None, "p99": None, "p999": None, "max": None}
    h.record_us(1e12)  # beyond the histogram's range: held at its top and counted
    assert h.summary()["saturated"] == 1


def test_timing_fields_never_saturate_silently():
    assert us_field(0.0123) == (12300, 0)
    assert us_field(0.070) == (65535, 1) and us_field(float("inf")) == (65535, 1)
    assert us_field(float("nan")) == (0, 0) and us_field(-1.0) == (0, 0)
    name, v = timing_frame(0.0005, 0.2, 0.0003, overrun=True)
    assert name == "ECU_TIMING"
    assert v["LatenessUs"] == 500 and v["LatenessSat"] == 0
    assert v["LatencyUs"] == 65535 and v["LatencySat"] == 1
    assert v["ComputeUs"] == 300 and v["Overrun"] == 1
    back = Parser().update(Packer().pack(name, v), 0.0).signals
    assert back["LatencySat"] == 1 and back["LatenessUs"] == 500


# --- ECU frames ----------------------------------------------------------------------------


def _sensor_msgs(packer: Packer, tick: int, y=(27000.0, 4000.0, 150.0, 1500.0, 600.0),
                 fuel: float = 100.0, source: int = 0, age: int = 0, fail_safe: int = 0):
    sigs = ("Rpm", "P2", "T2", "P4", "T4")
    applied = packer.pack("PLANT_APPLIED", {"Tick": tick, "Source": source,
                                            "FuelApplied": fuel, "CmdAge": age})
    return [applied] + [
        packer.pack(m, {"Tick": tick, "FuelCmdStale": 0, "DrillActive": 0,
                        "FailSafe": fail_safe if i == 2 else 0, s: v})
        for i, (m, s, v) in enumerate(zip(SENSOR_MESSAGES, sigs, y))]


def test_a_sensor_frames_fail_safe_bit_is_honoured():
    """Issue "Real time under faults" item 2: a set one of whose sensor frames says FailSafe
    is not the ECU's fuel whatever PLANT_APPLIED.Source says (the integrator then tracks the
    fuel applied, the valve monitor does not judge it)."""
    packer, parser, asm = Packer(), Parser(), SensorAssembler()
    got = [asm.add(parser.update(m, 0.0)) for m in _sensor_msgs(packer, 1, fail_safe=1)]
    own = [asm.add(parser.update(m, 0.0)) for m in _sensor_msgs(packer, 2)]
    assert got[-1].fail_safe and not got[-1].commanded
    assert not own[-1].fail_safe and own[-1].commanded


def test_sensor_assembler_completes_sets_and_drops_stale_ticks():
    packer, parser, asm = Packer(), Parser(), SensorAssembler()
    sets = []
    m1 = _sensor_msgs(packer, 1)
    m2 = _sensor_msgs(packer, 2, (27001.0, 4001.0, 151.0, 1501.0, 601.0), 123.4567, 1, 2)
    m3 = _sensor_msgs(packer, 3)
    for m in m1[:3] + m2 + m3[1:]:  # tick 1 never completes; tick 3 lacks PLANT_APPLIED
        s = asm.add(parser.update(m, 0.0))
        if s is not None:
            sets.append(s)
    assert [s.tick for s in sets] == [2]
    assert sets[0].y.tolist() == [27001.0, 4001.0, 151.0, 1501.0, 601.0]
    assert sets[0].u_applied == pytest.approx(123.4567, abs=1e-9)
    assert (sets[0].applied_source, sets[0].cmd_age) == (1, 2)
    assert asm.incomplete == 1
    s = asm.add(parser.update(m3[0], 0.0))  # the applied frame completes tick 3
    assert s is not None and s.tick == 3 and s.u_applied == 100.0


def test_step_frames_order_and_hold():
    st = EcuStatus()
    st.rpm_ref, st.beta_hat = 28000.0, 0.25
    fr = step_frames(70000, 120.0, st, 0x123456)
    names = [n for n, _ in fr]
    assert names[:5] == ["ECU_STATUS", "ECU_FUEL_CMD", "ECU_ACT_FD", "ECU_PROTECT",
                         "ECU_HEALTH"]
    assert names[5:10] == [f"ECU_GLR_{s}" for s in ("RPM", "P2", "T2", "P4", "T4")]
    assert names[10:] == [f"ECU_PAM_{s}" for s in ("RPM", "P2", "T2", "P4", "T4")]
    assert fr[0][1]["Tick"] == 70000 % 65536
    assert fr[4][1]["HealthValid"] == 0  # no health estimated: the tester must not read zeros
    packer = Packer()
    for n, v in fr:
        packer.pack(n, v)  # every value encodable
    st.health[:] = (-0.0213, 0.5, -0.5, 0.0)  # beyond the frame's range: bounded, not refused
    st.health_valid = st.degraded = True
    got = dict(step_frames(1, 120.0, st, 0x123456))["ECU_HEALTH"]
    assert got["EtaC"] == -0.0213 and got["FlowC"] == 0.2 and got["EtaT"] == -0.2
    assert got["Degraded"] == got["HealthValid"] == 1
    packer.pack("ECU_HEALTH", got)
    for name, code in (("pi", 0), ("smc", 1), ("pi-rec", 2)):  # every controller its own code
        st.controller = name
        status = dict(step_frames(1, 120.0, st, 0x123456))["ECU_STATUS"]
        assert status["Controller"] == code
        assert Parser().update(Sender(None).pack("ECU_STATUS", status), 0.0).signals[
            "Controller"] == code
    assert fr[1][1]["SessionTag"] == 0x56  # every command says which ECU sent it
    hold = hold_frames(5, 99.0, st, 0x123456)
    assert hold[0][1]["Mode"] == int(Mode.DEGRADED_STALE_INPUT)
    assert hold[1][1]["CmdValid"] == 0 and hold[1][1]["FuelCmd"] == 99.0
    assert hold[1][1]["SessionTag"] == 0x56
    with pytest.raises(ValueError, match="SessionTag 0"):
        step_frames(1, 120.0, st, 0x123400)  # a Session new_session_id(tagged=True) never draws


# --- ECU settings --------------------------------------------------------------------------


def test_settings_file_env_and_overrides(tmp_path, monkeypatch):
    f = tmp_path / "ecu.toml"
    f.write_text('mode = "lockstep"\nbus = "virtual"\n[core]\nsensor_fd = "pam"\n'
                 '[core.pi]\nkp = 0.01\n')
    monkeypatch.setenv("TURBOJET_ECU_CORE__FTC", "false")
    s = load_settings(f, core={"controller": "pi"})
    assert s.mode == "lockstep" and s.bus == "virtual"
    assert s.core.sensor_fd == "pam" and s.core.pi.kp == 0.01 and s.core.ftc is False
    monkeypatch.setenv("TURBOJET_ECU_MODE", "realtime")
    assert load_settings(f).mode == "realtime"  # env over file
    assert load_settings(f, mode="lockstep").mode == "lockstep"  # command line over env


def test_shipped_example_settings_load():
    from pathlib import Path

    s = load_settings(Path(__file__).resolve().parents[1] / "config" / "ecu.toml")
    assert s.mode == "realtime" and s.core.controller == "smc" and s.bus == "socketcan:vcan0"


@pytest.mark.parametrize("text, field", [
    ('[core]\nsensor_fd = "xyz"\n', "core.sensor_fd"),
    ('bus = "udp_multicast"\n', "bus"),
    ('max_catchup = 0\n', "max_catchup"),
    ('bogus = 1\n', "bogus"),
])
def test_bad_settings_name_the_field(tmp_path, text, field):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(SettingsError) as exc:
        load_settings(f)
    assert f"{field}:" in str(exc.value)


def test_ecu_main_exits_2_on_bad_settings(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('[core]\ncontroller = "lqr"\n')
    proc = subprocess.run([PY, "-m", "ecu", "--config", str(f)], capture_output=True,
                          text=True, check=False, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "core.controller" in proc.stderr


def test_numpy_values_pack():
    s = Sender(None)
    s.pack("ECU_GLR_RPM", {"BiasHat": np.float64(0.01), "Stat": np.float64(3.5)})


def test_hand_started_ecu_and_plant_meet_on_remote(tmp_path):
    """`python -m ecu --bus remote` and `python -m plant_sim --bus remote`, started by hand one
    after the other, join one broker (the first starts it and names it in its log) and run
    a lockstep scenario together; `turbojet broker` serves the same port in the foreground."""
    from turbojet_shared.bus import broker_accepting

    if broker_accepting():
        pytest.skip("a shared broker is already running on this host")
    ecu_log = tmp_path / "ecu.log"
    with ecu_log.open("w") as fe:
        ecu = subprocess.Popen([PY, "-m", "ecu", "--bus", "remote", "--mode", "lockstep",
                                "--scenario", "nominal"], stdout=fe, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while '"bus_opened"' not in ecu_log.read_text():
            assert ecu.poll() is None and time.monotonic() < deadline, ecu_log.read_text()
            time.sleep(0.1)
        text = ecu_log.read_text()
        assert '"broker_started"' in text and "ws://127.0.0.1:54701" in text
        plant = subprocess.run([PY, "-m", "plant_sim", "--bus", "remote", "--mode", "lockstep",
                                "--scenario", "nominal", "--duration", "0.5"],
                               capture_output=True, text=True, timeout=180, check=False)
        assert plant.returncode == 0, plant.stderr[-2000:]
        assert '"broker_started"' not in plant.stderr  # it joined
        assert '"samples": 50' in plant.stderr or '"samples":50' in plant.stderr.replace(" ", "")
    finally:
        ecu.send_signal(signal.SIGTERM)
        ecu.wait(timeout=30)
    assert '"steps": 50' in ecu_log.read_text().replace('"steps":50', '"steps": 50')
    assert not broker_accepting()  # it ended with the ECU that started it
    # the foreground broker on the default port
    broker = subprocess.Popen([PY, "-m", "turbojet", "broker"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        line = broker.stdout.readline()
        assert "remote:ws://127.0.0.1:54701" in line, line + broker.stderr.read()
        a, ca = open_bus("remote")
        try:
            assert not a.turbojet_owns_broker  # joined the foreground one
        finally:
            ca()
    finally:
        broker.send_signal(signal.SIGINT)
        assert broker.wait(timeout=30) == 0
    assert not broker_accepting()


def test_us_histogram_records_counts_like_single_values():
    a, b = UsHistogram(), UsHistogram()
    for v, n in ((10, 3), (200, 5), (70_000_000, 2)):
        a.record_us(v, n)
        for _ in range(n):
            b.record_us(v)
    assert a.summary() == b.summary() and a.summary()["saturated"] == 2
    a.record_us(5, 0)  # nothing recorded
    assert a.count == 10


def _raw_client(url: str, config: dict | None = None):
    """A websocket speaking the broker's JSON protocol itself: what any process on the host
    can send, whatever python-can's client would check."""
    from can_remote.websocket import WebSocket

    ws = WebSocket(url, ["can.json.v1"])
    ws.send(json.dumps({"type": "bus_request", "payload": {"config": config or {}}}))
    assert ws.wait(5.0) and json.loads(ws.read())["type"] == "bus_response"
    return ws


#: events no CAN bus can carry: an ID beyond 32 bits, an 11-bit ID past 0x7FF, 12 bytes in a
#: classic frame, a non-finite timestamp (json.dumps writes it as Infinity)
_BAD_EVENTS = [
    {"arbitration_id": 1 << 40, "is_extended_id": True, "dlc": 1, "data": [1]},
    {"arbitration_id": 0x800, "is_extended_id": False, "dlc": 1, "data": [1]},
    {"arbitration_id": 0x123, "is_extended_id": False, "dlc": 8, "data": list(range(12))},
    {"arbitration_id": 0x124, "is_extended_id": False, "dlc": 1, "data": [1],
     "timestamp": math.inf},
]


def _after_bad_events(spec: str, url: str) -> tuple[list[int], float]:
    """Send the bad events from a raw client, then a valid frame stamped +100 s from it and one
    from a python-can client; what a third (python-can) client receives: IDs, and the +100 s
    frame's timestamp less now."""
    rx, crx = open_bus(spec)
    tx, ctx = open_bus(spec)
    raw = _raw_client(url, config={"preserve_timestamps": True})
    try:
        for ev in _BAD_EVENTS:
            raw.send(json.dumps({"type": "message", "payload": ev}))
        raw.send(json.dumps({"type": "message", "payload": {
            "arbitration_id": 0x201, "dlc": 1, "data": [7], "timestamp": time.time() + 100.0}}))
        time.sleep(0.3)
        tx.send(_frame(0x202))
        got, stamp = [], math.nan
        while (m := rx.recv(1.0)) is not None:
            got.append(m.arbitration_id)
            if m.arbitration_id == 0x201:
                stamp = m.timestamp - time.time()
        return got, stamp
    finally:
        raw.close()
        ctx()
        crx()


def test_one_event_cannot_silence_the_broker(tmp_path):
    """Issue "Real time under faults" item 4: python-can-remote's server puts a frame no bus
    can carry on its virtual bus, and every receiving client's delivery thread dies packing it
    (reproduced here on the upstream server: the receiver is blind after the first bad event);
    a client's ``preserve_timestamps`` lets it stamp frames with any time. Ours drops and counts
    such frames, delivers the rest, and stamps every frame itself."""
    broker = start_broker(log_path=tmp_path / "broker.log")
    try:
        got, stamp = _after_bad_events(broker.spec, broker.url)
    finally:
        broker.stop()
    assert got == [0x201, 0x202]  # the bad ones dropped, the receiver still served
    assert abs(stamp) < 2.0  # the broker's clock, not the sender's +100 s
    log = (tmp_path / "broker.log").read_text()
    assert log.count("dropped frame") == len(_BAD_EVENTS)
    assert "0x10000000000 out of range for an extended" in log and "0x800 out of range" in log
    assert "12 data bytes" in log
    assert "not finite" in log and "ignored a client's bus options ['preserve_timestamps']" in log

    port = free_port("127.0.0.1")  # the upstream server, started the way we used to
    proc = subprocess.Popen(
        [sys.executable, "-m", "can_remote", "--interface", "virtual", "--channel",
         f"upstream-{port}", "--host", "127.0.0.1", "--port", str(port)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        for _ in range(100):
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.2):
                break
            time.sleep(0.05)
        url = f"ws://127.0.0.1:{port}"
        got, _ = _after_bad_events(f"remote:{url}", url)
    finally:
        proc.terminate()
        proc.wait(5)
    assert got == []  # blind: the first bad event killed its delivery thread


def test_quiet_watch_says_once_when_the_bus_goes_quiet_and_comes_back():
    """Issue "Real time under faults" item 4: a receiver notices a bus that went quiet (no
    frame at all for ``quiet_s`` after the first), once per silence, and when it comes back."""
    from turbojet_shared.realtime import QuietWatch

    q = QuietWatch(0.1)
    assert q.check(5.0) is None  # nothing heard yet: waiting, not deaf
    assert q.heard(10.0) is None
    assert q.check(10.1) is None  # not longer than quiet_s
    ev = q.check(10.15)
    assert ev is not None and ev[0] == "bus_quiet" and ev[1]["since_s"] == pytest.approx(0.15)
    assert q.quiet and q.check(11.0) is None  # said once
    assert q.summary(10.5) == {"episodes": 1, "quiet_s": 0.5}  # still going
    ev = q.heard(10.75)
    assert ev == ("bus_active", {"quiet_s": 0.75, "episodes": 1}) and not q.quiet
    assert q.heard(10.76) is None and q.check(10.8) is None
    assert q.check(11.0)[0] == "bus_quiet" and q.episodes == 2
    with pytest.raises(ValueError, match="quiet_s"):
        QuietWatch(0.0)
