"""Glue between the CLI and the cores: building the ECU config, running offline with the wire's
quantisation, so offline numbers equal what the CAN rig's processes see."""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from ecu.config import EcuConfig
from plant_sim.build import CLM_ROTORS, DEFAULT_PLANT, PlantOptions
from turbojet.sim import run_closed_loop, run_closed_loop_batch
from turbojet_shared.cliargs import format_validation_error
from turbojet_shared.scenario import Scenario, ScenarioError
from turbojet_shared.wire.view import WireView

__all__ = ["build_config", "load_ecu_config", "offline_run", "offline_runs", "plant_options"]


def load_ecu_config(path: Path | None) -> EcuConfig:
    """ECU core configuration from a TOML file (``None``: defaults)."""
    if path is None:
        return EcuConfig()
    try:
        raw = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        return EcuConfig.model_validate(raw.get("core", raw))
    except FileNotFoundError:
        raise ScenarioError(f"ECU config file {path} does not exist") from None
    except (tomllib.TOMLDecodeError, ValidationError) as exc:
        raise ScenarioError(f"invalid ECU config {path}: {exc}") from None


def build_config(args: argparse.Namespace) -> EcuConfig:
    """The ECU config of a command: file (if any) with the command-line choices on top."""
    base = load_ecu_config(getattr(args, "ecu_config", None))
    update = {"controller": args.controller, "ftc": not args.no_ftc, "sensor_fd": args.sensor_fd}
    ecu_model = getattr(args, "ecu_model", None)
    if ecu_model is None and getattr(args, "plant_model", "linear") in CLM_ROTORS:
        ecu_model = "envelope"  # a plant over the envelope wants the ECU's envelope models
    if ecu_model is not None:
        update["ecu_model"] = ecu_model
    return base.model_copy(update=update)


def plant_options(args: argparse.Namespace) -> PlantOptions:
    """The plant's truth-model options of a command (``--plant-model``, ``--plant-b-scale``)."""
    from turbojet_shared.cliargs import hardware_conditions

    try:
        return PlantOptions(
            model=getattr(args, "plant_model", "linear"),
            b_scale=getattr(args, "plant_b_scale", 1.0),
            b_drift_per_min=getattr(args, "plant_b_drift", 0.0),
            conditions=hardware_conditions(args),
        )
    except ValidationError as exc:
        raise ScenarioError(format_validation_error("invalid plant options:", exc)) from None


def offline_run(
    scenario: Scenario, config: EcuConfig, *, seed: int, plant: PlantOptions = DEFAULT_PLANT
) -> dict[str, np.ndarray]:
    """Closed loop through the wire's quantisation; returns the columns as the wire shows them
    (ECU columns quantised like the status frames), plus the offline-only true states."""
    wire = WireView()
    tr = run_closed_loop(
        scenario,
        config,
        seed=seed,
        plant=plant,
        quantize_meas=wire.sensors,
        quantize_cmd=wire.fuel,
    )
    return wire.columns(tr.as_dict())


def offline_runs(
    scenarios: list[Scenario], config: EcuConfig, *, seeds: list[int],
    plant: PlantOptions = DEFAULT_PLANT,
) -> list[dict[str, np.ndarray]]:
    """:func:`offline_run` for N runs at once (one batched ECU core, the paper's design model;
    the same duration): each run's columns equal its :func:`offline_run` columns."""
    wire = WireView()
    traces = run_closed_loop_batch(scenarios, config, seeds=seeds, plant=plant,
                                   quantize_meas=wire.sensors, quantize_cmd=wire.fuel)
    return [wire.columns(tr.as_dict()) for tr in traces]
