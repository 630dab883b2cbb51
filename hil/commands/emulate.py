"""Run the plant emulator as a CAN node (the actuator side of the bench).

The pendulum of SCENARIO starts from the x0 of case N (--case) and talks to the controller
only through CAN frames (hil/protocol/bench.dbc): it sends PLANT_TRUTH and SENSOR every
sample and PLANT_STATUS every 10 ms (and at once on every state change), and obeys COMMAND.

Modes:
  lockstep  advance the plant exactly one period per valid COMMAND answering the current
            sample, then send the next SENSOR: the run is bit-reproducible and independent of
            timing (its commands equal 'hil sim', which passes values through the same codec).
            The SENSOR frame is re-sent every --resend-ms while no answer comes.
  realtime  integrate against the monotonic clock and send SENSOR at the scenario's rate on
            absolute deadlines, applying the latest valid COMMAND from the moment it arrives
            (zero-order hold). The plant is held at x0 until the first RUN command.

Watchdog: no valid COMMAND for --watchdog-ms (default 5 periods, at most 100 ms; 1 s in
lockstep, where a wall-clock bound must not change the outcome) -> safe state: the force
ramps to zero over --ramp-ms, the fault (WATCHDOG_TIMEOUT) is latched and PLANT_STATUS says
so, until a REARM command. A SAFE_STOP command latches the same state with fault NONE.
Invalid frames (bad CRC, stale or skipped counter, wrong length, unknown id or mode, and
frames with the plant's own ids sent by someone else) are rejected and counted.

Faults: the scenario's [[fault]] entries act here (README, "Fault injection"): plant faults
through the emulation, bus faults on this node's traffic in both directions (lockstep: by
sample; realtime: by time since the first COMMAND, start_s / duration_s). Process faults
(bus_down, node_stop, node_kill) are the campaign runner's and are refused here.

At the end (steps done, or SIGINT/SIGTERM) it sends a last PLANT_STATUS and prints a summary.
Exit status: 0 = completed or stopped cleanly, 1 = ended without a controller (start timeout)
or with the plant diverged, 2 = configuration or bus error (nothing was sent).
"""

from __future__ import annotations

import argparse
from typing import Any

from hil.commands import add_scenario_arguments, scenario_overrides
from hil.commands._bench import (
    add_bus_arguments,
    add_mode_argument,
    add_output_arguments,
    add_rt_arguments,
    add_steps_argument,
    add_supervision_arguments,
    check_output_paths,
    open_transport,
    period_ns_of,
    positive_ms,
    rt_options,
    say,
    supervision,
    timeout_ns,
    write_outputs,
)

MOTEUS_DEFAULT_TIMEOUT_NS = 100_000_000   # moteus' servo.default_timeout_s (0.1 s)
HELP = "run the plant emulator as a CAN node (lockstep or real time, with a watchdog)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_scenario_arguments(p)
    p.add_argument("--case", type=int, default=0, metavar="N",
                   help="which of the scenario's [[cases]] gives x0 (0-based; default 0)")
    add_mode_argument(p)
    add_bus_arguments(p)
    add_steps_argument(p, "plant samples to run, counted from the first command; 0 = until "
                          "stopped")
    p.add_argument("--watchdog-ms", type=float, metavar="MS",
                   help="safe state after this long without a valid COMMAND (default: 5 periods, "
                        "at most 100 ms; 1000 in lockstep)")
    p.add_argument("--ramp-ms", type=float, default=50.0, metavar="MS",
                   help="in the safe state the force ramps to zero over this plant time "
                        "(default %(default)s; 0 = at once)")
    p.add_argument("--resend-ms", type=float, default=50.0, metavar="MS",
                   help="lockstep: re-send the SENSOR frame this often while no answer comes "
                        "(default %(default)s)")
    p.add_argument("--start-timeout-s", type=float, metavar="S",
                   help="give up (exit 1) when no command at all arrives within S seconds "
                        "(default: wait until stopped)")
    p.add_argument("--no-truth", action="store_true",
                   help="do not send PLANT_TRUTH frames (the true state, for logging only)")
    p.add_argument("--fault-at-sample", type=int, metavar="N",
                   help="cia402 and moteus only: the emulated drive faults at plant sample N "
                        "(cia402: EMCY 0x2310, over-current; moteus: mode 1, fault 33, motor "
                        "driver) - a test of the controller's fault handling")
    add_supervision_arguments(p, "controller")
    add_output_arguments(p)
    add_rt_arguments(p)


def run(args: argparse.Namespace) -> int:
    from hil.config import load_scenario
    from hil.errors import ConfigError
    from hil.drives import SafetyParams
    from hil.drives.bench import CONTROLLER_STATUS_PERIOD_NS
    from hil.nodes import plant as pn
    from hil.nodes.common import RunMode
    from hil.signals import StopFlag, stop_on_signals
    from plant_emulator.emulation import Emulation

    # ---- validate everything
    scenario = load_scenario(args.scenario, scenario_overrides(args))
    if args.model:
        from controller.model_file import load_model
        load_model(args.model)  # same arguments as 'hil control'; the plant does not use it
    if not 0 <= args.case < len(scenario.cases):
        raise ConfigError(f"--case must be in 0..{len(scenario.cases) - 1} for scenario "
                          f"{scenario.name}, got {args.case}")
    case = scenario.cases[args.case]
    mode = RunMode(args.mode)
    period_ns = period_ns_of(scenario.period_s)
    steps = scenario.steps if args.steps is None else args.steps
    if steps < 0:
        raise ConfigError(f"--steps must be >= 0, got {steps}")
    node_params = SafetyParams(
        timeout_ns(args.watchdog_ms, period_ns, mode, "--watchdog-ms"),
        positive_ms(args.ramp_ms, "--ramp-ms", allow_zero=True))
    start_timeout = None
    if args.start_timeout_s is not None:
        start_timeout = positive_ms(args.start_timeout_s * 1e3, "--start-timeout-s")
    params = pn.EmulatorParams(mode, period_ns, steps or None, node_params,
                               resend_ns=positive_ms(args.resend_ms, "--resend-ms"),
                               start_timeout_ns=start_timeout, send_truth=not args.no_truth,
                               actuator=scenario.actuator,
                               supervision=supervision(args, mode, CONTROLLER_STATUS_PERIOD_NS))
    from hil.faults.spec import BUS_KINDS, PROCESS_KINDS, plant_faults
    for i, f in enumerate(scenario.faults):
        if f.kind in PROCESS_KINDS:
            raise ConfigError(f"fault[{i}].kind {f.kind.value} acts on a process or the interface; "
                              "hil campaign applies it, hil emulate cannot")
        if f.kind in BUS_KINDS:
            f.window(period_ns, mode is RunMode.LOCKSTEP)   # lockstep refuses time positions
    rt_options(args)
    check_output_paths(args)
    emulation = Emulation(scenario.plant, scenario.sensor, scenario.period_s,
                          plant_faults(scenario.faults, scenario.period_s))
    from hil.drives import ActuatorKind
    if scenario.actuator.kind is ActuatorKind.CIA402:
        return _run_cia402(args, scenario, case, emulation, period_ns, start_timeout)
    if scenario.actuator.kind is ActuatorKind.MOTEUS:
        return _run_moteus(args, scenario, case, emulation, period_ns, start_timeout, node_params,
                           steps)
    if args.fault_at_sample is not None:
        raise ConfigError("--fault-at-sample needs --actuator cia402 or moteus")

    # ---- open the bus, then start
    transport = _with_faults(open_transport(args, "hil emulate")[1], scenario,
                             mode is RunMode.LOCKSTEP, period_ns)
    stop = StopFlag()
    try:
        say(f"hil emulate: {scenario.name} case {args.case} ({case.name}), {mode.value}, period "
            f"{scenario.period_s * 1e3:g} ms, {'until stopped' if not steps else f'{steps} samples'}, "
            f"watchdog {node_params.watchdog_ns / 1e6:g} ms, actuator {scenario.actuator.kind.value}")
        runner = pn.run_lockstep if mode is RunMode.LOCKSTEP else pn.run_realtime
        with stop_on_signals(stop):
            result = runner(transport, emulation, (case.x0[0], case.x0[1]), params, stop=stop)
    finally:
        transport.close()
    summary = _summary(result, scenario, args, case, emulation, transport)
    summary["watchdog_ms"] = node_params.watchdog_ns / 1e6
    for line in result.summary_lines():
        say(line)
    write_outputs(args, summary, result)
    if result.reason.startswith(("no command", "plant state")):
        return 1
    return 0


def _with_faults(transport: Any, scenario: Any, lockstep: bool, period_ns: int) -> Any:
    """The transport with the scenario's bus faults on it (on the frames of its actuator's
    protocol, hil.drives.wire_frames), or as it is when it has none."""
    from hil.drives import wire_frames
    from hil.faults.spec import BUS_KINDS
    bus_faults = [f for f in scenario.faults if f.kind in BUS_KINDS]
    if not bus_faults:
        return transport
    from hil.faults.bus import FaultyTransport
    return FaultyTransport(transport, bus_faults, lockstep=lockstep, period_ns=period_ns,
                           node="plant", frames=wire_frames(scenario.actuator, lockstep))


def _summary(result: Any, scenario: Any, args: argparse.Namespace, case: Any, emulation: Any,
             transport: Any) -> dict[str, Any]:
    """The run's --report: its summary, the case, and what each fault touched."""
    summary = result.summary()
    summary.update({"scenario": scenario.name, "case": args.case, "x0": list(case.x0),
                    "period_s": scenario.period_s,
                    "faults": [{"fault": i, "kind": f.kind.value, "samples_affected": n}
                               for i, (f, n) in enumerate(zip(emulation.faults, emulation.affected))]
                              + (transport.summary() if hasattr(transport, "summary") else [])})
    return summary


def _run_cia402(args: argparse.Namespace, scenario, case, emulation, period_ns: int,
                start_timeout: int | None) -> int:
    """The SYNC-paced CiA 402 drive + CiA 406 encoder (hil.drives.cia402.runners.run_axis):
    the same loop in both modes; the manager configures the heartbeat consumer (0x1016), so
    --watchdog-ms, --ramp-ms (0x6087 is the ramp) and --resend-ms do not apply."""
    from hil.drives import cia402_params
    from hil.drives.cia402.runners import AxisParams, run_axis
    from hil.signals import StopFlag, stop_on_signals

    params = AxisParams(period_ns, start_timeout_ns=start_timeout,
                        fault_at_sample=args.fault_at_sample, steps=args.steps or None,
                        lockstep=args.mode == "lockstep")
    cia = cia402_params(scenario.actuator)
    transport = _with_faults(open_transport(args, "hil emulate")[1], scenario,
                             args.mode == "lockstep", period_ns)
    stop = StopFlag()
    try:
        say(f"hil emulate: {scenario.name} case {args.case} ({case.name}), cia402 drive node "
            f"{cia.drive_node_id} + encoder node {cia.encoder_node_id}, SYNC-paced "
            f"({args.mode}), period {scenario.period_s * 1e3:g} ms")
        with stop_on_signals(stop):
            result = run_axis(transport, emulation, (case.x0[0], case.x0[1]), cia, params,
                              stop=stop)
    finally:
        transport.close()
    summary = _summary(result, scenario, args, case, emulation, transport)
    for line in result.summary_lines():
        say(line)
    write_outputs(args, summary, result)
    return result.exit_code


def _run_moteus(args: argparse.Namespace, scenario, case, emulation, period_ns: int,
                start_timeout: int | None, safety, steps: int) -> int:
    """The emulated moteus servo (hil.drives.moteus.runners.run_servo) on a CAN FD bus:
    --watchdog-ms is its servo.default_timeout_s (default in real time: moteus' 100 ms),
    --ramp-ms the torque ramp of its position timeout; --resend-ms and --no-truth do not apply
    (it only answers queries)."""
    from hil.drives.moteus.runners import ServoRunParams, run_servo
    from hil.drives.moteus.servo import ServoParams
    from hil.signals import StopFlag, stop_on_signals

    watchdog_ns = safety.watchdog_ns
    if args.watchdog_ms is None and args.mode == "realtime":
        watchdog_ns = MOTEUS_DEFAULT_TIMEOUT_NS    # moteus' own servo.default_timeout_s
    servo = ServoParams.of(scenario.actuator, watchdog_ns, safety.ramp_ns)
    params = ServoRunParams(period_ns, args.mode == "lockstep", steps=steps or None,
                            start_timeout_ns=start_timeout, fault_at_sample=args.fault_at_sample)
    transport = _with_faults(open_transport(args, "hil emulate", fd=True)[1], scenario,
                             args.mode == "lockstep", period_ns)
    stop = StopFlag()
    try:
        say(f"hil emulate: {scenario.name} case {args.case} ({case.name}), moteus servo id "
            f"{servo.servo_id} on CAN FD, {args.mode}, period {scenario.period_s * 1e3:g} ms, "
            f"watchdog {servo.watchdog_ns / 1e6:g} ms")
        with stop_on_signals(stop):
            result = run_servo(transport, emulation, (case.x0[0], case.x0[1]), scenario.actuator,
                               servo, params, stop=stop)
    finally:
        transport.close()
    summary = _summary(result, scenario, args, case, emulation, transport)
    for line in result.summary_lines():
        say(line)
    write_outputs(args, summary, result)
    return result.exit_code
