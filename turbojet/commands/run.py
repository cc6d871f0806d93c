"""``turbojet run``: the CAN rig -- plant and ECU as separate processes on one bus, the whole bus
recorded to ``DIR/bus.log``, metrics computed from that log alone.

Sequence: resolve ``--bus`` (``auto``: vcan0 if up, else a loopback broker); start the broker
if needed (``DIR/broker.log``); open the recorder (an in-process bus + python-can's candump-format
writer); write the ECU's settings to ``DIR/ecu-settings.json`` and start ``python -m ecu``
(``DIR/ecu.log``); once its heartbeat is on the bus, start ``python -m plant_sim``
(``DIR/plant.log``), which runs the scenario's ticks (or ``--duration``). When the plant is
done, the ECU is stopped (SIGTERM), the recorder drains until both processes' STOPPING
heartbeats are in, then everything is closed. On Ctrl-C (or SIGTERM) the same happens at once;
children run in their own sessions and get SIGTERM when the rig dies, so none is left behind.

Keys: every run gets fresh SecOC keys, ``DIR/secoc.key`` (bus) and ``DIR/drill.key`` (drills),
mode 0600, named to the processes by path (ECU settings ``key_file``, plant ``--key-file``):
no key is ever on a command line. ``turbojet report`` and ``turbojet drill --key-dir DIR`` find
them there.

When the ECU dies during the run the rig keeps the plant running through its fail-safe (until
the plant logs ``fail_safe_idle``, at most ``FAILSAFE_WAIT_S`` after the loss; lockstep: plus
the lockstep timeout), then stops, names the ECU's exit code and exits 1 -- or, with
``--restart-ecu S``, starts it again S s later (``DIR/ecu.N.log``), resuming with the core the
dead one last saved (``DIR/ecu-state.nvm``, :mod:`ecu.nvm`). A plant that exits with a
non-zero code before the run's end is a failed run (exit 1) -- or, with ``--restart-plant S``,
started again S s later (``DIR/plant.N.log``) resuming the run (``plant_sim --start-tick``) at
the sample the run has reached: the last sample heard + 1, plus the periods since then in
realtime; the ECU sees a new plant Session and joins it. When the bus dies
(the broker gone), the processes end with exit code 4 and the rig says so in one line, exit 1.
A recorder that missed samples (fewer authentic ``PLANT_TRUTH_RPM`` frames than the plant says
it sent) makes the run exit 1 too, with one line: its outputs cover only part of the run.

Then ``DIR/metrics.json`` (the keys of ``turbojet simulate`` plus ``timing``, ``frames`` and
``recorder``),
``DIR/trace.csv`` and the figures are computed from ``DIR/bus.log`` (see ``turbojet report``).
With ``--drills``, ``DIR/drill-audit.jsonl``: one JSON line per drill the plant answered (every
accepted one), with the drill key's id, the command and answer, UTC time and sample.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can

from turbojet.commands.guard import guarded
from turbojet.commands.report import outputs_from_log, summary, truncate_scenario
from turbojet.commands.simulate import add_ecu_options, add_plant_options
from turbojet.evidence import MANIFEST, RECORD_KEY, sign_run, snapshot
from turbojet.proclog import last_event
from turbojet_shared.bus import (
    SPEC_HELP,
    Broker,
    BusSpecError,
    CandumpLogWriter,
    die_with_parent,
    environ_bus_default,
    fifo_priority,
    monotonic_us,
    open_bus,
    resolve_spec,
    start_broker,
)
from turbojet_shared.cliargs import (
    hardware_argv,
    nonnegative_float_arg,
    positive_float_arg,
    seed_arg,
)
from turbojet_shared.keys import KeyFileError, key_id, read_key_file, write_key_file
from turbojet_shared.realtime import DT, TickUnwrapper
from turbojet_shared.scenario import ScenarioError, load_scenario
from turbojet_shared.wire.codec import ECU_STREAMS, SYNC_MESSAGES, Parser, load_database
from turbojet_shared.wire.secoc import KeyRing

__all__ = ["add_parser", "run"]

ECU_HB, PLANT_HB, ECU_STATUS_ID = 0x700, 0x701, 0x300
#: the recorder hearing nothing for longer than this while the plant runs is a gap (s)
QUIET_S = 0.1
HB_STOPPING = 2
#: After the ECU died: how long the rig lets the plant run its fail-safe at most.
FAILSAFE_WAIT_S = 10.0
MAX_ECU_RESTARTS = 5
MAX_PLANT_RESTARTS = 5
#: the ECU's non-volatile memory in the output folder (a new run starts without one)
NVM_FILE = "ecu-state.nvm"
#: --duration 0: the scenario's length as far as the plant is concerned (it runs until stopped)
UNTIL_STOPPED_S = 1e6
KEY_FILES = {"bus": "secoc.key", "drill": "drill.key"}
#: with --drills: the plant's audit trail of the run's drills (plant_sim --drill-audit)
DRILL_AUDIT = "drill-audit.jsonl"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="the CAN rig: plant and ECU processes on a bus, bus.log, "
                                   "metrics from the log")
    p.add_argument("--scenario", required=True, help="built-in name or path to a scenario TOML")
    p.add_argument("--out", type=Path, default=None, help="output folder (default out/<scenario>)")
    p.add_argument("--record-key-file", type=Path, default=None, metavar="FILE",
                   help="sign the run's outputs (manifest.json) with this key, kept outside the "
                   "folder (default: a fresh DIR/record.key, which a folder writer could "
                   "replace: check the printed record_key_id with --expect-key-id)")
    p.add_argument("--bus", default=environ_bus_default(),
                   help=f"{SPEC_HELP} (default $TURBOJET_BUS or auto)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: deterministic, equals `turbojet simulate`; realtime: 100 Hz")
    p.add_argument("--duration", type=nonnegative_float_arg, default=None, metavar="S",
                   help="run the first S seconds of the scenario (default: all of it); 0: until "
                        "stopped (Ctrl-C / SIGTERM, then the outputs of what ran); beyond the "
                        "scenario's end only with --extend")
    p.add_argument("--extend", action="store_true",
                   help="a --duration beyond the scenario holds its last reference (and the "
                        "faults in force) for the rest")
    p.add_argument("--seed", type=seed_arg, default=None, help="override the scenario's seed")
    p.add_argument("--drills", action="store_true", help="plant accepts drills (turbojet drill)")
    p.add_argument("--lockstep-timeout", type=positive_float_arg, default=10.0, metavar="S",
                   help="plant stops when the ECU does not answer a sample within S")
    p.add_argument("--startup-timeout", type=positive_float_arg, default=300.0, metavar="S",
                   help="how long the ECU may take to come up (slow emulated VMs need minutes)")
    p.add_argument("--realtime-priority", type=int, default=None, metavar="N",
                   help="SCHED_FIFO priority of the rig's realtime processes: the ECU, the "
                        "plant and the broker (the bus's stand-in); needs CAP_SYS_NICE")
    p.add_argument("--cpu", default=None, metavar="N[,M]", help="pin the ECU to CPU(s)")
    p.add_argument("--restart-ecu", type=nonnegative_float_arg, default=None, metavar="S",
                   help="restart the ECU S seconds after it dies during the run (as a "
                        f"supervisor's Restart=on-failure; at most {MAX_ECU_RESTARTS} times): "
                        "the new ECU joins the running engine and the plant hands the valve "
                        "over to it; its log is ecu.N.log. Without it an ECU death ends the run")
    p.add_argument("--restart-plant", type=nonnegative_float_arg, default=None, metavar="S",
                   help="restart the plant S seconds after it failed (a non-zero exit before "
                        f"the run's end; at most {MAX_PLANT_RESTARTS} times): the new plant "
                        "resumes the run at the sample reached, trimmed at the reference of "
                        "that time with the faults in force (plant_sim --start-tick), the ECU "
                        "joins it; its log is plant.N.log. Without it a plant failure ends the "
                        "run")
    add_ecu_options(p)
    add_plant_options(p)
    p.set_defaults(func=run)


class _Watch(can.Listener):
    """Recorder-side view of the processes: authenticated heartbeats, progress, bus errors."""

    def __init__(self, keys: KeyRing) -> None:
        self.last_rx = time.monotonic()
        self.state: dict[int, int | None] = {ECU_HB: None, PLANT_HB: None}
        self.ecu_session: int | None = None
        self.status_frames = 0
        self.frames = 0
        self.truth_frames = 0  # authentic PLANT_TRUTH_RPM: one per sample the plant sent
        #: (start, length) of silences > QUIET_S between two samples heard (authentic truth
        #: frames): the plant's start-up and shutdown, heartbeats only, are no gap
        self.gaps: list[tuple[float, float]] = []
        self.last_truth: float | None = None
        self.last_k: int | None = None  # the newest sample heard (unwrapped truth Tick)
        self._unwrap = TickUnwrapper()
        #: authentic truth frames heard from each plant process of the run (--restart-plant)
        self.truth_by_plant: list[int] = [0]
        self.bus_error: str | None = None
        self._parser = Parser(names=["ECU_HEARTBEAT", "PLANT_HEARTBEAT", "PLANT_TRUTH_RPM",
                                     "PLANT_APPLIED"],
                              keys=keys, max_rejections=0,  # passive: learns the trips
                              streams=ECU_STREAMS)  # a second ECU: apart
        self._truth_id = load_database().get_message_by_name("PLANT_TRUTH_RPM").frame_id
        self._applied_id = load_database().get_message_by_name("PLANT_APPLIED").frame_id
        self._sync_ids = frozenset(load_database().get_message_by_name(n).frame_id
                                   for n in SYNC_MESSAGES)
        #: the sample the bus is at: the Tick of the latest authentic PLANT_APPLIED (the first
        #: frame of each sample), for :meth:`sim_clock`
        self.sample_k: int | None = None
        self._sample_unwrap = TickUnwrapper()
        #: the wall time sample 0 stands at: set when the first sample is heard (a process
        #: start-up of tens of seconds -- the vcan VM -- must not put the first samples'
        #: stamps that far behind their senders' freshness values)
        self._t0: float | None = None
        self._stamp = (None, 0)  # (the sample's time, frames stamped in it)

    def sim_clock(self) -> float:
        """A lockstep log's stamp: the wall time of the first sample + k x 10 ms of the sample
        the bus is at, frames within a sample 1 us apart in their order (canplayer, SavvyCAN
        and ``cantools plot`` then see the plant's 100 Hz; issue 23 item 7); before the first
        sample the wall clock (the writer keeps times from going back)."""
        if self._t0 is None:  # before the first sample (start-up heartbeats): the wall clock
            return time.time()
        base = self._t0 + (self.sample_k or 0) * DT
        at, n = self._stamp
        n = n + 1 if at == base else 0
        self._stamp = (base, n)
        return base + min(n, 9_000) * 1e-6

    def on_message_received(self, msg: can.Message) -> None:
        now = time.monotonic()
        self.last_rx = now
        self.frames += 1
        aid = msg.arbitration_id
        if aid == ECU_STATUS_ID:
            self.status_frames += 1
        elif aid in self._sync_ids:  # the trips, from the exchanges (and the heartbeats)
            self._parser.update(msg, now, monotonic_us())
        elif aid == self._applied_id:
            f = self._parser.update(msg, now, monotonic_us())
            if f is not None:
                k = self._sample_unwrap(int(f.signals["Tick"]))
                if self._t0 is None:
                    self._t0 = time.time() - k * DT
                self.sample_k = k if self.sample_k is None else max(self.sample_k, k)
        elif aid == self._truth_id:
            f = self._parser.update(msg, now, monotonic_us())
            if f is not None:
                self.truth_frames += 1
                self.truth_by_plant[-1] += 1
                k = self._unwrap(int(f.signals["Tick"]))
                self.last_k = k if self.last_k is None else max(self.last_k, k)
                if self.last_truth is not None and now - self.last_truth > QUIET_S:
                    self.gaps.append((self.last_truth, now - self.last_truth))
                self.last_truth = now
        elif aid in self.state:
            f = self._parser.update(msg, self.last_rx, monotonic_us())
            if f is not None:
                if aid == ECU_HB:  # the rig's own ECU is the first one heard; another
                    session = int(f.signals["Session"])  # (started by hand) is not it
                    if self.ecu_session is None:
                        self.ecu_session = session
                    elif session != self.ecu_session:
                        return
                self.state[aid] = int(f.signals["State"])

    def on_error(self, exc: Exception) -> None:  # the recorder's bus died (broker gone)
        if self.bus_error is None:
            self.bus_error = " ".join(str(exc).split()) or type(exc).__name__
        time.sleep(0.05)


def _remove_file(path: Path) -> None:
    """Remove an earlier run's ``path``; anything but a file or link there is bad input."""
    if os.path.lexists(path) and not (path.is_symlink() or path.is_file()):
        raise ScenarioError(f"{path} is not a file (a key or output of an earlier run was "
                            "expected there): move it away or choose another --out")
    path.unlink(missing_ok=True)


def _make_keys(out: Path) -> tuple[dict[str, Path], KeyRing]:
    """Fresh per-run keys in ``out`` (0600), replacing those of an earlier run."""
    paths = {kind: out / name for kind, name in KEY_FILES.items()}
    keys = {}
    for kind, path in paths.items():
        _remove_file(path)
        keys[kind] = write_key_file(path)
    return paths, KeyRing(keys["bus"], keys["drill"])


def _logged(path: Path, event: str) -> bool:
    try:
        return f'"event": "{event}"' in path.read_text(errors="replace")
    except OSError:
        return False


def _spawn(cmd: list[str], log_path: Path) -> subprocess.Popen:
    log = open(log_path, "ab")  # noqa: SIM115 -- handed to the child, closed below
    # one BLAS thread: the loops' matrices are small, and a BLAS thread pool only adds wake-ups
    # the rig names everything its processes use (the ECU's settings file, the plant's
    # arguments): a TURBOJET_ECU_* variable would win over the settings file (pydantic-settings'
    # order) and, e.g., point the ECU at another key than the run's
    env = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
           **{k: v for k, v in os.environ.items() if not k.startswith("TURBOJET_ECU_")},
           "PYTHONUNBUFFERED": "1"}
    kwargs: dict = {"preexec_fn": die_with_parent} if sys.platform.startswith("linux") else {}
    try:
        return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                env=env, start_new_session=True, **kwargs)
    finally:
        log.close()


def _restart_due(what: str, proc: subprocess.Popen, exits: list, delay_s: float) -> float:
    """``proc`` (the ECU or the plant) died: its exit code onto ``exits``, one line, and
    when its successor is due (monotonic s); the successor's log is ``<what>.N.log``."""
    exits.append(proc.returncode)
    print(f"turbojet run: the {what} exited (exit code {proc.returncode}); restarting it in "
          f"{delay_s:g} s ({what.lower()}.{len(exits)}.log)", file=sys.stderr, flush=True)
    return time.monotonic() + delay_s


def _stop(proc: subprocess.Popen | None, timeout: float = 5.0) -> int | None:
    """SIGTERM, wait, SIGKILL if it does not go. Returns the exit code."""
    if proc is None:
        return None
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def _tail(path: Path, lines: int = 8) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


class RigError(RuntimeError):
    pass


def run(args: argparse.Namespace) -> int:
    from turbojet.runs import build_config

    scenario = load_scenario(args.scenario)
    until_stopped = args.duration == 0
    if until_stopped:  # the metrics cover what ran (the outputs cut the scenario to the log)
        scenario = scenario.model_copy(update={"duration_s": UNTIL_STOPPED_S})
    elif args.duration is not None:
        if args.duration > scenario.duration_s + 1e-9:
            if not args.extend:
                raise ScenarioError(
                    f"--duration {args.duration:g} s is beyond scenario {scenario.name!r} "
                    f"({scenario.duration_s:g} s): give --extend to run on at its last "
                    "reference, --duration 0 to run until stopped, or a shorter --duration")
            scenario = scenario.model_copy(update={"duration_s": args.duration})
        else:
            scenario = truncate_scenario(scenario, args.duration)
    from turbojet.runs import plant_options
    from turbojet.sim import told_hardware

    config = told_hardware(build_config(args), plant_options(args), scenario)
    from ecu.core import design_model
    from turbojet_shared.model import TS
    from turbojet_shared.wire.check import check_contract

    check_contract(design_model(config, TS).fuel)  # the DBC's FuelCmd range = the fuel limits
    seed = scenario.seed if args.seed is None else args.seed
    out: Path = args.out or Path("out") / scenario.name
    out.mkdir(parents=True, exist_ok=True)
    try:
        spec = resolve_spec(args.bus)
    except BusSpecError as exc:
        raise ScenarioError(str(exc)) from None
    if spec.kind == "virtual":
        raise ScenarioError("--bus virtual is one process only; the rig needs remote or socketcan")
    cpus = None
    if args.cpu:
        try:
            cpus = [int(x) for x in str(args.cpu).split(",") if x.strip()]
        except ValueError:
            raise ScenarioError(f"--cpu wants N or N,M,..., got {args.cpu!r}") from None

    log_path = out / "bus.log"
    before = snapshot(out)  # the manifest signs what the run writes from now on
    for name in ("bus.log", "ecu.log", "plant.log", "broker.log", NVM_FILE, MANIFEST):
        (out / name).unlink(missing_ok=True)
    for old in (*out.glob("ecu.[0-9]*.log"), *out.glob("plant.[0-9]*.log"),
                *out.glob(f".{NVM_FILE}.*")):
        old.unlink()  # an earlier run's restarted processes, a memory write cut short
    key_paths, keys = _make_keys(out)
    _remove_file(out / RECORD_KEY)
    if args.record_key_file is not None:  # kept outside the folder: no folder writer re-signs
        try:
            record_key = read_key_file(args.record_key_file, "record key file")
        except KeyFileError as exc:
            raise ScenarioError(str(exc)) from None
    else:
        record_key = write_key_file(out / RECORD_KEY)
    ecu_death: str | None = None
    ecu_exits: list[int | None] = []  # exit codes of the ECUs --restart-ecu replaced
    plant_exits: list[int | None] = []  # ... of the plants --restart-plant replaced
    plant_restarts: list[int] = []  # the sample each restarted plant resumed at
    plant_log = out / "plant.log"
    resume_late: int | None = None  # the sample a restart would have resumed at, past the end
    restart_at: float | None = None
    broker: Broker | None = None
    rec_bus = rec_cleanup = notifier = writer = watch = None
    ecu = plant = None
    interrupted = False
    error: str | None = None
    t_start = time.monotonic()
    t_plant = None
    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM,)}

    def _term(signum, frame):  # SIGTERM to the rig: same as Ctrl-C
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    # Ctrl-C stops the rig even where it was started with SIGINT ignored (a background job of
    # a non-interactive shell inherits SIG_IGN, and Python then never raises KeyboardInterrupt)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        try:
            if spec.kind == "remote" and spec.channel is None:
                broker = start_broker(log_path=out / "broker.log",
                                      priority=args.realtime_priority)
                child_spec = broker.spec
                if args.realtime_priority and fifo_priority(broker.proc.pid) is None:
                    print("turbojet run: the broker runs without SCHED_FIFO (not permitted "
                          "here)", file=sys.stderr)
            else:
                child_spec = str(spec)
            print(f"turbojet run: bus {child_spec}, outputs in {out}"
                  + (f"; drill with: turbojet drill --bus {child_spec} --key-dir {out} arm"
                     if args.drills else "")
                  + ("; Ctrl-C stops the run" if until_stopped else ""),
                  file=sys.stderr, flush=True)
            rec_bus, rec_cleanup = open_bus(child_spec)
            channel = spec.channel if spec.kind == "socketcan" else "vcan0"
            watch = _Watch(keys)
            # lockstep: the log on simulation time (the watch sees a sample's first frame
            # before the writer stamps it); realtime: the recorder's clock
            writer = CandumpLogWriter(log_path, channel=channel,
                                      clock=watch.sim_clock if args.mode == "lockstep" else None)
            notifier = can.Notifier(rec_bus, [watch, writer], timeout=0.1)

            settings = {
                "bus": child_spec, "mode": args.mode, "scenario": str(args.scenario),
                "core": config.model_dump(mode="json"), "log_level": "info",
                "realtime_priority": args.realtime_priority, "cpus": cpus,
                "key_file": str(key_paths["bus"]),
                # its memory: a restarted ECU (--restart-ecu) resumes with it (ecu/nvm.py)
                "state_file": str(out / NVM_FILE),
            }
            settings_path = out / "ecu-settings.json"
            settings_path.write_text(json.dumps(settings, indent=2) + "\n")
            ecu_cmd = [sys.executable, "-m", "ecu", "--config", str(settings_path)]
            ecu = _spawn(ecu_cmd, out / "ecu.log")
            deadline = time.monotonic() + args.startup_timeout
            while watch.state[ECU_HB] is None:
                if ecu.poll() is not None:
                    raise RigError(f"the ECU exited ({ecu.returncode}) before it was up:\n"
                                   + _tail(out / "ecu.log"))
                if time.monotonic() > deadline:
                    raise RigError(f"the ECU sent no heartbeat within {args.startup_timeout:g} s")
                time.sleep(0.05)

            plant_cmd = [sys.executable, "-m", "plant_sim", "--bus", child_spec,
                         "--mode", args.mode, "--scenario", str(args.scenario),
                         "--seed", str(seed),
                         "--duration", "0" if until_stopped else repr(scenario.duration_s),
                         "--lockstep-timeout", repr(args.lockstep_timeout),
                         "--startup-timeout", repr(args.startup_timeout),
                         "--key-file", str(key_paths["bus"]),
                         "--drill-key-file", str(key_paths["drill"])]
            if args.drills:  # every drill of the run audited beside its keys
                (out / DRILL_AUDIT).unlink(missing_ok=True)
                plant_cmd += ["--drills", "--drill-audit", str(out / DRILL_AUDIT)]
            if args.realtime_priority:
                plant_cmd += ["--realtime-priority", str(args.realtime_priority)]
            if args.plant_model != "linear":
                plant_cmd += ["--model", str(args.plant_model)]
            if args.plant_b_scale != 1.0:
                plant_cmd += ["--b-scale", repr(args.plant_b_scale)]
            if args.plant_b_drift != 0.0:
                plant_cmd += ["--b-drift", repr(args.plant_b_drift)]
            plant_cmd += hardware_argv(args)
            t_plant = time.monotonic()
            plant = _spawn(plant_cmd, plant_log)
            wait_until = None
            plant_restart_at: float | None = None
            while True:
                now = time.monotonic()
                if plant_restart_at is None and plant.poll() is not None:
                    # exit 2 is bad input (e.g. no steady state to resume at): a restart
                    # would fail the same way (systemd: RestartPreventExitStatus=2)
                    if plant.returncode in (0, 2) or args.restart_plant is None or \
                            len(plant_exits) >= MAX_PLANT_RESTARTS or ecu_death is not None:
                        break
                    plant_restart_at = _restart_due("plant", plant, plant_exits,
                                                    args.restart_plant)
                if plant_restart_at is not None and now >= plant_restart_at:
                    # resume at the sample the run has reached (realtime: its clock went on)
                    k = 0 if watch.last_k is None else watch.last_k + 1
                    if args.mode == "realtime" and watch.last_truth is not None:
                        k += round((now - watch.last_truth) / DT)
                    if k >= round(scenario.duration_s / DT):
                        plant_exits.pop()  # nothing of the run left to resume: no restart
                        resume_late = k
                        break
                    plant_log = out / f"plant.{len(plant_exits)}.log"
                    watch.truth_by_plant.append(0)
                    watch.state[PLANT_HB] = None
                    resume = ["--start-tick", str(k)]
                    if args.mode == "realtime":  # ... and on while the new plant starts
                        resume += ["--start-tick-at", repr(time.time())]
                    plant = _spawn([*plant_cmd, *resume], plant_log)
                    plant_restarts.append(k)
                    plant_restart_at = None
                if broker is not None and broker.proc.poll() is not None:
                    raise RigError(f"the bus is gone: the can_remote broker exited with code "
                                   f"{broker.proc.returncode}")
                if watch.bus_error is not None:
                    raise RigError(f"the bus is gone: {watch.bus_error}")
                now = time.monotonic()
                if restart_at is None and ecu.poll() is not None and \
                        args.restart_ecu is not None and len(ecu_exits) < MAX_ECU_RESTARTS:
                    restart_at = _restart_due("ECU", ecu, ecu_exits, args.restart_ecu)
                if restart_at is not None and now >= restart_at:
                    ecu = _spawn(ecu_cmd, out / f"ecu.{len(ecu_exits)}.log")
                    watch.ecu_session, watch.state[ECU_HB] = None, None  # the new one's
                    restart_at = None
                if ecu_death is None and restart_at is None and ecu.poll() is not None:
                    ecu_death = (f"the ECU died (exit code {ecu.returncode}) during the run; "
                                 "the plant ran its fail-safe")
                    wait_until = time.monotonic() + FAILSAFE_WAIT_S + (
                        args.lockstep_timeout if args.mode == "lockstep" else 0.0)
                if wait_until is not None and (time.monotonic() > wait_until
                                               or _logged(plant_log, "fail_safe_idle")):
                    time.sleep(0.3)  # a few idle samples on the record
                    break
                time.sleep(0.05)
            if ecu_death is not None:
                reached = _logged(plant_log, "fail_safe_idle")
                error = (ecu_death + (" down to idle fuel" if reached else
                                      " (idle fuel not reached before the rig stopped it)")
                         + ", then the rig stopped:\n" + _tail(out / "ecu.log", 4))
            elif resume_late is not None:
                error = (f"the plant exited with code {plant.returncode} and the run's end "
                         f"(sample {round(scenario.duration_s / DT)}) came before its restart "
                         f"could resume (sample {resume_late}): the last samples are missing")
            elif plant.returncode != 0:
                error = (f"the plant exited with code {plant.returncode}"
                         + (f" (after {len(plant_exits)} restart(s))" if plant_exits else "")
                         + ":\n" + _tail(plant_log))
        except KeyboardInterrupt:
            interrupted = True
    except (RigError, BusSpecError) as exc:
        error = str(exc)
    finally:
        # no second Ctrl-C in the middle of the clean-up (children would be left behind)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        try:
            t_end = time.monotonic()
            plant_rc = _stop(plant)
            ecu_rc = _stop(ecu)
            if notifier is not None:
                drain = time.monotonic() + 3.0
                while time.monotonic() < drain and (
                    (ecu is not None and watch.state[ECU_HB] != HB_STOPPING)
                    or (plant is not None and watch.state[PLANT_HB] != HB_STOPPING)
                ):
                    time.sleep(0.02)
                while time.monotonic() - watch.last_rx < 0.2 and time.monotonic() < drain + 2:
                    time.sleep(0.02)
                notifier.stop()
            if writer is not None:
                writer.stop()
            if rec_cleanup is not None:
                rec_cleanup()
            if broker is not None:
                broker.stop()
        finally:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            signal.signal(signal.SIGTERM, previous[signal.SIGTERM])

    wall = round(t_end - (t_plant or t_start), 3)
    info = {"out": str(out), "mode": args.mode, "bus": str(spec), "wall_s": wall,
            "plant_rc": plant_rc, "ecu_rc": ecu_rc,
            **({"ecu_restarts": len(ecu_exits), "ecu_exits": ecu_exits}
               if args.restart_ecu is not None else {}),
            **({"plant_restarts": len(plant_exits), "plant_exits": plant_exits,
                # where each resumed (realtime: later than asked by its start-up time)
                "plant_resumed_at": [
                    last_event(out / f"plant.{i + 1}.log", "resumed").get("start_k", k)
                    for i, k in enumerate(plant_restarts)]}
               if args.restart_plant is not None else {})}
    if interrupted and until_stopped:  # the way a run until stopped ends
        interrupted = False
        print("turbojet run: stopped; plant, ECU and recorder ended", file=sys.stderr)
    elif interrupted:
        print("turbojet run: interrupted; stopped plant, ECU and recorder", file=sys.stderr)
    if error:
        print(f"turbojet run: {error}", file=sys.stderr)
    if not log_path.exists():
        return 130 if interrupted else 1
    try:
        recorder = None if writer is None else _recorder_figures(writer, watch, out)
        metrics, _ = outputs_from_log(log_path, out, scenario, config, seed, keys=keys,
                                      log_faults=args.drills,
                                      extra=None if recorder is None else {"recorder": recorder})
    except ScenarioError as exc:
        print(f"turbojet run: no outputs: {exc}", file=sys.stderr)
        return 130 if interrupted else 1
    sign_run(out, record_key, before)  # turbojet report --verify DIR
    info["evidence"] = {"manifest": str(out / MANIFEST), "record_key_id": key_id(record_key),
                        "verify": f"turbojet report --verify {out} --expect-key-id "
                                  f"{key_id(record_key)}"}
    print(summary(metrics, **info))
    if recorder is not None and (recorder["stamps_replaced"] or recorder["error_frames"]):
        print(f"turbojet run: the recorder replaced {recorder['stamps_replaced']} receive "
              f"stamp(s) not near its own clock and recorded {recorder['error_frames']} error "
              "frame(s) (metrics.json recorder)", file=sys.stderr)
    missed = None if recorder is None else recorder["samples_missed"]
    if missed:
        print(f"turbojet run: the recorder missed {missed} of the {recorder['samples_sent']} "
              "samples the plant sent: bus.log, and the metrics computed from it, cover only "
              f"part of the run (longest silence {recorder['longest_gap_s']} s)", file=sys.stderr)
    if interrupted:
        return 130
    return 1 if error or missed else 0


def _recorder_figures(writer: CandumpLogWriter, watch: _Watch | None, out: Path) -> dict:
    """metrics.json ``recorder``: what it wrote, the stamps it replaced, the error frames,
    the silences between two samples heard (> ``QUIET_S``), and the samples the plant says it
    sent (its ``stopped`` event; with restarted plants the sum over them, a killed one's taken
    as heard) against the ones the recorder heard (authentic PLANT_TRUTH_RPM frames; a
    silence at the end shows only there). ``samples_missed`` None: the plant logged no
    count."""
    gaps = [] if watch is None else watch.gaps
    heard = None if watch is None else watch.truth_frames
    logs = [out / "plant.log", *sorted(out.glob("plant.[0-9]*.log"),
                                       key=lambda p: int(p.name.split(".")[1]))]
    counts = [last_event(log, "stopped").get("samples") for log in logs]
    sent = counts[0] if len(logs) == 1 else None
    if len(logs) > 1 and watch is not None:
        # a plant that was killed logged no count: what was heard of it is what it sent (a
        # loss in its last milliseconds is not seen); one that stopped logged it
        sent = sum(n if n is not None else (watch.truth_by_plant[i]
                                            if i < len(watch.truth_by_plant) else 0)
                   for i, n in enumerate(counts))
    return {
        "frames": writer.count, "stamps_replaced": writer.replaced,
        "error_frames": writer.error_frames,
        "gaps": len(gaps), "longest_gap_s": round(max((g for _, g in gaps), default=0.0), 3),
        "samples_sent": sent, "samples_heard": heard,
        "samples_missed": (None if sent is None or heard is None else max(0, sent - heard)),
    }


run = guarded(run)
