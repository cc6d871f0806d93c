"""Authenticated frames (issue 11, issue 23): the SecOC trailer, the freshness manager (trips,
challenges, the window on the monotonic clock), keys, the desync fix, and property tests of
every decoder (hypothesis)."""

from __future__ import annotations

import itertools
import os
import stat
from pathlib import Path

import can
import numpy as np
import pytest
from fvmutil import answer, challenge, sync
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from turbojet_shared.bus import Sender
from turbojet_shared.keys import KeyFileError, dev_key_path, find_key, read_key_file, write_key_file
from turbojet_shared.wire.codec import Packer, Parser, frame_counts, load_database
from turbojet_shared.wire.e2e import compute_crc
from turbojet_shared.wire.fvm import ReceiverFvm, SenderFvm, compose, split
from turbojet_shared.wire.secoc import (
    FRAME_LEN,
    WINDOW_US,
    KeyRing,
    reconstruct,
)

DB = load_database()
KEY = bytes(range(16))
DRILL_KEY = bytes(range(16, 32))
OTHER = bytes(16)
T0 = 1_000_000_000_000  # the receiver's monotonic clock, microseconds (11.6 days of uptime)
NAMES = [m.name for m in DB.messages]
IDS = {m.frame_id: m for m in DB.messages}


class Clock:
    """A faked monotonic clock in microseconds, moved by hand."""

    def __init__(self, now: int = T0) -> None:
        self.now = now

    def __call__(self) -> int:
        return self.now


class Wire:
    """A bus that keeps what is sent on it."""

    def __init__(self) -> None:
        self.sent: list[can.Message] = []

    def send(self, m: can.Message) -> None:
        self.sent.append(m)


def node_sender(node: str = "PLANT", clock: Clock | None = None, offset_us: int = 0,
                keys: KeyRing | None = None, trip: int | None = None) -> Sender:
    """A sender of ``node`` whose clock reads ``clock + offset_us`` (another host's)."""
    clock = clock or Clock()
    return Sender(None, keys=keys or KeyRing(KEY, DRILL_KEY, node=node), trip=trip,
                  clock_us=lambda: clock.now + offset_us)


def sensor(sender, tick: int, rpm: float = 27000.0) -> can.Message:
    return sender.pack("PLANT_SENS_RPM", {"Tick": tick, "FuelCmdStale": 0, "DrillActive": 0,
                                          "FailSafe": 0, "Rpm": rpm})


PEERS = {"ECU": ["PLANT"], "PLANT": ["ECU", "TESTER"], "TESTER": ["PLANT"]}


def receiver(node: str = "ECU", **kw) -> Parser:
    """An active receiver (the ECU's, by default) of every message."""
    return Parser(keys=KeyRing(KEY, DRILL_KEY), fvm=ReceiverFvm(node, peers=PEERS[node]), **kw)


def synced(sender: Sender, clock: Clock, node: str = "ECU", **kw) -> Parser:
    """An active receiver synchronised with ``sender`` at ``clock``'s now."""
    rx = receiver(node, **kw)
    sync(rx, sender, clock.now)
    return rx


def stream(sender: Sender, clock: Clock, rx: Parser, n: int, every_us: int = 10_000,
           late_us: int = 0) -> list:
    """n sensor frames every ``every_us``, each received ``late_us`` after it was sent."""
    out = []
    for k in range(n):
        clock.now += every_us
        out.append(rx.update(sensor(sender, k), 0.0, clock.now + late_us))
    return out


# --------------------------------------------------------------------------- the trailer


def test_frames_are_16_byte_fd_with_a_trailer():
    clock = Clock()
    s = node_sender(clock=clock)
    m = sensor(s, 1)
    fv = compose(s.fvm.trip, s.fvm.last)
    assert m.is_fd and m.dlc == FRAME_LEN == len(m.data) == 16
    assert m.data[0] == compute_crc(m.arbitration_id, m.data)
    assert int.from_bytes(m.data[8:11], "little") == fv & 0xFFFFFF
    assert m.data[11:16] == KeyRing(KEY).mac(0x110, bytes(m.data[:8]), fv)
    assert split(fv) == (s.fvm.trip, s.fvm.last) and s.fvm.trip == s.fvm.trip & 0xFFFFFF


def test_genuine_stream_accepted_and_every_bit_is_protected():
    clock = Clock()
    s = node_sender(clock=clock)
    rx = synced(s, clock)
    got = stream(s, clock, rx, 20)
    assert all(f is not None for f in got) and got[-1].signals["Tick"] == 19
    assert split(got[3].fv)[0] == s.fvm.trip and got[4].fv - got[3].fv == 10_000
    assert abs(got[3].sent_us - (clock.now - 16 * 10_000)) <= 1  # sent, on the receiver's clock
    # flipping any bit of a frame (payload, freshness or MAC) makes it fail
    clock.now += 10_000
    fresh = sensor(s, 20)
    for byte in range(16):
        for bit in (0, 3, 7):
            bad = bytearray(fresh.data)
            bad[byte] ^= 1 << bit
            m = can.Message(arbitration_id=0x110, data=bad, is_fd=True, is_extended_id=False)
            assert rx.update(m, 0.0, clock.now) is None, (byte, bit)
    st_ = rx.stats()
    assert st_["crc_errors"] + st_["mac_errors"] == 48 and st_["accepted"] == 20 + 1  # + answer
    assert rx.update(fresh, 0.0, clock.now) is not None  # the genuine one is still accepted


def test_mac_binds_id_and_key():
    clock = Clock()
    s = node_sender(clock=clock)
    rx = synced(s, clock)
    m = sensor(s, 1)
    m.arbitration_id = 0x111  # same bytes under PLANT_SENS_P2: the CRC already differs
    m.data[0] = compute_crc(0x111, m.data)  # an attacker fixes the public CRC
    assert rx.update(m, 0.0, clock.now) is None
    assert rx.stats()["messages"]["PLANT_SENS_P2"]["mac_errors"] == 1
    other = node_sender(clock=clock, keys=KeyRing(OTHER, node="PLANT"), trip=s.fvm.trip)
    assert rx.update(sensor(other, 1), 0.0, clock.now) is None  # another deployment's key


def _frame(data_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=data_id, data=data, is_fd=True, is_extended_id=False)


def test_each_id_is_accepted_only_under_its_senders_key():
    """Issue 23 item 1: one key for every sender let the plant seal ECU_FUEL_CMD. Each message
    is sealed with its sender's key (HKDF from the master, per DBC sender): a fuel command
    sealed with the plant's key is refused as ``mac``; the plant's ring cannot seal one."""
    clock = Clock()
    ecu = node_sender("ECU", clock)
    plant = KeyRing(KEY, DRILL_KEY, node="PLANT")
    rx = synced(ecu, clock, node="PLANT")
    cmd = Packer().pack("ECU_FUEL_CMD", {"Tick": 1, "FuelCmd": 80.0, "CmdValid": 1,
                                         "FailSafe": 0, "SessionTag": 7})
    fv = ecu.fvm.next(clock.now)  # the ECU's own freshness value: only the key is wrong
    forged = plant.sealed_as("PLANT", 0x200, bytes(cmd.data[:8]), fv)
    assert rx.update(_frame(0x200, forged), 0.0, clock.now) is None
    assert rx.stats()["messages"]["ECU_FUEL_CMD"]["mac_errors"] == 1
    genuine = KeyRing(KEY, node="ECU").seal(0x200, bytes(cmd.data[:8]), fv + 1)
    assert rx.update(_frame(0x200, genuine), 0.0, clock.now) is not None
    with pytest.raises(KeyError, match="sent by ECU, this ring is PLANT's"):
        plant.seal(0x200, bytes(cmd.data[:8]), fv + 2)
    assert plant.mac(0x200, bytes(cmd.data[:8]), fv + 2) is None  # every way in is guarded
    with pytest.raises(KeyError, match="seals as PLANT only"):
        plant.sealed_as("ECU", 0x200, bytes(cmd.data[:8]), fv + 2)
    assert plant.can_sign(0x110) and plant.can_sign(0x501) and not plant.can_sign(0x500)
    tester = KeyRing(None, DRILL_KEY, node="TESTER")
    assert tester.can_sign(0x500) and not tester.can_sign(0x501)
    # the drill tool's key on a plant drill ACK, the ECU's on a sensor frame: refused too
    p = node_sender("PLANT", clock)
    tool_rx = synced(p, clock, node="TESTER")
    ack = Packer().pack("PLANT_DRILL_ACK", {"Result": 0, "EchoCommand": 1, "Armed": 1})
    pfv = p.fvm.next(clock.now)
    assert not tool_rx.update(_frame(0x501, tester.sealed_as("TESTER", 0x501, bytes(
        ack.data[:8]), pfv)), 0.0, clock.now)
    rpm = sensor(Packer(), 1)
    assert not tool_rx.update(_frame(0x110, KeyRing(KEY).sealed_as("ECU", 0x110, bytes(
        rpm.data[:8]), pfv + 1)), 0.0, clock.now)
    assert tool_rx.stats()["mac_errors"] == 2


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
    clock = Clock()
    old_sender = node_sender(clock=clock, keys=KeyRing(KEY, node="PLANT"))
    new_sender = node_sender(clock=clock, keys=KeyRing(both, node="PLANT"),
                             trip=old_sender.fvm.trip)  # (one process switched over)
    a = sensor(old_sender, 1)
    clock.now += 10
    sensor(new_sender, 0)  # (its alive counter one on: the receiver sees one stream)
    new_sender.fvm.last = old_sender.fvm.last + 5
    b = sensor(new_sender, 2)
    assert a.data[11] & 3 == 0 and b.data[11] & 3 == 1

    def rx(keys):
        p = Parser(keys=KeyRing(keys), fvm=ReceiverFvm(log=True), window_us=None)
        p.fvm.assume("PLANT", old_sender.fvm.trip)
        return p

    rx_both = rx(both)
    assert rx_both.update(a, 0.0) is not None and rx_both.update(b, 0.0) is not None
    assert rx(KEY).update(b, 0.0) is None  # old only
    assert rx(KeySet({1: new}, 1)).update(a, 0.0) is None  # new only
    # the memory record: sealed with the current generation, verified with either
    rec_old = KeyRing(KEY).record_mac(b"NVMR", b"state")
    assert KeyRing(both).record_verifies(b"NVMR", b"state", rec_old)
    assert not KeyRing(KeySet({1: new}, 1)).record_verifies(b"NVMR", b"state", rec_old)
    # the documented first step: both held, the old still sealing -- the old-only node accepts
    step1 = node_sender(clock=clock, keys=KeyRing(KeySet({1: new, 0: KEY}, current=0),
                                                  node="PLANT"), trip=old_sender.fvm.trip)
    step1.fvm.last = new_sender.fvm.last + 5
    sensor(step1, 0)
    assert rx(KEY).update(sensor(step1, 3), 0.0) is not None
    for bad in ("0: " + KEY.hex() + "\n0: " + new.hex(), "7: " + KEY.hex(),
                "0: " + KEY.hex() + "\n1: " + new.hex() + "\n2: " + KEY.hex(), "1: nothex"):
        path.write_text(bad + "\n")
        with pytest.raises(KeyFileError):
            read_key_set(path)


def hello(sender: Sender, to: str, clock: Clock, hello_: int = 1) -> can.Message:
    """``sender``'s challenge to the node ``to``, sealed over its next FV (named in it)."""
    from turbojet_shared.wire.fvm import NODE_CODES, REQUESTS

    fv = sender.fvm.next(clock.now)
    return sender.packer.pack(REQUESTS[(sender.keys.node, to)],
                              {"Hello": hello_, "Target": NODE_CODES[to],
                               **sender.fvm.self_described(fv)}, freshness=fv)


def _heartbeat(sender: Sender, clock: Clock) -> can.Message:
    """The plant's heartbeat: its Session is its trip, UptimeS its tick in seconds."""
    return sender.pack("PLANT_HEARTBEAT", {"State": 1, "UptimeS": int(sender.fvm.tick_s(
        clock.now)), "DrillsEnabled": 0, "Session": sender.fvm.trip})


def test_a_log_on_simulation_time_is_read_by_each_trips_chain():
    """A lockstep log's times are simulation time: 10 ms a sample while the senders' ticks run
    on the monotonic clock (here 3x slower than the log). A log's reader (window_us=None)
    learns the trip from the plant's heartbeat (Session, UptimeS), rebuilds each tick near its
    trip's newest, and still refuses a duplicated or forged line -- and a line before the
    sender's first heartbeat or exchange is ``unsynced``, not forged."""
    clock = Clock()
    s = node_sender(clock=clock)
    early = sensor(s, 0)
    clock.now += 40_000_000  # 40 s of uptime: the heartbeat's tick is not near 0
    msgs = [_heartbeat(s, clock)]
    for k in range(1000):  # 30 s of ticks, 10 s of log
        clock.now += 30_000
        msgs.append(sensor(s, k))
    for k, m in enumerate(msgs):
        m.timestamp = 1.8e9 + 0.01 * k
    log = Parser(keys=KeyRing(KEY), window_us=None)
    assert log.update(early, 1.8e9) is None and log.stats()["unsynced"] == 1
    assert all(log.update(m, m.timestamp) is not None for m in msgs)
    dup = msgs[500]
    assert log.update(dup, dup.timestamp) is None  # a line twice: not newer than the last
    assert log.stats()["freshness_errors"] == 1
    bad = bytearray(msgs[-1].data)
    bad[12] ^= 1
    assert log.update(_frame(0x110, bytes(bad)), 0.0) is None
    assert log.stats()["mac_errors"] == 1


def test_a_log_learns_the_drill_tools_trip_from_the_exchange_it_recorded():
    """The drill tool sends no heartbeat: a log's reader takes its trip from the plant's
    challenge and the tool's answer it recorded (the answer's MAC covers the challenge's own
    FV, which the log holds), then reads the drill."""
    clock = Clock()
    tool = node_sender("TESTER", clock, keys=KeyRing(None, DRILL_KEY, node="TESTER"))
    plant_rx = Parser(keys=KeyRing(KEY, DRILL_KEY), fvm=ReceiverFvm("PLANT", peers=["TESTER"]))
    plant = node_sender("PLANT", clock)
    plant_rx.fvm.challenge("TESTER", clock.now)
    req, fv = challenge(plant_rx, clock.now, plant)
    lines = [req, answer(tool, fv, "PLANT", clock.now),
             tool.pack("TESTER_DRILL", {"Command": 1, "Target": 0, "Kind": 0,
                                        "Magnitude": 0.0})]
    log = Parser(keys=KeyRing(KEY, DRILL_KEY), window_us=None)
    got = [log.update(m, 0.0) for m in lines]
    assert [f.name for f in got] == ["PLANT_DRILL_REQ", "TESTER_SYNC_RESP", "TESTER_DRILL"]
    # without the challenge the answer verifies for no one: the drill is unsynced
    blind = Parser(keys=KeyRing(KEY, DRILL_KEY), window_us=None)
    assert blind.update(lines[1], 0.0) is None and blind.update(lines[2], 0.0) is None
    assert blind.stats()["unsynced"] == 1 and blind.stats()["mac_errors"] == 0
    # the plant itself takes the tool's answer: it asked
    assert plant_rx.update(lines[1], 0.0, clock.now) is not None


@pytest.mark.parametrize("step_s", [-5.0, +5.0, -30.0])
def test_a_wall_clock_step_refuses_nothing(step_s, monkeypatch):
    """Issue 23 item 2: the freshness value was the wall clock: a backward step of S s made
    every receiver refuse every frame for S - 2 s. It is the monotonic clock now (the senders'
    ticks, the receivers' window): a faked wall clock stepping under a stream between two
    processes' senders and receivers, as they run, refuses nothing."""
    import time

    wall = [time.time()]
    monkeypatch.setattr(time, "time", lambda: wall[0])
    monkeypatch.setattr(time, "time_ns", lambda: round(wall[0] * 1e9))
    from turbojet_shared.bus import monotonic_us

    s = Sender(None, keys=KeyRing(KEY, node="PLANT"))  # the default, monotonic, clock
    rx = receiver()
    sync(rx, s, monotonic_us())
    refused = 0
    for k in range(300):
        if k == 150:
            wall[0] += step_s
        refused += rx.update(sensor(s, k), 0.0, monotonic_us()) is None
    assert refused == 0


@pytest.mark.parametrize("gap_s", [10.0, 30.0, 60.0, 3600.0, 12 * 86400.0])
def test_a_sender_silent_for_any_time_is_accepted_again(gap_s):
    """The tick is rebuilt near where the sender's clock is now (the receiver's clock plus the
    trip's offset): a sender back after any silence is read right at once."""
    clock = Clock()
    s = node_sender(clock=clock, offset_us=-7_000_000)  # another host's clock, 7 s behind
    rx = synced(s, clock)
    assert all(stream(s, clock, rx, 10))
    clock.now += round(gap_s * 1e6)
    assert rx.update(sensor(s, 10), 0.0, clock.now) is not None
    assert rx.stats()["mac_errors"] == 0


def test_a_sender_held_up_as_a_whole_is_late():
    """Every frame of a sender 3 s late (a jammed or queued link): ``late``."""
    clock = Clock()
    s = node_sender(clock=clock)
    rx = synced(s, clock)
    got = stream(s, clock, rx, 400, late_us=3_000_000)
    assert not any(got) and rx.stats()["late_errors"] == 400


def test_two_ecus_with_clocks_apart_are_both_accepted():
    """Two ECU processes (two trips of the node ECU, SessionTag streams), their hosts' clocks
    1.5 s either side of the plant's: one challenge, two answers, both accepted."""
    clock = Clock()
    a = node_sender("ECU", clock, -1_500_000)
    b = node_sender("ECU", clock, +1_500_000)
    rx = Parser(keys=KeyRing(KEY), fvm=ReceiverFvm("PLANT", peers=["ECU"]),
                streams={"ECU_FUEL_CMD": "SessionTag"})
    assert rx.fvm.challenge("ECU", clock.now)
    _msg, fv = challenge(rx, clock.now)
    rx.update(answer(a, fv, "PLANT"), 0.0, clock.now)
    rx.update(answer(b, fv, "PLANT"), 0.0, clock.now)
    assert rx.update(answer(b, fv, "PLANT"), 0.0, clock.now) is None  # (each trip once)
    assert len(rx.fvm.trips["ECU"]) == 2
    ok = 0
    for i in range(200):
        clock.now += 10_000
        for s, tag in ((a, 7), (b, 9)):
            m = s.pack("ECU_FUEL_CMD", {"Tick": i, "FuelCmd": 80.0, "CmdValid": 1,
                                        "FailSafe": 0, "SessionTag": tag})
            ok += rx.update(m, 0.0, clock.now) is not None
    assert ok == 400 and rx.stats()["counter_errors"] == 0


def test_a_restarted_receiver_refuses_a_recording_made_before_it():
    """The restart window: a receiver that has just started accepted any authentic frame up to
    2 s old once (a restarted plant could apply 2 s of recorded commands). Its challenge
    closes it: the answer says where the sender's tick was when the challenge went out, and
    a frame sent before that less 0.25 s is ``freshness`` -- a 1 s-old recording refused;
    the sender's next frames accepted."""
    clock = Clock()
    s = node_sender(clock=clock)
    recording = []
    for k in range(100):  # 1 s of frames
        clock.now += 10_000
        recording.append(sensor(s, k))
    clock.now += 1_000_000  # the receiver starts 1 s after the recording's end
    rx = synced(s, clock)
    assert all(rx.update(m, 0.0, clock.now) is None for m in recording)
    assert rx.stats()["freshness_errors"] == 100 and rx.stats()["mac_errors"] == 0
    clock.now += 10_000
    assert rx.update(sensor(s, 200), 0.0, clock.now) is not None


def test_replays_are_told_from_forgeries_and_late_frames():
    """Stale (held up: ``late``), replayed (seen, or sent before the challenge: ``freshness``)
    and forged (``mac``) -- told apart for a replay up to one span (16.8 s) off either way of
    where the sender is, not just within the rebuilt window (8.4 s)."""
    clock = Clock()
    s = node_sender(clock=clock)
    rx = synced(s, clock)
    frames = []
    for k in range(1300):  # 13 s
        clock.now += 10_000
        frames.append(sensor(s, k))
        assert rx.update(frames[-1], 0.0, clock.now) is not None
    assert rx.update(frames[50], 0.0, clock.now) is None  # 12.5 s old
    assert rx.update(frames[-1], 0.0, clock.now) is None  # just now
    st_ = rx.stats()
    assert st_["mac_errors"] == 0 and st_["freshness_errors"] == 2
    forged = bytearray(frames[-1].data)
    forged[4] ^= 1
    forged[0] = compute_crc(0x110, forged)
    assert rx.update(_frame(0x110, bytes(forged)), 0.0, clock.now) is None
    assert rx.stats()["mac_errors"] == 1


def test_forged_counter_plus_one_never_desyncs_the_receiver():
    """The issue's attack: a frame with counter + 1 and a valid CRC right after each genuine
    frame made the next genuine one 'repeated'. Now it fails the MAC and touches nothing."""
    clock = Clock()
    s = node_sender(clock=clock)
    rx = synced(s, clock)
    accepted = 0
    for k in range(30):
        clock.now += 10_000
        genuine = sensor(s, k)
        accepted += rx.update(genuine, 0.0, clock.now) is not None
        forged = bytearray(genuine.data)
        forged[1] = (forged[1] & 0xF0) | ((forged[1] + 1) % 15)
        forged[4:8] = (25_000_000).to_bytes(4, "little")  # 250 000 rpm... or anything
        forged[0] = compute_crc(0x110, forged)
        assert rx.update(_frame(0x110, bytes(forged)), 0.0, clock.now) is None
    assert accepted == 30
    s_ = rx.stats()["messages"]["PLANT_SENS_RPM"]
    assert s_["mac_errors"] == 30 and s_["counter_errors"] == 0 and s_["accepted"] == 30


def test_restarted_sender_is_found_by_a_challenge_and_its_counter_starts_afresh():
    """A restarted sender is a new trip. It says Hello first: the receiver challenges it back
    -- until its answer comes, its frames (verifying under the trip its Hello named) are
    ``unsynced``, never accepted -- it answers, and its frames are accepted (the E2E
    counter's jump, 4 -> 0, a restart). One that says nothing: its first frame is ``mac``
    (under no known trip) and raises the challenge that finds it."""
    clock = Clock()
    first = node_sender(clock=clock)
    rx = synced(first, clock)
    assert all(stream(first, clock, rx, 5))
    later = node_sender(clock=clock)  # restarted: a new trip, counters from 0
    clock.now += 3_000_000
    assert rx.update(hello(later, "ECU", clock), 0.0, clock.now) is not None
    assert later.fvm.trip in rx.fvm.held["PLANT"] and not rx.fvm.asked  # held, not answered
    assert rx.update(sensor(later, 0), 0.0, clock.now) is None  # before the answer
    assert rx.stats()["unsynced"] == 1 and rx.stats()["mac_errors"] == 0
    _msg, fv = challenge(rx, clock.now)  # the challenge back the Hello raised
    assert rx.update(answer(later, fv, "ECU"), 0.0, clock.now) is not None
    assert rx.fvm.asked[-1][1] == "PLANT"  # proved: its Hello is answered now
    got = [rx.update(sensor(later, k), 0.0, clock.now + 10_000 * k) for k in range(1, 5)]
    assert all(g is not None for g in got)
    s = rx.stats()
    assert (s["counter_errors"], s["restarts"], s["freshness_errors"], s["mac_errors"]) == (
        0, 1, 0, 0)
    # a counter 0 out of sequence with no silence is still an error (and resynchronises)
    zero = later.pack("PLANT_SENS_RPM", {"Tick": 3, "FuelCmdStale": 0, "DrillActive": 0,
                                         "FailSafe": 0, "Rpm": 27000.0, "Counter": 0})
    assert rx.update(zero, 0.0, clock.now + 40_000) is None
    assert rx.stats()["counter_errors"] == 1
    # restarted again, without a Hello: mac, and the challenge it raises finds it
    again = node_sender(clock=clock)
    clock.now += 1_000_000
    assert rx.update(sensor(again, 0), 0.0, clock.now) is None
    assert rx.stats()["mac_errors"] == 1 and rx.stats()["unsynced"] == 1
    _msg, fv = challenge(rx, clock.now)
    assert rx.update(answer(again, fv, "ECU"), 0.0, clock.now) is not None
    assert rx.update(sensor(again, 1), 0.0, clock.now + 10_000) is not None


def test_a_node_that_never_answers_is_unsynced_only_for_a_while():
    """An active receiver's frames of a node it never synchronised with are ``unsynced`` for
    2 s after its first challenge (a start), then ``mac``: a node that does not answer is no
    genuine sender."""
    clock = Clock()
    rx = receiver()
    rx.fvm.start(clock.now)  # the first challenge (the plant is not there)
    forged = _frame(0x110, bytes(sensor(Packer(), 1).data))
    assert rx.update(forged, 0.0, clock.now) is None
    assert rx.update(forged, 0.0, clock.now + 1_900_000) is None
    assert rx.update(forged, 0.0, clock.now + 2_100_000) is None
    s = rx.stats()
    assert (s["unsynced"], s["mac_errors"]) == (2, 1)
    assert rx.fvm.challenges == 3  # the start's; then one per failing frame 100 ms on


def test_challenges_are_fresh_and_answers_bounded():
    """A challenge is sealed with its sender's key over its own FV, which it names: a forged
    one is ``mac``; a replayed one -- from a known trip, not newer than its last challenge or
    outside the window; from an unknown trip, not an early Hello nor awaited, or taken before
    -- is ``freshness``; neither is answered (the attack review's replay of 65 recorded
    challenges spent every answer and blocked every restart). Genuine ones make a sender
    answer at most 20 a second per challenging node (bursts of 8); Hellos are challenged
    back at most once per 20 ms; an answer sealed for another challenge, or held up more than
    0.2 s, is not taken."""
    clock = Clock()

    plant = Sender(Wire(), keys=KeyRing(KEY, node="PLANT"), clock_us=clock)
    ecu = node_sender("ECU", clock)
    rx = Parser(keys=KeyRing(KEY), fvm=ReceiverFvm("PLANT", peers=["ECU"]))
    forged = hello(node_sender("ECU", clock, keys=KeyRing(OTHER, node="ECU")), "PLANT", clock)
    assert rx.update(forged, 0.0, clock.now) is None and rx.stats()["mac_errors"] == 1
    first = hello(ecu, "PLANT", clock)  # a Hello of a trip it does not know: held
    assert rx.update(first, 0.0, clock.now) is not None
    assert rx.update(first, 0.0, clock.now) is None  # replayed while held: refused
    assert rx.update(hello(ecu, "PLANT", clock, hello_=0), 0.0, clock.now) is None  # no Hello
    assert rx.stats()["freshness_errors"] == 2 and not rx.fvm.asked  # the Hello: held
    plant.service(rx)  # the challenge back
    sync(rx, ecu, clock.now)  # (the ECU's answer: its trip is known to the plant now)
    assert len(rx.fvm.asked) == 1  # and its held Hello is answered
    for n in range(100):  # 100 genuine challenges in 10 ms from a known trip
        clock.now += 100
        assert rx.update(hello(ecu, "PLANT", clock), 0.0, clock.now) is not None
        plant.service(rx)
    names = [DB.get_message_by_frame_id(m.arbitration_id).name for m in plant.bus.sent]
    assert names.count("PLANT_SYNC_RESP") == 8 and plant.answers_refused == 93
    assert names.count("PLANT_SYNC_REQ") == 1  # 101 Hellos within 20 ms: one challenge back
    replayed = hello(ecu, "PLANT", clock)
    clock.now += 3_000_000  # the same challenge 3 s later: outside the window
    assert rx.update(replayed, 0.0, clock.now) is None
    old = hello(ecu, "PLANT", clock)
    assert rx.update(hello(ecu, "PLANT", clock), 0.0, clock.now) is not None
    assert rx.update(old, 0.0, clock.now) is None  # older than the trip's last challenge
    assert rx.stats()["freshness_errors"] == 4
    for n in range(10):
        clock.now += 1_000  # (refilled at 20 a second from the 3 s pause: a burst of 8)
        rx.update(hello(ecu, "PLANT", clock), 0.0, clock.now)
        plant.service(rx)
    assert plant.answers == 8 + 8
    # an answer for another challenge, or held up: not taken, not counted as a failure
    rx2 = receiver("PLANT")
    assert rx2.fvm.challenge("ECU", clock.now)
    _msg, fv = challenge(rx2, clock.now)
    other = fv ^ (1 << 20)  # same 8-bit echo, another challenge
    assert rx2.update(answer(ecu, other, "PLANT"), 0.0, clock.now) is None
    assert not rx2.fvm.knows("ECU") and rx2.stats()["mac_errors"] == 0
    assert rx2.stats()["not_subscribed"] == 1
    assert rx2.update(answer(ecu, fv, "PLANT"), 0.0, clock.now + 200_001) is None  # held up
    assert rx2.update(answer(ecu, fv, "PLANT"), 0.0, clock.now + 5_000) is not None


def test_a_held_up_answer_cannot_move_a_known_trips_offset_back():
    """The attack review: an answer held up (just under the limit) set the offset one delay
    short -- frames that old looked fresh. A known trip's offset moves back by no more than
    the clocks can drift apart (500 ppm of the time since its last synchronisation)."""
    clock = Clock()
    s = node_sender(clock=clock)
    rx = synced(s, clock)
    before = rx.fvm.trips["PLANT"][s.fvm.trip].offset_us
    assert rx.fvm.challenge("PLANT", clock.now, force=True)
    _msg, fv = challenge(rx, clock.now)
    msg = answer(s, fv, "ECU", clock.now)
    assert rx.update(msg, 0.0, clock.now + 190_000) is not None  # 190 ms on the way
    assert before - rx.fvm.trips["PLANT"][s.fvm.trip].offset_us <= 190_000 * 500 // 10**6


def test_recorded_hellos_of_dead_trips_spend_no_answer():
    """The second attack review: 65 recorded early Hellos of dead drill-tool trips, cycled,
    spent the plant's answers and blocked every drill. A Hello of a trip the plant does not
    know is held until that trip answers the challenge back: a dead trip never does, so no
    answer is spent -- a genuine new tool among them is answered."""
    clock = Clock()
    rx = Parser(keys=KeyRing(KEY, DRILL_KEY), fvm=ReceiverFvm("PLANT", peers=["TESTER"]))
    dead = []
    for _ in range(65):
        tool = node_sender("TESTER", clock, keys=KeyRing(None, DRILL_KEY, node="TESTER"))
        dead.append(hello(tool, "PLANT", clock))
    for rnd in range(3):  # replayed three times over, 100 a second
        for m in dead:
            clock.now += 10_000
            rx.update(m, 0.0, clock.now)
            rx.fvm.outbox.clear()  # (challenges back: nobody answers them)
    assert not rx.fvm.asked  # held, challenged back, never answered
    genuine = node_sender("TESTER", clock, keys=KeyRing(None, DRILL_KEY, node="TESTER"))
    assert rx.update(hello(genuine, "PLANT", clock), 0.0, clock.now) is not None
    assert rx.fvm.challenge("TESTER", clock.now, force=True)
    _msg, fv = challenge(rx, clock.now)
    assert rx.update(answer(genuine, fv, "PLANT"), 0.0, clock.now) is not None
    assert len(rx.fvm.asked) == 1  # its Hello, answered


def test_a_start_whose_exchange_came_too_late_recovers():
    """A slow peer (the vcan VM): the plant took 1 s to challenge the ECU's start Hello back,
    long after the ECU's start wait. While it knows no trip of its first peer the ECU says
    Hello again every second -- its own timer, which (unlike a Hello a received frame
    raised, which an attacker could) reopens its answer-at-once window -- so the late
    challenge back is answered and the exchange completes; a frame that fails meanwhile asks
    with a Hello the plant holds, but opens nothing."""
    clock = Clock()

    def deliver(wire, parser, sender):
        msgs, wire.sent = wire.sent, []
        for m in msgs:
            parser.update(m, 0.0, clock.now)
        sender.service(parser)

    ecu_s = Sender(Wire(), keys=KeyRing(KEY, node="ECU"), clock_us=clock)
    plant_s = Sender(Wire(), keys=KeyRing(KEY, node="PLANT"), clock_us=clock)
    ecu = Parser(keys=KeyRing(KEY), fvm=ReceiverFvm("ECU", peers=["PLANT"]))
    plant = Parser(keys=KeyRing(KEY), fvm=ReceiverFvm("PLANT", peers=["ECU"]))
    ecu.fvm.start(clock.now)
    ecu_s.service(ecu)
    before = ecu.fvm.challenges
    clock.now += 1_000_000
    deliver(ecu_s.bus, plant, plant_s)  # the Hello, 1 s late: held, challenged back
    clock.now += 1_000_000
    deliver(plant_s.bus, ecu, ecu_s)  # the challenge back, 1 s late
    assert ecu.fvm.challenges > before  # (the timer's Hello, before the challenge back)
    for _ in range(3):
        clock.now += 1_000
        deliver(ecu_s.bus, plant, plant_s)
        deliver(plant_s.bus, ecu, ecu_s)
    assert ecu.fvm.knows("PLANT") and plant.fvm.knows("ECU")
    clock.now += 10_000
    assert ecu.update(sensor(plant_s, 2), 0.0, clock.now) is not None
    assert ecu.stats()["mac_errors"] == 0


def test_forged_frames_open_no_answer_window():
    """The third review: a forged frame made a receiver that knew no trip of the peer
    challenge it with a Hello, which opened the window in which challenges of unknown trips
    are answered at once -- recorded ones too. A Hello a frame raises opens nothing now."""
    clock = Clock()
    rx = Parser(keys=KeyRing(KEY, DRILL_KEY), fvm=ReceiverFvm("PLANT", peers=["ECU", "TESTER"]))
    old_tools = [node_sender("TESTER", clock, keys=KeyRing(None, DRILL_KEY, node="TESTER"))
                 for _ in range(5)]
    recorded = [hello(t, "PLANT", clock, hello_=0) for t in old_tools]
    clock.now += 60_000_000
    forged = _frame(0x500, bytes(Packer().pack("TESTER_DRILL", {
        "Command": 1, "Target": 0, "Kind": 0, "Magnitude": 0.0}).data))
    assert rx.update(forged, 0.0, clock.now) is None  # raises a challenge with Hello
    assert rx.fvm.outbox and rx.fvm.outbox[-1][1]["Hello"] == 1
    for m in recorded:
        assert rx.update(m, 0.0, clock.now) is None
    assert not rx.fvm.asked
    # a recorded Hello replayed after its hold expired is not held again (not newer)
    tool = old_tools[0]
    h = hello(tool, "PLANT", clock)
    assert rx.update(h, 0.0, clock.now) is not None
    clock.now += 1_000_000
    rx.fvm.tick(clock.now)
    assert rx.update(h, 0.0, clock.now) is None and not rx.fvm.held["TESTER"]


def test_a_replayed_hello_hides_replays_only_while_it_is_held():
    """A replayed Hello of an old trip makes its replayed frames ``unsynced`` only while the
    Hello is held (its challenge back unanswered: 0.4 s at most), then ``mac`` again."""
    clock = Clock()
    first = node_sender(clock=clock)
    rx = synced(first, clock)
    old = node_sender(clock=clock)
    recorded = [hello(old, "ECU", clock)] + [sensor(old, k) for k in range(50)]
    clock.now += 3_600_000_000  # an hour later
    rx.update(recorded[0], 0.0, clock.now)
    got = {rx.update(m, 0.0, clock.now + 1_000 * i) is None for i, m in enumerate(recorded[1:10])}
    assert got == {True} and rx.stats()["unsynced"] == 9
    clock.now += 500_000
    for m in recorded[10:20]:
        rx.update(m, 0.0, clock.now)
    assert rx.stats()["unsynced"] == 9 and rx.stats()["mac_errors"] == 10


def test_two_hosts_drifting_100_ppm_apart_stay_synchronised():
    """The second attack review: a sender whose clock ran 100 ppm slow was refused for ever
    after 5.6 h. The receiver challenges a known peer every 30 s and after a late frame, and
    the offset may move back by the drift bound: 8 hours of frames, every one accepted."""
    clock = Clock()
    slow = Sender(None, keys=KeyRing(KEY, node="PLANT"),
                  clock_us=lambda: T0 + (clock.now - T0) * 9999 // 10000)  # -100 ppm
    rx = synced(slow, clock)
    refused = 0
    for k in range(8 * 360):  # a frame every 10 s for 8 h
        clock.now += 10_000_000
        refused += rx.update(sensor(slow, k), 0.0, clock.now) is None
        while rx.fvm.outbox:  # the plant answers each challenge at once
            _msg, fv = challenge(rx, clock.now)
            rx.update(answer(slow, fv, "ECU"), 0.0, clock.now)
    assert refused == 0


def test_a_held_up_answer_does_not_lower_the_floor():
    """The second attack review: the floor was the answer's tick less its delay, so holding
    the first answer up let that much of a recording in. It is the answer's tick less 20 ms."""
    clock = Clock()
    s = node_sender(clock=clock)
    recording = []
    for k in range(30):  # 0.3 s of frames just before the receiver starts
        clock.now += 10_000
        recording.append(sensor(s, k))
    rx = receiver()
    assert rx.fvm.challenge("PLANT", clock.now, force=True)
    _msg, fv = challenge(rx, clock.now)
    msg = answer(s, fv, "ECU", clock.now)  # answered at once, then held up 190 ms
    assert rx.update(msg, 0.0, clock.now + 190_000) is not None
    accepted = sum(rx.update(m, 0.0, clock.now + 190_000) is not None for m in recording)
    assert accepted <= 3  # the last 20 ms (two frames, and one on the edge); 21 before


def test_late_frames_are_told_from_replays():
    """Item 1 of "Real time under faults": a genuine frame held up on the way for longer than
    the window (in order, never seen) is ``late``; the same frame again is a replay
    (``freshness``); a frame from the sender's future beyond the window is ``freshness``."""
    clock = Clock()
    s = node_sender(clock=clock)
    rx = synced(s, clock)
    msgs = []
    for k in range(4):
        clock.now += 10_000
        msgs.append((sensor(s, k), clock.now))
    assert rx.update(msgs[0][0], 0.0, msgs[0][1]) is not None
    assert rx.update(msgs[1][0], 0.0, msgs[1][1] + WINDOW_US + 1) is None  # delayed past it
    assert rx.update(msgs[1][0], 0.0, msgs[1][1]) is not None  # the same, in time: accepted
    assert rx.update(msgs[1][0], 0.0, msgs[1][1] + WINDOW_US + 1) is None  # again: a replay
    assert rx.update(msgs[3][0], 0.0, msgs[3][1] - WINDOW_US - 10) is None  # ahead
    s_ = rx.stats()
    assert (s_["late_errors"], s_["freshness_errors"]) == (1, 2)
    assert frame_counts(s_)["rejected"]["late"] == 1


def test_sender_clock_running_ahead_of_its_offset_is_refused_not_accepted():
    clock = Clock()
    s = node_sender(clock=clock)
    rx = synced(s, clock)
    s.fvm.last += 5_000_000  # its ticks jump 5 s ahead of where they should be
    assert rx.update(sensor(s, 0), 0.0, clock.now) is None
    assert rx.stats()["freshness_errors"] == 1


def test_drill_frames_need_the_drill_key():
    values = {"Command": 1, "Target": 0, "Kind": 0, "Magnitude": 0.0}
    clock = Clock()
    bus_only = node_sender("TESTER", clock, keys=KeyRing(KEY, None, node="TESTER"))
    with pytest.raises(KeyError, match="drill key"):
        bus_only.pack("TESTER_DRILL", values)
    right = node_sender("TESTER", clock, keys=KeyRing(None, DRILL_KEY, node="TESTER"))
    rx = synced(right, clock, node="PLANT")
    wrong = node_sender("TESTER", clock, keys=KeyRing(KEY, KEY, node="TESTER"),
                        trip=right.fvm.trip)  # signed with the bus key: refused
    wrong.fvm.last = right.fvm.last + 10
    assert rx.update(wrong.pack("TESTER_DRILL", values), 0.0, clock.now) is None
    clock.now += 10_000
    assert rx.update(right.pack("TESTER_DRILL", values), 0.0, clock.now) is not None


def test_receiver_checks_dbc_ranges():
    """FuelCmd is a u24 x 1e-4: raw values up to 1677 g/s fit the field; the DBC says
    [30, 250]. A frame outside is dropped (range), even when authentic."""
    clock = Clock()
    ecu = node_sender("ECU", clock)
    m = Packer().pack("ECU_FUEL_CMD", {"SessionTag": 1, "Tick": 1, "FuelCmd": 100.0,
                                       "CmdValid": 1, "FailSafe": 0})
    payload = bytearray(m.data[:8])
    payload[4:7] = (15_770_000).to_bytes(3, "little")  # 1577 g/s
    payload[0] = compute_crc(0x200, payload)
    rx = synced(ecu, clock, node="PLANT")
    sealed = KeyRing(KEY).seal(0x200, bytes(payload), ecu.fvm.next(clock.now))
    assert rx.update(_frame(0x200, sealed), 0.0, clock.now) is None
    assert rx.stats()["range_errors"] == 1
    rx2 = synced(ecu, clock, node="PLANT", unchecked_ranges=["ECU_FUEL_CMD"])
    assert rx2.update(_frame(0x200, sealed), 0.0, clock.now) is not None


# --------------------------------------------------------------------------- freshness math


@given(fv=st.integers(0, 2**63), skew=st.integers(-(2**23), 2**23 - 1))
def test_reconstruct_recovers_the_value_within_the_span(fv, skew):
    ref = fv - skew
    assert reconstruct(fv & 0xFFFFFF, ref) == fv


@given(st.lists(st.integers(0, 2**39), min_size=1, max_size=50))
def test_a_senders_ticks_strictly_increase_within_its_trip(clock):
    s = SenderFvm(start_us=0)
    out = [s.next(c) for c in clock]
    assert all(b > a for a, b in itertools.pairwise(out))
    assert {split(o)[0] for o in out} == {s.trip}
    assert all(split(o)[1] >= c for o, c in zip(out, clock))


def test_a_trip_that_runs_out_of_ticks_is_a_new_trip():
    s = SenderFvm(trip=5, start_us=0)
    assert split(s.next(2**40 - 1)) == (5, 2**40 - 1)
    nxt = s.next(2**40 + 10)
    assert split(nxt)[0] not in (0, 5) and split(nxt)[1] == 1 and s.trips == 2
    with pytest.raises(ValueError):
        SenderFvm(trip=0)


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
    rx = receiver()
    rx.fvm.assume("PLANT", 77, now & (2**40 - 1), now)  # a sender it knows
    f = rx.update(msg, 0.0, now)
    if f is not None:  # only a challenge, which is not authenticated (it makes its target
        assert f.name.endswith("_SYNC_REQ")  # answer, at a bounded rate), may get through
        return
    s = rx.stats()
    assert s["unknown"] + s["not_subscribed"] + s["received"] == 1 and s["accepted"] == 0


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
    fv = compose(77, 5_000)
    data = ring.seal(m.frame_id, bytes(payload), fv)
    rx = receiver()
    rx.fvm.assume(m.senders[0], 77, 5_000, T0)
    f = rx.update(_frame(m.frame_id, data), 0.0, T0)
    if f is None:
        return
    for s in m.signals:
        v = f.signals[s.name]
        assert np.isfinite(v), (name, s.name)
        if s.minimum is not None and s.name not in ("Freshness", "KeyId", "Mac"):
            assert s.minimum - abs(s.scale) <= v <= s.maximum + abs(s.scale), (name, s.name, v)


def test_unkeyed_parser_still_works_for_payload_tools():
    """Without keys (tests, tools that only read payloads) the trailer is not checked."""
    m = Packer().pack("PLANT_SENS_RPM", {"Tick": 3, "FuelCmdStale": 0, "DrillActive": 0,
                                         "FailSafe": 0, "Rpm": 27000.0})
    assert m.data[8:] == bytes(8)
    assert Parser().update(m, 0.0) is not None


def test_dev_key_env_is_isolated_in_tests():
    assert "turbojet-test-config-" in os.environ.get("XDG_CONFIG_HOME", "") or \
        "TURBOJET_TEST_KEEP_XDG" in os.environ
