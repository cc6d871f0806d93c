"""``turbojet scenarios``: the built-in scenarios, one line each (name, duration, faults,
description). Names are case-insensitive wherever a scenario is asked for; any scenario TOML
path works too (docs/scenarios.md)."""

from __future__ import annotations

import argparse
import json

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scenarios", help="list the built-in scenarios",
                       description=__doc__.split("\n\n")[0].replace("``", ""))
    p.add_argument("--json", action="store_true", help="one JSON object per scenario")
    p.set_defaults(func=run)


def _faults(sc) -> str:
    if not sc.faults:
        return "no fault"
    return "; ".join(f"{f.target} {f.kind} {f.magnitude:g} at {f.onset_s:g} s"
                     for f in sc.faults)


def run(args: argparse.Namespace) -> int:
    from turbojet_shared.scenario import builtin_scenarios, load_scenario

    rows = [load_scenario(n) for n in builtin_scenarios()]
    if args.json:
        for sc in rows:
            print(json.dumps({"name": sc.name, "duration_s": sc.duration_s,
                              "faults": [f.model_dump(mode="json") for f in sc.faults],
                              "description": sc.description}))
        return 0
    width = max(len(sc.name) for sc in rows)
    for sc in rows:
        print(f"{sc.name:<{width}}  {sc.duration_s:5g} s  {_faults(sc)}")
        if sc.description:
            print(f"{'':<{width}}  {sc.description}")
    return 0
