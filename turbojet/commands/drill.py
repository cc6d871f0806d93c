"""``turbojet drill``: send one TESTER_DRILL frame to a running plant and print its answer.

    turbojet drill --bus socketcan:vcan0 arm
    turbojet drill --bus socketcan:vcan0 actuator-loss 0.5
    turbojet drill --bus socketcan:vcan0 sensor-bias RPM 0.02
    turbojet drill --bus socketcan:vcan0 clear
    turbojet drill --bus socketcan:vcan0 disarm

First the freshness synchronisation with the plant (:mod:`turbojet_shared.wire.fvm`): the tool
challenges the plant (TESTER_SYNC_REQ, in the drill domain, saying Hello), the plant answers
(PLANT_DRILL_SYNC) and challenges the tool back (PLANT_SYNC_REQ), the tool answers
(TESTER_SYNC_RESP); then the drill. Waits up to ``--timeout`` (1 s) for all of it and the
PLANT_DRILL_ACK. Exit code 0 when ACCEPTED, 1 when
refused (REFUSED_DRILLS_DISABLED, REFUSED_NOT_ARMED, REFUSED_INVALID), 3 when no answer came
(also what a plant answers to a drill that is not authentic: nothing).
``--bus remote`` joins the shared broker (``ws://127.0.0.1:54701``) where processes started
by hand with ``--bus remote`` are; with no broker there it is refused (a drill needs the bus
the plant is on: ``remote:ws://...``, as ``turbojet run`` prints).

Drill frames and their ACKs are authenticated with the *drill key*: ``--drill-key-file``, else
``--key-dir DIR/drill.key`` (what ``turbojet run`` writes), else ``$TURBOJET_DRILL_KEY_FILE``,
else the per-user development drill key (the one a hand-started plant uses too).
``--cansend`` is refused: no frame written down beforehand is a drill any more (its freshness
needs the plant's challenge of this tool's trip).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from plant_sim.frames import DRILL_TARGETS, KIND_BIAS, KIND_LOSS, Command, Result
from turbojet.commands.guard import guarded
from turbojet_shared.bus import (
    SPEC_HELP,
    BusSpecError,
    Sender,
    environ_bus_default,
    monotonic_us,
    open_bus,
    resolve_spec,
)
from turbojet_shared.cliargs import positive_float_arg
from turbojet_shared.keys import KeyFileError, find_key
from turbojet_shared.model import SENSORS
from turbojet_shared.scenario import ScenarioError
from turbojet_shared.wire.codec import SYNC_MESSAGES, Parser, load_database
from turbojet_shared.wire.fvm import ReceiverFvm
from turbojet_shared.wire.secoc import KeyRing

__all__ = ["add_parser", "drill_values", "run"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("drill", help="send a drill (arm, actuator-loss, sensor-bias, clear, "
                                     "disarm) to a running plant")
    p.add_argument("--bus", default=environ_bus_default(),
                   help=f"{SPEC_HELP} (the plant's bus; default $TURBOJET_BUS or auto)")
    p.add_argument("--timeout", type=positive_float_arg, default=1.0,
                   help="seconds to wait for the ACK")
    p.add_argument("--drill-key-file", type=Path, default=None, metavar="FILE",
                   help="SecOC drill key (32 hex digits)")
    p.add_argument("--key-dir", type=Path, default=None, metavar="DIR",
                   help="a `turbojet run --drills` output folder: use its drill.key")
    p.add_argument("--cansend", action="store_true",
                   help="refused: a drill needs the plant's freshness challenge (docs/can.md)")
    p.add_argument("--channel", default="vcan0", help=argparse.SUPPRESS)
    p.add_argument("command", choices=("arm", "actuator-loss", "sensor-bias", "clear", "disarm"))
    p.add_argument("args", nargs="*", help="actuator-loss BETA | sensor-bias SENSOR FRACTION")
    p.set_defaults(func=run)


def drill_values(command: str, args: list[str]) -> dict[str, float | int]:
    """TESTER_DRILL signal values for a drill command line; ScenarioError on bad arguments."""
    def number(text: str) -> float:
        try:
            return float(text)
        except ValueError:
            raise ScenarioError(f"drill {command}: {text!r} is not a number") from None

    base = {"Target": 0, "Kind": KIND_LOSS, "Magnitude": 0.0}
    if command in ("arm", "clear", "disarm"):
        if args:
            raise ScenarioError(f"drill {command} takes no arguments")
        cmd = {"arm": Command.ARM, "clear": Command.CLEAR, "disarm": Command.DISARM}[command]
        return {"Command": int(cmd), **base}
    if command == "actuator-loss":
        if len(args) != 1:
            raise ScenarioError("drill actuator-loss takes one argument: the loss in [0, 1]")
        m = number(args[0])
        if not 0.0 <= m <= 1.0:
            raise ScenarioError(f"drill actuator-loss: {m} is outside [0, 1]")
        return {"Command": int(Command.INJECT), "Target": 0, "Kind": KIND_LOSS, "Magnitude": m}
    if command == "sensor-bias":
        if len(args) != 2:
            raise ScenarioError("drill sensor-bias takes two arguments: SENSOR FRACTION")
        name = args[0].upper()
        if name not in SENSORS:
            raise ScenarioError(f"drill sensor-bias: sensor {args[0]!r} is not one of "
                                f"{', '.join(SENSORS)}")
        m = number(args[1])
        if not abs(m) <= 0.3:
            raise ScenarioError(f"drill sensor-bias: {m} is outside [-0.3, 0.3] (of nominal)")
        return {"Command": int(Command.INJECT), "Target": DRILL_TARGETS.index(name),
                "Kind": KIND_BIAS, "Magnitude": m}
    raise ScenarioError(f"unknown drill command {command!r}")


def drill_keys(args: argparse.Namespace) -> KeyRing:
    """The drill key ring of a ``turbojet drill`` call (see the module docstring)."""
    explicit = args.drill_key_file
    if explicit is None and args.key_dir is not None:
        explicit = args.key_dir / "drill.key"
    try:
        return KeyRing(None, find_key("drill", explicit).keys, node="TESTER")
    except KeyFileError as exc:
        raise ScenarioError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    from turbojet_shared.environ import environment_error

    if (env_error := environment_error()) is not None:
        raise ScenarioError(env_error)
    if args.cansend:
        raise ScenarioError("--cansend: no frame written down beforehand is a drill any more -- "
                            "its freshness needs the plant's challenge of this tool's trip "
                            "(docs/can.md, freshness synchronisation); send it with "
                            "`turbojet drill --bus ...`")
    values = drill_values(args.command, args.args)
    keys = drill_keys(args)
    try:
        spec = resolve_spec(args.bus)
    except BusSpecError as exc:
        raise ScenarioError(str(exc)) from None
    db = load_database()
    ids = [db.get_message_by_name(n).frame_id for n in ("PLANT_DRILL_ACK", *sorted(SYNC_MESSAGES))]
    try:  # --bus remote joins the shared broker, never starts an empty one
        bus, cleanup = open_bus(str(spec), receive=ids, start_broker_if_missing=False)
    except BusSpecError as exc:
        raise ScenarioError(str(exc)) from None
    try:
        return _exchange(args, values, keys, bus, spec)
    finally:
        cleanup()


#: after the plant's answer, how long the tool waits for the plant's challenge of its own trip
#: (a plant without drills, or without the drill key, never sends one: the drill goes anyway
#: and is refused or unanswered, as it would be)
CHALLENGE_WAIT_S = 0.3


def _exchange(args, values, keys: KeyRing, bus, spec) -> int:
    fvm = ReceiverFvm("TESTER", peers=["PLANT"])
    parser = Parser(names=["PLANT_DRILL_ACK"], keys=keys, fvm=fvm)
    sender = Sender(bus, keys=keys)
    fvm.start(monotonic_us())
    sender.service(parser)
    deadline = time.monotonic() + args.timeout
    synced_at: float | None = None
    sent = False
    answers_at_send = 0
    sent_at = 0.0
    resent = False
    while (left := deadline - time.monotonic()) > 0:
        if not sent and synced_at is not None and (
                sender.answers > 0 or time.monotonic() - synced_at > CHALLENGE_WAIT_S):
            sender.send("TESTER_DRILL", values)
            sent, answers_at_send, sent_at = True, sender.answers, time.monotonic()
        if synced_at is None and fvm.challenge("PLANT", monotonic_us(), hello=True,
                                               opens=True):
            sender.service(parser)  # (again every 100 ms until the plant answers)
        msg = bus.recv(timeout=min(left, 0.02))
        if msg is None:
            continue
        frame = parser.update(msg, time.monotonic(), monotonic_us())
        sender.service(parser)
        if (sent and not resent and sender.answers > answers_at_send
                and time.monotonic() - sent_at < CHALLENGE_WAIT_S):
            # the plant challenged this tool right after its drill: the drill came under a
            # trip the plant did not know, and was dropped unanswered -- once more, now it
            # knows it (a forged TESTER frame can make the plant challenge too: then a second
            # drill frame, which the plant's one-INJECT-per-ARM refuses if the first took)
            sender.send("TESTER_DRILL", values)
            resent = True
        if synced_at is None and fvm.knows("PLANT"):
            synced_at = time.monotonic()
        if (not sent or frame is None or frame.name != "PLANT_DRILL_ACK"
                or int(frame.signals["EchoCommand"]) != values["Command"]):
            continue
        result = Result(int(frame.signals["Result"]))
        armed = bool(frame.signals["Armed"])
        print(f"{args.command}: {result.name} (plant {'armed' if armed else 'not armed'})")
        return 0 if result is Result.ACCEPTED else 1
    what = ("no answer to the drill tool's freshness challenge" if synced_at is None else
            "no PLANT_DRILL_ACK")
    print(f"{args.command}: {what} within {args.timeout:g} s (is a plant with the same drill "
          f"key running on {spec}?)", file=sys.stderr)
    return 3


run = guarded(run)
