"""The chi-square supervisor: statistics in, decisions out (paper Fig. 2, Remarks 2 and 5).

Rules (docs/fd.md, 'Supervisor'):

- **Actuator.** Candidate when d_beta > l_beta and the GLR bank does not explain the tick
  better by a sensor (l_sensor > l_actuator with l_sensor above its threshold). Detected after
  ``act_confirm_ticks`` consecutive candidate ticks; latched while d_beta stays above l_beta;
  cleared after ``clear_ticks`` consecutive ticks below.
- **Actuator transient.** While the GLR's actuator hypothesis is the bank's best and above its
  threshold (the first ticks of a loss, or of a change of the loss), and for ``holdoff`` ticks
  after, sensor decisions are held: the innovations are the actuator's (Assumption 1).
- **Sensor, GLR.** Candidate i = argmax of the sensor ratios when above l_GLR and at least the
  actuator's ratio; after ``confirm_ticks`` consecutive ticks with the same i the bank's
  estimate is accepted (compensation, see :mod:`ecu.fd.glr`). Sensor i is faulty while its
  accepted bias is at least ``bias_floor`` (fraction of nominal); cleared when an accepted
  change brings it below.
- **Sensor, PAM.** Candidate i = argmax of d_tau above l_tau; detected after ``confirm_ticks``;
  latched while d_tau,i stays above; cleared after ``clear_ticks`` below.
- Two sensors at once (outside Assumption 1): each sensor's estimate is kept and used for the
  reconstruction; the status names the one detected last.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from turbojet.model import SENSORS

__all__ = ["Supervisor", "Decision"]


@dataclass(slots=True)
class Decision:
    """The supervisor's output for one tick."""

    act_detected: bool = False
    act_transient: bool = False
    sensor_faulty: np.ndarray = field(default_factory=lambda: np.zeros(len(SENSORS), bool))
    isolated_sensor: int = -1  # index into SENSORS, -1 none
    accept_glr: int = -1  # sensor whose GLR estimate is accepted this tick, -1 none
    events: list[tuple[str, str]] = field(default_factory=list)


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
    ) -> None:
        self.thr = thresholds
        self.method = method
        self.confirm, self.clear, self.holdoff = confirm_ticks, clear_ticks, holdoff
        self.act_confirm = confirm_ticks if act_confirm_ticks is None else act_confirm_ticks
        self.bias_floor = bias_floor
        self.out = Decision()
        self._act_count = 0
        self._act_below = 0
        self._hold = 0
        self._sens_cand = -1
        self._sens_count = 0
        self._pam_below = np.zeros(len(SENSORS), dtype=int)

    def step(
        self,
        d_beta: float,
        glr_ratio: np.ndarray,
        glr_acc: np.ndarray,
        d_tau: np.ndarray,
    ) -> Decision:
        """Decide from this tick's statistics.

        ``glr_ratio`` (6,) is the bank's l per hypothesis (actuator first), ``glr_acc`` (5,)
        the accepted GLR biases, ``d_tau`` (5,) the PAM statistics.
        """
        o = self.out
        o.events.clear()
        o.accept_glr = -1
        thr_a, thr_g, thr_p = self.thr["actuator"], self.thr["glr"], self.thr["pam"]
        l_act = glr_ratio[0]
        l_sens = glr_ratio[1:]
        best_s = int(np.argmax(l_sens))
        sensor_explains = l_sens[best_s] > thr_g and l_sens[best_s] > l_act
        # actuator transient: GLR says "input" now
        if l_act > thr_g and l_act >= l_sens[best_s]:
            self._hold = self.holdoff
        elif self._hold > 0:
            self._hold -= 1
        o.act_transient = self._hold > 0

        # -- actuator
        if not o.act_detected:
            if d_beta > thr_a and not sensor_explains:
                self._act_count += 1
            else:
                self._act_count = 0
            if self._act_count >= self.act_confirm:
                o.act_detected = True
                self._act_below = 0
                o.events.append(("fault_detected", "actuator"))
        else:
            self._act_below = self._act_below + 1 if d_beta <= thr_a else 0
            if self._act_below >= self.clear:
                o.act_detected = False
                self._act_count = 0
                o.events.append(("fault_cleared", "actuator"))

        # -- sensors
        if self.method == "glr":
            cand = best_s if (sensor_explains and not o.act_transient) else -1
            self._debounce(cand)
            if self._sens_count >= self.confirm and cand >= 0:
                o.accept_glr = cand
                self._sens_cand, self._sens_count = -1, 0
            faulty = np.abs(glr_acc) >= self.bias_floor
        else:
            best_p = int(np.argmax(d_tau))
            cand = best_p if (d_tau[best_p] > thr_p and not o.act_transient) else -1
            self._debounce(cand)
            faulty = o.sensor_faulty.copy()
            if cand >= 0 and self._sens_count >= self.confirm:
                faulty[cand] = True
            self._pam_below = np.where(d_tau <= thr_p, self._pam_below + 1, 0)
            faulty &= self._pam_below < self.clear
        self._update_sensors(faulty)
        return o

    def _debounce(self, cand: int) -> None:
        if cand >= 0 and cand == self._sens_cand:
            self._sens_count += 1
        else:
            self._sens_cand = cand
            self._sens_count = 1 if cand >= 0 else 0

    def _update_sensors(self, faulty: np.ndarray) -> None:
        o = self.out
        for i in np.flatnonzero(faulty & ~o.sensor_faulty):
            o.events.append(("fault_detected", SENSORS[i]))
            o.isolated_sensor = int(i)
        for i in np.flatnonzero(~faulty & o.sensor_faulty):
            o.events.append(("fault_cleared", SENSORS[i]))
        o.sensor_faulty[:] = faulty
        if o.isolated_sensor >= 0 and not faulty[o.isolated_sensor]:
            rest = np.flatnonzero(faulty)
            o.isolated_sensor = int(rest[-1]) if rest.size else -1
