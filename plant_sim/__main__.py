"""``python -m plant_sim``: the plant-simulator process (see :mod:`plant_sim.process`).

    python -m plant_sim --bus socketcan:vcan0 --mode realtime --scenario paper-actuator --drills
    python -m plant_sim --bus remote:ws://127.0.0.1:54701 --mode lockstep --scenario nominal

``--duration`` defaults to the scenario's; ``--duration 0`` runs until signalled (realtime; the
schedule's last levels stay in force). Exit codes: 0 done or signalled, 1 bus/runtime error,
2 bad arguments or scenario, 3 lockstep stopped (no ECU, or no answer within the timeout).
"""

from __future__ import annotations

import argparse
import sys

from turbojet_shared.bus import SPEC_HELP, environ_bus_default
from turbojet_shared.cliargs import bus_arg, cpus_arg, positive_float_arg, seed_arg

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m plant_sim",
                                description="Turbojet plant simulator process (100 Hz).")
    p.add_argument("--bus", type=bus_arg, default=environ_bus_default(),
                   help=f"{SPEC_HELP} (default $TURBOJET_BUS or auto)")
    p.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--scenario", default="nominal", help="built-in name or scenario TOML")
    p.add_argument("--seed", type=seed_arg, default=None, help="override the scenario's seed")
    p.add_argument("--drills", action="store_true", help="accept TESTER_DRILL frames (once armed)")
    p.add_argument("--model", default="linear", metavar="linear|clm|TOML",
                   help="truth model: 'linear' (the ECU's design model, default), 'clm' (the "
                   "component-level model, trimmed at the scenario's first reference speed) or "
                   "an engine TOML (linear)")
    p.add_argument("--b-scale", type=positive_float_arg, default=1.0, metavar="X",
                   help="fuel-path gain of the plant (default 1): linear, B and D times X; "
                   "clm, the fuel reaching the burner times X")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="seconds of samples (default: the scenario's; 0: until signalled)")
    p.add_argument("--lockstep-timeout", type=float, default=5.0, metavar="S",
                   help="lockstep: stop when no fuel command answers a sample within S")
    p.add_argument("--startup-timeout", type=float, default=60.0, metavar="S",
                   help="lockstep: how long to wait for the ECU to appear")
    p.add_argument("--stale-periods", type=float, default=3.0,
                   help="realtime: hold + FuelCmdStale after this many periods without command")
    p.add_argument("--realtime-priority", type=int, default=None, metavar="N")
    p.add_argument("--cpu", type=cpus_arg, default=None, metavar="N[,M]")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default="info")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.duration is not None and args.duration < 0:
        parser.error("--duration must be >= 0")
    if args.duration == 0 and args.mode == "lockstep":
        parser.error("--duration 0 (run until signalled) is for realtime mode")

    from turbojet_shared.realtime import DT, StopFlag, config_realtime_process, configure_logging
    from turbojet_shared.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"plant_sim: {exc}", file=sys.stderr)
        return 2
    log = configure_logging(args.log_level, "plant")
    stop = StopFlag().install()
    config_realtime_process(args.cpu, args.realtime_priority, log)

    from plant_sim.frames import DrillState
    from plant_sim.process import RECEIVE_IDS, PlantLoop, PlantProcess
    from turbojet_shared.bus import run_on_bus

    duration = scenario.duration_s if args.duration is None else args.duration
    ticks = None if duration == 0 else max(1, round(duration / DT))
    from turbojet_shared.model import ModelError

    try:
        from plant_sim.build import PlantOptions

        loop = PlantLoop(scenario, args.seed, DrillState(enabled=args.drills),
                         plant=PlantOptions(model=args.model, b_scale=args.b_scale))
    except ModelError as exc:
        print(f"plant_sim: {exc}", file=sys.stderr)
        return 2
    def body(bus) -> int:
        proc = PlantProcess(loop, bus, mode=args.mode, ticks=ticks,
                            lockstep_timeout=args.lockstep_timeout,
                            startup_timeout=args.startup_timeout,
                            stale_periods=args.stale_periods, log=log)
        return proc.run(stop)

    return run_on_bus("plant_sim", args.bus, RECEIVE_IDS, log, body)

if __name__ == "__main__":
    sys.exit(main())
