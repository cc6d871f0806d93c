"""``turbojet``: the umbrella command line. A parser and a short ``main`` over the library."""

from __future__ import annotations

import argparse
import sys

from turbojet.commands import (
    bench,
    drill,
    envelope,
    linearize,
    montecarlo,
    report,
    run,
    simulate,
)
from turbojet_shared.model import ModelError
from turbojet_shared.scenario import ScenarioError

__all__ = ["build_parser", "main"]

COMMANDS = [simulate, montecarlo, run, report, drill, linearize, envelope, bench]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="turbojet",
        description="Turbojet fault diagnosis and fault-tolerant control (Han 2023): "
        "offline simulation, Monte Carlo, the CAN rig and drills.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for mod in COMMANDS:
        mod.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ScenarioError, ModelError) as exc:
        print(f"turbojet: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("turbojet: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
