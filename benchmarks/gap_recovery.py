"""Recovery after a gap in the samples, offline: the ECU core stalls (or is replaced by a fresh
one: a restarted process) while the plant runs on, then steps again -- with and without
``EcuCore.resync`` (issue "Real time under faults" item 2; docs/fd.md "Re-synchronisation").

    .venv/bin/python benchmarks/gap_recovery.py --runs 8 --profile wear-only
    .venv/bin/python benchmarks/gap_recovery.py --runs 20 --profile mixed --plant linear

Seeds ``--first-seed`` ... of :func:`turbojet.scengen.random_scenario` (the reference, faults,
wear and lags of ``--profile``), each with one gap drawn from the seed's own stream: its start
uniform in 6 s ... duration - 10 s, its kind a **stall** (0.2-3 s) or a **restart** (0.2-2 s,
then a new core). While the core is silent the plant does what ``plant_sim`` does: it holds
the last fuel for 0.1 s, then ramps to idle at 50 g/s^2; the first sample after the gap says
its fuel was the plant's own (``commanded=False``). Plant: the CLM with the envelope ECU
(``--plant clm``, default) or the paper's linear model with the paper ECU.

Per run and variant: **false alarms** -- ``fault_detected`` events after the gap on a target
the scenario never faults (a lower bound: a target faulted at another time is not counted);
**no gap FA** -- the same count, over the same span, of the run without the gap (what the
scenario raises anyway); **failed** -- sensors the core failed after the gap that the scenario
never faults; **over** --
the overshoot the gap added: the largest rpm - reference in the 8 s after it less the same of
the run without the gap; **back** -- seconds until the speed stays within 2 % of the reference
of the run without the gap (of the 8 s; 8.0: not back). It measures, it never judges: it
prints and exits 0.
"""

from __future__ import annotations

import argparse
import pickle
import sys

import numpy as np

from ecu.config import EcuConfig
from ecu.core import EcuCore, design_model
from plant_sim.build import DEFAULT_PLANT, PlantOptions
from plant_sim.process import PlantLoop
from turbojet.scengen import PROFILES, random_scenario
from turbojet.sim import told_hardware
from turbojet_shared.model import SENSORS, TS

HOLD_TICKS = 10  # the plant's failsafe_s (0.1 s) of held fuel before the fail-safe ramp
RAMP = 50.0 * TS  # its failsafe_rate, g/s per tick
AFTER_S = 8.0


def draw_gap(seed: int, duration_s: float) -> tuple[str, float, float]:
    """(kind, start_s, length_s) of the seed's gap (its own stream of the seed)."""
    rng = np.random.default_rng([seed, 0x6A9])
    start = float(rng.uniform(6.0, duration_s - 10.0))
    if rng.random() < 0.5:
        return "stall", round(start, 2), round(float(rng.uniform(0.2, 3.0)), 2)
    return "restart", round(start, 2), round(float(rng.uniform(0.2, 2.0)), 2)


def run_gap(seed: int, profile: str, duration_s: float, plant: PlantOptions, resync: bool,
            gap: bool = True, memory: bool = False) -> dict:
    """One run; ``gap`` False: the same run without the gap (the trajectory to come back to);
    ``memory``: a restart resumes with the core as saved at the last whole second before the
    gap (the ECU's non-volatile memory, ecu/nvm.py: ``state_save_s`` 1 s), else a fresh one."""
    sc = random_scenario(seed, duration_s=duration_s, profile=profile)
    env = plant.model != "linear"
    cfg = told_hardware(EcuConfig(ecu_model="envelope") if env else EcuConfig(), plant, sc)
    model = design_model(cfg, TS)
    core = EcuCore(model, sc.reference, cfg)
    loop = PlantLoop(sc, seed, plant=plant)
    loop.start()
    kind, start_s, length_s = draw_gap(seed, duration_s)
    g0, g1 = round(start_s / TS), round((start_s + length_s) / TS)
    if not gap:
        g0 = g1 = -1
    ticks = round(duration_s / TS)
    idle = float(loop.core.fuel.min)
    never = {t for t in ("actuator", *SENSORS)} - {f.target for f in sc.faults}
    u, commanded, silent = float(loop.sample.fuel_applied), True, 0
    rpm = np.zeros(ticks)
    err = np.zeros(ticks)
    ref = np.zeros(ticks)
    alarms, failed = [], set()  # the ticks of false alarms; (tick, sensor) failed
    saved = None  # the pickled core of the last save (memory)
    for k in range(ticks):
        if memory and k % round(1.0 / TS) == 0 and not g0 <= k < g1:
            saved = pickle.dumps(core, protocol=5)
        s = loop.sample
        ref[k] = sc.reference.at(k * TS)
        rpm[k] = s.x_true[0]
        err[k] = rpm[k] - ref[k]
        if g0 <= k < g1:
            silent += 1
            if silent > HOLD_TICKS:
                u = max(idle, u - RAMP) if u > idle else min(idle, u + RAMP)
                commanded = False
            loop.step(u)
            continue
        if k == g1 and gap:
            if kind == "restart":
                core = EcuCore(model, sc.reference, cfg) if saved is None else \
                    pickle.loads(saved)
            if resync:
                core.resync()
        u, st = core.step(s.y_meas.copy(), k * TS, float(s.fuel_applied), commanded=commanded)
        commanded = True
        alarms += [k for e, t in st.events if e == "fault_detected" and t in never]
        failed |= {(k, SENSORS[i]) for i in np.flatnonzero(st.sensor_failed)
                   if SENSORS[i] in never}
        loop.step(u)
    return {"kind": kind, "start_s": start_s, "length_s": length_s, "g1": g1,
            "alarms": alarms, "failed": failed, "rpm": rpm, "ref": ref}


def recovery(run: dict, base: dict) -> dict:
    """``over``: the largest rpm - reference in the AFTER_S after the gap less the same of
    the run without the gap (the overshoot the gap added; the reference's own steps excluded);
    ``back_s``: when |rpm - rpm without the gap| stays within 2 % of the reference."""
    w = slice(run["g1"], run["g1"] + round(AFTER_S / TS))
    over = (run["rpm"][w] - run["ref"][w]).max() - (base["rpm"][w] - base["ref"][w]).max()
    out = np.flatnonzero(np.abs(run["rpm"][w] - base["rpm"][w]) > 0.02 * np.abs(run["ref"][w]))
    g1 = run["g1"]
    return {**{k: run[k] for k in ("kind", "start_s", "length_s")},
            "false_alarms": sum(k >= g1 for k in run["alarms"]),
            "base_alarms": sum(k >= g1 for k in base["alarms"]),
            "failed": sorted({s for k, s in run["failed"] if k >= g1}),
            "over": round(float(over)), "back_s": round((out[-1] + 1) * TS, 2) if out.size
            else 0.0}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=8)
    p.add_argument("--first-seed", type=int, default=2001)
    p.add_argument("--profile", choices=tuple(PROFILES), default="wear-only")
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--plant", choices=("clm", "linear"), default="clm")
    a = p.parse_args(argv)
    plant = PlantOptions(model="clm") if a.plant == "clm" else DEFAULT_PLANT
    print(f"gap recovery: {a.runs} runs, profile {a.profile}, {a.plant}, {a.duration:g} s")
    variants = {"without resync": (False, False), "with resync": (True, False),
                "resync + memory": (True, True)}
    print(f"{'seed':>6} {'gap':>22} {'no gap':>6} | "
          + " | ".join(f"{v:^30}" for v in variants))
    print(f"{'':>6} {'':>22} {'FA':>6} | " + " | ".join(
        f"{'FA':>3} {'failed':>10} {'over':>6} {'back':>6}" for _ in variants))
    tot: dict[str, list] = {v: [] for v in variants}
    for seed in range(a.first_seed, a.first_seed + a.runs):
        row = {}
        base = run_gap(seed, a.profile, a.duration, plant, True, gap=False)
        for v, (rs, mem) in variants.items():
            try:
                row[v] = recovery(run_gap(seed, a.profile, a.duration, plant, rs, memory=mem),
                                  base)
            except Exception as exc:  # noqa: BLE001 - a benchmark lists a failing run
                print(f"{seed:>6} error: {type(exc).__name__}: {exc}")
                break
            tot[v].append(row[v])
        if len(row) < len(variants):
            continue
        g = row["without resync"]
        cells = " | ".join(f"{r['false_alarms']:>3} {','.join(r['failed']) or '-':>10} "
                           f"{r['over']:>6} {r['back_s']:>6}" for r in row.values())
        print(f"{seed:>6} {g['kind']:>7} {g['start_s']:>6}s+{g['length_s']:<5} "
              f"{g['base_alarms']:>6} | {cells}", flush=True)
    for v, rows in tot.items():
        if not rows:
            continue
        fa = sum(r["false_alarms"] for r in rows)
        print(f"{v}: false alarms {fa} in "
              f"{sum(r['false_alarms'] > 0 for r in rows)} of {len(rows)} runs (the same runs "
              f"without the gap: {sum(r['base_alarms'] for r in rows)}); healthy "
              f"sensors failed in {sum(bool(r['failed']) for r in rows)}; overshoot max "
              f"{max(r['over'] for r in rows)} rpm; back within 2 %: median "
              f"{np.median([r['back_s'] for r in rows]):.2f} s, max "
              f"{max(r['back_s'] for r in rows):.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
