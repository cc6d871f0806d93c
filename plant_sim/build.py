"""Which truth model the plant runs, and building its core (one place for the offline simulator,
the Monte Carlo and the plant process).

* ``linear`` (default): the ECU's own reconstructed linear model (``engine.toml``), or another
  engine TOML given as a path; ``b_scale`` multiplies its B and D (paper Eq. 13-14): the fuel
  *deviation* gain. It starts at the paper's operating point. The paper's scenarios and Table 1
  are computed on it.
* ``clm``: the component-level model (:mod:`plant_sim.clm`); ``b_scale`` multiplies the fuel that
  reaches the burner (a metering gain unlike the design); it starts trimmed at the scenario's
  first reference speed.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from plant_sim.core import LinearPlantBatch, PlantBase, PlantBatch, PlantCore, PlantRows
from turbojet_shared.model import TS, ModelError, load_engine_data, load_model
from turbojet_shared.scenario import Scenario

__all__ = ["DEFAULT_PLANT", "PLANT_MODELS", "PlantOptions", "build_plant", "build_plants"]

#: named truth models; anything else is a path to an engine TOML (linear)
PLANT_MODELS = ("linear", "clm")


class PlantOptions(BaseModel):
    """How the plant's truth model is chosen (``--plant-model``, ``--plant-b-scale``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    model: str = Field("linear", description="'linear', 'clm', or a path to an engine TOML")
    b_scale: float = Field(1.0, gt=0.0, description="fuel-path gain of the plant (1: as designed)")
    b_drift_per_min: float = Field(0.0, ge=-0.5, le=0.5, description="clm: the fuel-path gain "
                                   "drifts by this much per minute (wear; 0: constant)")

    @model_validator(mode="after")
    def _drift_is_clm(self) -> PlantOptions:
        if self.b_drift_per_min != 0.0 and self.model != "clm":
            raise ValueError("b_drift_per_min needs the component-level plant (model 'clm')")
        return self

    @field_validator("b_scale", "b_drift_per_min")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("must be a finite number")
        return v

    @property
    def is_clm(self) -> bool:
        return self.model == "clm"

    @property
    def model_path(self) -> str | None:
        """The engine TOML of a linear plant (None: the shipped one)."""
        return None if self.model in PLANT_MODELS else self.model


#: The plant as designed (the linear model, b_scale 1): the default of every run.
DEFAULT_PLANT = PlantOptions()


def build_plant(options: PlantOptions, scenario: Scenario, rng: np.random.Generator) -> PlantBase:
    """The plant core for ``scenario`` with noise from ``rng``.

    Raises
    ------
    ModelError
        A model file is missing or invalid, or the CLM cannot be trimmed at the scenario's
        first reference speed.
    """
    noise = scenario.noise
    if not options.is_clm:
        truth = load_model(options.model_path, b_scale=options.b_scale).discretize(TS)
        return PlantCore(truth, rng, process_std=noise.process_std,
                         measurement_std=noise.measurement_std)
    from plant_sim.clm import ClmError, load_clm
    from plant_sim.clm_core import ClmPlantCore

    data = load_engine_data()
    rpm0 = float(scenario.reference.rpm[0][1])
    try:
        return ClmPlantCore(clm=load_clm(), rng=rng, fuel=data.fuel,
                            x_nominal=np.array(data.x0, dtype=float), rpm0=rpm0,
                            b_scale=options.b_scale,
                            b_drift_per_s=options.b_drift_per_min / 60.0,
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
    if options.is_clm:
        return PlantRows([build_plant(options, sc, rng) for sc, rng in zip(scenarios, rngs)])
    truth = load_model(options.model_path, b_scale=options.b_scale).discretize(TS)
    return LinearPlantBatch(truth, rngs,
                            process_std=[sc.noise.process_std for sc in scenarios],
                            measurement_std=[sc.noise.measurement_std for sc in scenarios])
