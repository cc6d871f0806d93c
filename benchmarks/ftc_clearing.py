"""Issue 25 items 6 and the acceptance: an actuator loss that sets in and then clears, SMC-FTC
against PI, judged against the engine's limits as they are stated (steady limit, transient
allowance and its duration; K_p > 1 always). Prints one row per (speed, loss, b-scale, seed)
and a summary; asserts nothing.

    .venv/bin/python benchmarks/ftc_clearing.py [--speeds 19000,23000,27000,29000]
        [--losses 0.2,0.35,0.5,0.7] [--b-scales 1.0] [--seeds 1,2,3] [--workers 2]
        [--limits limits.toml] [--plant-model clm|clm-physical] [--fuel-lag-s S]
        [--fuel-delay-s S]
        [--controllers smc,pi] [--json out.json]

The CLM plant (light rotor, or ``clm-physical`` with its own envelope data; the fuel lag the
plant model's default unless given, and the ECU told it) with the envelope ECU (protection on, GLR), the speed held at the reference, the
loss at 5 s and cleared at 11 s (18 s in all). Per run: the peak |true RPM - reference| in the
3 s after the onset and after the clear; whether the run was SATURATED while the loss lasted
(the reference beyond what the protected fuel holds: there the peak says nothing about FTC)
and the speed held then; after the clear the true T4 peak, its longest excursion above the
steady limit, the smallest surge margin over the whole run, and whether every limit's
allowance held (``turbojet.metrics.protection_metrics``) -- or, when the combustor blew out
(a loss that takes the fuel-air ratio below the lean limit), when; and for the SMC the re-adaptation
time of the loss estimate: the first time after the clear from which |beta_hat| stays below
0.05.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: the run goes on 7 s after the clear: longer than the 5 s EGT allowance, so an excursion
#: that starts at the clear and does not end fails it
ONSET_S, CLEAR_S, WINDOW_S, DURATION_S = 5.0, 11.0, 3.0, 18.0


def one(job: dict) -> dict:
    from ecu.config import EcuConfig
    from ecu.protection import load_limits
    from ecu.status import Mode
    from plant_sim.build import PlantOptions
    from plant_sim.core import EngineFlags
    from turbojet.metrics import protection_metrics
    from turbojet.sim import run_closed_loop
    from turbojet_shared.scenario import Scenario

    rpm, loss, seed = job["rpm"], job["loss"], job["seed"]
    sc = Scenario.model_validate({
        "name": f"clear-{loss:g}-at-{rpm:g}", "duration_s": DURATION_S, "seed": seed,
        "reference": {"rpm": [[0.0, rpm]]},
        "faults": [{"target": "actuator", "kind": "loss", "onset_s": ONSET_S,
                    "magnitude": loss},
                   {"target": "actuator", "kind": "loss", "onset_s": CLEAR_S,
                    "magnitude": 0.0}]})
    prot = {} if job["limits"] is None else {"limits_path": job["limits"]}
    cfg = EcuConfig(controller=job["controller"], ecu_model="envelope", protection=prot)
    cond = {k: job[k] for k in ("fuel_lag_s", "fuel_delay_s") if job[k] is not None}
    plant = PlantOptions(model=job["plant_model"], b_scale=job["b_scale"], conditions=cond)
    tr = run_closed_loop(sc, cfg, plant=plant).as_dict()
    t = tr["t"]
    err = np.abs(tr["rpm_true"] - tr["rpm_ref"])
    on = (t >= ONSET_S) & (t < ONSET_S + WINDOW_S)
    off = (t >= CLEAR_S) & (t < CLEAR_S + WINDOW_S)
    during = (t >= ONSET_S) & (t < CLEAR_S)
    late = (t >= CLEAR_S - 1.0) & (t < CLEAR_S)
    verdict = protection_metrics(tr, load_limits(job["limits"]).summary())["per_limit"]
    after = {k: v[t >= CLEAR_S] for k, v in tr.items()}
    t4_after = protection_metrics(after, load_limits(job["limits"]).summary())["per_limit"]
    flags = np.nan_to_num(tr["engine_flags"]).astype(int) & int(EngineFlags.FLAMEOUT)
    out = np.flatnonzero(flags)
    beta = tr["beta_hat"]
    readapt = None
    if job["controller"] == "smc":
        bad = np.flatnonzero((t >= CLEAR_S) & ~(np.abs(np.nan_to_num(beta, nan=1.0)) < 0.05))
        last = float(t[bad[-1]]) if bad.size else CLEAR_S - 0.01
        readapt = None if last >= t[-1] - 0.5 else round(last + 0.01 - CLEAR_S, 2)
    return {**job,
            "onset_peak_rpm": round(float(err[on].max()), 1),
            "clear_peak_rpm": round(float(err[off].max()), 1),
            "saturated": bool((tr["mode"][during] == Mode.SATURATED).any()),
            "held_rpm": round(float(np.mean(tr["rpm_true"][late])), 1),
            "t4_peak_after_clear": t4_after["t4"]["peak"],
            "t4_longest_above_steady_s": t4_after["t4"]["longest_above_steady_s"],
            "kp_min": verdict["surge"]["min"],
            # a combustor that blew out holds every limit and accommodates nothing: no verdict
            "flameout_s": round(float(t[out[0]]), 2) if out.size else None,
            "limits_held": (None if out.size else
                            bool(verdict["rpm"]["allowance_held"]
                                 and verdict["t4"]["allowance_held"] and verdict["surge"]["held"])),
            "readapt_s": readapt}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speeds", default="19000,23000,27000,29000")
    ap.add_argument("--losses", default="0.2,0.35,0.5,0.7")
    ap.add_argument("--b-scales", default="1.0")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--controllers", default="smc,pi")
    ap.add_argument("--limits", default=None, help="limits TOML (default: the shipped one)")
    ap.add_argument("--plant-model", default="clm", choices=("clm", "clm-physical"))
    ap.add_argument("--fuel-lag-s", type=float, default=None,
                    help="the plant's fuel lag (default: the plant model's)")
    ap.add_argument("--fuel-delay-s", type=float, default=None,
                    help="the plant's fuel transport delay (default: the plant model's)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    jobs = [{"rpm": float(r), "loss": float(x), "b_scale": float(b), "seed": int(s),
             "controller": c, "limits": args.limits, "fuel_lag_s": args.fuel_lag_s,
             "fuel_delay_s": args.fuel_delay_s, "plant_model": args.plant_model}
            for r in args.speeds.split(",") for x in args.losses.split(",")
            for b in args.b_scales.split(",") for s in args.seeds.split(",")
            for c in args.controllers.split(",")]
    print("| ctl | rpm | loss | b | seed | onset peak | clear peak | sat (held) | T4 after clear "
          "(longest > steady) | K_p min | limits held | beta re-adapt s |")
    print("| --- " * 12 + "|")
    rows = []
    with ProcessPoolExecutor(max_workers=args.workers) as ex:
        for r in ex.map(one, jobs):
            rows.append(r)
            sat = f"yes ({r['held_rpm']:.0f})" if r["saturated"] else ""
            fo = r["flameout_s"]
            verdict = (f"FLAMEOUT {fo:.2f} s" if fo is not None
                       else "yes" if r["limits_held"] else "NO")
            print(f"| {r['controller']} | {r['rpm']:.0f} | {r['loss']:.0%} | {r['b_scale']:g} | "
                  f"{r['seed']} | {r['onset_peak_rpm']:.0f} | {r['clear_peak_rpm']:.0f} | {sat} | "
                  f"{r['t4_peak_after_clear']:.0f} ({r['t4_longest_above_steady_s']:.2f} s) | "
                  f"{r['kp_min']:.3f} | {verdict} | "
                  f"{'' if r['readapt_s'] is None else r['readapt_s']} |", flush=True)
    held = sum(bool(r["limits_held"]) for r in rows)
    lit = sum(r["flameout_s"] is None for r in rows)
    print(f"\nlimits held in {held} of the {lit} runs that stayed lit ({len(rows) - lit} blew out)")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
