"""Encode/decode cost per message: hil's compiled codec vs cantools (+ its E2E helpers).

Run: .venv/bin/python bench/bench_codec.py [--repeats N]
Prints the median over N repetitions (each the mean of a batch of calls) in microseconds.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import time
from collections.abc import Callable

from hil.protocol import codec
from hil.protocol.codec import (
    DATABASE,
    Command,
    Fault,
    Frame,
    Mode,
    Node,
    NodeState,
    Sensor,
    Heartbeat,
    Truth,
    decode,
    encode,
)

BATCH = 20


def median_us(fn: Callable[[], object], repeats: int) -> float:
    """Median per-call time in µs over ``repeats`` batches of BATCH calls."""
    for _ in range(200):
        fn()
    samples = []
    perf = time.perf_counter_ns
    for _ in range(repeats):
        t0 = perf()
        for _ in range(BATCH):
            fn()
        samples.append((perf() - t0) / BATCH / 1e3)
    return statistics.median(samples)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3000)
    args = ap.parse_args()

    frames: dict[str, Frame] = {
        "SENSOR": Sensor(0.5235987, 1234, 5),
        "COMMAND": Command(-12.3456, Mode.RUN, 1234, 5),
        "PLANT_STATUS": Heartbeat(Node.PLANT, NodeState.RUNNING, Fault.NONE, 3, 5),
        "CONTROLLER_STATUS": Heartbeat(Node.CONTROLLER, NodeState.RUNNING, Fault.NONE, 3, 5),
        "PLANT_TRUTH": Truth(0.5235987, -1.25, 5),
    }
    gc.disable()
    print(f"median µs per call, {args.repeats} repetitions x {BATCH} calls")
    head = (f"{'message':<18} {'hil enc':>8} {'hil dec':>8} | {'ct enc+e2e':>10} {'ct dec+e2e':>10}"
            f" | {'ct enc':>7} {'ct dec':>7}")
    print(head)
    print("-" * len(head))
    for name, frame in frames.items():
        fid, data, _ = encode(frame)
        assert codec.encode_with_cantools(frame) == data
        assert codec.decode_with_cantools(fid, data) == decode(fid, data)
        msg = DATABASE.get_message_by_frame_id(fid)
        values = DATABASE.decode_message(fid, data, decode_choices=False)
        row = [
            median_us(lambda: encode(frame), args.repeats),
            median_us(lambda: decode(fid, data), args.repeats),
            median_us(lambda: codec.encode_with_cantools(frame), args.repeats),
            median_us(lambda: codec.decode_with_cantools(fid, data), args.repeats),
            median_us(lambda: msg.encode(values, strict=True), args.repeats),
            median_us(lambda: msg.decode(data, decode_choices=False), args.repeats),
        ]
        print(f"{name:<18} {row[0]:8.2f} {row[1]:8.2f} | {row[2]:10.2f} {row[3]:10.2f}"
              f" | {row[4]:7.2f} {row[5]:7.2f}")
    gc.enable()
    print("hil enc/dec: this codec (compiled from bench.dbc, table CRC), incl. clamping, E2E "
          "and dataclass construction.\nct enc+e2e/dec+e2e: cantools encode_message(strict) "
          "+ apply_profile2_crc / check_profile2_crc + decode_message, into the same dataclasses."
          "\nct enc/dec: cantools Message.encode(strict)/decode alone, no E2E, dicts only.")


if __name__ == "__main__":
    main()
