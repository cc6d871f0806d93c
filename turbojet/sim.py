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
from plant_sim.build import DEFAULT_PLANT, PlantOptions, build_plants
from turbojet.trace import BIAS_TRUE, HEALTH_COLUMNS, MEAS_COLUMNS, TRUE_COLUMNS, Trace
from turbojet_shared.model import SENSORS, TS
from turbojet_shared.scenario import FaultSchedule, Scenario

__all__ = ["PlantOptions", "StatusRecorder", "run_closed_loop", "run_closed_loop_batch",
           "told_hardware"]

Quantize = Callable[[np.ndarray], np.ndarray]


_BITS = 1 << np.arange(len(SENSORS))


_SCALARS = ("beta_hat", "d_beta", "stat_innovation", "act_detected", "sens_detected",
            "isolated", "mode", "s", "u_l", "u_n", "e_r", "limiter", "achievable_rpm",
            "health_beta", "learning", "sensor_hold", "sensors_failed", "degraded",
            *HEALTH_COLUMNS)
_VECTORS = tuple((f"{block}_{s}" if block != "rec" else f"{s.lower()}_rec")
                 for block in ("bias_hat_glr", "stat_glr", "bias_hat_pam", "stat_pam", "rec")
                 for s in SENSORS)


def told_hardware(config: EcuConfig, plant: PlantOptions, scenario: Scenario) -> EcuConfig:
    """The ECU config with the rig's hardware data: where ``config.dynamics`` leaves a field
    unset (None), the ECU is given the value the plant runs with (the fuel system's and the
    sensors' data sheets of the installed hardware; docs/fd.md "Known dynamics"). Component
    health is never given: the ECU estimates it. A field the ECU config sets is kept (a test
    of a mismatched model). The engine type is the rig's data too: a 'clm-physical' plant gives
    the ECU that engine's envelope folder where ``envelope_dir`` is unset."""
    from plant_sim.build import hardware

    _, lag, delay, sensor_lags = hardware(plant, scenario)
    given = {"fuel_lag_s": lag, "fuel_delay_s": delay, "t4_lag_s": sensor_lags[4],
             "p_lag_s": sensor_lags[1]}
    dyn = config.dynamics
    update = {k: v for k, v in given.items() if getattr(dyn, k) is None}
    if update:
        config = config.model_copy(update={"dynamics": dyn.model_copy(update=update)})
    if plant.model == "clm-physical" and config.envelope_dir is None:
        # the installed engine's on-board model: its rotor is the physical one
        from turbojet_shared.envelope import physical_envelope_dir
        config = config.model_copy(update={"envelope_dir": str(physical_envelope_dir())})
    return config


class StatusRecorder:
    """Writes the ECU columns of a trace's row k from a status (one fancy assignment a tick:
    this is per run and tick in every offline run)."""

    def __init__(self, tr: Trace, has_protection: bool = True) -> None:
        self._data = tr._data
        self._rows = np.array([tr._index[c] for c in _SCALARS + _VECTORS])
        self._v = np.empty(len(self._rows))
        self._protect = has_protection
        self._p = len(SENSORS)

    def __call__(self, k: int, st: EcuStatus) -> None:
        v = self._v
        v[:18] = (st.beta_hat, st.d_beta, st.innov_stat, st.act_detected, st.sens_detected,
                  int(st.isolated), int(st.mode), st.s, st.u_l, st.u_n, st.e_r,
                  st.limiter if self._protect else np.nan, st.achievable_rpm,
                  st.health_beta, st.learning, st.sensor_hold,
                  int(np.dot(st.sensor_failed, _BITS)), st.degraded)
        v[18:22] = st.health
        p, o = self._p, 22
        v[o:o + p] = st.bias_glr
        v[o + p:o + 2 * p] = st.stat_glr
        v[o + 2 * p:o + 3 * p] = st.bias_pam
        v[o + 3 * p:o + 4 * p] = st.stat_pam
        v[o + 4 * p:o + 5 * p] = st.y_corrected
        self._data[self._rows, k] = v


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
    One run, one :class:`~ecu.core.EcuCore` (the object the live ECU process steps).
    """
    config = told_hardware(config, plant, scenario)
    ecu = EcuCore(design_model(config, TS), scenario.reference, config)
    (tr,) = _closed_loop([scenario], config, [seed], plant, quantize_meas, quantize_cmd,
                         on_tick, _One(ecu))
    return tr


def run_closed_loop_batch(
    scenarios: list[Scenario],
    config: EcuConfig,
    *,
    seeds: list[int | None] | None = None,
    plant: PlantOptions = DEFAULT_PLANT,
    quantize_meas: Quantize | None = None,
    quantize_cmd: Callable[[float], float] | None = None,
) -> list[Trace]:
    """N runs at once (one scenario and seed each, the same ECU config and plant options):
    the estimators of the N ECU cores step as one batch (:class:`~ecu.batch.EcuBatch`);
    every run's trace equals its :func:`run_closed_loop` trace (tests/test_batch.py). The
    scenarios must have the same duration. The paper's design model only."""
    from ecu.batch import EcuBatch

    n = len(scenarios)
    seeds = [None] * n if seeds is None else list(seeds)
    if len(seeds) != n:
        raise ValueError(f"{len(seeds)} seeds for {n} scenarios")
    if len({sc.ticks for sc in scenarios}) > 1:
        raise ValueError("the runs of a batch must have the same duration")
    told = {told_hardware(config, plant, sc) for sc in scenarios}
    if len(told) > 1:
        raise ValueError("the runs of a batch must have the same hardware dynamics")
    config = told.pop()
    ecu = EcuBatch(design_model(config, TS), [sc.reference for sc in scenarios], config, n)
    return _closed_loop(scenarios, config, seeds, plant, quantize_meas, quantize_cmd, None, ecu)


class _One:
    """One EcuCore in the shape of an EcuBatch of one (a list of statuses)."""

    def __init__(self, core: EcuCore) -> None:
        self.cores = [core]
        self.u = np.zeros(1)

    def step(self, y: np.ndarray, t: float, u_applied: np.ndarray) -> tuple[np.ndarray, list]:
        self.u[0], st = self.cores[0].step(y[0], t, u_applied[0])
        return self.u, [st]


def _closed_loop(scenarios, config, seeds, plant, quantize_meas, quantize_cmd, on_tick,
                 ecu) -> list[Trace]:
    """The loop of the module docstring for N runs: the plants as one batch
    (:func:`~plant_sim.build.build_plants`), a fault schedule per run, the traces as one block
    written a column of all runs at a time, the ECU cores stepped together (``ecu``: an
    EcuBatch, or one core as ``_One``)."""
    n = len(scenarios)
    rngs = [np.random.default_rng(sc.seed if seed is None else seed)
            for sc, seed in zip(scenarios, seeds)]
    plants = build_plants(plant, scenarios, rngs)
    faults = [FaultSchedule(sc.faults) for sc in scenarios]
    ticks = scenarios[0].ticks
    data, traces = Trace.block(n, ticks)
    tr0 = traces[0]
    i_t, i_k, i_ref, i_beta, i_sm, i_thrust, i_flags, i_cmd, i_app = (
        tr0.rows(("t", "k", "rpm_ref", "beta_true", "surge_margin", "thrust_n", "engine_flags",
                  "fuel_cmd", "fuel_applied")))
    r_true, r_meas, r_bias = tr0.rows(TRUE_COLUMNS), tr0.rows(MEAS_COLUMNS), tr0.rows(BIAS_TRUE)
    recorders = [StatusRecorder(tr, core.protection is not None)
                 for tr, core in zip(traces, ecu.cores)]
    for r, fs in enumerate(faults):
        fs.advance(0)
        plants.set_levels(r, fs)
    plants.reset()
    y = np.zeros((n, len(SENSORS)))
    u_app = np.zeros(n)
    u_cmd = np.zeros(n)
    for k in range(ticks):
        t = k * TS
        y[:] = plants.y_meas if quantize_meas is None else quantize_meas(plants.y_meas)
        # the fuel the valve delivered over [k-1, k), as PLANT_APPLIED carries it
        if quantize_cmd is None:
            u_app[:] = plants.fuel_applied
        else:
            for r in range(n):
                u_app[r] = quantize_cmd(float(plants.fuel_applied[r]))
        data[:, i_t, k], data[:, i_k, k] = t, k
        data[:, r_true, k] = plants.x_true
        data[:, r_meas, k] = y
        data[:, r_bias, k] = plants.bias  # the biases in force at k
        data[:, i_sm, k] = plants.surge_margin
        data[:, i_thrust, k] = plants.thrust_n
        data[:, i_flags, k] = plants.flags
        u_all, status = ecu.step(y, t, u_app)
        for r in range(n):
            st, fs = status[r], faults[r]
            u = float(u_all[r])
            u_cmd[r] = u if quantize_cmd is None else quantize_cmd(u)
            data[r, i_ref, k] = st.rpm_ref
            recorders[r](k, st)
            if on_tick is not None:
                on_tick(k, st)
            # the loss in force at k acts over [k, k+1); the biases in force at k+1 on y[k+1]
            plants.beta[r] = fs.beta
            fs.advance(k + 1)
            plants.set_levels(r, fs)
        data[:, i_beta, k] = plants.beta
        data[:, i_cmd, k] = u_cmd
        plants.step(u_cmd)
        data[:, i_app, k] = plants.fuel_applied  # applied over [k, k+1)
    return traces
