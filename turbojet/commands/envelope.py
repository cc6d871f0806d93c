"""``turbojet envelope``: the steady states of the component-level model from idle to maximum.

    turbojet envelope --plant-model clm --out DIR [--rpm R1:R2:STEP]

writes ``DIR/envelope.csv`` (one row per speed: rpm, fuel g/s, the seven states in engine.toml
units, surge margin K_p, thrust N, air flow kg/s, the rotor pole rad/s) and
``DIR/envelope.png``.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from turbojet.commands.linearize import parse_grid

__all__ = ["COLUMNS", "add_parser", "envelope_rows"]

COLUMNS = ("rpm", "fuel", "P2", "T2", "P3", "T3", "P4", "T4", "surge_margin", "thrust_N",
           "air_flow", "rotor_pole")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("envelope", help="steady states of the component-level model, idle to max",
                       description=__doc__.split("\n\n")[2],
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--plant-model", choices=("clm", "clm-physical"), default="clm",
                   help="the model whose steady states are listed")
    p.add_argument("--rpm", type=parse_grid, default="19000:29000:500", metavar="R1:R2:STEP",
                   help="speeds of the steady states")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.set_defaults(func=run)


def envelope_rows(clm, speeds: list[float]) -> list[dict[str, float]]:
    """One steady state per speed, with the rotor pole (the slowest eigenvalue there)."""
    rows = []
    for rpm in speeds:
        _, fuel, out = clm.trim(rpm)
        lp = clm.linearize(rpm)
        ev = np.linalg.eigvals(np.asarray(lp.A))
        x = out.x
        rows.append({"rpm": rpm, "fuel": fuel, "P2": x[1], "T2": x[2], "P3": x[3], "T3": x[4],
                     "P4": x[5], "T4": x[6], "surge_margin": out.surge_margin,
                     "thrust_N": out.thrust_N,
                     "air_flow": out.air_flow, "rotor_pole": float(ev.real.max())})
    return rows


def plot_envelope(rows: list[dict[str, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rpm = np.array([r["rpm"] for r in rows])
    panels = [("fuel", "fuel (g/s)"), ("thrust_N", "thrust (N)"), ("surge_margin", "K_p (-)"),
              (("P2", "P3", "P4"), "pressure (hPa)"), (("T2", "T3", "T4"), "temperature (degC)"),
              ("rotor_pole", "rotor pole (rad/s)")]
    fig, axes = plt.subplots(3, 2, figsize=(10, 9), sharex=True)
    for ax, (keys, label) in zip(axes.ravel(), panels):
        for k in (keys if isinstance(keys, tuple) else (keys,)):
            ax.plot(rpm, [r[k] for r in rows], marker=".", label=k)
        if keys == "surge_margin":
            ax.axhline(1.0, color="r", ls="--", lw=1, label="surge (K_p = 1)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    for ax in axes[-1]:
        ax.set_xlabel("spool speed (rpm)")
    fig.suptitle("Component-level model: steady states (sea-level static)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from plant_sim.build import CLM_ROTORS
    from plant_sim.clm import ClmError, load_clm
    from turbojet_shared.model import ModelError

    speeds = args.rpm if isinstance(args.rpm, list) else parse_grid(args.rpm)
    try:
        rows = envelope_rows(load_clm(rotor=CLM_ROTORS[args.plant_model]), speeds)
    except ClmError as exc:
        raise ModelError(f"envelope: {exc}") from None
    args.out.mkdir(parents=True, exist_ok=True)
    with (args.out / "envelope.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for r in rows:
            w.writerow([f"{r[c]:.6g}" for c in COLUMNS])
    plot_envelope(rows, args.out / "envelope.png")
    print(f"written {args.out / 'envelope.csv'} and {args.out / 'envelope.png'} "
          f"({len(rows)} steady states, {speeds[0]:g} .. {speeds[-1]:g} rpm)")
    return 0
