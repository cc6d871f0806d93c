"""The ECU's non-volatile memory (ecu/nvm.py): a restarted ECU resumes with the core its
predecessor saved -- signed with the bus key, of the same design, in the same plant session."""

from __future__ import annotations

import pickle

import pytest

from ecu import nvm
from ecu.config import EcuConfig
from ecu.core import EcuCore, design_model
from plant_sim.process import PlantLoop
from turbojet_shared.model import TS
from turbojet_shared.scenario import load_scenario
from turbojet_shared.wire.secoc import KeyRing

KEY, OTHER = bytes(range(16)), bytes(range(1, 17))


def _stepped_core(ticks: int = 900, scenario: str = "paper-actuator"):
    """A paper core that has seen the scenario's first ``ticks`` (the 50 % loss at 7 s)."""
    sc = load_scenario(scenario)
    cfg = EcuConfig()
    core = EcuCore(design_model(cfg, TS), sc.reference, cfg)
    loop = PlantLoop(sc, 1)
    loop.start()
    for k in range(ticks):
        s = loop.sample
        u, _ = core.step(s.y_meas.copy(), k * TS, float(s.fuel_applied))
        loop.step(u)
    return core, loop


def test_a_record_round_trips_and_the_restored_core_runs_on_identically(tmp_path):
    core, loop = _stepped_core()
    assert core.supervisor.out.act_detected  # the loss is confirmed: what must survive
    path = tmp_path / "ecu-state.nvm"
    size = nvm.save(path, KeyRing(KEY), nvm.Record(core, 0x1234, 899, 1.0e9))
    assert path.stat().st_size == size and size > 10_000
    rec = nvm.load(path, KeyRing(KEY))
    assert (rec.plant_session, rec.last_k, rec.saved_unix) == (0x1234, 899, 1.0e9)
    assert nvm.design_mismatch(rec.core, core) is None
    twin = pickle.loads(pickle.dumps(loop))
    for k in range(900, 1000):
        s, s2 = loop.sample, twin.sample
        u, _ = core.step(s.y_meas.copy(), k * TS, float(s.fuel_applied))
        u2, st2 = rec.core.step(s2.y_meas.copy(), k * TS, float(s2.fuel_applied))
        assert u2 == u
        loop.step(u)
        twin.step(u2)
    assert st2.act_detected


def test_a_record_is_refused_unless_signed_with_this_bus_key(tmp_path):
    core, _ = _stepped_core(50)
    path = tmp_path / "ecu-state.nvm"
    nvm.save(path, KeyRing(KEY), nvm.Record(core, 1, 49, 0.0))
    with pytest.raises(nvm.NvmError, match="does not verify"):
        nvm.load(path, KeyRing(OTHER))
    raw = bytearray(path.read_bytes())
    raw[-100] ^= 0x01  # one bit of the pickle
    path.write_bytes(bytes(raw))
    with pytest.raises(nvm.NvmError, match="does not verify"):
        nvm.load(path, KeyRing(KEY))
    path.write_bytes(b"not a record at all")
    with pytest.raises(nvm.NvmError, match="not an ECU memory record"):
        nvm.load(path, KeyRing(KEY))
    with pytest.raises(nvm.NvmError, match="cannot read"):
        nvm.load(tmp_path / "missing.nvm", KeyRing(KEY))
    with pytest.raises(nvm.NvmError, match="no bus key"):
        nvm.save(path, KeyRing(None), nvm.Record(core, 1, 49, 0.0))
    # a failed save leaves the previous record, and no temporary file behind
    nvm.save(path, KeyRing(KEY), nvm.Record(core, 2, 49, 0.0))
    with pytest.raises(nvm.NvmError, match="cannot be saved"):
        nvm.save(path, KeyRing(KEY), nvm.Record(core, (lambda: 3), 49, 0.0))  # unpicklable
    with pytest.raises(OSError):  # a folder that is not there: the file system's error
        nvm.save(tmp_path / "gone" / "x.nvm", KeyRing(KEY), nvm.Record(core, 2, 49, 0.0))
    assert nvm.load(path, KeyRing(KEY)).plant_session == 2
    assert [p.name for p in tmp_path.iterdir()] == ["ecu-state.nvm"]
    # a record pickled by other ECU code is refused before it is used
    import ecu.nvm as mod

    code, mod.CODE_ID = mod.CODE_ID, "0" * 16
    try:
        nvm.save(path, KeyRing(KEY), nvm.Record(core, 2, 49, 0.0))
    finally:
        mod.CODE_ID = code
    with pytest.raises(nvm.NvmError, match="another version of the ECU code"):
        nvm.load(path, KeyRing(KEY))


def test_a_core_of_another_design_is_named():
    core, _ = _stepped_core(10)
    sc = load_scenario("paper-actuator")
    pi = EcuConfig(controller="pi")
    other = EcuCore(design_model(pi, TS), sc.reference, pi)
    assert nvm.design_mismatch(core, other) == "another configuration"
    from turbojet_shared.scenario import Reference

    other = EcuCore(core.model, Reference(rpm=[[0.0, 27000.0], [5.0, 26000.0]]), core.config)
    assert nvm.design_mismatch(core, other) == "another reference schedule"


def _process(path, keys=KEY):
    from ecu.process import EcuProcess
    from ecu.settings import load_settings
    from turbojet_shared.bus import open_bus

    bus, cleanup = open_bus("virtual")
    proc = EcuProcess(load_settings(None, bus="virtual", mode="realtime",
                                    scenario="paper-actuator", state_file=path),
                      bus, keys=KeyRing(keys))
    return proc, cleanup


_PLANTS: dict[int, object] = {}  # session -> the plant process of that run (its trip)


def _heartbeat(proc, session: int) -> None:
    """An authentic PLANT_HEARTBEAT of the plant run ``session`` (its trip), the ECU
    synchronised with that run first (its challenge, the plant's answer)."""
    from fvmutil import sync

    from turbojet_shared.bus import Sender

    plant = _PLANTS.setdefault(session, Sender(None, keys=KeyRing(KEY, node="PLANT"),
                                               trip=session))
    if plant.fvm.trip not in proc.parser.fvm.trips["PLANT"]:
        sync(proc.parser, plant)
    proc.receive(plant.pack("PLANT_HEARTBEAT", {"State": 1, "UptimeS": 0,
                                                "DrillsEnabled": 0, "Session": session}),
                 0.0)


def test_a_restarted_ecu_resumes_with_its_predecessors_core_in_the_same_plant_session(
        tmp_path):
    """The process shell: saves while in charge; a new process applies the record at once
    (it must command at once; the plant's heartbeat comes once a second), the heartbeat of
    the same session confirms it, of another one replaces it by a fresh core; a standby, or
    an ECU the plant has not yet said it obeys, never saves; a stale record is refused."""
    import time

    from ecu.frames import SensorSet

    path = tmp_path / "ecu-state.nvm"
    core, loop = _stepped_core(900)
    first, cleanup = _process(path)
    try:
        first.core = core  # as if it had run the first 9 s
        _heartbeat(first, 7)
        s = loop.sample
        assert first.step(SensorSet(900, s.y_meas.copy(), float(s.fuel_applied), 0.0), 0.0)
        first.nvm_tick(1e9)
        assert first.nvm_saves == 0  # not told it is in charge yet (PLANT_CONTROL)
        first.in_charge = True
        first.nvm_tick(2e9)
        assert first.nvm_saves == 1 and path.exists()
        first.nvm_tick(3e9)  # no new step since: nothing written
        assert first.nvm_saves == 1
    finally:
        cleanup()
    second, cleanup = _process(path)
    try:
        assert second.nvm_restored["saved_k"] == 900  # applied at once ...
        assert second.core.supervisor.out.act_detected  # ... the confirmed loss stands
        second.in_charge = True
        second.nvm_tick(1e9)  # not confirmed by the plant yet: not overwritten
        assert second.nvm_saves == 0
        _heartbeat(second, 7)  # the same plant session: confirmed
        assert second.core.supervisor.out.act_detected and second._nvm_check is None
        resyncs = second.resyncs
        loop.step(218.0)
        s = loop.sample
        assert second.step(SensorSet(960, s.y_meas.copy(), float(s.fuel_applied), 0.0), 0.0)
        assert second.resyncs == resyncs + 1  # joined: re-synchronised with the engine
    finally:
        cleanup()
    third, cleanup = _process(path)
    try:
        s = loop.sample
        assert third.step(SensorSet(961, s.y_meas.copy(), float(s.fuel_applied), 0.0), 0.0)
        _heartbeat(third, 8)  # another plant session: another run -- a fresh core
        assert not third.core.supervisor.out.act_detected and third.nvm_restored is None
        third.in_charge = False  # a standby keeps no memory
        third.nvm_tick(1e9)
        assert third.nvm_saves == 0
        assert nvm.load(path, KeyRing(KEY)).last_k == 900  # the record untouched
    finally:
        cleanup()
    fourth, cleanup = _process(path, keys=OTHER)  # another key: refused at load
    try:
        assert fourth.nvm_restored is None
    finally:
        cleanup()
    # a run past the Tick's wrap (k > 65 535): the restored core goes on at its run's k
    nvm.save(path, KeyRing(KEY), nvm.Record(core, 7, 70_000, time.time()))
    sixth, cleanup = _process(path)
    try:
        _heartbeat(sixth, 7)
        s = loop.sample
        assert sixth.step(SensorSet(70_010 % 65_536, s.y_meas.copy(), float(s.fuel_applied),
                                    0.0), 0.0)
        assert sixth.last_k == 70_010
    finally:
        cleanup()
    nvm.save(path, KeyRing(KEY), nvm.Record(core, 7, 900, time.time() - 100.0))
    fifth, cleanup = _process(path)  # saved 100 s ago: an engine that has moved on
    try:
        assert fifth.nvm_restored is None
        with pytest.raises(nvm.NvmError, match="saved 100"):
            nvm.load(path, KeyRing(KEY), max_age_s=30.0)
    finally:
        cleanup()


def test_memory_takes_the_false_alarms_out_of_a_restart_on_a_worn_engine():
    """benchmarks/gap_recovery.py, one generated run (CLM, wear and lags): a fresh core that
    joins the engine learns the health of one point and raises false alarms at the next
    reference step; the core from memory does not."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from gap_recovery import recovery, run_gap

    from plant_sim.build import PlantOptions

    plant = PlantOptions(model="clm")
    fresh = run_gap(2001, "mixed", 30.0, plant, True)
    kept = run_gap(2001, "mixed", 30.0, plant, True, memory=True)
    assert fresh["kind"] == kept["kind"] == "restart"
    assert [k for k in fresh["alarms"] if k >= fresh["g1"]]  # what memory is for
    assert not [k for k in kept["alarms"] if k >= kept["g1"]]
    assert not kept["failed"]
    back = recovery(kept, run_gap(2001, "mixed", 30.0, plant, True, gap=False))
    assert back["back_s"] <= 3.0 and back["over"] < 1000  # the gap's own run-down undone
