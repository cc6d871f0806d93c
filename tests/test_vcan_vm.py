"""Payloads that need a real SocketCAN bus (vcan0).

Where the bus comes from, in order:
  1. the host itself has an up vcan0 (/sys/class/net/vcan0): run natively;
     this is also the case when pytest itself runs inside scripts/vcan-vm;
  2. virtme-ng + qemu + a kernel with vcan are installed: run the payload in a
     throw-away VM through scripts/vcan-vm (about 30 s of boot under TCG);
  3. otherwise skip, naming what is missing -- but FAIL instead when CI=true or
     TURBOJET_REQUIRE_VCAN=1, since CI installs the tools (scripts/install-vm-deps).

Adding a payload = one test function that calls run_on_vcan(tmp_path, argv,
timeout) and asserts on the files the payload wrote into the returned results
folder (exported to the payload as $VCAN_RESULTS), e.g.

    def test_lockstep_rig(tmp_path, vcan_backend):
        run = run_on_vcan(tmp_path, [PY, "-m", "turbojet", "run", "--bus",
                          "socketcan:vcan0", "--mode", "lockstep", "--out",
                          "$VCAN_RESULTS/rig"], timeout=900)
        assert run.rc == 0, run.diagnostics()
        ...

argv runs with the repo root as cwd; argv elements are passed verbatim (no
shell), except that "$VCAN_RESULTS" inside an element is replaced by the
results folder. Use PY (this interpreter, visible at the same path inside the
VM) rather than "python"; the venv's bin/ is first on PATH in both modes, so
console scripts such as `turbojet` resolve too.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

pytestmark = pytest.mark.vcan

REPO = Path(__file__).resolve().parents[1]
VCAN_VM = REPO / "scripts" / "vcan-vm"
PY = sys.executable
CHANNEL = "vcan0"
#: extra seconds on top of a payload's own timeout for booting the VM under TCG
VM_BOOT_ALLOWANCE_S = 180
IFF_UP = 0x1


# --- where is the bus ---------------------------------------------------------


def vcan_required() -> bool:
    return os.environ.get("CI") == "true" or os.environ.get("TURBOJET_REQUIRE_VCAN") == "1"


def native_vcan_up(channel: str = CHANNEL) -> bool:
    flags = Path("/sys/class/net") / channel / "flags"
    try:
        return bool(int(flags.read_text().strip(), 16) & IFF_UP)
    except (OSError, ValueError):
        return False


def _venv_dir() -> Path:
    """The venv this pytest runs in (handed to scripts/vcan-vm as $VENV)."""
    if sys.prefix != sys.base_prefix:
        return Path(sys.prefix)
    return REPO / ".venv"


def vm_missing() -> list[str]:
    """What scripts/vcan-vm would need but is not there, as 'thing (package)'."""
    missing = []
    if shutil.which("qemu-system-x86_64") is None:
        missing.append("qemu-system-x86_64 (apt: qemu-system-x86)")
    kernels = sorted(glob.glob("/boot/vmlinuz-*"))
    if not kernels:
        missing.append("/boot/vmlinuz-* (apt: linux-image-amd64)")
    else:
        # scripts/vcan-vm picks the newest by version; any with vcan will do here
        if not any(
            glob.glob(f"/lib/modules/{k.split('vmlinuz-', 1)[1]}/kernel/drivers/net/can/vcan.ko*")
            for k in kernels
        ):
            missing.append("vcan.ko for the /boot kernel (apt: linux-image-amd64)")
    if shutil.which("busybox") is None and not Path("/bin/busybox").exists():
        missing.append("busybox (apt: busybox-static)")
    if not (_venv_dir() / "bin" / "vng").exists() and shutil.which("vng") is None:
        missing.append("vng (pip: virtme-ng)")
    if not os.access(VCAN_VM, os.X_OK):
        missing.append(f"{VCAN_VM.relative_to(REPO)} (not executable)")
    return missing


def vm_tools_or_skip() -> None:
    missing = vm_missing()
    if missing:
        msg = "cannot boot the vcan VM, missing: " + ", ".join(missing)
        msg += "; run scripts/install-vm-deps"
        if vcan_required():
            pytest.fail(msg + " (required: CI=true or TURBOJET_REQUIRE_VCAN=1)", pytrace=False)
        pytest.skip(msg)


@pytest.fixture(scope="session")
def vcan_backend() -> str:
    """'native' when this host has an up vcan0, else 'vm' (or skip/fail)."""
    if native_vcan_up():
        return "native"
    missing = vm_missing()
    if not missing:
        return "vm"
    msg = (
        f"no up {CHANNEL} on this host (kernel without CAN?) and cannot boot the vcan VM, "
        f"missing: {', '.join(missing)}; run scripts/install-vm-deps"
    )
    if vcan_required():
        pytest.fail(msg + " (required: CI=true or TURBOJET_REQUIRE_VCAN=1)", pytrace=False)
    pytest.skip(msg)


# --- running a payload on the bus -------------------------------------------------


@dataclass
class VcanRun:
    rc: int
    results: Path
    mode: str  # "native" or "vm"
    wall_s: float
    timing: dict = field(default_factory=dict)  # scripts/vcan-vm's vm-timing.json

    def log(self) -> str:
        p = self.results / "guest.log"
        return p.read_text(errors="replace") if p.exists() else ""

    def diagnostics(self, lines: int = 60) -> str:
        out = [f"mode={self.mode} rc={self.rc} wall={self.wall_s:.1f}s timing={self.timing}"]
        for name in ("guest.log", "console.log", "vcan-vm.stderr"):
            p = self.results / name
            if p.exists():
                tail = p.read_text(errors="replace").splitlines()[-lines:]
                out.append(f"--- {name} (last {len(tail)} lines) ---")
                out.extend(tail)
        return "\n".join(out)

    # tuple-like, for `rc, results = run_on_vcan(...)`
    def __iter__(self):
        return iter((self.rc, self.results))


def run_on_vcan(
    tmp_path: Path, argv: list[str], timeout: float, env: dict[str, str] | None = None
) -> VcanRun:
    """Run argv on a host with vcan0 up (natively or in the VM).

    Returns a VcanRun (also unpacks as (rc, results_dir)). The payload writes its
    output into results_dir, which it finds as $VCAN_RESULTS. `timeout` is for
    the payload itself; the VM boot gets VM_BOOT_ALLOWANCE_S on top.
    """
    results = tmp_path / "vcan-results"
    results.mkdir(parents=True, exist_ok=True)
    argv = [a.replace("$VCAN_RESULTS", str(results)) for a in argv]
    env = dict(env or {})
    t0 = time.monotonic()

    if native_vcan_up():
        full_env = dict(os.environ)
        full_env.update(
            VCAN_RESULTS=str(results),
            TURBOJET_BUS=f"socketcan:{CHANNEL}",
            PYTHONDONTWRITEBYTECODE="1",
            PATH=f"{Path(PY).parent}{os.pathsep}{os.environ.get('PATH', '')}",
        )
        full_env.update(env)
        with open(results / "guest.log", "wb") as log:
            try:
                rc = subprocess.run(
                    argv,
                    cwd=REPO,
                    env=full_env,
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    timeout=timeout,
                    check=False,
                ).returncode
            except subprocess.TimeoutExpired:
                rc = 124
        (results / "rc").write_text(f"{rc}\n")
        return VcanRun(rc, results, "native", time.monotonic() - t0)

    vm_tools_or_skip()
    cmd = [
        str(VCAN_VM),
        "--rwdir",
        str(results),
        "--quiet",
        "--timeout",
        str(int(timeout + VM_BOOT_ALLOWANCE_S)),
    ]
    for k, v in env.items():
        cmd += ["-e", f"{k}={v}"]
    cmd += ["--", *argv]
    with open(results / "vcan-vm.stderr", "wb") as err:
        try:
            rc = subprocess.run(
                cmd,
                cwd=REPO,
                env={**os.environ, "VENV": str(_venv_dir())},
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=err,
                timeout=timeout + VM_BOOT_ALLOWANCE_S + 60,
                check=False,
            ).returncode
        except subprocess.TimeoutExpired:
            rc = 124
    timing_file = results / "vm-timing.json"
    timing = json.loads(timing_file.read_text()) if timing_file.exists() else {}
    return VcanRun(rc, results, "vm", time.monotonic() - t0, timing)


# --- payloads ------------------------------------------------------------------------


def test_socketcan_round_trip(tmp_path, vcan_backend, record_property):
    """Two python-can socketcan buses on vcan0: 100 frames out, 100 in, in order."""
    run = run_on_vcan(
        tmp_path,
        [
            PY,
            "tests/vcan_payload_smoke.py",
            "--channel",
            CHANNEL,
            "--count",
            "100",
            "--out",
            "$VCAN_RESULTS/smoke.json",
        ],
        timeout=240,
    )
    record_property("vcan_mode", run.mode)
    record_property("vcan_timing", run.timing)
    report_file = run.results / "smoke.json"
    assert report_file.exists(), "payload wrote no smoke.json\n" + run.diagnostics()
    report = json.loads(report_file.read_text())
    assert "error" not in report, run.diagnostics()
    assert run.rc == 0, run.diagnostics()
    assert report["received"] == 100, report
    assert report["in_order"] is True, report
    assert report["first_mismatch"] is None, report
    assert report["tx_saw_own"] is False, report
    assert report["timestamps_monotonic"] is True, report
    if report["candump"] is not None:  # can-utils installed where the payload ran
        assert report["candump"]["frames"] == 100, report
    assert report["channel"] == CHANNEL
    if run.mode == "vm":
        assert report["in_vm"] is True
        assert report["turbojet_bus"] == f"socketcan:{CHANNEL}"
        assert run.timing.get("rc") == 0, run.timing


# --- scripts/vcan-vm itself -----------------------------------------------------------


def test_vcan_vm_timeout_kills_the_vm(tmp_path):
    """--timeout during boot: exit 124 with a clear message, and no qemu left behind."""
    if native_vcan_up():
        pytest.skip("host has vcan0; the VM is not used here")
    vm_tools_or_skip()
    results = tmp_path / "timeout-results"
    proc = subprocess.run(
        [str(VCAN_VM), "--rwdir", str(results), "--timeout", "4", "-q", "--", "true"],
        cwd=REPO,
        env={**os.environ, "VENV": str(_venv_dir())},
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 124, proc.stderr
    assert "timed out" in proc.stderr
    assert not (results / "rc").exists()
    time.sleep(1)
    leftovers = []
    for cmdline in glob.glob("/proc/[0-9]*/cmdline"):
        try:
            text = Path(cmdline).read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if str(results) in text:
            leftovers.append(text[:200])
    assert not leftovers, leftovers


def _path_without_qemu(tmp_path: Path) -> str:
    """A PATH with just the tools vcan-vm needs to get to its qemu check."""
    bindir = tmp_path / "bin"
    bindir.mkdir()
    for tool in ("bash", "dirname", "sed"):
        os.symlink(shutil.which(tool), bindir / tool)
    return str(bindir)


def test_vcan_vm_names_missing_package(tmp_path):
    proc = subprocess.run(
        [shutil.which("bash"), str(VCAN_VM), "--rwdir", str(tmp_path / "r"), "--", "true"],
        env={"PATH": _path_without_qemu(tmp_path), "VENV": str(tmp_path / "novenv")},
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert proc.returncode == 3, proc.stderr
    assert "qemu-system-x86" in proc.stderr
    assert "scripts/install-vm-deps" in proc.stderr


@pytest.mark.parametrize(
    "args, needle",
    [
        ([], "no COMMAND"),
        (["--timeout", "soon", "--", "true"], "whole seconds"),
        (["--bogus", "--", "true"], "unexpected argument"),
        (["-e", "1X=2", "--", "true"], "NAME=VALUE"),
    ],
)
def test_vcan_vm_usage_errors(args, needle):
    proc = subprocess.run(
        [str(VCAN_VM), *args], capture_output=True, text=True, timeout=30, check=False
    )
    assert proc.returncode == 2, proc.stderr
    assert needle in proc.stderr


VCAN_RIG_SCENARIO = """\
name = "vcan-short"
description = "vcan0 rig payload: actuator loss inside 3 s"
duration_s = 3.0
seed = 5

[reference]
rpm = [[0.0, 27000.0], [0.5, 28000.0]]

[[faults]]
target = "actuator"
kind = "loss"
onset_s = 1.5
magnitude = 0.5
"""


def test_lockstep_rig_on_vcan0(tmp_path, vcan_backend, record_property):
    """`turbojet run --bus socketcan:vcan0 --mode lockstep` on a real SocketCAN bus gives the
    metrics of an offline `turbojet simulate` of the same scenario on the host."""
    results = tmp_path / "vcan-results"
    results.mkdir(parents=True, exist_ok=True)
    scenario = results / "vcan-short.toml"  # in the shared folder: visible inside the VM
    scenario.write_text(VCAN_RIG_SCENARIO)
    run = run_on_vcan(
        tmp_path,
        [PY, "-m", "turbojet", "run", "--bus", f"socketcan:{CHANNEL}", "--mode", "lockstep",
         "--scenario", str(scenario), "--out", "$VCAN_RESULTS/run"],
        timeout=900,
    )
    record_property("vcan_mode", run.mode)
    record_property("vcan_timing", run.timing)
    metrics_file = run.results / "run" / "metrics.json"
    assert run.rc == 0, run.diagnostics()
    assert metrics_file.exists(), run.diagnostics()
    rig = json.loads(metrics_file.read_text())

    from turbojet.cli import main as turbojet_main

    assert turbojet_main(["simulate", "--scenario", str(scenario), "--out",
                          str(tmp_path / "sim")]) == 0
    sim = json.loads((tmp_path / "sim" / "metrics.json").read_text())
    assert rig["faults"] == sim["faults"], run.diagnostics()
    assert rig["false_alarms"] == sim["false_alarms"]
    assert rig["tracking"] == sim["tracking"]
    assert rig["ticks"] == sim["ticks"] == 300
    assert rig["frames"]["crc_errors"] == rig["frames"]["counter_errors"] == 0
    assert rig["frames"]["ticks_missing_ecu"] == 0
    log_lines = (run.results / "run" / "bus.log").read_text().splitlines()
    assert log_lines and all(f" {CHANNEL} " in ln for ln in log_lines[:50])
