"""Run the controller process: SCENARIO's controller (AFWNC, ...) against a plant over CAN.

It receives SENSOR (and PLANT_TRUTH, PLANT_STATUS), sends COMMAND and a CONTROLLER_STATUS
heartbeat every 10 ms; nothing else connects it to the plant.

Modes:
  lockstep  one controller step per new SENSOR sample, as fast as the bus allows, with
            t = k * period: the commands are bit-identical to 'hil sim' (the in-process
            lockstep simulation) for the same scenario.
  realtime  a fixed-rate loop on absolute monotonic deadlines at the scenario's period
            (default 1 kHz). The loop's phase is locked to the sensor stream (the earliest
            arrival of the first SENSOR frames relative to their sample grid, + --phase
            periods); each slot takes the newest valid SENSOR, steps,
            sends COMMAND. Overrun policy: a cycle that ends after the next slot has begun
            skips to the next future slot; every overrun and skipped slot is counted. Per
            cycle it records the scheduled, wake, sensor-receive and command-send times and
            the compute time (hil.cycle.CycleTiming). The garbage collector is frozen after
            setup and disabled in the loop. A loop that cannot hold its period stops: more
            than --skip-limit (default 0.2) of the slots of the last second skipped -> fault
            OVERRUN (a skipped slot is a period the controller's laws never integrate).

Sensor timeout: no valid SENSOR for --sensor-timeout-ms (default 5 periods capped at 100 ms;
1 s in lockstep) -> SAFE_STOP commands are sent and the run ends (exit 1). The same for the
plant's heartbeat (--peer-timeout-ms, fault HEARTBEAT_TIMEOUT), too many rejected frames or
a second controller on the bus (--bad-frame-limit, fault BAD_FRAME_LIMIT), and the actuator
reporting a safe state or a fault (fault ACTUATOR_FAULT: adaptation frozen; or, with
--on-actuator-fault wait, held until SIGUSR1 re-arms it). Each is said at once and recorded
in the log as an event. SIGINT/SIGTERM stop cleanly: SAFE_STOP is sent and the summary
printed. A real-time run that completes also ends with SAFE_STOP (a commanded stop, fault
NONE). Real time starts by dropping what the socket buffered before the loop was ready, and
judges a sample's freshness by its bus arrival stamp.

While it runs, a progress line on stderr gives the cycles done and the lateness so far (about
once a second on a terminal, every 2 s into a file; --quiet: none).
At exit it prints the timing summary: lateness min/median/p99/p99.9/max, compute time,
sensor-to-command latency, overruns, and frames rejected by kind.
Recording (logs/): every run is recorded to MCAP unless --no-log: each cycle (timing,
diagnostics, the plant's truth when it sends PLANT_TRUTH), every frame received and sent,
and the run's fault as an event.  Default file runs/YYYYmmdd-HHMMSS-{scenario}-{case:02d}.mcap
(--case: the case the plant runs, for the log's metadata); --log FILE.mcap chooses it.
`hil log info`, `hil review` and `hil replay` read it (a lockstep log replays bit for bit).
--rerun streams the run live to Rerun (decimated): --rerun alone spawns a viewer, --rerun
serve serves the web viewer on 127.0.0.1, --rerun URL connects to a running one, --rerun
FILE.rrd writes the stream to a file.

Exit status: 0 = completed or stopped cleanly, 1 = a fault above / no plant, 2 =
configuration, bus or real-time setup error (nothing was sent).  A log that cannot be
written during the run (disk full) never stops the loop: a warning at once, the run goes
on, the summary ends with LOGGING STOPPED and its "log_error" says what was kept and lost.
"""

from __future__ import annotations

import argparse
import contextlib
import os
from pathlib import Path

from hil.commands import add_scenario_arguments, scenario_overrides
from hil.commands._log_options import add_log_arguments, add_rerun_arguments, live_viewer
from hil.commands._bench import (
    add_bus_arguments,
    add_mode_argument,
    add_output_arguments,
    add_rt_arguments,
    add_steps_argument,
    add_supervision_arguments,
    check_output_paths,
    enter_realtime,
    open_transport,
    period_ns_of,
    positive_ms,
    rt_options,
    say,
    supervision,
    timeout_ns,
    write_outputs,
)

HELP = "run the controller process against a plant over CAN (lockstep or fixed-rate real time)"


# --skip-limit (hil.realtime.SkipLimit): offline, Part A held 30 % of its slots skipped at random
# at a 2 ms period and 40 % at 1 ms, and diverged at 40 % and 50 %
DEFAULT_SKIP_LIMIT = 0.2


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_arguments(p)
    add_mode_argument(p)
    add_bus_arguments(p)
    add_steps_argument(p, "controller cycles (lockstep) or loop slots (realtime) to run")
    p.add_argument("--sensor-timeout-ms", type=float, metavar="MS",
                   help="safe stop after this long without a valid SENSOR (default: 5 periods, "
                        "capped at 100 ms; 1000 in lockstep)")
    p.add_argument("--start-timeout-s", type=float, default=30.0, metavar="S",
                   help="give up (exit 1) when no SENSOR arrives within S seconds of the start "
                        "(default %(default)s)")
    p.add_argument("--phase", type=float, default=0.5, metavar="F",
                   help="realtime: the loop wakes F periods after the sensor frames arrive "
                        "(0 <= F < 1; default %(default)s)")
    p.add_argument("--case", type=int, default=0, metavar="N",
                   help="the scenario case the plant runs (recorded in the log; default 0)")
    g = p.add_argument_group("CiA 402 (--actuator cia402)")
    g.add_argument("--heartbeat-consumer-ms", type=int, metavar="MS",
                   help="the drive's heartbeat consumer time 0x1016 for this controller: no "
                        "heartbeat for MS -> the drive faults and ramps the torque to zero "
                        "(default 1000 in lockstep; in real time 50, or 3 heartbeat intervals "
                        "if longer; heartbeats every 10 ms, or every cycle if longer)")
    g.add_argument("--rearm", action="store_true",
                   help="a drive found in Fault at bring-up gets a fault reset (controlword bit 7); "
                        "without it the bring-up stops with the drive's error code")
    p.add_argument("--on-actuator-fault", choices=("stop", "wait"), default="stop",
                   help="when the actuator reports a safe state or a fault: stop = freeze the "
                        "adaptation, send the safe set-point and end the run (exit 1) with the "
                        "reason; wait = freeze and send the safe set-point until SIGUSR1 asks for "
                        "an explicit re-arm, then control again (default: %(default)s)")
    p.add_argument("--skip-limit", type=float, default=DEFAULT_SKIP_LIMIT, metavar="F",
                   help="real time: more than this fraction of the slots of the last second "
                        "skipped by overruns -> SAFE_STOP, fault OVERRUN, exit 1 (judged once the "
                        "loop has run a second; 0 = off; default: %(default)s)")
    add_supervision_arguments(p, "plant")
    add_output_arguments(p)
    p.add_argument("--quiet", action="store_true", help="no progress line (cycles done, lateness so far) on stderr")
    add_log_arguments(p, "record to FILE.mcap (default: runs/<time>-<scenario>-<case>.mcap)")
    add_rerun_arguments(p)
    add_rt_arguments(p)


def run(args: argparse.Namespace) -> int:
    from controller.model_file import load_model
    from hil.config import load_scenario, make_controller
    from hil.drives import controller_drive
    from hil.errors import LogError
    from hil.nodes import controller as cn
    from hil.drives.bench import PLANT_STATUS_PERIOD_NS
    from hil.nodes.common import RunMode
    from hil.signals import StopFlag, stop_on_signals

    # ---- validate everything (and build the controller: Riccati etc.)
    scenario = load_scenario(args.scenario, scenario_overrides(args))
    model = load_model(args.model) if args.model else None
    controller = make_controller(scenario, model)
    mode = RunMode(args.mode)
    period_ns = period_ns_of(scenario.period_s)
    params = cn.ControllerParams(
        mode, scenario.period_s, scenario.steps if args.steps is None else args.steps,
        timeout_ns(args.sensor_timeout_ms, period_ns, mode, "--sensor-timeout-ms"),
        start_timeout_ns=positive_ms(args.start_timeout_s * 1e3, "--start-timeout-s"),
        phase=args.phase, supervision=supervision(args, mode, PLANT_STATUS_PERIOD_NS),
        on_actuator_fault=cn.OnActuatorFault(args.on_actuator_fault),
        skip_limit=args.skip_limit or None)
    drive = controller_drive(scenario.actuator, scenario.period_s, params.max_gap_samples,
                             sensor=scenario.sensor, lockstep=mode is RunMode.LOCKSTEP,
                             heartbeat_timeout_ms=args.heartbeat_consumer_ms, rearm=args.rearm)
    rt_options(args)
    check_output_paths(args)

    if not 0 <= args.case < len(scenario.cases):
        from hil.errors import ConfigError
        raise ConfigError(f"--case must be in 0..{len(scenario.cases) - 1}, got {args.case}")
    case = scenario.cases[args.case]
    if args.rerun_every < 1:
        from hil.errors import ConfigError
        raise ConfigError(f"--rerun-every must be >= 1, got {args.rerun_every}")
    log_path = None
    if not args.no_log:
        from logs.recorder import default_log_path
        log_path = Path(args.log) if args.log else default_log_path(scenario.name, args.case)

    # ---- set up the log and progress, open the bus, then start (the bus last: a socket opened
    # before a slow set-up fills with a running stream's frames that the loop must then drain)
    transport = None
    stop, rearm = StopFlag(), StopFlag()
    result = None
    log_error = None          # the recorder failed (disk full ...): the run went on, the summary says so
    try:
        stack = contextlib.ExitStack()
        try:
            with stack:
                say(f"hil control: {scenario.name}, {scenario.controller.kind}, {mode.value}, period "
                    f"{scenario.period_s * 1e3:g} ms, {params.steps} "
                    f"{'cycles' if mode is RunMode.LOCKSTEP else 'slots'}, sensor timeout "
                    f"{params.sensor_timeout_ns / 1e6:g} ms, actuator {scenario.actuator.kind.value}")
                sink, frames, rec = _sinks(args, stack, scenario, model, controller, case, mode, log_path)
                if not args.quiet:        # cycles done and lateness so far, one line on stderr
                    from hil.progress import CycleProgress
                    from logs.recorder import fanout
                    progress = CycleProgress(params.steps, f"hil control {mode.value}")
                    stack.callback(progress.close)
                    sink = fanout(sink, progress)
                _, transport, _ = open_transport(args, "hil control", realtime_now=False,
                                                 fd=scenario.actuator.can_fd)

                def event(kind: str, message: str, code: int, cycle: int) -> None:
                    """A node event (fault, hold, re-arm): said at once and recorded in the log."""
                    say(f"hil control: cycle {cycle}: {kind}: {message}"
                        + (f"; re-arm with: kill -USR1 {os.getpid()}" if kind == "HOLD" else ""))
                    if rec is not None:
                        rec.event(kind, message, code=code, cycle=cycle)

                runner = cn.run_lockstep if mode is RunMode.LOCKSTEP else cn.run_realtime
                enter_realtime(args, "hil control")
                with stop_on_signals(stop, rearm):
                    result = runner(transport, controller, params, stop=stop, sink=sink, frames=frames,
                                    drive=drive, events=event, rearm=rearm)
        except LogError as e:
            if result is None:            # the log could not even start: nothing was sent
                raise
            log_error = str(e)
        if rec is not None:
            st = rec.stats()
            say(f"hil control: log {log_path} ({st.cycles_written} cycles, {st.frames_written} frames"
                + (f"; dropped {st.dropped_cycles} cycles, {st.dropped_frames} frames"
                   if st.dropped_cycles or st.dropped_frames else "") + ")")
            if log_error:
                say(f"hil control: LOGGING STOPPED: {log_error}")
    finally:
        if transport is not None:
            transport.close()
    assert result is not None
    summary = result.summary()
    summary.update({"scenario": scenario.name, "controller": scenario.controller.kind,
                    "period_s": scenario.period_s,
                    "sensor_timeout_ms": params.sensor_timeout_ns / 1e6,
                    "log": None if log_path is None else str(log_path), "log_error": log_error})
    for line in result.summary_lines():
        say(line)
    write_outputs(args, summary, result)
    return result.exit_code


def _sinks(args: argparse.Namespace, stack: contextlib.ExitStack, scenario, model, controller,
           case, mode, log_path):
    """(cycle sink, frame sink, recorder): the MCAP recorder and the live view, as asked."""
    from logs.recorder import fanout, theta_widths

    if log_path is None and not args.rerun:
        return None, None, None
    n_f, n_g = theta_widths(controller, float(case.x0[0]))
    live = None
    if args.rerun:
        viewer, target = live_viewer(args.rerun)
        if viewer is not None:     # serve: stopped when the run ends
            stack.callback(viewer[0].stop)
            say(f"hil control: live view at {viewer[1]}")
        from logs.live import LiveSink
        live = LiveSink(target, n_theta_f=n_f, n_theta_g=n_g, every=args.rerun_every,
                        name=f"{scenario.name} control case {args.case} {case.name}",
                        has_timing=True)
        stack.callback(live.close)
    rec = None
    if log_path is not None:
        from controller.model_file import model_to_dict
        from controller.observer import design_doc_of
        from logs.recorder import Recorder
        if model is None:
            from controller.model_file import load_model
            model = load_model(scenario.controller.model)
        rec = stack.enter_context(Recorder(
            log_path, config_doc=scenario.raw, model_doc=model_to_dict(model),
            design_doc=design_doc_of(controller),
            controller_kind=scenario.controller.kind, n_theta_f=n_f, n_theta_g=n_g,
            source="control", case_index=args.case, case_name=case.name, x0=case.x0,
            period_s=scenario.period_s, on_full="block" if mode.value == "lockstep" else "drop",
            extra_metadata={"mode": mode.value}))
    sink = fanout(None if rec is None else rec.cycle, None if live is None else live.cycle)
    return sink, None if rec is None else rec.frame, rec
