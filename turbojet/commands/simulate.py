"""``turbojet simulate``: plant core and ECU core in one process, as fast as the CPU allows."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from turbojet_shared.cliargs import positive_float_arg, seed_arg


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="offline closed loop (no CAN): metrics, trace, figures")
    p.add_argument("--scenario", required=True, help="built-in name or path to a scenario TOML")
    p.add_argument("--out", type=Path, default=None, help="output folder (default out/<scenario>)")
    p.add_argument("--seed", type=seed_arg, default=None, help="override the scenario's seed")
    p.add_argument(
        "--compare",
        action="store_true",
        help="also run the PI baseline and the SMC without FTC on the same seed and write "
        "ftc_compare.png (the paper's Fig. 3c-f / 4c-f)",
    )
    add_ecu_options(p)
    add_plant_options(p)
    p.set_defaults(func=run)


def add_ecu_options(p: argparse.ArgumentParser) -> None:
    """Options shared by simulate, montecarlo and run."""
    p.add_argument("--controller", choices=("smc", "pi", "pi-rec"), default="smc",
                   help="integral SMC, the paper's PI baseline on the raw RPM, or the PI on "
                   "the reconstructed RPM")
    p.add_argument("--no-ftc", action="store_true", help="SMC without reconfiguration/reconstruction")
    p.add_argument("--sensor-fd", choices=("glr", "pam"), default="glr",
                   help="estimator that feeds the supervisor's sensor decisions")
    p.add_argument("--ecu-config", type=Path, default=None, help="ECU core config TOML")
    p.add_argument("--ecu-model", choices=("paper", "envelope"), default=None,
                   help="the ECU's design model: the paper's linear model, or the hybrid KF "
                   "over the envelope (default: envelope when --plant-model is clm, else paper)")


def add_plant_options(p: argparse.ArgumentParser) -> None:
    """The plant's truth model, configured apart from the ECU's (simulate and run)."""
    from turbojet_shared.cliargs import add_hardware_options

    p.add_argument("--plant-model", default="linear", metavar="linear|clm|clm-physical|TOML",
                   help="the plant's truth model: 'linear' (the ECU's design model, default), "
                   "'clm' (the nonlinear component-level model, trimmed at the scenario's first "
                   "reference speed), 'clm-physical' (the same with a rotor of this engine's "
                   "size; the ECU gets its on-board model) or an engine TOML (linear)")
    p.add_argument("--plant-b-scale", type=positive_float_arg, default=1.0, metavar="X",
                   help="fuel-path gain of the plant (default 1): linear, B and D times X; clm, "
                   "the fuel reaching the burner times X")
    p.add_argument("--plant-b-drift", type=float, default=0.0, metavar="X",
                   help="clm: the fuel-path gain drifts by X per minute (default 0)")
    add_hardware_options(p)


def run(args: argparse.Namespace) -> int:
    from turbojet.plots import plot_compare
    from turbojet.report import write_outputs
    from turbojet.runs import build_config, offline_run, plant_options
    from turbojet_shared.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    config = build_config(args)
    out = args.out or Path("out") / scenario.name
    seed = scenario.seed if args.seed is None else args.seed
    plant = plant_options(args)
    cols = offline_run(scenario, config, seed=seed, plant=plant)
    metrics = write_outputs(cols, scenario, config, seed, out)
    if args.compare:
        runs = {_label(config.controller, config.ftc): cols}
        for ctrl, ftc in (("smc", True), ("smc", False), ("pi", True)):
            label = _label(ctrl, ftc)
            if label not in runs:
                other = config.model_copy(update={"controller": ctrl, "ftc": ftc})
                runs[label] = offline_run(scenario, other, seed=seed, plant=plant)
        order = ("PI", "SMC, no FTC", "SMC-FTC")  # SMC-FTC drawn last, on top
        runs = {k: runs[k] for k in sorted(runs, key=lambda k: order.index(k) if k in order else 9)}
        plot_compare(runs, list(scenario.faults), out / "ftc_compare.png",
                     f"{scenario.name} (seed {seed}): fault-tolerant control compared")
    print(json.dumps({"out": str(out), "tracking": metrics["tracking"],
                      "faults": metrics["faults"], "false_alarms": metrics["false_alarms"]},
                     indent=2))
    return 0


def _label(controller: str, ftc: bool) -> str:
    if controller == "pi":
        return "PI"
    if controller == "pi-rec":
        return "PI, reconstructed RPM" if ftc else "PI"
    return "SMC-FTC" if ftc else "SMC, no FTC"
