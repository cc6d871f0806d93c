"""Process faults on a live realtime rig (issue "Real time under faults"): prints a table.

    .venv/bin/python benchmarks/realtime_faults.py                       # both scenarios, 3 runs
    .venv/bin/python benchmarks/realtime_faults.py --runs 5 --faults stop0.5,stop3

Each run is ``turbojet run --mode realtime --bus remote`` (the loopback broker, no priority)
for ``--duration`` s; ``--at`` s after the plant process appeared the ECU process is stopped
(SIGSTOP) for 0.5 s (``stop0.5``) or 3 s (``stop3``), then continued. ``none`` is the same
run without a fault (what the host gives anyway); ``--hogs N`` adds N busy loops at nice 0
for each whole run, ``--priority P`` runs the rig with ``--realtime-priority P``,
``--rig-args`` adds any other ``turbojet run`` arguments (another plant model, a b-scale);
``--scenarios`` takes built-in names or scenario TOML files (e.g. generated ones). ``second``: the ECU is stopped, a second ECU
process is started with the same command line and environment (``ecu2.log``), 6 s later the
first is continued; the second runs to the end of the run. ``kill9``: the ECU is killed
(SIGKILL) and the rig restarts it 0.5 s later (``--restart-ecu 0.5``; ``ecu.1.log``); over
and back from the plant's handover to it. ``kill9-plant``: the plant is killed and the rig
restarts it 0.5 s later (``--restart-plant 0.5``; ``plant.1.log``), resuming the run at the
sample reached, trimmed at the reference with the faults in force; over and back from the
resumed plant's first sample (no fail-safe: the plant was the one gone). ``flood``: from
``--at`` a CRC-valid flood (valid CRC and counter, no valid MAC: what anyone on the bus can
send) of ``--flood-rate`` frames/s into the rig's broker, ``--flood-s`` s on 0x200
(ECU_FUEL_CMD), then as long on 0x500 (TESTER_DRILL), then on every ID the plant or the ECU
listens to; the run is lengthened to cover it, and a line below the row gives what the flood
did: frames sent and the rate reached, the oldest command the plant saw and the late ones it
refused, the plant's fail-safes and the ECU's degraded modes, the false alarms, the speed,
T4 and surge margin against limits.toml (metrics.json ``protection.per_limit``), plant.log's
lines. From the run's outputs:

* **fail-safe s** -- the plant's ``fail_safe`` event's command age (how long after the last
  command it acted; must be <= 0.2 s);
* **FA** -- metrics.json ``false_alarms`` (the scenario's own faults are not false);
  **failed** -- the trace's last ``sensors_failed`` bits (bit i: SENSORS[i] failed);
* **resync** -- the ECU's ``sample_gap`` events (the gap in periods; each re-synchronises);
* **over** -- the largest rpm - reference from the resume (the ECU's longest gap) on (rpm;
  the trace's true speed), **back s** -- when |rpm - ref| stays within 2 % of the reference
  after the resume (both "-" for runs without a stop; both only up to the next change of the
  reference, whose own transient is not the recovery);
* **late** -- metrics.json ``applied_late_fraction``, the plant's ``late_commands``;
* ``second`` only, a line below the row: the handovers and alarms (metrics.json ``control``,
  from bus.log, and the plant's events), the alarm's delay after the first command of the
  session not in charge (``control.second_sessions``: both times on the recorder's clock),
  the commands the plant refused per tag, the standby steps of each ECU; ``over``/``back s``
  there are from the handover to the second ECU.

It measures, it never judges: it prints and exits 0 (a run whose rig failed is listed with its
exit code). Timing on a shared host varies from run to run; compare columns, not single runs.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from turbojet.proclog import events, last_event

FAULTS = {"none": 0.0, "stop0.5": 0.5, "stop3": 3.0, "second": 6.0, "kill9": 0.0,
          "kill9-plant": 0.0, "flood": 0.0}
#: the flood's phases: ECU_FUEL_CMD, TESTER_DRILL, then every ID the plant or the ECU hears
FLOOD_PHASES = ("0x200", "0x500", "listened")


def _find(out: Path, module: str, timeout: float, rig: subprocess.Popen) -> int | None:
    """The pid of ``python -m module`` started for the rig writing ``out`` (None when the rig
    has exited first: a bad scenario must not hold the benchmark for the timeout)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end and rig.poll() is None:
        for d in Path("/proc").iterdir():
            if not d.name.isdigit():
                continue
            try:
                cmd = (d / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if b"-m" in cmd and module.encode() in cmd and str(out).encode() in b" ".join(cmd):
                return int(d.name)
        time.sleep(0.05)
    return None


def _flood(out: Path, phase_s: float, rate: float) -> dict:
    """The CRC-valid flood of the ``flood`` fault into the broker of the rig writing ``out``
    (its bus from ecu-settings.json): each phase's IDs in turn, frames packed with a valid
    CRC and alive counter and a zero SecOC trailer, ``rate`` per second in 5 ms batches."""
    import can

    from ecu.process import receive_ids as ecu_ids
    from plant_sim.process import receive_ids as plant_ids
    from turbojet_shared.bus import open_bus
    from turbojet_shared.wire.codec import Packer, load_database

    db = load_database()
    packer = Packer(db)

    def frames_of(frame_id: int) -> can.Message:
        m = db.get_message_by_frame_id(frame_id)
        values = {sig.name: (sig.minimum if sig.minimum is not None and sig.minimum > 0 else 0)
                  for sig in m.signals if sig.name not in ("Crc", "Counter", "Freshness", "KeyId", "Mac")}
        return packer.pack(m.name, {k: v for k, v in values.items()
                                    if k in {s.name for s in m.signals}})

    spec = json.loads((out / "ecu-settings.json").read_text())["bus"]
    bus, cleanup = open_bus(spec)
    sent: dict[str, int] = {}
    t0 = time.monotonic()
    try:
        for phase in FLOOD_PHASES:
            ids = ([0x200] if phase == "0x200" else [0x500] if phase == "0x500"
                   else sorted(set(ecu_ids()) | set(plant_ids())))
            end, n, i, refused = time.monotonic() + phase_s, 0, 0, 0
            batch = max(1, round(rate * 0.005))
            next_t = time.monotonic()
            while time.monotonic() < end:
                for _ in range(batch):
                    try:
                        bus.send(frames_of(ids[i % len(ids)]))
                        n += 1
                    except Exception:  # noqa: BLE001 - a refused frame is the flood's loss
                        refused += 1
                    i += 1
                next_t += batch / rate
                time.sleep(max(0.0, next_t - time.monotonic()))
            sent[phase] = n
            if refused:
                sent[phase + " refused"] = refused
    finally:
        cleanup()
    return {"sent": sent, "rate": round(sum(sent.values()) / (time.monotonic() - t0))}


def one_run(scenario: str, fault: str, duration: float, at: float, out: Path,
            hogs: int = 0, priority: int | None = None, rig_args: tuple[str, ...] = (),
            flood_s: float = 10.0, flood_rate: float = 3000.0) -> dict:
    if fault == "flood":  # the run covers the flood and 5 s after it
        duration = max(duration, at + len(FLOOD_PHASES) * flood_s + 5.0)
    cmd = [sys.executable, "-m", "turbojet", "run", "--scenario", scenario, "--mode",
           "realtime", "--bus", "remote", "--duration", str(duration), "--out", str(out),
           *rig_args]
    if fault == "flood":
        cmd.append("--extend")
    if priority:
        cmd += ["--realtime-priority", str(priority)]
    if fault == "kill9":  # the rig restarts its ECU 0.5 s after it died
        cmd += ["--restart-ecu", "0.5"]
    if fault == "kill9-plant":  # ... its plant
        cmd += ["--restart-plant", "0.5"]
    # CPU hogs at nice 0 for the whole run: busy loops, one process each
    hog_procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                 for _ in range(hogs)]
    rig = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    stopped_at = None
    second = None
    flood: dict = {}
    try:
        ecu = _find(out, "ecu", 120.0, rig)
        plant = _find(out, "plant_sim", 120.0, rig)
        if ecu is not None and plant is not None and fault == "flood":
            time.sleep(at)
            stopped_at = time.monotonic()
            flood = _flood(out, flood_s, flood_rate)
        elif ecu is not None and plant is not None and fault.startswith("kill9"):
            time.sleep(at)
            os.kill(plant if fault == "kill9-plant" else ecu, signal.SIGKILL)
            stopped_at = time.monotonic()
        elif ecu is not None and plant is not None and FAULTS[fault] > 0.0:
            time.sleep(at)
            os.kill(ecu, signal.SIGSTOP)
            stopped_at = time.monotonic()
            if fault == "second":  # the same ECU again, as a user restarting it would
                argv = Path(f"/proc/{ecu}/cmdline").read_bytes().rstrip(b"\0").split(b"\0")
                env = dict(line.split(b"=", 1) for line in
                           Path(f"/proc/{ecu}/environ").read_bytes().split(b"\0") if b"=" in line)
                with open(out / "ecu2.log", "wb") as log2:
                    second = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL,
                                              stderr=log2, cwd=Path(f"/proc/{ecu}/cwd").resolve())
            time.sleep(FAULTS[fault])
            os.kill(ecu, signal.SIGCONT)
        _, err = rig.communicate(timeout=duration + 300)
    finally:
        if rig.poll() is None:
            rig.kill()
        for h in hog_procs:
            h.kill()
            h.wait()
        if second is not None:
            second.send_signal(signal.SIGTERM)
            try:
                second.wait(timeout=20)
            except subprocess.TimeoutExpired:
                second.kill()
    res: dict = {"rc": rig.returncode}
    if not (out / "metrics.json").exists():
        res["error"] = err.strip().splitlines()[-1:] if err else "no metrics"
        return res
    m = json.loads((out / "metrics.json").read_text())
    fs = [e for e in events(out / "plant.log") if e.get("event") == "fail_safe"]
    rs = [e for e in events(out / "ecu.log") if e.get("event") == "sample_gap"]
    pstop = last_event(out / "plant.log", "stopped")
    with open(out / "trace.csv") as f:
        rows = list(csv.DictReader(f))
    rpm = np.array([float(r["rpm_true"] or "nan") for r in rows])
    ref = np.array([float(r["rpm_ref"] or "nan") for r in rows])
    failed = [r["sensors_failed"] for r in rows if r.get("sensors_failed")]
    res.update({
        "fail_safe_s": min((e.get("command_age_s") or 0.0 for e in fs), default=None),
        "fail_safes": len(fs),
        "false_alarms": m.get("false_alarms"),
        "failed_bits": int(float(failed[-1])) if failed else 0,
        "resyncs": [e.get("gap_periods") for e in rs],
        "late_fraction": m.get("timing", {}).get("applied_late_fraction"),
        "late_commands": pstop.get("late_commands"),
    })
    # the resume: the longest gap the ECU saw (a busy host adds short ones before the stop)
    big = max(rs, key=lambda e: e.get("gap_periods") or 0, default=None)
    k_resume = int(big["k"]) if big is not None and stopped_at is not None else None
    if fault == "kill9-plant":  # from the resumed plant's first sample
        log1 = out / "plant.1.log"
        k_resume = ((last_event(log1, "resumed") or last_event(log1, "started")).get("start_k")
                    if log1.exists() else None)
        pstop = last_event(out / "plant.1.log", "stopped") if k_resume is not None else pstop
        res["late_commands"] = pstop.get("late_commands")
    if fault == "flood":
        res["flood"] = _flooded(out, m, pstop, flood, rows, stopped_at is not None)
        k_resume = None
    if fault == "second":
        res["second"] = _second(out, m, pstop)
        k_resume = res["second"].get("k_handover")
    elif fault == "kill9":  # from the handover to the restarted ECU
        hand = [e for e in events(out / "plant.log") if e.get("event") == "control_handover"]
        k_resume = int(hand[0]["k"]) if hand else None
        res["resyncs"] = [e.get("gap_periods") for e in events(out / "ecu.1.log")
                          if e.get("event") == "sample_gap"] if (out / "ecu.1.log").exists() \
            else []
    if k_resume is not None and k_resume < len(rpm):
        # up to the next reference change: a later step's own transient is not the recovery
        steps = np.flatnonzero(ref[k_resume + 1:] != ref[k_resume:-1])
        end = k_resume + 1 + int(steps[0]) if steps.size else len(rpm)
        e = rpm[k_resume:end] - ref[k_resume:end]
        out_ = np.flatnonzero(~(np.abs(e) <= 0.02 * np.abs(ref[k_resume:end])))
        res["over"] = round(float(np.nanmax(e)))
        res["back_s"] = round((out_[-1] + 1) * 0.01, 2) if out_.size else 0.0
    res["stopped"] = stopped_at is not None
    return res


def _flooded(out: Path, m: dict, pstop: dict, flood: dict, rows: list, ran: bool) -> dict:
    """What the flood did (see the module docstring)."""
    plant = events(out / "plant.log")
    modes = [e.get("mode") for e in events(out / "ecu.log") if e.get("event") == "mode_changed"]
    per = (m.get("protection") or {}).get("per_limit") or {}
    return {"flooded": ran, **flood,
            "cmd_age_max_periods": pstop.get("cmd_age_max_periods"),
            "late_refused": pstop.get("late_commands"),
            "plant_fail_safes": sum(e.get("event") == "fail_safe" for e in plant),
            "ecu_degraded": sum(1 for x in modes if x and x.startswith("DEGRADED")),
            "false_alarms": m.get("false_alarms"),
            "limits_held": {k: (v or {}).get("allowance_held") for k, v in per.items()},
            "peaks": {k: (v or {}).get("peak") for k, v in per.items()},
            "max_abs_err": (m.get("tracking") or {}).get("rpm_max_abs_error"),
            "plant_log_lines": len((out / "plant.log").read_text().splitlines()),
            "rejected": (m.get("frames") or {}).get("rejected")}


def _second(out: Path, m: dict, pstop: dict) -> dict:
    """Two controllers: what the bus, the plant and both ECUs said."""
    plant = events(out / "plant.log")
    alarms = [e for e in plant if e.get("event") == "second_controller"]
    handovers = [e for e in plant if e.get("event") == "control_handover"]
    standby = {}
    for name in ("ecu", "ecu2"):
        st = last_event(out / f"{name}.log", "stopped") if (out / f"{name}.log").exists() else {}
        standby[name] = (st.get("control") or {}).get("standby_steps")
    ctl = m.get("control", {})
    return {"bus_handovers": len(ctl.get("handovers", [])), "bus_alarms": ctl.get("alarms"),
            "plant_handovers": len(handovers), "plant_alarms": len(alarms),
            "alarm_after_s": [ep["alarm_after_s"] for ep in ctl.get("second_sessions", [])],
            "applied_switches": ctl.get("applied_switches"),
            "applied_by_tag": ctl.get("applied_by_tag"),
            "refused_by_tag": (pstop.get("control") or {}).get("refused_by_tag"),
            "standby_steps": standby,
            "k_handover": int(handovers[0]["k"]) if handovers else None}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenarios", default="nominal,paper-actuator")
    p.add_argument("--faults", default="none,stop0.5,stop3")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--at", type=float, default=9.0, help="s after the plant appeared")
    p.add_argument("--keep", type=Path, default=None, help="keep the run folders here")
    p.add_argument("--hogs", type=int, default=0, metavar="N",
                   help="N CPU hogs (busy loops at nice 0) for each whole run")
    p.add_argument("--priority", type=int, default=None, metavar="P",
                   help="run the rig with --realtime-priority P (SCHED_FIFO)")
    p.add_argument("--flood-s", type=float, default=10.0, metavar="S",
                   help="flood: seconds of each phase (0x200, 0x500, every listened ID)")
    p.add_argument("--flood-rate", type=float, default=3000.0, metavar="N",
                   help="flood: frames per second")
    p.add_argument("--rig-args", default="", metavar="ARGS",
                   help="more `turbojet run` arguments, e.g. '--plant-model clm "
                        "--plant-b-scale 0.9' (split like a shell)")
    a = p.parse_args(argv)
    faults = a.faults.split(",")
    unknown = [f for f in faults if f not in FAULTS]
    if unknown:
        p.error(f"unknown fault(s) {', '.join(unknown)}: one of {', '.join(FAULTS)}")
    base = a.keep or Path(tempfile.mkdtemp(prefix="rt-faults-"))
    print(f"realtime faults: broker, "
          f"{f'SCHED_FIFO {a.priority}' if a.priority else 'no priority'}, {a.hogs} CPU hogs, "
          f"{a.duration:g} s runs, fault at {a.at:g} s; "
          f"load {os.getloadavg()[0]:.2f}; outputs {base}")
    print(f"{'scenario':>15} {'fault':>8} {'run':>3} {'rc':>3} {'fail-safe s':>11} "
          f"{'FA':>3} {'failed':>6} {'resync':>10} {'over':>6} {'back s':>6} "
          f"{'late frac':>9} {'late cmds':>9}")
    for sc in a.scenarios.split(","):
        for fault in faults:
            for i in range(a.runs):
                r = one_run(sc, fault, a.duration, a.at,
                            base / f"{Path(sc).stem}-{fault}-{i}", a.hogs, a.priority,
                            tuple(shlex.split(a.rig_args)), a.flood_s, a.flood_rate)
                if "error" in r:
                    print(f"{sc:>15} {fault:>8} {i:>3} {r['rc']:>3} error: {r['error']}")
                    continue
                fs = "-" if r["fail_safe_s"] is None else f"{r['fail_safe_s']:.3f}"
                print(f"{sc:>15} {fault:>8} {i:>3} {r['rc']:>3} {fs:>11} "
                      f"{r['false_alarms']!s:>3} {r['failed_bits']:>6} "
                      f"{','.join(map(str, r['resyncs'])) or '-':>10} "
                      f"{r.get('over', '-')!s:>6} {r.get('back_s', '-')!s:>6} "
                      f"{r['late_fraction']!s:>9} {r['late_commands']!s:>9}", flush=True)
                if "flood" in r:
                    print(f"{'':>15} {'':>8} {'':>3} flood: {json.dumps(r['flood'])}",
                          flush=True)
                if "second" in r:
                    print(f"{'':>15} {'':>8} {'':>3} two ECUs: {json.dumps(r['second'])}",
                          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
