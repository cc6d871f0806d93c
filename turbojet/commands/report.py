"""``turbojet report LOG --out DIR``: metrics.json, trace.csv and figures from a recorded bus log.

The outputs go to ``--out`` (default ``report/`` beside the log, so a rig's own outputs are
never replaced); a folder that already holds report outputs is refused unless ``--force``.

The log alone gives the columns (:mod:`turbojet.logdecode`). For the metrics:

* the scenario (name and fault entries the per-fault metrics are computed for) comes from
  ``--scenario`` (cut to the log's length); without it, it is reconstructed from the log's
  truth frames: one entry per change of a true fault level (drills included), name = the log
  file's stem, so any log gets metrics;
* controller, FTC and sensor-FD method come from the log's ECU_STATUS bits (what ran); the rest
  of the ECU config (thresholds drawn in the figures) from ``--ecu-config`` or the defaults;
* the seed is ``--seed``, else the scenario's (a log does not carry it).

``metrics.json`` has the keys of ``turbojet simulate`` plus ``timing`` (ECU_TIMING statistics)
and ``frames`` (``rx``, ``accepted``, ``rejected`` by reason, counts per message, lost frames,
missing ticks).

``turbojet report --verify DIR`` checks a ``turbojet run`` folder against the manifest the run
signed (:mod:`turbojet.evidence`): one line per file that changed, went missing or is not
covered; exit 0 when every signed file is as the run wrote it, 1 otherwise.

Every frame is authenticated (SecOC) before it is used: with ``--key-file`` (and
``--drill-key-file``), else the keys ``turbojet run`` left beside the log (``secoc.key``,
``drill.key``), else ``$TURBOJET_KEY_FILE`` / the per-user development key. A log none of whose
frames authenticates is refused with a line that says so.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from turbojet.commands.guard import guarded
from turbojet_shared.cliargs import seed_arg
from turbojet_shared.keys import KeyFileError, find_key, read_key_set
from turbojet_shared.model import TS
from turbojet_shared.scenario import Scenario, ScenarioError, load_scenario
from turbojet_shared.wire.secoc import KeyRing

if TYPE_CHECKING:  # the decoding and the figures load when a report is made, not at start
    from ecu.config import EcuConfig
    from turbojet.logdecode import DecodedLog


__all__ = ["add_parser", "outputs_from_log", "run", "summary", "truncate_scenario"]


def _key_id_arg(text: str) -> str:
    t = text.strip().lower()
    if len(t) != 16 or any(c not in "0123456789abcdef" for c in t):
        raise argparse.ArgumentTypeError(f"a record key id is 16 hex digits, got {text!r}")
    return t


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="metrics, trace and figures from a recorded bus log")
    p.add_argument("log", type=Path, nargs="?", default=None,
                   help="bus log (candump -l format, e.g. DIR/bus.log)")
    p.add_argument("--verify", type=Path, default=None, metavar="DIR",
                   help="instead of a report: check a `turbojet run` folder against its signed "
                   "manifest and name every file that changed (exit 0 intact, 1 changed)")
    p.add_argument("--record-key-file", type=Path, default=None, metavar="FILE",
                   help="with --verify: the run's record key (default DIR/record.key)")
    p.add_argument("--expect-key-id", type=_key_id_arg, default=None, metavar="ID",
                   help="with --verify: the record_key_id the run printed (16 hex digits); "
                   "a manifest signed with any other key fails")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: report/ beside the log); a folder that already "
                        "holds outputs is refused without --force")
    p.add_argument("--force", action="store_true",
                   help="overwrite the outputs (metrics.json, trace.csv, figures) in --out")
    p.add_argument("--scenario", default=None,
                   help="scenario the log ran (name/faults for the metrics); default: "
                        "reconstructed from the truth frames")
    p.add_argument("--seed", type=seed_arg, default=None, help="seed to report (default: scenario's)")
    p.add_argument("--ecu-config", type=Path, default=None, help="ECU core config TOML")
    p.add_argument("--key-file", type=Path, default=None,
                   help="SecOC bus key of the run (default: secoc.key beside the log, then "
                   "$TURBOJET_KEY_FILE, then the development key)")
    p.add_argument("--drill-key-file", type=Path, default=None,
                   help="SecOC drill key (default: drill.key beside the log, if there)")
    p.set_defaults(func=run)


def log_keys(log: Path, key_file: Path | None, drill_key_file: Path | None,
             key_dir: Path | None = None) -> KeyRing:
    """The keys to authenticate ``log`` with (see the module docstring). A ``secoc.key`` /
    ``drill.key`` beside the log, or in ``key_dir``, is that run's key: anything there by
    that name (a FIFO, a dangling link) is read -- and refused -- never passed over for the
    development key; ``key_dir`` must hold its ``secoc.key``."""
    where = log.parent if key_dir is None else key_dir
    try:
        if key_file is None and (key_dir is not None
                                 or os.path.lexists(where / "secoc.key")):
            key_file = where / "secoc.key"
        bus = find_key("bus", key_file).keys
        drill = None
        if drill_key_file is None and os.path.lexists(where / "drill.key"):
            drill_key_file = where / "drill.key"
        if drill_key_file is not None:
            drill = read_key_set(drill_key_file, "drill key file")
    except KeyFileError as exc:
        raise ScenarioError(str(exc)) from None
    return KeyRing(bus, drill)


def truncate_scenario(scenario: Scenario, duration_s: float) -> Scenario:
    """The scenario cut to ``duration_s``: faults from then on dropped (what a shorter run,
    ``--duration`` or an interrupted one, actually went through)."""
    if duration_s >= scenario.duration_s - 1e-9:
        return scenario
    return scenario.model_copy(update={
        "duration_s": duration_s,
        "faults": [f for f in scenario.faults if f.onset_s < duration_s - 1e-9],
    })


def with_log_faults(scenario: Scenario, cols: dict) -> Scenario:
    """``scenario`` plus every fault level change its truth columns show that none of its own
    entries explains (same target, onset within 1.5 ticks): the drills of a run."""
    from turbojet.logdecode import scenario_from_columns

    seen = scenario_from_columns(cols).faults
    own = scenario.faults

    def explained(f) -> bool:  # an entry of the scenario's at that tick, or inside its ramp
        return any(g.target == f.target and g.onset_s - 1.5 * TS <= f.onset_s
                   <= g.onset_s + g.ramp_s + 1.5 * TS for g in own)

    extra = [f for f in seen if not explained(f)]
    if not extra:
        return scenario
    return scenario.model_copy(update={"faults": sorted([*own, *extra],
                                                        key=lambda f: f.onset_s)})


def outputs_from_log(
    log: Path,
    out: Path,
    scenario: Scenario | None,
    config: EcuConfig,
    seed: int | None,
    extra: dict[str, Any] | None = None,
    decoded: DecodedLog | None = None,
    keys: KeyRing | None = None,
    log_faults: bool = False,
) -> tuple[dict[str, Any], DecodedLog]:
    """Decode ``log`` (unless ``decoded`` is given; authenticated with ``keys``) and write
    the outputs into ``out``; returns (metrics, decoded). ``log_faults``: faults the log's
    truth frames show beyond the scenario's (drills) become fault entries too, so their
    detection is a detection, not a false alarm."""
    from turbojet.logdecode import decode_bus_log, scenario_from_columns
    from turbojet.report import write_outputs

    dec = decoded if decoded is not None else decode_bus_log(
        log, keys=keys, max_ticks=None if scenario is None else scenario.ticks)
    n = len(dec.cols["t"])
    if n == 0:
        fr = dec.frames
        if fr.get("rx") and not fr.get("accepted"):
            raise ScenarioError(f"{log}: none of its {fr['rx']} frames authenticates with the "
                                "bus key used (a log of another run? give --key-file)")
        raise ScenarioError(f"{log}: no complete tick (ECU_STATUS and PLANT_TRUTH_RPM) in the log")
    if scenario is None:
        scenario = scenario_from_columns(dec.cols, name=log.stem, seed=seed or 0)
    else:
        scenario = truncate_scenario(scenario, n * TS)
        if log_faults:
            scenario = with_log_faults(scenario, dec.cols)
    seed = scenario.seed if seed is None else seed
    metrics = write_outputs(dec.cols, scenario, config, seed, out,
                            {"timing": dec.timing, "frames": dec.frames,
                             "control": dec.control, "security": dec.security,
                             **(extra or {})})
    return metrics, dec


#: what a report writes (and so never overwrites unless told to)
OUTPUTS = ("metrics.json", "trace.csv", "response.png", "limiter.png")


def existing_outputs(out: Path) -> list[str]:
    """The report outputs already in ``out`` (figures ``fd_*.png`` included)."""
    if not out.is_dir():
        return []
    return sorted({p.name for p in out.iterdir()
                   if p.name in OUTPUTS or (p.name.startswith("fd_") and p.suffix == ".png")})


def summary(metrics: dict[str, Any], **more: Any) -> str:
    t = metrics.get("timing", {})
    fr = metrics.get("frames", {})
    return json.dumps({
        **more,
        "ticks": metrics["ticks"],
        "tracking": metrics["tracking"],
        "faults": metrics["faults"],
        "false_alarms": metrics["false_alarms"],
        "timing": {k: t.get(k) for k in ("lateness_us", "latency_us", "compute_us", "apply_us",
                                         "overruns", "applied_late_fraction", "ticks_per_s")},
        "frames": {k: fr.get(k) for k in ("rx", "accepted", "rejected", "lost",
                                          "ticks_missing_ecu", "ecu_hold_batches")},
        **({"recorder": metrics["recorder"]} if "recorder" in metrics else {}),
    }, indent=2)


def verify(folder: Path, key_file: Path | None, expect_key_id: str | None = None) -> int:
    """``report --verify DIR``: one line per finding (stdout), 0 intact, 1 not."""
    from turbojet.evidence import verify_run

    if not folder.is_dir():
        raise ScenarioError(f"--verify {folder}: not a folder")
    try:
        verdict = verify_run(folder, key_file, expect_key_id)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    for line in verdict.lines(folder):
        print(line)
    return 0 if verdict.ok else 1


def run(args: argparse.Namespace) -> int:
    if args.verify is not None:
        if args.log is not None:
            raise ScenarioError("--verify DIR checks a run folder: give it without a LOG")
        return verify(args.verify, args.record_key_file, args.expect_key_id)
    if args.record_key_file is not None or args.expect_key_id is not None:
        raise ScenarioError("--record-key-file and --expect-key-id are for --verify")
    log: Path | None = args.log
    if log is None:
        raise ScenarioError("give a bus LOG to report on (or --verify DIR)")
    if not log.is_file():
        raise ScenarioError(f"bus log {log} does not exist")
    from turbojet.logdecode import decode_bus_log
    from turbojet.runs import load_ecu_config
    from turbojet_shared.environ import environment_error

    if (env_error := environment_error()) is not None:
        raise ScenarioError(env_error)
    out = args.out or log.parent / "report"
    taken = existing_outputs(out)
    if taken and not args.force:
        raise ScenarioError(f"{out} already holds {', '.join(taken)} (a run's outputs?); give "
                            "another --out, or --force to overwrite them")
    scenario = load_scenario(args.scenario) if args.scenario else None
    config = load_ecu_config(args.ecu_config)
    keys = log_keys(log, args.key_file, args.drill_key_file)
    try:
        dec = decode_bus_log(log, keys=keys,
                             max_ticks=None if scenario is None else scenario.ticks)
    except (ValueError, OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(
            f"bus log {log} is not a readable candump -l / python-can log: {exc}"
        ) from None
    if not dec.cols or len(next(iter(dec.cols.values()), [])) == 0:
        if dec.frames.get("rx") and not dec.frames.get("accepted"):
            raise ScenarioError(f"bus log {log}: none of its {dec.frames['rx']} frames "
                                "authenticates with the bus key used (a log of another run? "
                                "give --key-file)")
        raise ScenarioError(f"bus log {log} holds no complete tick of the turbojet DBC")
    if dec.ecu:  # what ran, from ECU_STATUS
        config = config.model_copy(update=dec.ecu)
    # faults the log's truth shows beyond the scenario's (drills) are faults of the run: their
    # detection is no false alarm (metrics judge healthiness by the fault entries)
    metrics, _ = outputs_from_log(log, out, scenario, config, args.seed, decoded=dec,
                                  log_faults=True)
    print(summary(metrics, out=str(out), log=str(log)))
    return 0


run = guarded(run)
