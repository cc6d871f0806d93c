"""A live realtime rig under a bus flood, and the check of its log (test and benchmark)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import can

from plant_sim.frames import Applied
from plant_sim.process import CMD_DEADLINE_PERIODS
from turbojet.flood import Attacker
from turbojet.proclog import last_event
from turbojet_shared.bus import open_bus
from turbojet_shared.keys import read_key_file
from turbojet_shared.wire.codec import ECU_STREAMS, Parser
from turbojet_shared.wire.secoc import KeyRing

__all__ = ["flood_rig"]


def flood_rig(out: Path, *, duration_s: float, frames: int | None, rate: float,
              scenario: str = "nominal", seed: int = 0, timeout: float = 900) -> dict[str, Any]:
    """Run ``turbojet run --mode realtime --bus remote`` for ``duration_s`` while an
    :class:`Attacker` floods its broker (``frames`` at ``rate`` per s, or for the run); return
    the figures: what was sent, what each receiver counted, and any attacker frame accepted."""
    cmd = [sys.executable, "-m", "turbojet", "run", "--scenario", scenario, "--mode", "realtime",
           "--bus", "remote", "--duration", repr(duration_s), "--out", str(out)]
    rig = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while True:
            if rig.poll() is not None:
                raise RuntimeError("the rig ended early: " + rig.communicate()[1][-2000:])
            if time.monotonic() > deadline:
                raise RuntimeError("the rig did not start the plant")
            plant_log = out / "plant.log"
            if plant_log.exists() and '"started"' in plant_log.read_text(errors="replace"):
                break
            time.sleep(0.1)
        spec = json.loads((out / "ecu-settings.json").read_text())["bus"]
        bus, cleanup = open_bus(spec)
        try:
            time.sleep(0.3)
            attacker = Attacker(bus, rate=rate, seed=seed)
            t0 = time.monotonic()
            attacker.run(duration_s=None if frames else duration_s - 1.0, frames=frames)
            flood_s = time.monotonic() - t0
        finally:
            cleanup()
        _stdout, stderr = rig.communicate(timeout=timeout)
    finally:
        if rig.poll() is None:
            rig.kill()
    keys = KeyRing(read_key_file(out / "secoc.key"), read_key_file(out / "drill.key"))
    parser = Parser(keys=keys, max_rejections=0, streams=ECU_STREAMS, window_us=None)  # a log
    accepted_spoofed = 0
    accepted_twice: Counter = Counter()
    past_deadline = 0  # intervals a command drove although it answered a sample too old
    for msg in can.LogReader(str(out / "bus.log")):
        f = parser.update(msg, msg.timestamp)
        if f is None:
            continue
        if f.name == "PLANT_APPLIED" and int(f.signals["Source"]) in (Applied.COMMAND,
                                                                       Applied.LATE):
            past_deadline += int(f.signals["CmdAge"]) > CMD_DEADLINE_PERIODS
        key = (msg.arbitration_id, bytes(msg.data))
        if key in attacker.sent_bytes:
            accepted_spoofed += 1
        accepted_twice[key] += 1
    replays_accepted = sum(1 for k, n in accepted_twice.items() if n > 1)
    metrics = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() \
        else {}
    ecu_stop = last_event(out / "ecu.log", "stopped")
    plant_stop = last_event(out / "plant.log", "stopped")
    fr = metrics.get("frames", {})
    return {
        "rig_rc": rig.returncode,
        "rig_stderr_tail": stderr[-600:],
        "flood_s": round(flood_s, 2),
        "sent": dict(attacker.stats.sent),
        "sent_total": attacker.stats.total,
        "send_errors": attacker.stats.send_errors,
        "accepted_spoofed": accepted_spoofed,
        "replays_accepted": replays_accepted,
        "log_frames": fr,
        "log_adds_up": bool(fr) and fr["rx"] == fr["accepted"] + sum(fr["rejected"].values()),
        "ecu_frames": ecu_stop.get("frames"),
        "ecu_steps": ecu_stop.get("steps"),
        "ecu_holds": ecu_stop.get("holds"),
        "ecu_late_sets": ecu_stop.get("late_sets"),
        "plant_samples": plant_stop.get("samples"),
        "plant_late_commands": plant_stop.get("late_commands"),
        "plant_cmd_age_max_periods": plant_stop.get("cmd_age_max_periods"),
        "applied_past_deadline": past_deadline,
        "plant_frames": plant_stop.get("frames"),
        "plant_fail_safe_ticks": plant_stop.get("fail_safe_ticks"),
        "ticks": metrics.get("ticks"),
        "ticks_missing_ecu": fr.get("ticks_missing_ecu"),
        "timing": {k: metrics.get("timing", {}).get(k) for k in ("lateness_us", "overruns")},
    }
