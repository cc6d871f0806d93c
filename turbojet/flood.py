"""An attacker on the bus, for the flood test and ``benchmarks/bench_flood.py`` (issue 11).

:class:`Attacker` joins a running bus (e.g. the broker of a ``turbojet run``), sniffs every
frame and sends, at a bounded rate, a mix of

* ``random``: random 11-bit IDs, random lengths (classic 0..8 and every CAN FD length), random
  bytes;
* ``modify``: a genuine frame just sniffed, one payload byte changed and the public CRC-8
  recomputed (sniff-modify-forward), or its E2E counter advanced by one (the desync attack);
* ``replay``: a genuine frame sniffed 0..1 s earlier, resent unchanged;
* ``spoof_tick``: a genuine sensor/status frame with its Tick moved far ahead, CRC fixed.

It keeps the (ID, bytes) of everything it sent, so a log can be checked for any of them being
accepted (replays are byte-identical to genuine frames: a replay counts as accepted only if
a receiver accepted the same bytes twice).
"""

from __future__ import annotations

import random
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import can

from turbojet_shared.wire.e2e import compute_crc

__all__ = ["FD_LENGTHS", "Attacker", "FloodStats"]

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
KINDS = ("random", "modify", "replay", "spoof_tick")
TICK_IDS = frozenset({0x110, 0x111, 0x112, 0x113, 0x114, 0x200, 0x300, 0x400, 0x403})


@dataclass
class FloodStats:
    sent: Counter = field(default_factory=Counter)
    sniffed: int = 0
    send_errors: int = 0

    @property
    def total(self) -> int:
        return sum(self.sent.values())


class Attacker:
    """Flood ``bus`` for ``duration_s`` at about ``rate`` frames/s (see the module docstring).

    ``mix`` weights the kinds; ``seed`` makes the random choices reproducible.
    """

    def __init__(self, bus: can.BusABC, rate: float = 2000.0, seed: int = 0,
                 mix: dict[str, float] | None = None) -> None:
        self.bus = bus
        self.rate = rate
        self.rng = random.Random(seed)
        self.mix = mix or {"random": 0.4, "modify": 0.25, "replay": 0.25, "spoof_tick": 0.1}
        self.stats = FloodStats()
        self.sent_bytes: set[tuple[int, bytes]] = set()  # everything but replays
        self.replayed: set[tuple[int, bytes]] = set()
        self._recent: deque[tuple[float, can.Message]] = deque(maxlen=4000)

    def _sniff(self, budget_s: float) -> None:
        end = time.monotonic() + budget_s
        while True:
            msg = self.bus.recv(timeout=max(0.0, end - time.monotonic()))
            if msg is None:
                return
            if len(msg.data) == 16 and not msg.is_extended_id:
                key = (msg.arbitration_id, bytes(msg.data))
                if key not in self.sent_bytes:  # genuine (not one of ours)
                    self._recent.append((time.monotonic(), msg))
                    self.stats.sniffed += 1
            if time.monotonic() >= end:
                return

    def _genuine(self, max_age: float = 1.0, ids: frozenset[int] | None = None
                 ) -> can.Message | None:
        now = time.monotonic()
        cands = [m for t, m in self._recent if now - t <= max_age
                 and (ids is None or m.arbitration_id in ids)]
        return self.rng.choice(cands) if cands else None

    def _frame(self, kind: str) -> tuple[can.Message, str] | None:
        rng = self.rng
        if kind == "random":
            n = rng.choice(FD_LENGTHS)
            data = rng.randbytes(n)
            aid = rng.randrange(0x800) if rng.random() < 0.5 else rng.choice(sorted(TICK_IDS) + [
                0x301, 0x310, 0x3F0, 0x401, 0x402, 0x500, 0x501, 0x700, 0x701])
            return can.Message(arbitration_id=aid, data=data, is_fd=n > 8 or rng.random() < 0.3,
                               is_extended_id=False), kind
        if kind == "replay":
            g = self._genuine()
            if g is None:
                return None
            return can.Message(arbitration_id=g.arbitration_id, data=bytes(g.data), is_fd=True,
                               is_extended_id=False), kind
        g = self._genuine(0.2, TICK_IDS if kind == "spoof_tick" else None)
        if g is None:
            return None
        data = bytearray(g.data)
        if kind == "spoof_tick":
            tick = int.from_bytes(data[2:4], "little")
            data[2:4] = ((tick + rng.randrange(200, 60000)) % 65536).to_bytes(2, "little")
        elif rng.random() < 0.5:  # counter + 1
            data[1] = (data[1] & 0xF0) | (((data[1] & 0x0F) + 1) % 15)
        else:
            i = rng.randrange(1, 16)
            data[i] ^= 1 << rng.randrange(8)
        data[0] = compute_crc(g.arbitration_id, data)
        return can.Message(arbitration_id=g.arbitration_id, data=bytes(data), is_fd=True,
                           is_extended_id=False), kind

    def run(self, duration_s: float | None = None, frames: int | None = None) -> FloodStats:
        """Flood until ``duration_s`` passed or ``frames`` were sent."""
        kinds, weights = zip(*self.mix.items())
        t_end = None if duration_s is None else time.monotonic() + duration_s
        period = 1.0 / self.rate
        batch = max(1, int(self.rate * 0.005))  # send in 5 ms batches, sniff in between
        next_t = time.monotonic()
        while (t_end is None or time.monotonic() < t_end) and (
                frames is None or self.stats.total < frames):
            for _ in range(batch):
                made = self._frame(self.rng.choices(kinds, weights)[0])
                if made is None:
                    made = self._frame("random")
                msg, kind = made
                try:
                    self.bus.send(msg)
                except (can.CanError, OSError, ValueError):
                    self.stats.send_errors += 1
                    if self.stats.send_errors > 100:
                        return self.stats
                    continue
                self.stats.sent[kind] += 1
                key = (msg.arbitration_id, bytes(msg.data))
                (self.replayed if kind == "replay" else self.sent_bytes).add(key)
            next_t += batch * period
            try:
                self._sniff(max(0.0, next_t - time.monotonic()))
            except Exception as exc:  # the bus went away (the rig ended): stop flooding
                if type(exc).__name__ in ("WebsocketClosed",) or isinstance(
                        exc, (can.CanError, OSError)):
                    break
                raise
        return self.stats
