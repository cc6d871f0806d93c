"""The CAN wire contract: DBC, E2E (CRC + alive counter), Packer/Parser, offline quantisation."""

from __future__ import annotations

import math
import subprocess
import sys
import zlib
from pathlib import Path

import can
import numpy as np
import pytest

from turbojet_shared.wire import codec, e2e, quantize
from turbojet_shared.wire.codec import EncodeValueError, Packer, Parser, decode_log, load_database

DB = load_database()
ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "turbojet.dbc"
SENSORS = ("RPM", "P2", "T2", "P4", "T4")

EXPECTED_IDS = {
    **{f"PLANT_SENS_{s}": 0x110 + i for i, s in enumerate(SENSORS)},
    "PLANT_APPLIED": 0x115,
    "ECU_FUEL_CMD": 0x200,
    "ECU_STATUS": 0x300,
    "ECU_ACT_FD": 0x301,
    "ECU_PROTECT": 0x302,
    "ECU_HEALTH": 0x303,
    **{f"ECU_GLR_{s}": 0x310 + i for i, s in enumerate(SENSORS)},
    **{f"ECU_PAM_{s}": 0x318 + i for i, s in enumerate(SENSORS)},
    "ECU_TIMING": 0x3F0,
    "PLANT_TIMING": 0x3F1,
    "PLANT_TRUTH_RPM": 0x400,
    "PLANT_TRUTH_FAULT_A": 0x401,
    "PLANT_TRUTH_FAULT_B": 0x402,
    "PLANT_TRUTH_ENGINE": 0x403,
    "TESTER_DRILL": 0x500,
    "PLANT_DRILL_ACK": 0x501,
    "ECU_HEARTBEAT": 0x700,
    "PLANT_HEARTBEAT": 0x701,
    "PLANT_CONTROL": 0x702,
    "ECU_SECURITY_EVENT": 0x7F0,
    "PLANT_SECURITY_EVENT": 0x7F1,
    "ECU_SYNC_REQ": 0x7E0,
    "PLANT_SYNC_REQ": 0x7E1,
    "TESTER_SYNC_REQ": 0x7E2,
    "PLANT_DRILL_REQ": 0x7E3,
    "ECU_SYNC_RESP": 0x7E8,
    "PLANT_SYNC_RESP": 0x7E9,
    "TESTER_SYNC_RESP": 0x7EA,
    "PLANT_DRILL_SYNC": 0x7EB,
}
SYNC = {"ECU_SYNC_REQ", "PLANT_SYNC_REQ", "TESTER_SYNC_REQ", "PLANT_DRILL_REQ", "ECU_SYNC_RESP",
        "PLANT_SYNC_RESP", "TESTER_SYNC_RESP", "PLANT_DRILL_SYNC"}
EVENT_MESSAGES = {"TESTER_DRILL", "PLANT_DRILL_ACK", "PLANT_CONTROL", "ECU_SECURITY_EVENT",
                  "PLANT_SECURITY_EVENT", *SYNC}
HEARTBEATS = {"ECU_HEARTBEAT", "PLANT_HEARTBEAT"}
UNBOUNDED_FLOAT_TEST = (-1.0e30, 1.0e30, 1.2345)

TRAILER = ("Freshness", "KeyId", "Mac")  # filled by the Packer (SecOC), never given
ALL_SIGNALS = [(m.name, s.name) for m in DB.messages for s in m.signals if s.name not in TRAILER]


def sig(message: str, signal: str):
    return DB.get_message_by_name(message).get_signal_by_name(signal)


def default_value(s) -> float:
    """An in-range value for a signal (its minimum, or 0 if unbounded)."""
    return 0 if s.minimum is None else s.minimum


def defaults(message: str) -> dict[str, float]:
    m = DB.get_message_by_name(message)
    return {s.name: default_value(s) for s in m.signals
            if s.name not in ("Crc", "Counter", *TRAILER)}


def values_for(s) -> list[float]:
    if s.minimum is None:
        return list(UNBOUNDED_FLOAT_TEST)
    if s.name == "Counter":  # 15 is never sent
        return [0, e2e.COUNTER_MAX, 7]
    middle = (s.minimum + s.maximum) / 2
    if not s.is_float:
        middle = s.minimum + round((middle - s.minimum) / s.scale) * s.scale
    return [s.minimum, s.maximum, middle]


def bits(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=np.float64).view(np.uint64)


# --------------------------------------------------------------------------- DBC


def test_dbc_messages_ids_senders_and_cycle_times():
    assert {m.name: m.frame_id for m in DB.messages} == EXPECTED_IDS
    assert {DB.nodes[i].name for i in range(len(DB.nodes))} == {"PLANT", "ECU", "TESTER"}
    for m in DB.messages:
        assert m.length == 16 and m.is_fd and not m.is_extended_frame
        assert m.senders == [m.name.split("_")[0]], m.name
        assert m.comment, m.name
        if m.name in EVENT_MESSAGES:
            assert m.cycle_time is None
        else:
            assert m.cycle_time == (1000 if m.name in HEARTBEATS else 10), m.name


@pytest.mark.parametrize("message", [m.name for m in DB.messages])
def test_dbc_e2e_header_and_signal_metadata(message):
    m = DB.get_message_by_name(message)
    crc, counter = m.get_signal_by_name("Crc"), m.get_signal_by_name("Counter")
    assert (crc.start, crc.length, counter.start, counter.length) == (0, 8, 8, 4)
    assert (counter.minimum, counter.maximum) == (0, e2e.COUNTER_MAX)
    fresh, kid = m.get_signal_by_name("Freshness"), m.get_signal_by_name("KeyId")
    mac = m.get_signal_by_name("Mac")
    assert (fresh.start, fresh.length, kid.start, kid.length, mac.start, mac.length) == (
        64, 24, 88, 2, 90, 38)
    for s in m.signals:
        if s.name not in TRAILER:
            assert s.start + s.length <= 64, f"{message}.{s.name} must stay in bytes 0..7"
        assert s.byte_order == "little_endian"
        assert s.comment, f"{message}.{s.name}"
        assert s.receivers, f"{message}.{s.name}"
        if s.is_float or s.scale != 1:
            assert s.unit, f"{message}.{s.name} needs a unit"
        if s.is_float:
            assert s.length == 32
        if s.minimum is not None and not s.is_float:  # the DBC range fits the raw field
            lo, hi = (round((v - s.offset) / s.scale) for v in (s.minimum, s.maximum))
            if s.is_signed:
                assert -(2 ** (s.length - 1)) <= lo <= hi < 2 ** (s.length - 1)
            else:
                assert 0 <= lo <= hi < 2**s.length


def test_dbc_enums_and_floats():
    status = DB.get_message_by_name("ECU_STATUS")
    assert status.get_signal_by_name("Mode").choices[4] == "DEGRADED_STALE_INPUT"
    assert status.get_signal_by_name("Isolated").choices[6] == "T4"
    assert (
        DB.get_message_by_name("TESTER_DRILL").get_signal_by_name("Command").choices[2] == "INJECT"
    )
    floats = {(m, s) for m, s in ALL_SIGNALS if sig(m, s).is_float}
    assert floats == {("ECU_ACT_FD", "DBeta"), ("PLANT_TRUTH_RPM", "RpmTrue")} | {
        (f"ECU_{k}_{s}", "Stat") for k in ("GLR", "PAM") for s in SENSORS
    }


def test_dbc_path_and_strict_load():
    assert codec.dbc_path().is_file()
    assert load_database() is load_database()
    import cantools

    cantools.database.load_file(str(DBC), strict=True)


def test_cantools_dump_is_clean():
    r = subprocess.run(
        [sys.executable, "-m", "cantools", "dump", str(DBC)],
        check=False,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert "warning" not in (r.stdout + r.stderr).lower()
    assert "ECU_FUEL_CMD" in r.stdout


def test_cantools_decode_reads_candump_log(tmp_path):
    m = Packer().pack(
        "PLANT_SENS_RPM", {"FuelCmdStale": 0, "DrillActive": 1, "FailSafe": 0, "Tick": 7,
                           "Rpm": 12345.67}
    )
    log = tmp_path / "candump.log"  # a CAN FD line: ID##<flags><data>
    log.write_text(f"(1700000000.000000) vcan0 {m.arbitration_id:03X}##0{m.data.hex().upper()}\n")
    with log.open() as stdin:
        r = subprocess.run(
            [sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC)],
            stdin=stdin,
            check=False,
            capture_output=True,
            text=True,
        )
    assert r.returncode == 0, r.stderr
    assert "PLANT_SENS_RPM(" in r.stdout
    assert "Rpm: 12345.67 rpm" in r.stdout and "Tick: 7" in r.stdout


# --------------------------------------------------------------------------- E2E


def test_crc_check_value():
    assert e2e.crc8_j1850(b"123456789") == 0x4B
    assert e2e.crc8_j1850(b"") == 0x00  # init 0xFF xor-out 0xFF


def test_crc_covers_every_payload_bit_and_the_id():
    payload = bytes([0, 0x12, 0x34, 0x56, 0x78, 0x9A, 0xBC, 0xDE])
    ref = e2e.compute_crc(0x110, payload)
    assert ref == e2e.crc8_j1850(bytes([0x10, 0x01]) + payload[1:])
    assert e2e.compute_crc(0x110, bytes([0xFF]) + payload[1:]) == ref  # byte 0 not covered
    for byte in range(1, 8):
        for bit in range(8):
            flipped = bytearray(payload)
            flipped[byte] ^= 1 << bit
            assert e2e.compute_crc(0x110, bytes(flipped)) != ref, (byte, bit)
    for bit in range(11):
        assert e2e.compute_crc(0x110 ^ (1 << bit), payload) != ref, bit


def test_counter_check_statuses():
    cc = e2e.CounterCheck(max_delta=2)
    S = e2e.CounterStatus
    assert cc.classify(None, 3) is S.INITIAL
    assert cc.classify(14, 0) is S.OK
    assert cc.classify(13, 0) is S.OK_SOME_LOST
    assert cc.classify(5, 5) is S.REPEATED
    assert cc.classify(5, 10) is S.WRONG_SEQUENCE
    assert cc.classify(5, 4) is S.WRONG_SEQUENCE
    assert cc.classify(5, 15) is S.INVALID
    assert [cc.update(c) for c in (0, 1, 3, 3, 9, 10)] == [
        S.INITIAL,
        S.OK,
        S.OK_SOME_LOST,
        S.REPEATED,
        S.WRONG_SEQUENCE,
        S.OK,
    ]
    assert e2e.CounterCheck(max_delta=1).classify(0, 2) is S.WRONG_SEQUENCE
    assert [e2e.next_counter(c) for c in (0, 13, 14)] == [1, 14, 0]


# --------------------------------------------------------------------------- Packer / Parser


@pytest.mark.parametrize(("message", "signal"), ALL_SIGNALS)
def test_round_trip_every_signal(message, signal):
    s = sig(message, signal)
    packer = Packer()
    for v in values_for(s):
        values = defaults(message)
        if signal != "Crc":  # Crc is always computed by the packer
            values[signal] = v
        msg = packer.pack(message, values)
        assert msg.arbitration_id == EXPECTED_IDS[message] and msg.dlc == 16 and msg.is_fd
        assert not msg.is_extended_id
        frame = Parser(names=[message]).update(msg, 0.0)
        assert frame is not None and frame.name == message
        assert frame.counter == frame.signals["Counter"] == msg.data[1] & 0x0F
        assert frame.signals["Crc"] == msg.data[0] == e2e.compute_crc(msg.arbitration_id, msg.data)
        if signal == "Crc":
            continue
        got = frame.signals[signal]
        if s.is_float:
            assert got == float(np.float32(v))
        else:
            assert abs(got - v) <= s.scale / 2 * (1 + 1e-9)


def test_reserved_bits_are_zero():
    data = Packer().pack("PLANT_CONTROL", {"Alarm": 1, "Collision": 1, "InCharge": 255,
                                           "Other": 255, "Refused": 65535,
                                           "Handovers": 255}).data
    assert data[1] & 0xC0 == 0  # bits 14..15
    data = Packer().pack("PLANT_APPLIED", {"Source": 3, "Tick": 0xFFFF, "FuelApplied": 250,
                                           "CmdAge": 63}).data
    assert data[1] & 0xC0 == 0 and data[7] & 0xC0 == 0  # bits 14..15, 62..63


@pytest.mark.parametrize(
    ("message", "signal", "value"),
    [
        ("PLANT_SENS_RPM", "Rpm", 60000.5),
        ("PLANT_SENS_T2", "T2", -61.0),
        ("ECU_FUEL_CMD", "FuelCmd", 29.0),
        ("ECU_FUEL_CMD", "FuelCmd", 251.0),
        ("ECU_GLR_P4", "BiasHat", 0.33),
        ("TESTER_DRILL", "Magnitude", 1.01),
        ("PLANT_SENS_RPM", "Rpm", math.nan),
    ],
)
def test_out_of_range_encode_names_message_and_signal(message, signal, value):
    with pytest.raises(ValueError, match=rf"^{message}\.{signal}: ") as info:
        Packer().pack(message, {**defaults(message), signal: value})
    assert isinstance(info.value, EncodeValueError)
    assert (info.value.message_name, info.value.signal_name) == (message, signal)


def test_numpy_scalars_are_accepted():
    values = {"Tick": np.uint16(9), "FuelCmd": np.float32(100.5), "CmdValid": np.bool_(True),
              "FailSafe": np.bool_(False), "SessionTag": np.uint8(7)}
    frame = Parser().update(Packer().pack("ECU_FUEL_CMD", values), 0.0)
    assert frame.signals == {**frame.signals, "Tick": 9, "FuelCmd": 100.5, "CmdValid": 1}
    with pytest.raises(ValueError, match=r"ECU_FUEL_CMD\.FuelCmd: value 300"):
        Packer().pack("ECU_FUEL_CMD", {**values, "FuelCmd": np.float64(300.0)})


def test_missing_unknown_signal_and_message():
    with pytest.raises(ValueError, match=r"PLANT_APPLIED\.CmdAge: missing"):
        Packer().pack("PLANT_APPLIED", {"Tick": 1, "Source": 0, "FuelApplied": 100.0})
    with pytest.raises(ValueError, match=r"PLANT_APPLIED\.Bogus: no such"):
        Packer().pack("PLANT_APPLIED", {"Tick": 1, "Source": 0, "FuelApplied": 100.0,
                                        "CmdAge": 0, "Bogus": 1})
    with pytest.raises(KeyError, match="NOPE"):
        Packer().pack("NOPE", {})


def sensor(packer: Packer, tick: int, **kw) -> can.Message:
    return packer.pack("PLANT_SENS_RPM", {**defaults("PLANT_SENS_RPM"), "Tick": tick, **kw})


def test_long_sequence_accepted_and_counter_wraps():
    packer, parser = Packer(), Parser()
    frames = [parser.update(sensor(packer, k, Rpm=100.0 + k), 0.01 * k) for k in range(40)]
    assert all(f is not None for f in frames)
    assert [f.counter for f in frames] == [k % 15 for k in range(40)]
    assert frames[-1].signals["Tick"] == 39 and frames[-1].signals["Rpm"] == 139.0
    st = parser.stats()["messages"]["PLANT_SENS_RPM"]
    assert st == {
        "received": 40,
        "accepted": 40,
        "dlc_errors": 0,
        "crc_errors": 0,
        "mac_errors": 0,
        "unsynced": 0,
        "freshness_errors": 0,
        "late_errors": 0,
        "counter_errors": 0,
        "range_errors": 0,
        "lost": 0,
        "restarts": 0,
    }


def test_a_restarted_sender_without_keys_restarts_by_the_receive_times():
    """No keys: the silence before a counter 0 is judged on the receive times."""
    packer, parser = Packer(), Parser()
    for k in range(5):
        assert parser.update(sensor(packer, k), 0.01 * k) is not None
    again = Packer()  # the sender restarted: its counter starts at 0
    assert parser.update(sensor(again, 5), 0.045) is None  # 5 ms on: a counter error
    again = Packer()
    assert parser.update(sensor(again, 9), 0.09) is None  # 50 ms: a loss, still an error
    again = Packer()
    assert parser.update(sensor(again, 60), 0.6) is not None  # 0.56 s silent: a restart
    st = parser.stats()["messages"]["PLANT_SENS_RPM"]
    assert (st["counter_errors"], st["restarts"]) == (2, 1)
    # a counter stuck at 0 every 20 ms is no restart: repeated, dropped
    for i in range(5):
        parser.update(sensor(Packer(), 61 + i), 0.62 + 0.02 * i)
    st = parser.stats()["messages"]["PLANT_SENS_RPM"]
    assert (st["counter_errors"], st["restarts"]) == (7, 1)


def test_repeated_skipped_corrupt_and_short_frames_are_dropped_and_counted():
    seen = []
    packer, parser = Packer(), Parser(on_reject=seen.append)
    for k in range(5):
        last = sensor(packer, k)
        assert parser.update(last, 0.01 * k) is not None
    assert parser.update(last, 0.05) is None  # repeated frame
    skipped = sensor(packer, 5, Counter=(4 + 5) % 15)  # counter delta 5
    assert parser.update(skipped, 0.06) is None
    assert parser.update(sensor(packer, 6), 0.07) is not None  # re-synchronised on the jump
    corrupt = sensor(packer, 7)
    corrupt.data[5] ^= 0x04
    assert parser.update(corrupt, 0.08) is None
    short = sensor(packer, 8)
    short.data = short.data[:8]  # a classic 8-byte frame: not the contract's 16
    short.dlc = 8
    assert parser.update(short, 0.09) is None
    last_good = parser.state("PLANT_SENS_RPM").counter_check.last  # dropped frames do not count
    lost_one = sensor(packer, 9, Counter=(last_good + 2) % 15)
    assert parser.update(lost_one, 0.10) is not None  # delta 2 is OK_SOME_LOST
    st = parser.stats()
    assert st["messages"]["PLANT_SENS_RPM"] == {
        "received": 11,
        "accepted": 7,
        "dlc_errors": 1,
        "crc_errors": 1,
        "mac_errors": 0,
        "unsynced": 0,
        "freshness_errors": 0,
        "late_errors": 0,
        "counter_errors": 2,
        "range_errors": 0,
        "lost": 1,
        "restarts": 0,
    }
    assert (st["received"], st["crc_errors"], st["counter_errors"]) == (11, 1, 2)
    assert [(r.name, r.reason) for r in seen] == [
        ("PLANT_SENS_RPM", "counter_repeated"),
        ("PLANT_SENS_RPM", "counter_wrong_sequence"),
        ("PLANT_SENS_RPM", "crc"),
        ("PLANT_SENS_RPM", "dlc"),
    ]
    assert list(parser.rejections) == seen


def test_crc_is_bound_to_the_id():
    msg = sensor(Packer(), 0)
    msg.arbitration_id = 0x111  # same payload under PLANT_SENS_P2
    parser = Parser()
    assert parser.update(msg, 0.0) is None
    assert parser.stats()["messages"]["PLANT_SENS_P2"]["crc_errors"] == 1


def test_unknown_and_unsubscribed_ids_are_counted():
    parser = Parser(names=["ECU_FUEL_CMD"])
    assert parser.names == ("ECU_FUEL_CMD",)
    assert (
        parser.update(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False), 0)
        is None
    )
    assert (
        parser.update(can.Message(arbitration_id=0x200, data=bytes(8), is_extended_id=True), 0)
        is None
    )
    assert parser.update(sensor(Packer(), 0), 0.0) is None
    st = parser.stats()
    assert (st["unknown"], st["not_subscribed"], st["received"]) == (2, 1, 0)
    with pytest.raises(KeyError):
        Parser(names=["NOPE"])


def test_freshness_uses_cycle_time_and_caller_time():
    packer, parser = Packer(), Parser(timeout_periods=2.5)
    assert not parser.fresh("PLANT_SENS_RPM", 0.0) and parser.last("PLANT_SENS_RPM") is None
    parser.update(sensor(packer, 0), 100.0)
    assert parser.fresh("PLANT_SENS_RPM", 100.0)
    assert parser.fresh("PLANT_SENS_RPM", 100.0249)  # timeout 2.5 x 10 ms
    assert not parser.fresh("PLANT_SENS_RPM", 100.0251)
    corrupt = sensor(packer, 1)
    corrupt.data[7] ^= 1
    parser.update(corrupt, 100.01)  # a bad frame does not refresh
    assert not parser.fresh("PLANT_SENS_RPM", 100.03)
    assert parser.last("PLANT_SENS_RPM").t == 100.0
    hb = packer.pack("PLANT_HEARTBEAT", {"State": "RUNNING", "UptimeS": 3, "DrillsEnabled": 1,
                                         "Session": 5})
    parser.update(hb, 5.0)
    assert parser.fresh("PLANT_HEARTBEAT", 7.5) and not parser.fresh("PLANT_HEARTBEAT", 7.6)
    assert parser.last("PLANT_HEARTBEAT").signals["State"] == 1
    st = parser.state("TESTER_DRILL")
    assert st.period_s is None and not st.fresh(0.0)
    drill = packer.pack("TESTER_DRILL", {"Command": "ARM", "Target": 0, "Kind": 0, "Magnitude": 0})
    parser.update(drill, 1.0)
    assert parser.fresh("TESTER_DRILL", 1e6)  # event-driven: no timeout


def test_decode_log_via_python_can_logreader(tmp_path):
    packer = Packer()
    path = tmp_path / "bus.log"
    with can.Logger(str(path)) as log:
        for k in range(20):
            msg = sensor(packer, k, Rpm=1000.0 + k)
            msg.timestamp, msg.channel = 1700000000.0 + 0.01 * k, "vcan0"
            if k == 7:
                msg.data[6] ^= 0x80
            log.on_message_received(msg)
    parser = Parser(max_rejections=10)
    frames = list(decode_log(can.LogReader(str(path)), parser=parser))
    assert [f.signals["Tick"] for f in frames] == [k for k in range(20) if k != 7]
    assert frames[0].t == pytest.approx(1700000000.0)
    assert parser.stats()["crc_errors"] == 1
    assert len(list(decode_log(can.LogReader(str(path))))) == 19


# --------------------------------------------------------------------------- quantize


def cantools_round_trip(message: str, signal: str, value: float) -> float:
    m = DB.get_message_by_name(message)
    data = {s.name: default_value(s) for s in m.signals}
    data[signal] = value
    return float(m.decode(m.encode(data, strict=True), decode_choices=False)[signal])


@pytest.mark.parametrize(("message", "signal"), ALL_SIGNALS)
def test_quantize_equals_cantools_round_trip(message, signal):
    s = sig(message, signal)
    rng = np.random.default_rng(zlib.crc32(f"{message}.{signal}".encode()))
    if s.minimum is None:
        lo, hi = -1e30, 1e30
        v = np.concatenate([rng.uniform(-1e3, 1e3, 100), rng.uniform(lo, hi, 50), [lo, hi, 0.0]])
    else:
        lo, hi = s.minimum, s.maximum
        ties = (rng.integers(round(lo / s.scale), round(hi / s.scale), 50) + 0.5) * s.scale
        v = np.concatenate([rng.uniform(lo, hi, 150), np.clip(ties, lo, hi), [lo, hi, -0.0]])
        v = v[(v >= lo) & (v <= hi)]
    expected = np.array([cantools_round_trip(message, signal, float(x)) for x in v])
    got = quantize.quantize_array(message, signal, v)
    assert got.dtype == np.float64 and got.shape == v.shape
    np.testing.assert_array_equal(bits(got), bits(expected))
    scalars = np.array([quantize.quantize(message, signal, float(x)) for x in v])
    np.testing.assert_array_equal(bits(scalars), bits(expected))
    if s.minimum is not None:  # offline path clips to the DBC range
        outside = np.array([lo - 10 * abs(lo) - 1, hi + 10 * abs(hi) + 1, -np.inf, np.inf])
        clipped = [cantools_round_trip(message, signal, x) for x in (lo, hi, lo, hi)]
        np.testing.assert_array_equal(quantize.quantize_array(message, signal, outside), clipped)


def test_quantize_rounds_half_to_even_like_cantools():
    for v, raw in [(0.005, 0), (0.015, 2), (0.025, 2), (123.455, 12346)]:
        assert v / 0.01 == raw - 0.5 or v / 0.01 == raw + 0.5  # exact ties in float64
        q = raw * 0.01
        assert quantize.quantize("PLANT_SENS_RPM", "Rpm", v) == q
        assert cantools_round_trip("PLANT_SENS_RPM", "Rpm", v) == q


def test_quantize_nan_and_float_overflow():
    with pytest.raises(ValueError, match=r"PLANT_SENS_P2\.P2"):
        quantize.quantize_array("PLANT_SENS_P2", "P2", np.array([1.0, np.nan]))
    with pytest.raises(ValueError, match=r"ECU_FUEL_CMD\.FuelCmd"):
        quantize.quantize("ECU_FUEL_CMD", "FuelCmd", math.nan)
    out = quantize.quantize_array("ECU_ACT_FD", "DBeta", np.array([np.nan, 1e39, -1e39]))
    assert np.isnan(out[0]) and out[1] == np.inf and out[2] == -np.inf
    assert cantools_round_trip("ECU_ACT_FD", "DBeta", 1e39) == math.inf
    with pytest.raises(KeyError, match="ECU_ACT_FD.Nope"):
        quantize.quantize("ECU_ACT_FD", "Nope", 0.0)


def test_vector_quantizer_matches_per_signal():
    pairs = [(f"PLANT_SENS_{s}", s.capitalize() if s == "RPM" else s) for s in SENSORS]
    vq = quantize.Quantizer().vector(pairs)
    rng = np.random.default_rng(1)
    y = np.column_stack([rng.uniform(-100, 70000, 500) for _ in pairs])
    got = vq(y)
    for i, (m, s) in enumerate(pairs):
        np.testing.assert_array_equal(bits(got[:, i]), bits(quantize.quantize_array(m, s, y[:, i])))
    with pytest.raises(ValueError):
        quantize.Quantizer().vector([("ECU_ACT_FD", "DBeta")])
