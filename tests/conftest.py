import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# Per-user development SecOC keys (turbojet_shared/keys.py) live under $XDG_CONFIG_HOME: give
# the test session its own, shared by every process the tests start, so tests never touch (or
# depend on) the real user's keys.
if "TURBOJET_TEST_KEEP_XDG" not in os.environ:
    os.environ["XDG_CONFIG_HOME"] = tempfile.mkdtemp(prefix="turbojet-test-config-")


import pytest


@pytest.fixture(scope="session")
def uncapped_limits(tmp_path_factory) -> Path:
    """A copy of the shipped limits.toml with the accommodation cap off ([accommodation]
    enabled = false): for tests of what the schedules and the FD do without it."""
    import tomli_w

    from ecu.protection import load_limits
    d = load_limits().model_dump(exclude_none=True)
    d["accommodation"]["enabled"] = False
    path = tmp_path_factory.mktemp("limits") / "limits.toml"
    path.write_bytes(tomli_w.dumps(d).encode())
    return path
