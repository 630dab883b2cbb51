"""Replay a log: rebuild the controller from the log's embedded config and model, feed it the
logged measurements y and times t, and compare every command (and every other output of the
step) with the log, bit for bit.

Exit status: 0 when every cycle is bit-identical; 1 at the first difference (the cycle, the
field, both values, and the other fields that differ in that cycle are printed); 2 when the
log cannot be read (not MCAP, not a hil log, newer schema, not finalised without --recover,
a gap from dropped cycles).

--set and --model change the rebuilt controller, e.g. to see from which cycle a new gain
would have changed the run:  hil replay run.mcap --set controller.afwnc.gamma_f=25
"""

from __future__ import annotations

import argparse
import json
import sys
import time

HELP = "re-run the logged controller on the logged measurements and diff every command (exit 1 on change)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", metavar="FILE.mcap", help="a log written by hil sim / control / demo")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="change the rebuilt controller's config, e.g. --set controller.afwnc.gamma_f=25 (repeatable)")
    p.add_argument("--model", metavar="FILE", help="replay with this model file instead of the embedded one")
    p.add_argument("--recover", action="store_true",
                   help="replay a log that was not finalised (killed run) up to its last complete chunk")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from logs.replay import replay

    t0 = time.perf_counter()
    res = replay(args.log, overrides=args.overrides, model_path=args.model, recover=args.recover)
    wall = time.perf_counter() - t0
    info = res.info
    d = res.first_difference
    if args.json:
        print(json.dumps({
            "log": res.path, "identical": res.identical, "controller": res.controller_kind,
            "cycles_logged": res.cycles_logged, "cycles_compared": res.cycles_compared,
            "slots_skipped": res.slots_skipped,
            "finalised": info.finalised, "recorded_git_revision": info.git_revision,
            "design_from_log": res.design_from_log, "fresh_design_differs": res.fresh_design_differs,
            "first_difference": None if d is None else {
                "cycle": d.cycle, "t_s": d.t_s, "field": d.field, "logged": d.logged, "replayed": d.replayed,
                "also": d.also}}))
        return 0 if d is None else 1
    case = "" if info.case_index is None else f", case {info.case_index} {info.case_name!r}"
    print(f"replay {res.path}: controller {res.controller_kind}{case}, recorded by hil {info.hil_version} "
          f"at git {info.git_revision[:12]}{' (dirty)' if info.git_dirty else ''}")
    if not info.finalised:
        print("  (log not finalised: replaying the complete chunks only)")
    if args.overrides or args.model:
        changes = [f"--set {o}" for o in args.overrides] + ([f"--model {args.model}"] if args.model else [])
        print(f"  rebuilt with {' '.join(changes)}")
    if res.fresh_design_differs is None:
        print("  observer design: solved on this machine (the log holds none)")
    else:
        src = "the log's" if res.design_from_log else "solved here (the log's was made for other settings)"
        agree = ("a fresh design on this machine agrees bit for bit" if not res.fresh_design_differs else
                 f"a fresh design on this machine differs in {', '.join(res.fresh_design_differs)} "
                 "(LAPACK/BLAS rounding differs between CPUs)")
        print(f"  observer design: {src}; {agree}")
    if d is None:
        skipped = (f"; {res.slots_skipped} real-time slots skipped by overruns were not stepped, in the run "
                   "either" if res.slots_skipped else "")
        print(f"bit-identical: {res.cycles_compared} of {res.cycles_logged} cycles{skipped} ({wall:.2f} s)")
        return 0
    also = f"; also differing in that cycle: {', '.join(d.also[:8])}{' ...' if len(d.also) > 8 else ''}" if d.also else ""
    print(f"DIFFERENT at cycle {d.cycle} (t = {d.t_s:.6f} s), field {d.field}: "
          f"logged {d.logged!r}, replayed {d.replayed!r}{also}")
    if res.fresh_design_differs is None and info.controller_kind != "excite":
        print("  (the log holds no observer design: one solved on another CPU can differ in its last "
              "bits; re-record the log with this version of hil)")
    print(f"  cycles 0..{d.cycle - 1} identical ({wall:.2f} s)", file=sys.stderr)
    return 1
