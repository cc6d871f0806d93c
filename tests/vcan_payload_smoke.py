"""SocketCAN smoke payload: run ON a host (or VM) that has an up vcan0.

    python tests/vcan_payload_smoke.py [--channel vcan0] [--count 100] [--out FILE]

Opens two python-can bus objects on the same socketcan channel, sends COUNT
frames from one and receives them on the other, checks they all arrive in
order with the right payload, and (when can-utils' candump is on PATH) that
`candump -L` sees them too. Writes a JSON report to --out (default
$VCAN_RESULTS/smoke.json) and exits 0 only if everything matched.

Not collected by pytest (no test_ prefix): tests/test_vcan_vm.py runs it,
natively or through scripts/vcan-vm.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can

BASE_ID = 0x100
PROBE_ID = 0x7FF


def frame(i: int) -> can.Message:
    return can.Message(
        arbitration_id=BASE_ID + (i % 0x100),
        data=i.to_bytes(4, "big") + bytes([0xA5, 0x5A, i & 0xFF, (~i) & 0xFF]),
        is_extended_id=False,
    )


def start_candump(channel: str, tx: can.BusABC) -> tuple[subprocess.Popen | None, Path | None]:
    """Start `candump -L` and wait until it demonstrably receives (probe frames)."""
    exe = shutil.which("candump")
    if exe is None:
        return None, None
    log = Path(tempfile.mkstemp(prefix="candump-", suffix=".log")[1])
    proc = subprocess.Popen([exe, "-L", channel], stdout=log.open("w"), stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 20.0  # TCG guests are slow to exec
    while time.monotonic() < deadline:
        tx.send(can.Message(arbitration_id=PROBE_ID, data=b"\x00", is_extended_id=False))
        time.sleep(0.1)
        if f" {PROBE_ID:03X}#".encode() in log.read_bytes():
            return proc, log
        if proc.poll() is not None:
            break
    proc.kill()
    proc.wait()
    return None, log


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--count", type=int, default=100)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--recv-timeout", type=float, default=5.0)
    args = ap.parse_args(argv)

    out = args.out
    if out is None:
        results = os.environ.get("VCAN_RESULTS")
        if not results:
            ap.error("--out not given and $VCAN_RESULTS is not set")
        out = Path(results) / "smoke.json"

    report: dict = {
        "channel": args.channel,
        "interface": "socketcan",
        "count": args.count,
        "kernel": platform.release(),
        "python": platform.python_version(),
        "python_can": can.__version__,
        "in_vm": os.environ.get("TURBOJET_IN_VM") == "1",
        "turbojet_bus": os.environ.get("TURBOJET_BUS"),
    }
    t0 = time.perf_counter()
    ok = False
    try:
        with (
            can.Bus(interface="socketcan", channel=args.channel) as tx,
            can.Bus(interface="socketcan", channel=args.channel) as rx,
        ):
            dump, dump_log = start_candump(args.channel, tx)
            report["candump"] = None if dump_log is None else {"ready": dump is not None}
            # Drop the candump probes that rx queued meanwhile.
            while rx.recv(timeout=0.0) is not None:
                pass

            sent = [frame(i) for i in range(args.count)]
            t_send = time.perf_counter()
            for msg in sent:
                tx.send(msg)
            received: list[can.Message] = []
            while len(received) < args.count:
                msg = rx.recv(timeout=args.recv_timeout)
                if msg is None:
                    break
                if msg.arbitration_id == PROBE_ID:
                    continue
                received.append(msg)
            report["round_trip_s"] = round(time.perf_counter() - t_send, 4)
            # tx must not see its own frames (receive_own_messages defaults to False).
            report["tx_saw_own"] = tx.recv(timeout=0.05) is not None

            mismatches = [
                i
                for i, (a, b) in enumerate(zip(sent, received))
                if a.arbitration_id != b.arbitration_id or bytes(a.data) != bytes(b.data)
            ]
            report["received"] = len(received)
            report["in_order"] = not mismatches and len(received) == args.count
            report["first_mismatch"] = mismatches[0] if mismatches else None
            report["timestamps_monotonic"] = all(
                b.timestamp >= a.timestamp for a, b in itertools.pairwise(received)
            )

            if dump is not None:
                time.sleep(0.3)
                dump.terminate()
                dump.wait(timeout=10)
                lines = [
                    ln
                    for ln in dump_log.read_text().splitlines()
                    if ln.strip() and f" {PROBE_ID:03X}#" not in ln
                ]
                report["candump"].update(frames=len(lines), sample=lines[:2])
            if dump_log is not None:
                dump_log.unlink(missing_ok=True)

        candump_ok = report["candump"] is None or report["candump"].get("frames") == args.count
        ok = report["in_order"] and not report["tx_saw_own"] and candump_ok
    except Exception as exc:  # noqa: BLE001 -- report it: the JSON is what the test reads
        report["error"] = f"{type(exc).__name__}: {exc}"
    report["elapsed_s"] = round(time.perf_counter() - t0, 3)
    report["ok"] = bool(ok)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    tmp.replace(out)
    print(json.dumps(report))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
