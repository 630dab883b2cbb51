"""The far end of a study's loop, run as its own process: ``python -m hil.studies.peer``.

``echo``: a loop-back node with no plant: every period (absolute deadlines) it sends SENSOR
with a constant angle and the slot as sample, and counts the COMMANDs that come back.
``plant``: the plant emulator's real-time runner (hil.nodes.plant.run_realtime, with the
scenario's actuator), as ``hil emulate`` runs it. Both count COMMANDs by their cycle numbers (lost, duplicated, out of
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


def run_plant(tap: Tap, args: argparse.Namespace, period_ns: int, stop: StopFlag) -> dict[str, Any]:
    from hil.config import load_scenario
    from hil.drives import SafetyParams
    from hil.nodes import plant as pn
    from plant_emulator.emulation import Emulation

    scenario = load_scenario(args.scenario, list(args.overrides))
    case = scenario.cases[args.case]
    params = pn.EmulatorParams(RunMode.REALTIME, period_ns, None,
                               SafetyParams(round(args.watchdog_ms * 1e6)),
                               actuator=scenario.actuator)
    run = pn.run_realtime(tap, Emulation(scenario.plant, scenario.sensor, scenario.period_s),
                          (case.x0[0], case.x0[1]), params, stop=stop)
    return run.summary()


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
    args = ap.parse_args(argv)
    if args.kind == "plant":
        import hil.nodes.plant  # noqa: F401  (imports before the real-time priority)
    stop = StopFlag()
    with stop_on_signals(stop):
        transport = open_bus(parse_bus(args.bus))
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
                doc = run_plant(tap, args, args.period_ns, stop)
        finally:
            transport.close()
    doc.update(tap.report())
    doc.update({"kind": args.kind, "wall_s": time.monotonic() - t0, "rss_bytes": rss_bytes()})
    if args.sent and tap.sent_sensor_ns is not None:
        np.save(args.sent, np.asarray(tap.sent_sensor_ns, dtype=np.int64).reshape(-1, 2))
    Path(args.report).write_text(json.dumps(doc, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
