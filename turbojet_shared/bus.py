"""Opening the CAN bus by name, the loopback broker, and sending contract frames safely.

Bus specs (``--bus``):

``socketcan:CHANNEL``
    Linux SocketCAN, e.g. ``socketcan:vcan0`` (the primary target) or ``socketcan:can0``.
``remote``
    The shared loopback broker at ``ws://127.0.0.1:54701`` (:data:`DEFAULT_BROKER_PORT`), a
    python-can-remote broker (``python -m turbojet_shared.broker``: its server, hardened):
    every process started with ``--bus remote`` joins it, so an ECU and a plant started by
    hand meet. The
    first process that finds none there starts it (its log says ``broker_started`` with the
    address) and it ends with that process; ``turbojet broker`` runs one in the foreground
    instead, outliving the processes that come and go. For hosts without SocketCAN (this
    machine, macOS). ``turbojet run`` starts a private broker on a free port instead and
    prints its address.
``remote:ws://HOST:PORT``
    Connect to a broker that is already running (the rig starts one and hands this spec to
    both child processes).
``virtual``
    python-can's in-process virtual bus (one process only: tests).
``auto``
    ``socketcan:vcan0`` if ``/sys/class/net/vcan0`` exists and is up, else ``remote``.

Anything else raises :class:`BusSpecError` naming the spec. ``udp_multicast`` is never used.
Every bus is opened for CAN FD (the contract's frames are 16-byte FD frames).

A bus that dies under a process (the broker killed, the interface gone) ends the process shell
:func:`run_on_bus` with one line on stderr, a ``bus_lost`` event and exit code
:data:`EXIT_BUS_LOST` (4), never a traceback.

:class:`Sender` packs frames with the wire's :class:`~turbojet_shared.wire.codec.Packer` after making
every value sendable: non-finite values replaced (NaN -> 0, +-inf -> the largest value the
signal carries) and values clipped to the DBC range. Values already inside the range pass
unchanged, so what the receiver decodes equals the offline quantisation
(:mod:`turbojet_shared.wire.quantize` clips the same way).
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import can

from turbojet_shared.wire.codec import SECOC_SIGNALS, Packer, Parser, load_database
from turbojet_shared.wire.fvm import REQUESTS, RESPONSES, SenderFvm
from turbojet_shared.wire.secoc import KeyRing

__all__ = [
    "EXIT_BUS_LOST",
    "SPEC_HELP",
    "Broker",
    "BusSpec",
    "BusSpecError",
    "CandumpLogWriter",
    "Sender",
    "bus_context",
    "free_port",
    "monotonic_us",
    "open_bus",
    "parse_bus_spec",
    "resolve_spec",
    "run_on_bus",
    "start_broker",
    "synchronise_at_start",
    "vcan_up",
]

SPEC_HELP = "auto | remote | remote:ws://HOST:PORT | socketcan:CHANNEL | virtual"
#: The shared broker of ``--bus remote``.
DEFAULT_BROKER_PORT = 54701
DEFAULT_BROKER_URL = f"ws://127.0.0.1:{DEFAULT_BROKER_PORT}"
VIRTUAL_CHANNEL = "turbojet"
IFF_UP = 0x1
FLT32_MAX = 3.4028234663852886e38
#: Exit code of a process whose bus died under it (broker gone, interface down).
EXIT_BUS_LOST = 4


class BusLost(RuntimeError):
    """The bus stopped working while a process ran on it."""


class BusSpecError(ValueError):
    """A ``--bus`` value that names no supported bus, or a bus that could not be opened."""


@dataclass(frozen=True)
class BusSpec:
    """A parsed bus spec: ``kind`` in socketcan/remote/virtual/auto; ``channel`` for socketcan
    (interface name) and remote (ws:// URL, None = start a broker)."""

    kind: str
    channel: str | None = None

    def __str__(self) -> str:
        return self.kind if self.channel is None else f"{self.kind}:{self.channel}"


def parse_bus_spec(spec: str) -> BusSpec:
    """Parse a ``--bus`` value (see the module docstring); raise :class:`BusSpecError`."""
    s = (spec or "").strip()
    if s in ("auto", "remote", "virtual"):
        return BusSpec(s)
    kind, sep, rest = s.partition(":")
    if sep and kind == "socketcan" and rest and "/" not in rest:
        return BusSpec("socketcan", rest)
    if sep and kind == "remote" and rest.startswith(("ws://", "wss://")):
        _check_url(spec, rest)
        return BusSpec("remote", rest)
    raise BusSpecError(f"unsupported bus spec {spec!r}: use one of {SPEC_HELP}")


def _check_url(spec: str, url: str) -> None:
    """``ws://HOST:PORT`` with a host name or address and a port 1..65535, nothing else."""
    import urllib.parse

    hint = f"use remote:ws://HOST:PORT with PORT in 1..65535 (buses: {SPEC_HELP})"
    if any(c.isspace() for c in url):
        raise BusSpecError(f"bus spec {spec!r}: the broker URL contains white space; {hint}")
    try:
        u = urllib.parse.urlsplit(url)
        port = u.port
    except ValueError as exc:
        raise BusSpecError(f"bus spec {spec!r}: bad broker URL ({exc}); {hint}") from None
    if not u.hostname:
        raise BusSpecError(f"bus spec {spec!r}: the broker URL names no host; {hint}")
    if port is None or not 1 <= port <= 65535:
        raise BusSpecError(f"bus spec {spec!r}: the broker URL needs a port; {hint}")
    if u.path not in ("", "/") or u.query or u.fragment:
        raise BusSpecError(f"bus spec {spec!r}: the broker URL has a path or query; {hint}")


def vcan_up(channel: str = "vcan0") -> bool:
    """True if the network interface exists and is administratively up."""
    try:
        flags = int((Path("/sys/class/net") / channel / "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        return False
    return bool(flags & IFF_UP)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (the OS's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@dataclass
class Broker:
    """A python-can-remote server subprocess on a virtual bus."""

    proc: subprocess.Popen
    host: str
    port: int
    log: IO | None = field(default=None, repr=False)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    @property
    def spec(self) -> str:
        return f"remote:{self.url}"

    def stop(self, timeout: float = 5.0) -> None:
        """Terminate the server (SIGTERM, then SIGKILL after ``timeout``)."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.log is not None and self.log is not subprocess.DEVNULL:
            with contextlib.suppress(Exception):
                self.log.close()


def _wait_accepting(host: str, port: int, proc: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while True:
        if proc.poll() is not None:
            raise BusSpecError(f"the can_remote broker exited with code {proc.returncode}")
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise BusSpecError(
                    f"the can_remote broker did not accept connections on {host}:{port} "
                    f"within {timeout:.0f} s"
                ) from None
            time.sleep(0.05)


def start_broker(
    host: str = "127.0.0.1",
    port: int | None = None,
    *,
    log_path: Path | None = None,
    timeout: float = 15.0,
    priority: int | None = None,
) -> Broker:
    """Start the broker (:mod:`turbojet_shared.broker`: python-can-remote's server on a virtual
    bus, hardened so that one event cannot silence it) bound to ``host`` and wait until it
    accepts TCP connections. Its own log goes to ``log_path`` (default: discarded).
    ``priority``: run it (all its threads) at SCHED_FIFO ``priority``, as the bus it stands in
    for would be served by a realtime IRQ thread; where the OS refuses, it runs normally
    (:func:`fifo_priority` of its pid says which)."""
    port = port or free_port(host)
    log = (open(log_path, "ab")  # noqa: SIM115 -- the broker's log, closed by Broker.stop
           if log_path is not None else subprocess.DEVNULL)
    cmd = [sys.executable, "-m", "turbojet_shared.broker",
           "--channel", f"{VIRTUAL_CHANNEL}-{port}", "--host", host, "--port", str(port)]
    kwargs: dict = {}
    if sys.platform.startswith("linux"):
        kwargs["preexec_fn"] = (die_with_parent if priority is None
                                else functools.partial(_child_setup, int(priority)))
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True, **kwargs)
    broker = Broker(proc, host, port, log if log_path is not None else None)
    try:
        _wait_accepting(host, port, proc, timeout)
    except BaseException:
        broker.stop()
        raise
    return broker


def _child_setup(priority: int) -> None:  # pragma: no cover - runs in the child before exec
    die_with_parent()
    with contextlib.suppress(OSError, AttributeError, ValueError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def fifo_priority(pid: int) -> int | None:
    """The SCHED_FIFO priority process ``pid`` runs at, None if it is not FIFO."""
    try:
        if os.sched_getscheduler(pid) != os.SCHED_FIFO:
            return None
        return os.sched_getparam(pid).sched_priority
    except (OSError, AttributeError):
        return None


def die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Linux: deliver SIGTERM to this child when the parent dies (no orphaned helpers)."""
    import ctypes
    import signal

    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _connect_remote(url: str, can_filters: list | None, timeout: float = 10.0) -> can.BusABC:
    kwargs = {} if not can_filters else {"can_filters": can_filters}
    deadline = time.monotonic() + timeout
    while True:
        try:
            # the filters travel to the broker, whose bus applies them: unwanted frames never
            # cross the websocket
            return can.Bus(interface="remote", channel=url, **kwargs)
        except (OSError, can.CanError, ValueError) as exc:
            if time.monotonic() > deadline:
                raise BusSpecError(f"cannot connect to the can_remote broker at {url}: {exc}") from exc
            time.sleep(0.1)


def resolve_spec(spec: str) -> BusSpec:
    """``auto`` -> ``socketcan:vcan0`` if vcan0 is up, else ``remote``; others as parsed."""
    bs = parse_bus_spec(spec)
    if bs.kind == "auto":
        return BusSpec("socketcan", "vcan0") if vcan_up("vcan0") else BusSpec("remote")
    return bs


def open_bus(
    spec: str,
    *,
    receive: list[int] | None = None,
    broker_log: Path | None = None,
    start_broker_if_missing: bool = True,
) -> tuple[can.BusABC, Callable[[], None]]:
    """Open the bus named by ``spec``; returns ``(bus, cleanup)``. ``cleanup()`` shuts the bus
    down and stops a broker this call started (``remote``: the shared broker, when none was
    running; ``start_broker_if_missing=False``: never, a missing one is an error). Raises
    :class:`BusSpecError`. The bus carries ``turbojet_url`` (the broker's address, remote only)
    and ``turbojet_owns_broker``.

    ``receive``: the standard IDs this process wants (None: all). They become the bus's
    ``can_filters`` (in the kernel for SocketCAN, in the broker for ``remote``)."""
    can_filters = None if receive is None else [
        {"can_id": i, "can_mask": 0x7FF, "extended": False} for i in receive]
    bs = resolve_spec(spec)
    broker: Broker | None = None
    try:
        if bs.kind == "socketcan":
            try:
                bus = can.Bus(interface="socketcan", channel=bs.channel, can_filters=can_filters,
                              fd=True)
            except (OSError, can.CanError, ImportError) as exc:
                raise BusSpecError(f"cannot open bus {spec!r} ({bs}): {exc}") from exc
        elif bs.kind == "virtual":
            bus = can.Bus(interface="virtual", channel=VIRTUAL_CHANNEL, can_filters=can_filters)
        else:  # remote
            url = bs.channel
            if url is None:
                url, broker = _shared_broker(broker_log, start_broker_if_missing)
            bus = _connect_remote(url, can_filters)
            bus.turbojet_url = url
        bus.turbojet_owns_broker = broker is not None
    except BaseException:
        if broker is not None:
            broker.stop()
        raise

    def cleanup() -> None:
        try:
            bus.shutdown()
        except Exception:  # noqa: BLE001 -- a dead broker: BusABC.__del__ must not retry
            bus._is_shutdown = True
        if broker is not None:
            broker.stop()

    return bus, cleanup


def broker_accepting(host: str = "127.0.0.1", port: int = DEFAULT_BROKER_PORT) -> bool:
    """Is something accepting connections at ``host:port`` (the shared broker)?"""
    try:
        with socket.create_connection((host, port), timeout=0.3):
            return True
    except OSError:
        return False


def _shared_broker(log_path: Path | None, start: bool) -> tuple[str, Broker | None]:
    """The shared broker's URL, and the broker if this call started it."""
    if broker_accepting():
        return DEFAULT_BROKER_URL, None
    if not start:
        raise BusSpecError(f"no broker at {DEFAULT_BROKER_URL} (--bus remote): start the "
                           "processes first, or `turbojet broker`, or give the bus they are on "
                           "(remote:ws://HOST:PORT)")
    try:
        broker = start_broker(port=DEFAULT_BROKER_PORT, log_path=log_path)
    except BusSpecError:
        if broker_accepting():  # another process won the race to start it
            return DEFAULT_BROKER_URL, None
        raise
    if broker.proc.poll() is not None:  # its bind failed: another one is serving the port
        return DEFAULT_BROKER_URL, None
    return DEFAULT_BROKER_URL, broker


def run_on_bus(
    prog: str,
    spec: str,
    receive: list[int] | None,
    log: Any,
    body: Callable[[can.BusABC], int],
) -> int:
    """The process shell of ``python -m ecu`` / ``python -m plant_sim``: open the bus, run
    ``body(bus)``, log a crash, always clean up. Exit code 1 when the bus cannot be opened or
    on a crash; :data:`EXIT_BUS_LOST` (4) when the bus dies during the run (one line on
    stderr and a ``bus_lost`` event, no traceback)."""
    try:
        bus, cleanup = open_bus(spec, receive=receive)
    except BusSpecError as exc:
        log.error("bus_error", error=str(exc))
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    url = getattr(bus, "turbojet_url", None)
    if url is not None:  # where others join (the address was nowhere before)
        if getattr(bus, "turbojet_owns_broker", False):
            log.warning("broker_started", url=url, spec=f"remote:{url}",
                        note="the broker ends with this process")
        log.info("bus_opened", spec=spec, url=url)
    _quiet_can_remote()
    try:
        return body(bus)
    except Exception as exc:
        if not is_bus_error(exc):
            log.exception("crashed")
            return 1
        text = " ".join(str(exc).split()) or type(exc).__name__
        log.error("bus_lost", bus=spec, error=text)
        print(f"{prog}: lost the bus {spec}: {text} (exit {EXIT_BUS_LOST})", file=sys.stderr)
        return EXIT_BUS_LOST
    finally:
        cleanup()


def is_bus_error(exc: BaseException) -> bool:
    """True for the errors of a bus that stopped working: python-can's, the OS's, and
    python-can-remote's ``WebsocketClosed`` (a plain Exception)."""
    return isinstance(exc, (BusLost, can.CanError, OSError)) or type(exc).__name__ in (
        "WebsocketClosed", "RemoteError")


def _quiet_can_remote() -> None:
    """python-can-remote logs a closed websocket with a traceback through ``logging``; the
    shell reports the lost bus itself, in one line."""
    import logging

    for name in ("can_remote", "can.remote", "can"):
        logging.getLogger(name).setLevel(logging.CRITICAL)





@contextlib.contextmanager
def bus_context(spec: str, receive: list[int] | None = None) -> Iterator[can.BusABC]:
    """``with bus_context("remote:ws://127.0.0.1:5000") as bus: ...``"""
    bus, cleanup = open_bus(spec, receive=receive)
    try:
        yield bus
    finally:
        cleanup()


# --- sending contract frames ------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Limit:
    lo: float
    hi: float
    is_float: bool
    is_int: bool


ANSWER_RATE = 20.0
"""Synchronisation answers a sender sends at most per second (:meth:`Sender.service`)."""
ANSWER_BURST = 8


def monotonic_us() -> int:
    """The monotonic clock in microseconds: what freshness values count (a wall-clock step
    moves nothing)."""
    return time.monotonic_ns() // 1000


class Sender:
    """Packs and sends contract frames; every value made finite and in range first.

    Parameters
    ----------
    bus:
        Where to send (None: only :meth:`pack`).
    on_fix:
        Called as ``on_fix(message, signal, original_value)`` whenever a value had to be
        replaced (non-finite) or clipped (outside the DBC range), e.g. to log it.
    keys:
        The node's keys (they seal its answers too, :meth:`service`).
    trip:
        This process's trip (:class:`~turbojet_shared.wire.fvm.SenderFvm`; default random).
    clock_us:
        The monotonic clock the freshness values count (default :func:`monotonic_us`).
    """

    def __init__(
        self,
        bus: can.BusABC | None,
        packer: Packer | None = None,
        on_fix: Callable[[str, str, float], None] | None = None,
        keys: KeyRing | None = None,
        trip: int | None = None,
        clock_us: Callable[[], int] | None = None,
    ) -> None:
        self.bus = bus
        self.clock_us = monotonic_us if clock_us is None else clock_us
        self.fvm = SenderFvm(trip, start_us=self.clock_us())
        self.keys = keys
        self.answers = 0
        self.answers_refused = 0  # challenges not answered: over ANSWER_RATE
        self._tokens: dict[str, tuple[float, int]] = {}  # per challenger node: (tokens, at)
        if packer is None:
            packer = Packer(keys=keys, freshness=self._next_fv)
        self.packer = packer
        self.on_fix = on_fix
        self.sent = 0
        db = load_database()
        self._limits: dict[str, dict[str, _Limit]] = {}
        for m in db.messages:
            lim = {}
            for s in m.signals:
                if s.name in ("Crc", "Counter", *SECOC_SIGNALS):
                    continue
                if s.is_float:
                    lo, hi = -FLT32_MAX, FLT32_MAX
                elif s.is_signed:
                    lo = -(2 ** (s.length - 1)) * s.scale + s.offset
                    hi = (2 ** (s.length - 1) - 1) * s.scale + s.offset
                else:
                    lo, hi = s.offset, (2**s.length - 1) * s.scale + s.offset
                if s.minimum is not None:
                    lo = max(lo, float(s.minimum))
                if s.maximum is not None:
                    hi = min(hi, float(s.maximum))
                is_int = not s.is_float and s.scale == 1 and s.offset == 0
                lim[s.name] = _Limit(float(lo), float(hi), bool(s.is_float), is_int)
            self._limits[m.name] = lim

    def _next_fv(self) -> int:
        """Freshness value of the next frame: this trip and its monotonic tick."""
        return self.fvm.next(self.clock_us())

    def service(self, parser: Parser) -> None:
        """Send what the parser's freshness manager asks for: first the answers to the
        challenges to this node (at most :data:`ANSWER_RATE` a second per challenging node,
        bursts of :data:`ANSWER_BURST`: a key holder gone wrong costs a bounded answer rate,
        and cannot spend another node's; forged and replayed challenges the parser refuses),
        then its own challenges, each sealed over this trip's next FV (named in its Trip and
        TickHi) and reported back to the parser (:meth:`ReceiverFvm.sent`)."""
        fvm = parser.fvm
        if fvm is None or self.bus is None or (not fvm.asked and not fvm.outbox):
            return
        now = self.clock_us()
        node = fvm.node
        while fvm.asked:  # answers first: a peer then knows this trip before its challenge
            challenge, challenger = fvm.asked.popleft()
            name = RESPONSES.get((node, challenger))
            if name is None or self.keys is None or not self.keys.can_sign(
                    self.packer.db.get_message_by_name(name).frame_id):
                continue
            tokens, t_last = self._tokens.get(challenger, (float(ANSWER_BURST), now))
            tokens = min(float(ANSWER_BURST), tokens + (now - t_last) * 1e-6 * ANSWER_RATE)
            if tokens < 1.0:
                self._tokens[challenger] = (tokens, now)
                self.answers_refused += 1
                continue
            self._tokens[challenger] = (tokens - 1.0, now)
            values, fv, extra = self.fvm.answer(challenge, now)
            self._put(name, self.packer.pack(name, values, freshness=fv, extra=extra))
            self.answers += 1
        while fvm.outbox:
            target, values = fvm.outbox.popleft()
            name = REQUESTS[(node, target)]
            fv = self.fvm.next(now)
            self._put(name, self.packer.pack(name, {**values, **self.fvm.self_described(fv)},
                                             freshness=fv))
            fvm.sent(target, fv, now)

    def _put(self, name: str, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            raise BusLost(f"sending {name} failed: {exc}") from exc
        self.sent += 1

    def safe(self, name: str, values: Mapping[str, float | int | bool]) -> dict[str, float | int]:
        """``values`` made finite and clipped to the DBC range (integers stay integers)."""
        lim = self._limits[name]
        out: dict[str, float | int] = {}
        for sig, v in values.items():
            L = lim.get(sig)
            if L is None:  # Counter given explicitly, or unknown (the Packer names it)
                out[sig] = v
                continue
            x = float(v)
            fixed = x
            if not math.isfinite(x):
                fixed = 0.0 if math.isnan(x) else (L.hi if x > 0 else L.lo)
            if fixed < L.lo:
                fixed = L.lo
            elif fixed > L.hi:
                fixed = L.hi
            if (fixed != x or math.isnan(x)) and self.on_fix is not None:
                self.on_fix(name, sig, x)
            out[sig] = round(fixed) if L.is_int else fixed
        return out

    def pack(self, name: str, values: Mapping[str, float | int | bool], timestamp: float | None = None
             ) -> can.Message:
        return self.packer.pack(name, self.safe(name, values), timestamp)

    def send(self, name: str, values: Mapping[str, float | int | bool]) -> can.Message:
        msg = self.pack(name, values)
        assert self.bus is not None, "Sender without a bus can only pack"
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            raise BusLost(f"sending {name} failed: {exc}") from exc
        self.sent += 1
        return msg


def synchronise_at_start(parser: Parser, sender: Sender, bus: can.BusABC,
                         receive: Callable[[can.Message, float], object], stop) -> None:
    """A process's start (wire/fvm.py): challenge its peers, saying Hello, and wait -- taking
    every frame through ``receive(msg, now)`` -- until a peer answered and it answered a
    challenge back, or START_WAIT_US (0.2 s), repeating the Hello every 100 ms; before its
    first frame, so a restarted process's frames verify at once at a running peer. ``stop``:
    anything with a ``set`` attribute (a StopFlag)."""
    fvm = parser.fvm
    if fvm is None:
        return
    t0 = monotonic_us()
    fvm.start(t0)
    sender.service(parser)
    while not stop.set and not fvm.wait_over(sender.answers, t0, monotonic_us()):
        for peer in fvm.peers:  # (a lost Hello: again)
            if not fvm.knows(peer) and fvm.challenge(peer, monotonic_us(), hello=True,
                                                     opens=True):
                sender.service(parser)
        msg = bus.recv(timeout=0.01)
        if msg is not None:
            receive(msg, time.monotonic())


class CandumpLogWriter(can.Listener):
    """Records frames as candump ``-l`` lines: ``(1700000000.000000) vcan0 110#CD20070087D61200``
    (classic) or ``(1700000000.000000) vcan0 110##0CD2007...`` (CAN FD, flags nibble first).

    python-can's own CanutilsLogWriter appends a direction flag (`` R``/`` T``); these lines
    are the plain format of ``candump -l`` that canplayer, ``cantools decode`` and
    ``can.LogReader`` all read.

    The times are the recorder's: a frame's receive stamp (the kernel's on SocketCAN, the
    broker's on ``remote``) is kept only when it is finite and no more than
    :attr:`AHEAD_S` ahead of / :attr:`BEHIND_S` behind the recorder's own clock (its wall time
    at start moved on by the monotonic clock: a wall-clock step does not move it), else the
    recorder's clock stands in (``replaced`` counts them). A sender's stamp never reaches the
    log: measured before, one frame stamped +100 s held every later line at +100 s (times
    never go backwards), and the decoder then rejected every genuine frame as forged. Times
    never go backwards (a late one repeats the last). Error frames are recorded as candump
    does (the CAN_ERR_FLAG in the ID; ``error_frames`` counts them).
    """

    #: a receive stamp further ahead of the recorder's clock than this is not believed (s)
    AHEAD_S = 0.05
    #: ... or further behind (a frame queued this long is stamped when it is recorded)
    BEHIND_S = 5.0

    def __init__(self, path: str | Path, channel: str = "vcan0",
                 clock: Callable[[], float] | None = None) -> None:
        self.channel = channel
        #: the stamp of each frame, instead of the receive time (a lockstep rig: simulation
        #: time, turbojet run's _Watch.sim_clock); times still never go backwards
        self.stamp = clock
        self._file = open(path, "w", encoding="ascii", buffering=1 << 16)  # noqa: SIM115
        self._last = 0.0
        self._wall0, self._mono0 = time.time(), time.monotonic()
        self.count = 0
        self.replaced = 0
        self.error_frames = 0

    def clock(self) -> float:
        """The recorder's clock: wall time at start + monotonic time since."""
        return self._wall0 + (time.monotonic() - self._mono0)

    def on_message_received(self, msg: can.Message) -> None:
        if self.stamp is not None:
            ts = self.stamp()
        else:
            own = self.clock()
            ts = msg.timestamp
            if not (isinstance(ts, (int, float)) and math.isfinite(ts)
                    and own - self.BEHIND_S <= ts <= own + self.AHEAD_S):
                ts = own
                self.replaced += 1
        ts = max(float(ts), self._last)
        self._last = ts
        if msg.is_error_frame:  # candump -l: the error class in the ID, CAN_ERR_FLAG set
            self.error_frames += 1
            err = (msg.arbitration_id & 0x1FFFFFFF) | 0x20000000
            self._file.write(f"({ts:.6f}) {self.channel} {err:08X}#"
                             f"{bytes(msg.data).hex().upper()}\n")
            self.count += 1
            return
        aid = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
        if msg.is_remote_frame:
            body = "R"
        elif msg.is_fd:  # candump -l: ID##<flags nibble><data>, flags BRS=1 ESI=2
            flags = (1 if msg.bitrate_switch else 0) | (2 if msg.error_state_indicator else 0)
            body = f"#{flags:X}{bytes(msg.data).hex().upper()}"
        else:
            body = bytes(msg.data).hex().upper()
        self._file.write(f"({ts:.6f}) {self.channel} {aid}#{body}\n")
        self.count += 1

    def stop(self) -> None:
        if not self._file.closed:
            self._file.flush()
            self._file.close()


def environ_bus_default() -> str:
    """Default ``--bus``: ``$TURBOJET_BUS`` if set (scripts/vcan-vm sets it), else ``auto``."""
    return os.environ.get("TURBOJET_BUS") or "auto"
