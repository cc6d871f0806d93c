"""Per-tick run record: named columns in preallocated arrays, written as trace.csv.

Column names (units as the scenario: absolute physical units for signals, fractions of nominal
for sensor biases, 0..1 for the actuator loss):

- ``t, k, rpm_ref, fuel_cmd, fuel_applied, beta_true``
- true states ``rpm_true, p2_true, t2_true, p3_true, t3_true, p4_true, t4_true``
- measurements ``rpm_meas, p2_meas, t2_meas, p4_meas, t4_meas``
- ``bias_true_<S>`` for S in RPM, P2, T2, P4, T4
- the truth model's engine health: ``surge_margin`` (K_p, paper Eq. 1), ``thrust_n`` (N, offline only) -- NaN
  for the linear model, which has neither -- and ``engine_flags`` (bits of
  ``plant_sim.core.EngineFlags``: 1 surge, 2 flameout, 4 overspeed, 8 solver not converged)
- ECU: ``beta_hat, d_beta, bias_hat_glr_<S>, stat_glr_<S>, bias_hat_pam_<S>, stat_pam_<S>``,
  ``stat_innovation`` (Eq. 48), ``act_detected, sens_detected, isolated, mode, s, u_l, u_n``,
  reconstructed sensors ``rpm_rec, p2_rec, t2_rec, p4_rec, t4_rec`` (Eq. 57 / 64; offline only:
  the wire carries the estimates, from which a log's reader can rebuild them)
- controller and protection: ``e_r`` (the SMC's integral state, rpm s; NaN with the PI),
  ``limiter`` (``ecu.protection.Limiter``: 0 speed controller, 1 accel, 2 decel, 3 overspeed,
  4 T4, 5 metering max, 6 metering min; NaN without protection), ``achievable_rpm``
- health and holds (envelope): ``health_beta`` (learned baseline), ``learning``,
  ``sensor_hold``; ``sensors_failed`` (bit i: SENSORS[i] failed, ecu/fd/failure.py)
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from turbojet_shared.model import SENSORS, STATES

__all__ = ["BIAS_TRUE", "COLUMNS", "ENGINE_COLUMNS", "MEAS_COLUMNS", "TRUE_COLUMNS", "Trace"]

TRUE_COLUMNS = tuple(f"{s.lower()}_true" for s in STATES)
MEAS_COLUMNS = tuple(f"{s.lower()}_meas" for s in SENSORS)
BIAS_TRUE = tuple(f"bias_true_{s}" for s in SENSORS)
ENGINE_COLUMNS = ("surge_margin", "thrust_n", "engine_flags")
ECU_COLUMNS = (
    "beta_hat",
    "d_beta",
    *(f"bias_hat_glr_{s}" for s in SENSORS),
    *(f"stat_glr_{s}" for s in SENSORS),
    *(f"bias_hat_pam_{s}" for s in SENSORS),
    *(f"stat_pam_{s}" for s in SENSORS),
    "stat_innovation",
    "act_detected",
    "sens_detected",
    "isolated",
    "mode",
    "s",
    "u_l",
    "u_n",
    *(f"{s.lower()}_rec" for s in SENSORS),
    "e_r",
    "limiter",
    "achievable_rpm",
    "health_beta",
    "learning",
    "sensor_hold",
    "sensors_failed",
)
COLUMNS: tuple[str, ...] = (
    "t",
    "k",
    "rpm_ref",
    *TRUE_COLUMNS,
    *MEAS_COLUMNS,
    "fuel_cmd",
    "fuel_applied",
    "beta_true",
    *BIAS_TRUE,
    *ENGINE_COLUMNS,
    *ECU_COLUMNS,
)


class Trace:
    """Columns of a run, preallocated for ``ticks`` rows (missing data stays NaN)."""

    def __init__(self, ticks: int, columns: tuple[str, ...] = COLUMNS) -> None:
        self.ticks = ticks
        self.columns = columns
        self._data = np.full((len(columns), ticks), np.nan)
        self._index = {c: i for i, c in enumerate(columns)}

    def __getitem__(self, name: str) -> np.ndarray:
        return self._data[self._index[name]]

    def __contains__(self, name: str) -> bool:
        return name in self._index

    def as_dict(self) -> dict[str, np.ndarray]:
        return {c: self._data[i] for c, i in self._index.items()}

    def write_csv(self, path: str | Path) -> None:
        """One row per tick; integers written without decimals, NaN as empty."""
        ints = {"k", "act_detected", "sens_detected", "isolated", "mode", "engine_flags",
                "limiter", "learning", "sensor_hold", "sensors_failed"}
        with Path(path).open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(self.columns)
            cols = [self[c] for c in self.columns]
            fmts = ["{:.0f}" if c in ints else "{:.10g}" for c in self.columns]
            for r in range(self.ticks):
                w.writerow(
                    "" if np.isnan(col[r]) else f.format(col[r]) for col, f in zip(cols, fmts)
                )
