"""The house reads top-down: turbojet_shared -> {ecu, plant_sim} -> turbojet (the tools).

Every import statement of every module (module level and inside functions) is read with
``ast``; a package may import only the layers below it, and ``ecu`` and ``plant_sim`` never
import each other.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
OURS = ("turbojet_shared", "ecu", "plant_sim", "turbojet")
#: What each top-level package may import of ours (besides itself).
ALLOWED: dict[str, set[str]] = {
    "turbojet_shared": set(),
    "ecu": {"turbojet_shared"},
    "plant_sim": {"turbojet_shared"},
    "turbojet": {"turbojet_shared", "ecu", "plant_sim"},
}


def imported_packages(path: Path) -> set[str]:
    """Top-level packages of ours that ``path`` imports (relative imports stay inside)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found |= {n.split(".")[0] for n in names if n.split(".")[0] in OURS}
    return found


def test_the_checker_sees_lazy_imports(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import numpy\ndef g():\n    from ecu.core import EcuCore\n    import turbojet.cli\n")
    assert imported_packages(f) == {"ecu", "turbojet"}


@pytest.mark.parametrize("package", OURS)
def test_a_package_imports_only_the_layers_below_it(package):
    files = sorted((REPO / package).rglob("*.py"))
    assert files, package
    bad = {}
    for f in files:
        wrong = imported_packages(f) - ALLOWED[package] - {package}
        if wrong:
            bad[str(f.relative_to(REPO))] = sorted(wrong)
    assert not bad, f"{package} imports layers above it or beside it: {bad}"
