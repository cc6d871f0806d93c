"""Benchmark: compute time of one ECU core step (estimators + supervisor + SMC) and of one
plant step, on this machine. Prints figures; asserts nothing (timing is never a test).

    .venv/bin/python benchmarks/bench_core.py [--ticks 3000] [--controller smc|pi]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ecu.config import EcuConfig
from ecu.core import EcuCore, design_model
from plant_sim.core import PlantCore
from turbojet_shared.model import TS, load_model
from turbojet_shared.scenario import FaultSchedule, load_scenario


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--controller", choices=("smc", "pi"), default="smc")
    ap.add_argument("--scenario", default="paper-actuator")
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    cfg = EcuConfig(controller=args.controller)
    ecu = EcuCore(design_model(cfg, TS), sc.reference, cfg)
    plant = PlantCore(load_model().discretize(TS), np.random.default_rng(1))
    faults = FaultSchedule(sc.faults)
    sample = plant.reset()
    t_ecu = np.empty(args.ticks)
    t_plant = np.empty(args.ticks)
    for k in range(args.ticks):
        faults.advance(k)
        t0 = time.perf_counter_ns()
        u, _ = ecu.step(sample.y_meas, k * TS)
        t1 = time.perf_counter_ns()
        plant.set_actuator_loss(faults.beta)
        sample = plant.step(u)
        t2 = time.perf_counter_ns()
        t_ecu[k], t_plant[k] = (t1 - t0) / 1e3, (t2 - t1) / 1e3
    for name, v in (("EcuCore.step", t_ecu), ("PlantCore.step", t_plant)):
        p50, p99 = np.percentile(v, [50, 99])
        print(f"{name:15s} n={v.size} mean {v.mean():7.1f} us  p50 {p50:7.1f} us  "
              f"p99 {p99:7.1f} us  max {v.max():7.1f} us  (budget 10000 us)")


if __name__ == "__main__":
    main()
