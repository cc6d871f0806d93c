"""What each FD method can see over the envelope: detection rate against fault size, printed.

    .venv/bin/python benchmarks/detectability.py [--seeds 3] [--speeds 19000,27000]

On the CLM plant with the envelope ECU: sensor biases of 0.2 ... 1 % of nominal on each
sensor, both methods, and actuator losses of 0.5 ... 2 %, each at a steady reference, several
seeds; a fault counts as seen when it is detected and isolated as itself within 1 s. Prints the
rate per size and the smallest size seen in every run (docs/fd.md, "What each method sees").
"""

from __future__ import annotations

import argparse

from turbojet.acceptance import fault_case, run_cases

BIASES = (0.002, 0.003, 0.005, 0.007, 0.01)
LOSSES = (0.005, 0.01, 0.015, 0.02)
SENSORS = ("RPM", "P2", "T2", "P4", "T4")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--speeds", default="19000,27000")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    speeds = [float(s) for s in a.speeds.split(",")]
    keys, cases = [], []
    for fd in ("glr", "pam"):
        for target in SENSORS + ("actuator",):
            sizes = LOSSES if target == "actuator" else BIASES
            for m in sizes:
                for rpm in speeds:
                    for seed in range(1, a.seeds + 1):
                        keys.append((fd, target, m))
                        cases.append(fault_case(target, m, rpm, sensor_fd=fd, seed=seed))
    res = run_cases(cases, workers=a.workers)
    rate: dict[tuple[str, str, float], list[bool]] = {}
    for k, r in zip(keys, res):
        seen = bool(r.get("detected")) and r.get("delay_s") is not None and r["delay_s"] <= 1.0
        rate.setdefault(k, []).append(seen and r["false_alarms"] == 0)
    n = len(speeds) * a.seeds
    print(f"detected and isolated within 1 s, of {n} runs ({a.speeds} rpm x {a.seeds} seeds)")
    for fd in ("glr", "pam"):
        for target in SENSORS + ("actuator",):
            sizes = LOSSES if target == "actuator" else BIASES
            cells = [f"{m * 100:.1f}%: {sum(rate[(fd, target, m)])}/{n}" for m in sizes]
            smallest = next((m for m in sizes if all(rate[(fd, target, m)])), None)
            s = "none" if smallest is None else f"{smallest * 100:.1f} %"
            print(f"{fd.upper():<4} {target:<9} " + "  ".join(cells) + f"   smallest always: {s}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
