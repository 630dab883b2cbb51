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
import os
import statistics
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
GOAL_RATIO = 2.0
TIMEOUT_NS = 10_000_000_000   # lockstep timeouts: this measures wall time, not the timeout policy


def lockstep_wall(kind: str, steps: int) -> float:
    """Wall time of one lockstep run of ``steps`` cycles, actuator ``kind``, over the virtual bus."""
    from hil.config import load_scenario, make_controller
    from hil.drives import SafetyParams, controller_drive
    from hil.nodes import controller as cn
    from hil.nodes import plant as pn
    from hil.nodes.common import RunMode
    from hil.signals import StopFlag
    from hil.transport import BusSpec, open_bus
    from plant_emulator.emulation import Emulation

    sc = load_scenario("part-a", [f"actuator.kind={kind!r}"])
    period_ns = round(sc.period_s * 1e9)
    x0 = (sc.cases[0].x0[0], sc.cases[0].x0[1])
    ch = f"bench-odrive-{os.getpid()}-{time.monotonic_ns()}"
    eb, cb = open_bus(BusSpec("virtual", ch)), open_bus(BusSpec("virtual", ch))
    stop = StopFlag()
    ep = pn.EmulatorParams(RunMode.LOCKSTEP, period_ns, steps, SafetyParams(TIMEOUT_NS),
                           actuator=sc.actuator)
    th = threading.Thread(target=lambda: pn.run_lockstep(
        eb, Emulation(sc.plant, sc.sensor, sc.period_s), x0, ep, stop=stop))
    controller = make_controller(sc)
    drive = controller_drive(sc.actuator, sc.period_s, 100, sensor=sc.sensor, lockstep=True)
    t0 = time.perf_counter()
    th.start()
    run = cn.run_lockstep(cb, controller, cn.ControllerParams(
        RunMode.LOCKSTEP, sc.period_s, steps, TIMEOUT_NS), drive=drive)
    wall = time.perf_counter() - t0
    stop.set("end")
    th.join()
    eb.close()
    cb.close()
    if run.exit_code or len(run.u) != steps:
        raise SystemExit(f"{kind} lockstep run failed: {run.reason}")
    return wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="plant time per run (default 20)")
    ap.add_argument("--rounds", type=int, default=1, help="alternating rounds (default 1)")
    a = ap.parse_args()
    steps = round(a.seconds / 1e-3)
    walls: dict[str, list[float]] = {"odrive": [], "bench": []}
    for _ in range(a.rounds):
        for kind in walls:
            walls[kind].append(lockstep_wall(kind, steps))
    od, be = statistics.median(walls["odrive"]), statistics.median(walls["bench"])
    ratio = od / be
    print(f"lockstep Part A, {a.seconds:g} s of plant time, virtual bus, {a.rounds} round(s):")
    print(f"  odrive {od:.2f} s, bench {be:.2f} s (medians); {steps / od:.0f} vs {steps / be:.0f} cycles/s")
    ok = ratio <= GOAL_RATIO
    print(f"  ratio odrive / bench: {ratio:.3g} (goal <= {GOAL_RATIO:g}) {'met' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
