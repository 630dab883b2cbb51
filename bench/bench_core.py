"""Core speed: controller step (median, p99) for the paper's structure, and a 20 s lockstep run.

    .venv/bin/python bench/bench_core.py [--repeats N]

Absolute figures differ about 4x between the machines this project runs on, so each is also
given as a ratio to a reference measured side by side in the same run: ``sum(range(1000))``
(pure-Python speed of this machine at this moment), and the 1 ms control period.  The goals
(median step <= 25 us, a 20 s run in <= 1 s) are checked as stated; a miss is printed and
the exit status is 1.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import time

import numpy as np

from controller.model_file import load_model
from hil.config import load_scenario, make_controller
from hil.lockstep import run_case


def step_times(repeats: int, model_name: str) -> np.ndarray:
    sc = load_scenario("part-a")
    ctl = make_controller(sc, load_model(model_name))
    run = run_case(sc, sc.cases[0], ctl, steps=repeats)   # realistic inputs: a real trajectory
    ys = run.y
    state = ctl.initial_state(float(ys[0]))
    out = np.empty(repeats)
    clock = time.perf_counter_ns
    gc.disable()
    for k in range(repeats):
        t0 = clock()
        state, _, _ = ctl.step(state, float(ys[k]), k * 1e-3)
        out[k] = clock() - t0
    gc.enable()
    return out / 1e3


def lockstep_wall(runs: int) -> list[float]:
    sc = load_scenario("part-a")
    ctl = make_controller(sc)
    walls = []
    for _ in range(runs):
        t0 = time.perf_counter()
        run_case(sc, sc.cases[0], ctl)
        walls.append(time.perf_counter() - t0)
    return walls


def reference_us(repeats: int) -> float:
    """Median time of sum(range(1000)) [us]: this machine's pure-Python speed, right now."""
    clock = time.perf_counter_ns
    out = np.empty(repeats)
    r = range(1000)
    gc.disable()
    for k in range(repeats):
        t0 = clock()
        sum(r)
        out[k] = clock() - t0
    gc.enable()
    return float(np.median(out)) / 1e3


STEP_GOAL_US, RUN_GOAL_S = 25.0, 1.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=20000, help="controller steps to time")
    ap.add_argument("--runs", type=int, default=5, help="20 s lockstep runs to time")
    args = ap.parse_args()
    ref = reference_us(max(1000, args.repeats // 4))
    print(f"reference: sum(range(1000)) median {ref:.2f} us on this machine now")
    ok = True
    medians = {}
    for name, what in (("paper-structure", "paper structure, f: 5 rules/8 wavelets, g: 5/5"),
                       ("default", "shipped trained model, f: 4/4, g: 3/9")):
        us = step_times(args.repeats, name)
        med = float(np.median(us))
        medians[name] = med
        met = med <= STEP_GOAL_US
        ok &= met
        print(f"AFWNC step, {what}, {len(us)} steps:")
        print(f"  median {med:.2f} us   p99 {np.percentile(us, 99):.2f} us   max {us.max():.1f} us"
              f"   = {med / ref:.2f} x reference, {100 * med / 1000:.1f} % of the 1 ms period"
              f"   (goal: median <= {STEP_GOAL_US:g} us: {'met' if met else 'MISSED'})")
    print(f"  ratio shipped / paper structure: {medians['default'] / medians['paper-structure']:.2f}")
    walls = lockstep_wall(args.runs)
    med = statistics.median(walls)
    met = med <= RUN_GOAL_S
    ok &= met
    print(f"20 s lockstep run at 1 kHz (20000 cycles, plant RK4 + codec), {len(walls)} runs:")
    print(f"  median {med:.3f} s   min {min(walls):.3f} s   = {20 / med:.0f} x real time, "
          f"{med / 20000 * 1e6 / medians['default']:.2f} x the step per cycle"
          f"   (goal: <= {RUN_GOAL_S:g} s: {'met' if met else 'MISSED'})")
    if not ok:
        print("bench_core: a goal was MISSED on this machine (see above)")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
