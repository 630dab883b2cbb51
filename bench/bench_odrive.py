"""ODrive CANSimple beside the bench profile, measured side by side in one run.

Run: .venv/bin/python bench/bench_odrive.py [--seconds 20] [--rounds 1]

Lockstep Part A (--seconds of plant time) over python-can's virtual bus, the emulated ODrive
(hil.nodes.plant.run_lockstep with the odrive DriveEmulator) and the controller node in two
threads of one process; the wall time of the odrive profile against the bench profile, the two
runs alternating in each round (goal: at most 2x). Prints medians and the ratio; a missed goal
is said so and the script exits 1. Not measured here: 1 kHz real time over vcan.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
import bench_cia402 as shared  # noqa: E402  (the lockstep pair on the virtual bus, any actuator)

GOAL_RATIO = 2.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="plant time per run (default 20)")
    ap.add_argument("--rounds", type=int, default=1, help="alternating rounds (default 1)")
    a = ap.parse_args()
    steps = round(a.seconds / 1e-3)
    walls: dict[str, list[float]] = {"odrive": [], "bench": []}
    for _ in range(a.rounds):
        for kind in walls:
            walls[kind].append(shared._lockstep_wall(kind, steps))
    od, be = statistics.median(walls["odrive"]), statistics.median(walls["bench"])
    ratio = od / be
    print(f"lockstep Part A, {a.seconds:g} s of plant time, virtual bus, {a.rounds} round(s):")
    print(f"  odrive {od:.2f} s, bench {be:.2f} s (medians); {steps / od:.0f} vs {steps / be:.0f} cycles/s")
    ok = ratio <= GOAL_RATIO
    print(f"  ratio odrive / bench: {ratio:.3g} (goal <= {GOAL_RATIO:g}) {'met' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
