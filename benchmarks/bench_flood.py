"""Bus flood into a live realtime rig over the loopback broker (issue 11): prints figures.

    .venv/bin/python benchmarks/bench_flood.py                 # 10^6 frames at 5000/s (~5 min)
    .venv/bin/python benchmarks/bench_flood.py --frames 100000 --rate 4000

Random IDs, lengths and bytes, sniff-modify-forward (payload changed, CRC fixed; counter + 1),
replays of genuine frames up to 1 s old, spoofed Ticks. Reports what was sent, what the ECU,
the plant and the log decoder rejected (and why), whether any attacker frame was accepted
(must be 0), and the ECU's rate (steps vs plant samples). Timing is printed, never judged.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from turbojet.floodrun import flood_rig


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=1_000_000)
    p.add_argument("--rate", type=float, default=5000.0, help="attacker frames per second")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="bench-flood-"))
    out.mkdir(parents=True, exist_ok=True)
    duration = round(a.frames / a.rate * 1.3 + 10.0)  # room for a slower broker
    scenario = out / "flood-long.toml"  # the shipped scenarios last 30 s
    scenario.write_text(f'name = "flood-long"\ndescription = "nominal, long: bench_flood.py"\n'
                        f"duration_s = {duration}.0\nseed = 1\n[reference]\n"
                        f"rpm = [[0.0, 27000.0], [5.0, 28000.0]]\n")
    fig = flood_rig(out / "rig", duration_s=duration, frames=a.frames, rate=a.rate, seed=a.seed,
                    scenario=str(scenario), timeout=duration + 600)
    print(json.dumps(fig, indent=2))
    return 0 if fig["accepted_spoofed"] == 0 and fig["replays_accepted"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
