"""What the wire shows of a run: the offline path's numbers quantised exactly like the frames.

``WireView.sensors`` and ``WireView.fuel`` sit in the offline loop (measurements into the ECU,
the fuel command into the plant); ``WireView.columns`` maps a whole trace's columns to the values
the status/truth frames carry, so metrics computed offline equal metrics from a bus log.
"""

from __future__ import annotations

import numpy as np

from turbojet_shared.model import SENSORS
from turbojet_shared.wire.quantize import Quantizer, quantize_array

__all__ = ["COLUMN_SIGNALS", "CONTROLLERS", "HEALTH_COLUMNS", "HEALTH_SIGNALS", "SENSOR_SIGNALS", "WireView"]

#: ``ECU_STATUS.Controller`` code of each controller: its index (the DBC's value table).
CONTROLLERS: tuple[str, ...] = ("pi", "smc", "pi-rec")

#: ``ECU_HEALTH`` signal of each component health parameter, in the ECU's order
#: (etac, flowc, etat, flowt; ecu/fd/health.py).
HEALTH_SIGNALS: tuple[str, ...] = ("EtaC", "FlowC", "EtaT", "FlowT")
HEALTH_COLUMNS: tuple[str, ...] = ("health_etac", "health_flowc", "health_etat", "health_flowt")

#: (message, signal) carrying each sensor, in SENSORS order.
SENSOR_SIGNALS: tuple[tuple[str, str], ...] = (
    ("PLANT_SENS_RPM", "Rpm"),
    ("PLANT_SENS_P2", "P2"),
    ("PLANT_SENS_T2", "T2"),
    ("PLANT_SENS_P4", "P4"),
    ("PLANT_SENS_T4", "T4"),
)

#: trace column -> (message, signal) that carries it on the bus.
COLUMN_SIGNALS: dict[str, tuple[str, str]] = {
    "rpm_ref": ("ECU_STATUS", "RpmRef"),
    "fuel_cmd": ("ECU_FUEL_CMD", "FuelCmd"),
    "fuel_applied": ("PLANT_APPLIED", "FuelApplied"),
    "rpm_true": ("PLANT_TRUTH_RPM", "RpmTrue"),
    "beta_true": ("PLANT_TRUTH_FAULT_A", "BetaTrue"),
    "bias_true_RPM": ("PLANT_TRUTH_FAULT_A", "BiasRPM"),
    "bias_true_P2": ("PLANT_TRUTH_FAULT_A", "BiasP2"),
    "bias_true_T2": ("PLANT_TRUTH_FAULT_B", "BiasT2"),
    "bias_true_P4": ("PLANT_TRUTH_FAULT_B", "BiasP4"),
    "bias_true_T4": ("PLANT_TRUTH_FAULT_B", "BiasT4"),
    "surge_margin": ("PLANT_TRUTH_ENGINE", "SurgeMargin"),
    "t4_true": ("PLANT_TRUTH_ENGINE", "T4True"),
    "beta_hat": ("ECU_ACT_FD", "BetaHat"),
    "health_beta": ("ECU_PROTECT", "HealthBeta"),
    "achievable_rpm": ("ECU_PROTECT", "AchievableRpm"),
    "d_beta": ("ECU_ACT_FD", "DBeta"),
    **{c: ("ECU_HEALTH", sig) for c, sig in zip(HEALTH_COLUMNS, HEALTH_SIGNALS, strict=True)},
    **{f"{s.lower()}_meas": sig for s, sig in zip(SENSORS, SENSOR_SIGNALS)},
    **{f"bias_hat_glr_{s}": (f"ECU_GLR_{s}", "BiasHat") for s in SENSORS},
    **{f"stat_glr_{s}": (f"ECU_GLR_{s}", "Stat") for s in SENSORS},
    **{f"bias_hat_pam_{s}": (f"ECU_PAM_{s}", "BiasHat") for s in SENSORS},
    **{f"stat_pam_{s}": (f"ECU_PAM_{s}", "Stat") for s in SENSORS},
}


class WireView:
    """Quantisation of the offline path to the wire's resolution."""

    def __init__(self) -> None:
        q = Quantizer()
        self._sensors = q.vector(SENSOR_SIGNALS)
        self._fuel = q.signal("ECU_FUEL_CMD", "FuelCmd")

    def sensors(self, y: np.ndarray) -> np.ndarray:
        """The five sensor values as the ECU receives them."""
        return self._sensors(y)

    def fuel(self, u: float) -> float:
        """The fuel command as the plant receives it."""
        return float(self._fuel(u))

    @staticmethod
    def columns(cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Columns as the bus log shows them (wire-carried columns quantised, others kept)."""
        out = dict(cols)
        for name, (msg, sig) in COLUMN_SIGNALS.items():
            if name in out:
                v = out[name]
                ok = np.isfinite(v)
                q = v.copy()
                q[ok] = quantize_array(msg, sig, v[ok])
                out[name] = q
        return out
