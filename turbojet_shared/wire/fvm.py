"""Freshness values in the manner of the AUTOSAR freshness value manager (issue 23 item 2).

Pure: no clock, no I/O; every time is passed in (microseconds of the caller's *monotonic*
clock), so a wall-clock step on any host changes nothing, and the same inputs give the same
results.

The full freshness value (FV, 64 bits, the MAC's input, :mod:`~turbojet_shared.wire.secoc`)::

    bits 40..63  trip: random, non-zero, chosen when the sending process starts (the ECU's and
                 the plant's heartbeat Session); a restart is a new trip
    bits  0..39  tick: the sender's monotonic microseconds since its trip began, strictly
                 increasing over all its frames (a message counter stepped by the clock:
                 2^40 us is 12.7 days; past that the sender starts a new trip)

Only the tick's low 24 bits are sent (``Freshness``). A receiver knows a sender's trip and how
far its tick is from the receiver's own clock from a **synchronisation**: it sends a
*challenge* (:data:`REQUESTS`), sealed like any frame with its own key over its own FV and
self-describing (``Trip`` and the tick's bits 24..39 in the payload); the sender answers
(:data:`RESPONSES`: its Trip and tick bits 24..39), sealed with its key over its own FV *and*
the challenge's full FV (``extra``): the challenge's FV is never repeated, so it is the
answer's nonce -- a recorded answer never verifies for a new challenge. From the answer the
receiver takes

* the trip, remembered per sender node (up to :data:`MAX_TRIPS`: two ECUs on one bus are two
  trips of the node ECU);
* the offset ``tick - own clock``: a frame's tick is rebuilt near ``own clock + offset``, and a
  frame more than the window older than that is ``late`` (held up), more than the window
  ahead ``freshness``. An answer held up by more than :data:`ANSWER_US` is not taken, and a
  known trip's offset moves back by no more than :data:`DRIFT_PPM` of the time since its last
  synchronisation (a held-up answer cannot set it back); a known peer is challenged again
  every :data:`RESYNC_US` and after a late or ahead frame;
* a floor: the answer's tick less :data:`SYNC_GRACE_US` (frames in flight). A frame below it
  is ``freshness``: a receiver that has just started refuses a recording made before it (the
  restart window is closed by its challenge).

**A challenge is fresh** (:meth:`ReceiverFvm.on_request`) when it comes from a trip the node
asked knows and is newer than that trip's last challenge and within the window of where that
trip is now; from a trip it does not know: within :data:`OPEN_US` of the node's own start
or timer Hello to the challenger -- never one a received frame raised -- (the mutual start;
each challenge once: newer than the last answered of its trip), or as a Hello (newer than
any held before of its trip), which is *held* until that trip answers the node's challenge
back. Anything else (a replayed challenge) is refused and not answered. A receiver that
knows no trip of its first peer says Hello to it again every :data:`REHELLO_US`.

A receiver challenges its peers at its start (with ``Hello``: each challenges it back, and it
waits for that, :meth:`ReceiverFvm.wait_over`, so a restarted sender is known before its
first data frame), whenever a frame of a peer fails under every trip it knows (a restarted
sender whose Hello it missed; at most one challenge per node per :data:`RETRY_US`), and when
a peer says Hello (at most one per :data:`HELLO_RETRY_US`). A held Hello names its sender's
trip: until the challenge back confirms it, a frame that verifies only under that announced
trip is ``unsynced`` (a restarted sender's, before its answer arrived), never accepted.

A *passive* reader (the recorder, ``turbojet monitor``, a log's decoder) challenges no one: it
learns trips from the challenges and answers it sees and from heartbeats, whose Session is the
trip and whose UptimeS is the tick in seconds (a heartbeat verifies under ``(Session, the tick
rebuilt near UptimeS)``: self-describing, and replayable -- a passive reader is no gate).
"""

from __future__ import annotations

import secrets
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

from turbojet_shared.wire.secoc import FV_BITS, reconstruct

SPAN = 1 << FV_BITS  # the ticks one truncated value stands for, apart

__all__ = [
    "ANSWER_US",
    "HEARTBEATS",
    "MAX_TRIPS",
    "NODES",
    "NODE_CODES",
    "REQUESTS",
    "RESPONSES",
    "RETRY_US",
    "START_WAIT_US",
    "SYNC_GRACE_US",
    "TICK_BITS",
    "TRIP_BITS",
    "UNSYNCED_US",
    "ReceiverFvm",
    "SenderFvm",
    "Trip",
    "compose",
    "fv_bytes",
    "new_trip",
    "self_described",
    "split",
]

TRIP_BITS = 24
TICK_BITS = 40
TICK_SPAN = 1 << TICK_BITS
_TICK_MASK = TICK_SPAN - 1
NODES = ("ECU", "PLANT", "TESTER")
NODE_CODES = {"ECU": 1, "PLANT": 2, "TESTER": 3}
_NODE_OF = {v: k for k, v in NODE_CODES.items()}
REQUESTS = {("ECU", "PLANT"): "ECU_SYNC_REQ", ("PLANT", "ECU"): "PLANT_SYNC_REQ",
            ("TESTER", "PLANT"): "TESTER_SYNC_REQ", ("PLANT", "TESTER"): "PLANT_DRILL_REQ"}
"""(challenger, node asked) -> its challenge."""
RESPONSES = {("ECU", "PLANT"): "ECU_SYNC_RESP", ("PLANT", "ECU"): "PLANT_SYNC_RESP",
             ("TESTER", "PLANT"): "TESTER_SYNC_RESP", ("PLANT", "TESTER"): "PLANT_DRILL_SYNC"}
"""(node asked, challenger) -> its answer. The drill tool holds only the drill key: it
challenges, is challenged and is answered in the drill domain (DRILL_IDS)."""
HEARTBEATS = {"ECU_HEARTBEAT": "ECU", "PLANT_HEARTBEAT": "PLANT"}
"""Self-describing frames a passive reader may learn a trip from (Session, UptimeS)."""
SYNC_GRACE_US = 20_000
"""Frames a sender sent up to this long (two periods) before the receiver's challenge are
still accepted (in flight when it went out)."""
RETRY_US = 100_000
"""At most one challenge per node in this time."""
HELLO_RETRY_US = 20_000
"""At most one challenge per node in this time when the node says Hello (a new drill tool
right after the last)."""
UNSYNCED_US = 2_000_000
"""How long after its first challenge to a node an active receiver counts that node's frames
as ``unsynced`` while it knows no trip of it (then ``mac``)."""
START_WAIT_US = 200_000
"""After its Hello a process sends no data frame until a peer answered and it answered a
challenge, or this long (a restarted sender's first frames then verify at its receivers)."""
OPEN_US = 500_000
"""After its own start (or timer) Hello to a node, how long a receiver answers that node's
challenges from trips it does not know at once."""
REHELLO_US = 1_000_000
"""How often a receiver says Hello again to its first peer while it knows no trip of it."""
ANSWER_US = 200_000
"""An answer more than this after its challenge is not taken (held up: the offset it gives
would be that far off)."""
MAX_PENDING = 4
"""Unanswered challenges remembered per node (an answer to any of them is taken)."""
RESYNC_US = 30_000_000
"""A known peer is challenged again this often (its clock's drift against this receiver's
is then measured anew)."""
DRIFT_PPM = 500
"""How fast two hosts' monotonic clocks may drift apart (crystals: ~100 ppm): a known trip's
offset may move back by this much per second since its last synchronisation, no more -- a
held-up answer cannot set it back further."""
MAX_HELD = 8
"""Challenges of unknown trips held per node until the trip proves itself."""
UNKNOWN_MEMORY = 4096
"""Unknown trips whose challenge a node has seen, remembered: each is taken once."""
MAX_TRIPS = 4
"""Trips remembered per sender node (the one heard from longest ago is forgotten): two ECUs
and their restarts; each costs a forged frame one more MAC."""
_ECHO_MASK = 0xFF
_MEMORY = 64  # challenges seen and answers taken (a passive reader's)


def compose(trip: int, tick: int) -> int:
    """The full 64-bit freshness value of ``trip`` and ``tick``."""
    return (int(trip) << TICK_BITS) | (int(tick) & _TICK_MASK)


def split(fv: int) -> tuple[int, int]:
    """(trip, tick) of a full freshness value."""
    return fv >> TICK_BITS, fv & _TICK_MASK


def fv_bytes(fv: int) -> bytes:
    """A challenge's full FV as an answer's MAC covers it after its own (8 bytes, big-endian)."""
    return int(fv).to_bytes(8, "big")


def new_trip(tagged: bool = False) -> int:
    """A random non-zero 24-bit trip; ``tagged``: its low 8 bits non-zero too (the ECU's
    SessionTag)."""
    while True:
        t = secrets.randbits(TRIP_BITS)
        if t and (not tagged or t & 0xFF):
            return t


def self_described(signals: dict, truncated: int) -> int:
    """The full FV a challenge or an answer names: its Trip and its tick (TickHi, Freshness)."""
    return compose(int(signals["Trip"]), (int(signals["TickHi"]) << FV_BITS) | int(truncated))


class SenderFvm:
    """One sending process's freshness values: its trip and its tick.

    Parameters
    ----------
    trip : int, optional
        The trip (default :func:`new_trip`); the ECU and the plant pass their Session.
    start_us : int, optional
        The caller's clock when the trip began (default: at the first :meth:`next`); the
        heartbeat's UptimeS counts from the same instant.
    """

    __slots__ = ("_start", "last", "trip", "trips")

    def __init__(self, trip: int | None = None, start_us: int | None = None) -> None:
        self.trip = new_trip() if trip is None else int(trip)
        if not 0 < self.trip < 1 << TRIP_BITS:
            raise ValueError(f"a trip is 1..{(1 << TRIP_BITS) - 1}, got {trip}")
        self._start = start_us
        self.last = 0  # the last tick given
        self.trips = 1  # trips begun (a tick overflow begins another)

    def next(self, now_us: int) -> int:
        """The full freshness value of the next frame: ``max(last + 1, now - start)``."""
        if self._start is None:
            self._start = int(now_us)
        tick = int(now_us) - self._start
        if tick <= self.last:
            tick = self.last + 1
        if tick >= TICK_SPAN:  # 12.7 days: a new trip (receivers re-challenge on its frames)
            self.trip = new_trip()
            self._start, tick = int(now_us), 1
            self.trips += 1
        self.last = tick
        return compose(self.trip, tick)

    def tick_s(self, now_us: int) -> float:
        """Seconds since the trip began (the heartbeat's UptimeS)."""
        return 0.0 if self._start is None else max(0.0, (int(now_us) - self._start) * 1e-6)

    def self_described(self, fv: int) -> dict[str, int]:
        """The Trip and TickHi signals of a challenge or an answer sealed over ``fv``."""
        trip, tick = split(fv)
        return {"Trip": trip, "TickHi": tick >> FV_BITS}

    def answer(self, challenge_fv: int, now_us: int) -> tuple[dict[str, int], int, bytes]:
        """(signals, full FV, MAC extra) of the answer to the challenge sealed over
        ``challenge_fv``."""
        fv = self.next(now_us)
        return ({**self.self_described(fv), "Echo": int(challenge_fv) & _ECHO_MASK}, fv,
                fv_bytes(challenge_fv))


@dataclass(slots=True)
class Trip:
    """A sender's trip as a receiver knows it."""

    trip: int
    offset_us: int
    """The sender's tick less the receiver's clock (at the answer: one latency short)."""
    floor: int
    """Ticks below this are refused (sent before the challenge, less the grace)."""
    newest: int
    """The newest tick accepted from this trip (a log's chain)."""
    via: str
    """How it was learned: "challenge", "seen" (a passive reader's), "heartbeat"."""
    last_challenge: int = -1
    """The tick of its newest challenge taken (an older one is a replay)."""
    synced_us: int = 0
    """When (the receiver's clock) its offset was last measured."""


@dataclass(slots=True)
class _Pending:
    fv: int  # the challenge's full FV: the answer's nonce
    sent_us: int
    answered: set = field(default_factory=set)  # trips that answered (two ECUs: one each)


class ReceiverFvm:
    """What one receiver knows of its senders' freshness, and the challenges it sends.

    Parameters
    ----------
    node : str, optional
        The node this receiver challenges as ("ECU", "PLANT", "TESTER"). None: *passive* --
        it sends no challenge; it learns trips from challenges and answers it sees and from
        heartbeats.
    log : bool, default False
        A log's reader (passive): no window, the tick rebuilt near the trip's newest.
    peers : iterable of str
        The nodes it receives from: challenged at :meth:`start`, and the only ones it
        challenges or answers.
    window_us : int
        The acceptance window a challenge's tick is judged by too.

    The process shell (:meth:`turbojet_shared.bus.Sender.service`) seals and sends
    :attr:`outbox` (challenges: ``(node asked, signals)``, reporting each one's FV back with
    :meth:`sent`) and answers :attr:`asked` (challenges to this node: ``(challenge FV,
    challenger)``), after each frame.
    """

    def __init__(self, node: str | None = None, *, log: bool = False,
                 peers: Iterable[str] = (), window_us: int = 2_000_000) -> None:
        if node is not None and node not in NODE_CODES:
            raise ValueError(f"unknown node {node!r}")
        self.node = node
        self.passive = node is None
        self.log = bool(log)
        if self.log and not self.passive:
            raise ValueError("a log's reader is passive")
        self.peers = tuple(peers)
        for p in self.peers:
            if node is not None and (node, p) not in REQUESTS:
                raise ValueError(f"the {node} does not receive from the {p}")
        self.window_us = int(window_us)
        self.trips: dict[str, OrderedDict[int, Trip]] = {n: OrderedDict() for n in NODES}
        self.pending: dict[str, list[_Pending]] = {}  # its last challenges per node
        self._last_challenge: dict[str, int] = {}
        self._first_challenge: dict[str, int] = {}
        #: trips of unknown challengers answered at once -> the newest tick answered
        self._answered_tick: OrderedDict[int, int] = OrderedDict()
        #: Hellos of unknown trips held until the trip answers this node's challenge back:
        #: node -> {trip: (challenge FV, its tick, when)}; their trips are "announced"
        self.held: dict[str, OrderedDict[int, tuple[int, int, int]]] = {
            n: OrderedDict() for n in NODES}
        self._deferred: set[str] = set()  # nodes owed a challenge back (the Hello gap)
        self._start_hello: dict[str, int] = {}  # when its last opening Hello went to each
        self._held_tick: OrderedDict[int, int] = OrderedDict()  # trip -> its newest Hello held
        self._seen: deque[int] = deque(maxlen=_MEMORY)  # challenge FVs seen (a passive's)
        self._answered: deque[tuple[int, int]] = deque(maxlen=_MEMORY)  # (challenge, trip)
        self.outbox: deque[tuple[str, dict[str, int]]] = deque(maxlen=16)
        self.asked: deque[tuple[int, str]] = deque(maxlen=16)
        self.challenges = 0
        self.synced = 0
        self.hellos = 0
        self.started = False  # start() called: the timer Hello to the first peer runs

    # ------------------------------------------------------------------ challenges
    def start(self, now_us: int) -> None:
        """Challenge every peer, saying Hello (active receivers; a passive one: nothing)."""
        self.started = True
        for peer in self.peers:
            self.challenge(peer, now_us, hello=True, force=True, opens=True)

    def challenge(self, node: str, now_us: int, *, hello: bool = False,
                  force: bool = False, min_gap_us: int = RETRY_US,
                  opens: bool = False) -> bool:
        """Queue a challenge to ``node`` unless one went out less than ``min_gap_us`` ago
        (``force``: regardless). True if queued. ``opens``: a Hello of this receiver's own
        start or timer (never one a received frame raised -- an attacker could raise it), which
        opens :data:`OPEN_US` in which ``node``'s challenges from trips it does not know are
        answered at once (the mutual start)."""
        if self.passive or node not in self.peers:
            return False
        last = self._last_challenge.get(node)
        if not force and last is not None and now_us - last < min_gap_us:
            return False
        if hello and opens:
            self._start_hello[node] = int(now_us)
        self._first_challenge.setdefault(node, int(now_us))
        self._last_challenge[node] = int(now_us)
        self.outbox.append((node, {"Hello": int(hello), "Target": NODE_CODES[node]}))
        self.challenges += 1
        return True

    def challenged_at(self, node: str) -> int | None:
        """When (this receiver's clock) it last queued a challenge to ``node``."""
        return self._last_challenge.get(node)

    def sent(self, node: str, fv: int, now_us: int) -> None:
        """The challenge to ``node`` went out sealed over ``fv`` (the answer's nonce)."""
        pending = self.pending.setdefault(node, [])
        pending.append(_Pending(int(fv), int(now_us)))
        del pending[:-MAX_PENDING]

    def on_request(self, sender: str, signals: dict, fv: int, now_us: int) -> bool:
        """A challenge from ``sender`` sealed over ``fv`` (verified by the caller); False if it
        is not fresh -- refused, not answered.

        From a known trip: fresh if newer than that trip's last challenge and within the
        window of where the trip is; answered at once. From a trip this node does not know
        a challenge within :data:`OPEN_US` of this receiver's own start (or timer) Hello to
        that node is answered at once if newer than any answered so of its trip (the mutual
        start: each side is new to the other); a Hello (not held now, and newer than any held before of its trip)
        is *held* and the node is challenged back -- it is
        answered only when that trip has answered the challenge back (a recorded Hello of a
        dead trip spends no answer: it costs a challenge back, at most one per
        :data:`HELLO_RETRY_US`, and makes its trip's frames ``unsynced`` while held)."""
        trip, tick = split(fv)
        now = int(now_us)
        target = _NODE_OF.get(int(signals["Target"]))
        if self.passive:
            if fv in self._seen:
                return False
            self._seen.append(fv)
            return True
        if sender not in self.peers or target != self.node:
            return False  # (not to this node: nothing to check it by, nothing to do)
        known = self.trips[sender].get(trip)
        if known is not None:
            where = now + known.offset_us
            if tick <= known.last_challenge or abs(tick - where) > self.window_us:
                return False
            known.last_challenge = tick
            self.asked.append((fv, sender))
            return True
        if (now - self._start_hello.get(sender, -(1 << 62)) < OPEN_US
                and tick > self._answered_tick.get(trip, -1)):
            self._answered_tick.pop(trip, None)  # (each such challenge answered once: a
            self._answered_tick[trip] = tick     # replay repeats its tick)
            while len(self._answered_tick) > UNKNOWN_MEMORY:
                self._answered_tick.popitem(last=False)
            self.asked.append((fv, sender))  # the mutual start: answer; it answers ours
            return True
        held = self.held[sender]
        if not signals["Hello"] or trip in held or tick <= self._held_tick.get(trip, -1):
            return False  # (a Hello held before is held again only if newer: not a replay)
        self._held_tick.pop(trip, None)
        self._held_tick[trip] = tick
        while len(self._held_tick) > UNKNOWN_MEMORY:
            self._held_tick.popitem(last=False)
        self.hellos += 1
        held[trip] = (fv, tick, now)
        while len(held) > MAX_HELD:
            held.popitem(last=False)
        if not self.challenge(sender, now, min_gap_us=HELLO_RETRY_US):
            self._deferred.add(sender)  # (within the gap: tick() sends it after)
        return True

    def tick(self, now_us: int) -> None:
        """Per frame: held challenges that waited too long are dropped; a deferred challenge
        back goes out; a known peer not challenged for :data:`RESYNC_US` is challenged; the
        first peer (the one a process cannot run without), while no trip of it is known, is
        said Hello again every :data:`REHELLO_US` (an opening one: a start whose exchange
        came too late completes)."""
        if self.passive:
            return
        now = int(now_us)
        first = self.peers[0] if self.peers and self.started else None
        if (first is not None and not self.trips[first]
                and now - self._start_hello.get(first, -(1 << 62)) >= REHELLO_US):
            self.challenge(first, now, hello=True, force=True, opens=True)
        for node in self.peers:
            held = self.held[node]
            while held and now - next(iter(held.values()))[2] > 2 * ANSWER_US:
                held.popitem(last=False)
            last = self._last_challenge.get(node)
            if node in self._deferred:
                if self.challenge(node, now, min_gap_us=HELLO_RETRY_US):
                    self._deferred.discard(node)
            elif self.trips[node] and last is not None and now - last > RESYNC_US:
                self.challenge(node, now)

    def on_response(self, sender: str, frame_id: int, data: bytes, signals: dict,
                    truncated: int, now_us: int,
                    verify: Callable[[int, bytes, int, bytes], bool]) -> Trip | None:
        """An answer from ``sender``: the trip it gives if its MAC verifies over a challenge
        this receiver sent less than :data:`ANSWER_US` ago and this trip has not answered yet
        (passive: any challenge it saw, each trip's answer once), else None -- another's
        (the echo is 8 bits: another receiver's answer may name ours), held up, replayed or
        forged; not taken, not counted as a failure.
        ``verify(frame_id, data, fv, extra) -> bool`` is the key ring's."""
        echo = int(signals["Echo"])
        fv = self_described(signals, truncated)
        trip, tick = split(fv)
        if self.passive:
            cands = [c for c in reversed(self._seen) if c & _ECHO_MASK == echo
                     and (c, trip) not in self._answered]
        else:
            cands = [p.fv for p in self.pending.get(sender, ())
                     if p.fv & _ECHO_MASK == echo and trip not in p.answered
                     and 0 <= int(now_us) - p.sent_us < ANSWER_US]
        for challenge in cands:
            if verify(frame_id, data, fv, fv_bytes(challenge)):
                break
        else:
            return None
        if self.passive:
            self._answered.append((challenge, trip))
        else:
            p = next(p for p in self.pending[sender] if p.fv == challenge)
            p.answered.add(trip)  # (another sender of the node may answer it too)
        # the floor: its tick at the answer less the grace -- not less the answer's delay,
        # which an attacker holding the answer up would choose
        t = self._learn(sender, trip, tick, now_us, tick - SYNC_GRACE_US,
                        "seen" if self.passive else "challenge")
        held = self.held[sender].pop(trip, None)
        if held is not None:  # its Hello, held until it proved itself: answered now
            self.asked.append((held[0], sender))
            t.last_challenge = max(t.last_challenge, held[1])
        self.synced += 1
        return t

    def on_heartbeat_candidate(self, sender: str, signals: dict, truncated: int) -> int | None:
        """A passive reader's guess at an unknown trip's heartbeat: the full FV it would
        verify under (Session, the tick rebuilt near UptimeS), or None."""
        if not self.passive:
            return None
        uptime = int(signals["UptimeS"])  # wraps at 2^16 s (18.2 h): then it fails, unsynced
        return compose(int(signals["Session"]),
                       reconstruct(truncated, uptime * 1_000_000 + 500_000))

    def learn_seen(self, sender: str, fv: int, now_us: int, via: str) -> Trip:
        """A passive reader takes the trip a verified self-describing frame names (a
        heartbeat, a challenge)."""
        trip, tick = split(fv)
        return self._learn(sender, trip, tick, now_us, tick, via)

    def assume(self, sender: str, trip: int, tick: int = 0, now_us: int = 0) -> Trip:
        """Take ``trip`` of ``sender`` as known, its tick at ``tick`` when this receiver's
        clock read ``now_us``: a reader told the trip out of band (a test's)."""
        return self._learn(sender, trip, tick, now_us, 0, "assumed")

    def _learn(self, sender: str, trip: int, tick: int, now_us: int, floor: int,
               via: str) -> Trip:
        trips = self.trips[sender]
        old = trips.pop(trip, None)
        now = int(now_us)
        offset = tick - now
        if old is None:
            t = Trip(trip, offset, max(0, floor), tick, via, synced_us=now)
        else:  # a known trip: its floor stays; a challenge's offset beats a passive one's;
            t = old  # of two learned the same way, the newer, but moved back by no more than
            t.newest = max(old.newest, tick)  # the clocks can drift apart (a held-up answer)
            if via == old.via:
                drift = (now - old.synced_us) * DRIFT_PPM // 1_000_000
                t.offset_us = max(offset, old.offset_us - drift)
                t.synced_us = now
            elif via == "challenge":
                t.offset_us, t.via, t.synced_us = offset, via, now
        trips[trip] = t
        while len(trips) > MAX_TRIPS:
            trips.popitem(last=False)
        return t

    # ------------------------------------------------------------------ data frames
    def candidates(self, sender: str, truncated: int, now_us: int) -> Iterator[tuple[Trip, int]]:
        """(trip, full FV) to try a frame of ``sender`` under: each known trip, the tick
        rebuilt near where it should be now (a log: near the trip's newest), most recently
        heard first; then, for the most recent trip, one span (2^24 us, 16.8 s) either side --
        so a replay of it up to 25 s off is told as a replay, not as a forgery (a forged frame
        costs a MAC per trip and two more)."""
        trips = self.trips[sender]
        first = None
        for t in reversed(trips.values()):
            ref = t.newest if self.log else int(now_us) + t.offset_us
            tick = reconstruct(truncated, ref)
            if first is None:
                first = t, tick
            yield t, compose(t.trip, tick)
        if first is not None:
            t, tick = first
            for d in (-SPAN, SPAN):
                if 0 <= tick + d < TICK_SPAN:
                    yield t, compose(t.trip, tick + d)

    def announced_candidates(self, sender: str, truncated: int) -> Iterator[int]:
        """Full FVs under the trips of ``sender``'s held Hellos (announced, not confirmed; for
        at most 2 x ANSWER_US): a frame verifying under one is ``unsynced`` -- its answer is on
        the way --, never taken."""
        for trip, (_fv, tick, _at) in reversed(self.held[sender].items()):
            yield compose(trip, reconstruct(truncated, tick))

    def accepted(self, sender: str, t: Trip, tick: int) -> None:
        t.newest = max(t.newest, tick)
        self.trips[sender].move_to_end(t.trip)

    def knows(self, sender: str) -> bool:
        return bool(self.trips[sender])

    def unsynced(self, sender: str, now_us: int) -> bool:
        """Whether a frame of ``sender`` that no known (or announced) trip verifies is
        ``unsynced`` rather than ``mac``: this receiver knows no trip of the sender, and it
        is passive or its first challenge to it went out less than :data:`UNSYNCED_US` ago
        (a start: frames before the answer). A genuine sender answers at once: after that,
        the frames of a node that never answered are forgeries; and once a trip is known, a
        frame under no known or announced trip is ``mac``."""
        if self.trips[sender]:
            return False
        if self.passive:
            return True
        first = self._first_challenge.get(sender)
        return first is None or int(now_us) - first < UNSYNCED_US

    def wait_over(self, answered: int, started_us: int, now_us: int) -> bool:
        """A process's start-up wait (:data:`START_WAIT_US`): over when a peer has answered
        and this process has answered a challenge (``answered``: its sender's count), or the
        time is up (no peer running: nothing to wait for)."""
        return (int(now_us) - started_us >= START_WAIT_US
                or (answered > 0 and any(self.trips[p] for p in self.peers)))

    def sent_us(self, t: Trip, tick: int) -> int:
        """When (on the receiver's clock) the sender sent the frame with ``tick``."""
        return tick - t.offset_us

    def stats(self) -> dict[str, int]:
        return {"challenges": self.challenges, "synchronised": self.synced,
                "hellos": self.hellos,
                "trips": sum(len(v) for v in self.trips.values())}
