"""``turbojet broker``: the shared loopback CAN broker in the foreground.

    turbojet broker [--port 54701]

A python-can-remote broker on a virtual bus at ``ws://127.0.0.1:PORT``, until Ctrl-C. On the
default port it is the bus of every process started with ``--bus remote`` (they join it
instead of starting one that ends with them); on another port give ``--bus
remote:ws://127.0.0.1:PORT``. It listens on 127.0.0.1 only. Watch it with
``python -m can.logger -i remote -c ws://127.0.0.1:PORT --fd`` (docs/can.md).
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    from turbojet_shared.bus import DEFAULT_BROKER_PORT

    p = sub.add_parser("broker", help="the shared loopback CAN broker (--bus remote) in the "
                                      "foreground", description=__doc__.split("\n\n")[2])
    p.add_argument("--port", type=int, default=DEFAULT_BROKER_PORT,
                   help="TCP port on 127.0.0.1")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from turbojet_shared.bus import BusSpecError, broker_accepting, start_broker
    from turbojet_shared.scenario import ScenarioError

    if broker_accepting(port=args.port):
        raise ScenarioError(f"something already listens on 127.0.0.1:{args.port} (a broker?); "
                            "its processes can use it as it is")
    try:
        broker = start_broker(port=args.port)
    except BusSpecError as exc:
        raise ScenarioError(str(exc)) from None
    stop = {"now": False}

    def _stop(_sig, _frame):
        stop["now"] = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    print(f"turbojet broker: {broker.spec} (Ctrl-C stops it)", flush=True)
    try:
        while not stop["now"] and broker.proc.poll() is None:
            time.sleep(0.2)
    finally:
        broker.stop()
    if broker.proc.returncode not in (0, None, -signal.SIGTERM) and not stop["now"]:
        print(f"turbojet broker: the broker exited with code {broker.proc.returncode}",
              file=sys.stderr)
        return 1
    return 0
