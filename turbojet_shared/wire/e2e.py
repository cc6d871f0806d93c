"""End-to-end (E2E) protection of the turbojet CAN frames, AUTOSAR E2E Profile-1 style.

Every frame in ``dbc/turbojet.dbc`` carries

* byte 0: ``Crc``, a CRC-8 SAE J1850 over the *data ID* followed by payload bytes 1..7;
* bits 8..11: ``Counter``, a 4-bit alive counter that counts 0, 1, ..., 14, 0, ...
  (15 is never sent, as in Profile 1).

CRC parameters (the AUTOSAR ``Crc_CalculateCRC8`` / SAE J1850 set):

=================  =======================
width              8 bit
polynomial         0x1D (x^8+x^4+x^3+x^2+1)
initial value      0xFF
final XOR          0xFF
reflected          no (MSB first)
check value        ``crc8_j1850(b"123456789") == 0x4B``
=================  =======================

The data ID is the 11-bit CAN identifier as two bytes, low byte first
(``id & 0xFF``, ``id >> 8``). Including it means a payload that is valid for
one message cannot pass the check under another identifier.

Everything here is pure (no clocks, no I/O); :class:`CounterCheck` holds only
the last counter value.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable

__all__ = [
    "COUNTER_MAX",
    "COUNTER_MODULUS",
    "CounterCheck",
    "CounterStatus",
    "compute_crc",
    "counter_delta",
    "crc8_j1850",
    "crc8_update",
    "data_id_bytes",
    "next_counter",
]

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOR_OUT = 0xFF

COUNTER_MAX = 14
"""Largest alive counter value that is sent (15 is reserved, never sent)."""
COUNTER_MODULUS = COUNTER_MAX + 1
"""The counter wraps modulo 15: ..., 13, 14, 0, 1, ..."""


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        reg = byte
        for _ in range(8):
            reg = ((reg << 1) ^ poly) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
        table.append(reg)
    return tuple(table)


_TABLE: tuple[int, ...] = _make_table(CRC8_POLY)


def crc8_update(register: int, data: Iterable[int]) -> int:
    """Feed bytes into a CRC-8 SAE J1850 shift register (no final XOR).

    Parameters
    ----------
    register : int
        Current register value; start with :data:`CRC8_INIT` (0xFF).
    data : iterable of int
        Bytes to feed (``bytes``, ``bytearray``, ``memoryview``...).

    Returns
    -------
    int
        The register after the bytes; XOR with :data:`CRC8_XOR_OUT` to finish.
        Lets callers precompute the register after a fixed prefix (the data ID).
    """
    table = _TABLE
    for byte in data:
        register = table[register ^ byte]
    return register


def crc8_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, final XOR 0xFF) of `data`.

    Parameters
    ----------
    data : bytes
        Input bytes.

    Returns
    -------
    int
        CRC in 0..255. ``crc8_j1850(b"123456789") == 0x4B``.
    """
    return crc8_update(CRC8_INIT, data) ^ CRC8_XOR_OUT


def data_id_bytes(arbitration_id: int) -> bytes:
    """The E2E data ID of a standard frame: the 11-bit CAN ID, low byte first.

    Parameters
    ----------
    arbitration_id : int
        Standard (11-bit) CAN identifier.

    Returns
    -------
    bytes
        ``bytes([id & 0xFF, id >> 8])``.

    Raises
    ------
    ValueError
        If the identifier does not fit in 11 bits.
    """
    if not 0 <= arbitration_id <= 0x7FF:
        raise ValueError(f"not an 11-bit CAN ID: {arbitration_id:#x}")
    return bytes((arbitration_id & 0xFF, arbitration_id >> 8))


def compute_crc(arbitration_id: int, payload: bytes) -> int:
    """E2E CRC of a frame: CRC-8 J1850 over data ID + payload bytes 1..7.

    Parameters
    ----------
    arbitration_id : int
        Standard CAN identifier of the frame.
    payload : bytes
        The frame (8-byte application payload, optionally followed by the SecOC
        trailer). Bytes 1..7 are covered; byte 0 (the CRC itself) and the trailer
        (bytes 8.., protected by the MAC) are not.

    Returns
    -------
    int
        The value byte 0 must hold.
    """
    reg = crc8_update(CRC8_INIT, data_id_bytes(arbitration_id))
    return crc8_update(reg, payload[1:8]) ^ CRC8_XOR_OUT


def next_counter(counter: int) -> int:
    """The alive counter value that follows `counter` (14 -> 0)."""
    return (counter + 1) % COUNTER_MODULUS


def counter_delta(previous: int, new: int) -> int:
    """Forward distance from `previous` to `new` modulo 15 (0..14)."""
    return (new - previous) % COUNTER_MODULUS


class CounterStatus(enum.Enum):
    """Result of an alive-counter check (names follow AUTOSAR E2E Profile 1)."""

    INITIAL = "initial"
    """First frame seen (nothing to compare with); accepted."""
    OK = "ok"
    """Counter advanced by exactly 1; accepted."""
    OK_SOME_LOST = "ok_some_lost"
    """Counter advanced by 2..max_delta (frames lost in between); accepted."""
    REPEATED = "repeated"
    """Same counter as before (a repeated/stuck frame); rejected."""
    WRONG_SEQUENCE = "wrong_sequence"
    """Counter jumped by more than max_delta (or went backwards); rejected."""
    INVALID = "invalid"
    """Counter value outside 0..14 (15 is never sent); rejected."""

    @property
    def accepted(self) -> bool:
        """True for the statuses whose frame is used (INITIAL, OK, OK_SOME_LOST)."""
        return self in _ACCEPTED


_ACCEPTED = frozenset({CounterStatus.INITIAL, CounterStatus.OK, CounterStatus.OK_SOME_LOST})


class CounterCheck:
    """Alive-counter checker of one message stream.

    Parameters
    ----------
    max_delta : int, default 2
        Largest accepted forward step. 1 accepts only consecutive frames;
        2 (the default) tolerates one lost frame.

    Notes
    -----
    :meth:`classify` is pure. :meth:`update` remembers the last counter and
    re-synchronises on every valid-range counter, accepted or not (as opendbc's
    parser does): after a WRONG_SEQUENCE frame the next consecutive frame is OK
    again, so a restarted sender is lost for one frame only.
    """

    __slots__ = ("last", "max_delta")

    def __init__(self, max_delta: int = 2) -> None:
        if not 1 <= max_delta <= COUNTER_MAX:
            raise ValueError(f"max_delta must be in 1..{COUNTER_MAX}, got {max_delta}")
        self.max_delta = max_delta
        self.last: int | None = None

    def classify(self, previous: int | None, new: int) -> CounterStatus:
        """Status of counter `new` following `previous` (None: no previous frame).

        Parameters
        ----------
        previous : int or None
            Counter of the last frame seen, or None if there was none.
        new : int
            Counter of the frame to check.

        Returns
        -------
        CounterStatus
        """
        if not 0 <= new <= COUNTER_MAX:
            return CounterStatus.INVALID
        if previous is None:
            return CounterStatus.INITIAL
        delta = (new - previous) % COUNTER_MODULUS
        if delta == 1:
            return CounterStatus.OK
        if delta == 0:
            return CounterStatus.REPEATED
        if delta <= self.max_delta:
            return CounterStatus.OK_SOME_LOST
        return CounterStatus.WRONG_SEQUENCE

    def update(self, new: int) -> CounterStatus:
        """Classify `new` against the stored counter, then store it (if in 0..14).

        Parameters
        ----------
        new : int
            Counter of the received frame.

        Returns
        -------
        CounterStatus
        """
        status = self.classify(self.last, new)
        if status is not CounterStatus.INVALID:
            self.last = new
        return status

    def reset(self) -> None:
        """Forget the last counter; the next frame is INITIAL."""
        self.last = None
