"""Timing jitter of the bench beside the OS floor, stage by stage, in one run.

Stages (--stages, default all; each runs --seconds at the scenario's period, with the same
SCHED_FIFO priority, CPU and mlock):
  cyclictest  the OS floor: Debian's rt-tests cyclictest, one thread (-t 1 -i PERIOD -p N
              -a CPU [-m]), its histogram parsed (1 µs bins);
  bare        the bench's fixed-rate loop with nothing in it (hil.realtime.FixedRateSchedule);
  echo        the controller loop (the real controller, as 'hil control --mode realtime')
              against a loop-back echo node in its own process: bus and codec, no plant;
  closed      the same loop against the plant emulator in its own process.

It prints, per stage, wake lateness min/median/p99/p99.9/max and overruns, and for the loop
stages the sensor-to-command latency (the SENSOR's bus arrival stamp -> COMMAND sent) with
its parts (receive wait, receive, decode, step, encode, send: they add up to it cycle by
cycle), the kernel transit (echo/plant send -> SocketCAN receive stamp here), overruns by
cause, frames lost/duplicated/out of order/late on both sides, each loop's p99 over
cyclictest's, and the three goals of issue 11 item 3. A cyclictest that is not installed is
said so (and how to get it) and the stage is left out when --stages was not given.

Output (--out DIR, default runs/jitter-YYYYmmdd-HHMMSS/): jitter.json (everything printed),
histograms.csv (stage, metric, 1 µs bin, count), histograms.png (log-scale counts) and
jitter.mcap, the closed loop's cycles and frames (hil review / hil log info read it).

--budget p99_us=...,max_us=...,overruns=...,latency_p99_us=...,lost=... checks the closed
loop (else the last loop that ran): exit 1 when a limit is exceeded, for a rig's
qualification. Exit 2 on a configuration error, before anything runs.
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

HELP = "timing jitter: cyclictest, the bare loop, the echo loop and the closed loop side by side"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p, "output directory (default runs/jitter-YYYYmmdd-HHMMSS)")
    p.add_argument("--seconds", type=float, default=10.0, metavar="S",
                   help="length of each stage (default %(default)s)")
    p.add_argument("--stages", metavar="LIST",
                   help="comma-separated stages to run: cyclictest,bare,echo,closed (default all)")


def _stages(text: str | None) -> tuple[Any, ...]:
    from hil.errors import ConfigError
    from hil.studies.jitter import ALL_STAGES, Stage

    if text is None:
        return ALL_STAGES
    out = []
    for name in (s.strip() for s in text.split(",") if s.strip()):
        try:
            out.append(Stage(name))
        except ValueError:
            raise ConfigError(f"--stages: unknown stage {name!r} (known: "
                              f"{', '.join(s.value for s in Stage)})") from None
    return tuple(dict.fromkeys(out))


def run(args: argparse.Namespace) -> int:
    from hil.commands._bench import period_ns_of
    from hil.errors import ConfigError
    from hil.realtime import RtOptions, apply_rt
    from hil.studies import jitter as jt
    from hil.transport import resolve_bus

    # ---- validate everything before anything runs
    overrides, scenario, controller = study_setup(args)
    prio = rt_priority(args.rt_priority)
    rt = RtOptions(prio, args.cpu, args.mlock)
    stages = _stages(args.stages)
    params = jt.JitterParams(period_ns_of(scenario.period_s), args.seconds, prio, args.cpu,
                             args.mlock, stages, args.phase, args.sensor_wait)
    budget = jt.Budget.parse(args.budget) if args.budget else None
    info = (lambda s: None) if (args.json or args.quiet) else (lambda s: print(s, flush=True))
    skipped: list[str] = []
    if jt.Stage.CYCLICTEST in stages:
        try:
            jt.cyclictest_path()
        except jt.ToolMissing as e:
            if args.stages is not None:
                raise
            stages = tuple(s for s in stages if s is not jt.Stage.CYCLICTEST)
            params = jt.JitterParams(params.period_ns, params.seconds, prio, args.cpu,
                                     args.mlock, stages, args.phase, args.sensor_wait)
            skipped.append(f"cyclictest left out: {e}")
            print(f"hil jitter: {e}", file=sys.stderr, flush=True)
    out = Path(args.out) if args.out else Path("runs") / time.strftime("jitter-%Y%m%d-%H%M%S")
    loops = [s for s in stages if s in jt.LOOP_STAGES]
    if jt.Stage.ECHO in stages and scenario.actuator.kind.value != "bench":
        raise ConfigError(f"--stages echo: the echo node speaks the bench protocol only, the "
                          f"scenario's actuator is {scenario.actuator.kind.value!r}; leave the "
                          "stage out (--stages cyclictest,bare,closed)")
    bus = None
    if loops:
        if needs_fallback(args.bus):
            return run_elsewhere("jitter", [*common_argv(args), "--seconds", repr(args.seconds),
                                            *(["--stages", args.stages] if args.stages else []),
                                            *([] if args.out else ["--out", str(out.resolve())])],
                                 args.fallback, info, out.resolve(), len(stages) * args.seconds)
        choice = resolve_bus(args.bus)
        if choice.spec.interface == "virtual":
            raise ConfigError("--bus virtual:...: python-can's virtual bus works only inside one "
                              "process, and a loop stage runs two; use socketcan or udp_multicast")
        bus = str(choice.spec)
        info(f"hil jitter: bus {bus_text(bus, choice.reason)}")
    out.mkdir(parents=True, exist_ok=True)

    # ---- run
    done = apply_rt(rt)
    info(f"hil jitter: {scenario.name}, period {params.period_ns / 1e3:g} us, {params.seconds:g} s "
         f"per stage ({params.cycles} cycles), stages {', '.join(s.value for s in stages)}; "
         f"real time: {', '.join(done) or 'none (SCHED_OTHER)'}")
    load_ctx: Any = None
    if args.load:
        from hil.studies.load import Load, LoadGenerator
        load_ctx = LoadGenerator(Load(args.load), args.load_workers,
                                 timeout_s=int(params.seconds * len(stages) * 3 + 300))
        info(f"hil jitter: load {load_ctx.how}")
    results: dict[Any, Any] = {}
    log_path = None if args.no_log else out / "jitter.mcap"
    try:
        if load_ctx is not None:
            load_ctx.__enter__()
        for i, st in enumerate(stages, 1):
            info(f"  [{i}/{len(stages)}] {st.value} ...")
            if st is jt.Stage.CYCLICTEST:
                r = jt.run_cyclictest(params)
            elif st is jt.Stage.BARE:
                r = jt.run_bare(params)
            else:
                assert bus is not None
                setup = jt.LoopSetup(bus, args.scenario, tuple(overrides), args.model,
                                     args.case, log_path if st is jt.Stage.CLOSED or (
                                         st is jt.Stage.ECHO and jt.Stage.CLOSED not in stages)
                                     else None, controller=controller)
                r = jt.run_loop(st, params, setup, out)
            results[st] = r
            s = r.lateness.stats()
            info(f"      {r.cycles} cycles, lateness p99 "
                 f"{'-' if s is None else format(s['p99'], '.1f')} us, overruns {r.overruns}")
    finally:
        if load_ctx is not None:
            load_ctx.__exit__(None, None, None)

    # ---- report
    doc = report(params, scenario, results, bus, args.load, load_ctx, skipped)
    doc["log"] = str(log_path) if log_path is not None and log_path.exists() else None
    rc = 0
    if budget is not None:
        target = results.get(jt.Stage.CLOSED) or results.get(jt.Stage.ECHO) or \
            list(results.values())[-1]
        rows = budget.check(jt.budget_measures(target))
        doc["budget"] = {"stage": target.stage.value, "rows": rows,
                         "ok": all(r["ok"] for r in rows)}
        rc = 0 if doc["budget"]["ok"] else 1
    (out / "jitter.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    jt.write_histograms_csv(out / "histograms.csv", results)
    jt.plot_histograms(out / "histograms.png", results,
                       f"{params.period_ns / 1e3:g} us period, {', '.join(done) or 'SCHED_OTHER'}"
                       + (f", load {args.load}" if args.load else ""))
    doc["files"] = {k: str(out / k) for k in ("jitter.json", "histograms.csv", "histograms.png")}
    if args.json:
        print(json.dumps(doc, default=str))
    else:
        for line in table(doc):
            print(line)
        print(f"files: {out}/ (jitter.json, histograms.csv, histograms.png"
              + (", jitter.mcap: hil review / hil log info" if doc["log"] else "") + ")")
    return rc


def report(params: Any, scenario: Any, results: dict[Any, Any], bus: str | None,
           load: str | None, load_ctx: Any, notes: list[str]) -> dict[str, Any]:
    from hil.studies import jitter as jt

    return {"scenario": scenario.name, "controller": scenario.controller.kind,
            "period_ns": params.period_ns, "seconds_per_stage": params.seconds,
            "rt_priority": params.priority, "cpu": params.cpu, "mlock": params.mlock,
            "phase": params.phase, "sensor_wait": params.sensor_wait, "bus": bus, "load": load,
            "load_how": None if load_ctx is None else load_ctx.how,
            "stages": {st.value: r.as_dict() for st, r in results.items()},
            "p99_over_cyclictest": jt.ratios(results),
            "goals": jt.goals(results, params.period_ns, params.seconds), "notes": notes}


def _fmt(s: dict[str, float] | None) -> str:
    if s is None:
        return f"{'-':>8} {'-':>8} {'-':>8} {'-':>8} {'-':>9}"
    return (f"{s['min']:8.1f} {s['median']:8.1f} {s['p99']:8.1f} {s['p99.9']:8.1f} "
            f"{s['max']:9.1f}")


def table(doc: dict[str, Any]) -> list[str]:
    head = f"  {'':<30} {'min':>8} {'median':>8} {'p99':>8} {'p99.9':>8} {'max':>9}  (us)"
    lines = [f"\nwake lateness (woke - due), {doc['period_ns'] / 1e3:g} us period, "
             f"{doc['seconds_per_stage']:g} s per stage" + (f", load {doc['load']}" if doc['load'] else ""),
             head]
    ratios = doc["p99_over_cyclictest"]
    for name, st in doc["stages"].items():
        r = ratios.get(name)
        extra = f"  overruns {st['overruns']}" + ("" if r is None else f", p99 {r:.2f}x cyclictest")
        lines.append(f"  {name:<30} {_fmt(st['lateness_us'])}{extra}")
    for name, st in doc["stages"].items():
        if "sensor_to_command_us" not in st:
            continue
        lines += [f"\n{name} loop: sensor-to-command latency and its parts", head,
                  f"  {'SENSOR stamp -> COMMAND sent':<30} {_fmt(st['sensor_to_command_us'])}"]
        for part, s in st["breakdown_us"].items():
            lines.append(f"    {part:<28} {_fmt(s)}")
        lines.append(f"  {'kernel transit':<30} {_fmt(st['transit_us'])}  {st['transit_note']}")
        causes = ", ".join(f"{k} {v}" for k, v in st["overrun_causes"].items()) or "none"
        lines.append(f"  overruns {st['overruns']} by cause: {causes}; cycles without a new "
                     f"SENSOR {st['stale_sensor_cycles']}")
        for stream, c in st["frames"].items():
            if stream == "dropped_on_purpose":
                continue
            lines.append(f"  {stream}: " + ", ".join(f"{k} {v}" for k, v in c.items()))
        for n in st.get("notes", []):
            lines.append(f"  note: {n}")
    if doc["goals"]:
        lines.append("\ngoals (issue 11, item 3)")
        for g in doc["goals"]:
            lines.append(f"  {'met    ' if g['met'] else 'NOT met'}  {g['goal']}: {g['measured']}")
    for n in doc.get("notes", []):
        lines.append(f"note: {n}")
    b = doc.get("budget")
    if b:
        lines.append(f"\nbudget ({b['stage']} loop): {'PASS' if b['ok'] else 'FAIL'}")
        for row in b["rows"]:
            m = "-" if row["measured"] is None else f"{row['measured']:g}"
            lines.append(f"  {'ok  ' if row['ok'] else 'FAIL'} {row['what']}: {m} "
                         f"(limit {row['limit']:g})")
    return lines
