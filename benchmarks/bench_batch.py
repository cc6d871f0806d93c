"""Benchmark: what a tick of the FD estimators costs for N runs at once (issue 14), printed.

    .venv/bin/python benchmarks/bench_batch.py [--ticks 300] [--sizes 1,8,64,256]

For each batch size N: the actuator filter, the robust KF with the GLR bank and the PAM filter
stepped as one batch of N runs (``batch=N``), against the same N runs stepped one by one
(``batch=None``, the live processes' objects). Prints the wall time per tick and per run-tick
(median of the ticks) and the speed-up. Asserts nothing (timing is never a test).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.stats import chi2

from ecu.fd.actuator import ActuatorFD
from ecu.fd.glr import GLRBank, RobustKF
from ecu.fd.pam import PAMFilter
from turbojet_shared.model import TS, load_model


def estimators(dm, batch):
    q = np.diag((4e-4 * dm.x0) ** 2)
    r = np.diag((4e-4 * dm.y0) ** 2)
    act = ActuatorFD(dm, q, r, q_beta=2.5e-3, lam=0.9, window=5, batch=batch)
    kf = RobustKF(dm, q, r, scale_floor=1.0, gate=float(chi2.ppf(0.999, dm.p)), batch=batch)
    glr = GLRBank(dm, 5, batch=batch)
    pam = PAMFilter(dm, q, r, a_f=0.45, q_tau=2.5e-3, lam=0.9, window=5, batch=batch)
    return act, kf, glr, pam


def tick(objs, y, u, du):
    act, kf, glr, pam = objs
    act.step(y, u)
    kf.step(y, du)
    glr.step(kf, u)
    pam.step(y, du)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--sizes", default="1,8,64,256")
    a = ap.parse_args()
    dm = load_model().discretize(TS)
    rng = np.random.default_rng(1)
    print(f"{'N':>5} {'batch us/tick':>14} {'us/run-tick':>12} {'one by one us/run-tick':>23} "
          f"{'speed-up':>9}")
    for n in (int(s) for s in a.sizes.split(",")):
        y = rng.standard_normal((a.ticks, n, dm.p)) * 4e-4 * dm.y0
        u = dm.u0 + rng.standard_normal((a.ticks, n))
        batch = estimators(dm, n)
        t_b = np.empty(a.ticks)
        for k in range(a.ticks):
            t0 = time.perf_counter()
            tick(batch, y[k], u[k], u[k] - dm.u0)
            t_b[k] = time.perf_counter() - t0
        alone = [estimators(dm, None) for _ in range(min(n, 16))]  # 16 stand for all N
        t_1 = np.empty(a.ticks)
        for k in range(a.ticks):
            t0 = time.perf_counter()
            for i, objs in enumerate(alone):
                tick(objs, y[k, i], float(u[k, i]), float(u[k, i] - dm.u0))
            t_1[k] = (time.perf_counter() - t0) / len(alone)
        b_us, one_us = np.median(t_b) * 1e6, np.median(t_1) * 1e6
        print(f"{n:>5} {b_us:>14.0f} {b_us / n:>12.1f} {one_us:>23.1f} "
              f"{one_us * n / b_us:>8.1f}x")


if __name__ == "__main__":
    main()
