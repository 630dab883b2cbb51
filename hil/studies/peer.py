"""The far end of a study's loop, run as its own process: ``python -m hil.studies.peer``.

``echo``: a loop-back node with no plant: every period (absolute deadlines) it sends SENSOR
with a constant angle and the slot as sample, and counts the COMMANDs that come back.
``plant``: the emulator of the scenario's actuator in real time, as ``hil emulate`` runs it
(hil.nodes.plant.run_realtime for bench and ODrive, the CiA 402 drive + encoder, the moteus
servo). Both count COMMANDs by their cycle numbers (lost, duplicated, out of
order, late) through a ``Tap``, can drop one SENSOR on purpose (--drop-sensor N: N samples after the
first COMMAND), and write a
JSON report (and, with --sent, each SENSOR's send time) when SIGTERM/SIGINT stops them.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from hil.clock import MONOTONIC
from hil.drives.bench import RxCheck, TxSeq
from hil.nodes.common import RunMode
from hil.signals import StopFlag, stop_on_signals
from hil.protocol import COMMAND_ID, SENSOR_ID, Command, Sensor, encode_sensor
from hil.realtime import FixedRateSchedule, RtOptions, apply_rt, quiet, stats_us
from hil.studies.sequence import DropRule, Tap
from hil.transport import open_bus, parse_bus

ECHO_ANGLE_RAD = 0.0


def rss_bytes(pid: int | str = "self") -> int:
    """Resident set size of a process (from /proc/PID/statm), 0 when it is gone."""
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


@quiet
def run_echo(tap: Tap, period_ns: int, stop: StopFlag) -> dict[str, Any]:
    """SENSOR every period until stopped; COMMANDs are checked (E2E) and counted."""
    rx = RxCheck(frozenset({SENSOR_ID}))
    tx = TxSeq()
    clock = MONOTONIC
    sched = FixedRateSchedule(period_ns, clock.now_ns() + period_ns)
    lateness: list[int] = []
    commands = 0
    while not stop:
        slot, due, woke = sched.wait(clock)
        while True:
            f = tap.poll(woke)
            if f is None:
                break
            if isinstance(rx.check(f.arbitration_id, f.data), Command):
                commands += 1
        lateness.append(woke - due)
        res = encode_sensor(Sensor(ECHO_ANGLE_RAD, slot & 0xFFFF, tx.take(SENSOR_ID)))
        tap.send(res.arbitration_id, res.data, due + period_ns // 2)
        sched.finish(clock.now_ns())
    return {"node": "echo", "ticks": len(lateness), "commands": commands,
            "lateness_us": stats_us(lateness), "overruns": sched.overruns,
            "rejected": dict(rx.rejects), "transport": tap.stats.as_dict()}


def run_plant(tap: Tap, scenario: Any, args: argparse.Namespace, period_ns: int,
              stop: StopFlag) -> dict[str, Any]:
    """The emulator of the scenario's actuator in real time, as ``hil emulate`` runs it: the
    plant-paced runner (bench, ODrive), the SYNC-paced CiA 402 drive + encoder, or the moteus
    servo that answers the controller's queries."""
    from hil.drives import ActuatorKind, SafetyParams
    from plant_emulator.emulation import Emulation

    case = scenario.cases[args.case]
    emulation = Emulation(scenario.plant, scenario.sensor, scenario.period_s)
    x0 = (case.x0[0], case.x0[1])
    safety = SafetyParams(round(args.watchdog_ms * 1e6))
    kind = scenario.actuator.kind
    if kind is ActuatorKind.CIA402:      # its heartbeat consumer is set by the manager (0x1016)
        from hil.drives import cia402_params
        from hil.drives.cia402.runners import AxisParams, run_axis
        return run_axis(tap, emulation, x0, cia402_params(scenario.actuator),
                        AxisParams(period_ns, keep_trace=not args.no_trace), stop=stop).summary()
    if kind is ActuatorKind.MOTEUS:
        from hil.drives.moteus.runners import ServoRunParams, run_servo
        from hil.drives.moteus.servo import ServoParams
        return run_servo(tap, emulation, x0, scenario.actuator,
                         ServoParams.of(scenario.actuator, safety.watchdog_ns, safety.ramp_ns),
                         ServoRunParams(period_ns, False, keep_trace=not args.no_trace), stop=stop).summary()
    from hil.nodes import plant as pn
    params = pn.EmulatorParams(RunMode.REALTIME, period_ns, None, safety, actuator=scenario.actuator,
                               keep_trace=not args.no_trace)
    return pn.run_realtime(tap, emulation, x0, params, stop=stop).summary()


def _load_plant(args: argparse.Namespace) -> tuple[Any, bool]:
    """The scenario, its emulator's modules imported (before the real-time priority), and
    whether its actuator speaks CAN FD (moteus, extended ids)."""
    import importlib

    from hil.config import load_scenario
    from hil.drives import ActuatorKind
    scenario = load_scenario(args.scenario, list(args.overrides))
    kind = scenario.actuator.kind
    importlib.import_module({ActuatorKind.CIA402: "hil.drives.cia402.runners",
                             ActuatorKind.MOTEUS: "hil.drives.moteus.runners"}
                            .get(kind, "hil.nodes.plant"))
    return scenario, scenario.actuator.can_fd


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.studies.peer", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("kind", choices=("echo", "plant"))
    ap.add_argument("--bus", required=True, metavar="INTERFACE:CHANNEL")
    ap.add_argument("--period-ns", type=int, required=True)
    ap.add_argument("--scenario", default="part-a")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--case", type=int, default=0)
    ap.add_argument("--watchdog-ms", type=float, default=100.0)
    ap.add_argument("--rt-priority", type=int)
    ap.add_argument("--cpu", type=int)
    ap.add_argument("--drop-sensor", type=int, metavar="N",
                    help="drop one SENSOR frame on purpose, N samples after the first COMMAND")
    ap.add_argument("--report", required=True, metavar="FILE.json")
    ap.add_argument("--sent", metavar="FILE.npy", help="write (sample, send time ns) of each SENSOR")
    ap.add_argument("--ready", metavar="FILE", help="touch FILE once the bus is open")
    ap.add_argument("--no-trace", action="store_true",
                    help="keep no per-sample trace (a soak: memory stays flat)")
    args = ap.parse_args(argv)
    scenario, fd = _load_plant(args) if args.kind == "plant" else (None, False)
    stop = StopFlag()
    with stop_on_signals(stop):
        transport = open_bus(parse_bus(args.bus), fd=fd, extended=fd)
        apply_rt(RtOptions(args.rt_priority, args.cpu, False))
        drop = None if args.drop_sensor is None else DropRule(SENSOR_ID, args.drop_sensor)
        tap = Tap(transport, MONOTONIC.now_ns, period_ns=args.period_ns, rx_ids=(COMMAND_ID,),
                  drop=drop, keep_sent=args.sent is not None)
        if args.ready:
            Path(args.ready).touch()
        t0 = time.monotonic()
        try:
            if args.kind == "echo":
                doc = run_echo(tap, args.period_ns, stop)
            else:
                doc = run_plant(tap, scenario, args, args.period_ns, stop)
        finally:
            transport.close()
        # still under the signal handlers: the runner's SIGTERM can come while a peer that
        # ended by itself (a CiA 402 drive the manager stopped) writes these, and must not
        # kill it half-way (seen in CI: an empty --sent file, EOFError in the runner)
        doc.update(tap.report())
        doc.update({"kind": args.kind, "wall_s": time.monotonic() - t0, "rss_bytes": rss_bytes()})
        if args.sent and tap.sent_sensor_ns is not None:
            np.save(args.sent, np.asarray(tap.sent_sensor_ns, dtype=np.int64).reshape(-1, 2))
        Path(args.report).write_text(json.dumps(doc, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
