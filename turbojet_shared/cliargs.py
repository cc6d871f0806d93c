"""Argument types and error formatting shared by every command line of the project
(``turbojet``, ``python -m ecu``, ``python -m plant_sim``): one wording for one mistake."""

from __future__ import annotations

import argparse
import math

from pydantic import ValidationError

__all__ = ["HelpFormatter", "add_version", "bus_arg", "cpus_arg", "format_validation_error",
           "nonnegative_float_arg", "positive_float_arg", "project_version", "seed_arg"]

DISTRIBUTION = "turbojet-ftc"


def project_version() -> str:
    """The installed distribution's version (``pyproject.toml``), else ``0+unknown``."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(DISTRIBUTION)
    except PackageNotFoundError:
        return "0+unknown"


def add_version(parser: argparse.ArgumentParser) -> None:
    """``--version``: prints ``PROG VERSION`` and exits 0."""
    parser.add_argument("--version", action="version",
                        version=f"%(prog)s {project_version()} ({DISTRIBUTION})")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's help ends with its default (``(default: ...)``), except where there is
    none to show (None, a flag's False) or the help already names it; descriptions keep their
    line breaks."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS) \
                or not action.option_strings:
            return text
        return text + " (default: %(default)s)"

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        """Paragraphs (blank-line or line-break separated) wrapped to the width; lines that
        start indented (examples) kept as they are."""
        import textwrap

        out = []
        for block in text.split("\n\n"):
            lines = block.splitlines()
            if lines and all(ln.startswith(" ") for ln in lines):
                out.append("\n".join(indent + ln for ln in lines))
            else:
                out.append(textwrap.fill(" ".join(block.split()), width, initial_indent=indent,
                                         subsequent_indent=indent))
        return "\n\n".join(out)


def seed_arg(text: str) -> int:
    """``--seed``: a whole number >= 0 (numpy's generators need that)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seed must be a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"seed must be >= 0, got {value}")
    return value


def periods_arg(low: int, high: int):
    """A whole number of control periods in [low, high] (deadlines, silences)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected a whole number of periods, got {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected {low}..{high} periods, got {value}")
        return value

    parse.__name__ = "periods"
    return parse


def _finite_float(text: str, *, strict: bool) -> float:
    """A finite number above 0 (``strict``) or at least 0; the message says which."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and (value > 0.0 if strict else value >= 0.0)):
        bound = "> 0" if strict else ">= 0"
        raise argparse.ArgumentTypeError(f"expected a finite number {bound}, got {text!r}")
    return value


def positive_float_arg(text: str) -> float:
    """A finite number > 0 (scale factors)."""
    return _finite_float(text, strict=True)


def nonnegative_float_arg(text: str) -> float:
    """A finite number >= 0 (durations where 0 means "until signalled")."""
    return _finite_float(text, strict=False)


def cpus_arg(text: str) -> list[int]:
    """``--cpu``: ``N`` or ``N,M,...``."""
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--cpu wants N or N,M,..., got {text!r}") from None


def bus_arg(text: str) -> str:
    """``--bus``: a bus spec :func:`turbojet_shared.bus.parse_bus_spec` accepts (kept as text)."""
    from turbojet_shared.bus import BusSpecError, parse_bus_spec

    try:
        parse_bus_spec(text)
    except BusSpecError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def format_validation_error(
    title: str, err: ValidationError, *, unknown: str = "unknown field", show_input: bool = False
) -> str:
    """One line per problem: ``  field.path: what is wrong`` under ``title``."""
    lines = [title]
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "(top level)"
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = unknown
        elif e["type"] == "literal_error" or show_input:
            msg = f"{msg}, got {e.get('input')!r}"
        lines.append(f"  {loc}: {msg}")
    return "\n".join(lines)


#: The plant's hardware and health options: (flag without prefix, dest, help). ``turbojet``'s
#: commands spell them ``--plant-<flag>``, the plant process (``python -m plant_sim``) as its
#: other plant options, without the prefix; every default is None: the scenario's ``[plant]``
#: value, else the plant model's own (plant_sim.build.HARDWARE_DEFAULTS).
HARDWARE_OPTIONS = (
    ("health", "plant_health", ("component health, fractional: etac=-0.02,flowc=-0.03,"
     "etat=-0.02,flowt=-0.01 (CLM only; default: the scenario's [plant] health, else healthy)")),
    ("health-drift-per-h", "plant_health_drift_per_h", ("component health change per hour, "
     "the same form (CLM only)")),
    ("fuel-lag-s", "plant_fuel_lag_s", ("fuel system first-order lag, s (default: the "
     "scenario's, else 0)")),
    ("fuel-delay-s", "plant_fuel_delay_s", ("fuel system transport delay, s (default: the "
     "scenario's, else 0)")),
    ("t4-lag-s", "plant_t4_lag_s", ("EGT thermocouple time constant, s (default: the "
     "scenario's, else 0)")),
    ("p-lag-s", "plant_p_lag_s", ("P2/P4 transducers' time constant, s (default: the "
     "scenario's, else 0)")),
)


def health_arg(text: str) -> dict[str, float]:
    """``--plant-health``: ``name=fraction`` pairs, comma-separated (etac, flowc, etat, flowt)."""
    from turbojet_shared.scenario import HEALTH_PARAMS

    out: dict[str, float] = {}
    for part in (x.strip() for x in text.split(",")):
        if not part:
            continue
        name, sep, value = part.partition("=")
        name = name.strip()
        if not sep or name not in HEALTH_PARAMS:
            raise argparse.ArgumentTypeError(
                f"expected name=fraction with a name of {', '.join(HEALTH_PARAMS)}, got {part!r}")
        try:
            v = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a number, got {value!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{name}: expected a finite number, got {value!r}")
        out[name] = v
    return out


def add_hardware_options(p: argparse.ArgumentParser, prefix: str = "plant-") -> None:
    """The plant's health and hardware dynamics options (:data:`HARDWARE_OPTIONS`)."""
    for flag, dest, text in HARDWARE_OPTIONS:
        kind = health_arg if flag.startswith("health") else nonnegative_float_arg
        p.add_argument(f"--{prefix}{flag}", dest=dest, type=kind, default=None,
                       metavar="N=X,..." if kind is health_arg else "S", help=text)


def hardware_conditions(args: argparse.Namespace) -> dict:
    """The hardware options a command was given (the fields of a PlantConditions to set)."""
    out = {}
    for flag, dest, _ in HARDWARE_OPTIONS:
        v = getattr(args, dest, None)
        if v is not None:
            out[dest.removeprefix("plant_")] = v
    return out


def hardware_argv(args: argparse.Namespace) -> list[str]:
    """The same options for the plant process's command line (``python -m plant_sim``)."""
    out: list[str] = []
    for flag, dest, _ in HARDWARE_OPTIONS:
        v = getattr(args, dest, None)
        if v is None:
            continue
        text = ",".join(f"{k}={x!r}" for k, x in v.items()) if isinstance(v, dict) else repr(v)
        out += [f"--{flag}", text]
    return out
