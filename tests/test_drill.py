"""Drills over CAN: the drill state machine, `turbojet drill` against a realtime plant on the
loopback broker (refusals, arm, inject, clear), and the drills' payloads."""

from __future__ import annotations

import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from fvmutil import sync

from plant_sim.frames import DrillState, Result
from turbojet.cli import main as cli
from turbojet.commands.drill import drill_values
from turbojet_shared.bus import open_bus, start_broker
from turbojet_shared.scenario import ScenarioError
from turbojet_shared.wire.codec import Packer, Parser

PY = sys.executable
REPO = Path(__file__).resolve().parents[1]


# --- pure ----------------------------------------------------------------------------------


def test_drill_state_machine():
    d = DrillState(enabled=False)
    assert d.handle(1, 0, 0, 0.0).result is Result.REFUSED_DRILLS_DISABLED
    assert not d.armed
    d = DrillState(enabled=True, injects_per_arm=2)
    assert d.handle(2, 0, 0, 0.5).result is Result.REFUSED_NOT_ARMED
    assert d.handle(1, 0, 0, 0.0).result is Result.ACCEPTED and d.armed
    assert d.handle(2, 0, 1, 0.5).result is Result.REFUSED_INVALID  # actuator with BIAS
    assert d.handle(2, 3, 0, 0.01).result is Result.REFUSED_INVALID  # sensor with LOSS
    assert d.handle(2, 1, 1, 0.31).result is Result.REFUSED_INVALID  # too large a bias
    assert d.handle(9, 0, 0, 0.0).result is Result.REFUSED_INVALID  # unknown command
    assert d.handle(2, 0, 0, 0.5).result is Result.ACCEPTED
    assert d.handle(2, 1, 1, 0.02).result is Result.ACCEPTED
    assert d.effective_beta(0.2) == 0.5
    out = np.zeros(5)
    d.effective_bias(np.array([0.0, 0.01, 0.0, 0.0, 0.0]), out)
    assert out.tolist() == [0.02, 0.01, 0.0, 0.0, 0.0]
    assert d.handle(3, 0, 0, 0.0).result is Result.ACCEPTED and not d.active and d.armed
    assert d.effective_beta(0.2) == 0.2
    assert d.handle(4, 0, 0, 0.0).result is Result.ACCEPTED and not d.armed


def test_one_arm_one_inject_and_clear_needs_an_arm():
    """Issue 23 item 5: one ARM allowed any number of INJECTs for 60 s and CLEAR needed none.
    Now an ARM allows ``injects_per_arm`` (1) INJECTs and CLEARs within its window; DISARM,
    which only ends a drill, is never refused."""
    d = DrillState(enabled=True)
    assert d.handle(3, 0, 0, 0.0, now=0.0).result is Result.REFUSED_NOT_ARMED  # CLEAR unarmed
    assert d.handle(1, 0, 0, 0.0, now=1.0).result is Result.ACCEPTED
    assert d.handle(2, 0, 0, 0.5, now=1.1).result is Result.ACCEPTED
    res = d.handle(2, 1, 1, 0.02, now=1.2)  # a second INJECT on the same ARM
    assert res.result is Result.REFUSED_NOT_ARMED and "spent" in res.reason
    assert d.bias == {} and d.beta == 0.5
    assert d.handle(3, 0, 0, 0.0, now=2.0).result is Result.ACCEPTED and not d.active
    assert d.handle(1, 0, 0, 0.0, now=3.0).result is Result.ACCEPTED
    assert d.handle(2, 1, 1, 0.02, now=3.1).result is Result.ACCEPTED  # ARM again: one more
    res = d.handle(3, 0, 0, 0.0, now=64.0)  # the window is over: CLEAR refused
    assert res.result is Result.REFUSED_NOT_ARMED and "expired" in res.reason and d.active
    assert d.handle(4, 0, 0, 0.0, now=65.0).result is Result.ACCEPTED  # DISARM ends it
    assert not d.active and not d.armed


def test_drill_magnitudes_are_capped_by_configuration():
    """A total loss (1.0) was allowed to anyone with the drill key; the defaults are 0.7 and a
    10 % bias, a bench that needs more says so (``--drill-max-loss`` / ``--drill-max-bias``)."""
    d = DrillState(enabled=True, injects_per_arm=10)
    d.handle(1, 0, 0, 0.0)
    res = d.handle(2, 0, 0, 1.0)
    assert res.result is Result.REFUSED_INVALID and "[0, 0.7]" in res.reason
    assert d.handle(2, 0, 0, 0.7).result is Result.ACCEPTED
    assert d.handle(2, 2, 1, -0.11).result is Result.REFUSED_INVALID
    assert d.handle(2, 2, 1, -0.1).result is Result.ACCEPTED
    wide = DrillState(enabled=True, max_loss=1.0, max_bias=0.3)
    wide.handle(1, 0, 0, 0.0)
    assert wide.handle(2, 0, 0, 1.0).result is Result.ACCEPTED
    for bad in ({"max_loss": 1.01}, {"max_bias": 0.31}, {"injects_per_arm": 0},
                {"injects_per_arm": 1.5}, {"arm_window_s": 0.0}):
        with pytest.raises(ValueError):
            DrillState(**bad)


def test_drill_values():
    # unkeyed: the payload of the classic contract (bytes 0..7) and a zero SecOC trailer
    msg = Packer().pack("TESTER_DRILL", drill_values("arm", []))
    assert bytes(msg.data).hex().upper() == "FB10000000000000" + "00" * 8
    v = drill_values("sensor-bias", ["rpm", "0.02"])
    assert v == {"Command": 2, "Target": 1, "Kind": 1, "Magnitude": 0.02}
    for cmd, args in (("actuator-loss", ["1.5"]), ("sensor-bias", ["EGT", "0.1"]),
                      ("sensor-bias", ["RPM"]), ("arm", ["x"]), ("actuator-loss", ["half"])):
        with pytest.raises(ScenarioError):
            drill_values(cmd, args)


def test_drill_payloads_parse_back():
    """Each drill's payload decodes, CRC-checked, to the intended drill."""
    for cmd, args in (("arm", []), ("actuator-loss", ["0.5"]), ("sensor-bias", ["RPM", "0.02"]),
                      ("clear", []), ("disarm", [])):
        msg = Packer().pack("TESTER_DRILL", drill_values(cmd, args))
        frame = Parser(names=["TESTER_DRILL"]).update(msg, 0.0)
        assert frame is not None, cmd
        assert frame.signals["Command"] == drill_values(cmd, args)["Command"]


def test_cansend_is_refused_with_the_reason(capsys):
    """A drill written down beforehand cannot be fresh: its freshness needs the plant's
    challenge of the tool's trip (issue 23 item 2). One line, exit 2."""
    assert cli(["drill", "--cansend", "arm"]) == 2
    err = capsys.readouterr().err
    assert "challenge" in err and err.count("\n") == 1


# --- against a running plant ---------------------------------------------------------------


@contextmanager
def plant(*extra: str):
    broker = start_broker()
    proc = subprocess.Popen(
        [PY, "-m", "plant_sim", "--bus", broker.spec, "--mode", "realtime", "--scenario",
         "nominal", "--duration", "0", *extra],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    bus, cleanup = open_bus(broker.spec, receive=[0x110, 0x401, 0x701])
    try:
        parser = Parser(names=["PLANT_HEARTBEAT", "PLANT_SENS_RPM", "PLANT_TRUTH_FAULT_A"])
        deadline = time.monotonic() + 90
        while True:  # until the plant is on the bus
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "plant did not come up"
            msg = bus.recv(0.2)
            if msg is not None and parser.update(msg, 0.0) is not None:
                break
        yield broker.spec, bus, proc
    finally:
        cleanup()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        broker.stop()


def _drill(capsys, spec: str, *args: str) -> tuple[int, str]:
    rc = cli(["drill", "--bus", spec, *args])
    out = capsys.readouterr()
    return rc, out.out + out.err


def _truth(bus, n: int = 30) -> list[tuple[float, int]]:
    """(BetaTrue, DrillActive) over the next n ticks."""
    parser = Parser(names=["PLANT_TRUTH_FAULT_A", "PLANT_SENS_RPM"])
    beta, out = None, []
    while bus.recv(0) is not None:  # drop what was queued
        pass
    deadline = time.monotonic() + 10
    while len(out) < n and time.monotonic() < deadline:
        msg = bus.recv(0.5)
        f = None if msg is None else parser.update(msg, 0.0)
        if f is None:
            continue
        if f.name == "PLANT_TRUTH_FAULT_A":
            beta = f.signals["BetaTrue"]
        elif beta is not None:
            out.append((beta, int(f.signals["DrillActive"])))
    return out


def test_plant_without_drills_refuses(capsys):
    with plant() as (spec, bus, proc):
        rc, text = _drill(capsys, spec, "arm")
        assert rc == 1 and "REFUSED_DRILLS_DISABLED" in text
        rc, text = _drill(capsys, spec, "actuator-loss", "0.5")
        assert rc == 1 and "REFUSED_DRILLS_DISABLED" in text
        assert all(b == 0.0 for b, _ in _truth(bus, 10))
        proc.terminate()
        err = proc.communicate(timeout=10)[1]
    assert '"drill_refused"' in err and "REFUSED_DRILLS_DISABLED" in err


def test_drills_arm_inject_clear(capsys):
    with plant("--drills") as (spec, bus, _proc):
        rc, text = _drill(capsys, spec, "actuator-loss", "0.5")
        assert rc == 1 and "REFUSED_NOT_ARMED" in text
        assert _drill(capsys, spec, "arm")[0] == 0
        rc, text = _drill(capsys, spec, "actuator-loss", "0.5")
        assert rc == 0 and "ACCEPTED" in text
        seen = _truth(bus, 10)
        assert seen[-1] == (0.5, 1), seen  # in force within a few ticks, flagged as a drill
        rc, text = _drill(capsys, spec, "sensor-bias", "RPM", "0.5")  # outside the range
        assert rc != 0
        assert _drill(capsys, spec, "clear")[0] == 0
        seen = _truth(bus, 10)
        assert seen[-1] == (0.0, 0), seen
        assert _drill(capsys, spec, "disarm")[0] == 0
        rc, text = _drill(capsys, spec, "sensor-bias", "T4", "0.02")
        assert rc == 1 and "REFUSED_NOT_ARMED" in text


def test_drill_without_plant_times_out(capsys):
    broker = start_broker()
    try:
        rc = cli(["drill", "--bus", broker.spec, "--timeout", "0.3", "arm"])
        assert rc == 3
        err = capsys.readouterr().err
        assert "no answer to the drill tool's freshness challenge" in err and "drill key" in err
    finally:
        broker.stop()


def test_drill_never_starts_an_empty_broker(capsys):
    from turbojet_shared.bus import broker_accepting

    if broker_accepting():
        pytest.skip("a shared broker is running on this host")
    assert cli(["drill", "--bus", "remote", "arm"]) == 2
    err = capsys.readouterr().err
    assert "no broker at ws://127.0.0.1:54701" in err and "remote:ws://" in err
    assert not broker_accepting()


def test_plant_flags_stale_fuel_commands_when_no_ecu_answers():
    """Without an ECU the plant holds the last (trim) fuel and flags it in every sensor frame."""
    with plant() as (_spec, bus, proc):
        parser = Parser()
        flags = []
        deadline = time.monotonic() + 10
        while len(flags) < 20 and time.monotonic() < deadline:
            msg = bus.recv(0.5)
            f = None if msg is None else parser.update(msg, 0.0)
            if f is not None and f.name == "PLANT_SENS_RPM":
                flags.append(int(f.signals["FuelCmdStale"]))
        proc.terminate()
        err = proc.communicate(timeout=10)[1]
    assert len(flags) == 20 and flags[-1] == 1, flags
    assert '"fuel_cmd_stale"' in err


def test_a_flood_of_forged_drills_leaves_the_plant_log_bounded():
    """realtime_faults.py's CRC-valid flood on 0x500 (valid CRC and counter, no drill key's
    MAC): 30 000 frames wrote 32 727 ``drill_refused`` lines into plant.log. Every rejection's
    log is rate-limited (the first 20, then every 1000th); the counts stay whole."""
    import structlog

    from plant_sim.process import PlantLoop, PlantProcess
    from turbojet_shared.bus import open_bus
    from turbojet_shared.scenario import load_scenario
    from turbojet_shared.wire.codec import Packer
    from turbojet_shared.wire.secoc import KeyRing

    bus, cleanup = open_bus("virtual")
    try:
        sc = load_scenario("nominal")
        proc = PlantProcess(PlantLoop(sc, sc.seed), bus=bus, mode="realtime",
                            keys=KeyRing(bytes(range(16)), bytes(range(1, 17))))
        forged = Packer()  # CRC and counter right, the trailer zero
        with structlog.testing.capture_logs() as logs:
            for _ in range(5000):
                proc.receive(forged.pack("TESTER_DRILL", {"Command": 1, "Target": 0, "Kind": 0,
                                                          "Magnitude": 0.0}), 0.0)
        assert proc.drill_frames_refused == 5000
        kinds = [e["event"] for e in logs]
        assert kinds.count("drill_refused") == 20 + 5
        assert kinds.count("frame_rejected") == 20 + 5
    finally:
        cleanup()


def _plant_process(bus, drill_key: bytes | None, **kw):
    from plant_sim.process import PlantLoop, PlantProcess
    from turbojet_shared.scenario import load_scenario
    from turbojet_shared.wire.secoc import KeyRing

    sc = load_scenario("nominal")
    return PlantProcess(PlantLoop(sc, sc.seed, DrillState(enabled=drill_key is not None)),
                        bus=bus, mode="realtime", keys=KeyRing(bytes(range(16)), drill_key),
                        **kw)


def _authentic_drills(drill_key: bytes, commands) -> tuple[list, object]:
    """The drill frames a drill tool sends, and the tool (to synchronise a plant with:
    :func:`fvmutil.sync`)."""
    from fvmutil import tester

    tool = tester(drill_key)
    return [tool.pack("TESTER_DRILL", {**drill_values(c, list(a)), "Counter": i % 15})
            for i, (c, a) in enumerate(commands)], tool


def test_a_plant_without_the_drill_receiver_handles_no_0x500_frame():
    """Issue 23 item 5: ``--no-drill-receiver`` removes the receiver -- TESTER_DRILL is not in
    the bus filter, and an authentic drill that reaches the plant anyway (a bus without
    filters) is dropped unread: no ACK, no log line, no fault, only a count."""
    import structlog

    from plant_sim.process import receive_ids

    drill_id = 0x500
    assert drill_id in receive_ids() and drill_id not in receive_ids(drill_receiver=False)
    key = bytes(range(1, 17))
    frames, _tool = _authentic_drills(key, [("arm", []), ("actuator-loss", ["0.5"])] * 50)
    assert {m.arbitration_id for m in frames} == {drill_id}
    bus, cleanup = open_bus("virtual")
    listener, cleanup2 = open_bus("virtual")
    try:
        proc = _plant_process(bus, None, drill_receiver=False)
        while listener.recv(0) is not None:
            pass
        with structlog.testing.capture_logs() as logs:
            for m in frames:
                assert proc.receive(m, 0.0) is None
        assert proc.drill_frames_ignored == 100 and proc.drill_frames_refused == 0
        d = proc.loop.drills
        assert (d.accepted, d.refused, d.active, d.armed) == (0, 0, False, False)
        assert logs == []
        assert listener.recv(0.1) is None  # nothing answered
        # the same frames to a plant with the receiver (drills disabled, no drill key) are
        # seen: refused and logged
        seen = _plant_process(bus, None)
        with structlog.testing.capture_logs() as logs:
            for m in frames[:4]:
                seen.receive(m, 0.0)
        assert seen.drill_frames_refused == 4 and logs
    finally:
        cleanup2()
        cleanup()


def test_every_accepted_drill_is_in_the_audit_trail_with_its_key():
    """Who (the drill key's id, never the key), what (command, target, magnitude, answer),
    when (UTC, sample, freshness value): one JSON line per drill."""
    import datetime
    import io
    import json

    from turbojet_shared.keys import key_id

    key = bytes(range(1, 17))
    frames, tool = _authentic_drills(key, [("arm", []), ("actuator-loss", ["0.5"]),
                                           ("sensor-bias", ["T4", "0.02"]), ("clear", []),
                                           ("disarm", [])])
    bus, cleanup = open_bus("virtual")
    try:
        trail = io.StringIO()
        proc = _plant_process(bus, key, drill_audit=trail, drill_key_id=key_id(key))
        sync(proc.parser, tool)
        for m in frames:
            proc.receive(m, 0.0)
    finally:
        cleanup()
    recs = [json.loads(ln) for ln in trail.getvalue().splitlines()]
    assert [(r["command_name"], r["result"]) for r in recs] == [
        ("ARM", "ACCEPTED"), ("INJECT", "ACCEPTED"), ("INJECT", "REFUSED_NOT_ARMED"),
        ("CLEAR", "ACCEPTED"), ("DISARM", "ACCEPTED")]
    assert recs[1]["target_name"] == "actuator" and recs[1]["magnitude"] == 0.5
    assert recs[1]["command"] == 2 and recs[1]["target"] == 0  # the raw values too
    assert recs[2]["target_name"] == "T4" and "spent" in recs[2]["reason"]
    assert {r["key_id"] for r in recs} == {key_id(key)} and key.hex() not in trail.getvalue()
    assert len(key_id(key)) == 16 and key_id(key) != key_id(bytes(16))
    assert all(r["freshness"] > 0 and r["plant_session"] == proc.session for r in recs)
    assert datetime.datetime.fromisoformat(recs[0]["utc"]).tzinfo is not None


def test_the_no_drill_receiver_switch_excludes_drills():
    r = subprocess.run([PY, "-m", "plant_sim", "--bus", "virtual", "--no-drill-receiver",
                        "--drills"], cwd=REPO, capture_output=True, text=True, timeout=120,
                       check=False)
    assert r.returncode == 2 and "--no-drill-receiver excludes --drills" in r.stderr


def test_a_drill_whose_audit_line_cannot_be_written_is_refused_and_undone():
    """A full disk under --drill-audit: the drill is not run unaccounted for -- answered
    REFUSED_INVALID, the plant's drill state as before -- and the plant goes on."""

    class Full:
        def write(self, _text):
            raise OSError(28, "No space left on device")

        def flush(self):
            pass

    key = bytes(range(1, 17))
    frames, tool = _authentic_drills(key, [("arm", []), ("actuator-loss", ["0.5"])])
    bus, cleanup = open_bus("virtual")
    try:
        proc = _plant_process(bus, key, drill_audit=Full())
        sync(proc.parser, tool)
        for m in frames:
            proc.receive(m, 0.0)
        d = proc.loop.drills
        assert (d.armed, d.active, d.accepted, d.refused) == (False, False, 0, 2)
    finally:
        cleanup()


def test_a_flood_of_authentic_drills_is_capped_per_second():
    d = DrillState(enabled=True, max_per_s=5)
    results = [d.handle(1, 0, 0, 0.0, now=10.0 + i / 1000).result for i in range(20)]
    assert results.count(Result.ACCEPTED) == 5
    assert d.handle(4, 0, 0, 0.0, now=10.5).result is Result.ACCEPTED  # DISARM: never refused
    assert d.handle(1, 0, 0, 0.0, now=11.1).result is Result.ACCEPTED  # the next second
    with pytest.raises(ValueError):
        DrillState(arm_window_s=1e308)


def test_the_audit_trail_must_be_a_private_regular_file(tmp_path):
    import os

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    link = tmp_path / "link"
    link.symlink_to(tmp_path / "target")
    for path, words in ((fifo, "cannot be written"), (link, "cannot be written")):
        r = subprocess.run([PY, "-m", "plant_sim", "--bus", "virtual", "--drills",
                            "--drill-audit", str(path), "--duration", "0.05"], cwd=REPO,
                           capture_output=True, text=True, timeout=60, check=False)
        assert r.returncode == 2 and words in r.stderr, (path, r.stderr[-500:])
    loose = tmp_path / "audit.jsonl"
    loose.write_text("")
    loose.chmod(0o644)
    from plant_sim.__main__ import _open_audit

    with _open_audit(loose) as f:
        f.write("x\n")
    assert (loose.stat().st_mode & 0o777) == 0o600
