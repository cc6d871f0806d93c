"""``python -m ecu``: the ECU process (see :mod:`ecu.process` and :mod:`ecu.settings`).

    python -m ecu --bus remote:ws://127.0.0.1:54701 --mode lockstep --scenario paper-actuator
    python -m ecu --config config/ecu.toml --realtime-priority 50 --cpu 1

Options given here override the settings file and the ``TURBOJET_ECU_*`` environment.
Exit codes: 0 stopped normally (signal or --duration), 1 bus could not be opened or runtime
error, 2 bad settings (a bad field, an unknown ``TURBOJET_*`` variable, a bad key file or DBC),
4 the bus died during the run (one line, ``bus_lost`` event).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from turbojet_shared.bus import SPEC_HELP
from turbojet_shared.cliargs import HelpFormatter, add_version, cpus_arg

__all__ = ["build_parser", "main"]


def _environment_help() -> str:
    """The epilog: every setting as a ``TURBOJET_ECU_*`` variable, and the shared ones."""
    from ecu.settings import ENV_PREFIX, EcuSettings

    names = ", ".join(ENV_PREFIX + n.upper() for n in EcuSettings.model_fields)
    return (
        "Settings, lowest to highest priority: defaults, --config FILE, the environment, "
        "these options.\n\n"
        f"Environment: {names}; nested with '__', e.g. {ENV_PREFIX}CORE__FTC=false, "
        f"{ENV_PREFIX}CORE__PI__KP=0.01.\n\n"
        "Also TURBOJET_BUS (default --bus), TURBOJET_KEY_FILE (the bus key). An unknown "
        "TURBOJET_* variable is an error (exit 2).\n\n"
        "Exit codes: 0 stopped, 1 bus or runtime error, 2 bad settings, 4 the bus died.")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m ecu", description="Turbojet ECU process (100 Hz).",
                                epilog=_environment_help(), formatter_class=HelpFormatter)
    add_version(p)
    p.add_argument("--config", type=Path, default=None,
                   help="settings file (TOML, or JSON by suffix); core config under [core]")
    p.add_argument("--bus", default=None, help=SPEC_HELP)
    p.add_argument("--mode", choices=("realtime", "lockstep"), default=None,
                   help="realtime: step each set on arrival, 10 ms watchdog; lockstep: "
                   "frame-driven (settings default: realtime)")
    p.add_argument("--scenario", default=None, help="scenario whose RPM reference to track")
    p.add_argument("--controller", choices=("pi", "pi-rec", "smc"), default=None,
                   help="speed controller (settings default: smc)")
    p.add_argument("--no-ftc", action="store_true", default=None,
                   help="no reconfiguration/reconstruction")
    p.add_argument("--sensor-fd", choices=("glr", "pam"), default=None,
                   help="sensor FD method driving the decisions (settings default: glr)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (lockstep: after S/0.01 steps)")
    p.add_argument("--realtime-priority", type=int, default=None, metavar="N",
                   help="SCHED_FIFO priority 1..99 (needs CAP_SYS_NICE)")
    p.add_argument("--cpu", type=cpus_arg, default=None, metavar="N[,M]", help="pin to CPU(s)")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default=None,
                   help="structlog level (settings default: info)")
    p.add_argument("--key-file", default=None, metavar="FILE",
                   help="SecOC bus key (32 hex digits); default $TURBOJET_KEY_FILE, systemd "
                   "credential turbojet-secoc.key, else the per-user development key")
    return p


def overrides(args: argparse.Namespace) -> dict:
    """The settings given on the command line (nothing for options left out)."""
    out: dict = {}
    for opt, key in (("bus", "bus"), ("mode", "mode"), ("scenario", "scenario"),
                     ("duration", "duration_s"), ("realtime_priority", "realtime_priority"),
                     ("cpu", "cpus"), ("log_level", "log_level"), ("key_file", "key_file")):
        v = getattr(args, opt)
        if v is not None:
            out[key] = v
    core: dict = {}
    if args.controller is not None:
        core["controller"] = args.controller
    if args.no_ftc:
        core["ftc"] = False
    if args.sensor_fd is not None:
        core["sensor_fd"] = args.sensor_fd
    if core:
        out["core"] = core
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from turbojet_shared.environ import environment_error
    from turbojet_shared.keys import KeyFileError, load_keyring
    from turbojet_shared.model import ModelError
    from turbojet_shared.scenario import ScenarioError, load_scenario
    from turbojet_shared.wire.codec import DbcError

    env_error = environment_error()
    if env_error:
        print(f"ecu: {env_error}", file=sys.stderr)
        return 2
    from ecu.plausibility import PlausibilityError, load_limits
    from ecu.settings import SettingsError, load_settings

    try:
        settings = load_settings(args.config, **overrides(args))
        scenario = load_scenario(settings.scenario)
        from ecu.core import design_model
        from turbojet_shared.model import TS
        from turbojet_shared.wire.check import check_contract

        check_contract(design_model(settings.core, TS).fuel)
        load_limits()
    except (SettingsError, ScenarioError, ModelError, DbcError, PlausibilityError) as exc:
        print(f"ecu: {exc}", file=sys.stderr)
        return 2

    from turbojet_shared.realtime import StopFlag, config_realtime_process, configure_logging

    log = configure_logging(settings.log_level, "ecu")
    try:
        keys = load_keyring(settings.key_file, bus=True, log=log, node="ECU")
    except KeyFileError as exc:
        print(f"ecu: {exc}", file=sys.stderr)
        return 2
    stop = StopFlag().install()
    config_realtime_process(settings.cpus, settings.realtime_priority, log)

    from ecu.process import EcuProcess, receive_ids
    from turbojet_shared.bus import run_on_bus

    return run_on_bus("ecu", settings.bus, receive_ids(), log,
                      lambda bus: EcuProcess(settings, bus, log, scenario, keys).run(stop))


if __name__ == "__main__":
    sys.exit(main())
