"""Authenticated frames in the manner of AUTOSAR SecOC: a truncated AES-CMAC and a truncated
freshness value in every frame (pure: no clock, no I/O; keys are handed in as bytes).

Secured frame (CAN FD, 16 bytes)::

    bytes 0..7   the application payload of the DBC (E2E CRC + counter in bytes 0..1)
    bytes 8..10  Freshness: the low 24 bits of the 64-bit freshness value FV, little-endian
    bytes 11..15 Mac: AES-128-CMAC(key, data_id || bytes 0..7 || FV), first 40 bits

* ``data_id`` is the 11-bit CAN ID as two bytes, low byte first (as the E2E CRC's data ID):
  a frame authentic under one ID fails under every other.
* ``FV`` is 8 bytes big-endian. The sender's FV is *microseconds since the Unix epoch*, made
  strictly increasing per sender (``max(previous + 1, clock)``, :class:`FreshnessCounter`): it
  cannot wrap (2^64 us is 584 000 years) and a restarted sender continues above its previous
  run without any stored state.
* The receiver rebuilds the full FV from the 24 transmitted bits as the value nearest its own
  clock (:func:`reconstruct`, unambiguous within +-8.39 s), verifies the MAC over that full FV,
  and accepts only if FV is newer than the last FV it accepted for that message (a replay,
  even a fast one, is refused) and within ``window_us`` of its clock (an old recording is
  refused even by a receiver that just started). Resynchronisation needs no message and no
  state: a restarted sender or receiver, or a bus that was silent, is accepted again with the
  next genuine frame. What it needs is clocks that agree within the window (one host: one
  clock; several hosts: NTP/PTP); a sender whose clock is off by more is refused and counted
  (``freshness``), never silently accepted.

Two keys: the *bus key* for every message, the *drill key* for ``TESTER_DRILL`` and
``PLANT_DRILL_ACK`` (so a node holding only the bus key -- the ECU -- cannot inject faults).
"""

from __future__ import annotations

import hmac
from collections.abc import Mapping
from dataclasses import dataclass

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

__all__ = [
    "DRILL_IDS",
    "FRAME_LEN",
    "FV_BITS",
    "KEY_BYTES",
    "MAC_BYTES",
    "PAYLOAD_LEN",
    "WINDOW_US",
    "FreshnessCounter",
    "KeyRing",
    "reconstruct",
]

PAYLOAD_LEN = 8
"""Application payload bytes (the DBC signals of the E2E-protected payload)."""
FV_BITS = 24
"""Transmitted (truncated) freshness bits."""
FV_BYTES = FV_BITS // 8
MAC_BYTES = 5
"""Transmitted (truncated) MAC bytes: 40 bits."""
FRAME_LEN = PAYLOAD_LEN + FV_BYTES + MAC_BYTES
"""Length of every secured frame: 16 bytes, a CAN FD length."""
KEY_BYTES = 16
"""AES-128."""
WINDOW_US = 2_000_000
"""Default acceptance window: a frame's freshness value may be at most 2 s from the
receiver's clock (either way)."""
DRILL_IDS = frozenset({0x500, 0x501})
"""TESTER_DRILL and PLANT_DRILL_ACK: keyed with the drill key."""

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


class FreshnessCounter:
    """The sender's freshness value: microseconds since the epoch, strictly increasing.

    ``next(now_us)`` returns ``max(previous + 1, now_us)``. One instance per sending process
    (shared by all its messages); the caller supplies the clock reading.
    """

    __slots__ = ("last",)

    def __init__(self) -> None:
        self.last = 0

    def next(self, now_us: int) -> int:
        fv = now_us if now_us > self.last else self.last + 1
        self.last = fv
        return fv


@dataclass(frozen=True)
class _Key:
    ctx: cmac.CMAC


def _ctx(key: bytes) -> cmac.CMAC:
    if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_BYTES:
        raise ValueError(f"a SecOC key is {KEY_BYTES} bytes (AES-128)")
    return cmac.CMAC(algorithms.AES(bytes(key)))


class KeyRing:
    """The keys of one node: the bus key and (optionally) the drill key.

    Parameters
    ----------
    bus_key : bytes, optional
        16 bytes; None: this node cannot send or verify bus messages.
    drill_key : bytes, optional
        16 bytes for :data:`DRILL_IDS`; None: this node cannot send or verify drills.
    """

    def __init__(self, bus_key: bytes | None, drill_key: bytes | None = None) -> None:
        self._bus = None if bus_key is None else _ctx(bus_key)
        self._drill = None if drill_key is None else _ctx(drill_key)
        self.has_bus_key = self._bus is not None
        self.has_drill_key = self._drill is not None

    def _base(self, data_id: int) -> cmac.CMAC | None:
        return self._drill if data_id in DRILL_IDS else self._bus

    def can_sign(self, data_id: int) -> bool:
        """True if this ring holds the key for ``data_id``."""
        return self._base(data_id) is not None

    def mac(self, data_id: int, payload: bytes, fv: int) -> bytes | None:
        """The truncated MAC (5 bytes) of a frame, or None without the key for ``data_id``.

        Parameters
        ----------
        data_id : int
            11-bit CAN ID.
        payload : bytes
            Bytes 0..7 of the frame.
        fv : int
            The full 64-bit freshness value.
        """
        base = self._base(data_id)
        if base is None:
            return None
        c = base.copy()
        c.update(bytes((data_id & 0xFF, data_id >> 8)) + bytes(payload[:PAYLOAD_LEN])
                 + (fv & 0xFFFF_FFFF_FFFF_FFFF).to_bytes(8, "big"))
        return c.finalize()[:MAC_BYTES]

    def record_mac(self, label: bytes, data: bytes) -> bytes | None:
        """The full 16-byte AES-CMAC, with the bus key, of a record that is no frame (e.g. the
        ECU's non-volatile memory, :mod:`ecu.nvm`): over ``label`` (the record's kind, >= 4
        bytes), its length and ``data``, so no record's input is ever a frame's (those are
        18 bytes, starting with the data ID); None without the bus key."""
        if self._bus is None:
            return None
        if len(label) < 4:
            raise ValueError("a record label is at least 4 bytes")
        c = self._bus.copy()
        c.update(bytes(label) + len(data).to_bytes(8, "big") + bytes(data))
        return c.finalize()

    def seal(self, data_id: int, payload: bytes, fv: int) -> bytes:
        """The 16-byte secured frame: payload, truncated FV, truncated MAC."""
        mac = self.mac(data_id, payload, fv)
        if mac is None:
            raise KeyError(f"no key for data ID {data_id:#x} "
                           f"({'drill' if data_id in DRILL_IDS else 'bus'} key missing)")
        return bytes(payload[:PAYLOAD_LEN]) + (fv & _FV_MASK).to_bytes(FV_BYTES, "little") + mac

    @staticmethod
    def truncated_fv(frame: bytes) -> int:
        """The 24 freshness bits of a secured frame."""
        return int.from_bytes(frame[PAYLOAD_LEN:PAYLOAD_LEN + FV_BYTES], "little")

    def verify(self, data_id: int, frame: bytes, fv: int) -> bool:
        """True if the MAC of the 16-byte ``frame`` is right for the full ``fv``.

        False also when the ring holds no key for ``data_id``. Constant-time comparison is not
        needed for a 40-bit tag compared once per frame, but :func:`hmac.compare_digest` is
        used anyway.
        """
        mac = self.mac(data_id, frame, fv)
        if mac is None:
            return False
        return hmac.compare_digest(mac, bytes(frame[PAYLOAD_LEN + FV_BYTES:FRAME_LEN]))

    def describe(self) -> Mapping[str, bool]:
        return {"bus_key": self.has_bus_key, "drill_key": self.has_drill_key}
