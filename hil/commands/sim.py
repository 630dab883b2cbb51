"""Run a scenario in lockstep simulation (controller and plant in one process).

Every case of the scenario runs from its initial state; the command and measurement pass
through the CAN codec's scaling, so the commands equal those of the same run over CAN.
Prints ISE and IAE of y - y_d over 10 s and 20 s, max |u|, the settling time (+-0.01 rad) and
the status of each case (hil.metrics.run_status): stable, or numerical / diverged / saturated
(a command beyond the actuator's max_force_n or the COMMAND frame's range was clamped), named
with the reason on stderr; exit 1 then.

Every case is recorded to MCAP (logs/, one file per case) unless --no-log:
  default        runs/YYYYmmdd-HHMMSS-{scenario}-{case:02d}.mcap
  --log FILE     FILE for a one-case scenario; FILE-00.mcap, FILE-01.mcap, ... for several
                 (a "{case}" in FILE is replaced by the two-digit case index instead)
The log holds the case index and x0 in its metadata; `hil log info`, `hil review` and
`hil replay` read it.  --rerun streams the run live to Rerun (decimated): --rerun alone
spawns a viewer, --rerun serve serves the web viewer on 127.0.0.1, --rerun URL connects to a
running one, --rerun FILE.rrd writes the stream to a file.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time

from hil.commands import add_scenario_arguments, scenario_overrides
from hil.commands._log_options import add_log_arguments, add_rerun_arguments, live_viewer

HELP = "run a scenario in lockstep simulation and print ISE/IAE per case"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    add_log_arguments(p, "record to FILE.mcap (several cases: FILE-00.mcap, ...); "
                      "default: runs/<time>-<scenario>-<case>.mcap")
    add_rerun_arguments(p)


def _fmt(v: float | None, spec: str = ".4f") -> str:
    return "-" if v is None else format(v, spec)


def case_row(run, scenario) -> dict:
    import numpy as np

    from hil.metrics import run_status
    from hil.protocol.codec import FORCE_RANGE_N

    m = run.metrics
    hi = min(scenario.actuator.max_force_n, FORCE_RANGE_N[1])     # what the link carries
    v = run_status(run.error, np.fromiter((d.u_n for d in run.diagnostics), float, len(run.diagnostics)),
                   np.fromiter((d.status for d in run.diagnostics), np.int64, len(run.diagnostics)),
                   (max(-hi, FORCE_RANGE_N[0]), hi))
    return {"name": run.case.name, "x0": list(run.case.x0), "ise_10s": m.ise_10s, "iae_10s": m.iae_10s,
            "ise_20s": m.ise_20s, "iae_20s": m.iae_20s, "max_abs_u": m.max_abs_u,
            "settling_time_s": m.settling_time_s, "status": v.status.value, "status_detail": v.detail}


def run(args: argparse.Namespace) -> int:
    from controller.model_file import load_model
    from hil.config import load_scenario, make_controller
    from hil.lockstep import run_case

    scenario = load_scenario(args.scenario, scenario_overrides(args))
    from hil.lockstep import check_memory
    check_memory(scenario)
    model = load_model(args.model) if args.model else None
    if model is None:
        model = load_model(scenario.controller.model)
    controller = make_controller(scenario, model)
    runs = []
    n_cases = len(scenario.cases)
    stamp = time.time()
    viewer, target = live_viewer(args.rerun) if args.rerun else (None, None)
    from hil.signals import stop_on_signals
    with stop_on_signals():          # SIGTERM unwinds like Ctrl-C: logs finalised, viewer stopped
        try:
            for i, case in enumerate(scenario.cases):
                t0 = time.perf_counter()
                path, r = _run_logged(args, scenario, model, controller, i, case, n_cases, stamp, target)
                runs.append(r)
                wall = time.perf_counter() - t0
                if not args.json:
                    print(f"  ran {case.name}: {scenario.steps} steps in {wall:.2f} s", flush=True)
                    if path is not None:
                        print(f"  log {path}", flush=True)
                elif path is not None:
                    print(f"hil sim: log {path}", file=sys.stderr, flush=True)
            rc = _print_table(args, scenario, [case_row(r, scenario) for r in runs])
            if viewer is not None and args.rerun == "serve":
                print(f"live view at {viewer[1]}  (Ctrl-C to stop)", file=sys.stderr, flush=True)
                with contextlib.suppress(KeyboardInterrupt):
                    while viewer[0].proc.poll() is None:
                        time.sleep(0.5)
            return rc
        finally:
            if viewer is not None and args.rerun == "serve":
                viewer[0].stop()


def _run_logged(args, scenario, model, controller, index, case, n_cases, stamp, target):
    """One case, with the MCAP recorder and the live sink when asked; returns (log path, run)."""
    from controller.model_file import model_to_dict
    from controller.observer import design_doc_of
    from hil.lockstep import run_case
    from logs.recorder import Recorder, case_log_path, default_log_path, fanout, theta_widths

    path = None
    if not args.no_log:
        path = (case_log_path(args.log, index, n_cases) if args.log
                else default_log_path(scenario.name, index, when=stamp))
    n_f, n_g = theta_widths(controller, float(case.x0[0]))
    live = None
    if target is not None:
        from logs.live import LiveSink
        t = str(case_log_path(target, index, n_cases)) if target.endswith(".rrd") else target
        live = LiveSink(t, n_theta_f=n_f, n_theta_g=n_g, every=args.rerun_every,
                        name=f"{scenario.name} case {index} {case.name}", has_timing=False)
    try:
        if path is None:
            return None, run_case(scenario, case, controller, sink=None if live is None else live.cycle)
        with Recorder(path, config_doc=scenario.raw, model_doc=model_to_dict(model),
                      design_doc=design_doc_of(controller), controller_kind=scenario.controller.kind,
                      n_theta_f=n_f, n_theta_g=n_g, source="sim",
                      case_index=index, case_name=case.name, x0=case.x0, period_s=scenario.period_s,
                      on_full="block") as rec:
            r = run_case(scenario, case, controller,
                         sink=fanout(rec.cycle, None if live is None else live.cycle))
        return path, r
    finally:
        if live is not None:
            live.close()


def _print_table(args: argparse.Namespace, scenario, rows: list[dict]) -> int:
    if args.json:
        print(json.dumps({"scenario": scenario.name, "controller": scenario.controller.kind,
                          "force_limit_n": scenario.controller.params.force_limit_n,
                          "ok": all(r["status"] == "stable" for r in rows), "cases": rows}))
        return _exit_code(rows)
    limit = scenario.controller.params.force_limit_n
    print(f"\n{scenario.name}: {scenario.description}")
    print(f"controller {scenario.controller.kind}, period {scenario.period_s * 1e3:g} ms, "
          f"force limit {'none' if limit is None else f'{limit:g} N'}\n")
    head = (f"{'case':<16} {'ISE 10s':>9} {'IAE 10s':>9} {'ISE 20s':>9} {'IAE 20s':>9} {'max|u| N':>10} "
            f"{'settle s':>9} {'status':>9}")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['name']:<16} {_fmt(r['ise_10s']):>9} {_fmt(r['iae_10s']):>9} {_fmt(r['ise_20s']):>9} "
              f"{_fmt(r['iae_20s']):>9} {_fmt(r['max_abs_u'], '.1f'):>10} {_fmt(r['settling_time_s'], '.3f'):>9} "
              f"{r['status']:>9}")
    return _exit_code(rows)


def _exit_code(rows: list[dict]) -> int:
    """1 when a case is not stable (diverged, numerical trouble, clamped at the codec's range)."""
    bad = [r for r in rows if r["status"] != "stable"]
    for r in bad:
        print(f"hil sim: case {r['name']}: {r['status'].upper()}: {r['status_detail']}", file=sys.stderr)
    return 1 if bad else 0
