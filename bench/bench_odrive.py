"""ODrive CANSimple beside the bench profile, measured side by side in one run.

Run: .venv/bin/python bench/bench_odrive.py [--seconds 20] [--rounds 1] [--rt-seconds 10]
                                            [--where all|inprocess|vcan]

  inprocess  lockstep Part A (--seconds of plant time) over python-can's virtual bus, the
             emulated ODrive (hil.nodes.plant.run_lockstep with the odrive DriveEmulator) and
             the controller node in two threads of one process (hil.virtual_pair); the wall
             time of the odrive profile against the bench profile, the two runs alternating
             in each round (goal: at most 2x);
  vcan       1 kHz real time for --rt-seconds over SocketCAN vcan0 ('hil emulate' + 'hil
             control', both profiles; the User-Mode-Linux guest when the host has no vcan0):
             overruns (goal: at most 1 %) and wake lateness side by side.
Prints medians and ratios; a missed goal is said so and the script exits 1. The helpers are
bench_cia402.py's.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
import bench_cia402 as shared  # noqa: E402  (the lockstep pair, the real-time pair, the goals)

GOAL_RATIO = 2.0


def bench_inprocess(seconds: float, rounds: int) -> None:
    steps = round(seconds / 1e-3)
    walls: dict[str, list[float]] = {"odrive": [], "bench": []}
    for _ in range(rounds):
        for kind in walls:
            walls[kind].append(shared._lockstep_wall(kind, steps))
    od, be = statistics.median(walls["odrive"]), statistics.median(walls["bench"])
    print(f"lockstep Part A, {seconds:g} s of plant time, virtual bus, {rounds} round(s):")
    print(f"  odrive {od:.2f} s, bench {be:.2f} s (medians); {steps / od:.0f} vs {steps / be:.0f} cycles/s")
    shared._goal("lockstep_ratio", od / be, GOAL_RATIO, "odrive / bench lockstep wall time")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="plant time per run (default 20)")
    ap.add_argument("--rounds", type=int, default=1, help="alternating rounds (default 1)")
    ap.add_argument("--rt-seconds", type=float, default=10.0, help="real-time run length")
    ap.add_argument("--where", choices=("all", "inprocess", "vcan"), default="all")
    ap.add_argument("--report-missed", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.where in ("all", "inprocess"):
        bench_inprocess(a.seconds, a.rounds)
    if a.where in ("all", "vcan"):
        shared._in_vcan(a.rt_seconds, "odrive", __file__)
    return shared.finish(a.report_missed)


if __name__ == "__main__":
    raise SystemExit(main())
