"""The CAN rig: plant and ECU processes on the loopback broker.

* the pure per-tick path (PlantLoop -> frames -> Parser -> EcuCore -> frames -> PlantLoop)
  gives exactly the offline simulator's columns;
* `turbojet run --mode lockstep` (both processes as subprocesses on the broker) gives the same
  metrics as `turbojet simulate`, bus.log is candump -l, and `turbojet report` reproduces them;
* realtime mode runs and reports timing (printed, never asserted: this host is shared);
* Ctrl-C stops everything, writes bus.log and leaves no child behind.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest
from rigutil import children

from ecu.config import EcuConfig
from ecu.core import EcuCore, design_model
from ecu.frames import SensorAssembler, step_frames
from plant_sim.process import PlantLoop
from turbojet.cli import main as cli
from turbojet.logdecode import decode_bus_log, scenario_from_columns
from turbojet.runs import offline_run
from turbojet_shared.bus import Sender
from turbojet_shared.model import TS
from turbojet_shared.scenario import load_scenario
from turbojet_shared.wire.codec import Parser

PY = sys.executable
REPO = Path(__file__).resolve().parents[1]
CANDUMP_L = re.compile(
    r"^\(\d+\.\d{6}\) [A-Za-z0-9]+ [0-9A-F]{3}(#([0-9A-F]{2}){0,8}|##[0-9A-F]([0-9A-F]{2}){0,64})$")

SHORT = """\
name = "rig-short"
description = "rig test: actuator loss and a P2 bias inside 8 s"
duration_s = 8.0
seed = 3

[reference]
rpm = [[0.0, 27000.0], [1.0, 28000.0]]

[[faults]]
target = "actuator"
kind = "loss"
onset_s = 2.5
magnitude = 0.5

[[faults]]
target = "P2"
kind = "bias"
onset_s = 5.0
magnitude = 0.02

[[faults]]
target = "actuator"
kind = "loss"
onset_s = 6.5
magnitude = 0.2
"""


@pytest.fixture(scope="module")
def short_scenario(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("scn") / "rig-short.toml"
    p.write_text(SHORT)
    return p


def _turbojet(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "turbojet", *args], cwd=REPO, capture_output=True,
                          check=False, text=True, timeout=timeout)


# --- the per-tick path without processes ---------------------------------------------------


def test_wire_path_equals_offline(short_scenario):
    """Plant loop and ECU core joined through real frames (pack -> parse) equal offline_run."""
    sc = load_scenario(short_scenario)
    sc = sc.model_copy(update={"duration_s": 3.0, "faults": sc.faults[:1]})
    cfg = EcuConfig()
    off = offline_run(sc, cfg, seed=sc.seed)
    loop = PlantLoop(sc, sc.seed)
    loop.start()
    core = EcuCore(design_model(cfg, TS), sc.reference, cfg)
    plant_tx, ecu_tx = Sender(None), Sender(None)
    ecu_rx, plant_rx, asm = Parser(), Parser(), SensorAssembler()
    n = sc.ticks
    got = {c: np.empty(n) for c in ("fuel_cmd", "rpm_true", "beta_true", "rpm_meas", "beta_hat")}
    for k in range(n):
        sset = None
        for name, values in loop.frames():
            f = ecu_rx.update(plant_tx.pack(name, values), k * TS)
            if name == "PLANT_TRUTH_RPM":
                got["rpm_true"][k] = f.signals["RpmTrue"]
            elif name == "PLANT_TRUTH_FAULT_A":
                got["beta_true"][k] = f.signals["BetaTrue"]
            sset = asm.add(f) or sset
        assert sset is not None and sset.tick == k
        got["rpm_meas"][k] = sset.y[0]
        u, st = core.step(sset.y, k * TS, sset.u_applied)  # the valve's fuel, from the wire
        frames = {name: plant_rx.update(ecu_tx.pack(name, v), k * TS)
                  for name, v in step_frames(k, u, st, 1)}
        got["fuel_cmd"][k] = frames["ECU_FUEL_CMD"].signals["FuelCmd"]
        got["beta_hat"][k] = frames["ECU_ACT_FD"].signals["BetaHat"]
        loop.step(got["fuel_cmd"][k])
    for c, v in got.items():
        np.testing.assert_array_equal(v, off[c], err_msg=c)


# --- lockstep over the broker --------------------------------------------------------------


@pytest.fixture(scope="module")
def lockstep_run(short_scenario, tmp_path_factory):
    out = tmp_path_factory.mktemp("lockstep")
    t0 = time.monotonic()
    proc = _turbojet("run", "--scenario", str(short_scenario), "--mode", "lockstep",
                     "--bus", "remote", "--out", str(out / "run"))
    wall = time.monotonic() - t0
    print(f"\nlockstep rig, {load_scenario(short_scenario).ticks} ticks: {wall:.1f} s wall "
          f"(incl. start-up and figures)")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out, json.loads(proc.stdout)


def test_lockstep_rig_metrics_equal_simulate(lockstep_run, short_scenario, capsys):
    out, _summary = lockstep_run
    assert cli(["simulate", "--scenario", str(short_scenario), "--out", str(out / "sim")]) == 0
    capsys.readouterr()
    sim = json.loads((out / "sim" / "metrics.json").read_text())
    rig = json.loads((out / "run" / "metrics.json").read_text())
    assert rig["faults"] == sim["faults"]
    assert rig["false_alarms"] == sim["false_alarms"]
    assert rig["false_alarm_events"] == sim["false_alarm_events"]
    assert rig["tracking"] == sim["tracking"]
    assert rig["ticks"] == sim["ticks"] == 800
    assert any(f["detected"] for f in rig["faults"])  # the run is not trivially empty
    for key in ("timing", "frames"):
        assert key in rig
    fr = rig["frames"]
    assert fr["crc_errors"] == fr["counter_errors"] == fr["lost"] == 0
    assert fr["ticks_missing_ecu"] == fr["ticks_missing_sensors"] == 0
    assert fr["per_message"]["ECU_FUEL_CMD"] == 800
    assert fr["per_message"]["PLANT_SENS_T4"] == 800
    ctl = rig["control"]  # one ECU: one session, locked at its first command, no alarm
    assert ctl["sessions"] == 1 and list(ctl["commands_by_tag"].values()) == [800]
    assert ctl["in_charge"] == int(next(iter(ctl["commands_by_tag"])))
    assert ctl["alarms"] == ctl["collisions"] == ctl["ignored_commands"] == 0
    assert ctl["handovers"] == [] and ctl["control_frames"] >= 1
    # from bus.log, apart from the plant's word: its one ECU drove every applied interval
    assert list(ctl["applied_by_tag"]) == list(ctl["commands_by_tag"])
    assert ctl["applied_switches"] == ctl["applied_unattributed"] == 0
    assert sum(ctl["applied_by_tag"].values()) >= 790
    print("lockstep timing:", json.dumps(rig["timing"]))
    for f in ("trace.csv", "response.png", "fd_actuator.png", "fd_P2.png", "ecu.log",
              "plant.log", "ecu-settings.json"):
        assert (out / "run" / f).exists(), f


def test_lockstep_rig_on_the_clm_equals_simulate(short_scenario, tmp_path, capsys):
    """The component-level plant and the envelope ECU as processes: the same numbers as
    offline, the protection block included (judged on the wire's true T4 and surge margin)."""
    args = ["--scenario", str(short_scenario), "--plant-model", "clm", "--plant-b-scale", "0.95"]
    proc = _turbojet("run", *args, "--mode", "lockstep", "--bus", "remote",
                     "--out", str(tmp_path / "run"))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert cli(["simulate", *args, "--out", str(tmp_path / "sim")]) == 0
    capsys.readouterr()
    sim = json.loads((tmp_path / "sim" / "metrics.json").read_text())
    rig = json.loads((tmp_path / "run" / "metrics.json").read_text())
    for key in ("faults", "false_alarms", "tracking", "protection", "health"):
        assert rig[key] == sim[key], key
    assert rig["protection"]["observed"]["surge_margin_min"] > 1.0
    assert any(f["detected"] for f in rig["faults"])
    cols = decode_bus_log(tmp_path / "run" / "bus.log").cols
    assert np.all(np.isfinite(cols["surge_margin"])) and np.all(np.isfinite(cols["limiter"]))
    # the component health reaches the tester on ECU_HEALTH, as the offline trace has it
    sim_trace = np.genfromtxt(tmp_path / "sim" / "trace.csv", delimiter=",", names=True)
    for c in ("health_etac", "health_flowc", "health_etat", "health_flowt", "degraded"):
        np.testing.assert_allclose(cols[c], sim_trace[c], atol=1e-4, err_msg=c)


def test_lockstep_trace_equals_offline_trace(lockstep_run, short_scenario):
    out, _ = lockstep_run
    cols = decode_bus_log(out / "run" / "bus.log").cols
    sc = load_scenario(short_scenario)
    off = offline_run(sc, EcuConfig(), seed=sc.seed)
    for c in ("rpm_ref", "fuel_cmd", "rpm_true", "rpm_meas", "t4_meas", "beta_true",
              "bias_true_P2", "beta_hat", "bias_hat_glr_P2", "bias_hat_pam_P2",
              "act_detected", "sens_detected", "isolated", "mode"):
        np.testing.assert_array_equal(cols[c], off[c], err_msg=c)


def test_bus_log_is_candump_format(lockstep_run):
    out, _ = lockstep_run
    log = out / "run" / "bus.log"
    lines = log.read_text().splitlines()
    assert len(lines) > 800 * 20
    bad = [ln for ln in lines if not CANDUMP_L.match(ln)]
    assert not bad, bad[:3]
    msgs = list(can.LogReader(str(log)))
    assert len(msgs) == len(lines)
    assert {m.arbitration_id for m in msgs} >= {0x110, 0x114, 0x200, 0x300, 0x3F0, 0x400, 0x700}


def test_report_reproduces_the_metrics(lockstep_run, short_scenario, capsys):
    out, _ = lockstep_run
    assert cli(["report", str(out / "run" / "bus.log"), "--scenario", str(short_scenario),
                "--out", str(out / "rep")]) == 0
    capsys.readouterr()
    a = json.loads((out / "run" / "metrics.json").read_text())
    b = json.loads((out / "rep" / "metrics.json").read_text())
    assert a.pop("recorder")["frames"] > 0  # what only the live recorder knows
    assert a == b


def test_report_without_scenario_reconstructs_faults(lockstep_run, capsys):
    out, _ = lockstep_run
    assert cli(["report", str(out / "run" / "bus.log"), "--out", str(out / "rep2")]) == 0
    capsys.readouterr()
    m = json.loads((out / "rep2" / "metrics.json").read_text())
    assert [(f["target"], f["onset_s"]) for f in m["faults"]] == [
        ("actuator", 2.5), ("P2", 5.0), ("actuator", 6.5)]
    assert m["scenario"] == "bus"
    cols = decode_bus_log(out / "run" / "bus.log").cols
    sc = scenario_from_columns(cols)
    assert sc.reference.rpm == [(0.0, 27000.0), (1.0, 28000.0)]


# --- realtime --------------------------------------------------------------------------------


def test_realtime_rig_runs_and_reports_timing(tmp_path):
    out = tmp_path / "rt"
    proc = _turbojet("run", "--scenario", "paper-actuator", "--mode", "realtime", "--bus",
                     "remote", "--duration", "3", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    m = json.loads((out / "metrics.json").read_text())
    t = m["timing"]
    print("\nrealtime timing (3 s on the broker):", json.dumps(t))
    for key in ("lateness_us", "latency_us", "compute_us", "apply_us"):
        assert set(t[key]) >= {"n", "p50", "p99", "p999", "max"}, key
        assert t[key]["n"] > 100, key
        assert 0 <= t[key]["p50"] <= t[key]["p99"] <= t[key]["p999"] <= t[key]["max"], key
    # every set was answered: the plant saw a command (in time or late) for all its intervals
    assert t["applied_intervals"] >= 250
    assert 0.0 <= t["applied_late_fraction"] <= 1.0
    assert t["overruns"] >= 0
    assert t["ticks_per_s"] > 0  # its value is a timing figure: printed above, never judged
    assert m["ticks"] > 250  # 300 samples; the ECU may miss a few at the edges
    assert m["frames"]["crc_errors"] == 0
    # the processes log their HdrHistograms at shutdown
    ecu_stop = [json.loads(x) for x in (out / "ecu.log").read_text().splitlines()
                if '"stopped"' in x][-1]
    plant_stop = [json.loads(x) for x in (out / "plant.log").read_text().splitlines()
                  if '"stopped"' in x][-1]
    assert ecu_stop["timing"]["compute_us"]["n"] == ecu_stop["steps"]
    assert plant_stop["timing"]["intervals"] == plant_stop["samples"] - 1


# --- Ctrl-C ----------------------------------------------------------------------------------


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _wait_for_plant(rig: subprocess.Popen, out: Path, on_poll=None, timeout: float = 90.0):
    """Until the rig's plant has logged ``started`` (the rig must stay up meanwhile)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if on_poll is not None:
            on_poll()
        plant_log = out / "plant.log"
        if plant_log.exists() and '"started"' in plant_log.read_text():
            return
        assert rig.poll() is None, rig.communicate()
        time.sleep(0.2)
    raise AssertionError(f"the plant did not start within {timeout:g} s")


def test_ctrl_c_stops_everything(tmp_path):
    out = tmp_path / "cc"
    rig = subprocess.Popen([PY, "-m", "turbojet", "run", "--scenario", "nominal", "--mode",
                            "realtime", "--bus", "remote", "--out", str(out)], cwd=REPO,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        kids: set[int] = set()
        _wait_for_plant(rig, out, lambda: kids.update(children(rig.pid)))  # 3 children
        time.sleep(3.0)
        kids |= set(children(rig.pid))
        assert len(kids) >= 3, kids  # broker, ECU, plant
        t0 = time.monotonic()
        rig.send_signal(signal.SIGINT)
        _stdout, stderr = rig.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if rig.poll() is None:
            rig.kill()
    print(f"\nCtrl-C: rig exited in {took:.1f} s (outputs included)")
    assert rig.returncode == 130, stderr
    assert "interrupted" in stderr
    assert took < 20
    assert (out / "bus.log").stat().st_size > 0
    assert all(CANDUMP_L.match(ln) for ln in (out / "bus.log").read_text().splitlines())
    left = [p for p in kids if _alive(p)]
    assert not left, left
    assert (out / "metrics.json").exists()  # outputs of the partial run
    plant_log = (out / "plant.log").read_text()
    assert '"stopped"' in plant_log and '"stopped"' in (out / "ecu.log").read_text()


def test_run_until_stopped_prints_its_bus_and_ends_cleanly_on_sigterm(tmp_path, capsys):
    """--duration 0 runs past the scenario until stopped; the bus address is printed at start
    (so `turbojet drill` can join); a drill is a fault in metrics.json, with its detection; a
    stop is the normal end: exit 0 and outputs."""
    out = tmp_path / "forever"
    rig = subprocess.Popen([PY, "-m", "turbojet", "run", "--scenario", "nominal", "--mode",
                            "realtime", "--bus", "remote", "--duration", "0", "--drills",
                            "--out", str(out)], cwd=REPO, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_plant(rig, out)
        time.sleep(1.0)
        spec = json.loads((out / "ecu-settings.json").read_text())["bus"]
        assert cli(["drill", "--bus", spec, "--key-dir", str(out), "arm"]) == 0
        assert cli(["drill", "--bus", spec, "--key-dir", str(out), "actuator-loss", "0.5"]) == 0
        capsys.readouterr()
        # the live dashboard of the running rig, one frame of it as text
        assert cli(["monitor", "--bus", spec, "--key-dir", str(out), "--snapshot",
                    "--seconds", "1.5"]) == 0
        live = capsys.readouterr().out
        assert "bus remote:ws://" in live and "drill active" in live and "actuator loss" in live
        time.sleep(1.0)
        rig.send_signal(signal.SIGTERM)
        stdout, stderr = rig.communicate(timeout=60)
    finally:
        if rig.poll() is None:
            rig.kill()
    assert rig.returncode == 0, stderr
    first = next((ln for ln in stderr.splitlines() if ln.startswith("turbojet run: bus ")), "")
    assert re.search(r"turbojet run: bus remote:ws://127\.0\.0\.1:\d+", first), stderr
    assert "turbojet drill --bus remote:ws://" in first and "--key-dir" in first
    m = json.loads((out / "metrics.json").read_text())
    assert m["ticks"] > 100 and m["timing"]["ticks_per_s"] > 0
    assert json.loads(stdout)["ticks"] == m["ticks"]
    # the drill is a fault of the run, with its detection (not a false alarm)
    drilled = [f for f in m["faults"] if f["target"] == "actuator"]
    assert len(drilled) == 1 and drilled[0]["magnitude"] == pytest.approx(0.5, abs=1e-4)
    assert drilled[0]["detected"] is True and m["false_alarms"] == 0


def test_run_refuses_a_duration_beyond_the_scenario(tmp_path, capsys):
    assert cli(["run", "--scenario", "nominal", "--duration", "40", "--bus", "remote",
                "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "beyond scenario 'nominal' (30 s)" in err and "--extend" in err


def test_rig_refuses_virtual_bus(tmp_path, capsys):
    assert cli(["run", "--scenario", "nominal", "--bus", "virtual", "--out",
                str(tmp_path / "v")]) == 2
    assert "one process only" in capsys.readouterr().err


def test_rig_bad_bus_spec(tmp_path, capsys):
    assert cli(["run", "--scenario", "nominal", "--bus", "udp_multicast", "--out",
                str(tmp_path / "v")]) == 2
    assert "udp_multicast" in capsys.readouterr().err


if os.environ.get("TURBOJET_RIG_SLOW") == "1":  # measurement aid, not part of the suite
    def test_lockstep_30s_paper_actuator(tmp_path):
        t0 = time.monotonic()
        proc = _turbojet("run", "--scenario", "paper-actuator", "--bus", "remote", "--out",
                         str(tmp_path / "pa"), timeout=600)
        assert proc.returncode == 0, proc.stderr
        print(f"\npaper-actuator lockstep (3000 ticks): {time.monotonic() - t0:.1f} s wall",
              json.loads(proc.stdout)["wall_s"])


def test_ecu_serves_a_restarted_plant():
    """A new Session in the plant's heartbeat -> fresh core; a Tick jump alone never resets
    the core: it is refused (stale), as are repeated Ticks."""
    from ecu.frames import SensorSet
    from ecu.process import EcuProcess
    from ecu.settings import load_settings
    from turbojet_shared.bus import open_bus
    from turbojet_shared.wire.codec import Packer

    bus, cleanup = open_bus("virtual")
    try:
        proc = EcuProcess(load_settings(None, bus="virtual", mode="realtime"), bus)
        y0 = proc.core.model.y0.copy()
        hb = Packer()

        def heartbeat(session: int) -> None:
            proc.receive(hb.pack("PLANT_HEARTBEAT", {"State": 1, "UptimeS": 0,
                                                     "DrillsEnabled": 0, "Session": session}),
                         0.0)

        heartbeat(7)
        for tick in range(10):
            assert proc.step(SensorSet(tick, y0.copy(), 0.0, 0.0), 0.0)
        assert not proc.step(SensorSet(9, y0.copy(), 0.0, 0.0), 0.0)  # repeated
        assert not proc.step(SensorSet(0, y0.copy(), 0.0, 0.0), 0.0)  # Tick back: refused
        assert not proc.step(SensorSet(40000, y0.copy(), 0.0, 0.0), 0.0)  # far jump
        assert proc.restarts == 0 and proc.last_k == 9 and proc.stale_sets == 3
        heartbeat(7)  # same session: nothing happens
        assert proc.restarts == 0
        heartbeat(8)  # the plant restarted
        assert proc.restarts == 1 and proc.last_k is None
        core = proc.core
        assert proc.step(SensorSet(0, y0.copy(), 0.0, 0.0), 0.0)  # Tick 0: a new run
        assert proc.last_k == 0 and proc.core.status.k == 0 and proc.core is not core
        assert proc.step(SensorSet(1, y0.copy(), 0.0, 0.0), 0.0)
        # a plant resuming the run (plant_sim --start-tick): its first Tick ahead of the last
        # step -- a gap to the same core, which re-synchronises and keeps its decisions
        core, resyncs = proc.core, proc.resyncs
        heartbeat(9)
        assert proc.restarts == 2 and proc.last_k is None
        assert proc.step(SensorSet(60, y0.copy(), 0.0, 0.0), 1.0)  # 1 s on: 59 ahead is fine
        assert proc.core is core and proc.last_k == 60 and proc.resyncs == resyncs + 1
        assert proc.step(SensorSet(61, y0.copy(), 0.0, 0.0), 1.0)
        # ... but not further ahead than the time since allows: a new run from Tick 0 after
        # the last one reached k = 40 000 is "ahead" modulo 65 536, and still a new run
        proc.last_k, proc.last_tick = 40000, 40000
        heartbeat(10)
        core = proc.core
        assert proc.step(SensorSet(0, y0.copy(), 0.0, 0.0), 3.0)
        assert proc.core is not core and proc.last_k == 0
    finally:
        cleanup()


def test_report_never_overwrites_a_runs_outputs(lockstep_run, capsys):
    """Default out is report/ beside the log; a folder holding outputs needs --force."""
    out, _ = lockstep_run
    run_dir = out / "run"
    before = (run_dir / "metrics.json").read_bytes()
    assert cli(["report", str(run_dir / "bus.log")]) == 0
    capsys.readouterr()
    assert (run_dir / "report" / "metrics.json").is_file()
    assert (run_dir / "metrics.json").read_bytes() == before  # the rig's own, untouched
    assert cli(["report", str(run_dir / "bus.log"), "--out", str(run_dir)]) == 2
    err = capsys.readouterr().err
    assert "already holds" in err and "metrics.json" in err and "--force" in err
    assert (run_dir / "metrics.json").read_bytes() == before
    assert cli(["report", str(run_dir / "bus.log"), "--out", str(run_dir / "report"),
                "--force"]) == 0


def test_a_runs_outputs_are_signed_and_an_edited_bus_log_fails_verify(lockstep_run, tmp_path,
                                                                        capsys):
    """Issue 23 item 6: the run signs its outputs (manifest.json, HMAC with record.key); an
    edited bus.log -- one frame dropped -- fails `report --verify`, named."""
    import shutil

    from turbojet.evidence import verify_run

    out, _ = lockstep_run
    run_dir = out / "run"
    v = verify_run(run_dir)
    assert v.ok and v.covered >= 4, v
    signed = json.loads((run_dir / "manifest.json").read_text())["files"]
    assert {"bus.log", "metrics.json", "trace.csv", "ecu.log", "plant.log"} <= set(signed)
    assert not {"secoc.key", "drill.key", "record.key"} & set(signed)
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)  # copy2: the keys stay 0600
    assert cli(["report", "--verify", str(copy)]) == 0
    lines = (copy / "bus.log").read_text().splitlines(keepends=True)
    (copy / "bus.log").write_text("".join(lines[:100] + lines[101:]))
    capsys.readouterr()
    assert cli(["report", "--verify", str(copy)]) == 1
    assert f"{copy / 'bus.log'}: changed since the run signed it" in capsys.readouterr().out


def test_a_lockstep_log_is_on_simulation_time(lockstep_run):
    """Issue 23 item 7: a lockstep run's bus.log carried compressed wall-clock time (median
    RPM frame spacing 7.6 ms); now sample k is stamped at the run's start + k x 10 ms."""
    out, _ = lockstep_run
    msgs = list(can.LogReader(str(out / "run" / "bus.log")))
    rpm = np.array([m.timestamp for m in msgs if m.arbitration_id == 0x110])
    spacing = np.diff(rpm)
    assert np.allclose(spacing, 0.01, atol=1e-4), (spacing.min(), spacing.max())
    assert np.all(np.diff([m.timestamp for m in msgs]) >= 0)  # never back


def test_replay_paces_a_lockstep_log_at_100_hz(lockstep_run):
    """A lockstep bus.log (wall-stamped at several hundred ticks/s) is scheduled by its Ticks:
    tick k at k x 10 ms, every frame in its recorded order."""
    from turbojet.commands.replay import schedule

    out, _ = lockstep_run
    msgs = list(can.LogReader(str(out / "run" / "bus.log")))
    plan = schedule(msgs)
    assert [m for _, m in plan] == msgs  # order kept
    offsets = np.array([o for o, _ in plan])
    assert np.all(np.diff(offsets) >= 0)
    # the replay takes the scenario's time, 800 ticks at 10 ms, whatever the recorded span
    assert offsets[-1] == pytest.approx(7.99, abs=0.02)
    # ... because it follows the Ticks, not the wall stamps: the same log with its stamps
    # squeezed to a tenth (a lockstep rig faster than real time) is scheduled the same
    t0 = msgs[0].timestamp
    for m in msgs:
        m.timestamp = t0 + (m.timestamp - t0) / 10.0
    assert [o for o, _ in schedule(msgs)] == pytest.approx(list(offsets), abs=1e-9)
    rpm = [o for o, m in plan if m.arbitration_id == 0x110]
    assert np.allclose(np.diff(rpm), 0.01)
    assert schedule(msgs, speed=2.0)[-1][0] == pytest.approx(offsets[-1] / 2)


def test_monitor_snapshot_of_a_recorded_run(lockstep_run, capsys):
    """turbojet monitor --replay LOG --snapshot: one plain-text frame of the dashboard with the
    run's state at its end (authenticated with the keys beside the log)."""
    out, _ = lockstep_run
    assert cli(["monitor", "--replay", str(out / "run" / "bus.log"), "--snapshot"]) == 0
    text = capsys.readouterr().out
    m = json.loads((out / "run" / "metrics.json").read_text())
    for words in ("engine", "ECU", "faults named / injected", "timing", "frames", "events",
                  "mode", "limiter", "sample->command", "actuator loss"):
        assert words in text, words
    assert f"Tick {m['ticks'] - 1}" in text
    assert "rejected by cause" in text and "none" in text  # a clean log: nothing refused
    assert "isolated ACTUATOR" in text  # the run's events, by sample time


def test_monitor_state_names_faults_and_times_frames():
    from turbojet.monitor import MonitorState, render_text

    st = MonitorState()
    st.add("PLANT_SENS_RPM", {"Tick": 700, "FailSafe": 0, "DrillActive": 1, "Rpm": 27900.0}, 7.0)
    st.add("ECU_STATUS", {"Mode": 0, "RpmRef": 28000.0, "Isolated": 0, "ActFaultDetected": 0,
                          "SensFaultDetected": 0, "SensorFdMethod": 0}, 7.0)
    st.add("ECU_STATUS", {"Mode": 2, "RpmRef": 28000.0, "Isolated": 3, "ActFaultDetected": 0,
                          "SensFaultDetected": 1, "SensorFdMethod": 0, "Controller": 2,
                          "FtcEnabled": 1}, 7.01)
    st.add("ECU_GLR_P2", {"BiasHat": 0.0198, "Stat": 50.0}, 7.01)
    st.add("PLANT_TRUTH_FAULT_A", {"BetaTrue": 0.0, "BiasRPM": 0.0, "BiasP2": 0.02}, 7.01)
    st.add("ECU_TIMING", {"LatenessUs": 80, "LatenessSat": 0, "LatencyUs": 1500,
                          "LatencySat": 0, "ComputeUs": 400, "ComputeSat": 0, "Overrun": 0}, 7.01)
    st.add("ECU_TIMING", {"LatenessUs": 65535, "LatenessSat": 1, "LatencyUs": 0,
                          "LatencySat": 0, "ComputeUs": 0, "ComputeSat": 0, "Overrun": 1}, 7.02)
    assert st.mode == "SENSOR_RECONSTRUCTED" and st.isolated == "P2"
    assert st.faults() == [("P2 bias (isolated)", "glr +0.0198", "+0.0200")]
    assert st.timing["ecu lateness"].count == 2 and st.timing["ECU compute"].count == 1
    assert st.saturated_fields == 1
    assert st.events[-1].endswith("isolated P2") and "7.00" in st.events[-1]
    assert st.health is None
    st.add("ECU_HEALTH", {"Degraded": 1, "HealthValid": 1, "EtaC": -0.0213, "FlowC": 0.0,
                          "EtaT": -0.011, "FlowT": 0.002}, 7.02)
    assert st.degraded and st.health["EtaC"] == -0.0213 and "DEGRADED" in st.events[-1]
    text = render_text(st, {"rx": 9, "accepted": 7, "rejected": {"mac": 2}}, "test")
    assert "P2 bias (isolated)" in text and "mac 2" in text and "drill active" in text
    assert "EtaC -2.13%" in text and "DEGRADED" in text
    assert "PI_REC" in text  # every controller named (pi-rec was sent as PI)
    ctl = {"Alarm": 0, "Collision": 0, "InCharge": 7, "Other": 0, "Refused": 0, "Handovers": 0}
    st.add("PLANT_CONTROL", ctl, 7.03)
    assert "valve obeys ECU tag 7" in render_text(st, {}, "test")
    st.add("PLANT_CONTROL", {**ctl, "Alarm": 1, "Other": 9}, 7.04)
    assert "SECOND CONTROLLER: ECU tag 9 refused, tag 7 in charge" in st.events[-1]
    assert "TWO CONTROLLERS" in render_text(st, {}, "test")
    st.add("PLANT_CONTROL", {**ctl, "InCharge": 9}, 7.5)
    assert "control handed over: ECU tag 7 -> 9" in st.events[-1]


def test_monitor_snapshot_never_crops(monkeypatch):
    """A loaded host's timing figures (seven digits), long counts and a long log path make the
    dashboard wider than --width: the plain-text snapshot is printed at its natural width, every
    label whole (no wrapped "actuator loss", no "sample-..."), whatever COLUMNS/LINES say."""
    from turbojet.monitor import MonitorState, render_text

    monkeypatch.setenv("COLUMNS", "80")
    monkeypatch.setenv("LINES", "3")
    st = MonitorState()
    st.add("PLANT_SENS_RPM", {"Tick": 799, "FailSafe": 1, "DrillActive": 1, "Rpm": 27900.0}, 8.0)
    st.add("PLANT_TRUTH_FAULT_A", {"BetaTrue": 0.2, "BiasRPM": 0.0, "BiasP2": 0.02}, 8.0)
    st.add("ECU_STATUS", {"Mode": 2, "RpmRef": 28000.0, "Isolated": 1, "ActFaultDetected": 1,
                          "SensFaultDetected": 1, "SensorFdMethod": 0}, 8.0)
    for h in st.timing.values():
        h.record_us(1.0)
        h.record_us(60_000_000.0)
    counts = {"rx": 123_456_789, "accepted": 123_456_000,
              "rejected": {"mac": 100_000, "freshness": 12_345, "counter": 999}}
    source = "replay /tmp/pytest-of-root/pytest-1234/lockstep0/run/a-long-folder-name/bus.log"
    for width in (40, 80, 110):
        text = render_text(st, counts, source, width)
        assert "\N{HORIZONTAL ELLIPSIS}" not in text
        for words in ("actuator loss (detected)", "P2 bias", "sample->command",
                      "command->apply", "ECU compute", "plant lateness", "rejected by cause",
                      "mac 100000, freshness 12345, counter 999", source, "isolated ACTUATOR"):
            assert words in text, (width, words)
        assert len(text.splitlines()) > 30  # every table, not a header and a border
    narrow = MonitorState()  # a frame that fits stays inside the width asked for
    assert max(len(line) for line in render_text(narrow, {}, "x", 110).splitlines()) <= 110


def test_run_writes_the_same_trace_columns_as_simulate(lockstep_run):
    from turbojet.trace import CSV_COLUMNS

    out, _ = lockstep_run
    header = (out / "run" / "trace.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == CSV_COLUMNS


def test_run_extends_a_scenario_only_when_told(short_scenario, tmp_path):
    """--duration beyond the scenario with --extend: the run goes on at the last reference
    (8 s scenario, 9 s run: 900 ticks, the same faults)."""
    proc = _turbojet("run", "--scenario", str(short_scenario), "--mode", "lockstep", "--bus",
                     "remote", "--duration", "9", "--extend", "--out", str(tmp_path / "x"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = json.loads((tmp_path / "x" / "metrics.json").read_text())
    assert m["ticks"] == 900
    assert [f["onset_s"] for f in m["faults"]] == [
        f.onset_s for f in load_scenario(short_scenario).faults]


def test_a_log_with_timestamps_that_are_no_time(lockstep_run, tmp_path, capsys):
    """Issue "Real time under faults" item 5: a log holding inf / NaN times (another tool's,
    edited by hand) is reported and replayed with those frames rejected, never a traceback.
    The run's own log is the recorder's: metrics.json says how many lines it wrote."""
    out, _ = lockstep_run
    run = out / "run"
    m = json.loads((run / "metrics.json").read_text())
    lines = (run / "bus.log").read_text().splitlines()
    assert m["recorder"]["frames"] == len(lines) and m["recorder"]["error_frames"] == 0
    for p in run.iterdir():  # the keys and settings beside the log
        if p.is_file() and p.name not in ("bus.log", "metrics.json", "trace.csv"):
            shutil.copy2(p, tmp_path / p.name)
    bad = {len(lines) // 3: "inf", len(lines) // 2: "nan", 2 * len(lines) // 3: "-inf"}
    for i, word in bad.items():
        lines[i] = f"({word}) " + lines[i].split(" ", 1)[1]
    (tmp_path / "bus.log").write_text("\n".join(lines) + "\n")
    assert cli(["report", str(tmp_path / "bus.log"), "--out", str(tmp_path / "rep")]) == 0
    r = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert r["frames"]["rejected"]["freshness"] == len(bad)
    assert r["ticks"] == m["ticks"]  # everything else decoded
    assert cli(["monitor", "--replay", str(tmp_path / "bus.log"), "--snapshot"]) == 0
    assert f"Tick {m['ticks'] - 1}" in capsys.readouterr().out


def test_the_rig_knows_what_its_recorder_missed(lockstep_run, tmp_path, monkeypatch):
    """Issue "Real time under faults" item 4: metrics.json ``recorder`` sets the samples the
    plant says it sent against the ones the recorder heard (authentic truth frames only), so a
    recorder that went blind is a non-zero exit, not a clean run over part of the log."""
    from turbojet.commands.run import _recorder_figures, _Watch
    from turbojet_shared.bus import CandumpLogWriter
    from turbojet_shared.wire.secoc import KeyRing

    out, _ = lockstep_run
    rec = json.loads((out / "run" / "metrics.json").read_text())["recorder"]
    assert rec["samples_sent"] == rec["samples_heard"] == load_scenario_ticks(out)
    assert rec["samples_missed"] == 0

    clock = [100.0]
    monkeypatch.setattr("turbojet.commands.run.time.monotonic", lambda: clock[0])
    keys = KeyRing(bytes(range(16)), bytes(range(16, 32)))
    watch = _Watch(keys)
    good, forged = Sender(None, keys=keys), Sender(None, keys=KeyRing(bytes(16), bytes(16)))
    ecu = Sender(None, keys=keys)
    watch.on_message_received(ecu.pack("ECU_HEARTBEAT", {"State": 1, "UptimeS": 0,
                                                         "Session": ecu.fvm.trip}))
    # the plant's first frame, its heartbeat: the recorder learns its trip from it
    watch.on_message_received(good.pack("PLANT_HEARTBEAT", {"State": 0, "UptimeS": 0,
                                                            "DrillsEnabled": 0,
                                                            "Session": good.fvm.trip}))
    clock[0] += 1.0  # a heartbeat, then the plant starting: no sample lost, no gap
    for k in range(30):
        clock[0] += 0.01 if k != 20 else 2.5  # the bus silent for 2.5 s after sample 19
        watch.on_message_received(good.pack("PLANT_TRUTH_RPM", {"Tick": k, "RpmTrue": 27000}))
        clock[0] += 0.5 if k == 10 else 0.0  # only forgeries for 0.5 s: a gap too
        watch.on_message_received(forged.pack("PLANT_TRUTH_RPM", {"Tick": k, "RpmTrue": 1}))
    assert watch.truth_frames == 30
    (tmp_path / "plant.log").write_text('{"event": "stopped", "samples": 100}\n')
    fig = _recorder_figures(CandumpLogWriter(tmp_path / "bus.log"), watch, tmp_path)
    assert (fig["samples_sent"], fig["samples_heard"], fig["samples_missed"]) == (100, 30, 70)
    assert (fig["gaps"], fig["longest_gap_s"]) == (2, 2.5)


def load_scenario_ticks(out: Path) -> int:
    return json.loads((out / "run" / "metrics.json").read_text())["ticks"]
