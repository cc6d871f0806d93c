"""The acceptance sweep of the fault diagnosis over the envelope (issue 9), printed.

    .venv/bin/python benchmarks/envelope_acceptance.py            # the whole sweep (~25 min)
    .venv/bin/python benchmarks/envelope_acceptance.py --seeds 2  # shorter nominal part

On the CLM plant with the envelope ECU, for b-scale 0.9, 1.0, 1.1 and both sensor-FD methods:

* faults at 19 000, 21 500, 24 000, 26 500, 29 000 rpm: actuator losses 20 % and 50 %, sensor
  biases +1 % and -2 % on every sensor, each at a steady reference and 0.05 s after a
  +-1 500 rpm reference step;
* nominal: ``--seeds`` seeds x 60 s of busy references over 19 000 ... 29 000 rpm.

Prints every failed case and a summary (cases, failures, false alarms, engine time, worst delays);
``--json FILE`` writes every result. The verdicts are :func:`turbojet.acceptance.evaluate`'s.
"""

from __future__ import annotations

import argparse
import json
import time

from turbojet.acceptance import fault_case, nominal_case, run_cases

SPEEDS = (19000.0, 21500.0, 24000.0, 26500.0, 29000.0)
SENSORS = ("RPM", "P2", "T2", "P4", "T4")


def cases(seeds: int, b_scales: tuple[float, ...], methods: tuple[str, ...]):
    out = []
    for b in b_scales:
        for fd in methods:
            for rpm in SPEEDS:
                for step in (False, True):
                    for beta in (0.2, 0.5):
                        out.append(fault_case("actuator", beta, rpm, during_step=step,
                                              b_scale=b, sensor_fd=fd))
                    for s in SENSORS:
                        for mag in (0.01, -0.02):
                            out.append(fault_case(s, mag, rpm, during_step=step, b_scale=b,
                                                  sensor_fd=fd))
            out += [nominal_case(seed, b, fd) for seed in range(1, seeds + 1)]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20, help="nominal 60 s runs per b-scale, method")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--b-scales", default="0.9,1.0,1.1")
    ap.add_argument("--methods", default="glr,pam")
    ap.add_argument("--json", default=None, help="write every result here")
    a = ap.parse_args()
    cs = cases(a.seeds, tuple(float(x) for x in a.b_scales.split(",")),
               tuple(a.methods.split(",")))
    t0 = time.perf_counter()
    res = run_cases(cs, workers=a.workers)
    wall = time.perf_counter() - t0
    engine_s = sum(c.scenario.duration_s for c in cs)
    bad = [r for r in res if not r["ok"]]
    for r in bad:
        print(f"FAIL {r['label']}: detected {r.get('detected')} delay {r.get('delay_s')} "
              f"estimate {r.get('estimate_1s')} false alarms {r['false_alarm_events'][:3]}")
    faults = [r for r in res if "delay_s" in r]
    nominal = [r for r in res if "delay_s" not in r]
    for kind in ("actuator", "sensor"):
        ds = [r["delay_s"] for r in faults if r["delay_s"] is not None
              and (r["label"].startswith("actuator") == (kind == "actuator"))]
        if ds:
            print(f"{kind} detection delay: max {max(ds):.2f} s, mean {sum(ds) / len(ds):.3f} s "
                  f"over {len(ds)} detections")
    print(f"{len(res)} cases ({len(faults)} fault, {len(nominal)} nominal), {len(bad)} failed; "
          f"false alarms {sum(r['false_alarms'] for r in res)} "
          f"(nominal: {sum(r['false_alarms'] for r in nominal)} in "
          f"{sum(c.scenario.duration_s for c in cs if not c.scenario.faults):.0f} s); "
          f"engine time {engine_s:.0f} s in {wall:.0f} s wall")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(res, fh, indent=1)
    return 0 if not bad else 1


if __name__ == "__main__":
    raise SystemExit(main())
