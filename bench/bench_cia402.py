"""CiA 402 over CANopen beside the bench profile, measured side by side in one run.

Run: .venv/bin/python bench/bench_cia402.py [--seconds 20] [--rt-seconds 10]
                                            [--where all|inprocess|netns|vcan]

  inprocess  * lockstep Part A (--seconds of plant time) over python-can's virtual bus, the
               emulator and the controller node in two threads of one process: the wall time
               of the cia402 drive against the bench profile (goal: at most 2x);
             * per-cycle protocol work of both sides, median over many cycles: cia402 = SYNC
               + RPDO1 built and the three TPDOs unpacked (controller), the TPDOs packed and
               RPDO1 applied (drive, encoder); bench = SENSOR and COMMAND encoded and decoded
               with their E2E checks (goal: at most 3x);
  netns      1 kHz real time for --rt-seconds over udp_multicast inside a private network
             namespace this script creates (unshare -n; multicast never leaves it):
             'hil emulate' + 'hil control', both profiles; overruns (goal: at most 1 %)
             and wake lateness side by side;
  vcan       the same over SocketCAN vcan0 (the User-Mode-Linux guest when the host has none).
A goal missed is said so and the script exits 1.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
GOALS = {"lockstep_ratio": 2.0, "protocol_ratio": 3.0, "overrun_fraction": 0.01}
missed: list[str] = []
TIMEOUT_NS = 10_000_000_000   # lockstep timeouts: this measures wall time, not the timeout policy


def _goal(name: str, value: float, limit: float, what: str) -> None:
    ok = value <= limit
    print(f"  {what}: {value:.3g} (goal <= {limit:g}) {'ok' if ok else 'MISSED'}", flush=True)
    if not ok:
        missed.append(f"{what} {value:.3g} > {limit:g}")


# ------------------------------------------------------------------------------ in process

def _lockstep_wall(kind: str, steps: int) -> float:
    """Wall time of one lockstep Part A run of ``steps`` cycles on actuator ``kind``, both nodes
    over python-can's virtual bus in two threads (hil.virtual_pair; the ODrive and moteus
    benches use it too)."""
    from hil.config import load_scenario, make_controller
    from hil.virtual_pair import PairParams, run_virtual_pair

    sc = load_scenario("part-a", [f"actuator.kind={kind!r}"])
    controller = make_controller(sc)
    t0 = time.perf_counter()
    run, plant = run_virtual_pair(sc, 0, controller, PairParams(steps, TIMEOUT_NS, TIMEOUT_NS))
    wall = time.perf_counter() - t0
    if run.exit_code or len(run.u) != steps:
        raise SystemExit(f"{kind} lockstep run failed: {run.reason}; plant: {plant.reason}")
    return wall


def _per_cycle_us(repeats: int) -> tuple[float, float]:
    """(cia402, bench) median per-cycle protocol work in us, both sides of the link."""
    import canopen

    from hil.config import load_scenario
    from hil.drives import cia402_params, controller_drive
    from hil.drives.bench import BenchDrive, BenchEmulator
    from hil.drives import SafetyParams
    from hil.drives.cia402.devices import EmulatedAxis
    from hil.drives.cia402.manager import Cia402Manager
    from hil.transport import RxFrame
    from plant_emulator.emulation import Emulation

    sc = load_scenario("part-a", ["actuator.kind='cia402'"])
    cia = cia402_params(sc.actuator)
    # both sides on one in-process network: configured exactly as the manager does it
    import can
    bus_d, bus_m = can.Bus(interface="virtual", channel="pc"), can.Bus(interface="virtual", channel="pc")
    net_d = canopen.Network(bus_d)
    axis = EmulatedAxis(lambda i, d: bus_d.send(can.Message(arbitration_id=i, data=d,
                                                            is_extended_id=False)),
                        Emulation(sc.plant, sc.sensor, sc.period_s), (0.1, 0.0), cia, net_d)
    net_d.connect()
    axis.boot()
    drive = controller_drive(sc.actuator, sc.period_s, 100, sensor=sc.sensor, lockstep=True)
    mgr = Cia402Manager(bus_m, cia)
    mgr.bring_up(1000, lockstep=True)
    drive.mgr = mgr  # type: ignore[attr-defined]
    drive._t1, drive._t2, drive._te = mgr.tpdo1.cob_id, mgr.tpdo2.cob_id, mgr.enc_tpdo.cob_id  # type: ignore[attr-defined,union-attr]
    drive._u1, drive._u2, drive._ue = mgr.tpdo1.unpack, mgr.tpdo2.unpack, mgr.enc_tpdo.unpack  # type: ignore[attr-defined,union-attr]
    drive._hot = mgr.hot_ids  # type: ignore[attr-defined]
    net_d.notifier.stop(2.0)  # type: ignore[union-attr]
    net_d.notifier = None
    dev, enc = axis.drive, axis.encoder
    dev.compile()
    enc.compile()
    rpdo_id = mgr.rpdo.cob_id  # type: ignore[union-attr]

    def cia_cycle(k: int) -> None:
        (sync,) = drive.begin_cycle(k)                    # controller: SYNC
        dev.sample_counter = enc.sample_counter = sync[1][0]
        frames = dev.tpdo_frames() + enc.tpdo_frames()    # devices: TPDOs packed
        for cob, data in frames:                          # controller: TPDOs unpacked
            drive.on_frame(RxFrame(cob, data, 0, 0))
        (rp,) = drive.setpoint(12.5, k)                   # controller: RPDO1
        dev.on_rpdo_frame(rp[0], rp[1], 0.0)              # drive: RPDO1 received
        dev.on_sync(0)                                    # ... and applied at the SYNC

    bench_c, bench_e = BenchDrive(), BenchEmulator(SafetyParams(1_000_000_000))

    def bench_cycle(k: int) -> None:
        for cob, data in bench_e.measurement_frames(0.1, k):   # plant: SENSOR encoded
            bench_c.on_frame(RxFrame(cob, data, 0, 0))          # controller: decoded, E2E
        for cob, data in bench_c.setpoint(12.5, k):             # controller: COMMAND
            bench_e.on_frame(cob, data, 0, 0)                   # plant: decoded, E2E

    def median_us(fn: Any) -> float:
        samples = []
        k = 0
        for _ in range(15):
            t0 = time.perf_counter_ns()
            for _ in range(repeats):
                fn(k)
                k += 1
            samples.append((time.perf_counter_ns() - t0) / repeats / 1e3)
        return statistics.median(samples)

    try:
        cia_cycle(0)
        res = []
        for _ in range(3):   # interleaved, so both see the same load
            res.append((median_us(cia_cycle), median_us(bench_cycle)))
        return statistics.median(r[0] for r in res), statistics.median(r[1] for r in res)
    finally:
        axis.stop()
        mgr.close()
        bus_d.shutdown()
        bus_m.shutdown()


def bench_inprocess(seconds: float) -> None:
    print("== in process, python-can virtual bus (two threads; GIL switch interval 0.1 ms) ==",
          flush=True)
    sys.setswitchinterval(1e-4)
    steps = int(round(seconds * 1000))
    walls: dict[str, list[float]] = {"bench": [], "cia402": []}
    for _ in range(2):   # interleaved
        for kind in ("bench", "cia402"):
            walls[kind].append(_lockstep_wall(kind, steps))
            print(f"  lockstep {seconds:g} s Part A, {kind}: {walls[kind][-1]:.2f} s wall", flush=True)
    b, c = statistics.median(walls["bench"]), statistics.median(walls["cia402"])
    print(f"lockstep {steps} cycles: bench {b:.2f} s, cia402 {c:.2f} s (medians of 2)")
    _goal("lockstep_ratio", c / b, GOALS["lockstep_ratio"], "cia402 / bench lockstep wall time")
    cia, bench = _per_cycle_us(500)
    print(f"per-cycle protocol work (both sides): cia402 {cia:.1f} us, bench {bench:.1f} us")
    _goal("protocol_ratio", cia / bench, GOALS["protocol_ratio"], "cia402 / bench per-cycle work")


# ------------------------------------------------------------------------------ real time

def _rt_pair(kind: str, bus: str, seconds: float, tmp: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    from hil.bench import run_pair

    steps = int(seconds * 1000)
    prio = 50 if os.geteuid() == 0 else None
    scenario = ["part-a", "--actuator", kind]
    # the loops' timing is measured, not the timeout policy: timeouts as long as allowed
    ctl_args = ["--sensor-timeout-ms", "1000", "--peer-timeout-ms", "1000",
                "--skip-limit", "0"]   # measure the whole run: overruns never stop it here
    if kind == "cia402":   # the emulator runs until the manager's NMT stop
        ctl_args += ["--steps", str(steps), "--heartbeat-consumer-ms", "1000"]
        pair = run_pair(scenario, 0, "realtime", bus, tmp / kind, rt_priority=prio,
                        controller_args=ctl_args, timeout_s=seconds * 5 + 120)
    else:                  # moteus: its own watchdog only (it has no heartbeat to watch)
        emu_args = ["--watchdog-ms", "100"] + ([] if kind == "moteus" else ["--peer-timeout-ms", "1000"])
        pair = run_pair(scenario, 0, "realtime", bus, tmp / kind, steps=steps, rt_priority=prio,
                        emulator_args=emu_args, controller_args=ctl_args, timeout_s=seconds * 5 + 120)
    return pair.emulator, pair.controller


def _fmt(s: dict[str, float] | None) -> str:
    if not s:
        return "n/a"
    return f"median {s['median']:.1f} us, p99 {s['p99']:.1f} us, max {s['max']:.1f} us"


def bench_realtime(bus: str, where: str, seconds: float, profile: str = "cia402") -> None:
    """1 kHz real time of ``profile`` beside the bench profile (the CiA 402, moteus and ODrive
    benches); the overrun fraction of ``profile`` is the goal."""
    print(f"== 1 kHz real time, {seconds:g} s, {where} ({bus}): 'hil emulate' + 'hil control' ==",
          flush=True)
    with tempfile.TemporaryDirectory() as d:
        for kind in ("bench", profile):
            e, c = _rt_pair(kind, bus, seconds, Path(d))
            cycles, overruns = c.get("cycles") or 0, c.get("overruns") or 0
            skipped = c.get("skipped_slots") or 0
            slots = cycles + skipped
            # an overrun that skips n slots is one overrun: the fraction is of the cycles run,
            # and the slots that got no cycle at all are quoted beside it
            over = overruns / max(cycles, 1)
            print(f"  {kind:6s}: {c.get('reason')}; cycles {cycles}, overruns {overruns} "
                  f"({100 * over:.2f} % of the cycles), slots skipped {skipped} "
                  f"({100 * skipped / max(slots, 1):.2f} % of {slots}), stale "
                  f"{c.get('stale_sensor_cycles')}; wake lateness {_fmt(c.get('lateness_us'))}; "
                  f"sensor -> command {_fmt(c.get('sensor_to_command_us'))}; compute "
                  f"{_fmt(c.get('compute_us'))}", flush=True)
            if c.get("exit_code") != 0:
                missed.append(f"{kind} {where}: the run did not complete ({c.get('reason')})")
                print(f"  {kind}: the run did not complete: MISSED")
            if kind == profile:
                _goal("overrun_fraction", over, GOALS["overrun_fraction"],
                      f"{profile} overrun fraction ({where})")


def _in_netns(seconds: float) -> None:
    """Re-run the netns part of this script in a private network namespace."""
    if os.environ.get("HIL_BENCH_NETNS") == "1":
        from hil.bench import MULTICAST_BUS
        bench_realtime(MULTICAST_BUS, "private network namespace", seconds)
        return
    setup = "ip link set lo up && ip route add 224.0.0.0/4 dev lo && "
    cmd = ["unshare", "-n", "sh", "-c",
           setup + f"HIL_BENCH_NETNS=1 exec {sys.executable} {__file__} --where netns "
           f"--rt-seconds {seconds} --report-missed"]
    rc = subprocess.run(cmd, cwd=ROOT).returncode
    if rc:
        missed.append(f"netns part exited {rc}")


def _in_vcan(seconds: float, profile: str = "cia402", script: str = __file__) -> None:
    """bench_realtime over vcan0: here when this kernel has it, else ``script --where vcan`` in
    the User-Mode-Linux guest."""
    from hil.transport import vcan_present
    if vcan_present():
        bench_realtime("socketcan:vcan0", "SocketCAN vcan0" + (
            " in the UML guest" if os.environ.get("HIL_GUEST") == "uml" else ""), seconds, profile)
        return
    from hil.guest import priority_prefix, run_in_guest
    prio = " ".join(priority_prefix()) or "no real-time priority (refused)"
    print(f"== vcan0 not on this kernel: re-running in the User-Mode-Linux guest ({prio} on the "
          "host, as the tests run it) ==", flush=True)
    os.chdir(ROOT)
    rc = run_in_guest([sys.executable, script, "--where", "vcan", "--rt-seconds", str(seconds),
                       "--report-missed"])
    if rc:
        missed.append(f"vcan part exited {rc}")


def finish(report_missed: bool) -> int:
    """The exit status of a bench: 1 when a goal was missed (each is listed)."""
    if missed:
        print("goals missed: " + "; ".join(missed))
        return 1
    if not report_missed:       # a part re-run in the guest or a namespace: its caller says it
        print("all goals met")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="lockstep run length (plant s)")
    ap.add_argument("--rt-seconds", type=float, default=10.0, help="real-time run length")
    ap.add_argument("--where", choices=("all", "inprocess", "netns", "vcan"), default="all")
    ap.add_argument("--report-missed", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.where in ("all", "inprocess"):
        bench_inprocess(args.seconds)
    if args.where in ("all", "netns"):
        _in_netns(args.rt_seconds)
    if args.where in ("all", "vcan"):
        _in_vcan(args.rt_seconds)
    return finish(args.report_missed)


if __name__ == "__main__":
    sys.exit(main())
