"""Which truth model the plant runs, and building its core (one place for the offline simulator,
the Monte Carlo and the plant process).

* ``linear`` (default): the ECU's own reconstructed linear model (``engine.toml``), or another
  engine TOML given as a path; ``b_scale`` multiplies its B and D (paper Eq. 13-14): the fuel
  *deviation* gain. It starts at the paper's operating point. The paper's scenarios and Table 1
  are computed on it.
* ``clm``: the component-level model (:mod:`plant_sim.clm`); ``b_scale`` multiplies the fuel that
  reaches the burner (a metering gain unlike the design); it starts trimmed at the scenario's
  first reference speed.

What a real engine brings (:class:`~turbojet_shared.scenario.PlantConditions`: the scenario's
``[plant]``, overridden field by field by the command line's): component health (CLM only),
the fuel system's lag and delay, the sensors' time constants. Unset, the plant model's defaults
apply (:data:`HARDWARE_DEFAULTS`): the linear plant is the paper's (no lag anywhere, Sec. 2.2),
the CLM has a fuel system (docs/plant.md, "Hardware dynamics and wear").
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from plant_sim.core import LinearPlantBatch, PlantBase, PlantBatch, PlantCore, PlantRows
from turbojet_shared.model import TS, ModelError, load_engine_data, load_model
from turbojet_shared.scenario import PlantConditions, Scenario

__all__ = ["DEFAULT_PLANT", "HARDWARE_DEFAULTS", "PLANT_MODELS", "PlantOptions", "build_plant",
           "build_plants", "hardware"]

#: named truth models; anything else is a path to an engine TOML (linear)
PLANT_MODELS = ("linear", "clm", "clm-physical")
#: the component-level truth models and their rotor (plant_sim.clm.load_clm)
CLM_ROTORS = {"clm": "design", "clm-physical": "physical"}

#: The hardware dynamics of each truth model where neither the scenario nor the command line
#: sets them: (fuel_lag_s, fuel_delay_s, t4_lag_s, p_lag_s). The linear plant is the paper's
#: (Sec. 2.2: "ignoring a time lag between the actuator and the fuel system"). The CLM's is a
#: fuel system of 20-60 ms after 5-10 ms (a small engine's metering unit and manifold,
#: docs/plant.md): on the physical rotor the middle of both ranges, 40 ms after 8 ms. The light
#: rotor is 8-16 times too light (tau 48 ms, chosen to place the paper's pole): against it a
#: 40 ms lag acts like 0.3-0.6 s on a real rotor, and busy references then undershoot by 3.4
#: krpm below the envelope's model bank (measured: 2-3 false alarms in 60 s where there were
#: none), so its default stays off (docs/plant.md, "Hardware dynamics and wear"); every dynamic
#: is there to be asked for, and the ECU models what it is told.
HARDWARE_DEFAULTS = {"linear": (0.0, 0.0, 0.0, 0.0), "clm": (0.0, 0.0, 0.0, 0.0),
                     "clm-physical": (0.04, 0.008, 0.0, 0.0)}


class PlantOptions(BaseModel):
    """How the plant's truth model is chosen (``--plant-model``, ``--plant-b-scale``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    model: str = Field("linear", description="'linear', 'clm', or a path to an engine TOML")
    b_scale: float = Field(1.0, gt=0.0, description="fuel-path gain of the plant (1: as designed)")
    b_drift_per_min: float = Field(0.0, ge=-0.5, le=0.5, description="clm: the fuel-path gain "
                                   "drifts by this much per minute (wear; 0: constant)")
    conditions: PlantConditions = Field(PlantConditions(), description="health and hardware "
                                        "dynamics; each field set here overrides the scenario's")

    @model_validator(mode="after")
    def _drift_is_clm(self) -> PlantOptions:
        if self.b_drift_per_min != 0.0 and not self.is_clm:
            raise ValueError("b_drift_per_min needs the component-level plant (model 'clm')")
        if self.conditions.wear and not self.is_clm:
            raise ValueError("component health needs the component-level plant (model 'clm')")
        return self

    @field_validator("b_scale", "b_drift_per_min")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("must be a finite number")
        return v

    @property
    def is_clm(self) -> bool:
        return self.model in CLM_ROTORS

    @property
    def model_path(self) -> str | None:
        """The engine TOML of a linear plant (None: the shipped one)."""
        return None if self.model in PLANT_MODELS else self.model


#: The plant as designed (the linear model, b_scale 1): the default of every run.
DEFAULT_PLANT = PlantOptions()


def hardware(options: PlantOptions, scenario: Scenario) -> tuple[PlantConditions, float, float,
                                                                  list[float]]:
    """The conditions in force for ``scenario`` (command line over the scenario's ``[plant]``)
    and the dynamics they give: (conditions, fuel lag, fuel delay, sensor time constants)."""
    cond = options.conditions.over(scenario.plant)
    if cond.wear and not options.is_clm:
        raise ModelError(f"scenario {scenario.name!r}: component health needs the "
                         f"component-level plant (--plant-model clm)")
    lag, delay, t4, p = HARDWARE_DEFAULTS[options.model if options.is_clm else "linear"]
    lag = lag if cond.fuel_lag_s is None else cond.fuel_lag_s
    delay = delay if cond.fuel_delay_s is None else cond.fuel_delay_s
    t4 = t4 if cond.t4_lag_s is None else cond.t4_lag_s
    p = p if cond.p_lag_s is None else cond.p_lag_s
    return cond, lag, delay, [0.0, p, 0.0, p, t4]  # RPM, P2, T2, P4, T4


def build_plant(options: PlantOptions, scenario: Scenario, rng: np.random.Generator) -> PlantBase:
    """The plant core for ``scenario`` with noise from ``rng``.

    Raises
    ------
    ModelError
        A model file is missing or invalid, the conditions do not fit the model, or the CLM
        cannot be trimmed at the scenario's first reference speed.
    """
    noise = scenario.noise
    cond, lag, delay, sensor_lags = hardware(options, scenario)
    if not options.is_clm:
        truth = load_model(options.model_path, b_scale=options.b_scale).discretize(TS)
        return PlantCore(truth, rng, process_std=noise.process_std,
                         measurement_std=noise.measurement_std, fuel_lag_s=lag,
                         fuel_delay_s=delay, sensor_lags=sensor_lags)
    from plant_sim.clm import ClmError, load_clm
    from plant_sim.clm_core import ClmPlantCore

    data = load_engine_data()
    rpm0 = float(scenario.reference.rpm[0][1])
    try:
        return ClmPlantCore(clm=load_clm(rotor=CLM_ROTORS[options.model]), rng=rng, fuel=data.fuel,
                            x_nominal=np.array(data.x0, dtype=float), rpm0=rpm0,
                            b_scale=options.b_scale,
                            b_drift_per_s=options.b_drift_per_min / 60.0,
                            health=dict(cond.health),
                            health_drift_per_h=dict(cond.health_drift_per_h),
                            fuel_lag_s=lag, fuel_delay_s=delay, sensor_lags=sensor_lags,
                            process_std=noise.process_std,
                            measurement_std=noise.measurement_std)
    except (ClmError, ValueError) as exc:
        raise ModelError(f"component-level plant for scenario {scenario.name!r}: {exc}") from None


def build_plants(options: PlantOptions, scenarios: list[Scenario],
                 rngs: list[np.random.Generator]) -> PlantBatch:
    """The plant of N runs (one scenario and generator each), as a batch: the linear model
    steps all runs at once (:class:`~plant_sim.core.LinearPlantBatch`: each run equal to its
    :func:`build_plant` core), the CLM one run after the other (its Newton solve is per run).
    Raises as :func:`build_plant`."""
    if len(rngs) != len(scenarios):
        raise ValueError(f"{len(rngs)} generators for {len(scenarios)} scenarios")
    hw = {tuple(map(tuple, (h[1:3], h[3]))) for h in (hardware(options, sc) for sc in scenarios)}
    if options.is_clm or len(hw) > 1:  # one run after the other (a batch shares its hardware)
        return PlantRows([build_plant(options, sc, rng) for sc, rng in zip(scenarios, rngs)])
    _, lag, delay, sensor_lags = hardware(options, scenarios[0])
    truth = load_model(options.model_path, b_scale=options.b_scale).discretize(TS)
    return LinearPlantBatch(truth, rngs,
                            process_std=[sc.noise.process_std for sc in scenarios],
                            measurement_std=[sc.noise.measurement_std for sc in scenarios],
                            fuel_lag_s=lag, fuel_delay_s=delay, sensor_lags=sensor_lags)
