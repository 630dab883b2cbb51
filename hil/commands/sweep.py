"""Run a sweep: one lockstep run per point of a parameter space, all cores by default.

  hil sweep SPEC.toml [--out DIR] [--executor local|ray|serial] [--jobs N] [--ray-address ADDR]
  hil sweep report DIR/results.parquet [--x KEY --y KEY] [--out DIR]
  hil sweep study [STUDY.toml] [--small] [--out DIR]      the factorial study (issue 14), both stages
  hil sweep study-report DIR [--out DOCS]                 its report: report.md, rows.csv, figures

SPEC is a sweep file (TOML) or a shipped sweep by name (part-a-region, mass-length).  Axes
go over any key that `hil sim --set` accepts, plus the initial state x0, x0[0], x0[1]:
lists (values = [...]), grids (grid = [start, stop, count]), uniform random or Latin
hypercube samples (random/lhs = [low, high], with samples = N and seed = S).  Each row of
DIR/results.parquet holds every setting of its point, the metrics and status of
`hil sim --json` (ISE/IAE over 10 s and 20 s, max |u|, settling time; stable, numerical,
diverged, saturated) or fault when the run raised, the reason, and the run's wall time;
DIR/summary.json holds the counts.  A sweep stopped and started again skips the points it
already ran; one point's failure is its row, never the sweep's end.  The same spec gives
the same rows, bit for bit (wall time aside), on every executor.

`hil sweep report` draws the robustness maps (ISE heatmap over two axes, the stable region
over the initial state, distributions per controller kind) and lists the worst points
with the `hil sim` command that re-runs each and records its log; PNGs and report.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hil.commands import add_executor_arguments, executor_from_args

HELP = "run a parameter sweep (local pool or Ray) to Parquet; 'hil sweep report' draws its maps"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", metavar="SPEC.toml|report",
                   help="a sweep file or a shipped sweep (part-a-region, mass-length); "
                        "'report' to draw the maps of a results file")
    p.add_argument("results", metavar="RESULTS.parquet", nargs="?",
                   help="with 'report': the results file of a sweep, or its directory (a running or "
                        "stopped sweep: the rows so far)")
    p.add_argument("--out", metavar="DIR",
                   help="output directory (default: runs/sweeps/NAME; report: the results' directory)")
    add_executor_arguments(p, "the points")
    p.add_argument("--fresh", action="store_true", help="discard the results already in DIR and run all points")
    p.add_argument("--json", action="store_true", help="print the summary (or the report's index) as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--small", action="store_true",
                   help="study: the small version (one gain set, two priors, one seed, no tuning)")
    p.add_argument("--no-tuning", action="store_true",
                   help="study: skip stage 1, every method at its default learning rates (budget 1 setting each)")
    r = p.add_argument_group("report")
    r.add_argument("--x", metavar="KEY", help="report: the heatmap's x axis (default: the first numeric axis)")
    r.add_argument("--y", metavar="KEY", help="report: the heatmap's y axis (default: the second numeric axis)")
    r.add_argument("--metric", default="ise_10s", help="report: the metric of the heatmap (default %(default)s)")
    r.add_argument("--worst", metavar="N", type=int, default=10, help="report: list the N worst points (default 10)")


def run(args: argparse.Namespace) -> int:
    from hil.errors import ConfigError

    if args.spec == "study":
        return _study(args)
    if args.spec == "study-report":
        from hil.studies.factorial_report import write_study_report
        if not args.results:
            raise ConfigError("hil sweep study-report needs the study's directory")
        out = write_study_report(args.results, args.out or "docs/study")
        print(f"wrote {out}")
        return 0
    if args.spec == "report":
        if not args.results:
            raise ConfigError("hil sweep report needs RESULTS.parquet")
        return _report(args)
    if args.results:
        raise ConfigError(f"unexpected argument {args.results!r} (did you mean 'hil sweep report {args.results}'?)")
    return _sweep(args)


def _sweep(args: argparse.Namespace) -> int:
    import shutil

    from hil.studies.sweep import load_spec, make_points, run_sweep
    from hil.signals import stop_on_signals

    spec = load_spec(args.spec)
    points = make_points(spec)             # every setting checked before anything runs
    out = Path(args.out or Path("runs") / "sweeps" / spec.name)
    if args.fresh and out.exists():
        for name in ("results.parquet", "summary.json", "parts"):
            target = out / name
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    executor = executor_from_args(args)
    try:
        if not args.json:
            print(f"hil sweep: {spec.name}: {len(points)} points on {executor.name} "
                  f"({executor.workers} workers) -> {out}", file=sys.stderr, flush=True)
        with stop_on_signals():
            res = run_sweep(spec, out, executor, show_progress=not (args.quiet or args.json))
    except KeyboardInterrupt:
        print(f"hil sweep: stopped; the rows run so far are kept in {out / 'parts'}, and the same "
              "command goes on from there", file=sys.stderr, flush=True)
        raise
    finally:
        executor.close()
    s = res.summary
    if args.json:
        print(json.dumps(s))
        return 0
    if res.reused:
        print(f"reused {res.reused} rows already in {out}", flush=True)
    rate = f", {s['runs_per_s']:.2f} runs/s" if s["runs_per_s"] else ""
    print(f"ran {res.ran} points in {res.wall_s:.1f} s{rate}; status: "
          + ", ".join(f"{k} {v}" for k, v in s["status"].items()))
    for kind_name, k in s["by_kind"].items():
        ise = k["ise_10s_median_stable"]
        print(f"  {kind_name:<6} stable {k['stable']}/{k['points']}"
              + (f", median ISE 10s of the stable runs {ise:.4g}" if ise is not None else ""))
    print(f"wrote {res.results_path} and {res.summary_path}")
    print(f"maps: hil sweep report {res.results_path}")
    return 0


def _study(args: argparse.Namespace) -> int:
    from hil.studies.factorial import STUDY_FILE, load_study, run_study, small
    from hil.signals import stop_on_signals

    study = load_study(args.results or STUDY_FILE)
    if args.small:
        study = small(study)
    if args.no_tuning:   # one setting (the defaults) per method: still an equal budget, and said so
        import dataclasses
        study = dataclasses.replace(study, rate_scales=(1.0,))
    out = Path(args.out or Path("runs") / "study" / study.name)
    executor = executor_from_args(args)
    try:
        with stop_on_signals():
            index = run_study(study, out, executor, show_progress=not args.quiet)
    finally:
        executor.close()
    for c in index["chosen"]:
        print(f"tuning {c['method']:<15} gains {c['gains']:<8} kept rate scale {c['scale']:g} of "
              f"{c['settings']} (mean ISE {c['score']:.4g})")
    print(f"tuning budget: {index['budget']}")
    print(f"wrote {out}; report: hil sweep study-report {out}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from hil.studies.sweep_report import write_report

    if args.worst < 0:
        from hil.errors import ConfigError
        raise ConfigError(f"--worst must be >= 0, got {args.worst}")
    out = write_report(args.results, args.out, x=args.x, y=args.y, metric=args.metric, worst=args.worst)
    if args.json:
        print(json.dumps({"report": str(out.report), "figures": [str(f) for f in out.figures]}))
    else:
        for f in out.figures:
            print(f"wrote {f}")
        print(f"wrote {out.report}")
    return 0
