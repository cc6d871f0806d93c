"""``turbojet drill``: send one TESTER_DRILL frame to a running plant and print its answer.

    turbojet drill --bus socketcan:vcan0 arm
    turbojet drill --bus socketcan:vcan0 actuator-loss 0.5
    turbojet drill --bus socketcan:vcan0 sensor-bias RPM 0.02
    turbojet drill --bus socketcan:vcan0 clear
    turbojet drill --bus socketcan:vcan0 disarm
    turbojet drill --cansend actuator-loss 0.5      # print the equivalent cansend line only

Waits up to ``--timeout`` (1 s) for PLANT_DRILL_ACK. Exit code 0 when ACCEPTED, 1 when
refused (REFUSED_DRILLS_DISABLED, REFUSED_NOT_ARMED, REFUSED_INVALID), 3 when no answer came.
``--bus remote`` is refused: a drill needs the bus the plant is on (``remote:ws://...``).
"""

from __future__ import annotations

import argparse
import sys
import time

from plant_sim.frames import DRILL_TARGETS, KIND_BIAS, KIND_LOSS, Command, Result
from turbojet_shared.bus import SPEC_HELP, BusSpecError, environ_bus_default, open_bus, resolve_spec
from turbojet_shared.model import SENSORS
from turbojet_shared.scenario import ScenarioError
from turbojet_shared.wire.codec import Packer, Parser, load_database

__all__ = ["add_parser", "cansend_line", "drill_values", "run"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("drill", help="send a drill (arm, actuator-loss, sensor-bias, clear, "
                                     "disarm) to a running plant")
    p.add_argument("--bus", default=environ_bus_default(),
                   help=f"{SPEC_HELP} (the plant's bus; default $TURBOJET_BUS or auto)")
    p.add_argument("--timeout", type=float, default=1.0, help="seconds to wait for the ACK")
    p.add_argument("--cansend", action="store_true",
                   help="only print the equivalent `cansend` line (nothing is sent)")
    p.add_argument("--channel", default="vcan0", help="interface name for --cansend")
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


def cansend_line(values: dict[str, float | int], channel: str = "vcan0", counter: int = 0) -> str:
    """``cansend CHANNEL 500#<bytes>`` for a TESTER_DRILL (CRC computed, Counter as given)."""
    msg = Packer().pack("TESTER_DRILL", {**values, "Counter": counter})
    return f"cansend {channel} {msg.arbitration_id:03X}#{bytes(msg.data).hex().upper()}"


def run(args: argparse.Namespace) -> int:
    values = drill_values(args.command, args.args)
    if args.cansend:
        print(cansend_line(values, args.channel))
        return 0
    try:
        spec = resolve_spec(args.bus)
    except BusSpecError as exc:
        raise ScenarioError(str(exc)) from None
    if spec.kind == "remote" and spec.channel is None:
        raise ScenarioError("drill --bus remote would start a new, empty broker: give the "
                            "plant's bus, e.g. --bus remote:ws://127.0.0.1:PORT")
    ack_id = load_database().get_message_by_name("PLANT_DRILL_ACK").frame_id
    try:
        bus, cleanup = open_bus(str(spec), receive=[ack_id])
    except BusSpecError as exc:
        raise ScenarioError(str(exc)) from None
    try:
        parser = Parser(names=["PLANT_DRILL_ACK"])
        bus.send(Packer().pack("TESTER_DRILL", values))
        deadline = time.monotonic() + args.timeout
        while (left := deadline - time.monotonic()) > 0:
            msg = bus.recv(timeout=left)
            if msg is None:
                continue
            frame = parser.update(msg, time.monotonic())
            if frame is None or int(frame.signals["EchoCommand"]) != values["Command"]:
                continue
            result = Result(int(frame.signals["Result"]))
            armed = bool(frame.signals["Armed"])
            print(f"{args.command}: {result.name} (plant {'armed' if armed else 'not armed'})")
            return 0 if result is Result.ACCEPTED else 1
        print(f"{args.command}: no PLANT_DRILL_ACK within {args.timeout:g} s "
              f"(is a plant running on {spec}?)", file=sys.stderr)
        return 3
    finally:
        cleanup()
