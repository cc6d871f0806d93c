"""Issue 11 under faults: plausibility, the core with arbitrary numbers, the fail-safe when the
ECU dies, a dead broker, drills' arm window, and one-line errors for bad input."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rigutil import run_killing

from ecu.config import EcuConfig
from ecu.core import EcuCore, design_model
from ecu.plausibility import PlausibilityChecker
from ecu.status import Mode
from plant_sim.frames import DrillState, Result
from turbojet_shared.bus import open_bus, start_broker
from turbojet_shared.model import TS
from turbojet_shared.scenario import load_scenario
from turbojet_shared.wire.codec import Parser
from turbojet_shared.wire.secoc import KeyRing

PY = sys.executable
REPO = Path(__file__).resolve().parents[1]
Y0 = np.array([27000.0, 3365.0, 167.0, 1643.0, 743.0])


# --- plausibility --------------------------------------------------------------------------


def test_plausibility_range_and_rate():
    pc = PlausibilityChecker()
    assert np.array_equal(pc.check(Y0, 0), Y0)
    y = Y0.copy()
    y[0] = 61000.0  # outside the DBC range
    y[2] = 167.0 + 1000.0  # T2 1167 degC: beyond the DBC's 700
    y[3] = 1643.0 + 3300.0  # P4 +3300 hPa in 10 ms: in range, a rate violation
    out = pc.check(y, 1)
    assert np.isnan(out[[0, 2, 3]]).all() and np.array_equal(out[[1, 4]], Y0[[1, 4]])
    assert pc.range_drops.tolist() == [1, 0, 1, 0, 0] and pc.rate_drops.tolist() == [0, 0, 0, 1, 0]
    # the reference stays the last accepted value: the next genuine sample passes
    assert np.array_equal(pc.check(Y0 + 1.0, 2), Y0 + 1.0)
    # a bias fault of 0.3 of nominal as a step passes (the FD must see it)
    assert not np.isnan(pc.check((Y0 + 1.0) * 1.3, 3)).any()
    assert pc.drops == 3


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=5, max_size=5),
       st.integers(0, 10**6))
def test_plausibility_returns_the_sample_or_nan(values, k):
    pc = PlausibilityChecker()
    y = np.array(values)
    out = pc.check(y, k)
    assert all(math.isnan(o) or o == v for o, v in zip(out, y))
    assert all(math.isnan(o) or (pc.lo[i] <= o <= pc.hi[i]) for i, o in enumerate(out))


# --- the core with arbitrary numbers ------------------------------------------------------

_CFG = EcuConfig()
_MODEL = design_model(_CFG, TS)
_REF = load_scenario("nominal").reference


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                                   st.floats(-1e6, 1e6)), min_size=5, max_size=5),
                min_size=1, max_size=40),
       st.floats(-1e3, 1e6, allow_nan=False))
def test_core_fuel_command_always_finite_and_within_limits(rows, t0):
    """Arbitrary measurements (NaN, inf, huge, negative) and times: the command is finite and
    inside the fuel limits at every step."""
    core = EcuCore(_MODEL, _REF, _CFG)
    fuel = _MODEL.fuel
    for i, row in enumerate(rows):
        u, _st = core.step(np.array(row, dtype=float), t0 + i * TS)
        assert math.isfinite(u) and fuel.min <= u <= fuel.max, (i, row, u)


def test_process_hands_dropped_samples_to_the_core_which_fails_the_sensor():
    from ecu.frames import SensorSet
    from ecu.process import EcuProcess
    from ecu.settings import load_settings

    bus, cleanup = open_bus("virtual")
    try:
        proc = EcuProcess(load_settings(None, bus="virtual", mode="lockstep"), bus)
        for k in range(5):
            assert proc.step(SensorSet(k, Y0.copy(), 0.0, 0.0), 0.0)
        wild = Y0.copy()
        wild[0] = 59000.0  # in range, impossible in 10 ms: dropped, NaN to the core
        for k in range(5, 16):
            assert proc.step(SensorSet(k, wild.copy(), 0.0, 0.0), 0.0)
        assert proc.core.failure.failed[0] and proc.core.status.mode == Mode.SENSOR_FAILED
        assert proc.plausibility.drops == 11 and proc.frames()["rejected"]["range"] == 11
        three = Y0.copy()
        three[:3] = [59000.0, 9000.0, 600.0]  # more dropped than the model can stand in for
        assert not proc.step(SensorSet(16, three, 0.0, 0.0), 0.0)
        assert proc.unusable == 1
    finally:
        cleanup()


# --- drills --------------------------------------------------------------------------------


def test_drill_arm_window_and_counts():
    d = DrillState(enabled=True, arm_window_s=5.0)
    assert d.handle(1, 0, 0, 0.0, now=100.0).result is Result.ACCEPTED
    assert d.handle(2, 0, 0, 0.5, now=104.0).result is Result.ACCEPTED
    res = d.handle(2, 0, 0, 0.4, now=106.0)
    assert res.result is Result.REFUSED_NOT_ARMED and "expired" in res.reason
    assert d.handle(2, 0, 0, 2.0, now=106.5).result is Result.REFUSED_NOT_ARMED
    assert d.handle(1, 0, 0, 0.0, now=107.0).result is Result.ACCEPTED
    assert d.handle(2, 0, 0, 2.0, now=107.5).result is Result.REFUSED_INVALID  # magnitude
    assert (d.accepted, d.refused) == (3, 3)


# --- the ECU dies: the plant's fail-safe, the rig reports ---------------------------------


def _keyring(out: Path) -> KeyRing:
    from turbojet_shared.keys import read_key_file

    return KeyRing(read_key_file(out / "secoc.key"), read_key_file(out / "drill.key"))


def test_ecu_killed_plant_runs_its_fail_safe_and_the_rig_reports_it(tmp_path):
    out = tmp_path / "kill"
    rc, stdout, stderr = run_killing(
        [PY, "-m", "turbojet", "run", "--scenario", "nominal", "--mode", "realtime", "--bus",
         "remote", "--duration", "20", "--out", str(out)], out, 2.0, REPO, timeout=120)
    assert rc == 1, stderr
    assert "the ECU died (exit code -9)" in stderr and "fail-safe" in stderr
    assert "Traceback" not in stderr
    plant_log = [json.loads(ln) for ln in (out / "plant.log").read_text().splitlines()
                 if ln.startswith("{")]
    events = [e["event"] for e in plant_log]
    assert "fail_safe" in events and "fail_safe_idle" in events
    # on the bus: the last fuel command, then sensor frames flagged FailSafe = 1 within 0.2 s
    # of plant time (counted in samples: 20 ticks; the plant's own setting is 10)
    # (the first FailSafe after the ECU's last command: a loaded host can also make the plant
    # wait > 0.1 s for a command at start-up, and then it rightly goes fail-safe for a tick)
    parser = Parser(keys=_keyring(out))
    last_cmd_tick = None
    fs_ticks = []
    for msg in can.LogReader(str(out / "bus.log")):
        f = parser.update(msg, msg.timestamp)
        if f is None:
            continue
        if f.name == "ECU_FUEL_CMD":
            last_cmd_tick = int(f.signals["Tick"])
        elif f.name == "PLANT_SENS_RPM" and f.signals["FailSafe"]:
            fs_ticks.append(int(f.signals["Tick"]))
    assert last_cmd_tick is not None
    first_fs_tick = next((t for t in fs_ticks if t > last_cmd_tick), None)
    assert first_fs_tick is not None, (last_cmd_tick, fs_ticks[:5])
    print(f"\nECU killed: last command answered Tick {last_cmd_tick}, FailSafe from Tick "
          f"{first_fs_tick}")
    assert 0 < first_fs_tick - last_cmd_tick <= 20
    assert json.loads(stdout)["ticks"] > 0  # the partial run's outputs


# --- a dead broker -------------------------------------------------------------------------


def test_dead_broker_ends_both_processes_with_one_line_and_exit_4(tmp_path):
    broker = start_broker()
    procs = {}
    try:
        procs["plant"] = subprocess.Popen(
            [PY, "-m", "plant_sim", "--bus", broker.spec, "--mode", "realtime", "--duration",
             "0"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        procs["ecu"] = subprocess.Popen(
            [PY, "-m", "ecu", "--bus", broker.spec, "--mode", "realtime"], cwd=REPO,
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        bus, cleanup = open_bus(broker.spec, receive=[0x300])
        try:  # until the ECU steps
            deadline = time.monotonic() + 90
            while bus.recv(0.5) is None:
                assert time.monotonic() < deadline, "no ECU_STATUS"
                assert all(p.poll() is None for p in procs.values())
        finally:
            cleanup()
        broker.proc.kill()
        broker.proc.wait()
        errs = {n: p.communicate(timeout=30)[1] for n, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        broker.stop()
    for name, p in procs.items():
        err = errs[name]
        assert p.returncode == 4, (name, err[-2000:])
        assert "Traceback" not in err, (name, err[-2000:])
        lines = [ln for ln in err.splitlines() if not ln.startswith("{")]
        assert len(lines) == 1 and "lost the bus" in lines[0], (name, lines)
        assert '"bus_lost"' in err


# --- one line for bad input ----------------------------------------------------------------


def _dbc_with_fuel_range(tmp_path: Path, hi: str) -> Path:
    text = (REPO / "dbc" / "turbojet.dbc").read_text()
    p = tmp_path / "fuel.dbc"
    p.write_text(text.replace('SG_ FuelCmd : 32|24@1+ (0.0001,0) [30|250]',
                              f'SG_ FuelCmd : 32|24@1+ (0.0001,0) [30|{hi}]'))
    return p


@pytest.mark.parametrize("case", [
    "ecu-model-path-empty", "ecu-duration-1e400", "ecu-env-misspelled", "ecu-bus-notaport",
    "ecu-bad-key-file", "ecu-key-0666", "ecu-key-env-empty", "ecu-key-fifo", "plant-key-0644",
    "plant-key-env-empty", "plant-key-fifo", "plant-key-dev-zero", "plant-credentials-without-key",
    "plant-duration-nan", "plant-duration-inf", "plant-stale-negative",
    "plant-deadline-negative", "plant-quiet-zero",
    "plant-lockstep-timeout-negative", "plant-bus-space", "plant-env-unknown",
    "plant-dbc-missing", "plant-dbc-truncated", "plant-dbc-fuel-range", "ecu-dbc-fuel-range",
    "run-bus-notaport", "run-lockstep-timeout-negative", "run-dbc-fuel-range",
])
def test_bad_input_is_one_line_naming_the_field(case, tmp_path):
    env_extra: dict[str, str] = {}
    cfg = tmp_path / "ecu.toml"
    words: str
    if case == "ecu-model-path-empty":
        cfg.write_text('[core]\nmodel_path = ""\n')
        argv, words = [PY, "-m", "ecu", "--config", str(cfg), "--bus", "virtual"], "model_path"
    elif case == "ecu-duration-1e400":
        cfg.write_text("duration_s = 1e400\n")
        argv, words = [PY, "-m", "ecu", "--config", str(cfg)], "duration_s"
    elif case == "ecu-env-misspelled":
        env_extra = {"TURBOJET_ECU_STALE_PERIOD": "3"}
        argv, words = [PY, "-m", "ecu", "--bus", "virtual"], "TURBOJET_ECU_STALE_PERIOD"
    elif case == "ecu-bus-notaport":
        argv, words = [PY, "-m", "ecu", "--bus", "remote:ws://127.0.0.1:notaport"], "bus"
    elif case == "ecu-bad-key-file":
        (tmp_path / "k").write_text("xyz\n")
        (tmp_path / "k").chmod(0o600)
        argv = [PY, "-m", "ecu", "--bus", "virtual", "--key-file", str(tmp_path / "k")]
        words = "32 hex digits"
    elif "-key-" in case or case.endswith("without-key"):
        # fail closed (turbojet_shared/keys.py): each refused before the process touches a bus
        prog, what = case.split("-", 1)
        argv = [PY, "-m", {"ecu": "ecu", "plant": "plant_sim"}[prog], "--bus", "virtual"]
        key = tmp_path / "k"
        if what in ("key-0666", "key-0644"):
            key.write_text("00" * 16 + "\n")
            key.chmod(int(what[-4:], 8))
            env_extra, words = {"TURBOJET_KEY_FILE": str(key)}, "accessible to group or others"
        elif what == "key-env-empty":
            env_extra, words = {"TURBOJET_KEY_FILE": ""}, "$TURBOJET_KEY_FILE is set but empty"
        elif what == "key-fifo":
            os.mkfifo(key, 0o600)
            env_extra, words = {"TURBOJET_KEY_FILE": str(key)}, "is a FIFO"
        elif what == "key-dev-zero":
            env_extra, words = {"TURBOJET_KEY_FILE": "/dev/zero"}, "is a character device"
        else:
            (tmp_path / "creds").mkdir()
            env_extra = {"CREDENTIALS_DIRECTORY": str(tmp_path / "creds")}
            words = "holds no turbojet-secoc.key"
    elif case.startswith("plant-duration-"):
        argv, words = [PY, "-m", "plant_sim", "--duration", case.rsplit("-", 1)[1]], "--duration"
    elif case == "plant-stale-negative":
        argv, words = [PY, "-m", "plant_sim", "--stale-periods", "-1"], "--stale-periods"
    elif case == "plant-deadline-negative":
        argv = [PY, "-m", "plant_sim", "--cmd-deadline-periods", "-1"]
        words = "--cmd-deadline-periods"
    elif case == "plant-quiet-zero":
        argv, words = [PY, "-m", "plant_sim", "--bus-quiet-periods", "0"], "1..100000 periods"
    elif case == "plant-lockstep-timeout-negative":
        argv, words = [PY, "-m", "plant_sim", "--lockstep-timeout", "-1"], "--lockstep-timeout"
    elif case == "plant-bus-space":
        argv, words = [PY, "-m", "plant_sim", "--bus", "remote:ws://a b"], "white space"
    elif case == "plant-env-unknown":
        env_extra = {"TURBOJET_BUSS": "virtual"}
        argv, words = [PY, "-m", "plant_sim"], "TURBOJET_BUSS"
    elif case == "plant-dbc-missing":
        env_extra = {"TURBOJET_DBC": str(tmp_path / "none.dbc")}
        argv, words = [PY, "-m", "plant_sim"], "does not exist"
    elif case == "plant-dbc-truncated":
        t = tmp_path / "t.dbc"
        t.write_text((REPO / "dbc" / "turbojet.dbc").read_text()[:2500])
        env_extra = {"TURBOJET_DBC": str(t)}
        argv, words = [PY, "-m", "plant_sim"], "DBC"
    elif case.endswith("dbc-fuel-range"):
        env_extra = {"TURBOJET_DBC": str(_dbc_with_fuel_range(tmp_path, "240"))}
        prog = {"plant": ["-m", "plant_sim"], "ecu": ["-m", "ecu", "--bus", "virtual"],
                "run": ["-m", "turbojet", "run", "--scenario", "nominal", "--out",
                        str(tmp_path / "o")]}[case.split("-")[0]]
        argv, words = [PY, *prog], "FuelCmd range [30, 240]"
    elif case == "run-bus-notaport":
        argv = [PY, "-m", "turbojet", "run", "--scenario", "nominal", "--bus",
                "remote:ws://127.0.0.1:notaport", "--out", str(tmp_path / "o")]
        words = "port"
    elif case == "run-lockstep-timeout-negative":
        argv = [PY, "-m", "turbojet", "run", "--scenario", "nominal", "--lockstep-timeout",
                "-1", "--out", str(tmp_path / "o")]
        words = "--lockstep-timeout"
    else:
        raise AssertionError(case)
    env = {k: v for k, v in os.environ.items()
           if k not in ("TURBOJET_KEY_FILE", "CREDENTIALS_DIRECTORY")}
    env.update(env_extra)
    r = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=120, env=env,
                       check=False)
    err = r.stderr
    assert r.returncode == 2, (case, r.returncode, err[-1500:])
    assert "Traceback" not in err, (case, err[-1500:])
    # argparse prints its usage (and continuation lines) before the one error line
    text_lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("{")
                  and not ln.startswith(("usage:", " " * 6))]
    assert any(words in ln for ln in text_lines), (case, text_lines)
    assert len(text_lines) <= 3, (case, text_lines)  # a title and the field, no more


def test_tick_window_uses_the_plants_authenticated_clock():
    """A backlog that arrives at once after a delay on the bus is stepped (the plant's
    send times -- its freshness ticks on this ECU's clock -- say 150 ms passed); a Tick far
    ahead of the plant's clock is refused."""
    from ecu.frames import SensorSet
    from ecu.process import EcuProcess
    from ecu.settings import load_settings

    bus, cleanup = open_bus("virtual")
    try:
        proc = EcuProcess(load_settings(None, bus="virtual", mode="realtime"), bus)
        t0 = 1_800_000_000_000
        assert proc.step(SensorSet(100, Y0.copy(), 0.0, 0.0, sent_us=t0), 5.0)
        # 15 ticks later by the plant's clock, received at the same instant: accepted
        assert proc.step(SensorSet(115, Y0.copy(), 0.0, 0.0, sent_us=t0 + 150_000), 5.0)
        # 500 ticks ahead while the plant's clock moved 10 ms: refused
        assert not proc.step(SensorSet(615, Y0.copy(), 0.0, 0.0, sent_us=t0 + 160_000), 5.0)
        assert proc.last_k == 115 and proc.stale_sets == 1
    finally:
        cleanup()
