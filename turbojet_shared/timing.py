"""Timing instrumentation shared by the processes and the tools: HdrHistograms in microseconds
and the saturating microsecond fields of the timing frames.

A loop records one value per tick into a :class:`UsHistogram` (an ``hdrh`` HdrHistogram, 3
significant digits, 1 us .. 60 s): no allocation per record, percentiles at any time, logged at
shutdown. :func:`us_field` turns seconds into a frame's u16 microsecond field and says when it
saturated, so a frame never shows a clipped value as if it were measured (the ``...Sat`` bits of
``ECU_TIMING`` and ``PLANT_TIMING``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from hdrh.histogram import HdrHistogram

__all__ = ["FIELD_MAX_US", "UsHistogram", "summarize_us", "us_field"]

#: Largest value a u16 microsecond field of a timing frame carries (65.5 ms: six periods and
#: more, so everything up to the watchdog and well beyond is exact).
FIELD_MAX_US = 65535
#: Largest value a histogram holds exactly (60 s); anything beyond is recorded as this and
#: counted in ``saturated``.
HIST_MAX_US = 60_000_000


class UsHistogram:
    """HdrHistogram of durations in microseconds (``record`` takes seconds or microseconds)."""

    __slots__ = ("_h", "saturated")

    def __init__(self) -> None:
        self._h = HdrHistogram(1, HIST_MAX_US, 3)
        self.saturated = 0

    def record_us(self, us: float, count: int = 1) -> None:
        if count <= 0:
            return
        v = 0 if math.isnan(us) else round(us)  # NaN -> 0
        if v < 0:
            v = 0
        elif v > HIST_MAX_US:
            v = HIST_MAX_US
            self.saturated += count
        self._h.record_value(v, count)

    def record_s(self, seconds: float) -> None:
        self.record_us(seconds * 1e6)

    @property
    def count(self) -> int:
        return int(self._h.get_total_count())

    def percentile(self, q: float) -> int | None:
        """The q-th percentile (0..100) in microseconds; None when empty."""
        if self.count == 0:
            return None
        return int(self._h.get_value_at_percentile(q))

    def summary(self) -> dict[str, int | None]:
        """``{n, p50, p99, p999, max}`` in microseconds (HdrHistogram's 3-digit precision)."""
        n = self.count
        if n == 0:
            return {"n": 0, "p50": None, "p99": None, "p999": None, "max": None}
        h = self._h
        return {"n": n, "p50": int(h.get_value_at_percentile(50.0)),
                "p99": int(h.get_value_at_percentile(99.0)),
                "p999": int(h.get_value_at_percentile(99.9)),
                "max": int(h.get_max_value()), **({"saturated": self.saturated}
                                                 if self.saturated else {})}

    def encode(self) -> str:
        """The histogram in HdrHistogram's standard compressed base64 form."""
        return self._h.encode().decode("ascii")


def summarize_us(values: Iterable[float]) -> dict[str, int | None]:
    """:meth:`UsHistogram.summary` of a sequence of microsecond values (NaN entries skipped)."""
    h = UsHistogram()
    for v in values:
        if not math.isnan(v):
            h.record_us(v)
    return h.summary()


def us_field(seconds: float) -> tuple[int, int]:
    """A duration as a u16 microsecond field: ``(value, saturated)``, value in 0..65535."""
    us = seconds * 1e6
    if math.isnan(us) or us < 0:  # NaN or negative: nothing measured
        return 0, 0
    if us >= FIELD_MAX_US:
        return FIELD_MAX_US, 1
    return round(us), 0
