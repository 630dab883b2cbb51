"""Start-up time of the `hil` command line: lazy (what `hil` does) vs eager, side by side.

Run: .venv/bin/python bench/bench_cli.py [--repeats N]

Each sample is a fresh interpreter (`python -m hil ...`, as the `hil` script runs it), the
runs interleaved so that load on the machine hits both alike:
  lazy   `hil --help`, `hil --version`: only the command modules' light top levels are
         imported; numpy, scipy, python-can, cantools, rerun are not
  eager  the same output with every command's options built at start
         (hil.cli.parser() with no command), which imports what each command needs:
         what `hil --help` did before issue 17
Goal (issue 17): lazy <= 0.3x eager for both. Prints medians and ratios; exits 1 when the goal
is missed.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

GOAL_RATIO = 0.3
EAGER = "import sys; from hil.cli import parser; parser().parse_args(sys.argv[1:])"


def once(argv: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=9, help="fresh interpreters per variant (default 9)")
    args = ap.parse_args()
    py = sys.executable
    ok = True
    for flag in ("--help", "--version"):
        lazy_argv = [py, "-m", "hil", flag]
        eager_argv = [py, "-c", EAGER, flag]
        once(lazy_argv), once(eager_argv)            # warm the file cache
        lazy, eager = [], []
        for i in range(args.repeats):
            print(f"\rhil {flag}: run {i + 1}/{args.repeats}", end="", file=sys.stderr, flush=True)
            lazy.append(once(lazy_argv))
            eager.append(once(eager_argv))
        print("\r" + " " * 40 + "\r", end="", file=sys.stderr)
        ml, me = statistics.median(lazy), statistics.median(eager)
        ratio = ml / me
        met = ratio <= GOAL_RATIO
        ok = ok and met
        print(f"hil {flag:<10} lazy median {ml * 1e3:7.1f} ms   eager median {me * 1e3:7.1f} ms   "
              f"ratio {ratio:.2f} (goal <= {GOAL_RATIO}) {'met' if met else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
