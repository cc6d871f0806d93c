"""Plausibility of the ECU's sensor inputs, before the estimators (pure: no I/O after loading,
no clock).

Each sample is checked against

* its **range**: the sensor signal's DBC range (the physical envelope; the one source of the
  limits is ``dbc/turbojet.dbc``), and finite;
* its **rate of change**: at most ``max_step + max_rate * (dt - 10 ms)`` from the last
  *accepted* sample of that sensor, ``dt`` apart (``ecu/data/plausibility.toml`` gives both per
  sensor and says how each was chosen: a sensor bias fault of up to 0.3 of nominal passes, so
  the fault diagnosis still sees it).

A sample that fails is *dropped*: NaN in the returned vector, counted per sensor
(``range_drops``; the process reports them as ``frames.rejected.range``). The reference of the
rate check stays the last accepted sample, so one wild value does not disturb the next good one.

Contract with the ECU core (issue 11 <-> the FD issue): a dropped sample is NaN in the
measurement vector; the core treats NaN as a missing sample and, sustained, as a failed sensor.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from turbojet_shared.model import SENSORS
from turbojet_shared.wire.codec import load_database
from turbojet_shared.wire.view import SENSOR_SIGNALS

__all__ = ["DEFAULT_LIMITS", "PlausibilityChecker", "SensorLimit", "load_limits"]

DT = 0.01
DEFAULT_LIMITS = "plausibility.toml"


class PlausibilityError(ValueError):
    """A plausibility limits file that is missing or malformed (one line)."""


@dataclass(frozen=True, slots=True)
class SensorLimit:
    name: str
    lo: float
    hi: float
    max_step: float
    max_rate: float


def load_limits(path: str | Path | None = None) -> tuple[SensorLimit, ...]:
    """Limits per sensor in SENSORS order: range from the DBC, ``max_step`` from ``path``
    (default ``ecu/data/plausibility.toml``)."""
    if path is None:
        text = (resources.files("ecu") / "data" / DEFAULT_LIMITS).read_text(encoding="utf-8")
        where = f"ecu/data/{DEFAULT_LIMITS}"
    else:
        where = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise PlausibilityError(f"plausibility file {where}: {exc.strerror or exc}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise PlausibilityError(f"plausibility file {where} is not valid TOML: {exc}") from None
    db = load_database()
    out = []
    for name, (msg, sig) in zip(SENSORS, SENSOR_SIGNALS):
        s = db.get_message_by_name(msg).get_signal_by_name(sig)
        entry = raw.get(name) if isinstance(raw.get(name), dict) else {}
        vals = []
        for key in ("max_step", "max_rate"):
            v = entry.get(key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v <= 0:
                raise PlausibilityError(f"plausibility file {where}: {name}.{key} must be a "
                                        f"finite number > 0, got {v!r}")
            vals.append(float(v))
        out.append(SensorLimit(name, float(s.minimum), float(s.maximum), *vals))
    extra = sorted(set(raw) - set(SENSORS))
    if extra:
        raise PlausibilityError(f"plausibility file {where}: unknown sensor(s) {extra}; "
                                f"allowed: {', '.join(SENSORS)}")
    return tuple(out)


class PlausibilityChecker:
    """Range and rate check of the five sensors, sample by sample.

    ``check(y, k)`` returns a new vector: ``y`` with every implausible sample replaced by NaN.
    ``k`` is the sample index (the unwrapped Tick); ``dt = (k - k_last_accepted) * 10 ms``.
    """

    def __init__(self, limits: tuple[SensorLimit, ...] | None = None) -> None:
        self.limits = limits or load_limits()
        self.lo = np.array([lim.lo for lim in self.limits])
        self.hi = np.array([lim.hi for lim in self.limits])
        self.step = np.array([lim.max_step for lim in self.limits])
        self.rate = np.array([lim.max_rate for lim in self.limits])
        n = len(self.limits)
        self.last = np.full(n, np.nan)  # last accepted value per sensor
        self.last_k = np.zeros(n, dtype=np.int64)
        self.range_drops = np.zeros(n, dtype=np.int64)  # out of range or not finite
        self.rate_drops = np.zeros(n, dtype=np.int64)

    def reset(self) -> None:
        """Forget the history (a restarted plant)."""
        self.last[:] = np.nan

    @property
    def drops(self) -> int:
        return int(self.range_drops.sum() + self.rate_drops.sum())

    def check(self, y: NDArray[np.float64], k: int) -> NDArray[np.float64]:
        y = np.asarray(y, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            in_range = (y >= self.lo) & (y <= self.hi)  # NaN -> False
            dt = np.maximum(1, k - self.last_k) * DT
            jump = np.abs(y - self.last)
            known = np.isfinite(self.last)
            rate_ok = ~known | (jump <= self.step + self.rate * (dt - DT))
        ok = in_range & rate_ok
        self.range_drops += ~in_range
        self.rate_drops += in_range & ~rate_ok
        self.last[ok] = y[ok]
        self.last_k[ok] = k
        out = y.copy()
        out[~ok] = np.nan
        return out
