"""The default fault campaign in lockstep vs the same number of fault-free runs, side by side.

    .venv/bin/python bench/bench_campaign.py [--jobs N] [--rounds R]

Goal (issue 12): the campaign (every case with its faults, its fault-free references, one
MCAP per case, the report) takes at most 3x the time of as many fault-free runs as it has
cases (the same cases with their faults removed, no logs). Each round runs the fault-free
set, then the campaign, in the same pool size, so both see the same load; the ratio of the
medians is the figure. Prints one status line per run and exits 1 when the goal is missed.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hil.studies.campaign import load_campaign, results_doc, run_campaign, run_one, write_report  # noqa: E402

GOAL_RATIO = 3.0


def _free(case):  # one fault-free run, no log
    return run_one(case, None, True).wall_s


def fault_free(cases, jobs: int) -> float:
    t0 = time.perf_counter()
    if jobs <= 1:
        for c in cases:
            _free(c)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            list(pool.map(_free, cases))
    return time.perf_counter() - t0


def campaign_run(camp, jobs: int) -> tuple[float, list[str]]:
    with tempfile.TemporaryDirectory(prefix="bench-campaign-") as tmp:
        t0 = time.perf_counter()
        results, wall = run_campaign(camp, tmp, jobs=jobs)
        write_report(tmp, results_doc(camp, results, wall))
        failed = [f"{r.spec.name}: {r.error or '; '.join(f'{c.name} observed {c.observed}' for c in r.checks if not c.passed)}"
                  for r in results if not r.passed]
        return time.perf_counter() - t0, failed


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2, help="rounds (default: %(default)s)")
    args = ap.parse_args()
    camp = load_campaign("default")
    n = len(camp.cases)
    free, full = [], []
    for r in range(args.rounds):
        free.append(fault_free(camp.cases, args.jobs))
        print(f"round {r + 1}/{args.rounds}: {n} fault-free runs {free[-1]:.1f} s", flush=True)
        t, failed = campaign_run(camp, args.jobs)
        full.append(t)
        print(f"round {r + 1}/{args.rounds}: default campaign ({n} cases, {len(failed)} failed) {t:.1f} s",
              flush=True)
        for f in failed:
            print(f"  failed {f}", flush=True)
    mf, mc = statistics.median(free), statistics.median(full)
    ratio = mc / mf
    print(f"\ndefault campaign, lockstep, {n} cases, --jobs {args.jobs}: median {mc:.1f} s; "
          f"{n} fault-free runs: median {mf:.1f} s; ratio {ratio:.2f} (goal <= {GOAL_RATIO:g}: "
          f"{'met' if ratio <= GOAL_RATIO else 'MISSED'})")
    if ratio > GOAL_RATIO:
        print("GOAL MISSED", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
