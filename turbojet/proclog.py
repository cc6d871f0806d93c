"""Reading the processes' structlog JSON logs (``ecu.log``, ``plant.log`` of a rig run)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

__all__ = ["events", "last_event"]


def events(path: Path) -> list[dict[str, Any]]:
    """Every JSON event line of ``path`` (other lines and a missing file: none)."""
    out = []
    if not path.is_file():
        return out
    for ln in path.read_text(errors="replace").splitlines():
        if ln.startswith("{"):
            try:
                out.append(json.loads(ln))
            except ValueError:
                pass
    return out


def last_event(path: Path, name: str) -> dict[str, Any]:
    """The last event called ``name`` in ``path`` ({} if there is none)."""
    return next((e for e in reversed(events(path)) if e.get("event") == name), {})
