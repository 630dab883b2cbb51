"""Soak test: the closed loop (controller loop + plant emulator process) for a long time.

The controller loop ('hil control --mode realtime', the real controller) runs against the
plant emulator in its own process over the bus for --duration (default 1 h) at the
scenario's period. Every --progress-s it prints one line: cycles, overruns, SENSOR frames
lost and late, the worst wake lateness since the last line, the resident memory of both
processes and the MCAP log's size. At the end: a table of frames received, lost,
duplicated, out of order and late on both sides (SENSOR.sample as the controller receives
them, COMMAND.cycle as the plant receives them), wake lateness and sensor-to-command
statistics, overruns by cause, memory and log growth.

Output (--out DIR, default runs/soak-YYYYmmdd-HHMMSS/): soak.json, soak.csv (the time
series), soak.png (memory, log size and worst lateness over time), soak.mcap (hil review).

Exit status: 1 when any frame was lost (either direction), the loop ended early (no SENSOR
for --timeout-ms), the MCAP log dropped anything (its writer fell behind) or a --budget limit
was exceeded (lost=0, incomplete=0 and log_dropped=0 are always in force; frames are counted by the bench protocol's sample numbers, so on another --actuator
the lost-frame check does not apply and the table says so); 0 otherwise; 2 on a
configuration error, before anything runs.
--drop-sensor N / --drop-command N drop one frame on purpose, N samples into the loop, to
check that the accounting sees it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from hil.commands._study import (
    add_common_arguments,
    bus_text,
    common_argv,
    needs_fallback,
    rt_priority,
    run_elsewhere,
    study_setup,
)

HELP = "soak test: the closed loop for an hour (or --duration), frames lost/late, memory, log size"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p, "output directory (default runs/soak-YYYYmmdd-HHMMSS)")
    p.add_argument("--duration", default="1h", metavar="T",
                   help="how long: seconds or N[s|m|h] (default %(default)s)")
    p.add_argument("--progress-s", type=float, default=60.0, metavar="S",
                   help="one progress line (and one time-series row) every S seconds "
                        "(default %(default)s)")
    p.add_argument("--timeout-ms", type=float, default=100.0, metavar="MS",
                   help="the loop's sensor timeout and the plant's watchdog (default %(default)s, "
                        "the bench's real-time cap; a longer one lets a soak on a shared machine "
                        "ride through a stall, which is still counted)")
    p.add_argument("--drop-sensor", type=int, metavar="N",
                   help="the plant drops one SENSOR frame on purpose, N samples after the "
                        "loop's first COMMAND")
    p.add_argument("--drop-command", type=int, metavar="N",
                   help="the controller drops one COMMAND on purpose, N samples after its first")


def run(args: argparse.Namespace) -> int:
    from hil.commands._bench import period_ns_of
    from hil.errors import ConfigError
    from hil.realtime import RtOptions, apply_rt
    from hil.studies import jitter as jt
    from hil.studies import soak as sk
    from hil.transport import resolve_bus


    overrides, scenario, controller = study_setup(args)
    seconds = sk.parse_duration(args.duration)
    prio = rt_priority(args.rt_priority)
    rt = RtOptions(prio, args.cpu, args.mlock)
    params = jt.JitterParams(period_ns_of(scenario.period_s), seconds, prio, args.cpu, args.mlock,
                             (jt.Stage.CLOSED,), args.phase, args.sensor_wait)
    budget = jt.Budget.parse(args.budget) if args.budget else None
    if not args.progress_s > 0:
        raise ConfigError(f"--progress-s must be > 0, got {args.progress_s!r}")
    for opt in ("drop_sensor", "drop_command"):
        v = getattr(args, opt)
        if v is not None and not 0 <= v < params.cycles:
            raise ConfigError(f"--{opt.replace('_', '-')} must be in 0..{params.cycles - 1}, got {v}")
    info = (lambda s: None) if args.json else (lambda s: print(s, flush=True))
    out = Path(args.out) if args.out else Path("runs") / time.strftime("soak-%Y%m%d-%H%M%S")
    if needs_fallback(args.bus):
        extra = ["--duration", args.duration, "--progress-s", repr(args.progress_s),
                 "--timeout-ms", repr(args.timeout_ms)]
        for opt in ("drop_sensor", "drop_command"):
            if getattr(args, opt) is not None:
                extra += [f"--{opt.replace('_', '-')}", str(getattr(args, opt))]
        if not args.out:
            extra += ["--out", str(out.resolve())]
        return run_elsewhere("soak", [*common_argv(args), *extra], args.fallback, info,
                             out.resolve(), seconds)
    choice = resolve_bus(args.bus)
    if choice.spec.interface == "virtual":
        raise ConfigError("--bus virtual:...: python-can's virtual bus works only inside one "
                          "process, and the soak runs two; use socketcan or udp_multicast")
    bus = str(choice.spec)
    out.mkdir(parents=True, exist_ok=True)
    log_path = None if args.no_log else out / "soak.mcap"
    setup = jt.LoopSetup(bus, args.scenario, tuple(overrides), args.model, args.case, log_path,
                         drop_command=args.drop_command, drop_sensor=args.drop_sensor,
                         keep_samples=False, timeout_ms=args.timeout_ms, controller=controller)

    done = apply_rt(rt)
    info(f"hil soak: bus {bus_text(bus, choice.reason)}")
    info(f"hil soak: {scenario.name}, {scenario.controller.kind}, period "
         f"{params.period_ns / 1e3:g} us, {seconds:g} s ({params.cycles} cycles); real time: "
         f"{', '.join(done) or 'none (SCHED_OTHER)'}; progress every {args.progress_s:g} s")
    load_ctx: Any = None
    if args.load:
        from hil.studies.load import Load, LoadGenerator
        load_ctx = LoadGenerator(Load(args.load), args.load_workers, timeout_s=int(seconds * 2 + 300))
        info(f"hil soak: load {load_ctx.how}")
        load_ctx.__enter__()
    try:
        res = sk.run_soak(params, setup, out, args.progress_s,
                          (lambda s: None) if (args.json or args.quiet) else info)
    finally:
        if load_ctx is not None:
            load_ctx.__exit__(None, None, None)

    loop = res.loop
    first, last = res.series[0], res.series[-1]
    doc: dict[str, Any] = {
        "scenario": scenario.name, "controller": scenario.controller.kind, "bus": bus,
        "period_ns": params.period_ns, "duration_s": seconds, "wall_s": res.wall_s,
        "rt_priority": prio, "cpu": args.cpu, "load": args.load, "loop": loop.as_dict(),
        # the peak over the run: the last sample is taken after the loops let go of their data
        "memory": {"controller_rss_mb_first": first["rss_controller_mb"],
                   "controller_rss_mb_peak": max(r["rss_controller_mb"] for r in res.series),
                   "controller_rss_mb_last": last["rss_controller_mb"],
                   "plant_rss_mb_first": first["rss_plant_mb"],
                   "plant_rss_mb_peak": max(r["rss_plant_mb"] for r in res.series),
                   "plant_rss_mb_last": last["rss_plant_mb"], "log_mb": last["log_mb"]},
        "series": res.series, "log": None if log_path is None else str(log_path)}
    lost = loop.lost()      # None: the actuator's protocol has no sample numbers to count by
    measures = jt.budget_measures(loop)
    always = (("lost", 0.0),) if lost is not None else ()
    if log_path is not None:     # the log keeps every cycle and frame, or the soak fails
        measures["log_dropped"], doc["log_summary"] = sk.log_dropped(log_path)
        always += (("log_dropped", 0.0),)
    rows = (budget.check(measures) if budget is not None else []) + \
        jt.Budget(always + (("incomplete", 0.0),)).check(measures)
    doc["budget"] = {"rows": rows, "ok": all(r["ok"] for r in rows)}
    (out / "soak.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    sk.write_series_csv(out / "soak.csv", res.series)
    sk.plot_series(out / "soak.png", res.series,
                   f"soak {seconds:g} s at {params.period_ns / 1e3:g} us on {bus}")
    if args.json:
        print(json.dumps(doc, default=str))
    else:
        for line in final_table(doc):
            print(line)
        print(f"files: {out}/ (soak.json, soak.csv, soak.png"
              + (", soak.mcap" if log_path is not None else "") + ")")
    ok = doc["budget"]["ok"] and not lost
    return 0 if ok else 1


def final_table(doc: dict[str, Any]) -> list[str]:
    from hil.commands.jitter import _fmt

    lp = doc["loop"]
    head = f"  {'':<30} {'min':>8} {'median':>8} {'p99':>8} {'p99.9':>8} {'max':>9}  (us)"
    lines = [f"\nsoak: {doc['duration_s']:g} s at {doc['period_ns'] / 1e3:g} us on {doc['bus']} "
             f"(wall {doc['wall_s']:.0f} s), {lp['cycles']} cycles", head,
             f"  {'wake lateness':<30} {_fmt(lp['lateness_us'])}",
             f"  {'SENSOR stamp -> COMMAND sent':<30} {_fmt(lp.get('sensor_to_command_us'))}"]
    for part, s in lp.get("breakdown_us", {}).items():
        lines.append(f"    {part:<28} {_fmt(s)}")
    causes = ", ".join(f"{k} {v}" for k, v in lp.get("overrun_causes", {}).items()) or "none"
    lines.append(f"  overruns {lp['overruns']} (slots skipped {lp['skipped_slots']}) by cause: "
                 f"{causes}; plant watchdog trips {lp.get('watchdog_trips')}")
    lines.append(f"\n  {'frames':<38} {'expected':>9} {'received':>9} {'lost':>6} {'dup':>6} "
                 f"{'out of order':>12} {'late':>6} {'not sent':>9}")
    for stream, c in lp.get("frames", {}).items():
        if stream == "dropped_on_purpose":
            continue
        lines.append(f"  {stream:<38} {c['expected']:>9} {c['received']:>9} {c['lost']:>6} "
                     f"{c['duplicated']:>6} {c['out_of_order']:>12} {c['late']:>6} "
                 f"{c.get('not_sent_by_sender', '-'):>9}")
    dp = lp.get("frames", {}).get("dropped_on_purpose", {})
    if any(dp.values()):
        lines.append(f"  dropped on purpose: {', '.join(f'{k} {v}' for k, v in dp.items())}")
    m = doc["memory"]
    lines.append(f"\n  RSS controller {m['controller_rss_mb_first']:.1f} -> peak "
                 f"{m['controller_rss_mb_peak']:.1f} MB, plant {m['plant_rss_mb_first']:.1f} -> "
                 f"peak {m['plant_rss_mb_peak']:.1f} MB; log {m['log_mb']:.1f} MB")
    if doc.get("log_summary"):
        lines.append(f"  {doc['log_summary']}")
    for n in lp.get("notes", []):
        lines.append(f"  note: {n}")
    lines.append("  (expected: numbers on the bus, i.e. less those the sender never sent: slots it "
                 "skipped after an overrun, samples the controller never answered; late: more "
                 "than a period behind the earliest arrivals)")
    lines.append(f"\nresult: {'PASS' if doc['budget']['ok'] else 'FAIL'}")
    for row in doc["budget"]["rows"]:
        v = "-" if row["measured"] is None else f"{row['measured']:g}"
        lines.append(f"  {'ok  ' if row['ok'] else 'FAIL'} {row['what']}: {v} (limit {row['limit']:g})")
    return lines
