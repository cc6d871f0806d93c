"""Offline closed loop: plant core and ECU core tick by tick at Ts, in one process, no CAN.

The loop per sample k (the same order the CAN processes follow):

1. the fault schedule sets the levels in force at k (a fault with onset t acts from the first
   sample with k Ts >= t on);
2. the plant's sample y[k] (noisy, faulty) passes through the wire's quantisation;
3. the ECU core computes u[k] from y[k] at t = k Ts; u[k] passes through the wire's quantisation;
4. the plant applies u[k] over [k, k+1) and produces y[k+1].
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ecu.config import EcuConfig
from ecu.core import EcuCore, design_model
from ecu.status import EcuStatus
from plant_sim.build import DEFAULT_PLANT, PlantOptions, build_plant
from turbojet.trace import BIAS_TRUE, MEAS_COLUMNS, TRUE_COLUMNS, Trace
from turbojet_shared.model import SENSORS, TS
from turbojet_shared.scenario import FaultSchedule, Scenario

__all__ = ["PlantOptions", "record_status", "run_closed_loop"]

Quantize = Callable[[np.ndarray], np.ndarray]


_BITS = 1 << np.arange(len(SENSORS))


def record_status(tr: Trace, k: int, st: EcuStatus, has_protection: bool = True) -> None:
    """Write the ECU columns of row k from a status."""
    tr["beta_hat"][k] = st.beta_hat
    tr["d_beta"][k] = st.d_beta
    for i, s in enumerate(SENSORS):
        tr[f"bias_hat_glr_{s}"][k] = st.bias_glr[i]
        tr[f"stat_glr_{s}"][k] = st.stat_glr[i]
        tr[f"bias_hat_pam_{s}"][k] = st.bias_pam[i]
        tr[f"stat_pam_{s}"][k] = st.stat_pam[i]
        tr[f"{s.lower()}_rec"][k] = st.y_corrected[i]
    tr["stat_innovation"][k] = st.innov_stat
    tr["act_detected"][k] = st.act_detected
    tr["sens_detected"][k] = st.sens_detected
    tr["isolated"][k] = int(st.isolated)
    tr["mode"][k] = int(st.mode)
    tr["s"][k] = st.s
    tr["u_l"][k] = st.u_l
    tr["u_n"][k] = st.u_n
    tr["e_r"][k] = st.e_r
    tr["limiter"][k] = st.limiter if has_protection else np.nan
    tr["achievable_rpm"][k] = st.achievable_rpm
    tr["health_beta"][k] = st.health_beta
    tr["learning"][k] = st.learning
    tr["sensor_hold"][k] = st.sensor_hold
    tr["sensors_failed"][k] = int(np.dot(st.sensor_failed, _BITS))


def run_closed_loop(
    scenario: Scenario,
    config: EcuConfig,
    *,
    seed: int | None = None,
    plant: PlantOptions = DEFAULT_PLANT,
    quantize_meas: Quantize | None = None,
    quantize_cmd: Callable[[float], float] | None = None,
    on_tick: Callable[[int, EcuStatus], None] | None = None,
) -> Trace:
    """Run ``scenario`` and return the full per-tick trace.

    ``seed`` overrides the scenario's seed. ``quantize_meas``/``quantize_cmd`` apply the wire's
    resolution (see :mod:`turbojet_shared.wire.quantize`) so offline numbers equal the CAN rig's.
    """
    rng = np.random.default_rng(scenario.seed if seed is None else seed)
    pc = build_plant(plant, scenario, rng)
    ecu = EcuCore(design_model(config, TS), scenario.reference, config)
    faults = FaultSchedule(scenario.faults)
    n = scenario.ticks
    tr = Trace(n)
    cols = {c: tr[c] for c in tr.columns}
    true_cols = [cols[c] for c in TRUE_COLUMNS]
    meas_cols = [cols[c] for c in MEAS_COLUMNS]
    bias_cols = [cols[c] for c in BIAS_TRUE]

    faults.advance(0)
    pc.bias[:] = faults.bias
    sample = pc.reset()
    for k in range(n):
        t = k * TS
        y = sample.y_meas if quantize_meas is None else quantize_meas(sample.y_meas)
        # the fuel the valve delivered over [k-1, k), as PLANT_APPLIED carries it
        u_app = (sample.fuel_applied if quantize_cmd is None
                 else quantize_cmd(sample.fuel_applied))
        u, st = ecu.step(y, t, u_app)
        if quantize_cmd is not None:
            u = quantize_cmd(u)
        cols["t"][k], cols["k"][k] = t, k
        cols["rpm_ref"][k] = st.rpm_ref
        for col, v in zip(true_cols, sample.x_true):
            col[k] = v
        for col, v in zip(meas_cols, y):
            col[k] = v
        for i, col in enumerate(bias_cols):
            col[k] = faults.bias[i]
        cols["beta_true"][k] = faults.beta
        cols["surge_margin"][k] = sample.surge_margin
        cols["thrust_n"][k] = sample.thrust_n
        cols["engine_flags"][k] = int(sample.flags)
        cols["fuel_cmd"][k] = u
        record_status(tr, k, st, ecu.protection is not None)
        if on_tick is not None:
            on_tick(k, st)
        # the loss in force at k acts over [k, k+1); the biases in force at k+1 act on y[k+1]
        pc.set_actuator_loss(faults.beta)
        faults.advance(k + 1)
        pc.bias[:] = faults.bias
        sample = pc.step(u)
        cols["fuel_applied"][k] = sample.fuel_applied  # applied over [k, k+1)
    return tr
