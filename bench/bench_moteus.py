"""moteus over CAN FD beside the bench profile, measured side by side in one run.

Run: .venv/bin/python bench/bench_moteus.py [--seconds 20] [--rt-seconds 10] [--repeats 2]
                                            [--where all|inprocess|vcan]

  inprocess  * lockstep Part A (--seconds of plant time) over python-can's virtual bus (CAN FD
               frames for moteus), the emulator and the controller node in two threads of one
               process: the wall time of the moteus drive against the bench profile, runs
               interleaved (goal: at most 2x);
             * per-cycle protocol work of both sides, median over many cycles: moteus = query
               (built once by the moteus library), the emulated servo's reply, parsed by the
               library's parse precompiled (hil.drives.moteus.compiled; its parse_reply beside it),
               the position command built by the library and decoded by the servo;
               bench = SENSOR and COMMAND encoded and decoded with their E2E checks;
  vcan       1 kHz real time for --rt-seconds over SocketCAN vcan0 at the CAN FD MTU ('hil
             emulate' + 'hil control', both profiles, the User-Mode-Linux guest at a real-time
             priority when the host has no vcan0): overruns (goal: at most 1 %) and wake
             lateness side by side.
A goal missed is said so and the script exits 1. The helpers shared with the CiA 402 bench
(the bench profile's lockstep run, the real-time pair, the goal bookkeeping) are imported
from bench_cia402.py.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
import bench_cia402 as shared  # noqa: E402  (the bench profile's runs, _goal, missed, _fmt)

GOALS = {"lockstep_ratio": 2.0, "overrun_fraction": 0.01}
TIMEOUT_NS = shared.TIMEOUT_NS


def _per_cycle_us(repeats: int) -> tuple[float, float]:
    """(moteus, bench) median per-cycle protocol work in us, both sides of the link."""
    from hil.config import load_scenario
    from hil.drives import SafetyParams, controller_drive
    from hil.drives.bench import BenchDrive, BenchEmulator
    from hil.drives.moteus.servo import MoteusServo, ServoParams
    from hil.transport import RxFrame

    sc = load_scenario("part-a", ["actuator.kind='moteus'"])
    drive = controller_drive(sc.actuator, sc.period_s, 100)
    servo = MoteusServo(ServoParams.of(sc.actuator, TIMEOUT_NS))

    def moteus_cycle(k: int) -> None:
        (q,) = drive.begin_cycle(k)                           # controller: query
        out = servo.handle(q[0], q[1], 0, 0)                  # servo: decoded, reply built
        assert out.reply is not None
        drive.on_frame(RxFrame(out.reply[0], out.reply[1], 0, 0, True))   # parsed (library)
        (c,) = drive.setpoint(12.5, k)                        # command built (library)
        servo.handle(c[0], c[1], 0, 0)                        # servo: decoded, applied

    bench_c, bench_e = BenchDrive(), BenchEmulator(SafetyParams(1_000_000_000))

    def bench_cycle(k: int) -> None:
        for cob, data in bench_e.measurement_frames(0.1, k):
            bench_c.on_frame(RxFrame(cob, data, 0, 0))
        for cob, data in bench_c.setpoint(12.5, k):
            bench_e.on_frame(cob, data, 0, 0)

    def median_us(fn: Any) -> float:
        samples, k = [], 0
        for _ in range(15):
            t0 = time.perf_counter_ns()
            for _ in range(repeats):
                fn(k)
                k += 1
            samples.append((time.perf_counter_ns() - t0) / repeats / 1e3)
        return statistics.median(samples)

    moteus_cycle(0)
    res = [(median_us(moteus_cycle), median_us(bench_cycle)) for _ in range(3)]   # interleaved
    # the reply parse alone: the library's parse_reply against its precompiled form
    from moteus.protocol import parse_reply

    from hil.drives.moteus.compiled import ReplyDecoder
    (q,) = drive.begin_cycle(0)
    reply = servo.handle(q[0], q[1], 0, 0).reply
    assert reply is not None
    dec = ReplyDecoder()
    dec.decode(reply[1])
    parse = [(median_us(lambda k: parse_reply(reply[1])), median_us(lambda k: dec.decode(reply[1])))
             for _ in range(3)]
    lib, ours = statistics.median(p[0] for p in parse), statistics.median(p[1] for p in parse)
    print(f"reply parse: moteus.protocol.parse_reply {lib:.1f} us, precompiled "
          f"(hil.drives.moteus.compiled) {ours:.1f} us, ratio {lib / ours:.1f}")
    return statistics.median(r[0] for r in res), statistics.median(r[1] for r in res)


def bench_inprocess(seconds: float, repeats: int) -> None:
    print("== in process, python-can virtual bus (two threads; GIL switch interval 0.1 ms) ==",
          flush=True)
    sys.setswitchinterval(1e-4)
    steps = int(round(seconds * 1000))
    walls: dict[str, list[float]] = {"bench": [], "moteus": []}
    for _ in range(repeats):   # interleaved, so both see the same load
        walls["bench"].append(shared._lockstep_wall("bench", steps))
        print(f"  lockstep {seconds:g} s Part A, bench: {walls['bench'][-1]:.2f} s wall", flush=True)
        walls["moteus"].append(shared._lockstep_wall("moteus", steps))
        print(f"  lockstep {seconds:g} s Part A, moteus: {walls['moteus'][-1]:.2f} s wall", flush=True)
    b, m = statistics.median(walls["bench"]), statistics.median(walls["moteus"])
    print(f"lockstep {steps} cycles: bench {b:.2f} s, moteus {m:.2f} s (medians of {repeats})")
    shared._goal("lockstep_ratio", m / b, GOALS["lockstep_ratio"], "moteus / bench lockstep wall time")
    mot, bench = _per_cycle_us(500)
    print(f"per-cycle protocol work (both sides): moteus {mot:.1f} us, bench {bench:.1f} us, "
          f"ratio {mot / bench:.2f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="lockstep run length (plant s)")
    ap.add_argument("--rt-seconds", type=float, default=10.0, help="real-time run length")
    ap.add_argument("--repeats", type=int, default=2, help="lockstep runs per profile")
    ap.add_argument("--where", choices=("all", "inprocess", "vcan"), default="all")
    ap.add_argument("--report-missed", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.where in ("all", "inprocess"):
        bench_inprocess(args.seconds, args.repeats)
    if args.where in ("all", "vcan"):
        shared._in_vcan(args.rt_seconds, "moteus", __file__)
    return shared.finish(args.report_missed)


if __name__ == "__main__":
    sys.exit(main())
