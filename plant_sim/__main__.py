"""``python -m plant_sim``: the plant-simulator process (see :mod:`plant_sim.process`).

    python -m plant_sim --bus socketcan:vcan0 --mode realtime --scenario paper-actuator --drills
    python -m plant_sim --bus remote:ws://127.0.0.1:54701 --mode lockstep --scenario nominal

``--duration`` defaults to the scenario's; ``--duration 0`` runs until signalled (realtime; the
schedule's last levels stay in force). Exit codes: 0 done or signalled, 1 bus could not be
opened or runtime error, 2 bad arguments, scenario, key file, DBC or ``TURBOJET_*`` variable,
3 lockstep stopped (no ECU, or the ECU gone: after its fail-safe), 4 the bus died during the run.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from pydantic import ValidationError

from plant_sim.control import HANDOVER_S
from turbojet_shared.bus import SPEC_HELP, environ_bus_default
from turbojet_shared.cliargs import (
    HelpFormatter,
    add_hardware_options,
    add_version,
    bus_arg,
    cpus_arg,
    format_validation_error,
    nonnegative_float_arg,
    periods_arg,
    positive_float_arg,
    seed_arg,
)
from turbojet_shared.scenario import DRILL_MAX_BIAS, DRILL_MAX_LOSS, MAX_BIAS

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m plant_sim",
                                description="Turbojet plant simulator process (100 Hz).",
                                epilog="Environment: TURBOJET_BUS (default --bus), "
                                "TURBOJET_KEY_FILE, TURBOJET_DRILL_KEY_FILE (the keys). Exit "
                                "codes: 0 done, 1 bus or runtime error, 2 bad input, 3 lockstep "
                                "without an ECU, 4 the bus died.",
                                formatter_class=HelpFormatter)
    add_version(p)
    p.add_argument("--bus", type=bus_arg, default=environ_bus_default(),
                   help=f"{SPEC_HELP} (default $TURBOJET_BUS or auto)")
    p.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime",
                   help="realtime: 10 ms sample clock; lockstep: each sample waits for its "
                   "command")
    p.add_argument("--scenario", default="nominal", help="built-in name or scenario TOML")
    p.add_argument("--seed", type=seed_arg, default=None, help="override the scenario's seed")
    p.add_argument("--drills", action="store_true", help="accept TESTER_DRILL frames (once armed)")
    p.add_argument("--model", default="linear", metavar="linear|clm|clm-physical|TOML",
                   help="truth model: 'linear' (the ECU's design model, default), 'clm' (the "
                   "component-level model, trimmed at the scenario's first reference speed), "
                   "'clm-physical' (the same with a rotor of this engine's size) or "
                   "an engine TOML (linear)")
    p.add_argument("--b-drift", type=float, default=0.0, metavar="X",
                   help="clm: the fuel-path gain drifts by X per minute (default 0)")
    p.add_argument("--b-scale", type=positive_float_arg, default=1.0, metavar="X",
                   help="fuel-path gain of the plant (default 1): linear, B and D times X; "
                   "clm, the fuel reaching the burner times X")
    add_hardware_options(p, prefix="")
    p.add_argument("--duration", type=nonnegative_float_arg, default=None, metavar="S",
                   help="seconds of samples (default: the scenario's; 0: until signalled)")
    p.add_argument("--start-tick", type=periods_arg(0, 10**9), default=0, metavar="K",
                   help="resume a run at sample K (a restarted plant process, e.g. `turbojet "
                   "run --restart-plant`): the faults in force then, the engine trimmed at "
                   "the reference of that time with the loss in force; its Ticks go on from "
                   "K (default 0: the run's start)")
    p.add_argument("--start-tick-at", type=positive_float_arg, default=None, metavar="UNIX_S",
                   help="realtime, with --start-tick: the wall-clock time (s since the epoch) "
                   "at which K was the run's sample; the plant resumes that many periods "
                   "later (the run goes on while it starts: about 1.6 s here)")
    p.add_argument("--lockstep-timeout", type=positive_float_arg, default=5.0, metavar="S",
                   help="lockstep: stop when no fuel command answers a sample within S")
    p.add_argument("--startup-timeout", type=positive_float_arg, default=60.0, metavar="S",
                   help="lockstep: how long to wait for the ECU to appear")
    p.add_argument("--stale-periods", type=positive_float_arg, default=3.0,
                   help="realtime: hold + FuelCmdStale after this many periods without command")
    p.add_argument("--cmd-deadline-periods", type=periods_arg(0, 32767), default=None,
                   metavar="N",
                   help="apply a fuel command only while it answers one of the last N+1 "
                   "samples (its Tick at most N periods old; default "
                   "plant_sim.process.CMD_DEADLINE_PERIODS, 2); older ones are refused as late")
    p.add_argument("--bus-quiet-periods", type=periods_arg(1, 100_000), default=10,
                   metavar="N",
                   help="no frame at all for N periods (after the first) -> a bus_quiet "
                   "event (default 10)")
    p.add_argument("--handover-s", type=positive_float_arg, default=HANDOVER_S, metavar="S",
                   help="one controller in charge: the valve obeys the ECU session of the "
                   "first command and hands over to another only when that one has sent no "
                   "command for S seconds; meanwhile the other's commands are refused and "
                   f"raise the second_controller alarm (default {HANDOVER_S})")
    p.add_argument("--failsafe-s", type=positive_float_arg, default=0.1, metavar="S",
                   help="no valid fuel command for S seconds -> fail-safe schedule to idle "
                   "(default 0.1)")
    p.add_argument("--failsafe-rate", type=positive_float_arg, default=50.0, metavar="G_S2",
                   help="fail-safe ramp towards idle fuel, g/s per s (default 50)")
    p.add_argument("--arm-window", type=positive_float_arg, default=60.0, metavar="S",
                   help="an INJECT or CLEAR must follow its ARM within S seconds (default 60)")
    p.add_argument("--drill-injects-per-arm", type=periods_arg(1, 1000), default=1,
                   metavar="N", help="INJECTs one ARM allows (default 1: ARM before each)")
    p.add_argument("--drill-max-loss", type=nonnegative_float_arg, default=DRILL_MAX_LOSS,
                   metavar="X", help="largest actuator loss a drill may inject, 0..1 "
                   f"(default {DRILL_MAX_LOSS})")
    p.add_argument("--drill-max-bias", type=nonnegative_float_arg, default=DRILL_MAX_BIAS,
                   metavar="X", help=f"largest |sensor bias| a drill may inject, 0..{MAX_BIAS} "
                   f"(default {DRILL_MAX_BIAS})")
    p.add_argument("--drill-max-rate", type=periods_arg(1, 1000), default=5, metavar="N",
                   help="accepted drills per second at most (default 5; more are refused: "
                   "each is an audit line)")
    p.add_argument("--drill-audit", type=Path, default=None, metavar="FILE",
                   help="append a JSON line per drill to FILE (0600): the drill key's id, the "
                   "command, the answer, UTC time and sample (every accepted drill; also in "
                   "the log as 'drill' events)")
    p.add_argument("--no-drill-receiver", action="store_true",
                   help="production bench: no drill receiver at all -- TESTER_DRILL is not "
                   "subscribed, parsed, answered or logged, no drill key is loaded (excludes "
                   "--drills, --drill-key-file, --drill-audit)")
    p.add_argument("--key-file", default=None, metavar="FILE",
                   help="SecOC bus key (default $TURBOJET_KEY_FILE, systemd credential "
                   "turbojet-secoc.key, else the per-user development key)")
    p.add_argument("--drill-key-file", default=None, metavar="FILE",
                   help="SecOC drill key (default $TURBOJET_DRILL_KEY_FILE, systemd credential "
                   "turbojet-drill.key, else the per-user development drill key)")
    p.add_argument("--realtime-priority", type=int, default=None, metavar="N",
                   help="SCHED_FIFO priority 1..99 (needs CAP_SYS_NICE)")
    p.add_argument("--cpu", type=cpus_arg, default=None, metavar="N[,M]", help="pin to CPU(s)")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default="info",
                   help="structlog level")
    return p


def _open_audit(path: Path):
    """The drill audit trail, appended: a regular file of this user, made 0600 (a link, a FIFO
    or a device is refused: an audit must land in a file nobody else reads)."""
    import stat

    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW
                 | os.O_NONBLOCK, 0o600)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ValueError("not a regular file")
        if stat.S_IMODE(st.st_mode) & 0o077:
            os.fchmod(fd, 0o600)
        os.set_blocking(fd, True)
        return os.fdopen(fd, "a", encoding="utf-8")
    except BaseException:
        os.close(fd)
        raise


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from turbojet_shared.environ import environment_error

    env_error = environment_error()
    if env_error:
        print(f"plant_sim: {env_error}", file=sys.stderr)
        return 2
    if args.duration == 0 and args.mode == "lockstep":
        parser.error("--duration 0 (run until signalled) is for realtime mode")
    if args.no_drill_receiver:
        given = [f for f, v in (("--drills", args.drills),
                                ("--drill-key-file", args.drill_key_file),
                                ("--drill-audit", args.drill_audit)) if v]
        if given:
            parser.error(f"--no-drill-receiver excludes {', '.join(given)}")

    from turbojet_shared.keys import KeyFileError, find_key, key_id, log_key
    from turbojet_shared.model import ModelError
    from turbojet_shared.realtime import DT, StopFlag, config_realtime_process, configure_logging
    from turbojet_shared.scenario import ScenarioError, load_scenario
    from turbojet_shared.wire.codec import DbcError
    from turbojet_shared.wire.secoc import KeyRing

    try:
        scenario = load_scenario(args.scenario)
        from plant_sim.build import PlantOptions
        from plant_sim.frames import DrillState
        from plant_sim.process import PlantLoop, PlantProcess, receive_ids
        from turbojet_shared.cliargs import hardware_conditions
        from turbojet_shared.wire.check import check_contract

        duration = scenario.duration_s if args.duration is None else args.duration
        ticks = None if duration == 0 else max(1, round(duration / DT))
        try:
            drills = DrillState(enabled=args.drills, arm_window_s=args.arm_window,
                                injects_per_arm=args.drill_injects_per_arm,
                                max_loss=args.drill_max_loss, max_bias=args.drill_max_bias,
                                max_per_s=args.drill_max_rate)
        except ValueError as exc:
            raise ScenarioError(f"drill policy: {exc}") from None
        loop = PlantLoop(scenario, args.seed, drills,
                         plant=PlantOptions(model=args.model, b_scale=args.b_scale,
                                            b_drift_per_min=args.b_drift,
                                            conditions=hardware_conditions(args)),
                         start_k=args.start_tick)
        check_contract(loop.core.fuel)
        if ticks is not None and args.start_tick >= ticks:
            raise ScenarioError(f"--start-tick {args.start_tick} is at or beyond the run's "
                                f"end ({ticks} samples)")
        if args.start_tick:  # the resumed engine must exist (a trim the CLM can find)
            try:
                loop.start()
            except ValueError as exc:  # (ClmError is one)
                raise ScenarioError(f"--start-tick {args.start_tick}: {exc}") from None
        ids = receive_ids(not args.no_drill_receiver)
    except (ScenarioError, ModelError, DbcError) as exc:
        print(f"plant_sim: {exc}", file=sys.stderr)
        return 2
    except ValidationError as exc:  # the plant options (e.g. --b-drift without --model clm)
        print(f"plant_sim: {format_validation_error('invalid plant options:', exc)}",
              file=sys.stderr)
        return 2
    try:  # both keys before anything is logged: a refusal is the one line on stderr
        bus_key = find_key("bus", args.key_file)
        # fail closed: a named drill key that cannot be used is an error, drills on or off
        drill_key = None if args.no_drill_receiver else find_key("drill", args.drill_key_file)
    except KeyFileError as exc:
        print(f"plant_sim: {exc}", file=sys.stderr)
        return 2
    log = configure_logging(args.log_level, "plant")
    log_key(log, bus_key, "bus")
    if drill_key is None:
        log.info("drill_receiver_removed", hint="TESTER_DRILL is neither subscribed nor "
                 "handled; no drill key loaded")
    else:
        log_key(log, drill_key, "drill")
    keys = KeyRing(bus_key.keys, None if drill_key is None else drill_key.keys, node="PLANT")
    audit = None
    if args.drill_audit is not None:
        try:
            audit = _open_audit(args.drill_audit)
        except (OSError, ValueError) as exc:
            print(f"plant_sim: --drill-audit {args.drill_audit} cannot be written: "
                  f"{getattr(exc, 'strerror', None) or exc}", file=sys.stderr)
            return 2
    stop = StopFlag().install()
    config_realtime_process(args.cpu, args.realtime_priority, log)

    from turbojet_shared.bus import run_on_bus

    def body(bus) -> int:
        proc = PlantProcess(loop, bus, mode=args.mode, ticks=ticks,
                            lockstep_timeout=args.lockstep_timeout,
                            startup_timeout=args.startup_timeout,
                            stale_periods=args.stale_periods, log=log, keys=keys,
                            failsafe_s=args.failsafe_s, failsafe_rate=args.failsafe_rate,
                            bus_quiet_periods=args.bus_quiet_periods,
                            handover_s=args.handover_s, start_at=args.start_tick_at,
                            drill_receiver=not args.no_drill_receiver, drill_audit=audit,
                            drill_key_id=None if drill_key is None else key_id(drill_key.key),
                            **({} if args.cmd_deadline_periods is None else
                               {"cmd_deadline_periods": args.cmd_deadline_periods}))
        return proc.run(stop)

    try:
        return run_on_bus("plant_sim", args.bus, ids, log, body)
    finally:
        if audit is not None:
            try:
                audit.close()
            except OSError as exc:  # a full disk: said, not a traceback
                log.error("drill_audit_failed", error=str(exc))

if __name__ == "__main__":
    sys.exit(main())
