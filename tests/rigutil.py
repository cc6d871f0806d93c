"""Helpers for tests that drive a live ``turbojet run`` rig as a subprocess."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path


def children(pid: int) -> list[int]:
    """The pids whose parent is ``pid``."""
    out = []
    for p in Path("/proc").glob("[0-9]*"):
        try:
            fields = (p / "stat").read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid:
                out.append(int(p.name))
        except (OSError, ValueError, IndexError):
            continue
    return out


def cmdline(pid: int) -> str:
    try:
        return (Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")).decode()
    except OSError:
        return ""


def rig_process(rig: subprocess.Popen, out: Path, module: str = "ecu",
                timeout: float = 120.0) -> int:
    """The pid of the rig's ``python -m module`` process (``ecu`` or ``plant_sim``) once its
    plant has started (the rig must not end before; the test fails with the rig's output if
    it does)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert rig.poll() is None, rig.communicate()
        if (out / "plant.log").exists() and '"started"' in (out / "plant.log").read_text():
            pid = next((p for p in children(rig.pid) if f" -m {module} " in cmdline(p)), None)
            if pid is not None:
                return pid
        time.sleep(0.1)
    raise AssertionError(f"no {module} process of the rig writing {out} within {timeout} s")


def run_killing(argv: list[str], out: Path, after_s: float, cwd: Path, module: str = "ecu",
                timeout: float = 300.0) -> tuple[int, str, str]:
    """Run ``argv`` (a ``turbojet run`` writing ``out``), SIGKILL its ``module`` process
    (``ecu`` or ``plant_sim``) ``after_s`` s after the plant started, wait for the rig;
    (exit code, stdout, stderr)."""
    import os
    import signal

    rig = subprocess.Popen(argv, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    try:
        pid = rig_process(rig, out, module, timeout=180.0)
        time.sleep(after_s)
        os.kill(pid, signal.SIGKILL)
        stdout, stderr = rig.communicate(timeout=timeout)
    finally:
        if rig.poll() is None:
            rig.kill()
            rig.wait()
    return rig.returncode, stdout, stderr
