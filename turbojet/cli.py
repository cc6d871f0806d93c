"""``turbojet``: the umbrella command line. A parser and a short ``main`` over the library."""

from __future__ import annotations

import argparse
import sys

from turbojet.commands import (
    bench,
    broker,
    campaign,
    drill,
    envelope,
    linearize,
    monitor,
    montecarlo,
    replay,
    report,
    run,
    scenarios,
    simulate,
)
from turbojet_shared.cliargs import HelpFormatter, add_version
from turbojet_shared.model import ModelError
from turbojet_shared.scenario import ScenarioError

__all__ = ["build_parser", "main"]

COMMANDS = [simulate, montecarlo, campaign, run, report, monitor, replay, drill, broker, scenarios,
            linearize, envelope, bench]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="turbojet",
        description="Turbojet fault diagnosis and fault-tolerant control (Han 2023): "
        "offline simulation, Monte Carlo, the CAN rig and drills.",
    )
    add_version(parser)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for mod in COMMANDS:
        mod.add_parser(sub)
    _polish(parser)
    return parser


def _polish(parser: argparse.ArgumentParser) -> None:
    """Every (sub)command's help shows the defaults."""
    parser.formatter_class = HelpFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for p in action.choices.values():
                _polish(p)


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
