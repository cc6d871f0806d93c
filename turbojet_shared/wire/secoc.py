"""Authenticated frames in the manner of AUTOSAR SecOC: a truncated AES-CMAC and a truncated
freshness value in every frame (pure: no clock, no I/O; keys are handed in as bytes).

Secured frame (CAN FD, 16 bytes)::

    bytes 0..7   the application payload of the DBC (E2E CRC + counter in bytes 0..1)
    bytes 8..10  Freshness: the low 24 bits of the 64-bit freshness value FV, little-endian
    bytes 11..15 KeyId (bits 88..89): the generation of the sender's key (0..3);
                 Mac (bits 90..127): AES-128-CMAC(K[sender, KeyId], data_id || bytes 0..7 ||
                 FV), its first 40 bits (little-endian) shifted right by 2: 38 bits

* ``data_id`` is the 11-bit CAN ID as two bytes, low byte first (as the E2E CRC's data ID):
  a frame authentic under one ID fails under every other.
* ``FV`` is 8 bytes big-endian: the sender's *trip* (bits 40..63, random, chosen at its
  start) and *tick* (bits 0..39, its monotonic microseconds since the trip began, strictly
  increasing), :mod:`turbojet_shared.wire.fvm` (issue 23 item 2; before, it was wall-clock
  time, and a clock step refused every frame for its length).
* The receiver learns each sender's trip and clock offset from an authenticated
  challenge-response exchange, rebuilds the full tick from the 24 transmitted bits as the
  value nearest where the sender's clock is now (:func:`reconstruct`, unambiguous within
  +-8.39 s), verifies the MAC over the full FV, and accepts only if it is newer than the last
  accepted of that message and trip, not sent before the receiver's challenge, and within
  ``window_us`` of where the sender is.
* A synchronisation answer's MAC also covers the challenge's full FV (``extra``, 8 bytes after
  the FV): no recorded answer verifies for a new challenge.

**A key per sender** (issue 23 item 1). Two masters: the *bus key* for every message, the
*drill key* for ``TESTER_DRILL`` and ``PLANT_DRILL_ACK`` (so a node holding only the bus key --
the ECU -- cannot inject faults). Each message is sealed with its *sender's* key, derived from
its domain's master with HKDF-SHA256 (info ``turbojet-secoc/<domain>/<sender>``, the sender the
DBC names: ECU, PLANT, TESTER), so every receiver accepts each ID only under its sender's key:
a frame the plant seals with its own key on an ECU ID fails the MAC (``mac``). A ring made for
a ``node`` seals only that node's messages (a software guard, not a boundary: with symmetric
keys a node that verifies another's frames holds the key to forge them; docs/threat-model.md).

**Rotation.** A master may come in up to two generations (:class:`KeySet`; a key file with
lines ``G: <hex>``, the last line current): senders seal with the current one and write its
generation G (mod 4) into KeyId, receivers verify with the generation the frame names, so the
old and the new key are valid at once while the nodes are switched over.
"""

from __future__ import annotations

import hmac
from collections.abc import Mapping
from dataclasses import dataclass, field

from cryptography.hazmat.primitives import cmac, hashes
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

__all__ = [
    "DRILL_IDS",
    "FRAME_LEN",
    "FV_BITS",
    "KEY_BYTES",
    "KEY_GENERATIONS",
    "MAC_BITS",
    "MAC_BYTES",
    "PAYLOAD_LEN",
    "WINDOW_US",
    "KeyRing",
    "KeySet",
    "derive_sender_key",
    "reconstruct",
]

PAYLOAD_LEN = 8
"""Application payload bytes (the DBC signals of the E2E-protected payload)."""
FV_BITS = 24
"""Transmitted (truncated) freshness bits."""
FV_BYTES = FV_BITS // 8
MAC_BYTES = 5
"""Trailer bytes after the freshness value: KeyId (2 bits) and the truncated MAC (38 bits)."""
MAC_BITS = 38
"""Transmitted (truncated) MAC bits."""
KEY_GENERATIONS = 4
"""KeyId is 2 bits: a key generation G is sent as G mod 4."""
FRAME_LEN = PAYLOAD_LEN + FV_BYTES + MAC_BYTES
"""Length of every secured frame: 16 bytes, a CAN FD length."""
KEY_BYTES = 16
"""AES-128."""
WINDOW_US = 2_000_000
"""Default acceptance window: a frame's freshness value may be at most 2 s from the
receiver's clock (either way)."""
DRILL_IDS = frozenset({0x500, 0x501, 0x7E2, 0x7E3, 0x7EA, 0x7EB})
"""TESTER_DRILL, PLANT_DRILL_ACK and the drill domain's synchronisation (TESTER_SYNC_REQ,
PLANT_DRILL_REQ, TESTER_SYNC_RESP, PLANT_DRILL_SYNC): keyed with the drill key."""

_FV_SPAN = 1 << FV_BITS
_FV_MASK = _FV_SPAN - 1
_FV_HALF = _FV_SPAN >> 1


def reconstruct(truncated: int, reference_us: int) -> int:
    """The full freshness value with low bits ``truncated`` nearest to ``reference_us``.

    Parameters
    ----------
    truncated : int
        The 24 transmitted bits.
    reference_us : int
        The receiver's clock, microseconds since the epoch.

    Returns
    -------
    int
        ``reference_us + d`` with ``d`` in [-2^23, 2^23) and the low 24 bits equal to
        ``truncated``.
    """
    d = (truncated - reference_us) & _FV_MASK
    if d >= _FV_HALF:
        d -= _FV_SPAN
    return reference_us + d


@dataclass(frozen=True)
class KeySet:
    """One master key in up to two generations: ``keys`` {generation: 16 bytes}, ``current``
    the one senders seal with. A plain key is generation 0."""

    keys: Mapping[int, bytes]
    current: int = 0

    def __post_init__(self) -> None:
        if not self.keys or len(self.keys) > 2:
            raise ValueError("a key set holds one or two generations")
        if self.current not in self.keys:
            raise ValueError(f"current generation {self.current} is not in the set")
        ids = {g % KEY_GENERATIONS for g in self.keys}
        if len(ids) != len(self.keys) or any(g < 0 for g in self.keys):
            raise ValueError("two generations of a key set must differ mod 4 (KeyId)")
        for k in self.keys.values():
            _check_key(k)

    @classmethod
    def of(cls, key: KeySet | bytes | None) -> KeySet | None:
        if key is None or isinstance(key, KeySet):
            return key
        return cls({0: bytes(key)}, 0)


def _check_key(key: bytes) -> None:
    if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_BYTES:
        raise ValueError(f"a SecOC key is {KEY_BYTES} bytes (AES-128)")


def _ctx(key: bytes) -> cmac.CMAC:
    _check_key(key)
    return cmac.CMAC(algorithms.AES(bytes(key)))


def derive_sender_key(master: bytes, domain: str, sender: str) -> bytes:
    """K[sender] = HKDF-SHA256(master, salt "turbojet-secoc-v2", info
    "turbojet-secoc/<domain>/<sender>"), 16 bytes."""
    _check_key(master)
    return HKDF(algorithm=hashes.SHA256(), length=KEY_BYTES, salt=b"turbojet-secoc-v2",
                info=f"turbojet-secoc/{domain}/{sender}".encode()).derive(bytes(master))


_SENDERS: dict[int, str] | None = None


def _senders() -> dict[int, str]:
    """CAN ID -> the DBC's sender node (the contract's)."""
    global _SENDERS
    if _SENDERS is None:
        from turbojet_shared.wire.codec import load_database  # (codec imports this module)

        _SENDERS = {m.frame_id: m.senders[0] for m in load_database().messages}
    return _SENDERS


def _trailer(raw_mac: bytes, gen: int) -> bytes:
    """KeyId in bits 0..1 and above it the CMAC's first 40 bits (little-endian) less their
    lowest 2: :data:`MAC_BITS` of MAC (5 bytes)."""
    x = int.from_bytes(raw_mac[:MAC_BYTES], "little") >> (8 * MAC_BYTES - MAC_BITS)
    return ((x << 2) | (gen % KEY_GENERATIONS)).to_bytes(MAC_BYTES, "little")


@dataclass
class _Domain:
    keys: KeySet
    ctx: dict[tuple[str, int], cmac.CMAC] = field(default_factory=dict)
    by_id: dict[int, int] = field(default_factory=dict)  # KeyId -> generation

    def __post_init__(self) -> None:
        self.by_id = {g % KEY_GENERATIONS: g for g in self.keys.keys}

    def context(self, name: str, sender: str, gen: int) -> cmac.CMAC:
        c = self.ctx.get((sender, gen))
        if c is None:
            c = self.ctx[(sender, gen)] = _ctx(derive_sender_key(self.keys.keys[gen], name,
                                                                 sender))
        return c


class KeyRing:
    """The keys of one node: the bus key and (optionally) the drill key.

    Parameters
    ----------
    bus_key : KeySet or bytes, optional
        The bus master (16 bytes, or up to two generations); None: this node cannot send or
        verify bus messages.
    drill_key : KeySet or bytes, optional
        The drill master for :data:`DRILL_IDS`; None: this node cannot send or verify drills.
    node : str, optional
        "ECU", "PLANT" or "TESTER": the ring seals only the messages the DBC says this node
        sends (None: any -- a tool or a test standing in for several nodes).
    """

    def __init__(self, bus_key: KeySet | bytes | None, drill_key: KeySet | bytes | None = None,
                 *, node: str | None = None) -> None:
        bus, drill = KeySet.of(bus_key), KeySet.of(drill_key)
        self._bus = None if bus is None else _Domain(bus)
        self._drill = None if drill is None else _Domain(drill)
        #: the record keys: the current generation seals, any verifies (a record written
        #: before a rotation still loads)
        self._bus_record = (None if bus is None else
                            {g: _ctx(k) for g, k in bus.keys.items()})
        self._bus_current = None if bus is None else bus.current
        self.node = node
        self.has_bus_key = self._bus is not None
        self.has_drill_key = self._drill is not None

    def _domain(self, data_id: int) -> tuple[str, _Domain | None]:
        return ("drill", self._drill) if data_id in DRILL_IDS else ("bus", self._bus)

    def can_sign(self, data_id: int) -> bool:
        """True if this ring holds the key for ``data_id`` and may seal it (its node sends
        it)."""
        return (self._domain(data_id)[1] is not None and data_id in _senders()
                and (self.node is None or _senders()[data_id] == self.node))

    def _raw_mac(self, data_id: int, payload: bytes, fv: int, sender: str,
                 gen: int, extra: bytes = b"") -> bytes | None:
        name, dom = self._domain(data_id)
        if dom is None or gen not in dom.keys.keys:
            return None
        c = dom.context(name, sender, gen).copy()
        c.update(bytes((data_id & 0xFF, data_id >> 8)) + bytes(payload[:PAYLOAD_LEN])
                 + (fv & 0xFFFF_FFFF_FFFF_FFFF).to_bytes(8, "big") + bytes(extra))
        return c.finalize()

    def mac(self, data_id: int, payload: bytes, fv: int) -> bytes | None:
        """The 5 trailer bytes after the freshness value (KeyId + 38-bit MAC) of a frame
        sealed now, by the ID's sender with its current key; None without that key.

        Parameters
        ----------
        data_id : int
            11-bit CAN ID.
        payload : bytes
            Bytes 0..7 of the frame.
        fv : int
            The full 64-bit freshness value.
        """
        if not self.can_sign(data_id):  # (the node guard: only this node's messages)
            return None
        sender = _senders()[data_id]
        dom = self._domain(data_id)[1]
        gen = dom.keys.current
        raw = self._raw_mac(data_id, payload, fv, sender, gen)
        return None if raw is None else _trailer(raw, gen)

    def record_mac(self, label: bytes, data: bytes, generation: int | None = None
                   ) -> bytes | None:
        """The full 16-byte AES-CMAC, with the bus key (``generation``, default the current
        one), of a record that is no frame (e.g. the ECU's non-volatile memory,
        :mod:`ecu.nvm`): over ``label`` (the record's kind, >= 4 bytes), its length and
        ``data``, so no record's input is ever a frame's (those are 18 bytes, starting with the
        data ID, and under a derived key); None without that key."""
        if self._bus_record is None:
            return None
        if len(label) < 4:
            raise ValueError("a record label is at least 4 bytes")
        ctx = self._bus_record.get(self._bus_current if generation is None else generation)
        if ctx is None:
            return None
        c = ctx.copy()
        c.update(bytes(label) + len(data).to_bytes(8, "big") + bytes(data))
        return c.finalize()

    def record_verifies(self, label: bytes, data: bytes, tag: bytes) -> bool:
        """Whether ``tag`` is the record MAC of ``data`` under any generation of the bus key
        this ring holds."""
        return self._bus_record is not None and any(
            hmac.compare_digest(self.record_mac(label, data, g), bytes(tag))
            for g in self._bus_record)

    def seal(self, data_id: int, payload: bytes, fv: int, extra: bytes = b"") -> bytes:
        """The 16-byte secured frame: payload, truncated FV, KeyId and truncated MAC.
        ``extra``: bytes the MAC covers that the frame does not carry (a synchronisation
        response's challenge, :mod:`turbojet_shared.wire.fvm`)."""
        if not self.can_sign(data_id):
            name, dom = self._domain(data_id)
            why = (f"{name} key missing" if dom is None else
                   "not in the DBC" if data_id not in _senders() else
                   f"sent by {_senders()[data_id]}, this ring is {self.node}'s")
            raise KeyError(f"no key to seal data ID {data_id:#x} ({why})")
        return self.sealed_as(_senders()[data_id], data_id, payload, fv, extra)

    def sealed_as(self, sender: str, data_id: int, payload: bytes, fv: int,
                  extra: bytes = b"") -> bytes:
        """``data_id``'s frame sealed with ``sender``'s key whoever the DBC says sends it: what
        a node holding that key could put on the bus (tests and attack tools; :meth:`seal`
        is the sender's own)."""
        name, dom = self._domain(data_id)
        if dom is None:
            raise KeyError(f"no {name} key")
        if self.node is not None and sender != self.node:
            raise KeyError(f"this ring is {self.node}'s: it seals as {self.node} only")
        gen = dom.keys.current
        raw = self._raw_mac(data_id, payload, fv, sender, gen, extra)
        return (bytes(payload[:PAYLOAD_LEN]) + (fv & _FV_MASK).to_bytes(FV_BYTES, "little")
                + _trailer(raw, gen))

    @staticmethod
    def truncated_fv(frame: bytes) -> int:
        """The 24 freshness bits of a secured frame."""
        return int.from_bytes(frame[PAYLOAD_LEN:PAYLOAD_LEN + FV_BYTES], "little")

    def verify(self, data_id: int, frame: bytes, fv: int, extra: bytes = b"") -> bool:
        """True if the MAC of the 16-byte ``frame`` is right for the full ``fv`` under the key
        of the ID's sender in the generation the frame's KeyId names.

        False also when the ring holds no such key (an unknown ID, a generation it does not
        have). The comparison is :func:`hmac.compare_digest`.
        """
        sender = _senders().get(data_id)
        dom = self._domain(data_id)[1]
        if sender is None or dom is None or len(frame) < FRAME_LEN:
            return False
        got = bytes(frame[PAYLOAD_LEN + FV_BYTES:FRAME_LEN])
        gen = dom.by_id.get(got[0] % KEY_GENERATIONS)
        if gen is None:
            return False
        raw = self._raw_mac(data_id, frame, fv, sender, gen, extra)
        return raw is not None and hmac.compare_digest(_trailer(raw, gen), got)

    def describe(self) -> Mapping[str, object]:
        return {"bus_key": self.has_bus_key, "drill_key": self.has_drill_key,
                "node": self.node}
