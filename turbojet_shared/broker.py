"""The loopback CAN broker of ``--bus remote``: python-can-remote's server, hardened so that one
event cannot silence it (issue "Real time under faults", item 4).

    python -m turbojet_shared.broker --channel NAME [--host 127.0.0.1] [--port 54701]

python-can-remote (0.3) relays every client's frames onto one python-can virtual bus and from it
to every other client. Three of its paths trust the sender:

* **a frame no CAN bus can carry** -- an arbitration ID above 29 bits (11 without the extended
  flag), more data than the DLC allows, a non-finite timestamp -- is put on the virtual bus as
  it is, and each *receiving* client's delivery thread then dies packing it
  (``can_remote/server.py`` ``_send_to_client`` calls ``send_msg`` outside its ``try``: a
  ``struct.error`` for an ID >= 2**32). Measured on a live rig: one such event, and the ECU and
  the recorder went blind for the rest of the run while the broker kept accepting;
* **any exception while delivering** ends that client's delivery for good (the same ``try``);
* **the client's bus configuration** is applied to the server's bus (``bus_request`` config:
  ``preserve_timestamps``, for one, lets a client stamp its frames with any time it likes: a
  frame stamped +100 s made the log decoder reject every later genuine frame).

Here a frame is checked before it reaches the virtual bus (:func:`frame_problem`) and an
invalid one is dropped and counted (logged, rate-limited, with its reason); a delivery that
fails for one frame skips that frame and goes on; a client's configuration is reduced to
``can_filters`` and ``receive_own_messages``, so the broker stamps every frame with its own
clock. Periodic tasks are checked the same way. Everything else is python-can-remote's.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time

import can
from can_remote import server as _srv
from can_remote.websocket import WebsocketClosed

__all__ = ["SafeRemoteServer", "frame_problem", "main"]

LOG = logging.getLogger("turbojet.broker")

#: the only parts of a client's bus request the broker honours
CLIENT_CONFIG_KEYS = frozenset({"can_filters", "receive_own_messages"})


def frame_problem(msg: object) -> str | None:
    """Why ``msg`` is no frame a CAN bus could carry (None: it is one)."""
    if not isinstance(msg, can.Message):
        return f"not a CAN message ({type(msg).__name__})"
    arb = msg.arbitration_id
    if not isinstance(arb, int) or isinstance(arb, bool):
        return f"arbitration ID {arb!r} is not an integer"
    top = 1 << (29 if msg.is_extended_id else 11)
    if not 0 <= arb < top:
        kind = "an extended (29-bit)" if msg.is_extended_id else "a standard (11-bit)"
        return f"arbitration ID 0x{arb:X} out of range for {kind} frame"
    size = len(msg.data)
    if size > (64 if msg.is_fd else 8):
        return f"{size} data bytes in a{'n FD' if msg.is_fd else ' classic'} frame"
    if not isinstance(msg.dlc, int) or not 0 <= msg.dlc <= (64 if msg.is_fd else 8):
        return f"DLC {msg.dlc!r} out of range"
    if not (isinstance(msg.timestamp, (int, float)) and math.isfinite(msg.timestamp)):
        return f"timestamp {msg.timestamp!r} is not finite"
    return None


class _Rejections:
    """Counts the frames dropped, logging the first 10 and then every 1000th."""

    def __init__(self) -> None:
        self.count = 0
        self._lock = threading.Lock()

    def note(self, where: str, reason: str) -> None:
        with self._lock:
            self.count += 1
            n = self.count
        if n <= 10 or n % 1000 == 0:
            LOG.warning("dropped frame #%d (%s): %s", n, where, reason)


REJECTED = _Rejections()


class _CheckedBus:
    """The server's virtual bus with every frame checked before it goes on it."""

    def __init__(self, bus: can.BusABC) -> None:
        self._bus = bus
        self.channel_info = bus.channel_info

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        problem = frame_problem(msg)
        if problem is not None:
            REJECTED.note("from a client", problem)
            return
        self._bus.send(msg, timeout)

    def send_periodic(self, msg: can.Message, period: float, duration: float | None = None):
        problem = frame_problem(msg)
        if problem is None and not (isinstance(period, (int, float)) and math.isfinite(period)
                                    and period > 0.0):
            problem = f"period {period!r} is not a positive finite time"
        if problem is not None:
            REJECTED.note("periodic task", problem)
            raise ValueError(problem)  # this client's request fails; the broker goes on
        return self._bus.send_periodic(msg, period, duration)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self._bus.recv(timeout)

    def shutdown(self) -> None:
        self._bus.shutdown()


class SafeProtocol(_srv.RemoteServerProtocol):
    """python-can-remote's server side of one client, with the three holes of the module
    docstring closed."""

    def __init__(self, config: dict, websocket) -> None:
        # upstream's __init__, with the client's request reduced to CLIENT_CONFIG_KEYS
        _srv.RemoteProtocolBase.__init__(self, websocket)
        event = self.recv()
        if not isinstance(event, dict) or event.get("type") != "bus_request":
            raise _srv.RemoteServerError("the client did not send a bus request")
        asked = event.get("payload", {}).get("config", {})
        asked = asked if isinstance(asked, dict) else {}
        ignored = sorted(k for k in asked if k not in CLIENT_CONFIG_KEYS)
        if ignored:
            LOG.warning("ignored a client's bus options %s", ignored)
        self.config = {k: v for k, v in asked.items() if k in CLIENT_CONFIG_KEYS}
        self.config.update(config)
        try:
            self.bus = _CheckedBus(can.interface.Bus(**self.config))
        except Exception as exc:
            self.terminate(exc)
            raise
        self.send_bus_response(self.bus.channel_info)
        self.running = True
        self._send_tasks = {}
        self._send_thread = threading.Thread(target=self._send_to_client, daemon=True)

    def _send_to_client(self) -> None:
        """Deliver the bus's frames to the client; a frame that cannot be delivered is dropped
        and counted, the delivery goes on (only a closed connection ends it)."""
        while self.running:
            try:
                msg = self.bus.recv(0.5)
            except Exception as exc:  # the upstream behaviour: report it to the client
                LOG.exception("receiving from the virtual bus")
                try:
                    self.send_error(exc)
                except (WebsocketClosed, OSError):
                    break
                time.sleep(0.05)
                continue
            if msg is None:
                continue
            try:
                self.send_msg(msg)
            except (WebsocketClosed, OSError):
                break
            except Exception as exc:  # noqa: BLE001 -- one frame's fault, not the client's
                REJECTED.note("to a client", f"{type(exc).__name__}: {exc}")
        LOG.info("Disconnecting from CAN bus")
        self.bus.shutdown()


class _SafeHandler(_srv.ClientRequestHandler):
    def start_websocket(self) -> None:  # the upstream method, with SafeProtocol
        self.send_response(101)
        self.send_header("Upgrade", "WebSocket")
        self.send_header("Connection", "Upgrade")
        self.send_header("Sec-WebSocket-Accept",
                         _srv.get_accept_key(self.headers["Sec-WebSocket-Key"]))
        protocols = [p.strip() for p in
                     self.headers.get("Sec-WebSocket-Protocol", "can.json.v1").split(",")]
        name = "can.binary+json.v1" if "can.binary+json.v1" in protocols else "can.json.v1"
        self.send_header("Sec-WebSocket-Protocol", name)
        self.end_headers()
        websocket = _srv.WebSocket(None, name, sock=self.request)
        try:
            protocol = SafeProtocol(self.server.config, websocket)
        except Exception as exc:  # noqa: BLE001 -- a bad bus request ends this client only
            LOG.warning("refused a client from %s: %s", self.address_string(), exc)
            return
        self.server.clients.append(protocol)
        try:
            protocol.run()
        finally:
            self.server.clients.remove(protocol)


class SafeRemoteServer(_srv.RemoteServer):
    """python-can-remote's server with :class:`SafeProtocol` for every client."""

    def __init__(self, host: str, port: int, **config) -> None:
        super().__init__(host, port, **config)
        self.RequestHandlerClass = _SafeHandler


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser("python -m turbojet_shared.broker",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--channel", required=True, help="the virtual bus's channel name")
    ap.add_argument("--host", default="127.0.0.1", help="address to listen on")
    ap.add_argument("--port", type=int, required=True, help="TCP port")
    args = ap.parse_args(argv)
    logging.basicConfig(format="%(asctime)s %(name)s %(levelname)s %(message)s",
                        level=logging.INFO)
    server = SafeRemoteServer(args.host, args.port, channel=args.channel, interface="virtual")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        LOG.info("closing; %d frames dropped", REJECTED.count)
        server.server_close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
