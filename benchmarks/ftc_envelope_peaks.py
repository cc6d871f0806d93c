"""Issue 10's first acceptance point over the envelope: after an actuator loss of 20-50 %, is
the SMC-FTC's peak RPM error at most half the PI's? Prints one row per (speed, loss).

    .venv/bin/python benchmarks/ftc_envelope_peaks.py [--speeds 19000,23000,27000,29000]
        [--losses 0.2,0.35,0.5] [--seed 1] [--plant-model clm|clm-physical] [--pi KP,KI]

``--plant-model clm-physical``: the rotor of this engine's size, the ECU on its own envelope
data (and design values: its tuned PI); ``--pi``: the PI gains to run instead (g/s per rpm,
per rpm s; ``--pi 0.008,0.02`` the paper's on either rotor).

The CLM plant with the envelope ECU (protection on), the speed held at the reference, the
loss at 5 s; the peak is max |true RPM - reference| over the 3 s after the onset. A row where
the reference is beyond the fuel's reach after the loss (Mode SATURATED) is marked: there no
controller can hold the speed and the ratio says nothing about FTC. Asserts nothing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ecu.config import EcuConfig
from plant_sim.build import PlantOptions
from turbojet.sim import run_closed_loop
from turbojet_shared.scenario import Scenario

ONSET_S, WINDOW_S, DURATION_S = 5.0, 3.0, 9.0
SATURATED = 6


def peak(rpm: float, loss: float, controller: str, seed: int, plant_model: str = "clm",
         pi: tuple[float, float] | None = None) -> tuple[float, bool]:
    sc = Scenario.model_validate({
        "name": f"loss-{loss:g}-at-{rpm:g}", "duration_s": DURATION_S, "seed": seed,
        "reference": {"rpm": [[0.0, rpm]]},
        "faults": [{"target": "actuator", "kind": "loss", "onset_s": ONSET_S,
                    "magnitude": loss}]})
    extra = {} if pi is None else {"pi": {"kp": pi[0], "ki": pi[1]}}
    cfg = EcuConfig(controller=controller, ecu_model="envelope", **extra)
    tr = run_closed_loop(sc, cfg, plant=PlantOptions(model=plant_model)).as_dict()
    t = tr["t"]
    w = (t >= ONSET_S) & (t < ONSET_S + WINDOW_S)
    err = np.abs(tr["rpm_true"][w] - tr["rpm_ref"][w])
    return float(err.max()), bool((tr["mode"][w] == SATURATED).any())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speeds", default="19000,23000,27000,29000")
    ap.add_argument("--losses", default="0.2,0.35,0.5")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--plant-model", default="clm", choices=("clm", "clm-physical"))
    ap.add_argument("--pi", default=None, help="KP,KI of the PI baseline (default: the design's -- the paper's on the "
                    "light rotor, the folder's tuned pair on the physical one)")
    args = ap.parse_args()
    pi = None if args.pi is None else tuple(float(v) for v in args.pi.split(","))
    speeds = [float(x) for x in args.speeds.split(",")]
    losses = [float(x) for x in args.losses.split(",")]
    print("| rpm | loss | SMC-FTC peak [rpm] | PI peak [rpm] | ratio | <= 0.5 | saturated |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    met = total = 0
    for rpm in speeds:
        for loss in losses:
            smc, sat_s = peak(rpm, loss, "smc", args.seed, args.plant_model)
            pip, sat_p = peak(rpm, loss, "pi", args.seed, args.plant_model, pi)
            ratio = smc / pip if pip > 0 else float("nan")
            ok = ratio <= 0.5
            met += ok
            total += 1
            print(f"| {rpm:.0f} | {loss:.0%} | {smc:.0f} | {pip:.0f} | {ratio:.2f} | "
                  f"{'yes' if ok else 'no'} | {'yes' if sat_s or sat_p else ''} |", flush=True)
    print(f"\n{met} of {total} points have the SMC-FTC peak at most half the PI's")
    return 0


if __name__ == "__main__":
    sys.exit(main())
