"""A bounded bus flood into a live realtime rig over the loopback broker (issue 11): random
frames, sniff-modify-forward, replays and spoofed Ticks. No attacker frame is accepted, the
rejection counts add up, the ECU keeps stepping. (The bulk of the 10^6 frames:
benchmarks/bench_flood.py.)"""

from __future__ import annotations

import json

from turbojet.floodrun import flood_rig


def test_flood_into_a_live_realtime_rig(tmp_path):
    fig = flood_rig(tmp_path / "rig", duration_s=10.0, frames=None, rate=1500.0, seed=11)
    print("\nflood figures:", json.dumps(fig))
    assert fig["rig_rc"] == 0, fig["rig_stderr_tail"]
    assert fig["sent_total"] > 5000 and all(fig["sent"].get(k) for k in
                                            ("random", "modify", "replay", "spoof_tick"))
    assert fig["accepted_spoofed"] == 0  # no forged, modified or random frame accepted
    assert fig["replays_accepted"] == 0  # no genuine frame accepted twice
    assert fig["log_adds_up"], fig["log_frames"]
    rej = fig["log_frames"]["rejected"]
    assert rej["mac"] > 0 and rej["freshness"] > 0 and rej["unknown_id"] > 0 and rej["dlc"] > 0
    ecu = fig["ecu_frames"]
    assert ecu["rx"] == ecu["accepted"] + sum(ecu["rejected"].values())
    assert ecu["rejected"]["mac"] + ecu["rejected"]["freshness"] > 0
    # the ECU kept judging the sets through the flood (a starved or stalled loop sees far
    # fewer): each one stepped, or refused as late because the flood held it up on the broker
    # (issue "Real time under faults" item 1); how many were in time is a timing figure of the
    # host, printed above and measured by benchmarks/bench_flood.py, not judged here
    assert fig["ecu_steps"] + fig["ecu_late_sets"] >= 0.5 * fig["plant_samples"], fig
    assert fig["applied_past_deadline"] == 0  # no command drove an interval past its deadline
    if fig["plant_late_commands"]:  # late commands are a degraded loop, and it says so
        assert fig["plant_fail_safe_ticks"] > 0 or fig["ecu_holds"] > 0, fig
    assert ecu["rejected"]["late"] == 6 * fig["ecu_late_sets"]
    assert fig["ticks_missing_ecu"] <= 0.5 * fig["ticks"], fig
    assert fig["ticks"] <= 10.0 / 0.01 + 1  # rows bounded by the scenario, spoofed Ticks or not
