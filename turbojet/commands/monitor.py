"""``turbojet monitor``: a live terminal dashboard of a bus carrying the turbojet frames.

    turbojet monitor --bus remote:ws://127.0.0.1:PORT --key-dir out/run    # a running rig
    turbojet monitor --replay out/run/bus.log                              # a recorded run
    turbojet monitor --replay out/run/bus.log --snapshot                   # one frame, as text

Speed and reference, fuel commanded and applied, the ECU's mode and limiter, the faults it
names with their estimates beside the plant's truth, timing percentiles and the frame counts
by cause, refreshed at --rate (default 5 Hz). Every frame is checked as the ECU checks it
(CRC, SecOC MAC and freshness, counter) with the run's keys (--key-dir: the rig's folder;
--key-file; else $TURBOJET_KEY_FILE or the development key); what fails is counted, never
shown. --replay plays a log at its own pace (its timestamps); --snapshot prints one frame of
the dashboard as plain text and exits (a log: after all of it; a bus: after --seconds).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    from turbojet_shared.bus import SPEC_HELP, environ_bus_default

    p = sub.add_parser("monitor", help="live terminal dashboard of a rig or any bus with our "
                                       "frames (--replay LOG, --snapshot)",
                       description=__doc__.split("\n\n")[2])
    p.add_argument("--bus", default=environ_bus_default(), help=SPEC_HELP)
    p.add_argument("--replay", type=Path, default=None, metavar="LOG",
                   help="a recorded bus log instead of a live bus")
    p.add_argument("--snapshot", action="store_true",
                   help="print one frame of the dashboard as plain text and exit")
    p.add_argument("--seconds", type=float, default=1.0,
                   help="--snapshot of a live bus: listen this long first")
    p.add_argument("--rate", type=float, default=5.0, help="dashboard refreshes per second")
    p.add_argument("--key-dir", type=Path, default=None,
                   help="the rig's output folder (its secoc.key and drill.key)")
    p.add_argument("--key-file", type=Path, default=None, help="SecOC bus key")
    p.add_argument("--width", type=int, default=110,
                   help="--snapshot: the width to fit in (a wider frame is printed whole, "
                        "never cropped)")
    p.set_defaults(func=run)


def _keys(args: argparse.Namespace):
    from turbojet.commands.report import log_keys

    anchor = args.replay if args.replay is not None else Path("/nonexistent/bus.log")
    return log_keys(anchor, args.key_file, None, key_dir=args.key_dir)


def run(args: argparse.Namespace) -> int:
    import can

    from turbojet.monitor import MonitorState, render, render_text
    from turbojet_shared.bus import monotonic_us
    from turbojet_shared.scenario import ScenarioError
    from turbojet_shared.wire.codec import ECU_STREAMS, Parser, frame_counts
    from turbojet_shared.wire.secoc import WINDOW_US

    if not args.rate > 0:
        raise ScenarioError(f"--rate must be > 0, got {args.rate}")
    if args.replay is not None and not args.replay.is_file():
        raise ScenarioError(f"bus log {args.replay} does not exist")
    # a log's times are not the senders' clocks (a lockstep log is on simulation time): its
    # frames are judged by their trips' chains, not a time window. Live, a passive reader: it
    # learns the trips from the heartbeats and the exchanges it sees (wire/fvm.py)
    parser = Parser(keys=_keys(args), max_rejections=1000, streams=ECU_STREAMS,
                    window_us=None if args.replay is not None else WINDOW_US)
    state = MonitorState()
    source = f"replay {args.replay}" if args.replay is not None else f"bus {args.bus}"

    def feed(msg: can.Message, t: float, now_us: int | None) -> None:
        f = parser.update(msg, t, now_us)
        if f is not None:
            state.add(f.name, f.signals, t)

    def counts() -> dict:
        return frame_counts(parser.stats())

    if args.replay is not None:
        try:
            msgs = can.LogReader(str(args.replay))
            if args.snapshot:
                for msg in msgs:  # the freshness reference: each frame's logged time
                    feed(msg, msg.timestamp, None)
                print(render_text(state, counts(), source, args.width))
                return 0
            return _live(args, state, counts, source, render,
                         _replayed(msgs, feed))
        except (ValueError, OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"bus log {args.replay} is not a readable candump -l log: "
                                f"{exc}") from None
    from turbojet_shared.bus import BusSpecError, open_bus

    try:
        bus, cleanup = open_bus(args.bus, start_broker_if_missing=False)
    except BusSpecError as exc:
        raise ScenarioError(str(exc)) from None
    try:
        if args.snapshot:
            end = time.monotonic() + max(args.seconds, 0.0)
            while (left := end - time.monotonic()) > 0:
                msg = bus.recv(timeout=min(left, 0.1))
                if msg is not None:
                    feed(msg, time.time(), monotonic_us())
            print(render_text(state, counts(), source, args.width))
            return 0

        def pump(until: float) -> bool:
            while (left := until - time.monotonic()) > 0:
                msg = bus.recv(timeout=left)
                if msg is not None:
                    feed(msg, time.time(), monotonic_us())
            return True

        return _live(args, state, counts, source, render, pump)
    finally:
        cleanup()


def _replayed(msgs, feed):
    """A pump that feeds a log's frames at the pace of their timestamps."""
    it = iter(msgs)
    t0: list[float] = []
    pending: list = []

    def pump(until: float) -> bool:
        while True:
            if not pending:
                msg = next(it, None)
                if msg is None:
                    return False
                pending.append(msg)
            msg = pending[0]
            if not math.isfinite(msg.timestamp):  # no time to pace by; the parser rejects it
                feed(pending.pop(0), msg.timestamp, None)
                continue
            if not t0:
                t0.extend((msg.timestamp, time.monotonic()))
            due = t0[1] + (msg.timestamp - t0[0])
            if due > until:
                time.sleep(max(0.0, until - time.monotonic()))
                return True
            if (wait := due - time.monotonic()) > 0:
                time.sleep(wait)
            pending.pop(0)
            feed(msg, msg.timestamp, None)

    return pump


def _live(args, state, counts, source, render, pump) -> int:
    """Refresh the dashboard at --rate while ``pump(until)`` feeds frames; Ctrl-C ends it."""
    from rich.live import Live

    period = 1.0 / args.rate
    try:
        with Live(render(state, counts(), source), refresh_per_second=args.rate,
                  screen=False) as live:
            more = True
            while more:
                more = pump(time.monotonic() + period)
                live.update(render(state, counts(), source))
    except KeyboardInterrupt:
        pass
    return 0
