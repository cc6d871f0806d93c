"""``turbojet bench``: this host's timing figures side by side, in one run.

    turbojet bench --out DIR [--seconds 60] [--priority 80]

writes ``DIR/bench.json`` (``lateness_us: {ecu, cyclictest}``, ``tick_compute_us``,
``kf_step_us: {ours, filterpy}``, ``latency_us: {remote, vcan}``, ``targets``),
``DIR/lateness_hist.png`` and ``DIR/per_tick.png``; the rig run's own outputs under
``DIR/remote/rig``. See docs/timing.md for what each number means.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from turbojet_shared.cliargs import positive_float_arg

__all__ = ["add_parser", "run"]


def _priority(text: str) -> int | None:
    if text.lower() in ("0", "none", "off"):
        return None
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"priority must be 1..99 or 0/none, got {text!r}")
    if not 1 <= v <= 99:
        raise argparse.ArgumentTypeError(f"priority must be 1..99 or 0/none, got {v}")
    return v


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="timing figures of this host: ECU loop against cyclictest, "
                                     "tick compute, KF step against filterpy, frame -> command",
                       description=__doc__.split("\n\n")[2],
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--seconds", type=positive_float_arg, default=60.0, metavar="S",
                   help="length of the cyclictest run and of the ECU rig run, each")
    p.add_argument("--priority", type=_priority, default=80, metavar="N",
                   help="SCHED_FIFO priority of the ECU and of cyclictest (0: none)")
    p.add_argument("--ticks", type=int, default=3000, help="closed-loop ticks timed in process")
    p.add_argument("--kf-steps", type=int, default=20000, help="filter steps timed, each filter")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from turbojet.bench import run_bench

    r = run_bench(args.out, args.seconds, args.priority, args.ticks, args.kf_steps)
    print(json.dumps({k: r[k] for k in ("lateness_us", "tick_compute_us", "kf_step_us",
                                        "latency_us", "targets")}, indent=2))
    print(f"written: {args.out / 'bench.json'}")
    return 0 if r["rig"]["rc"] == 0 else 1
