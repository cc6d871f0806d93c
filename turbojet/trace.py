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
  4 T4, 5 metering max, 6 metering min, 7 accommodation cap; NaN without protection), ``achievable_rpm``
- health and holds (envelope): ``health_beta`` (learned baseline), ``learning``,
  ``sensor_hold``; ``sensors_failed`` (bit i: SENSORS[i] failed, ecu/fd/failure.py);
  estimated component health ``health_etac, health_flowc, health_etat, health_flowt`` and
  ``degraded`` (both; on the bus ``ECU_HEALTH``)
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from turbojet_shared.model import SENSORS, STATES
from turbojet_shared.wire.view import HEALTH_COLUMNS

__all__ = [
    "BIAS_TRUE",
    "BUS_COLUMNS",
    "COLUMNS",
    "COLUMN_DOCS",
    "CSV_COLUMNS",
    "ENGINE_COLUMNS",
    "MEAS_COLUMNS",
    "TRUE_COLUMNS",
    "Trace",
    "doc_table",
]

TRUE_COLUMNS = tuple(f"{s.lower()}_true" for s in STATES)
MEAS_COLUMNS = tuple(f"{s.lower()}_meas" for s in SENSORS)
#: estimated component health (envelope ECU, ecu/fd/health.py ComponentHealth)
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
    *HEALTH_COLUMNS,
    "degraded",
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


#: Columns only a bus log has (the CAN rig's timing and flags); offline they are empty.
BUS_COLUMNS = ("cmd_valid", "fuel_cmd_stale", "drill_active", "applied_source", "lateness_us",
               "latency_us", "compute_us", "apply_us")
#: trace.csv's columns, the same from ``turbojet simulate``, ``run`` and ``report``; a value a
#: source does not have is an empty cell (docs/trace.md says which source has which).
CSV_COLUMNS: tuple[str, ...] = (*COLUMNS, *BUS_COLUMNS)

_S = {"RPM": "rpm", "P2": "hPa", "T2": "degC", "P3": "hPa", "T3": "degC", "P4": "hPa",
      "T4": "degC"}
#: column -> (unit, source, meaning); source: both | offline | bus.
COLUMN_DOCS: dict[str, tuple[str, str, str]] = {
    "t": ("s", "both", "sample time k x 0.01 s"),
    "k": ("-", "both", "sample index (the unwrapped Tick)"),
    "rpm_ref": ("rpm", "both", "speed reference the ECU tracks"),
    **{f"{s.lower()}_true": (u, "both" if s in ("RPM", "T4") else "offline",
                             f"true {s} of the plant (no noise, no sensor fault)")
       for s, u in _S.items()},
    **{f"{s.lower()}_meas": (_S[s], "both", f"{s} as measured: noise and any injected bias")
       for s in SENSORS},
    "fuel_cmd": ("g/s", "both", "the ECU's fuel command for the sample"),
    "fuel_applied": ("g/s", "both", ("fuel the metering valve applied over [k, k+1) "
                     "(before any loss of effectiveness)")),
    "beta_true": ("0..1", "both", "injected loss of fuel effectiveness in force at k"),
    **{f"bias_true_{s}": ("frac", "both", (f"injected {s} bias in force at k, fraction of "
                          "nominal")) for s in SENSORS},
    "surge_margin": ("-", "both", ("compressor surge margin K_p (paper Eq. 1; > 1 safe); empty "
                     "for the linear plant")),
    "thrust_n": ("N", "offline", "net thrust of the component-level plant"),
    "engine_flags": ("bits", "both", ("1 surge, 2 flameout, 4 overspeed, 8 solver not "
                     "converged (plant_sim.core.EngineFlags)")),
    "beta_hat": ("0..1", "both", "estimated loss of effectiveness (modified KF, Eq. 21-26)"),
    "d_beta": ("-", "both", "actuator chi-square window statistic (Eq. 27)"),
    **{f"bias_hat_glr_{s}": ("frac", "both", f"GLR estimate of the {s} bias (Eq. 49-52)")
       for s in SENSORS},
    **{f"stat_glr_{s}": ("-", "both", f"GLR likelihood ratio l_i of {s}") for s in SENSORS},
    **{f"bias_hat_pam_{s}": ("frac", "both", f"PAM estimate tau of the {s} bias (Eq. 58-63)")
       for s in SENSORS},
    **{f"stat_pam_{s}": ("-", "both", f"PAM chi-square statistic d_tau of {s}")
       for s in SENSORS},
    "stat_innovation": ("-", "offline", "windowed innovation statistic e_k (Eq. 48)"),
    "act_detected": ("0/1", "both", "actuator fault detected"),
    "sens_detected": ("0/1", "both", "sensor fault detected"),
    "isolated": ("code", "both", ("isolated to: 0 none, 1 actuator, 2 RPM, 3 P2, 4 T2, 5 P4, "
                 "6 T4")),
    "mode": ("code", "both", ("FTC mode (ecu.status.Mode: 0 nominal ... 7 actuator detected, 8 flameout; "
             "4 = degraded, stale input)")),
    "s": ("-", "offline", "SMC sliding variable (Eq. 28)"),
    "u_l": ("g/s", "offline", "SMC equivalent (linear) part of the command"),
    "u_n": ("g/s", "offline", "SMC switching part of the command"),
    **{f"{s.lower()}_rec": (_S[s], "offline", f"reconstructed {s} (Eq. 57 / 64)")
       for s in SENSORS},
    "e_r": ("rpm s", "offline", "the SMC's integral state (empty with the PI)"),
    "limiter": ("code", "both", ("which loop has the fuel (ecu.protection.Limiter: 0 speed, "
                "1 accel, 2 decel, 3 overspeed, 4 T4, 5/6 metering max/min, 7 accommodation cap)")),
    "achievable_rpm": ("rpm", "both", ("fastest speed the fuel can hold at the effectiveness "
                       "in use, within the steady limits; the speed a limit loop holds it at "
                       "(protection)")),
    "health_beta": ("frac", "both", "learned fuel-path health baseline (envelope)"),
    "learning": ("0/1", "both", "the health baseline is being learned"),
    "sensor_hold": ("0/1", "both", "sensor decisions held (actuator transient)"),
    "sensors_failed": ("bits", "both", "bit i: sensor i (RPM, P2, T2, P4, T4) failed"),
    **{c: ("frac", "both", f"estimated component health {c[7:]} (ECU_HEALTH)")
       for c in HEALTH_COLUMNS},
    "degraded": ("0/1", "both", "a component health estimate beyond the degraded level"),
    "cmd_valid": ("0/1", "bus", "ECU_FUEL_CMD.CmdValid (0: a hold batch, stale input)"),
    "fuel_cmd_stale": ("0/1", "bus", "the plant holds the last command (no valid one for 30 ms)"),
    "drill_active": ("0/1", "bus", "a drill fault is active in the plant"),
    "applied_source": ("code", "bus", ("what the valve applied over [k, k+1): 0 command, 1 late "
                       "(older command), 2 hold, 3 fail-safe")),
    "lateness_us": ("us", "bus", "ECU watchdog wake-up lateness (realtime; 0 lockstep)"),
    "latency_us": ("us", "bus", "sample -> command at the ECU"),
    "compute_us": ("us", "bus", "EcuCore.step compute time"),
    "apply_us": ("us", "bus", ("command -> apply as the plant sees it (realtime; 65535: not "
                 "in its interval)")),
}


def doc_table() -> str:
    """docs/trace.md's table of the columns (a test keeps the two equal)."""
    rows = ["| column | unit | from | meaning |", "| --- | --- | --- | --- |"]
    where = {"both": "simulate, run", "offline": "simulate", "bus": "run, report"}
    for c in CSV_COLUMNS:
        unit, src, text = COLUMN_DOCS[c]
        rows.append(f"| `{c}` | {unit} | {where[src]} | {text} |")
    return "\n".join(rows) + "\n"


class Trace:
    """Columns of a run, preallocated for ``ticks`` rows (missing data stays NaN)."""

    def __init__(self, ticks: int, columns: tuple[str, ...] = COLUMNS,
                 data: np.ndarray | None = None) -> None:
        self.ticks = ticks
        self.columns = columns
        shape = (len(columns), ticks)
        if data is None:
            data = np.full(shape, np.nan)
        elif data.shape != shape:
            raise ValueError(f"trace data of shape {data.shape}, expected {shape}")
        self._data = data
        self._index = {c: i for i, c in enumerate(columns)}

    @classmethod
    def block(cls, n: int, ticks: int) -> tuple[np.ndarray, list[Trace]]:
        """N traces over one (N, columns, ticks) array (NaN), so that a batch of runs writes
        a column of all N in one assignment; each trace is a view of its row."""
        data = np.full((n, len(COLUMNS), ticks), np.nan)
        return data, [cls(ticks, COLUMNS, data[r]) for r in range(n)]

    def rows(self, names: tuple[str, ...]) -> np.ndarray:
        """The row indices of ``names`` in the trace's data."""
        return np.array([self._index[c] for c in names])

    def __getitem__(self, name: str) -> np.ndarray:
        return self._data[self._index[name]]

    def __contains__(self, name: str) -> bool:
        return name in self._index

    def as_dict(self) -> dict[str, np.ndarray]:
        return {c: self._data[i] for c, i in self._index.items()}

    def write_csv(self, path: str | Path) -> None:
        """One row per tick; integers written without decimals, NaN as empty."""
        ints = {"k", "act_detected", "sens_detected", "isolated", "mode", "engine_flags",
                "limiter", "learning", "sensor_hold", "sensors_failed", "cmd_valid",
                "fuel_cmd_stale", "drill_active", "applied_source", "lateness_us",
                "latency_us", "compute_us", "apply_us"}
        with Path(path).open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(self.columns)
            cols = [self[c] for c in self.columns]
            fmts = ["{:.0f}" if c in ints else "{:.10g}" for c in self.columns]
            for r in range(self.ticks):
                w.writerow(
                    "" if np.isnan(col[r]) else f.format(col[r]) for col, f in zip(cols, fmts)
                )
