"""Pack and parse the turbojet CAN frames (dbc/turbojet.dbc) with E2E and SecOC protection.

Modelled on opendbc's packer/parser: a :class:`Packer` fills the alive counter, the CRC
and (with a :class:`~turbojet_shared.wire.secoc.KeyRing`) the SecOC trailer -- truncated
freshness value and truncated AES-CMAC -- of every frame it builds; a :class:`Parser` keeps
one :class:`MessageState` per message, drops frames with a wrong length, a wrong CRC, a bad
MAC, a stale freshness value, a bad counter or a value outside its DBC range (whole frame,
counted per message and reason) and answers "is this message fresh?" against its
``GenMsgCycleTime``.

Without a key ring (``keys=None``) frames carry a zero trailer and the parser does not
authenticate: that mode exists for tests and for tools that only look at payloads; the
processes always pass their keys.

Time is always passed in by the caller; nothing here reads a clock, so a replay
of the same frames with the same timestamps gives the same results.
"""

from __future__ import annotations

import functools
import importlib.resources
import math
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import cantools
from cantools.database import Database, Message

from turbojet_shared.wire.e2e import (
    COUNTER_MODULUS,
    CRC8_INIT,
    CRC8_XOR_OUT,
    CounterCheck,
    CounterStatus,
    counter_delta,
    crc8_update,
    data_id_bytes,
)
from turbojet_shared.wire.fvm import (
    HEARTBEATS,
    REQUESTS,
    RESPONSES,
    ReceiverFvm,
    self_described,
    split,
)
from turbojet_shared.wire.secoc import (
    FRAME_LEN,
    PAYLOAD_LEN,
    WINDOW_US,
    KeyRing,
)

SYNC_REQUESTS = frozenset(REQUESTS.values())
SYNC_RESPONSES = frozenset(RESPONSES.values())
SYNC_MESSAGES = SYNC_REQUESTS | SYNC_RESPONSES
"""The freshness synchronisation's messages (:mod:`turbojet_shared.wire.fvm`): every keyed
parser tracks them."""

__all__ = [
    "DLC",
    "ECU_STREAMS",
    "MAX_STREAMS",
    "SECOC_SIGNALS",
    "SYNC_MESSAGES",
    "DbcError",
    "EncodeValueError",
    "Frame",
    "MessageState",
    "Packer",
    "Parser",
    "Rejection",
    "dbc_path",
    "decode_log",
    "frame_counts",
    "load_database",
]

MAX_STREAMS = 16
"""Senders remembered per message with a stream signal (see :class:`Parser` ``streams``)."""
#: The silence after which a frame with counter 0 starts its sequence afresh (a restarted
#: sender: a process takes longer than this to come back), s; at least 1.5 periods. Shorter
#: silences are losses: a counter 0 after them is judged as a counter (attack review: at 1.5
#: periods a loss of 3 frames ending at counter 0, or a counter stuck at 0 every 20 ms, went
#: through as restarts)
RESTART_SILENCE_S = 0.5
ECU_STREAMS = {"ECU_FUEL_CMD": "SessionTag", "ECU_HEARTBEAT": "Session"}
"""The messages two ECUs on one bus both send, with the signal naming the sender: the
``streams`` of every receiver of them (plant, recorder, monitor, log decoder)."""
DLC = FRAME_LEN
"""Every frame of the contract is a 16-byte CAN FD frame: 8 payload bytes + the SecOC trailer."""
SECOC_SIGNALS = ("Freshness", "KeyId", "Mac")
"""The trailer's signals: filled by the Packer, never given by callers."""
_HEADER = frozenset({"Crc", "Counter", *SECOC_SIGNALS})


class DbcError(ValueError):
    """The DBC is missing, unreadable or is not the turbojet contract (one line)."""


def dbc_path() -> Path:
    """Locate ``turbojet.dbc``.

    Returns
    -------
    Path
        ``$TURBOJET_DBC`` if set; else ``turbojet_shared/data/turbojet.dbc`` inside the
        installed package (where the wheel puts it) if present, else the repository's
        ``dbc/turbojet.dbc``.

    Raises
    ------
    DbcError
        If none exists (a FileNotFoundError too).
    """
    import os

    env = os.environ.get("TURBOJET_DBC")
    if env:
        return Path(env)
    try:
        res = importlib.resources.files("turbojet_shared") / "data" / "turbojet.dbc"
        if isinstance(res, Path) and res.is_file():
            return res
    except (ModuleNotFoundError, FileNotFoundError, NotADirectoryError):
        pass
    repo = Path(__file__).resolve().parents[2] / "dbc" / "turbojet.dbc"
    if repo.is_file():
        return repo
    raise DbcError(f"turbojet.dbc found neither in the package data nor at {repo}")


@functools.cache
def load_database(path: str | Path | None = None) -> Database:
    """Load the DBC (strict: overlapping signals raise), cached per path.

    Parameters
    ----------
    path : str or Path, optional
        DBC file; default :func:`dbc_path`.

    Returns
    -------
    cantools.database.Database
        Shared, cached instance: treat it as read-only.

    Raises
    ------
    DbcError
        One line: the file is missing, not a DBC (truncated, garbled), or lacks the contract's
        frame layout (16-byte FD frames with the E2E header and the SecOC trailer).
    """
    p = Path(path or dbc_path())
    try:
        db = cantools.database.load_file(str(p), strict=True)
    except FileNotFoundError:
        raise DbcError(f"DBC {p} does not exist") from None
    except OSError as exc:
        raise DbcError(f"DBC {p} cannot be read: {exc.strerror or exc}") from None
    except Exception as exc:  # noqa: BLE001 -- cantools raises many kinds for a garbled file
        text = " ".join(str(exc).split())[:200]
        raise DbcError(f"DBC {p} is not a valid DBC file: {text}") from None
    if not db.messages:
        raise DbcError(f"DBC {p} holds no messages (truncated?)")
    for m in db.messages:
        try:
            _Spec.of(m)
        except ValueError as exc:
            raise DbcError(f"DBC {p}: {exc}") from None
    return db


class EncodeValueError(ValueError):
    """A frame could not be encoded; names the message and (if known) the signal."""

    def __init__(self, message_name: str, signal_name: str | None, text: str) -> None:
        where = message_name if signal_name is None else f"{message_name}.{signal_name}"
        super().__init__(f"{where}: {text}")
        self.message_name = message_name
        self.signal_name = signal_name


@dataclass(frozen=True, slots=True)
class Frame:
    """One accepted frame: decoded physical values (enums as plain ints).

    Attributes
    ----------
    name : str
        Message name from the DBC.
    signals : dict
        Signal name -> value (``Crc`` and ``Counter`` included).
    t : float
        Receive time as given by the caller.
    counter : int
        E2E alive counter of the frame.
    fv : int or None
        The full SecOC freshness value, trip and tick (None when the parser does not
        authenticate).
    sent_us : int or None
        When the sender sent it, on the receiver's clock (the tick less the trip's offset);
        None without authentication.
    """

    name: str
    signals: dict[str, float | int]
    t: float
    counter: int
    fv: int | None = None
    sent_us: int | None = None


@dataclass(frozen=True, slots=True)
class Rejection:
    """A frame of a known, subscribed message that was dropped.

    Attributes
    ----------
    name : str
        Message name.
    reason : str
        ``"dlc"``, ``"crc"``, ``"mac"``, ``"freshness"``, ``"late"``, ``"counter_repeated"``,
        ``"counter_wrong_sequence"``, ``"counter_invalid"`` or ``"range"``.
    t : float
        Receive time as given by the caller.
    data : bytes
        The raw payload.
    """

    name: str
    reason: str
    t: float
    data: bytes


_COUNTER_REASON = {
    CounterStatus.REPEATED: "counter_repeated",
    CounterStatus.WRONG_SEQUENCE: "counter_wrong_sequence",
    CounterStatus.INVALID: "counter_invalid",
}


@dataclass(frozen=True, slots=True)
class _Spec:
    """What is fixed per message: computed once from the DBC."""

    message: Message
    name: str
    frame_id: int
    crc_seed: int  # CRC register after the two data-ID bytes
    period_s: float | None
    signal_names: frozenset[str]
    ranges: tuple[tuple[str, float, float], ...]  # (signal, lo, hi) checked on receipt
    sender: str  # the DBC's sending node: whose trips a frame is verified under
    sync: str | None = None  # "req" / "resp": a freshness synchronisation frame

    @classmethod
    def of(cls, message: Message) -> _Spec:
        if message.is_extended_frame or message.length != DLC:
            raise ValueError(f"{message.name}: the contract has {DLC}-byte standard CAN FD "
                             f"frames only, this one is {message.length} bytes")
        names = frozenset(s.name for s in message.signals)
        if not {"Crc", "Counter"} <= names:
            raise ValueError(f"{message.name}: lacks the Crc/Counter E2E header")
        if not set(SECOC_SIGNALS) <= names:
            raise ValueError(f"{message.name}: lacks the Freshness/Mac SecOC trailer")
        for s in message.signals:
            if s.name not in SECOC_SIGNALS and s.start + s.length > 8 * PAYLOAD_LEN:
                raise ValueError(f"{message.name}.{s.name}: payload signals end at bit 63")
        ranges = []
        for s in message.signals:
            if s.name in _HEADER:
                continue
            tol = abs(s.scale) * 1e-6
            lo = -math.inf if s.minimum is None else float(s.minimum) - tol
            hi = math.inf if s.maximum is None else float(s.maximum) + tol
            ranges.append((s.name, lo, hi))
        cycle = message.cycle_time
        return cls(
            message=message,
            name=message.name,
            frame_id=message.frame_id,
            crc_seed=crc8_update(CRC8_INIT, data_id_bytes(message.frame_id)),
            period_s=cycle / 1000.0 if cycle else None,
            signal_names=names,
            ranges=tuple(ranges),
            sender=message.senders[0] if message.senders else "",
            sync=("req" if message.name in SYNC_REQUESTS else
                  "resp" if message.name in SYNC_RESPONSES else None),
        )


_ENCODE_ERRORS = (
    cantools.errors.Error,
    ValueError,
    TypeError,
    KeyError,
    OverflowError,
    AttributeError,
)


def _plain_numbers(data: dict[str, Any]) -> dict[str, Any] | None:
    """`data` with numpy scalars turned into Python numbers, or None if there were none."""
    if not any(hasattr(v, "item") and not isinstance(v, (int, float)) for v in data.values()):
        return None
    return {k: v.item() if hasattr(v, "item") else v for k, v in data.items()}


def _explain(spec: _Spec, data: Mapping[str, Any], exc: Exception) -> EncodeValueError:
    """Turn a cantools encode failure into an error naming message and signal."""
    missing = sorted(spec.signal_names - data.keys())
    if missing:
        return EncodeValueError(spec.name, missing[0], f"missing signal(s) {', '.join(missing)}")
    unknown = sorted(data.keys() - spec.signal_names)
    if unknown:
        return EncodeValueError(spec.name, unknown[0], f"no such signal(s) {', '.join(unknown)}")
    for sig in spec.message.signals:
        value = data[sig.name]
        choices = sig.conversion.choices or {}
        if isinstance(value, str):
            if value not in {str(c) for c in choices.values()}:
                return EncodeValueError(spec.name, sig.name, f"{value!r} is not one of its choices")
            continue
        if not isinstance(value, (int, float)):
            return EncodeValueError(spec.name, sig.name, f"cannot encode a {type(value).__name__}")
        if math.isnan(value) and not sig.is_float:
            return EncodeValueError(spec.name, sig.name, "NaN cannot be encoded (integer signal)")
        tol = abs(sig.scale) * 1e-6
        lo = -math.inf if sig.minimum is None else sig.minimum - tol
        hi = math.inf if sig.maximum is None else sig.maximum + tol
        if not lo <= value <= hi and not math.isnan(value):
            unit = f" {sig.unit}" if sig.unit else ""
            return EncodeValueError(
                spec.name,
                sig.name,
                f"value {value!r} outside [{sig.minimum}, {sig.maximum}]{unit}",
            )
    return EncodeValueError(spec.name, None, f"cannot encode: {exc}")


class Packer:
    """Builds E2E- and SecOC-protected :class:`can.Message` objects from physical values.

    Parameters
    ----------
    db : cantools.database.Database, optional
        Default :func:`load_database`.
    keys : KeyRing, optional
        The sender's keys. None: the trailer is zero (unauthenticated; tests and tools only).
    freshness : callable, optional
        Returns the next full freshness value (``SenderFvm.next`` over the monotonic clock,
        see :class:`turbojet_shared.bus.Sender`). Required with ``keys`` unless every
        :meth:`pack` call passes ``freshness=``.

    Notes
    -----
    Each message has its own alive counter, starting at 0 and advancing by one
    per successfully packed frame (0..14, wrapping). A caller-supplied
    ``Counter`` is used as given and the sequence continues from it. ``Crc`` is
    always computed here (a supplied value is overwritten). Bits that belong to
    no signal are zero.
    """

    def __init__(
        self,
        db: Database | None = None,
        keys: KeyRing | None = None,
        freshness: Callable[[], int] | None = None,
    ) -> None:
        self.db = db if db is not None else load_database()
        self._specs = {m.name: _Spec.of(m) for m in self.db.messages}
        self._counters = dict.fromkeys(self._specs, 0)
        self.keys = keys
        self.freshness = freshness

    def pack(
        self,
        name: str,
        values: Mapping[str, float | int | str],
        timestamp: float | None = None,
        freshness: int | None = None,
        extra: bytes = b"",
    ) -> can.Message:
        """Encode one frame.

        Parameters
        ----------
        name : str
            Message name, e.g. ``"PLANT_SENS_RPM"``.
        values : mapping
            Every signal except ``Crc`` and ``Counter`` (both optional), in
            physical units; enums as ints or choice names. Python or numpy
            scalars (numpy ones take a slower path).
        timestamp : float, optional
            Stored in the returned message (default 0.0).
        freshness : int, optional
            The full freshness value of this frame (default: the packer's source).
        extra : bytes
            Bytes the MAC covers beyond the frame (a synchronisation answer's challenge).

        Returns
        -------
        can.Message
            Standard-ID, 16-byte CAN FD frame with Counter, Crc, Freshness and Mac filled in.

        Raises
        ------
        KeyError
            Unknown message name.
        EncodeValueError
            (a ValueError) a value is out of its DBC range, not encodable, or a
            signal is missing/unknown; the text names message and signal.
        """
        try:
            spec = self._specs[name]
        except KeyError:
            raise KeyError(f"no message {name!r} in the DBC") from None
        data = dict(values)
        counter = data.setdefault("Counter", self._counters[name])
        data["Crc"] = 0
        for trailer in SECOC_SIGNALS:
            data[trailer] = 0
        try:
            payload = spec.message.encode(data, scaling=True, padding=False, strict=True)
        except _ENCODE_ERRORS as exc:
            plain = _plain_numbers(data)  # numpy scalars: cantools takes int/float/str only
            if plain is None:
                raise _explain(spec, data, exc) from None
            try:
                payload = spec.message.encode(plain, scaling=True, padding=False, strict=True)
            except _ENCODE_ERRORS as exc2:
                raise _explain(spec, plain, exc2) from None
        buf = bytearray(payload[:PAYLOAD_LEN])
        buf[0] = crc8_update(spec.crc_seed, memoryview(buf)[1:]) ^ CRC8_XOR_OUT
        if self.keys is not None:
            if freshness is None:
                if self.freshness is None:
                    raise ValueError("a keyed Packer needs a freshness source")
                freshness = self.freshness()
            data_out = self.keys.seal(spec.frame_id, bytes(buf), freshness, extra)
        else:
            fv = 0 if freshness is None else freshness
            data_out = bytes(buf) + (fv & 0xFFFFFF).to_bytes(3, "little") + bytes(5)
        self._counters[name] = (int(counter) + 1) % COUNTER_MODULUS
        return can.Message(
            timestamp=0.0 if timestamp is None else timestamp,
            arbitration_id=spec.frame_id,
            is_extended_id=False,
            is_fd=True,
            dlc=DLC,
            data=data_out,
        )

    def next_counter(self, name: str) -> int:
        """The Counter the next frame of `name` will carry."""
        return self._counters[name]


@dataclass(slots=True)
class MessageState:
    """Receive state of one message (like opendbc's MessageState).

    Attributes
    ----------
    name : str
        Message name.
    period_s : float or None
        ``GenMsgCycleTime`` in seconds; None for event-driven messages.
    timeout_s : float or None
        ``timeout_periods * period_s``; None for event-driven messages.
    last : Frame or None
        Last accepted frame.
    last_good_t : float or None
        Receive time of `last`.
    received, accepted : int
        Frames seen / accepted.
    dlc_errors, crc_errors, mac_errors, unsynced, freshness_errors, late_errors, counter_errors, range_errors : int
        Frames dropped per reason: ``mac`` no known trip of its sender verifies it (forged,
        altered, sealed with another key; or of a sender that has not answered a challenge
        for :data:`~turbojet_shared.wire.fvm.UNSYNCED_US`); ``unsynced`` of a sender this
        receiver has not synchronised with yet (at a start; a passive reader's before it saw
        the sender's trip); ``freshness`` a freshness value already seen (a replay or a
        duplicate), sent before the receiver's challenge (a recording), or ahead of the
        sender's clock by more than the window; ``late`` one never seen, in order, but older
        than the window (a genuine frame held up on the way).
    trip_last : dict
        The newest tick accepted of this message per trip (per sender run).
    stream_counters : dict
        For a message with a stream signal: the alive-counter check of each stream (each
        sender), keyed by the signal's raw value.
    lost : int
        Frames missed inside accepted OK_SOME_LOST steps (counter delta - 1).
    restarts : int
        Counter sequences started afresh: a frame with counter 0 after the stream was silent
        for more than :data:`RESTART_SILENCE_S` (and 1.5 periods) by the sender's
        authenticated freshness values (without keys: the receive times) -- a restarted
        sender, not a counter error.
    """

    name: str
    period_s: float | None
    timeout_s: float | None
    counter_check: CounterCheck
    last: Frame | None = None
    last_good_t: float | None = None
    received: int = 0
    accepted: int = 0
    dlc_errors: int = 0
    crc_errors: int = 0
    mac_errors: int = 0
    unsynced: int = 0
    freshness_errors: int = 0
    late_errors: int = 0
    counter_errors: int = 0
    range_errors: int = 0
    lost: int = 0
    restarts: int = 0
    trip_last: dict[int, int] = field(default_factory=dict)
    #: per-sender receive state of a message several senders share (``streams``)
    stream_counters: dict[int, CounterCheck] = field(default_factory=dict)

    def fresh(self, t: float) -> bool:
        """True if a good frame arrived within the timeout before `t`.

        For event-driven messages (no cycle time): True once any good frame arrived.
        """
        if self.last_good_t is None:
            return False
        return self.timeout_s is None or t - self.last_good_t <= self.timeout_s

    def counts(self) -> dict[str, int]:
        """The counters as a dict."""
        return {
            "received": self.received,
            "accepted": self.accepted,
            "dlc_errors": self.dlc_errors,
            "crc_errors": self.crc_errors,
            "mac_errors": self.mac_errors,
            "unsynced": self.unsynced,
            "freshness_errors": self.freshness_errors,
            "late_errors": self.late_errors,
            "counter_errors": self.counter_errors,
            "range_errors": self.range_errors,
            "lost": self.lost,
            "restarts": self.restarts,
        }


_COUNT_KEYS = ("received", "accepted", "dlc_errors", "crc_errors", "mac_errors", "unsynced",
               "freshness_errors", "late_errors", "counter_errors", "range_errors", "lost",
               "restarts")


class Parser:
    """Checks and decodes received frames; keeps per-message receive state.

    Parameters
    ----------
    db : cantools.database.Database, optional
        Default :func:`load_database`.
    names : iterable of str, optional
        Messages to track (default: all in the DBC). Frames of other DBC
        messages are counted as ``not_subscribed`` and ignored.
    timeout_periods : float, default 2.5
        A message is fresh if a good frame arrived within this many periods.
    max_counter_delta : int, default 2
        Largest accepted counter step (2 tolerates one lost frame).
    keys : KeyRing, optional
        Verify the SecOC trailer with these keys. None: no authentication (tests, tools).
    window_us : int or None, default :data:`~turbojet_shared.wire.secoc.WINDOW_US` (2 s)
        Largest distance between a frame's tick and where its sender's tick is now (the
        receiver's clock plus the trip's offset): older is ``late``, ahead ``freshness``.
        None: *a log's reading* -- a log's times are not the senders' clocks (a lockstep log
        is stamped on simulation time): a frame's tick is rebuilt near the newest accepted of
        its trip, no time window applies, and a frame must still be newer than the last
        accepted of its message and trip (a duplicated or replayed line is refused).
    fvm : ReceiverFvm, optional
        The freshness manager (:mod:`turbojet_shared.wire.fvm`): the senders' trips this
        receiver knows and the challenges it sends. Default with keys: a passive one (it
        learns trips from the challenges, answers and heartbeats it sees; a log's with
        ``window_us=None``). A live receiver that gates anything (the ECU, the plant, the
        drill tool) passes an active one and sends its :attr:`ReceiverFvm.outbox`.
    unchecked_ranges : iterable of str
        Messages whose DBC ranges the caller checks itself (the ECU's plausibility checker
        drops one sensor sample, not a frame): not range-checked here.
    on_reject : callable, optional
        Called with each :class:`Rejection` (e.g. to log it).
    max_rejections : int, default 1024
        Length of the :attr:`rejections` ring buffer.
    streams : mapping of str to str, optional
        Messages more than one sender may send, each with the (unsigned, Intel) signal that
        names its sender, e.g. ``{"ECU_FUEL_CMD": "SessionTag"}``: the freshness value and
        the alive counter are then checked per sender (two ECUs on one ID are two streams,
        not one stream of counter errors and replays). The signal is read after the MAC
        (it is authenticated); at most :data:`MAX_STREAMS` senders are remembered per
        message (the one silent longest is forgotten: its frames of the last window could
        then be replayed once -- it takes 16 other authentic senders within that window).

    Notes
    -----
    Order of checks: ID (unknown: ignored, counted), length (16), CRC, MAC (under each trip
    of its sender the receiver knows), freshness, counter, DBC ranges. Synchronisation frames
    (:data:`SYNC_MESSAGES`) go to the freshness manager: both name their own FV (Trip, TickHi);
    a challenge is verified over it and must be fresh, an answer is verified over it and the
    challenge it answers (one not for this receiver is counted with ``not_subscribed``);
    neither has its counter checked (two ECUs answer on one ID). A frame failing any check
    is dropped whole. Receive state -- the last freshness value, the alive counter -- is only
    ever changed by a frame whose MAC and freshness passed: a forged, corrupted or replayed
    frame cannot disturb the acceptance of the next genuine one. The counter re-synchronises
    on every authentic frame (see :class:`~turbojet_shared.wire.e2e.CounterCheck`). Without
    keys, the CRC is the only gate in front of the counter.
    """

    def __init__(
        self,
        db: Database | None = None,
        names: Iterable[str] | None = None,
        timeout_periods: float = 2.5,
        max_counter_delta: int = 2,
        *,
        keys: KeyRing | None = None,
        window_us: int | None = WINDOW_US,
        fvm: ReceiverFvm | None = None,
        unchecked_ranges: Iterable[str] = (),
        on_reject: Callable[[Rejection], None] | None = None,
        max_rejections: int = 1024,
        streams: Mapping[str, str] | None = None,
    ) -> None:
        self.db = db if db is not None else load_database()
        self._max_delta = int(max_counter_delta)
        self.keys = keys
        self.window_us = None if window_us is None else int(window_us)
        if keys is not None and fvm is None:
            fvm = ReceiverFvm(log=window_us is None)
        if fvm is not None and fvm.log != (window_us is None):
            raise ValueError("a log's freshness manager goes with window_us=None, and only")
        self.fvm = fvm
        self._unchecked = frozenset(unchecked_ranges)
        all_ids = {m.frame_id for m in self.db.messages}
        wanted = None if names is None else set(names)
        if wanted is not None and keys is not None:  # it takes part in the synchronisation:
            wanted |= (SYNC_MESSAGES if fvm.passive else  # an active one in its peers' part
                       {m for p in fvm.peers for m in (REQUESTS[(p, fvm.node)],
                                                       RESPONSES[(p, fvm.node)])})
        if wanted is not None:
            missing = wanted - {m.name for m in self.db.messages}
            if missing:
                raise KeyError(f"no such message(s) in the DBC: {sorted(missing)}")
        self._slots: dict[int, tuple[_Spec, MessageState, bool]] = {}
        self._by_name: dict[str, MessageState] = {}
        self._streams: dict[int, tuple[int, int]] = {}  # frame id -> (start bit, mask)
        for name, sig_name in (streams or {}).items():
            msg = self.db.get_message_by_name(name)  # KeyError names an unknown message
            sig = msg.get_signal_by_name(sig_name)
            if sig.byte_order != "little_endian" or sig.is_signed or sig.is_float:
                raise ValueError(f"stream signal {name}.{sig_name} must be an unsigned "
                                 "Intel integer")
            self._streams[msg.frame_id] = (sig.start, (1 << sig.length) - 1)
        for m in self.db.messages:
            if wanted is not None and m.name not in wanted:
                continue
            spec = _Spec.of(m)
            timeout = None if spec.period_s is None else timeout_periods * spec.period_s
            st = MessageState(m.name, spec.period_s, timeout, CounterCheck(max_counter_delta))
            self._slots[m.frame_id] = (spec, st, m.name not in self._unchecked)
            self._by_name[m.name] = st
        self._other_ids = frozenset(all_ids - self._slots.keys())
        self.unknown = 0
        self.not_subscribed = 0
        self.on_reject = on_reject
        self.rejections: deque[Rejection] = deque(maxlen=max_rejections)

    def _reject(self, name: str, reason: str, t: float, data: bytes) -> None:
        rej = Rejection(name, reason, t, data)
        self.rejections.append(rej)
        if self.on_reject is not None:
            self.on_reject(rej)

    def update(self, msg: can.Message, t: float, now_us: int | None = None) -> Frame | None:
        """Check and decode one received frame.

        Parameters
        ----------
        msg : can.Message
            The received frame.
        t : float
            Receive time (the caller's clock; stored, and read only without keys, for a
            sender's silence before a counter restart).
        now_us : int, optional
            The receiver's clock in microseconds (the processes pass their monotonic clock):
            where each known trip's tick should be is this plus the trip's offset; default:
            the frame's own receive timestamp (``msg.timestamp``).

        Returns
        -------
        Frame or None
            The decoded frame, or None if it was unknown, not subscribed or dropped.
        """
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            self.unknown += 1
            return None
        slot = self._slots.get(msg.arbitration_id)
        if slot is None:
            if msg.arbitration_id in self._other_ids:
                self.not_subscribed += 1
            else:
                self.unknown += 1
            return None
        spec, st, check_ranges = slot
        st.received += 1
        if now_us is None and not math.isfinite(float(msg.timestamp)):
            st.freshness_errors += 1  # a receive time that is no time: nothing to judge by
            self._reject(spec.name, "freshness", t, bytes(msg.data))
            return None
        data = bytes(msg.data)
        if len(data) != DLC:
            st.dlc_errors += 1
            self._reject(spec.name, "dlc", t, data)
            return None
        if crc8_update(spec.crc_seed, data[1:PAYLOAD_LEN]) ^ CRC8_XOR_OUT != data[0]:
            st.crc_errors += 1
            self._reject(spec.name, "crc", t, data)
            return None
        fv = sent_us = None
        keys = self.keys
        stream = self._streams.get(msg.arbitration_id)
        if stream is not None:
            stream = (int.from_bytes(data[:PAYLOAD_LEN], "little") >> stream[0]) & stream[1]
        prev_tick = None
        if keys is not None:
            fvm = self.fvm
            ref = int(now_us) if now_us is not None else round(float(msg.timestamp) * 1e6)
            fvm.tick(ref)  # (held challenges, a challenge back owed, a peer's periodic one)
            trunc = keys.truncated_fv(data)
            sender = spec.sender
            if spec.sync is not None:
                return self._sync(spec, st, msg, data, t, trunc, ref)
            found = None
            for trip, cand in fvm.candidates(sender, trunc, ref):
                if keys.verify(spec.frame_id, data, cand):
                    found = trip, cand
                    break
            if found is None and spec.name in HEARTBEATS and fvm.passive:
                signals = spec.message.decode(data, decode_choices=False, scaling=True)
                cand = fvm.on_heartbeat_candidate(sender, signals, trunc)
                if cand is not None and keys.verify(spec.frame_id, data, cand):
                    found = fvm.learn_seen(sender, cand, ref, "heartbeat"), cand
            if found is None and any(keys.verify(spec.frame_id, data, cand) for cand in
                                     fvm.announced_candidates(sender, trunc)):
                st.unsynced += 1  # under the trip its Hello announced: the answer is coming
                self._reject(spec.name, "unsynced", t, data)
                return None
            if found is None:
                if fvm.unsynced(sender, ref):
                    st.unsynced += 1
                    self._reject(spec.name, "unsynced", t, data)
                else:
                    st.mac_errors += 1
                    self._reject(spec.name, "mac", t, data)
                if sender in fvm.peers:  # a restarted sender? (rate-limited; passive: none;
                    fvm.challenge(sender, ref, hello=not fvm.knows(sender))  # lost: Hello,
                    # which the peer holds: it does not open this receiver -- tick() does)
                return None
            trip, fv = found
            tick = split(fv)[1]
            prev_tick = st.trip_last.get(trip.trip)
            window = self.window_us
            # late: older than where the sender's clock is now by more than the window (held
            # up on the way); ahead of it, or sent before the challenge, or not newer than
            # the last of this message and trip: freshness. A log judges no time.
            where = ref + trip.offset_us
            if (window is not None and (prev_tick is None or tick > prev_tick)
                    and where - tick > window):
                st.late_errors += 1
                self._reject(spec.name, "late", t, data)
                if sender in fvm.peers:  # held up -- or its clock drifted: measure it again
                    fvm.challenge(sender, ref)
                return None
            if ((prev_tick is not None and tick <= prev_tick) or tick < trip.floor
                    or (window is not None and tick - where > window)):
                st.freshness_errors += 1
                self._reject(spec.name, "freshness", t, data)
                if sender in fvm.peers and tick > trip.floor:  # ahead: its clock drifted?
                    fvm.challenge(sender, ref)
                return None
            st.trip_last.pop(trip.trip, None)
            st.trip_last[trip.trip] = tick
            if len(st.trip_last) > MAX_STREAMS:
                del st.trip_last[next(iter(st.trip_last))]
            fvm.accepted(sender, trip, tick)
            sent_us = None if window is None else fvm.sent_us(trip, tick)
            if prev_tick is None and len(st.trip_last) > 1 and stream is None \
                    and st.counter_check.last is not None:
                # the first frame of a new trip of its sender (it restarted): the counter
                # starts afresh, whatever the silence
                st.counter_check.last = None
                st.restarts += 1
        if stream is None:
            check = st.counter_check
        else:  # authentic and fresh: this sender is the most recent (dicts keep that order)
            check = st.stream_counters.pop(stream, None) or CounterCheck(self._max_delta)
            st.stream_counters[stream] = check
            if len(st.stream_counters) > MAX_STREAMS:  # forget the longest-silent sender
                old = next(iter(st.stream_counters))
                del st.stream_counters[old]
        counter = data[1] & 0x0F
        if counter == 0 and check.last is not None \
                and not check.classify(check.last, 0).accepted:
            # a restarted sender (its counter starts at 0) after a silence: the sequence
            # starts afresh (E2E's re-initialisation after no data), it is not a counter error
            silent = ((tick - prev_tick) * 1e-6 if prev_tick is not None
                      else None if fv is not None or st.last_good_t is None
                      else t - st.last_good_t)
            if silent is not None and silent > max(RESTART_SILENCE_S, 1.5 * (st.period_s or 0)):
                check.last = None
                st.restarts += 1
        previous = check.last
        status = check.update(counter)
        if not status.accepted:
            st.counter_errors += 1
            self._reject(spec.name, _COUNTER_REASON[status], t, data)
            return None
        if status is CounterStatus.OK_SOME_LOST and previous is not None:
            st.lost += counter_delta(previous, counter) - 1
        signals = spec.message.decode(data, decode_choices=False, scaling=True)
        if check_ranges:
            for sig, lo, hi in spec.ranges:
                v = signals[sig]
                if not lo <= v <= hi:  # NaN fails too
                    st.range_errors += 1
                    self._reject(spec.name, "range", t, data)
                    return None
        frame = Frame(spec.name, signals, t, counter, fv, sent_us)
        st.last = frame
        st.last_good_t = t
        st.accepted += 1
        return frame

    def _sync(self, spec: _Spec, st: MessageState, msg: can.Message, data: bytes, t: float,
              trunc: int, ref: int) -> Frame | None:
        """A synchronisation frame (CRC checked), self-describing (Trip, TickHi): a challenge
        is verified with its sender's key over the FV it names and must be fresh
        (:meth:`ReceiverFvm.on_request`), then noted (and, to this node, queued to be
        answered); an answer is verified over the challenge it answers."""
        fvm = self.fvm
        signals = spec.message.decode(data, decode_choices=False, scaling=True)
        for sig, lo, hi in spec.ranges:
            if not lo <= signals[sig] <= hi:
                st.range_errors += 1
                self._reject(spec.name, "range", t, data)
                return None
        fv = self_described(signals, trunc)
        if spec.sync == "req":
            if not self.keys.verify(spec.frame_id, data, fv):
                st.mac_errors += 1
                self._reject(spec.name, "mac", t, data)
                return None
            if not fvm.on_request(spec.sender, signals, fv, ref):  # a replayed challenge
                st.freshness_errors += 1
                self._reject(spec.name, "freshness", t, data)
                return None
            if fvm.passive and not fvm.trips[spec.sender].get(split(fv)[0]):
                fvm.learn_seen(spec.sender, fv, ref, "seen")  # (self-described: a trip)
        else:
            trip = fvm.on_response(spec.sender, spec.frame_id, data, signals, trunc, ref,
                                   self.keys.verify)
            if trip is None:  # an answer to another's challenge (or forged): not taken --
                st.received -= 1  # a frame not for this receiver, counted with not_subscribed
                self.not_subscribed += 1
                return None
        frame = Frame(spec.name, signals, t, data[1] & 0x0F, fv)
        st.last = frame
        st.last_good_t = t
        st.accepted += 1
        return frame

    def state(self, name: str) -> MessageState:
        """Receive state of message `name` (KeyError if not tracked)."""
        return self._by_name[name]

    def fresh(self, name: str, t: float) -> bool:
        """True if `name` had a good frame within its timeout before `t`."""
        return self._by_name[name].fresh(t)

    def last(self, name: str) -> Frame | None:
        """Last accepted frame of `name`, or None."""
        return self._by_name[name].last

    @property
    def names(self) -> tuple[str, ...]:
        """Tracked message names."""
        return tuple(self._by_name)

    def stats(self) -> dict[str, Any]:
        """Counts: totals, ``unknown``, ``not_subscribed`` and per-message ``messages``.

        Returns
        -------
        dict
            ``{"unknown": int, "not_subscribed": int, "received": int, "accepted": int,
            "dlc_errors": int, "crc_errors": int, "mac_errors": int, "freshness_errors": int,
            "late_errors": int,
            "counter_errors": int, "range_errors": int, "lost": int,
            "messages": {name: {...same per-message keys...}}}``
        """
        per = {name: st.counts() for name, st in self._by_name.items()}
        out: dict[str, Any] = {"unknown": self.unknown, "not_subscribed": self.not_subscribed}
        for key in _COUNT_KEYS:
            out[key] = sum(c[key] for c in per.values())
        out["messages"] = per
        return out


def decode_log(
    messages: Iterable[can.Message],
    db: Database | None = None,
    *,
    names: Iterable[str] | None = None,
    max_counter_delta: int = 2,
    parser: Parser | None = None,
    keys: KeyRing | None = None,
) -> Iterator[Frame]:
    """Decode recorded frames (e.g. ``can.LogReader(path)``) with the same checks.

    Parameters
    ----------
    messages : iterable of can.Message
        Frames in recorded order; each message's ``timestamp`` is used as `t`.
    db : cantools.database.Database, optional
        Default :func:`load_database`.
    names : iterable of str, optional
        Messages to decode (default all).
    max_counter_delta : int, default 2
        As for :class:`Parser`.
    parser : Parser, optional
        Use this parser (e.g. to read its ``stats()`` and ``rejections``
        afterwards); `db`, `names`, `max_counter_delta` and `keys` are then ignored.
    keys : KeyRing, optional
        Authenticate with these keys: a log's reading (``window_us=None``: the trips learned
        from the log's heartbeats and exchanges, no time window).

    Yields
    ------
    Frame
        Every accepted frame, in order. Rejected frames are skipped (counted in
        the parser).
    """
    p = (
        parser
        if parser is not None
        else Parser(db, names, max_counter_delta=max_counter_delta, keys=keys, max_rejections=0,
                    window_us=None)  # a log: its times are not the senders' clocks
    )
    for msg in messages:
        frame = p.update(msg, msg.timestamp)
        if frame is not None:
            yield frame


def frame_counts(stats: dict, *, stale: int = 0, range_samples: int = 0,
                 late: int = 0, session: int = 0) -> dict:
    """``{rx, accepted, rejected: {unknown_id, dlc, crc, mac, unsynced, freshness, late,
    counter, range, stale, session}}`` from a Parser's stats plus what the receiver dropped after the
    parser: ``stale`` (authentic frames outside the Tick window), ``range_samples`` (samples
    the plausibility check dropped), ``late`` (authentic frames past the receiver's deadline in
    control periods, added to the parser's late ones) and ``session`` (authentic commands of
    an ECU session that is not in charge). ``rx`` = ``accepted`` + the parser's
    rejections."""
    rejected = {
        "unknown_id": stats["unknown"] + stats["not_subscribed"],
        "dlc": stats["dlc_errors"],
        "crc": stats["crc_errors"],
        "mac": stats["mac_errors"],
        "unsynced": stats.get("unsynced", 0),
        "freshness": stats["freshness_errors"],
        "late": stats.get("late_errors", 0) + late,
        "counter": stats["counter_errors"],
        "range": stats["range_errors"] + range_samples,
        "stale": stale,
        "session": session,
    }
    rx = stats["received"] + stats["unknown"] + stats["not_subscribed"]
    return {"rx": rx, "accepted": stats["accepted"] - stale - late - session,
            "rejected": rejected}
