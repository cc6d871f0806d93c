"""``turbojet montecarlo``: Table 1 of the paper (J_est of GLR and PAM over many seeds)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from turbojet_shared.cliargs import seed_arg


def add_parser(sub: argparse._SubParsersAction) -> None:
    from turbojet.commands.simulate import add_ecu_options, add_plant_options

    p = sub.add_parser("montecarlo", help="Table 1: J_est of GLR and PAM over many seeded runs")
    p.add_argument("--runs", type=int, default=50, help="runs per channel and method")
    p.add_argument("--out", type=Path, default=Path("out/montecarlo"),
                   help="output folder (montecarlo.json)")
    p.add_argument("--seed", type=seed_arg, default=1, help="seed of the first run")
    p.add_argument("--workers", type=int, default=2, help="worker processes")
    p.add_argument("--batch", type=int, default=1, metavar="N",
                   help="step N seeds of a channel at once through the batched ECU core "
                   "(the same results to 1e-12; the paper's design model only)")
    p.add_argument("--scenario", default=None,
                   help="evaluate the sensors this scenario biases on it (default: each "
                   "channel on its paper-sensor-<S> scenario, as Table 1)")
    add_ecu_options(p)
    add_plant_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from turbojet.montecarlo import format_table, monte_carlo
    from turbojet.runs import build_config, plant_options
    from turbojet_shared.scenario import ScenarioError, load_scenario

    if args.runs < 2:
        raise SystemExit("turbojet montecarlo: --runs must be at least 2 (a std needs two)")
    scenario = None if args.scenario is None else load_scenario(args.scenario)
    try:
        result = monte_carlo(args.runs, build_config(args), base_seed=args.seed,
                             workers=args.workers, scenario=scenario,
                             plant=plant_options(args), batch=args.batch)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "montecarlo.json").write_text(json.dumps(result, indent=2) + "\n")
    print(format_table(result))
    print(f"written {args.out / 'montecarlo.json'}")
    return 0
