"""``turbojet replay LOG``: play a recorded bus log onto a bus at the pace of its samples.

    turbojet replay out/pa/bus.log [--bus SPEC] [--speed 1.0] [--loop]

A lockstep run's ``bus.log`` is stamped on simulation time (k x 10 ms), so ``canplayer`` and
``python -m can.player`` replay it at 100 Hz too; a log recorded otherwise (``candump`` of a
lockstep rig, wall time: as fast as the processes answered) is not. ``turbojet replay`` paces
the frames by the plant's sample index (the ``Tick`` of the
frames that carry one; the others keep their place after them): tick k goes out at
k x 10 ms / ``--speed``, so any log replays at 100 Hz. A realtime log comes out at its own
pace either way.

What it is for: watching a run again with ``cantools monitor``, ``candump`` or
``turbojet``'s tools on a live bus. The frames are sent as recorded, SecOC trailer and all, so
an ECU or a plant on that bus refuses them (their freshness values are in the past): a replay
never drives a process.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterable
from pathlib import Path

import can

from turbojet_shared.model import TS

__all__ = ["add_parser", "run", "schedule"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    from turbojet_shared.bus import SPEC_HELP, environ_bus_default

    p = sub.add_parser("replay", help="play a bus log onto a bus at 100 Hz (paced by its Ticks)",
                       description=__doc__.split("\n\n")[2].replace("``", ""))
    p.add_argument("log", type=Path, help="bus log (candump -l format, e.g. DIR/bus.log)")
    p.add_argument("--bus", default=environ_bus_default(), help=SPEC_HELP)
    p.add_argument("--speed", type=float, default=1.0,
                   help="samples per 10 ms (2: twice as fast as the engine ran)")
    p.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    p.set_defaults(func=run)


def tick_ids() -> dict[int, int]:
    """CAN ID -> start bit of its ``Tick`` (16 bits, Intel), for every message that has one."""
    from turbojet_shared.wire.codec import load_database

    out = {}
    for m in load_database().messages:
        for s in m.signals:
            if s.name == "Tick":
                out[m.frame_id] = s.start
    return out


def schedule(msgs: Iterable[can.Message], speed: float = 1.0) -> list[tuple[float, can.Message]]:
    """(send offset in seconds, frame) for each frame: tick k at (k - k_first) x 10 ms / speed,
    a frame without a Tick at the offset of the last Tick before it (pure: the tests check
    it; the command only sleeps to it)."""
    from turbojet_shared.realtime import TickUnwrapper

    ids = tick_ids()
    unwrap = TickUnwrapper()
    k0: int | None = None
    offset = 0.0
    out = []
    for msg in msgs:
        start = ids.get(msg.arbitration_id)
        if start is not None and len(msg.data) >= start // 8 + 2:
            b = start // 8
            k = unwrap(msg.data[b] | msg.data[b + 1] << 8)
            if k0 is None:
                k0 = k
            offset = max(offset, (k - k0) * TS / speed)
        out.append((offset, msg))
    return out


def run(args: argparse.Namespace) -> int:
    from turbojet_shared.bus import BusSpecError, open_bus
    from turbojet_shared.scenario import ScenarioError

    if not args.log.is_file():
        raise ScenarioError(f"bus log {args.log} does not exist")
    if not args.speed > 0:
        raise ScenarioError(f"--speed must be > 0, got {args.speed}")
    try:
        plan = schedule(can.LogReader(str(args.log)), args.speed)
    except (ValueError, OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"bus log {args.log} is not a readable candump -l log: {exc}") from None
    if not plan:
        raise ScenarioError(f"bus log {args.log} holds no frame")
    try:
        bus, cleanup = open_bus(args.bus)
    except BusSpecError as exc:
        raise ScenarioError(str(exc)) from None
    url = getattr(bus, "turbojet_url", None)
    print(f"turbojet replay: {len(plan)} frames, {plan[-1][0]:.2f} s at speed {args.speed:g}"
          + (f" onto remote:{url}" if url else f" onto {args.bus}"), flush=True)
    try:
        while True:
            t0 = time.monotonic()
            for offset, msg in plan:
                wait = t0 + offset - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                bus.send(msg)
            if not args.loop:
                break
    except KeyboardInterrupt:
        print("turbojet replay: stopped", flush=True)
    finally:
        cleanup()
    return 0
