"""The bench over CAN: round-trip latency and the highest loop rate sustained without overrun.

Run: .venv/bin/python bench/bench_can.py [--seconds 10] [--where all|virtual|vcan]

Two set-ups, both with the real nodes (hil.nodes.plant and hil.nodes.controller):
  virtual  in-process over python-can's 'virtual' bus: emulator and controller in two threads
           of one process (python-can's virtual bus does not cross processes; they share the GIL)
  vcan     over SocketCAN vcan0, 'hil emulate' and 'hil control' as two OS processes (SCHED_FIFO
           when permitted); on a host without vcan0 this part re-runs itself inside the
           User-Mode-Linux guest (hil/guest/vcan-guest, one vCPU).
Printed, not asserted:
  * round trip SENSOR sent -> COMMAND received for that sample, measured by the emulator in
    lockstep (the controller answers each frame at once): median and p99 over 5000 cycles;
  * for each loop rate, a real-time run of --seconds (watchdog and sensor timeout 100 ms):
    overruns of both loops, wake lateness; the highest rate at which neither loop overran
    (and every lower rate too), and the highest with at most 1% of the cycles overrunning.
Numbers depend on the load of the machine: a shared 2-core box stalls the guest for ms.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RATES_HZ = (500, 1000, 2000, 3000, 4000, 5000)
TIMEOUT_NS = 100_000_000     # rate trials: the largest watchdog / sensor timeout (100 ms), so a
#                              trial measures the loops' timing, not the timeout policy
SOFT = 0.01                  # the softer criterion: at most 1% of the cycles overran


def _fmt(s: dict[str, float] | None) -> str:
    if not s:
        return "n/a"
    return f"median {s['median']:7.1f} us  p99 {s['p99']:7.1f} us  max {s['max']:8.1f} us"


def _period_set(rate: int) -> list[str]:
    return [f"period_s={1.0 / rate!r}"]


# ------------------------------------------------------------------------------- virtual

def _virtual_pair(mode: str, steps: int, overrides: list[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    from hil.config import load_scenario, make_controller
    from hil.nodes import controller as cn
    from hil.nodes.common import RunMode, default_timeout_ns
    from hil.transport import BusSpec, open_bus
    from hil.drives import SafetyParams
    from hil.nodes import plant as pn
    from plant_emulator.emulation import Emulation

    sc = load_scenario("part-a", overrides)
    period_ns = round(sc.period_s * 1e9)
    rm = RunMode(mode)
    timeout = default_timeout_ns(period_ns, True) if rm is RunMode.LOCKSTEP else TIMEOUT_NS
    channel = f"bench-{os.getpid()}-{time.monotonic_ns()}"
    eb, cb = open_bus(BusSpec("virtual", channel)), open_bus(BusSpec("virtual", channel))
    ctl = make_controller(sc)
    ep = pn.EmulatorParams(rm, period_ns, None if rm is RunMode.REALTIME else steps,
                           SafetyParams(timeout))
    cp = cn.ControllerParams(rm, sc.period_s, steps, timeout)
    out: dict[str, Any] = {}
    from hil.signals import StopFlag
    stop = StopFlag()

    def emulator() -> None:
        runner = pn.run_lockstep if rm is RunMode.LOCKSTEP else pn.run_realtime
        out["e"] = runner(eb, Emulation(sc.plant, sc.sensor, sc.period_s),
                          (sc.cases[0].x0[0], sc.cases[0].x0[1]), ep, stop=stop)

    th = threading.Thread(target=emulator)
    th.start()
    c = (cn.run_lockstep if rm is RunMode.LOCKSTEP else cn.run_realtime)(cb, ctl, cp)
    stop.set("end of the controller's run")
    th.join()
    eb.close()
    cb.close()
    return out["e"].summary(), c.summary()


def bench_virtual(seconds: float) -> None:
    print("\n== in-process, python-can virtual bus (two threads, one process; GIL switch "
          "interval 0.1 ms) ==")
    sys.setswitchinterval(1e-4)   # the default 5 ms would let one loop hold the other off
    e, c = _virtual_pair("lockstep", 5000, [])
    print(f"round trip SENSOR -> COMMAND (lockstep, 5000 cycles): {_fmt(e['round_trip_us'])}")
    _rates(lambda rate: _virtual_pair("realtime", int(rate * seconds), _period_set(rate)), seconds)


# ------------------------------------------------------------------------------- vcan

def _vcan_pair(mode: str, steps: int, overrides: list[str], tmp: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    from hil.bench import run_pair

    argv = ["part-a"] + [x for o in overrides for x in ("--set", o)]
    prio = 50 if os.geteuid() == 0 else None
    rt = mode == "realtime"
    ms = str(TIMEOUT_NS / 1e6)
    pair = run_pair(argv, 0, mode, "socketcan:vcan0", tmp, steps=steps,
                    rt_priority=prio if rt else None,
                    emulator_args=["--watchdog-ms", ms] if rt else (),
                    controller_args=["--sensor-timeout-ms", ms] if rt else ())
    return pair.emulator, pair.controller


def bench_vcan(seconds: float) -> None:
    from hil.transport import vcan_present

    if not vcan_present():
        print("\n== SocketCAN vcan0: not on this kernel; re-running this part inside the "
              "User-Mode-Linux guest (hil/guest/vcan-guest) ==", flush=True)
        script = ROOT / "hil" / "guest" / "vcan-guest"
        from hil.guest import priority_prefix
        prio = priority_prefix()
        rc = subprocess.run([*prio, "bash", str(script), "--", sys.executable, __file__,
                             "--where", "vcan", "--seconds", str(seconds)], cwd=ROOT).returncode
        if rc:
            print(f"(the guest run ended with status {rc})")
        return
    where = "inside the UML guest, one vCPU" if os.environ.get("HIL_GUEST") == "uml" else "host"
    print(f"\n== SocketCAN vcan0 ({where}): 'hil emulate' + 'hil control', two processes "
          f"{'(SCHED_FIFO 60/50)' if os.geteuid() == 0 else ''} ==", flush=True)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        e, c = _vcan_pair("lockstep", 5000, [], tmp)
        print(f"round trip SENSOR -> COMMAND (lockstep, 5000 cycles): {_fmt(e.get('round_trip_us'))}")
        print(f"  controller: wake after SENSOR arrival {_fmt(c.get('lateness_us'))}")
        _rates(lambda rate: _vcan_pair("realtime", int(rate * seconds), _period_set(rate), tmp),
               seconds)


# ------------------------------------------------------------------------------- rates

def _rates(run: Any, seconds: float) -> None:
    best = soft = None
    chain = True
    for rate in RATES_HZ:
        t0 = time.perf_counter()
        e, c = run(rate)
        wall = time.perf_counter() - t0
        if not c:
            print(f"  {rate:5d} Hz: the run failed")
            break
        slots = max(1, int(rate * seconds))
        overruns = (c.get("overruns") or 0) + (e.get("overruns") or 0)
        healthy = c.get("exit_code") == 0 and c.get("fault") in ("NONE", None)
        print(f"  {rate:5d} Hz, {seconds:g} s: controller overruns {c.get('overruns')} "
              f"(skipped {c.get('skipped_slots')}), emulator overruns {e.get('overruns')}, "
              f"watchdog trips {e.get('watchdog_trips')}, {c.get('reason')}; wake lateness "
              f"{_fmt(c.get('lateness_us'))}; sensor->command "
              f"{_fmt(c.get('sensor_to_command_us'))}  [{wall:.0f} s]", flush=True)
        if healthy and overruns == 0 and chain:
            best = rate           # every rate up to this one ran without an overrun
        else:
            chain = False
        if not healthy or overruns > slots * SOFT:
            if rate >= 1000:   # always try the bench's default rate, 1 kHz
                break
            continue
        soft = rate
    print(f"highest loop rate sustained for {seconds:g} s with no overrun in either loop: "
          f"{'none of the rates tried' if best is None else f'{best} Hz'}; with at most "
          f"{SOFT:.0%} of the cycles overrunning: {'none' if soft is None else f'{soft} Hz'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each rate trial")
    ap.add_argument("--where", choices=("all", "virtual", "vcan"), default="all")
    args = ap.parse_args()
    if args.where in ("all", "virtual"):
        bench_virtual(args.seconds)
    if args.where in ("all", "vcan"):
        bench_vcan(args.seconds)


if __name__ == "__main__":
    main()
