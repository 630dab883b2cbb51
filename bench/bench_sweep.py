"""Sweep throughput: single process vs the local pool vs Ray on this machine, side by side.

    .venv/bin/python bench/bench_sweep.py [--rounds R] [--points-per-worker K] [--duration S] [--json] [--quiet]

Goals (issue 13): the local pool runs at least 0.85 x cores x the single-process rate, Ray
on the local machine at least 0.75 x; the per-task overhead of each executor is quoted (a
task that returns its argument); the real-time factor of one lockstep run (simulated
seconds per wall second) and where its time goes (cProfile, shares of the total).
Each round times the same points on one process, the local pool, Ray, and one process again
(the reference is that round's mean single rate, so a change of load on this shared machine
shows up as a spread between rounds, not as a ratio); the ratios quoted are the rounds' medians.
Every executor is warmed up first (workers forked or started, modules imported), so the
rates are steady-state; start-up times are printed apart.  Exits 1 when a goal is missed.
A batched (vectorised) runner is not built: this bench says so and times the scalar one.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import statistics
import sys
import time
from typing import Any

from hil.errors import HilError
from hil.studies.executors import LocalPool, RayExecutor, SerialExecutor, default_workers
from hil.studies.sweep import make_points, parse_spec, run_point

GOAL_LOCAL = 0.85
GOAL_RAY = 0.75


def echo(args: argparse.Namespace, line: str) -> None:
    if not (args.quiet or args.json):
        print(line, flush=True)


def points(n: int, duration_s: float, seed: int) -> list[Any]:
    """n AFWNC points, Latin-hypercube initial angles in +-0.5 rad: the same work per task."""
    doc = {"name": "bench", "scenario": "part-a", "set": [f"duration_s={duration_s!r}"], "cases": [0],
           "samples": n, "seed": seed, "axes": {"x0[0]": {"lhs": [-0.5, 0.5]}}}
    return make_points(parse_spec(doc))


def rate(executor: Any, tasks: list[Any]) -> float:
    """Runs per second of executor over tasks (wall from first submit to last row)."""
    t0 = time.perf_counter()
    n = sum(1 for _ in executor.imap(run_point, tasks))
    return n / (time.perf_counter() - t0)


def identity(x: int) -> int:
    return x


def overhead_us(executor: Any, n: int) -> float:
    """Microseconds of a worker that a task costs beyond its work: a no-op task's wall time
    times the workers, with every worker kept busy."""
    items = list(range(n))
    t0 = time.perf_counter()
    for _ in executor.imap(identity, items):
        pass
    return (time.perf_counter() - t0) / n * 1e6 * executor.workers   # per task per worker


def profile_run(duration_s: float) -> tuple[float, float, list[tuple[str, float]]]:
    """(real-time factor in wall time, in CPU time, [(part, share of the run's time)]) of one
    AFWNC lockstep run; on a loaded machine the CPU-time factor is the one to compare."""
    from hil.config import load_scenario, make_controller
    from hil.lockstep import run_case

    sc = load_scenario("part-a", [f"duration_s={duration_s!r}"])
    ctl = make_controller(sc)
    t0, c0 = time.perf_counter(), time.process_time()
    run_case(sc, sc.cases[0], ctl)
    rtf = duration_s / (time.perf_counter() - t0)
    rtf_cpu = duration_s / (time.process_time() - c0)
    prof = cProfile.Profile()
    prof.enable()
    run_case(sc, sc.cases[0], ctl)
    prof.disable()
    st = pstats.Stats(prof)
    total = max(v[3] for v in st.stats.values())          # cumulative time of the outermost call
    parts = {"controller step (controller/)": ("controller/", "step"),
             "plant sample (plant_emulator/)": ("plant_emulator/", "sample"),
             "plant advance, RK4 (plant_emulator/)": ("plant_emulator/", "advance"),
             "link: codec quantisation (hil/protocol)": ("hil/protocol", "quantise_"),
             "metrics (hil/metrics.py)": ("hil/metrics.py", "case_metrics")}
    shares = []
    for label, (where, fn) in parts.items():
        cum = sum(v[3] for (file, _, name), v in st.stats.items() if where in file and name.startswith(fn))
        shares.append((label, cum / total))
    shares.append(("the loop itself (arrays, diagnostics list, records)", 1.0 - sum(s for _, s in shares)))
    return rtf, rtf_cpu, shares


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points-per-worker", type=int, default=40, help="points per worker for each rate")
    ap.add_argument("--rounds", type=int, default=3, help="rounds; the ratios quoted are their medians")
    ap.add_argument("--duration", type=float, default=2.0, help="simulated seconds per point (default 2)")
    ap.add_argument("--workers", type=int, default=default_workers(), help="workers (default: all cores)")
    ap.add_argument("--no-ray", action="store_true", help="skip Ray (e.g. when it is not installed)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--quiet", action="store_true", help="only the verdict")
    args = ap.parse_args()
    w = args.workers
    n = w * args.points_per_worker
    out: dict[str, Any] = {"workers": w, "points": n, "duration_s": args.duration}
    missed = []

    tasks = points(n, args.duration, 1)                       # the same work for every executor
    serial = SerialExecutor()
    rate(serial, points(2, args.duration, 99))                # warm: imports, model, caches
    echo(args, f"bench_sweep: {w} workers, the same {n} points of {args.duration:g} s for each, "
               f"{args.rounds} rounds (single, pool, ray, single again in each)")

    t0 = time.perf_counter()
    pool = LocalPool(w)
    rate(pool, points(w, args.duration, 98))                  # warm: workers forked and importing
    out["local_start_s"] = time.perf_counter() - t0
    ray_ex = None
    if not args.no_ray:
        t0 = time.perf_counter()
        try:
            ray_ex = RayExecutor(None, w)
            rate(ray_ex, points(2 * w, args.duration, 97))    # warm: workers started and importing
            out["ray_start_s"] = time.perf_counter() - t0
        except HilError as e:               # not installed, or the local node did not come up
            out["ray_error"] = str(e)
            missed.append("ray (did not start)")
            echo(args, f"  ray (local) did not start: {e}")
    rounds: list[dict[str, float]] = []
    try:
        for k in range(args.rounds):
            r = {"single": rate(serial, tasks), "local": rate(pool, tasks)}
            if ray_ex is not None:
                r["ray"] = rate(ray_ex, tasks)
            r["single_again"] = rate(serial, tasks)
            ref = w * (r["single"] + r["single_again"]) / 2
            r["local_ratio"] = r["local"] / ref
            r["ray_ratio"] = r["ray"] / ref if ray_ex is not None else float("nan")
            rounds.append(r)
            echo(args, f"  round {k + 1}: single {r['single']:.2f} / {r['single_again']:.2f} runs/s, "
                       f"pool {r['local']:.2f} ({r['local_ratio']:.2f} x cores x single)"
                       + (f", ray {r['ray']:.2f} ({r['ray_ratio']:.2f} x)" if ray_ex is not None else ""))
        out["local_overhead_us"] = overhead_us(pool, 200 * w)
        if ray_ex is not None:
            out["ray_overhead_us"] = overhead_us(ray_ex, 100 * w)
    finally:
        pool.close()
        if ray_ex is not None:
            ray_ex.close()
    out["rounds"] = rounds
    out["local_ratio"] = statistics.median(r["local_ratio"] for r in rounds)
    echo(args, f"  local pool: start {out['local_start_s']:.2f} s, per-task overhead {out['local_overhead_us']:.0f} us")
    verdict = [f"local pool {out['local_ratio']:.2f} x cores x single (median of {len(rounds)}; goal >= {GOAL_LOCAL})"]
    if out["local_ratio"] < GOAL_LOCAL:
        missed.append("local")
    if ray_ex is not None:
        out["ray_ratio"] = statistics.median(r["ray_ratio"] for r in rounds)
        echo(args, f"  ray (local): start {out['ray_start_s']:.2f} s, per-task overhead {out['ray_overhead_us']:.0f} us")
        verdict.append(f"ray {out['ray_ratio']:.2f} x (goal >= {GOAL_RAY})")
        if out["ray_ratio"] < GOAL_RAY:
            missed.append("ray")

    rtf, rtf_cpu, shares = profile_run(max(args.duration, 10.0))
    out["lockstep_rtf"] = rtf
    out["lockstep_rtf_cpu"] = rtf_cpu
    out["lockstep_time_shares"] = dict(shares)
    out["batched_runner"] = "not built"
    echo(args, f"  one lockstep run (AFWNC, {max(args.duration, 10.0):g} s): real-time factor {rtf:.1f} "
               f"(simulated s per wall s; {rtf_cpu:.1f} per CPU s); where its time goes (cProfile):")
    for label, s in shares:
        echo(args, f"    {s:6.1%}  {label}")
    echo(args, "  batched (vectorised) runner: not built; every rate above is the scalar lockstep runner")
    out["missed"] = missed
    if args.json:
        print(json.dumps(out))
    else:
        print("bench_sweep: " + "; ".join(verdict) + (f"; MISSED: {', '.join(missed)}" if missed else "; goals met"))
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
