"""Run the paper's comparison: AFWNC, HAFC and AFNC on Part A, Part A with time-varying m and l,
Part B and Figure 3, with no force limit (as the paper) and with the actuator limit.

Writes to DIR: report.md (Table 3 extended, with the paper's values beside it; Tables 1-2 of
the structures used; each controller's settings), results.json (the same numbers; --json
prints it too) and PNG figures analogous to the paper's Figures 1-3 plus control effort.
--lockstep (the default) runs controller and plant in one process per run, in a pool of
--jobs processes.  --bus INTERFACE:CHANNEL (or 'auto': SocketCAN vcan0 if this kernel has it,
else $HIL_BUS) runs every case over CAN instead: 'hil emulate' and 'hil control' as two
processes in lockstep (hil.bench.run_pair), one case after the other.  Without vcan0 here,
run it inside the project's CAN harness (hil/guest/vcan-guest hil compare --bus auto ...) or
in a private network namespace over udp_multicast, as 'hil demo' does.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from hil.commands import add_actuator_argument
from hil.errors import HilError

HELP = "run AFWNC, HAFC and AFNC on the paper's scenarios; write report.md, results.json, figures"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from hil.compare import DEFAULT_FORCE_LIMIT_N, KINDS, SCENARIOS

    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true", help="lockstep simulation in-process (default)")
    mode.add_argument("--bus", metavar="INTERFACE:CHANNEL",
                      help="run over CAN: a python-can INTERFACE:CHANNEL (e.g. socketcan:vcan0) or auto")
    p.add_argument("--out", metavar="DIR", default="runs/compare", help="output directory (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print the results.json object on stdout (no progress lines)")
    p.add_argument("--quiet", action="store_true", help="no progress lines (one per finished run, on stderr)")
    p.add_argument("--controller", metavar="KIND", action="append", choices=KINDS,
                   help=f"compare only these ({', '.join(KINDS)}; repeatable; default: all three)")
    p.add_argument("--scenario", metavar="NAME", action="append", choices=SCENARIOS,
                   help=f"only these scenarios ({', '.join(SCENARIOS)}; repeatable; default: all)")
    p.add_argument("--duration", metavar="S", type=float,
                   help="run every scenario for S seconds instead of its duration (short runs, tests)")
    p.add_argument("--force-limit", metavar="N", type=float, default=DEFAULT_FORCE_LIMIT_N,
                   help="the actuator limit of the limited runs (default: %(default)s N)")
    p.add_argument("--jobs", metavar="N", type=int, default=2, help="worker processes (default: %(default)s)")
    add_actuator_argument(p)
    p.add_argument("--model", metavar="FILE", help="model file for all three controllers (default: shipped)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value in every scenario, e.g. --set controller.hafc.alpha=1 "
                        "(compare itself sets controller.kind and controller.force_limit_n)")


def run(args: argparse.Namespace) -> int:
    from hil import compare

    bus = None
    if args.bus is not None:
        from hil.transport import resolve_bus

        bus = str(resolve_bus(args.bus).spec)   # TransportError (exit 2) names what is missing
    if args.duration is not None and not args.duration > 0:
        raise HilError(f"--duration must be > 0, got {args.duration!r}")
    if not args.force_limit > 0:
        raise HilError(f"--force-limit must be > 0, got {args.force_limit!r}")
    if args.jobs < 1:
        raise HilError(f"--jobs must be >= 1, got {args.jobs!r}")
    if args.model:
        from controller.model_file import load_model

        load_model(args.model)   # a bad model file stops here, before any run
    from hil.commands._paths import output_dir
    output_dir(args.out, "--out")         # before the runs, not after them
    kinds = tuple(dict.fromkeys(args.controller or compare.KINDS))
    scenarios = tuple(dict.fromkeys(args.scenario or compare.SCENARIOS))
    out = Path(args.out)
    t0 = time.perf_counter()
    overrides = list(args.overrides) + ([f"actuator.kind={args.actuator!r}"] if args.actuator else [])
    tasks = compare.make_tasks(kinds, scenarios, (None, args.force_limit), overrides, args.model,
                               args.duration)
    from hil.lockstep import check_memory
    for name in scenarios:       # a duration too long to hold stops here, not in a worker
        check_memory(compare.scenario_for(next(t for t in tasks if t.scenario == name)))
    total = len(tasks)
    done = [0]

    def progress(res: compare.TaskResult) -> None:
        done[0] += 1
        r = res.row
        print(f"  [{done[0]:>2}/{total}] {r['controller']:<5} {r['scenario']:<14} {r['case']:<16} "
              f"limit {compare.cell(r['force_limit_n']):>5}  ISE10 {compare.cell(r['ise_10s'])}",
              file=sys.stderr, flush=True)

    if bus is None:
        quiet = args.json or args.quiet
        results = compare.run_tasks(tasks, args.jobs, None if quiet else progress)
    else:
        results = []
        with tempfile.TemporaryDirectory(prefix="hil-compare-") as tmp:
            for i, task in enumerate(tasks):
                results.append(compare.run_task_bus(task, bus, Path(tmp) / f"run{i:02d}"))
                if not (args.json or args.quiet):
                    progress(results[-1])
    wall = time.perf_counter() - t0
    summary = compare.summarise(results, kinds, args.overrides, args.model, wall,
                                args.jobs if bus is None else 1, args.force_limit, bus)
    try:
        paths = compare.write_outputs(results, summary, out)
    except OSError as e:
        raise HilError(f"--out {out}: could not write {e.filename or 'the results'}: {e.strerror or e}") from None
    if args.json:
        print(json.dumps(summary))
        return 0
    if not args.quiet:
        print(f"\nwrote {', '.join(str(p) for p in paths[:2])} and {len(paths) - 2} figures; "
              f"{total} runs in {wall:.1f} s", file=sys.stderr)
    print((out / "report.md").read_text().split("## Table 3 extended")[0])
    return 0
