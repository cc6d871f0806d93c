"""The ``TURBOJET_*`` environment variables the project reads; anything else with that prefix
is reported (a misspelled variable is never silently ignored).

``TURBOJET_ECU_<SETTING>`` variables are checked against the ECU's settings by
:func:`ecu.settings.load_settings`; the others are listed here.
"""

from __future__ import annotations

import os

__all__ = ["KNOWN", "unknown_variables"]

KNOWN: dict[str, str] = {
    "TURBOJET_BUS": "default --bus of every command (scripts/vcan-vm sets it)",
    "TURBOJET_KEY_FILE": "SecOC bus key file (turbojet run sets it for its processes)",
    "TURBOJET_DRILL_KEY_FILE": "SecOC drill key file",
    "TURBOJET_DBC": "the DBC to use instead of the packaged one",
    "TURBOJET_ECU_CONFIG": "docker-compose.yml: host path of the ECU settings file",
    "TURBOJET_SECOC_KEY": "docker-compose.yml: host path of the bus key",
    "TURBOJET_DRILL_KEY": "docker-compose.yml: host path of the drill key",
    "TURBOJET_IN_VM": "set inside the vcan test VM",
    "TURBOJET_REQUIRE_VCAN": "tests: fail instead of skip without vcan0",
    "TURBOJET_RIG_SLOW": "tests: run the 30 s lockstep measurement",
    "TURBOJET_TEST_KEEP_XDG": "tests: keep the real $XDG_CONFIG_HOME (development keys)",
}
ECU_PREFIX = "TURBOJET_ECU_"


def unknown_variables(environ: dict[str, str] | None = None) -> list[str]:
    """``TURBOJET_*`` names that are neither in :data:`KNOWN` nor ``TURBOJET_ECU_*`` (those
    are the ECU settings' business)."""
    env = os.environ if environ is None else environ
    return sorted(n for n in env if n.upper().startswith("TURBOJET_") and n not in KNOWN
                  and not n.upper().startswith(ECU_PREFIX))


def environment_error(environ: dict[str, str] | None = None) -> str | None:
    """One line naming the unknown ``TURBOJET_*`` variables, or None."""
    bad = unknown_variables(environ)
    if not bad:
        return None
    return (f"unknown environment variable(s) {', '.join(bad)}; known: "
            f"{', '.join(sorted(KNOWN))} and TURBOJET_ECU_<setting>")
