"""Packaging as the ecosystem expects: the lint is clean, the metadata complete, the tested
versions pinned and inside the ranges the code declares."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())


def _name(req: str) -> str:
    return re.split(r"[<>=!~ \[;]", req, maxsplit=1)[0].lower().replace("_", "-")


def test_ruff_check_is_clean():
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", str(REPO)], cwd=REPO,
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]


def test_metadata_states_licence_classifiers_and_urls():
    p = PYPROJECT["project"]
    assert p["license"] and p["classifiers"] and p["urls"]
    assert any(c.startswith("License ::") for c in p["classifiers"])
    assert p["requires-python"].startswith(">=3.11")


@pytest.mark.parametrize("req", [*PYPROJECT["project"]["dependencies"],
                                 *(r for extra in PYPROJECT["project"]["optional-dependencies"]
                                   .values() for r in extra)])
def test_every_dependency_is_bounded_and_pinned_in_constraints(req):
    from packaging.requirements import Requirement
    from packaging.version import Version

    r = Requirement(req)
    assert any(s.operator in ("<", "<=", "==", "~=") for s in r.specifier), \
        f"{req}: no upper bound"
    pins = {}
    for line in (REPO / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            n, v = line.split("==")
            pins[_name(n)] = Version(v)
    assert _name(req) in pins, f"{req} is not pinned in constraints.txt"
    assert r.specifier.contains(pins[_name(req)]), f"constraints.txt pins {req} outside its range"
