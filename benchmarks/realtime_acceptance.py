"""Acceptance of the phase-independent realtime cycle (timing issue, item 2): one lockstep run
and N consecutive realtime rig runs of a scenario on the loopback broker, started as they come
(no tuning of their phase). Each realtime run must give the lockstep run's detections (same
targets, detection delay within one tick), no false alarm, and at least 99.9 % of commands
applied in their own interval (``timing.applied_late_fraction`` <= 0.001).

    .venv/bin/python benchmarks/realtime_acceptance.py [--runs 5] [--scenario paper-actuator]
        [--out out/rt-acceptance] [--priority N]

Prints one line per run and a verdict; exit code 1 if a run fails. Timing is never a test of
the suite: this is where the acceptance is measured (docs/timing.md has the figures).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

TICK_S = 0.01
MAX_LATE = 0.001


def run(scenario: str, mode: str, out: Path, priority: int | None) -> dict:
    cmd = [sys.executable, "-m", "turbojet", "run", "--scenario", scenario, "--mode", mode,
           "--bus", "remote", "--out", str(out)]
    if priority and mode == "realtime":
        cmd += ["--realtime-priority", str(priority)]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=900)
    m = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").is_file() else {}
    return {"rc": proc.returncode, "wall_s": time.monotonic() - t0, "metrics": m,
            "stderr": proc.stderr[-400:]}


def detections(m: dict) -> list[tuple[str, float, bool, float | None]]:
    return [(f["target"], f["onset_s"], bool(f["detected"]), f.get("detection_delay_s"))
            for f in m.get("faults", [])]


def judge(ref: list, got: list, m: dict) -> list[str]:
    why = []
    if [(t, o, d) for t, o, d, _ in got] != [(t, o, d) for t, o, d, _ in ref]:
        why.append(f"detections {got} != lockstep {ref}")
    for (_, _, _, a), (_, _, _, b) in zip(ref, got):
        if a is not None and b is not None and abs(a - b) > TICK_S + 1e-9:
            why.append(f"delay {b} vs lockstep {a}")
    if m.get("false_alarms"):
        why.append(f"{m['false_alarms']} false alarm(s)")
    late = (m.get("timing") or {}).get("applied_late_fraction")
    if late is None or late > MAX_LATE:
        why.append(f"applied_late_fraction {late}")
    return why


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--scenario", default="paper-actuator")
    ap.add_argument("--out", type=Path, default=Path("out/rt-acceptance"))
    ap.add_argument("--priority", type=int, default=None, help="ECU SCHED_FIFO priority")
    args = ap.parse_args()
    ls = run(args.scenario, "lockstep", args.out / "lockstep", None)
    if ls["rc"] != 0:
        print("lockstep run failed:", ls["stderr"])
        return 1
    ref = detections(ls["metrics"])
    print(f"lockstep: {ref}  false alarms {ls['metrics'].get('false_alarms')}")
    failed = 0
    for i in range(args.runs):
        r = run(args.scenario, "realtime", args.out / f"realtime-{i + 1}", args.priority)
        m = r["metrics"]
        t = m.get("timing", {})
        why = [f"rc {r['rc']}: {r['stderr']}"] if r["rc"] else judge(ref, detections(m), m)
        failed += bool(why)
        print(f"realtime {i + 1}: {'ok  ' if not why else 'FAIL'} detections {detections(m)} "
              f"false alarms {m.get('false_alarms')} late {t.get('applied_late_fraction')} "
              f"apply p99 {(t.get('apply_us') or {}).get('p99')} us latency p99 "
              f"{(t.get('latency_us') or {}).get('p99')} us compute p99 "
              f"{(t.get('compute_us') or {}).get('p99')} us ticks/s {t.get('ticks_per_s')}"
              + ("" if not why else "  <- " + "; ".join(why)))
    print(f"{args.runs - failed} of {args.runs} realtime runs accepted")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
