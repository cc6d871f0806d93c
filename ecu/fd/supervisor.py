"""The chi-square supervisor: statistics in, decisions out (paper Fig. 2, Remarks 2 and 5).

Rules (docs/fd.md, 'Supervisor'):

- **Actuator.** Candidate when d_beta > l_beta and the GLR bank does not explain the tick
  better by a sensor (l_sensor > l_actuator with l_sensor above its threshold), nor has found
  a sensor fault within the last ``holdoff`` ticks (a bias the sensor decisions have not yet
  compensated -- PAM confirms later than the GLR -- moves beta_hat too). Neither veto holds
  against d_beta above ``act_veto_max`` x l_beta while the bank's best sensor ratio is less
  than ``VETO_RATIO`` times its actuator ratio (or threshold): a statistic hundreds of times
  its threshold is an actuator fault unless a sensor explains the tick by far (a loss in a
  reference step makes the bank's sensor ratios large too; a sensor gone mad makes one of
  them astronomical). Detected after ``act_confirm_ticks`` consecutive
  candidate ticks; latched until, for ``clear_ticks`` consecutive ticks, d_beta has stayed
  below ``clear_ratio`` x l_beta (hysteresis), or below l_beta with the estimated loss
  (``beta_rel``, relative to the health baseline) inside +-``clear_beta`` -- the second way
  out is what a cleared loss takes when a residual mismatch keeps d_beta between the two
  levels (it did for ever: a deadlock).
- **After an actuator clear** (``hold_after_clear``) the sensor decisions are held for
  ``holdoff`` ticks and the GLR is re-armed (the core restarts it, as after a transient): the
  innovations of the clearing transient are the actuator's.
- **Actuator transient.** While the GLR's actuator hypothesis is the bank's best and above its
  threshold (the first ticks of a loss, or of a change of the loss), and for ``holdoff`` ticks
  after, sensor decisions are held: the innovations are the actuator's (Assumption 1). A hold
  lasts at most ``hold_max`` ticks however often it is re-armed; a new one can start only once
  the actuator hypothesis has stopped leading. Every hold is an event (``sensor_hold`` /
  ``sensor_release``) and a flag of the decision.
- **Learning.** With ``suppress`` (the health baseline is being learned, :mod:`ecu.fd.health`)
  no decision is taken and no candidate counted.
- **Sensor, GLR.** Candidate i = argmax of the sensor ratios when above l_GLR and at least the
  actuator's ratio -- and, while the speed changes fast (``fast``), at least ``dominance``
  times the runner-up's: in a fast transient a model error raises several hypotheses
  together (measured on a worn engine at 85 krpm/s: RPM 63, P2 50, T4 41), a bias one; after ``confirm_ticks`` consecutive ticks with the same i the bank's
  estimate is accepted (compensation, see :mod:`ecu.fd.glr`). Sensor i is faulty while its
  accepted bias is at least ``bias_floor`` (fraction of nominal); cleared when an accepted
  change brings it below.
- **GLR sensor faulty** while its bias estimate (the refined one where the core refines:
  envelope) is at least ``bias_floor``, and once named down to ``floor_hysteresis`` x
  ``bias_floor`` (envelope 0.5): a refined estimate that falls back to nothing clears the
  sensor instead of an accepted 0.28 % naming it for as long as no other change is accepted.
- **Sensor, PAM.** Candidate i = argmax of d_tau above l_tau; detected after ``confirm_ticks``;
  latched until d_tau,i has stayed below ``clear_ratio`` x l_tau for ``clear_ticks`` ticks.
  With ``pam_settle`` (envelope), no other sensor is newly named for ``holdoff`` ticks after
  PAM named one: the first bias's transient moves every tau (the SMC acts on a biased RPM, T4
  follows the fuel), and the status would name the last one.
- The GLR's detect-estimate-compensate loop runs whichever method feeds the decisions, so the
  trace always carries both methods' estimates.
- Two sensors at once (outside Assumption 1): each sensor's estimate is kept and used for the
  reconstruction; the status names the one detected last.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from turbojet_shared.model import SENSORS

__all__ = ["VETO_RATIO", "Decision", "Supervisor"]

#: How much better than the actuator hypothesis a sensor must explain a tick to veto an
#: overwhelming d_beta (docs/fd.md "Faults that come and go").
VETO_RATIO = 10.0


@dataclass(slots=True)
class Decision:
    """The supervisor's output for one tick."""

    act_detected: bool = False
    act_transient: bool = False  # sensor decisions held this tick
    sensor_faulty: np.ndarray = field(default_factory=lambda: np.zeros(len(SENSORS), bool))
    isolated_sensor: int = -1  # index into SENSORS, -1 none
    accept_glr: int = -1  # sensor whose GLR estimate is accepted this tick, -1 none
    events: list[tuple[str, str]] = field(default_factory=list)


class _Debounce:
    """Counts consecutive ticks with the same candidate (-1: none)."""

    __slots__ = ("cand", "count")

    def __init__(self) -> None:
        self.cand, self.count = -1, 0

    def update(self, cand: int) -> None:
        if cand >= 0 and cand == self.cand:
            self.count += 1
        else:
            self.cand, self.count = cand, (1 if cand >= 0 else 0)

    def reset(self) -> None:
        self.cand, self.count = -1, 0


class Supervisor:
    """Debounced, latched decisions from the FD statistics."""

    def __init__(
        self,
        *,
        thresholds: dict[str, float],
        method: str,
        confirm_ticks: int,
        act_confirm_ticks: int | None = None,
        clear_ticks: int,
        holdoff: int,
        bias_floor: float,
        clear_ratio: float = 0.2,
        hold_max: int | None = None,
        clear_beta: float = 0.0,
        act_veto_max: float = float("inf"),
        dominance: float = 1.0,
        hold_after_clear: bool = False,
        floor_hysteresis: float = 1.0,
        pam_settle: bool = False,
    ) -> None:
        self.thr = thresholds
        self.method = method
        self.confirm, self.clear, self.holdoff = confirm_ticks, clear_ticks, holdoff
        self.act_confirm = confirm_ticks if act_confirm_ticks is None else act_confirm_ticks
        self.bias_floor = bias_floor
        self.clear_ratio = clear_ratio
        self.clear_beta = clear_beta
        self.act_veto_max = act_veto_max
        self.dominance = dominance
        self.hold_after_clear = hold_after_clear
        self.floor_hysteresis = floor_hysteresis
        self.out = Decision()
        self._act_count = 0
        self._act_below = 0
        self._hold = 0
        self.hold_max = (holdoff + 1) if hold_max is None else hold_max
        self._hold_run = 0  # ticks the current hold has lasted
        self._hold_blocked = False  # a capped hold waits for the actuator lead to end
        self._cleared_act = False  # the actuator alarm cleared last tick
        self._since_sensor = holdoff + 1  # ticks since the GLR last found a sensor fault
        self.pam_settle = pam_settle
        self._since_pam = holdoff + 1  # ticks since PAM last named a new sensor
        self._glr = _Debounce()
        self._pam = _Debounce()
        self._pam_below = np.zeros(len(SENSORS), dtype=int)
        self._pam_faulty = np.zeros(len(SENSORS), dtype=bool)

    def step(
        self,
        d_beta: float,
        glr_ratio: np.ndarray,
        glr_acc: np.ndarray,
        d_tau: np.ndarray,
        *,
        suppress: bool = False,
        beta_rel: float = 0.0,
        fast: bool = False,
    ) -> Decision:
        """Decide from this tick's statistics.

        ``glr_ratio`` (6,) is the bank's l per hypothesis (actuator first), ``glr_acc`` (5,)
        the accepted GLR biases, ``d_tau`` (5,) the PAM statistics, ``beta_rel`` the estimated
        loss relative to the health baseline (the actuator's way out of a latched alarm),
        ``fast`` whether the speed is changing fast (then a sensor must dominate the bank).
        With ``suppress`` (learning) nothing is decided or counted.
        """
        o = self.out
        o.events.clear()
        o.accept_glr = -1
        if suppress:
            return o
        thr_a, thr_g, thr_p = self.thr["actuator"], self.thr["glr"], self.thr["pam"]
        l_act = glr_ratio[0]
        l_sens = glr_ratio[1:]
        best_s = int(l_sens.argmax())
        sensor_explains = l_sens[best_s] > thr_g and l_sens[best_s] > l_act
        if sensor_explains and fast and self.dominance > 1.0:
            # in a fast transient several hypotheses rise together when the model is off: a
            # sensor's bias stands out of the bank by itself
            second = float(np.partition(l_sens, -2)[-2])
            sensor_explains = l_sens[best_s] >= self.dominance * second
        # actuator transient: GLR says "input" now
        leads = l_act > thr_g and l_act >= l_sens[best_s]
        if not leads:
            self._hold_blocked = False
        if (leads and not self._hold_blocked) or self._cleared_act:
            self._hold = self.holdoff
        elif self._hold > 0:
            self._hold -= 1
        self._cleared_act = False
        held = self._hold > 0
        self._hold_run = self._hold_run + 1 if held else 0
        if self._hold_run > self.hold_max:  # never longer than hold_max ticks
            held, self._hold, self._hold_run = False, 0, 0
            self._hold_blocked = leads
        if held != o.act_transient:
            o.events.append(("sensor_hold" if held else "sensor_release", "sensors"))
        o.act_transient = held

        # -- actuator
        sensor_recent = self._since_sensor <= self.holdoff
        self._since_sensor += 1
        if not o.act_detected:
            # an overwhelming d_beta is the actuator's unless a sensor explains the tick by
            # far (a sensor gone mad moves beta_hat too, and the bank sees it at once)
            overwhelming = (d_beta > self.act_veto_max * thr_a
                            and l_sens[best_s] < VETO_RATIO * max(l_act, thr_g))
            if d_beta > thr_a and (overwhelming or not (sensor_explains or sensor_recent)):
                self._act_count += 1
            else:
                self._act_count = 0
            if self._act_count >= self.act_confirm:
                o.act_detected = True
                self._act_below = 0
                o.events.append(("fault_detected", "actuator"))
        else:
            low = d_beta <= self.clear_ratio * thr_a or (
                d_beta <= thr_a and abs(beta_rel) <= self.clear_beta)
            self._act_below = self._act_below + 1 if low else 0
            if self._act_below >= self.clear:
                o.act_detected = False
                self._act_count = 0
                # the next tick holds the sensor decisions (envelope)
                self._cleared_act = self.hold_after_clear
                o.events.append(("fault_cleared", "actuator"))

        # -- GLR: its own detect-estimate-compensate loop runs whichever method decides
        cand = best_s if (sensor_explains and not o.act_transient) else -1
        self._glr.update(cand)
        if self._glr.count >= self.confirm and cand >= 0:
            o.accept_glr = cand
            self._glr.reset()
            self._since_sensor = 0
        # -- PAM candidate (debounced the same way)
        best_p = int(d_tau.argmax())
        cand_p = best_p if (d_tau[best_p] > thr_p and not o.act_transient) else -1
        self._since_pam += 1
        if (cand_p >= 0 and self.pam_settle and self._since_pam <= self.holdoff
                and not self._pam_faulty[cand_p]):
            cand_p = -1  # another sensor so soon: the first one's transient (Assumption 1)
        self._pam.update(cand_p)
        low_p = d_tau <= self.clear_ratio * thr_p
        self._pam_below += 1
        self._pam_below[~low_p] = 0
        self._pam_faulty[self._pam_below >= self.clear] = False
        if cand_p >= 0 and self._pam.count >= self.confirm:
            if not self._pam_faulty[cand_p]:
                self._since_pam = 0
            self._pam_faulty[cand_p] = True
            self._pam_below[cand_p] = 0
        # -- the sensor decisions come from the configured method
        if self.method == "glr":
            faulty = np.abs(glr_acc) >= self.bias_floor
            if self.floor_hysteresis < 1.0:  # a named sensor stays named down to a lower level
                faulty |= o.sensor_faulty & (np.abs(glr_acc)
                                             >= self.floor_hysteresis * self.bias_floor)
        else:
            faulty = self._pam_faulty
        self._update_sensors(faulty)
        return o

    def _update_sensors(self, faulty: np.ndarray) -> None:
        o = self.out
        if not np.count_nonzero(faulty ^ o.sensor_faulty):  # almost every tick: no change
            return
        for i in np.flatnonzero(faulty & ~o.sensor_faulty):
            o.events.append(("fault_detected", SENSORS[i]))
            o.isolated_sensor = int(i)
        for i in np.flatnonzero(~faulty & o.sensor_faulty):
            o.events.append(("fault_cleared", SENSORS[i]))
        o.sensor_faulty[:] = faulty
        if o.isolated_sensor >= 0 and not faulty[o.isolated_sensor]:
            rest = np.flatnonzero(faulty)
            o.isolated_sensor = int(rest[-1]) if rest.size else -1
