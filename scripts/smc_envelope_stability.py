"""The SMC over the envelope: one design, its closed loop against every model of the bank.

    .venv/bin/python scripts/smc_envelope_stability.py [--envelope-dir DIR]

(``--envelope-dir turbojet_shared/data/envelope-physical``: the physical rotor's bank, with the
folder's design values -- its SMC reaching rate.)

Issue 10, item 1 (the second option): the integral SMC is designed once, on the CLM's
linearization at ``smc.design_rpm`` (27 000 rpm); here its linear closed loop (inside the
boundary layer) is formed with every grid model of turbojet_shared/data/envelope and with the
models half-way between neighbours, and the spectral radius and slowest poles are printed.
tests/test_smc.py asserts the same (every radius < 1).
"""

from __future__ import annotations

import argparse

import numpy as np

from ecu.config import EcuConfig
from ecu.control.smc import IntegralSMC, closed_loop_eigenvalues
from ecu.core import with_design_values
from turbojet_shared.envelope import DesignValues, ModelBank


def rows(cfg: EcuConfig | None = None, folder: str | None = None):
    cfg = cfg or EcuConfig()
    bank = ModelBank.load(folder)
    cfg = with_design_values(cfg, DesignValues.load(folder))
    smc = IntegralSMC(bank.at(cfg.smc.design_rpm), cfg.smc)
    speeds = sorted(set(bank.rpm.tolist()) | set(((bank.rpm[:-1] + bank.rpm[1:]) / 2).tolist()))
    for rpm in speeds:
        ev = closed_loop_eigenvalues(smc, bank.at(rpm))
        mag = np.sort(np.abs(ev))[::-1]
        yield rpm, float(mag[0]), mag[:3]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envelope-dir", default=None)
    args = ap.parse_args()
    print(f"{'plant model (rpm)':>18} {'spectral radius':>16}  three slowest |lambda|")
    worst = 0.0
    for rpm, rad, slow in rows(folder=args.envelope_dir):
        worst = max(worst, rad)
        print(f"{rpm:>18.0f} {rad:>16.6f}  " + ", ".join(f"{v:.5f}" for v in slow))
    print(f"largest spectral radius over the bank: {worst:.6f} ({'stable' if worst < 1 else 'UNSTABLE'})")
    return 0 if worst < 1.0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
