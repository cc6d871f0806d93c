"""Process-level settings of the ECU (pydantic-settings): bus, mode, realtime, logging, and the
core's :class:`~ecu.config.EcuConfig` nested under ``core``.

Sources, highest priority first:

1. command-line options of ``python -m ecu`` (only those given);
2. environment variables ``TURBOJET_ECU_<FIELD>``; nested fields with ``__``, e.g.
   ``TURBOJET_ECU_MODE=lockstep``, ``TURBOJET_ECU_CORE__CONTROLLER=smc``,
   ``TURBOJET_ECU_CORE__PI__KP=0.01``; lists and whole models as JSON
   (``TURBOJET_ECU_CPUS='[1]'``);
3. the settings file (``--config FILE``): TOML, or JSON when the name ends in ``.json``
   (``turbojet run`` writes one), with the core config under ``[core]``;
4. the defaults below. See ``config/ecu.toml`` for an annotated example.

``bus`` defaults to ``$TURBOJET_BUS`` when set (scripts/vcan-vm sets it), else ``auto``.
Invalid settings raise :class:`SettingsError` whose message names each bad field; so does a
``TURBOJET_ECU_*`` variable that names no setting (a misspelling is never silently ignored).
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any, ClassVar, Literal

from pydantic import Field, ValidationError, field_validator
from pydantic_settings import (
    BaseSettings,
    JsonConfigSettingsSource,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from ecu.config import EcuConfig
from turbojet_shared.bus import environ_bus_default, parse_bus_spec
from turbojet_shared.cliargs import format_validation_error

__all__ = ["EcuSettings", "SettingsError", "load_settings"]

ENV_PREFIX = "TURBOJET_ECU_"


class SettingsError(ValueError):
    """Invalid ECU settings; the message names the source and every bad field."""


class EcuSettings(BaseSettings):
    """Everything ``python -m ecu`` needs (see the module docstring for the sources)."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX, env_nested_delimiter="__", extra="forbid", frozen=True
    )

    bus: str = Field(default_factory=environ_bus_default,
                     description="auto | remote | remote:ws://HOST:PORT | socketcan:CH | virtual")
    mode: Literal["realtime", "lockstep"] = "realtime"
    scenario: str = Field(default="nominal",
                          description="scenario whose RPM reference schedule the ECU tracks")
    duration_s: float | None = Field(default=None, gt=0.0, le=1e7, allow_inf_nan=False,
                                     description="stop after this long (None: until signalled)")
    realtime_priority: int | None = Field(default=None, ge=1, le=99,
                                          description="SCHED_FIFO priority (None: leave)")
    cpus: list[int] | None = Field(default=None, description="CPU affinity (None: leave)")
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    stale_periods: float = Field(default=3.0, gt=0.0, le=100.0,
                                 description="realtime: input older than this -> DEGRADED")
    max_catchup: int = Field(default=3, ge=1, le=20,
                             description="realtime: most sensor sets stepped in one period")
    sample_deadline_periods: int = Field(default=3, ge=1, le=200, description=(
        "realtime: a sensor set sampled more than this many periods ago (the plant's "
        "authenticated send time against this ECU's clock) is not stepped: counted late"))
    resync_gap_periods: int = Field(default=5, ge=1, le=1000, description=(
        "a sensor set more than this many periods after the last one stepped (a stall, a "
        "bus that held the samples up) or a first set past Tick 0 (joining a running "
        "engine): the core re-synchronises with the engine (EcuCore.resync)"))
    heartbeat_s: float = Field(default=1.0, gt=0.0, le=60.0)
    bus_quiet_periods: int = Field(default=10, ge=1, le=100_000, description=(
        "no frame at all for this many periods (after the first) -> a bus_quiet event"))
    key_file: Path | None = Field(
        default=None, description="SecOC bus key (32 hex digits); None: $TURBOJET_KEY_FILE, "
        "then $CREDENTIALS_DIRECTORY/turbojet-secoc.key, then the per-user development key")
    freshness_window_s: float = Field(default=2.0, gt=0.0, le=8.0,
                                      description="SecOC: largest |freshness - own clock|")
    failsafe_s: float = Field(default=0.1, gt=0.0, le=10.0, description=(
        "realtime: no usable sensor input for this long -> fail-safe request to the plant"))
    max_dropped_sensors: int = Field(default=2, ge=0, le=5, description=(
        "a set with more samples dropped (plausibility) than this is unusable -> degraded, then "
        "fail-safe; fewer go to the core as NaN: the model stands in, sustained = failed sensor"))
    state_file: Path | None = Field(default=None, description=(
        "non-volatile memory (ecu/nvm.py): the core -- decisions, learned health, controller "
        "-- saved here every state_save_s while this ECU is in charge, signed with the bus "
        "key; a restarted ECU of the same design resumes with it in the same plant session. "
        "None: no memory (a restart is a cold start)"))
    state_save_s: float = Field(default=1.0, ge=0.1, le=3600.0, description=(
        "how often the state_file is written (wall clock s)"))
    state_max_age_s: float = Field(default=30.0, gt=0.0, le=86400.0, description=(
        "a state_file saved longer ago than this is not resumed with (a restart after a "
        "supervisor's RestartSec is seconds; an older record is of an engine that has moved on)"))
    core: EcuConfig = EcuConfig()

    _file: ClassVar[Path | None] = None

    @field_validator("bus")
    @classmethod
    def _bus_spec(cls, v: str) -> str:
        parse_bus_spec(v)  # BusSpecError is a ValueError: reported under 'bus'
        return v

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        path = cls._file
        if path is not None:
            if path.suffix.lower() == ".json":
                sources.append(JsonConfigSettingsSource(settings_cls, json_file=path))
            else:
                sources.append(TomlConfigSettingsSource(settings_cls, toml_file=path))
        return tuple(sources)


def load_settings(path: Path | None = None, **overrides: Any) -> EcuSettings:
    """Settings from ``path`` (TOML/JSON, optional), ``TURBOJET_ECU_*`` and ``overrides``
    (e.g. the command line: ``mode="lockstep"``, ``core={"controller": "smc"}``; nested dicts
    are merged into the file's values, not replacing them)."""
    source = f"file {path}, env {ENV_PREFIX}*" if path else f"env {ENV_PREFIX}*"
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise SettingsError(f"ECU settings file {path} does not exist")
        if path.suffix.lower() != ".json":
            try:
                tomllib.loads(path.read_text(encoding="utf-8"))
            except tomllib.TOMLDecodeError as exc:
                raise SettingsError(f"ECU settings file {path} is not valid TOML: {exc}") from None
    unknown = unknown_env()
    if unknown:
        raise SettingsError(f"invalid ECU settings (env {ENV_PREFIX}*): " + "; ".join(
            f"{name}: unknown setting" for name in unknown)
            + f" (settings: {', '.join(sorted(EcuSettings.model_fields))}; nested with __)")
    EcuSettings._file = path
    try:
        return EcuSettings(**overrides)
    except ValidationError as exc:
        raise SettingsError(format_validation_error(
            f"invalid ECU settings ({source}, command line):", exc, unknown="unknown setting",
            show_input=True)) from None
    except ValueError as exc:  # e.g. malformed JSON in an environment variable or file
        raise SettingsError(f"invalid ECU settings ({source}): {exc}") from None
    finally:
        EcuSettings._file = None


def unknown_env(environ: dict[str, str] | None = None) -> list[str]:
    """``TURBOJET_ECU_*`` variables that name no setting (nested fields with ``__``)."""
    env = os.environ if environ is None else environ
    bad = []
    for name in sorted(env):
        if not name.upper().startswith(ENV_PREFIX) or name == "TURBOJET_ECU_CONFIG":
            continue  # TURBOJET_ECU_CONFIG: docker-compose's variable, not a setting
        path = name[len(ENV_PREFIX):].lower().split("__")
        model: Any = EcuSettings
        for i, part in enumerate(path):
            fields = getattr(model, "model_fields", None)
            if fields is None or part not in fields:
                bad.append(name)
                break
            ann = fields[part].annotation
            model = ann if isinstance(ann, type) and hasattr(ann, "model_fields") else None
            if model is None and i < len(path) - 1:
                bad.append(name)
                break
    return bad
