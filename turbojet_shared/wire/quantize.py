"""The numbers the wire carries, without building frames: cantools' encode -> decode round trip.

The offline simulator must see exactly what the CAN processes see, but encoding
every frame with cantools is too slow for long runs. These functions reproduce
the round trip bit for bit (tests/test_wire.py checks it against cantools).

What cantools 45 does, and so what is reproduced here:

* integer-coded signals: ``raw = round((value - offset) / scale)`` in float64
  with Python's :func:`round`, i.e. **round half to even** (0.015 rpm / 0.01 is
  1.5 -> 2, 0.025 / 0.01 is 2.5 -> 2); decode is ``raw * scale + offset``.
  Scale 1 and offset 0 signals are plain ``round(value)``.
* IEEE float32 signals (``SIG_VALTYPE_ 1``): the float64 value is rounded to
  the nearest float32 (overflow gives +-inf, NaN stays NaN) and decoded back to
  float64.

One deliberate difference, for the offline path only: values are **clipped to
the DBC minimum/maximum** first (the wire's :class:`~turbojet_shared.wire.codec.Packer`
raises instead). Signals with no DBC range are clipped to what their raw field
can hold (integers) or not at all (floats). NaN raises ValueError for integer
signals (cantools cannot encode it either) and passes through float signals.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from cantools.database import Database
from cantools.database.can.signal import Signal
from cantools.database.conversion import IdentityConversion

from turbojet_shared.wire.codec import load_database

__all__ = [
    "Quantizer",
    "SignalQuantizer",
    "VectorQuantizer",
    "quantize",
    "quantize_array",
]


@dataclass(frozen=True, slots=True)
class SignalQuantizer:
    """Round trip of one signal, with everything precomputed.

    Attributes
    ----------
    message, signal : str
        Names in the DBC.
    scale, offset : float
        Linear conversion of the signal.
    lo, hi : float
        Clip bounds (DBC min/max, else the raw field's range, else +-inf).
    is_float : bool
        IEEE float32 signal.
    identity : bool
        Scale 1 and offset 0 (cantools then skips the linear step).
    """

    message: str
    signal: str
    scale: float
    offset: float
    lo: float
    hi: float
    is_float: bool
    identity: bool

    @classmethod
    def of(cls, message: str, sig: Signal) -> SignalQuantizer:
        """Build from a cantools signal."""
        scale, offset = float(sig.scale), float(sig.offset)
        if sig.is_float:
            raw_lo, raw_hi = -math.inf, math.inf
        elif sig.is_signed:
            raw_lo, raw_hi = -(2 ** (sig.length - 1)), 2 ** (sig.length - 1) - 1
        else:
            raw_lo, raw_hi = 0, 2**sig.length - 1
        lo_hi = sorted((raw_lo * scale + offset, raw_hi * scale + offset))
        lo = lo_hi[0] if sig.minimum is None else float(sig.minimum)
        hi = lo_hi[1] if sig.maximum is None else float(sig.maximum)
        identity = isinstance(sig.conversion, IdentityConversion) or (
            scale == 1.0 and offset == 0.0
        )
        return cls(message, sig.name, scale, offset, lo, hi, bool(sig.is_float), identity)

    def _nan(self) -> ValueError:
        return ValueError(f"{self.message}.{self.signal}: NaN cannot be carried (integer signal)")

    def __call__(self, value: float) -> float:
        """Quantise one value (clipped to [lo, hi]); returns a float."""
        v = float(value)
        if v < self.lo:
            v = self.lo
        elif v > self.hi:
            v = self.hi
        if self.is_float:
            with np.errstate(over="ignore"):
                if self.identity:
                    return float(np.float32(v))
                return float(np.float32((v - self.offset) / self.scale)) * self.scale + self.offset
        if math.isnan(v):
            raise self._nan()
        if self.identity:
            return float(round(v))
        return round((v - self.offset) / self.scale) * self.scale + self.offset

    def array(self, values: np.ndarray) -> np.ndarray:
        """Quantise an array (any shape) elementwise; returns a new float64 array."""
        v = np.clip(np.asarray(values, dtype=np.float64), self.lo, self.hi)
        if self.is_float:
            with np.errstate(over="ignore"):
                if self.identity:
                    return v.astype(np.float32).astype(np.float64)
                raw = ((v - self.offset) / self.scale).astype(np.float32).astype(np.float64)
                return raw * self.scale + self.offset
        if np.isnan(v).any():
            raise self._nan()
        if self.identity:
            return np.rint(v) + 0.0  # + 0.0 turns -0.0 into 0.0, as round() -> int does
        return np.rint((v - self.offset) / self.scale) * self.scale + self.offset


class VectorQuantizer:
    """Quantise a vector whose element i is carried by signal ``signals[i]``.

    Parameters
    ----------
    quantizers : sequence of SignalQuantizer
        One per element; integer-coded signals only.

    Notes
    -----
    Elementwise the same operations as :meth:`SignalQuantizer.array`, so the
    result is identical, but one numpy pass for the whole vector (e.g. the
    five sensors of one tick).
    """

    def __init__(self, quantizers: Sequence[SignalQuantizer]) -> None:
        if any(q.is_float for q in quantizers):
            raise ValueError("VectorQuantizer handles integer-coded signals only")
        self.quantizers = tuple(quantizers)
        self._lo = np.array([q.lo for q in quantizers])
        self._hi = np.array([q.hi for q in quantizers])
        self._scale = np.array([1.0 if q.identity else q.scale for q in quantizers])
        self._offset = np.array([0.0 if q.identity else q.offset for q in quantizers])

    def __len__(self) -> int:
        return len(self.quantizers)

    def __call__(self, values: np.ndarray) -> np.ndarray:
        """Quantise ``values`` (shape ``(n,)`` or ``(..., n)``); returns a new array."""
        v = np.clip(np.asarray(values, dtype=np.float64), self._lo, self._hi)
        if np.isnan(v).any():
            bad = self.quantizers[int(np.argwhere(np.isnan(v))[0][-1])]
            raise bad._nan()
        return np.rint((v - self._offset) / self._scale) * self._scale + self._offset


class Quantizer:
    """All signals of a DBC, precomputed at construction.

    Parameters
    ----------
    db : cantools.database.Database, optional
        Default :func:`turbojet_shared.wire.codec.load_database`.
    """

    def __init__(self, db: Database | None = None) -> None:
        self.db = db if db is not None else load_database()
        self._signals = {
            (m.name, s.name): SignalQuantizer.of(m.name, s)
            for m in self.db.messages
            for s in m.signals
        }

    def signal(self, message_name: str, signal_name: str) -> SignalQuantizer:
        """The quantiser of one signal (KeyError naming both if unknown)."""
        try:
            return self._signals[(message_name, signal_name)]
        except KeyError:
            raise KeyError(f"no signal {message_name}.{signal_name} in the DBC") from None

    def quantize(self, message_name: str, signal_name: str, value: float) -> float:
        """Scalar round trip, see :func:`quantize`."""
        return self.signal(message_name, signal_name)(value)

    def quantize_array(self, message_name: str, signal_name: str, values: np.ndarray) -> np.ndarray:
        """Array round trip, see :func:`quantize_array`."""
        return self.signal(message_name, signal_name).array(values)

    def vector(self, signals: Sequence[tuple[str, str]]) -> VectorQuantizer:
        """A :class:`VectorQuantizer` for ``[(message, signal), ...]``."""
        return VectorQuantizer([self.signal(m, s) for m, s in signals])


@functools.cache
def _default() -> Quantizer:
    return Quantizer()


def quantize(message_name: str, signal_name: str, value: float) -> float:
    """The value signal `signal_name` of `message_name` carries for `value`.

    Parameters
    ----------
    message_name, signal_name : str
        Names in the DBC, e.g. ``("PLANT_SENS_RPM", "Rpm")``.
    value : float
        Physical value; clipped to the DBC minimum/maximum first.

    Returns
    -------
    float
        Exactly what cantools' encode -> decode gives for the clipped value.

    Raises
    ------
    KeyError
        Unknown message or signal.
    ValueError
        NaN for an integer-coded signal.
    """
    return _default().quantize(message_name, signal_name, value)


def quantize_array(message_name: str, signal_name: str, values: np.ndarray) -> np.ndarray:
    """Elementwise :func:`quantize` of an array; returns a new float64 array."""
    return _default().quantize_array(message_name, signal_name, values)
