"""The timing issue's behaviour (never its numbers: those are printed by `turbojet bench`):
late commands are a known delay, the plant says what its valve applied, the ECU steps a set the
moment it is complete and answers with the valve's fuel, the watchdog keeps out of the sets'
way, and `turbojet bench` writes its figures."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ecu.config import EcuConfig
from ecu.core import EcuCore, design_model
from plant_sim.frames import CMD_AGE_NONE, Applied
from plant_sim.process import PlantLoop, PlantProcess
from turbojet_shared.model import TS
from turbojet_shared.realtime import Ratekeeper
from turbojet_shared.scenario import load_scenario
from turbojet_shared.wire.codec import Packer, Parser, frame_counts

PY = sys.executable
REPO = Path(__file__).resolve().parents[1]


def _closed_loop(late_fraction: float, use_applied: bool, seed: int = 3):
    """paper-actuator with the command of a random share of intervals arriving after the
    plant's deadline (the plant then applies the previous one over that interval)."""
    sc = load_scenario("paper-actuator")
    loop = PlantLoop(sc, sc.seed)
    sample = loop.start()
    cfg = EcuConfig()
    core = EcuCore(design_model(cfg, TS), sc.reference, cfg)
    rng = np.random.default_rng(seed)
    previous = sample.fuel_applied
    events, late = [], 0
    for k in range(sc.ticks):
        u, st = core.step(sample.y_meas, k * TS, sample.fuel_applied if use_applied else None)
        events += [(k, e, t) for e, t in st.events]
        is_late = rng.random() < late_fraction
        late += is_late
        applied = previous if is_late else u
        previous = u
        sample = loop.step(applied)
    return events, late, float(core.status.beta_hat)


def test_late_commands_are_a_known_delay_when_the_ecu_reads_the_valve():
    """40 % of commands late (the share one realtime run showed before the cycle was phased):
    with the applied fuel the ECU makes exactly the on-time run's decisions; assuming its own
    command it sees the delay as model error (spurious actuator transients)."""
    on_time, _, beta_on = _closed_loop(0.0, True)
    late_ok, n_late, beta_late = _closed_loop(0.4, True)
    late_blind, _, _ = _closed_loop(0.4, False)
    assert n_late > 1000
    assert late_ok == on_time  # same events at the same ticks
    assert [e for e in on_time if e[1] == "fault_detected"] == [(701, "fault_detected",
                                                                  "actuator")]
    assert beta_late == pytest.approx(beta_on, abs=0.02)
    holds_blind = sum(e[1] == "sensor_hold" for e in late_blind)
    holds_ok = sum(e[1] == "sensor_hold" for e in late_ok)
    assert holds_blind > 10 * holds_ok  # what the applied fuel takes away


def _plant_process(bus) -> PlantProcess:
    sc = load_scenario("nominal")
    return PlantProcess(PlantLoop(sc, sc.seed), bus=bus, mode="realtime")


def _applied(proc: PlantProcess) -> dict:
    name, values = proc.loop.frames(proc.stale, proc.fail_safe, proc.source, proc.cmd_age)[0]
    assert name == "PLANT_APPLIED"
    return values


def _cmd(tick: int, fuel: float = 101.0):
    return Parser().update(Packer().pack("ECU_FUEL_CMD", {"SessionTag": 1, "Tick": tick, "FuelCmd": fuel,
                                                          "CmdValid": 1, "FailSafe": 0}), 0.0)


def test_plant_reports_what_its_valve_applied():
    from turbojet_shared.bus import open_bus

    bus, cleanup = open_bus("virtual")
    try:
        _plant_reports(_plant_process(bus))
    finally:
        cleanup()


def _plant_reports(proc: PlantProcess) -> None:
    proc.loop.start()
    proc.publish(t_start=0.0)
    first = _applied(proc)  # sample 0: the trim, no command of the ECU's
    assert (first["Source"], first["CmdAge"]) == (Applied.HOLD, CMD_AGE_NONE)
    assert first["FuelApplied"] == proc.loop.core.u_trim
    # the command for sample 0 arrives 4 ms into the interval: applied in time
    assert proc._accept_cmd(_cmd(0, 101.0), 0.004)
    proc._interval(False)
    proc._step(proc.u)
    proc.publish(t_start=0.01)
    v = _applied(proc)
    assert (v["Tick"], v["Source"], v["CmdAge"], v["FuelApplied"]) == (1, Applied.COMMAND, 0,
                                                                        101.0)
    assert proc.h_apply.summary()["p50"] == pytest.approx(4000, rel=1e-3)
    # the command for sample 1 does not come: the older one drives [1, 2), one sample late
    proc._interval(False)
    proc._step(proc.u)
    proc.publish(t_start=0.02)
    v = _applied(proc)
    assert (v["Tick"], v["Source"], v["CmdAge"]) == (2, Applied.LATE, 1)
    # the late command for 1 arrives during [2, 3): its apply time is counted against its own
    # interval's start (beyond the period), and it does not count for interval 2
    assert proc._accept_cmd(_cmd(1, 102.0), 0.023)
    assert proc.h_apply.summary()["max"] == pytest.approx(13000, rel=1e-3)
    proc._interval(False)
    assert (proc.source, proc.cmd_age) == (Applied.LATE, 1)
    proc.stale = True
    proc._interval(False)
    assert proc.source is Applied.HOLD
    proc._interval(True)
    assert (proc.source, proc.cmd_age) == (Applied.FAIL_SAFE, CMD_AGE_NONE)
    t = proc.timing()
    assert t["intervals"] == 5 and t["late_intervals"] == 4
    assert t["applied_late_fraction"] == pytest.approx(0.8)


def test_ecu_steps_a_set_on_arrival_with_the_valves_fuel():
    """The set's last frame in -> the core steps with PLANT_APPLIED's fuel and the command
    for that Tick goes out at once (not at the ECU's next deadline)."""
    from ecu.process import EcuProcess
    from ecu.settings import load_settings
    from turbojet_shared.bus import open_bus

    bus, cleanup = open_bus("virtual")
    try:
        proc = EcuProcess(load_settings(None, bus="virtual", mode="realtime"), bus)
        sent = []
        send = proc.sender.send
        proc.sender.send = lambda name, values: (sent.append((name, dict(values))),
                                                 send(name, values))[1]
        seen = []
        orig = proc.core.step

        def spy(y, t, u_applied=None, commanded=True):
            seen.append(u_applied)
            return orig(y, t, u_applied, commanded=commanded)

        proc.core.step = spy
        sc = load_scenario("nominal")
        loop = PlantLoop(sc, sc.seed)
        loop.start()
        packer = Packer()
        for name, values in loop.frames(source=Applied.LATE, cmd_age=1):
            proc.receive(packer.pack(name, values), 0.0)
        assert len(proc._ready) == 1 and proc._ready[0].applied_source == Applied.LATE
        assert proc._step_ready(0.001, fresh_s=0.1)
        assert seen == [pytest.approx(loop.sample.fuel_applied, abs=1e-4)]
        assert proc.steps == 1 and proc.applied_late == 1
        # only the command is out; the status frames wait for the watchdog's wake-up
        names = [n for n, _ in sent if n != "ECU_HEARTBEAT"]
        assert names == ["ECU_FUEL_CMD"]
        assert sent[[n for n, _ in sent].index("ECU_FUEL_CMD")][1]["Tick"] == 0
        proc.flush()
        names = [n for n, _ in sent if n != "ECU_HEARTBEAT"]
        assert names[:3] == ["ECU_FUEL_CMD", "ECU_STATUS", "ECU_ACT_FD"]
        assert names[-1] == "ECU_TIMING" and len(names) == 16
        t = proc.timing()
        assert t["latency_us"]["n"] == 1 and t["compute_us"]["n"] == 1
    finally:
        cleanup()


def test_watchdog_rephase_keeps_the_grid_and_the_period():
    now = [100.0]
    rk = Ratekeeper(0.01, clock=lambda: now[0], sleep=lambda s: now.__setitem__(0, now[0] + s))
    rk.rephase(100.015)
    assert rk.deadline == pytest.approx(100.015)
    rk.keep_time()
    assert now[0] == pytest.approx(100.015) and rk.deadline == pytest.approx(100.025)
    rk.rephase(99.0)  # in the past: the first grid point ahead of the clock
    assert 100.015 < rk.deadline <= 100.025 and (rk.deadline - 99.0) / 0.01 == pytest.approx(
        round((rk.deadline - 99.0) / 0.01))


def test_ecu_watchdog_moves_away_from_the_sets():
    from ecu.process import EcuProcess
    from ecu.settings import load_settings
    from turbojet_shared.bus import open_bus

    bus, cleanup = open_bus("virtual")
    try:
        proc = EcuProcess(load_settings(None, bus="virtual", mode="realtime"), bus)
        now = [0.0]
        rk = Ratekeeper(0.01, clock=lambda: now[0],
                        sleep=lambda s: now.__setitem__(0, now[0] + s))  # deadline 0.010
        now[0] = 0.0095
        proc._phase(rk, 0.0095)  # a set 0.5 ms before the watchdog: moved half a period away
        assert rk.deadline == pytest.approx(0.0145) and proc.watchdog_phased == 1
        rk.keep_time()  # the watchdog wakes at 0.0145; its next deadline is 0.0245
        now[0] = 0.0195
        proc._phase(rk, 0.0195)  # the next set, 5 ms before the watchdog: left alone
        assert rk.deadline == pytest.approx(0.0245) and proc.watchdog_phased == 1
    finally:
        cleanup()


@pytest.mark.skipif(shutil.which("cyclictest") is None, reason="cyclictest (rt-tests) missing")
def test_bench_writes_its_figures(tmp_path):
    out = tmp_path / "bench"
    proc = subprocess.run([PY, "-m", "turbojet", "bench", "--out", str(out), "--seconds", "2",
                           "--ticks", "400", "--kf-steps", "2000"], cwd=REPO,
                          capture_output=True, text=True, timeout=900, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    b = json.loads((out / "bench.json").read_text())
    print("\nbench (2 s):", json.dumps({k: b[k] for k in ("lateness_us", "tick_compute_us",
                                                         "latency_us", "targets")}))
    ecu, ct = b["lateness_us"]["ecu"], b["lateness_us"]["cyclictest"]
    assert ecu["n"] > 100 and ecu["p50"] <= ecu["p99"] <= ecu["max"]
    assert ct["available"] and ct["n"] >= 150 and ct["p50"] <= ct["p99"] <= ct["max"]
    assert set(b["kf_step_us"]) >= {"ours", "filterpy"}
    if b["kf_step_us"]["filterpy"] is not None:  # the two filters compute the same estimate
        assert b["kf_step_us"]["max_state_difference"] < 1e-9
    assert b["latency_us"]["remote"]["n"] > 100
    assert set(b["targets"]) == {"ecu_lateness_p99_le_2x_cyclictest",
                                 "tick_compute_p99_le_300us", "kf_step_le_half_filterpy",
                                 "frame_to_command_p99_le_1ms"}
    for png in ("lateness_hist.png", "per_tick.png"):
        assert (out / png).stat().st_size > 10_000, png


def test_plant_applies_a_command_only_before_its_deadline():
    """Item 1 of "Real time under faults": a command is applied only while its Tick is at most
    ``cmd_deadline_periods`` (2) samples old and not older than the command in force; a later
    one and one for a sample not yet published are refused and counted late (the age
    unsaturated), and the valve holds, then fails safe, as when commands stop. A fail-safe
    request carries the ECU's last Tick, older by design: it is obeyed, never late. After a
    silence long enough for the old command's Tick to read as the future, a current
    command is applied again."""
    from turbojet_shared.bus import open_bus

    bus, cleanup = open_bus("virtual")
    try:
        proc = _plant_process(bus)
        proc.loop.start()
        proc.publish(t_start=0.0)
        for k in range(5):  # commands on time for samples 0..4
            assert proc._accept_cmd(_cmd(k, 100.0 + k), 0.01 * k + 0.004)
            proc._interval(False)
            proc._step(proc.u)
            proc.publish(t_start=0.01 * (k + 1))
        assert proc.loop.k == 5 and proc.u == 104.0 and proc.late_commands == 0
        assert proc.tick_age(4) == 1 and proc.tick_age(65535) == 6 and proc.tick_age(7) == -2
        assert not proc._accept_cmd(_cmd(2, 150.0), 0.055)  # 3 samples old
        assert not proc._accept_cmd(_cmd(3, 150.0), 0.056)  # older than the one in force (4)
        assert not proc._accept_cmd(_cmd(6, 150.0), 0.057)  # a sample not yet published
        fs = Parser().update(Packer().pack("ECU_FUEL_CMD", {"SessionTag": 1, "Tick": 1, "FuelCmd": 30.0,
                                                            "CmdValid": 0, "FailSafe": 1}), 0.0)
        assert not proc._accept_cmd(fs, 0.058) and proc.fail_safe_requested  # obeyed
        assert proc.u == 104.0 and proc.cmd_tick == 4 and proc.late_commands == 3
        assert proc.cmd_age_max == 3  # the oldest seen, in periods
        assert proc._accept_cmd(_cmd(5, 120.0), 0.059)  # its own sample: applied
        assert proc.u == 120.0
        proc._interval(False)
        proc._step(proc.u)
        proc.publish(t_start=0.06)
        # a delayed bus: only commands 3 samples old arrive -> nothing is applied, the
        # plant holds, and then fails safe on the command timeout, as with no commands
        assert proc.loop.k == 6 and not proc._accept_cmd(_cmd(3, 200.0), 0.065)
        assert frame_counts(proc.parser.stats(), late=proc.late_commands)["rejected"]["late"] == 4
        # no newer command: the one of 5 drives 6 and 7 late, then the valve only holds it
        for want in ((Applied.LATE, 1), (Applied.LATE, 2), (Applied.HOLD, 3)):
            proc._interval(False)
            assert (proc.source, proc.cmd_age) == want
            proc._step(proc.u)
            proc.publish(t_start=0.01 * proc.loop.k)
        proc.loop.k += 40_000  # 400 s later (no command since): Tick 5 now reads as future
        now_tick = proc.loop.k % 65536
        assert proc.tick_age(proc.cmd_tick) < 0
        assert proc._accept_cmd(_cmd(now_tick, 90.0), 400.0) and proc.u == 90.0
    finally:
        cleanup()
    from plant_sim.__main__ import build_parser
    from plant_sim.process import CMD_DEADLINE_PERIODS

    assert proc.cmd_deadline_periods == CMD_DEADLINE_PERIODS == 2  # the 1-2 periods
    parser = build_parser()
    assert parser.parse_args(["--scenario", "nominal"]).cmd_deadline_periods is None  # its own
    assert parser.parse_args(["--cmd-deadline-periods", "0"]).cmd_deadline_periods == 0


def test_ecu_steps_only_on_current_samples(monkeypatch):
    """Item 1: a sensor set whose samples the plant sent more than ``sample_deadline_periods``
    (3) periods ago by its authenticated clock is not stepped (counted late), however fresh
    its arrival; a current one is."""
    import ecu.process
    from ecu.frames import SensorSet
    from ecu.process import EcuProcess
    from ecu.settings import load_settings
    from turbojet_shared.bus import open_bus

    bus, cleanup = open_bus("virtual")
    try:
        proc = EcuProcess(load_settings(None, bus="virtual", mode="realtime"), bus)
        y0 = np.array(proc.core.model.y0, dtype=float)
        now_us = 1_800_000_000_000
        monkeypatch.setattr(ecu.process, "monotonic_us", lambda: now_us)
        old = SensorSet(10, y0.copy(), 0.0, 0.0, sent_us=now_us - 31_000)  # 3.1 periods ago
        current = SensorSet(11, y0.copy(), 0.0, 0.0, sent_us=now_us - 29_000)
        proc._ready = [old, current]
        assert proc._step_ready(0.0, fresh_s=0.1)
        assert proc.steps == 1 and proc.last_tick == 11 and proc.late_sets == 1
        assert proc.frames()["rejected"]["late"] == 6  # the set's six frames
    finally:
        cleanup()


def test_ecu_resynchronises_after_a_gap_and_when_it_joins_a_running_engine():
    """Item 2: the ECU process re-synchronises its core (EcuCore.resync) when a set comes
    ``resync_gap_periods`` (5) or more samples after the last one stepped, or when its first set
    is past Tick 0 (a restarted ECU joining a running engine); not on consecutive sets."""
    from ecu.frames import SensorSet
    from ecu.process import EcuProcess
    from ecu.settings import load_settings
    from turbojet_shared.bus import open_bus

    bus, cleanup = open_bus("virtual")
    try:
        proc = EcuProcess(load_settings(None, bus="virtual", mode="lockstep"), bus)
        y0 = np.array(proc.core.model.y0, dtype=float)
        for tick in (0, 1, 2, 6):  # 3 samples missed: no re-synchronisation
            assert proc.step(SensorSet(tick, y0.copy(), 0.0, 0.0, u_applied=100.0), 0.0)
        assert proc.resyncs == 0 and not proc.core.settling
        assert proc.step(SensorSet(12, y0.copy(), 0.0, 0.0, u_applied=100.0), 0.0)  # 5 missed
        assert proc.resyncs == 1 and proc.core.settling
        assert "resync" in [e for e, _ in proc.core.status.events]
        joined = EcuProcess(load_settings(None, bus="virtual", mode="lockstep"), bus)
        assert joined.step(SensorSet(900, y0.copy(), 0.0, 0.0, u_applied=100.0), 0.0)
        assert joined.resyncs == 1
    finally:
        cleanup()
