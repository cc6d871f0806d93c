"""The reading checks (ecu/fd/reading.py) measured: how often they fire on a healthy sensor, how
fast they name a noisy one. Prints; never judges.

    .venv/bin/python benchmarks/reading_check.py                       # white noise, ~2 min
    .venv/bin/python benchmarks/reading_check.py --clm mixed:1001:40   # + generated CLM runs

White noise: the CUSUM's maximum over ``--null-ticks`` ticks of one unit-variance sensor, and
the ticks from the onset of a k-times noisier reading to its naming (``--trials`` per k).
``--clm profile:first:count``: generated scenarios (turbojet.scengen) on the CLM with the
envelope ECU, the checks replayed on each run's raw readings (``*_meas``): per sensor without
a noise or stuck fault, the CUSUM's maximum and the ticks named.
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from ecu.config import EcuConfig, ReadingConfig
from ecu.core import design_model, make_reading
from turbojet_shared.model import SENSORS, TS


def white(rc: ReadingConfig, null_ticks: int, trials: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    m = make_reading(np.ones(1), rc, TS)
    y = rng.standard_normal(null_ticks)
    peak, named = 0.0, 0
    for k in range(null_ticks):
        m.check(y[k:k + 1])
        peak = max(peak, float(m.cusum[0]))
        named += bool(m.noisy[0])
    print(f"white noise, {null_ticks} ticks: CUSUM max {peak:.1f} (alarm {rc.noise_h:g}), "
          f"ticks named noisy {named}")
    onset = int(rc.learn_s / TS) + 100
    for ratio in (2.0, 3.0, 4.0, 5.0, 10.0):
        delays = []
        for _ in range(trials):
            m = make_reading(np.ones(1), rc, TS)
            y = rng.standard_normal(onset + 300)
            y[onset:] *= ratio
            d = None
            for k in range(y.size):
                m.check(y[k:k + 1])
                if m.noisy[0]:
                    d = k - onset
                    break
            delays.append(300 if d is None or d < 0 else d)
        a = np.array(delays)
        print(f"  std x{ratio:g}: named after {np.median(a):.0f} ticks median, "
              f"{np.percentile(a, 95):.0f} p95, {a.max()} max; "
              f"within 0.2 s {np.mean(a <= 20) * 100:.0f} %")


def clm_run(args: tuple[str, int]) -> tuple[int, str, list[float], list[int]]:
    from plant_sim.build import PlantOptions
    from turbojet.runs import offline_run
    from turbojet.scengen import random_scenario
    profile, seed = args
    sc = random_scenario(seed, duration_s=30.0, profile=profile)
    cfg = EcuConfig.model_validate({"sensor_fd": "glr", "ecu_model": "envelope",
                                    "reading": {"enabled": False}})
    cols = offline_run(sc, cfg, seed=sc.seed, plant=PlantOptions(model="clm"))
    model = design_model(cfg.resolved(), TS)
    m = make_reading(cfg.measurement_std * np.abs(model.y0), cfg.reading, TS)
    y = np.stack([cols[f"{s.lower()}_meas"] for s in SENSORS], axis=1)
    peak = np.zeros(len(SENSORS))
    named = np.zeros(len(SENSORS), dtype=int)
    for k in range(y.shape[0]):
        m.check(y[k])
        np.maximum(peak, m.cusum, out=peak)
        named += m.faulty
    own = {f.target for f in sc.faults if f.kind in ("noise", "stuck")}
    keep = [i for i, s in enumerate(SENSORS) if s not in own]
    return seed, sc.description, [round(float(peak[i]), 1) for i in keep], \
        [int(named[i]) for i in keep]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--null-ticks", type=int, default=1_000_000)
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--clm", action="append", default=[], metavar="PROFILE:FIRST:COUNT")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    rc = ReadingConfig()
    white(rc, a.null_ticks, a.trials, a.seed)
    for spec in a.clm:
        try:
            profile, first, count = spec.split(":")
            jobs = [(profile, s) for s in range(int(first), int(first) + int(count))]
        except ValueError:
            ap.error(f"--clm {spec!r}: expected PROFILE:FIRST:COUNT, e.g. mixed:1001:40")
        with ProcessPoolExecutor(a.workers) as ex:
            res = list(ex.map(clm_run, jobs))
        peaks = [p for _, _, ps, _ in res for p in ps]
        falsely = sum(sum(n) for _, _, _, n in res)
        print(f"CLM {spec}: {len(res)} runs, sensors without a noise/stuck fault: CUSUM max "
              f"{max(peaks):.1f}, median of run maxima {np.median(peaks):.1f}; ticks named "
              f"{falsely}")
        for seed, desc, ps, n in res:
            if sum(n):
                print(f"  seed {seed}: named {n} ({desc})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
