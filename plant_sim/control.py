"""One controller in charge: which ECU session the plant's fuel valve obeys.

Every ``ECU_FUEL_CMD`` carries its sender's ``SessionTag`` (the low 8 bits of the ECU's
``Session``, the one its ``ECU_HEARTBEAT`` names in full). :class:`ControlLock` is pure (times
are arguments, no I/O): the plant asks it about every authentic command before anything else
and sends what it says in ``PLANT_CONTROL``.

Rules (docs/can.md "One controller in charge"):

1. The first command locks the valve to its tag (``control_locked``).
2. Commands of the tag in charge are admitted (then judged as before: CmdValid, deadline).
   Any authentic command of that tag -- a hold too -- says its ECU is alive.
3. A command of another tag while the one in charge has sent a command within
   ``handover_s`` is refused and counted; the first one raises the **alarm**
   (``second_controller``): two controllers active, never an interleave. The alarm clears
   once the other tag has been silent for ``handover_s`` (``second_controller_cleared``).
4. A command of another tag once the one in charge has been silent for ``handover_s`` takes
   over (``control_handover``): a restarted ECU, or a second one started while the first is
   frozen. The first, if it resumes, is then the other tag (rule 3).
5. A tag is 8 bits, so two ECUs can share one (1 in 256 per start). The plant learns the full
   Session of each tag from the heartbeats (1 Hz): two full Sessions with one tag, both heard
   within ``collision_s``, is a **collision** (``session_tag_collision``): commands of that tag
   are refused (the plant falls to its fail-safe) until one of the two has been silent for
   ``collision_s``; being obeyed by nobody, they are no sign of a controller, so an ECU of
   another tag takes over after ``handover_s``. Restart one of the ECUs (it draws a new
   Session). At most four Sessions are remembered per tag.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

from turbojet_shared.keys import session_tag

__all__ = ["HANDOVER_S", "ControlLock", "Verdict"]

#: a session silent for this long (no command of any kind) may be replaced by another
HANDOVER_S = 0.5
#: heartbeats are 1 Hz: a Session unheard for 3 s is gone
COLLISION_S = 3.0
_PER_TAG = 4  # Sessions remembered per tag


class Verdict(IntEnum):
    ADMIT = 0  # the tag in charge (or the one that just took over)
    REFUSE = 1  # another session is in charge
    COLLISION = 2  # the tag in charge is shared by two ECUs: nobody's command is trusted


@dataclass
class ControlLock:
    """Which ECU session the valve obeys (see the module docstring)."""

    handover_s: float = HANDOVER_S
    collision_s: float = COLLISION_S
    in_charge: int | None = None  # tag
    last_t: float | None = None  # the tag in charge's latest command
    other: int | None = None  # tag of the latest refused session
    other_t: float | None = None
    alarm: bool = False
    collision: bool = False
    refused: int = 0
    handovers: int = 0
    alarms: int = 0  # rising edges of the alarm
    refused_by: dict[int, int] = field(default_factory=dict)
    #: full Sessions heard per tag: {tag: {session: last heard}}
    sessions: dict[int, dict[int, float]] = field(default_factory=dict)
    #: what changed, for the plant to log and announce: (event, fields)
    events: list[tuple[str, dict]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not (0 < self.handover_s < math.inf and 0 < self.collision_s < math.inf):
            raise ValueError("handover_s and collision_s must be finite and > 0, got "
                             f"{self.handover_s}, {self.collision_s}")

    def heartbeat(self, session: int, now: float) -> None:
        """An authentic ECU_HEARTBEAT of ``session`` at ``now``."""
        tag = session_tag(session)
        heard = self._prune(self.sessions.setdefault(tag, {}), now)
        heard[int(session)] = now
        if len(heard) > _PER_TAG:  # a collision needs two: keep the latest few
            del heard[min(heard, key=heard.__getitem__)]
        if len(self.sessions) > 256:  # bounded: one entry per tag
            self.sessions.pop(next(iter(self.sessions)))
        self._collision_check()

    def _prune(self, heard: dict[int, float], now: float) -> dict[int, float]:
        """Forget the Sessions of ``heard`` unheard for more than ``collision_s``."""
        for s, t in list(heard.items()):
            if now - t > self.collision_s:
                del heard[s]
        return heard

    def _collision_check(self) -> None:
        tag = self.in_charge
        now_collides = tag is not None and len(self.sessions.get(tag, ())) > 1
        if now_collides != self.collision:
            self.collision = now_collides
            self.events.append(("session_tag_collision" if now_collides
                                else "session_tag_collision_cleared",
                                {"tag": tag, "sessions": sorted(self.sessions.get(tag, ()))}))

    def admit(self, tag: int, now: float) -> Verdict:
        """An authentic ECU_FUEL_CMD of ``tag`` at ``now``: may the valve obey it?"""
        tag = int(tag)
        if self.in_charge is None:
            self.in_charge, self.last_t = tag, now
            self.events.append(("control_locked", {"tag": tag}))
            self._collision_check()
        elif tag != self.in_charge:
            silent = now - self.last_t
            if silent < self.handover_s:
                return self._refuse(tag, now)
            previous = self.in_charge
            self.in_charge, self.last_t = tag, now
            self.handovers += 1
            self.events.append(("control_handover", {"tag": tag, "previous": previous,
                                                     "silent_s": round(silent, 3)}))
            if self.alarm and self.other == tag:  # the refused one took over: one active
                self._clear_alarm()
            self._collision_check()
        if self.collision:  # not obeyed, so no sign of a controller: another may take over
            self._count_refused(tag)
            return Verdict.COLLISION
        self.last_t = now
        return Verdict.ADMIT

    def _count_refused(self, tag: int) -> None:
        self.refused += 1
        self.refused_by[tag] = self.refused_by.get(tag, 0) + 1
        if len(self.refused_by) > 256:
            self.refused_by.pop(next(iter(self.refused_by)))

    def _refuse(self, tag: int, now: float) -> Verdict:
        self._count_refused(tag)
        self.other, self.other_t = tag, now
        if not self.alarm:
            self.alarm = True
            self.alarms += 1
            self.events.append(("second_controller", {"tag": tag, "in_charge": self.in_charge,
                                                      "refused": self.refused}))
        return Verdict.REFUSE

    def _clear_alarm(self) -> None:
        self.alarm = False
        self.events.append(("second_controller_cleared", {"tag": self.other,
                                                          "in_charge": self.in_charge,
                                                          "refused": self.refused}))

    def check(self, now: float) -> None:
        """Once per period: the alarm clears when the other session has gone silent."""
        if self.alarm and now - self.other_t >= self.handover_s:
            self._clear_alarm()
        if self.collision:  # heartbeats that stopped end a collision
            self._prune(self.sessions.get(self.in_charge, {}), now)
            self._collision_check()

    def other_heard(self, now: float) -> bool:
        """An ECU of another tag than the one in charge has sent a heartbeat within
        ``collision_s``: a controller that could take over."""
        return any(tag != self.in_charge and any(now - t <= self.collision_s
                                                 for t in heard.values())
                   for tag, heard in self.sessions.items())

    def state(self) -> tuple:
        """What PLANT_CONTROL carries that is announced at once when it changes (``Other``
        is not: with two refused sessions it would flip on every command)."""
        return (self.alarm, self.collision, self.in_charge)

    def signals(self) -> dict[str, int]:
        """PLANT_CONTROL's signals."""
        return {"Alarm": int(self.alarm), "Collision": int(self.collision),
                "InCharge": self.in_charge or 0, "Other": self.other or 0,
                "Refused": min(self.refused, 65535), "Handovers": min(self.handovers, 255)}

    def summary(self) -> dict:
        """The ``stopped`` event's ``control``."""
        return {"in_charge": self.in_charge, "handovers": self.handovers,
                "alarms": self.alarms, "alarm": self.alarm, "collision": self.collision,
                "refused": self.refused,
                "refused_by_tag": {str(k): v for k, v in self.refused_by.items()},
                "sessions": {str(tag): sorted(v) for tag, v in self.sessions.items()}}
