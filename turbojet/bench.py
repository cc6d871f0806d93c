"""``turbojet bench``: the timing figures of this host, measured side by side in one run.

* ``lateness_us``: the ECU's watchdog wake-up lateness in a realtime rig run of ``seconds`` at
  100 Hz (the ECU at SCHED_FIFO ``priority``), against Debian's ``cyclictest`` at the same
  interval and priority (the OS floor), run alone just before;
* ``tick_compute_us``: the full ``EcuCore.step`` in this process (paper design, linear plant,
  ``paper-actuator``; and the envelope design on the CLM), garbage collector off as in the
  live process;
* ``kf_step_us``: one predict + update of the actuator estimator (:class:`ecu.fd.actuator.
  ActuatorFD`) against filterpy's ``KalmanFilter`` on the same matrices (and the largest
  difference of their estimates after the same sequence: the two agree);
* ``latency_us``: sensor frame -> fuel command as the plant sees it (its last sensor frame of a
  sample sent -> the command answering it received), over the loopback broker (``remote``) and,
  where a vcan0 exists, over SocketCAN.

Everything is printed and written (``bench.json``, ``lateness_hist.png``, ``per_tick.png``);
nothing here is a pass/fail test: the ``targets`` block says which goal of the timing issue
each figure reaches on this host.
"""

from __future__ import annotations

import gc
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from turbojet.proclog import last_event
from turbojet_shared.timing import UsHistogram

__all__ = ["cyclictest", "kf_step", "rig_timing", "run_bench", "tick_compute"]

INTERVAL_US = 10_000
HIST_MAX_US = 20_000  # cyclictest's histogram range; beyond it counts as overflow


def cyclictest(seconds: float, priority: int | None, out: Path | None = None
               ) -> dict[str, Any]:
    """Run ``cyclictest`` (one thread, 10 ms interval, ``priority`` FIFO) for ``seconds``;
    ``{available, p50, p99, max, n, overflows}`` in us (the raw output in ``out``)."""
    exe = shutil.which("cyclictest")
    if exe is None:
        return {"available": False,
                "reason": "cyclictest not found (Debian: apt-get install rt-tests)"}
    cmd = [exe, "--threads=1", f"--interval={INTERVAL_US}", f"--duration={max(1, round(seconds))}",
           f"--histogram={HIST_MAX_US}", "--quiet", "--mlockall"]
    if priority:
        cmd.append(f"--priority={int(priority)}")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 60, check=False)
    if out is not None:
        out.write_text(proc.stdout + proc.stderr)
    hist: dict[int, int] = {}
    overflow, mx = 0, None
    for line in proc.stdout.splitlines():
        if m := re.match(r"^(\d+)\s+(\d+)$", line):
            if int(m.group(2)):
                hist[int(m.group(1))] = int(m.group(2))
        elif m := re.match(r"^# Histogram Overflows:\s+(\d+)", line):
            overflow = int(m.group(1))
        elif m := re.match(r"^# Max Latencies:\s+(\d+)", line):
            mx = int(m.group(1))
    if proc.returncode != 0 or not hist:
        return {"available": False, "reason": f"cyclictest exited {proc.returncode}: "
                                              f"{proc.stderr.strip()[-300:]}"}
    h = UsHistogram()  # the ECU's percentile definition for both sides of the comparison
    for us, count in hist.items():
        h.record_us(us, count)
    h.record_us(HIST_MAX_US, overflow)  # beyond the histogram: at least its top
    s = h.summary()
    return {"available": True, "p50": s["p50"], "p99": s["p99"],
            "max": mx, "n": s["n"], "overflows": overflow,
            "priority": priority, "interval_us": INTERVAL_US, "hist": hist}


def rig_timing(out: Path, seconds: float, priority: int | None, bus: str = "remote"
               ) -> dict[str, Any]:
    """A realtime rig run of ``seconds`` (the nominal reference, no fault) on ``bus``; its
    ``stopped`` timing (ECU and plant) and metrics.json's ``timing``."""
    import tomli_w

    from turbojet_shared.scenario import load_scenario

    out.mkdir(parents=True, exist_ok=True)
    sc = load_scenario("nominal").model_copy(update={"name": "bench", "duration_s": seconds})
    path = out / "bench-scenario.toml"
    path.write_text(tomli_w.dumps(sc.model_dump(mode="json", exclude_none=True)))
    cmd = [sys.executable, "-m", "turbojet", "run", "--scenario", str(path), "--mode",
           "realtime", "--bus", bus, "--out", str(out / "rig")]
    if priority:
        cmd += ["--realtime-priority", str(priority)]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 600,
                          check=False)
    wall = time.monotonic() - t0
    (out / "rig.out").write_text(proc.stdout + proc.stderr)
    rig = out / "rig"
    metrics = {}
    if (rig / "metrics.json").is_file():
        metrics = json.loads((rig / "metrics.json").read_text())
    return {"rc": proc.returncode, "wall_s": round(wall, 1), "bus": bus,
            "ecu": last_event(rig / "ecu.log", "stopped").get("timing", {}),
            "plant": last_event(rig / "plant.log", "stopped").get("timing", {}),
            "metrics": metrics.get("timing", {}), "false_alarms": metrics.get("false_alarms"),
            "dir": str(rig), "stderr": proc.stderr.strip()[-500:] if proc.returncode else ""}


def tick_compute(ticks: int = 3000, envelope: bool = False) -> dict[str, Any]:
    """p50/p99 of the full ``EcuCore.step`` over ``ticks`` closed-loop ticks (the first 200
    are warm-up), with the garbage collector disabled as in the live process."""
    from ecu.config import EcuConfig
    from ecu.core import EcuCore, design_model
    from plant_sim.build import PlantOptions, build_plant
    from turbojet_shared.model import TS
    from turbojet_shared.scenario import FaultSchedule, load_scenario

    sc = load_scenario("paper-actuator")
    cfg = EcuConfig(ecu_model="envelope") if envelope else EcuConfig()
    ecu = EcuCore(design_model(cfg, TS), sc.reference, cfg)
    plant = build_plant(PlantOptions(model="clm" if envelope else "linear"), sc,
                        np.random.default_rng(1))
    faults = FaultSchedule(sc.faults)
    sample = plant.reset()
    t = np.empty(ticks)
    was = gc.isenabled()
    gc.disable()
    try:
        for k in range(ticks):
            faults.advance(k)
            t0 = time.perf_counter_ns()
            u, _ = ecu.step(sample.y_meas, k * TS, sample.fuel_applied)
            t[k] = (time.perf_counter_ns() - t0) / 1e3
            plant.set_actuator_loss(faults.beta)
            sample = plant.step(u)
    finally:
        if was:
            gc.enable()
    v = t[min(200, ticks // 2):]
    p50, p99 = np.percentile(v, [50, 99])
    return {"p50": round(float(p50), 1), "p99": round(float(p99), 1), "n": int(v.size),
            "config": ("envelope design, CLM plant" if envelope else
                       "paper design, linear plant") + ", paper-actuator"}


def kf_step(n: int = 20000) -> dict[str, Any]:
    """One predict + update of :class:`ActuatorFD` against filterpy's KalmanFilter on the same
    (augmented) matrices at the trim fuel; p50/p99 in us, and how far their estimates differ
    after the same ``n`` measurements (filterpy's fading memory alpha = lambda^-1/2 is the
    actuator filter's divisor lambda)."""
    from ecu.config import EcuConfig
    from ecu.core import EcuCore, design_model
    from turbojet_shared.model import TS
    from turbojet_shared.scenario import load_scenario

    cfg = EcuConfig()
    fd = EcuCore(design_model(cfg, TS), load_scenario("nominal").reference, cfg).actuator_fd
    rng = np.random.default_rng(7)
    ys = rng.normal(size=(n, fd.p)) * np.sqrt(np.diag(fd._r))
    u = float(fd.u0)
    ours = np.empty(n)
    was = gc.isenabled()
    gc.disable()
    try:
        for i in range(n):
            t0 = time.perf_counter_ns()
            fd.step(ys[i], u)
            ours[i] = time.perf_counter_ns() - t0
        res: dict[str, Any] = {"ours": _p(ours)}
        try:
            from filterpy.kalman import KalmanFilter
        except ImportError:
            res["filterpy"] = None
            res["reason"] = "filterpy is not installed (pip install filterpy)"
            return res
        fresh = EcuCore(design_model(cfg, TS), load_scenario("nominal").reference,
                        cfg).actuator_fd
        m = fresh.n + 1
        kf = KalmanFilter(dim_x=m, dim_z=fresh.p, dim_u=1)
        phi = fresh._phi.copy()
        phi[:fresh.n, fresh.n] = -fresh._gamma * u
        cz = fresh._cz.copy()
        cz[:, fresh.n] = -fresh._d * u
        kf.F, kf.H, kf.Q, kf.R = phi, cz, fresh._q.copy(), fresh._r.copy()
        kf.B = np.zeros((m, 1))
        kf.x = fresh.z.copy()[:, None]
        kf.P = fresh.P.copy()
        kf.alpha = 1.0 / np.sqrt(fresh.lam)
        theirs = np.empty(n)
        for i in range(n):
            z = ys[i][:, None]
            t0 = time.perf_counter_ns()
            kf.predict()
            kf.update(z)
            theirs[i] = time.perf_counter_ns() - t0
            fresh.step(ys[i], u)
    finally:
        if was:
            gc.enable()
    res["filterpy"] = _p(theirs)
    res["ratio_p50"] = round(res["ours"]["p50"] / res["filterpy"]["p50"], 3)
    res["max_state_difference"] = float(np.max(np.abs(kf.x[:, 0] - fresh.z)))
    return res


def _p(ns: np.ndarray) -> dict[str, float]:
    v = ns[min(500, ns.size // 2):] / 1e3
    p50, p99 = np.percentile(v, [50, 99])
    return {"p50": round(float(p50), 2), "p99": round(float(p99), 2)}


def _vcan_present() -> bool:
    return os.path.exists("/sys/class/net/vcan0")


def _lat(plant: dict[str, Any]) -> dict[str, Any]:
    f = plant.get("frame_to_cmd_us") or {}
    return {"p50": f.get("p50"), "p99": f.get("p99"), "max": f.get("max"), "n": f.get("n")}


def run_bench(out: Path, seconds: float = 60.0, priority: int | None = 80,
              ticks: int = 3000, kf_n: int = 20000, echo=print) -> dict[str, Any]:
    """Measure everything; write ``out/bench.json`` and the figures; return the result."""
    out.mkdir(parents=True, exist_ok=True)
    echo(f"cyclictest: {seconds:g} s at {INTERVAL_US} us, priority {priority} ...")
    ct = cyclictest(seconds, priority, out / "cyclictest.txt")
    echo(f"ECU rig (realtime, remote broker): {seconds:g} s ...")
    rig = rig_timing(out / "remote", seconds, priority, "remote")
    echo("tick compute (in process) ...")
    comp = tick_compute(ticks)
    comp_env = tick_compute(max(ticks // 3, 400), envelope=True)
    echo("Kalman filter step: ours against filterpy ...")
    kf = kf_step(kf_n)
    latency: dict[str, Any] = {"remote": _lat(rig["plant"])}
    if _vcan_present():
        echo("vcan0 found: rig over SocketCAN ...")
        vrig = rig_timing(out / "vcan", min(seconds, 30.0), priority, "socketcan:vcan0")
        latency["vcan"] = _lat(vrig["plant"])
    else:
        latency["vcan"] = {"available": False, "reason": "no vcan0 on this host (its kernel "
                           "has no CAN support); run `turbojet bench` where one is up"}
    ecu_late = rig["ecu"].get("lateness_us") or {}
    hist = ct.pop("hist", {}) if ct.get("available") else {}
    result: dict[str, Any] = {
        "host": {"cpus": os.cpu_count(), "kernel": os.uname().release,
                 "python": sys.version.split()[0]},
        "seconds": seconds, "priority": priority,
        "lateness_us": {"ecu": {k: ecu_late.get(k) for k in ("p50", "p99", "p999", "max",
                                                            "n")},
                        "cyclictest": ct},
        "tick_compute_us": comp, "tick_compute_envelope_us": comp_env,
        "kf_step_us": kf, "latency_us": latency,
        "rig": {k: rig[k] for k in ("rc", "wall_s", "false_alarms", "dir", "stderr")}
        | {"timing": rig["metrics"], "plant": {k: v for k, v in rig["plant"].items()}},
    }
    result["targets"] = _targets(result)
    (out / "bench.json").write_text(json.dumps(result, indent=2) + "\n")
    try:
        from turbojet.plots import bench_figures

        bench_figures(out, rig["ecu"], hist, Path(rig["dir"]) / "trace.csv", ct)
    except Exception as exc:  # noqa: BLE001 -- a figure never costs the numbers
        echo(f"figures not written: {exc}")
    return result


def _targets(r: dict[str, Any]) -> dict[str, Any]:
    """The timing issue's goals on this host: measured value, goal, met."""
    def goal(value, limit):
        return {"value": value, "goal": limit,
                "met": None if value is None or limit is None else bool(value <= limit)}

    ct = r["lateness_us"]["cyclictest"]
    ecu = r["lateness_us"]["ecu"]
    kf = r["kf_step_us"]
    return {
        "ecu_lateness_p99_le_2x_cyclictest": goal(
            ecu.get("p99"), 2 * ct["p99"] if ct.get("available") and ct.get("p99") else None),
        "tick_compute_p99_le_300us": goal(r["tick_compute_us"]["p99"], 300),
        "kf_step_le_half_filterpy": goal(
            kf["ours"]["p50"], 0.5 * kf["filterpy"]["p50"] if kf.get("filterpy") else None),
        "frame_to_command_p99_le_1ms": goal(r["latency_us"]["remote"]["p99"], 1000),
    }
