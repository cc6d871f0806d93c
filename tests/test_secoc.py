"""Authenticated frames (issue 11): the SecOC trailer, freshness, keys, the desync fix, and
property tests of every decoder (hypothesis)."""

from __future__ import annotations

import itertools
import os
import stat
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from turbojet_shared.keys import KeyFileError, dev_key_path, find_key, read_key_file, write_key_file
from turbojet_shared.wire.codec import Packer, Parser, frame_counts, load_database
from turbojet_shared.wire.e2e import compute_crc
from turbojet_shared.wire.secoc import (
    FRAME_LEN,
    WINDOW_US,
    FreshnessCounter,
    KeyRing,
    reconstruct,
)

DB = load_database()
KEY = bytes(range(16))
DRILL_KEY = bytes(range(16, 32))
OTHER = bytes(16)
T0 = 1_800_000_000_000_000  # a wall clock in microseconds
NAMES = [m.name for m in DB.messages]
IDS = {m.frame_id: m for m in DB.messages}


def keyed(fv0: int = T0, keys: KeyRing | None = None) -> tuple[Packer, FreshnessCounter]:
    fv = FreshnessCounter()
    clock = iter(range(fv0, fv0 + 10**9, 10_000))  # a frame every 10 ms
    return Packer(keys=keys or KeyRing(KEY, DRILL_KEY),
                  freshness=lambda: fv.next(next(clock))), fv


def sensor(packer: Packer, tick: int, rpm: float = 27000.0) -> can.Message:
    return packer.pack("PLANT_SENS_RPM", {"Tick": tick, "FuelCmdStale": 0, "DrillActive": 0,
                                          "FailSafe": 0, "Rpm": rpm})


def parser(**kw) -> Parser:
    return Parser(keys=KeyRing(KEY, DRILL_KEY), **kw)


def now_of(msg_index: int) -> int:
    return T0 + 10_000 * msg_index


# --------------------------------------------------------------------------- the trailer


def test_frames_are_16_byte_fd_with_a_trailer():
    p, _ = keyed()
    m = sensor(p, 1)
    assert m.is_fd and m.dlc == FRAME_LEN == len(m.data) == 16
    assert m.data[0] == compute_crc(m.arbitration_id, m.data)
    assert int.from_bytes(m.data[8:11], "little") == T0 & 0xFFFFFF
    assert m.data[11:16] == KeyRing(KEY).mac(0x110, bytes(m.data[:8]), T0)


def test_genuine_stream_accepted_and_every_bit_is_protected():
    p, _ = keyed()
    rx = parser()
    msgs = [sensor(p, k, 27000.0 + k) for k in range(20)]
    got = [rx.update(m, 0.0, now_of(i)) for i, m in enumerate(msgs)]
    assert all(f is not None for f in got) and got[-1].signals["Tick"] == 19
    assert got[3].fv == T0 + 30_000
    # flipping any bit of a frame (payload, freshness or MAC) makes it fail
    fresh = sensor(p, 20)
    for byte in range(16):
        for bit in (0, 3, 7):
            bad = bytearray(fresh.data)
            bad[byte] ^= 1 << bit
            m = can.Message(arbitration_id=0x110, data=bad, is_fd=True, is_extended_id=False)
            assert rx.update(m, 0.0, now_of(20)) is None, (byte, bit)
    st_ = rx.stats()
    assert st_["crc_errors"] + st_["mac_errors"] == 48 and st_["accepted"] == 20
    assert rx.update(fresh, 0.0, now_of(20)) is not None  # the genuine one is still accepted


def test_mac_binds_id_and_key():
    p, _ = keyed()
    m = sensor(p, 1)
    m.arbitration_id = 0x111  # same bytes under PLANT_SENS_P2: the CRC already differs
    m.data[0] = compute_crc(0x111, m.data)  # an attacker fixes the public CRC
    rx = parser()
    assert rx.update(m, 0.0, T0) is None
    assert rx.stats()["messages"]["PLANT_SENS_P2"]["mac_errors"] == 1
    other, _ = keyed(keys=KeyRing(OTHER))
    assert parser().update(sensor(other, 1), 0.0, T0) is None  # another deployment's key


def _frame(data_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=data_id, data=data, is_fd=True, is_extended_id=False)


def test_each_id_is_accepted_only_under_its_senders_key():
    """Issue 23 item 1: one key for every sender let the plant seal ECU_FUEL_CMD. Each message
    is sealed with its sender's key (HKDF from the master, per DBC sender): a fuel command
    sealed with the plant's key is refused as ``mac``; the plant's ring cannot seal one."""
    plant = KeyRing(KEY, DRILL_KEY, node="PLANT")
    cmd = Packer().pack("ECU_FUEL_CMD", {"Tick": 1, "FuelCmd": 80.0, "CmdValid": 1,
                                         "FailSafe": 0, "SessionTag": 7})
    forged = plant.sealed_as("PLANT", 0x200, bytes(cmd.data[:8]), T0)
    rx = parser()
    assert rx.update(_frame(0x200, forged), 0.0, T0) is None
    assert rx.stats()["messages"]["ECU_FUEL_CMD"]["mac_errors"] == 1
    genuine = KeyRing(KEY, node="ECU").seal(0x200, bytes(cmd.data[:8]), T0 + 1)
    assert rx.update(_frame(0x200, genuine), 0.0, T0 + 1) is not None
    with pytest.raises(KeyError, match="sent by ECU, this ring is PLANT's"):
        plant.seal(0x200, bytes(cmd.data[:8]), T0 + 2)
    assert plant.mac(0x200, bytes(cmd.data[:8]), T0 + 2) is None  # every way in is guarded
    with pytest.raises(KeyError, match="seals as PLANT only"):
        plant.sealed_as("ECU", 0x200, bytes(cmd.data[:8]), T0 + 2)
    assert plant.can_sign(0x110) and plant.can_sign(0x501) and not plant.can_sign(0x500)
    tester = KeyRing(None, DRILL_KEY, node="TESTER")
    assert tester.can_sign(0x500) and not tester.can_sign(0x501)
    # the drill tool's key on a plant drill ACK, the ECU's on a sensor frame: refused too
    ack = Packer().pack("PLANT_DRILL_ACK", {"Result": 0, "EchoCommand": 1, "Armed": 1})
    assert not parser().update(_frame(0x501, tester.sealed_as("TESTER", 0x501, bytes(
        ack.data[:8]), T0)), 0.0, T0)
    rpm = sensor(Packer(), 1)
    assert not parser().update(_frame(0x110, KeyRing(KEY).sealed_as("ECU", 0x110, bytes(
        rpm.data[:8]), T0)), 0.0, T0)


def test_sender_keys_are_rfc5869_hkdf_of_the_master():
    """Checked against an independent HKDF-SHA256 (RFC 5869) written out with hmac."""
    import hashlib
    import hmac as hm

    from turbojet_shared.wire.secoc import derive_sender_key

    prk = hm.new(b"turbojet-secoc-v2", KEY, hashlib.sha256).digest()
    okm = hm.new(prk, b"turbojet-secoc/bus/ECU" + b"\x01", hashlib.sha256).digest()[:16]
    assert derive_sender_key(KEY, "bus", "ECU") == okm
    assert len({derive_sender_key(KEY, d, n) for d in ("bus", "drill")
                for n in ("ECU", "PLANT", "TESTER")}) == 6


def test_a_key_rotates_with_the_old_and_the_new_valid_at_once(tmp_path):
    """KeyId names the sender key's generation: a receiver holding both accepts frames of
    either while the senders switch over; one holding only the old refuses the new."""
    from turbojet_shared.keys import read_key_set
    from turbojet_shared.wire.secoc import KeySet

    new = bytes(range(100, 116))
    path = tmp_path / "rot.key"
    path.write_text(f"0: {KEY.hex()}\n1: {new.hex()}\n")
    path.chmod(0o600)
    both = read_key_set(path)
    assert both == KeySet({0: KEY, 1: new}, current=1)
    old_sender, _ = keyed()
    new_sender, _ = keyed(T0 + 5_000, KeyRing(both))
    sensor(new_sender, 0)  # (its alive counter one on: the receiver sees one stream)
    a, b = sensor(old_sender, 1), sensor(new_sender, 2)
    assert a.data[11] & 3 == 0 and b.data[11] & 3 == 1
    rx_both = Parser(keys=KeyRing(both))
    assert rx_both.update(a, 0.0, T0) is not None and rx_both.update(b, 0.0, T0 + 5_000)
    assert Parser(keys=KeyRing(KEY)).update(b, 0.0, T0 + 5_000) is None  # old only
    assert Parser(keys=KeyRing(KeySet({1: new}, 1))).update(a, 0.0, T0) is None  # new only
    # the memory record: sealed with the current generation, verified with either
    rec_old = KeyRing(KEY).record_mac(b"NVMR", b"state")
    assert KeyRing(both).record_verifies(b"NVMR", b"state", rec_old)
    assert not KeyRing(KeySet({1: new}, 1)).record_verifies(b"NVMR", b"state", rec_old)
    # the documented first step: both held, the old still sealing -- the old-only node accepts
    step1 = KeySet({1: new, 0: KEY}, current=0)
    s1, _ = keyed(T0 + 9_000, KeyRing(step1))
    sensor(s1, 0)
    assert Parser(keys=KeyRing(KEY)).update(sensor(s1, 3), 0.0, T0 + 9_010) is not None
    for bad in ("0: " + KEY.hex() + "\n0: " + new.hex(), "7: " + KEY.hex(),
                "0: " + KEY.hex() + "\n1: " + new.hex() + "\n2: " + KEY.hex(), "1: nothex"):
        path.write_text(bad + "\n")
        with pytest.raises(KeyFileError):
            read_key_set(path)


def test_a_log_on_simulation_time_is_read_by_each_senders_chain():
    """A lockstep log's times are simulation time: 10 ms a sample while the senders' freshness
    values run on the wall clock (here 3x slower than the log): beyond 8.39 s the time-window
    receiver loses them; a log reader (window_us=None) rebuilds each value near its sender's
    last and still refuses a duplicated or forged line."""
    p = Packer(keys=KeyRing(KEY), freshness=iter(range(T0, T0 + 10**10, 30_000)).__next__)
    msgs = [sensor(p, k) for k in range(1000)]  # 30 s of freshness, 10 s of log
    for k, m in enumerate(msgs):
        m.timestamp = T0 / 1e6 + 0.01 * k
    live = Parser(keys=KeyRing(KEY))
    assert sum(live.update(m, m.timestamp) is not None for m in msgs) < 300
    log = Parser(keys=KeyRing(KEY), window_us=None)
    assert all(log.update(m, m.timestamp) is not None for m in msgs)
    dup = msgs[500]
    assert log.update(dup, dup.timestamp) is None  # a line twice: not newer than the last
    assert log.stats()["freshness_errors"] == 1
    bad = bytearray(msgs[-1].data)
    bad[12] ^= 1
    assert log.update(_frame(0x110, bytes(bad)), 0.0) is None
    assert log.stats()["mac_errors"] == 1


def _clocked_stream(step_at: int, step_us: int, n: int = 600):
    """n frames every 10 ms on a faked wall clock that steps by ``step_us`` at frame
    ``step_at``; the sender's FV = max(previous + 1, clock) as Sender's; (msg, receiver now)."""
    fv = FreshnessCounter()
    clock = [T0]
    p = Packer(keys=KeyRing(KEY), freshness=lambda: fv.next(clock[0]))
    out = []
    for i in range(n):
        clock[0] = T0 + 10_000 * i + (step_us if i >= step_at else 0)
        out.append((sensor(p, i), clock[0]))
    return out


@pytest.mark.parametrize("step_s", [-5.0, +5.0, -30.0])
def test_a_wall_clock_step_costs_a_live_receiver_at_most_one_period(step_s):
    """Issue 23 item 2: a backward step of S s made every receiver refuse every frame for
    S - 2 s. A live receiver (sender_clock) judges a frame by its sender's newest, not its own
    clock: a step on the host while both run refuses nothing."""
    frames = _clocked_stream(300, round(step_s * 1e6))
    live = Parser(keys=KeyRing(KEY), sender_clock=True, floor_us=T0 - 250_000)
    refused = sum(live.update(m, 0.0, now) is None for m, now in frames)
    assert refused <= 1, refused
    if step_s < 0:  # the time-window receiver, for comparison: seconds of refusals
        old = Parser(keys=KeyRing(KEY))
        assert sum(old.update(m, 0.0, now) is None for m, now in frames) > 100


@pytest.mark.parametrize("gap_s", [10.0, 30.0, 60.0, 3600.0])
def test_a_sender_silent_for_any_time_is_accepted_again(gap_s):
    """The attack review: judged only near its sender's newest, a sender back after 25.2 s or
    more was refused for ever (every frame 'mac'); the receiver's clock is tried too."""
    clock = [T0]
    fv = FreshnessCounter()
    p = Packer(keys=KeyRing(KEY), freshness=lambda: fv.next(clock[0]))
    rx = Parser(keys=KeyRing(KEY), sender_clock=True)
    for i in range(10):
        clock[0] = T0 + 10_000 * i
        assert rx.update(sensor(p, i), 0.0, clock[0]) is not None
    clock[0] += round(gap_s * 1e6)
    assert rx.update(sensor(p, 10), 0.0, clock[0]) is not None
    assert rx.stats()["mac_errors"] == 0


def test_a_sender_held_up_as_a_whole_is_late():
    """Every frame of a sender 3 s late (a jammed or queued link): ``late`` by the receiver's
    own clock, as before -- the sender's newest alone would never show it."""
    p, _ = keyed()
    rx = Parser(keys=KeyRing(KEY), sender_clock=True)
    frames = [sensor(p, k) for k in range(400)]
    got = [rx.update(m, 0.0, now_of(i) + 3_000_000) for i, m in enumerate(frames)]
    assert not any(got) and rx.stats()["late_errors"] == 400


def test_two_ecus_with_clocks_apart_are_both_accepted():
    """Two ECU processes (SessionTag streams), their hosts 1.5 s either side of the plant's:
    both within the window, both accepted (a chain per DBC node judged late would refuse one)."""
    def ecu(offset_us: int, tag: int):
        f = FreshnessCounter()
        clk = iter(range(T0 + offset_us, T0 + offset_us + 10**9, 10_000))
        return Packer(keys=KeyRing(KEY), freshness=lambda: f.next(next(clk))), tag

    a, b = ecu(-1_500_000, 7), ecu(+1_500_000, 9)
    rx = Parser(keys=KeyRing(KEY), sender_clock=True, streams={"ECU_FUEL_CMD": "SessionTag"})
    ok = 0
    for i in range(200):
        for packer, tag in (a, b):
            m = packer.pack("ECU_FUEL_CMD", {"Tick": i, "FuelCmd": 80.0, "CmdValid": 1,
                                             "FailSafe": 0, "SessionTag": tag})
            ok += rx.update(m, 0.0, now_of(i)) is not None
    assert ok == 400


def test_a_restarted_receiver_refuses_a_recording_made_before_it():
    """The restart window: a receiver that has just started accepted any authentic frame up to
    2 s old once (a restarted plant could apply 2 s of recorded commands). Its floor (its
    start less 0.25 s) refuses a 1 s-old recording; the sender's next frames are accepted."""
    p, _ = keyed()
    recording = [sensor(p, k) for k in range(100)]  # FVs T0 .. T0 + 0.99 s
    start = T0 + 2_000_000  # the receiver starts 1 s after the recording's end
    rx = Parser(keys=KeyRing(KEY), sender_clock=True, floor_us=start - 250_000)
    assert all(rx.update(m, 0.0, start) is None for m in recording)
    assert rx.stats()["freshness_errors"] == 100 and rx.stats()["mac_errors"] == 0
    fresh = Packer(keys=KeyRing(KEY), freshness=iter(range(start, start + 10**9, 10_000))
                   .__next__)
    sensor(fresh, 0)
    assert rx.update(sensor(fresh, 200), 0.0, start + 10_000) is not None


def test_a_replay_far_off_the_clock_is_freshness_not_forgery():
    """A genuine frame replayed 12 s later was rebuilt 16.8 s off and counted as ``mac``
    (forgery); a live receiver tries one span either side and says ``freshness``/``late``."""
    p, _ = keyed()
    frames = [sensor(p, k) for k in range(1300)]  # 13 s of frames
    rx = Parser(keys=KeyRing(KEY), sender_clock=True)
    for i, m in enumerate(frames):
        assert rx.update(m, 0.0, now_of(i)) is not None
    assert rx.update(frames[50], 0.0, now_of(1300)) is None  # 12.5 s old
    st_ = rx.stats()
    assert st_["mac_errors"] == 0 and st_["freshness_errors"] + st_["late_errors"] == 1


def test_a_sender_first_seen_late_in_a_drifting_log_is_read_by_the_others_clock():
    """A slow lockstep log (the vcan VM: 30 ms of wall clock a sample, stamped 10 ms apart):
    an ECU whose first line comes 100 s of drift after the plant's is rebuilt near the plant's
    newest value (the senders share a clock; the log's times do not)."""
    def wall(k: int) -> int:
        return T0 + 30_000 * k

    plant = Packer(keys=KeyRing(KEY), freshness=iter(range(T0, T0 + 10**12, 30_000)).__next__)
    ecu = Packer(keys=KeyRing(KEY), freshness=iter(range(wall(5000), T0 + 10**12, 30_000))
                 .__next__)
    lines = []
    for k in range(5010):
        m = sensor(plant, k)
        m.timestamp = T0 / 1e6 + 0.01 * k
        lines.append(m)
        if k >= 5000:
            c = ecu.pack("ECU_FUEL_CMD", {"Tick": k, "FuelCmd": 80.0, "CmdValid": 1,
                                          "FailSafe": 0, "SessionTag": 7})
            c.timestamp = T0 / 1e6 + 0.01 * k
            lines.append(c)
    log = Parser(keys=KeyRing(KEY), window_us=None)
    assert all(log.update(m, m.timestamp) is not None for m in lines)


def test_forged_counter_plus_one_never_desyncs_the_receiver():
    """The issue's attack: a frame with counter + 1 and a valid CRC right after each genuine
    frame made the next genuine one 'repeated'. Now it fails the MAC and touches nothing."""
    p, _ = keyed()
    rx = parser()
    accepted = 0
    for k in range(30):
        genuine = sensor(p, k)
        accepted += rx.update(genuine, 0.0, now_of(k)) is not None
        forged = bytearray(genuine.data)
        forged[1] = (forged[1] & 0xF0) | ((forged[1] + 1) % 15)
        forged[4:8] = (25_000_000).to_bytes(4, "little")  # 250 000 rpm... or anything
        forged[0] = compute_crc(0x110, forged)
        assert rx.update(can.Message(arbitration_id=0x110, data=forged, is_fd=True,
                                     is_extended_id=False), 0.0, now_of(k)) is None
    assert accepted == 30
    s = rx.stats()["messages"]["PLANT_SENS_RPM"]
    assert s["mac_errors"] == 30 and s["counter_errors"] == 0 and s["accepted"] == 30


def test_replays_are_refused_fast_or_old():
    p, _ = keyed()
    rx = parser()
    msgs = [sensor(p, k) for k in range(10)]
    for i, m in enumerate(msgs):
        assert rx.update(m, 0.0, now_of(i)) is not None
    for i, m in enumerate(msgs):  # replayed at once: not newer than the last accepted
        assert rx.update(m, 0.0, now_of(10)) is None
    assert rx.stats()["freshness_errors"] == 10
    # an old recording played to a receiver that just started: outside the window, and
    # never seen by it -- counted late (as a genuine frame held up on the way would be), not
    # as a replay: the two cannot be told apart by the freshness value alone
    fresh_rx = parser()
    assert fresh_rx.update(msgs[0], 0.0, T0 + WINDOW_US + 1) is None
    assert fresh_rx.stats()["late_errors"] == 1 and fresh_rx.stats()["freshness_errors"] == 0
    # older than the 24-bit span (+-8.4 s): rebuilt to a different FV, the MAC fails
    assert fresh_rx.update(msgs[1], 0.0, T0 + 60_000_000) is None
    assert fresh_rx.stats()["mac_errors"] == 1


def test_restarted_sender_and_receiver_resynchronise_without_state():
    p, _ = keyed()
    rx = parser()
    for k in range(5):
        assert rx.update(sensor(p, k), 0.0, now_of(k)) is not None
    later, _ = keyed(fv0=T0 + 3_000_000)  # the sender restarted 3 s later: counters from 0
    got = [rx.update(sensor(later, k), 0.0, T0 + 3_000_000 + 10_000 * k) for k in range(3)]
    # authentic and fresh at once; the E2E counter jumped (4 -> 0) after the sender was
    # silent 3 s by its own authenticated clock: the sequence starts afresh (E2E's
    # re-initialisation after no data), counted as a restart, not as a counter error
    assert all(g is not None for g in got)
    s = rx.stats()
    assert (s["counter_errors"], s["restarts"], s["freshness_errors"]) == (0, 1, 0)
    # a counter 0 out of sequence with no silence is still an error (and resynchronises)
    zero = later.pack("PLANT_SENS_RPM", {"Tick": 3, "FuelCmdStale": 0, "DrillActive": 0,
                                         "FailSafe": 0, "Rpm": 27000.0, "Counter": 0})
    assert rx.update(zero, 0.0, T0 + 3_030_000) is None
    assert rx.stats()["counter_errors"] == 1
    rx2 = parser()  # the receiver restarted
    assert rx2.update(sensor(later, 3), 0.0, T0 + 3_040_000) is not None


def test_late_frames_are_told_from_replays():
    """Item 1 of "Real time under faults": a genuine frame held up on the way for longer than
    the window (in order, never seen) is ``late``; the same frame again is a replay
    (``freshness``); a frame from the sender's future beyond the window is ``freshness``."""
    p, _ = keyed()
    rx = parser()
    msgs = [sensor(p, k) for k in range(4)]
    assert rx.update(msgs[0], 0.0, now_of(0)) is not None
    assert rx.update(msgs[1], 0.0, now_of(1) + WINDOW_US + 1) is None  # delayed past it
    assert rx.update(msgs[1], 0.0, now_of(1)) is not None  # the same, in time: accepted
    assert rx.update(msgs[1], 0.0, now_of(1) + WINDOW_US + 1) is None  # again: a replay
    assert rx.update(msgs[3], 0.0, now_of(3) - WINDOW_US - 1) is None  # ahead of the clock
    s = rx.stats()
    assert (s["late_errors"], s["freshness_errors"]) == (1, 2)
    assert frame_counts(s)["rejected"]["late"] == 1


def test_sender_clock_off_by_more_than_the_window_is_refused_not_accepted():
    p, _ = keyed(fv0=T0 + 5_000_000)
    rx = parser()
    assert rx.update(sensor(p, 0), 0.0, T0) is None
    assert rx.stats()["freshness_errors"] == 1


def test_drill_frames_need_the_drill_key():
    values = {"Command": 1, "Target": 0, "Kind": 0, "Magnitude": 0.0}
    bus_only, _ = keyed(keys=KeyRing(KEY, None))
    with pytest.raises(KeyError, match="drill key"):
        bus_only.pack("TESTER_DRILL", values)
    wrong, _ = keyed(keys=KeyRing(KEY, KEY))  # signed with the bus key: refused
    rx = parser()
    assert rx.update(wrong.pack("TESTER_DRILL", values), 0.0, T0) is None
    right, _ = keyed()
    assert rx.update(right.pack("TESTER_DRILL", values), 0.0, T0 + 10_000) is not None


def test_receiver_checks_dbc_ranges():
    """FuelCmd is a u24 x 1e-4: raw values up to 1677 g/s fit the field; the DBC says
    [30, 250]. A frame outside is dropped (range), even when authentic."""
    p, _ = keyed()
    m = p.pack("ECU_FUEL_CMD", {"SessionTag": 1, "Tick": 1, "FuelCmd": 100.0, "CmdValid": 1, "FailSafe": 0})
    payload = bytearray(m.data[:8])
    payload[4:7] = (15_770_000).to_bytes(3, "little")  # 1577 g/s
    payload[0] = compute_crc(0x200, payload)
    sealed = KeyRing(KEY).seal(0x200, bytes(payload), T0 + 1)
    rx = parser()
    assert rx.update(can.Message(arbitration_id=0x200, data=sealed, is_fd=True,
                                 is_extended_id=False), 0.0, T0) is None
    assert rx.stats()["range_errors"] == 1
    assert parser(unchecked_ranges=["ECU_FUEL_CMD"]).update(
        can.Message(arbitration_id=0x200, data=sealed, is_fd=True, is_extended_id=False),
        0.0, T0) is not None


# --------------------------------------------------------------------------- freshness math


@given(fv=st.integers(0, 2**63), skew=st.integers(-(2**23), 2**23 - 1))
def test_reconstruct_recovers_the_value_within_the_span(fv, skew):
    ref = fv - skew
    assert reconstruct(fv & 0xFFFFFF, ref) == fv


@given(st.lists(st.integers(0, 2**62), min_size=1, max_size=50))
def test_freshness_counter_strictly_increases(clock):
    fv = FreshnessCounter()
    out = [fv.next(c) for c in clock]
    assert all(b > a for a, b in itertools.pairwise(out))
    assert all(o >= c for o, c in zip(out, clock))


# --------------------------------------------------------------------------- keys


def test_key_files(tmp_path, monkeypatch):
    monkeypatch.delenv("TURBOJET_KEY_FILE", raising=False)
    monkeypatch.delenv("CREDENTIALS_DIRECTORY", raising=False)
    path = tmp_path / "k"
    key = write_key_file(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert read_key_file(path) == key
    with pytest.raises(FileExistsError):
        write_key_file(path)
    (tmp_path / "bad").write_text("not hex\n")
    (tmp_path / "bad").chmod(0o600)
    with pytest.raises(KeyFileError, match="32 hex digits"):
        read_key_file(tmp_path / "bad")
    with pytest.raises(KeyFileError, match="does not exist"):
        find_key("bus", tmp_path / "missing")
    monkeypatch.setenv("TURBOJET_KEY_FILE", str(path))
    assert find_key("bus").origin == "environment"
    monkeypatch.delenv("TURBOJET_KEY_FILE")
    creds = tmp_path / "creds"
    creds.mkdir()
    write_key_file(creds / "turbojet-secoc.key")
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(creds))
    assert find_key("bus").origin == "credentials"


@pytest.mark.parametrize("mode", [0o644, 0o666, 0o640, 0o604, 0o620, 0o700 | 0o001])
def test_a_key_file_group_or_others_can_reach_is_refused(tmp_path, mode):
    path = tmp_path / "k"
    write_key_file(path)
    path.chmod(mode)
    with pytest.raises(KeyFileError, match=f"accessible to group or others \\(mode "
                                           f"{mode:04o}\\): chmod 600"):
        read_key_file(path)
    with pytest.raises(KeyFileError, match="accessible to group or others"):
        find_key("bus", path)


@pytest.mark.skipif(os.geteuid() != 0, reason="chown to another user needs root")
def test_a_key_file_of_another_user_is_refused(tmp_path):
    path = tmp_path / "k"
    write_key_file(path)
    os.chown(path, 54321, 54321)
    with pytest.raises(KeyFileError, match="owned by uid 54321"):
        read_key_file(path)


def test_a_systemd_credential_granted_by_an_acl_is_accepted_only_as_a_credential(
        tmp_path, monkeypatch):
    """systemd leaves a credential root's (0400) and grants the service's user read by a POSIX
    ACL where the file system has them: the mode's group bits are then the ACL mask (0440)."""
    import struct

    creds = tmp_path / "creds"
    creds.mkdir()
    path = creds / "turbojet-secoc.key"
    key = write_key_file(path)
    path.chmod(0o400)
    def set_acl(*named):  # user::r, the named entries, group::-, mask::r, other::-
        entries = sorted([(0x01, 4, 0xFFFFFFFF), *named, (0x04, 0, 0xFFFFFFFF),
                          (0x10, 4, 0xFFFFFFFF), (0x20, 0, 0xFFFFFFFF)],
                         key=lambda e: (e[0], e[2]))  # the kernel wants them in order
        os.setxattr(path, "system.posix_acl_access", struct.pack("<I", 2) + b"".join(
            struct.pack("<HHI", *e) for e in entries))

    try:
        set_acl((0x02, 4, os.geteuid()))  # read for this process's user: systemd's grant
    except OSError as exc:
        pytest.skip(f"no POSIX ACLs on {tmp_path}: {exc}")
    assert stat.S_IMODE(path.stat().st_mode) == 0o440
    monkeypatch.delenv("TURBOJET_KEY_FILE", raising=False)
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(creds))
    assert find_key("bus").key == key
    with pytest.raises(KeyFileError, match="mode 0440"):
        find_key("bus", path)  # named as a plain file, the same bits are a group's
    set_acl((0x02, 4, os.geteuid()), (0x02, 6, 54321))  # and another user may read and write
    with pytest.raises(KeyFileError, match="by its ACL"):
        find_key("bus")
    set_acl((0x02, 4, os.geteuid()), (0x08, 4, 100))  # and a group may read
    with pytest.raises(KeyFileError, match="by its ACL"):
        find_key("bus")
    set_acl((0x02, 4, os.geteuid()))
    path.chmod(0o444)  # others may read: refused as a credential too
    with pytest.raises(KeyFileError, match="accessible to group or others"):
        find_key("bus", None)


def test_a_key_file_that_is_not_a_regular_file_is_refused_at_once(tmp_path):
    """A FIFO would block a reader for ever (no writer) and /dev/zero never ends: both are
    refused by type before anything is read (the call returns, the FIFO still has no writer)."""
    import threading

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo, 0o600)
    seen: list[Exception] = []

    def read_fifo():
        try:
            read_key_file(fifo)
        except Exception as exc:  # noqa: BLE001 -- judged below
            seen.append(exc)

    reader = threading.Thread(target=read_fifo, daemon=True)
    reader.start()
    reader.join(10.0)
    assert not reader.is_alive(), "reading a FIFO key file blocked"
    assert isinstance(seen[0], KeyFileError) and "is a FIFO, not a regular file" in str(seen[0])
    with pytest.raises(KeyFileError, match="is a character device, not a regular file"):
        read_key_file("/dev/zero")
    with pytest.raises(KeyFileError, match="is a directory, not a regular file"):
        read_key_file(tmp_path)
    import socket

    sock = socket.socket(socket.AF_UNIX)
    try:
        sock.bind(str(tmp_path / "sock"))
        with pytest.raises(KeyFileError, match="is a socket, not a regular file"):
            read_key_file(tmp_path / "sock")
    finally:
        sock.close()
    with pytest.raises(KeyFileError, match="cannot be read"):
        read_key_file("a\x00b")  # a NUL in a settings file's path


def test_the_fallbacks_never_raise_anything_but_a_key_error(tmp_path, monkeypatch):
    monkeypatch.delenv("TURBOJET_KEY_FILE", raising=False)
    monkeypatch.delenv("CREDENTIALS_DIRECTORY", raising=False)
    monkeypatch.setenv("XDG_CONFIG_HOME", "/dev/null")
    with pytest.raises(KeyFileError, match="development bus key .* cannot be made"):
        find_key("bus")
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", "a" * 5000)
    with pytest.raises(KeyFileError, match="cannot be read"):
        find_key("bus")
    with pytest.raises(KeyFileError, match="an empty path"):
        find_key("bus", Path(""))


def test_a_key_file_is_never_read_beyond_a_keys_size(tmp_path):
    big = tmp_path / "big"
    fd = os.open(big, os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, b"00" * 16 + b" " * 10_000)
    os.close(fd)
    with pytest.raises(KeyFileError, match="holds 10032 bytes, more than a key file"):
        read_key_file(big)
    spaced = tmp_path / "spaced"
    write_key_file(spaced, bytes(range(16)))
    spaced.write_text("  " + bytes(range(16)).hex() + "\n\n")  # white space is allowed
    assert read_key_file(spaced) == bytes(range(16))


def test_a_named_key_never_falls_back_to_the_development_key(tmp_path, monkeypatch):
    """Fail closed: an empty variable, an empty path or a credential directory without the
    credential is an error naming it -- the development key exists and is not used."""
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    monkeypatch.delenv("TURBOJET_KEY_FILE", raising=False)
    monkeypatch.delenv("CREDENTIALS_DIRECTORY", raising=False)
    assert find_key("bus").development  # it exists: a fallback would find it
    monkeypatch.setenv("TURBOJET_KEY_FILE", "")
    with pytest.raises(KeyFileError, match=r"\$TURBOJET_KEY_FILE is set but empty"):
        find_key("bus")
    monkeypatch.setenv("TURBOJET_KEY_FILE", "  ")
    with pytest.raises(KeyFileError, match="set but empty"):
        find_key("bus")
    monkeypatch.delenv("TURBOJET_KEY_FILE")
    with pytest.raises(KeyFileError, match="an empty path was named"):
        find_key("bus", "")
    creds = tmp_path / "creds"
    creds.mkdir()
    write_key_file(creds / "turbojet-secoc.key")
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(creds))
    assert find_key("bus").origin == "credentials"
    with pytest.raises(KeyFileError, match="holds no turbojet-drill.key .*LoadCredential="):
        find_key("drill")
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", "")
    with pytest.raises(KeyFileError, match="CREDENTIALS_DIRECTORY"):
        find_key("bus")


def test_development_key_created_once_0600_and_shared(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    monkeypatch.delenv("TURBOJET_KEY_FILE", raising=False)
    monkeypatch.delenv("CREDENTIALS_DIRECTORY", raising=False)
    a = find_key("bus")
    b = find_key("bus")
    assert a.development and a.key == b.key and a.path == dev_key_path("bus")
    assert stat.S_IMODE(a.path.stat().st_mode) == 0o600
    assert find_key("drill").key != a.key
    assert not [p for p in a.path.parent.iterdir() if p.name.startswith(".")]  # no temp left


# --------------------------------------------------------------------------- properties


frames = st.builds(
    lambda aid, data, fd: can.Message(arbitration_id=aid, data=data, is_fd=fd,
                                      is_extended_id=False),
    st.one_of(st.sampled_from(sorted(IDS)), st.integers(0, 0x7FF)),
    st.one_of(st.binary(min_size=0, max_size=8), st.binary(min_size=16, max_size=16),
              st.binary(min_size=12, max_size=64)),
    st.booleans(),
)


@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow])
@given(msg=frames, now=st.integers(0, 2**62))
def test_parser_never_raises_and_never_accepts_unauthentic_bytes(msg, now):
    """Arbitrary IDs, lengths and bytes: nothing raises, and nothing random is accepted (a
    40-bit MAC: a random accept would be a 2^-40 event)."""
    rx = parser()
    assert rx.update(msg, 0.0, now) is None
    s = rx.stats()
    rejected = sum(s[k] for k in ("dlc_errors", "crc_errors", "mac_errors",
                                  "freshness_errors", "counter_errors", "range_errors"))
    assert s["unknown"] + s["not_subscribed"] + rejected == 1


@settings(max_examples=300)
@given(name=st.sampled_from(NAMES), payload=st.binary(min_size=8, max_size=8))
def test_every_decoder_on_arbitrary_authentic_payloads(name, payload):
    """Any 8 payload bytes, correctly CRC'd and sealed (a compromised sender): the frame is
    either dropped or decoded to values inside every DBC range."""
    m = DB.get_message_by_name(name)
    payload = bytearray(payload)
    payload[0] = compute_crc(m.frame_id, payload)
    payload[1] &= 0xF0 | 0x0E  # a counter in 0..14
    ring = KeyRing(KEY, DRILL_KEY)
    data = ring.seal(m.frame_id, bytes(payload), T0)
    f = parser().update(can.Message(arbitration_id=m.frame_id, data=data, is_fd=True,
                                    is_extended_id=False), 0.0, T0)
    if f is None:
        return
    for s in m.signals:
        v = f.signals[s.name]
        assert np.isfinite(v), (name, s.name)
        if s.minimum is not None and s.name not in ("Freshness", "KeyId", "Mac"):
            assert s.minimum - abs(s.scale) <= v <= s.maximum + abs(s.scale), (name, s.name, v)


def test_unkeyed_parser_still_works_for_payload_tools():
    """Without keys (tests, tools that only read payloads) the trailer is not checked."""
    m = sensor(Packer(), 3)
    assert m.data[8:] == bytes(8)
    assert Parser().update(m, 0.0) is not None


def test_dev_key_env_is_isolated_in_tests():
    assert "turbojet-test-config-" in os.environ.get("XDG_CONFIG_HOME", "") or \
        "TURBOJET_TEST_KEEP_XDG" in os.environ
