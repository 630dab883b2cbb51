"""How many random payloads does the bench's receive path accept? (issue 16 item 2)

Random 8-byte payloads (what `cangen vcan0 -I 101 -L 8` injects) meet three checks in turn:
decode (E2E CRC-8 with the data ID, length, enum and range: ``hil.protocol.decode``), the
rolling counter of a live stream (only the next counter is accepted) and plausibility
(hil/drives/bench.py: a RUN force within the actuator's max_force_n, no force on a stop or
re-arm; a SENSOR sample at most max_gap_samples after the last one, an angle jump no
pendulum makes in the elapsed samples). A pass rate of ~1e-7 cannot be sampled directly in
Python, so each stage is measured on its own input: stage 1 on random payloads, stage 2 on
decodable payloads against a stream synchronised to counter 5, stage 3 on random payloads
whose CRC and counter were made valid, all through the nodes' real receive code (BenchEmulator
and BenchDrive). The product is the residual acceptance rate. The goal (README): below 1e-6
per random COMMAND payload, as measured; the script exits 1 when a rate misses it.

    .venv/bin/python bench/bench_plausibility.py [--n 100000] [--seed 16]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from hil.drives import ActuatorConfig, SafetyParams
from hil.drives.bench import BenchDrive, BenchEmulator
from hil.errors import ProtocolError
from hil.nodes.controller import ControllerParams
from hil.nodes.common import RunMode
from hil.protocol import COMMAND_ID, SENSOR_ID, Command, Mode, Sensor, decode, encode_command, encode_sensor
from hil.protocol.codec import DATA_IDS, profile2_crc
from hil.transport import RxFrame

GOAL_COMMAND = 1e-6
MS = 1_000_000


def _sealed(payload: bytes, fid: int, counter: int) -> bytes:
    """payload with the given counter (byte 1, low nibble) and a valid CRC (byte 0)."""
    b = bytearray(payload)
    b[1] = (b[1] & 0xF0) | counter
    b[0] = profile2_crc(bytes(b), DATA_IDS[fid])
    return bytes(b)


def _decodes(fid: int, payloads: np.ndarray) -> float:
    ok = 0
    for p in payloads:
        try:
            decode(fid, p.tobytes())
            ok += 1
        except ProtocolError:
            pass
    return ok / len(payloads)


def _command_node() -> BenchEmulator:
    node = BenchEmulator(SafetyParams(10**12))
    node.on_frame(*encode_command(Command(0.0, Mode.RUN, 0, 4))[:2], now_ns=0, plant_ns=0)
    return node          # RUNNING, its COMMAND stream at counter 4 (the next valid one is 5)


def _sensor_drive(period_s: float, max_gap: int) -> BenchDrive:
    drive = BenchDrive(ActuatorConfig(), period_s, max_gap)
    drive.on_frame(RxFrame(SENSOR_ID, encode_sensor(Sensor(0.3, 1000, 4)).data, 0, 0))
    return drive         # last sample 1000 at 0.3 rad, its SENSOR stream at counter 4


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000, help="random payloads per stage")
    ap.add_argument("--seed", type=int, default=16)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    n = args.n
    period_s = 1e-3
    rt = ControllerParams(RunMode.REALTIME, period_s, 1, 5 * MS)      # the real-time default
    ls = ControllerParams(RunMode.LOCKSTEP, period_s, 1, 1000 * MS)   # the lockstep default
    rows = []
    for name, fid in (("COMMAND", COMMAND_ID), ("SENSOR", SENSOR_ID)):
        stage1 = _decodes(fid, rng.integers(0, 256, (n, 8), dtype=np.uint8))
        # stage 2: decodable payloads with a random counter against a stream at counter 4
        counters = rng.integers(0, 16, n)
        raw = rng.integers(0, 256, (n, 8), dtype=np.uint8)
        passed2 = decodable = 0
        for p, c in zip(raw, counters):
            data = _sealed(p.tobytes(), fid, int(c))
            try:
                decode(fid, data)
            except ProtocolError:
                continue
            decodable += 1
            passed2 += int(c) == 5
        stage2 = passed2 / max(decodable, 1)
        # stage 3: plausibility on decodable payloads with the right counter
        setups = [("", None)] if name == "COMMAND" else [
            (f" (real time, max gap {rt.max_gap_samples})", rt.max_gap_samples),
            (f" (lockstep, max gap {ls.max_gap_samples})", ls.max_gap_samples)]
        for label, gap in setups:
            tried = ok = 0
            for p in rng.integers(0, 256, (n, 8), dtype=np.uint8):
                data = _sealed(p.tobytes(), fid, 5)
                try:
                    decode(fid, data)
                except ProtocolError:
                    continue
                tried += 1
                if name == "COMMAND":
                    ok += _command_node().on_frame(fid, data, MS, MS) is not None
                else:
                    assert gap is not None
                    ok += _sensor_drive(period_s, gap).on_frame(RxFrame(fid, data, MS, MS)) is not None
            stage3 = ok / max(tried, 1)
            rows.append((name + label, stage1, stage2, stage3, stage1 * stage2 * stage3, ok, tried))
    print(f"random payloads per stage: {n} (seed {args.seed}); actuator max_force_n "
          f"{ActuatorConfig().max_force_n:g} N, max_rate_rad_s {ActuatorConfig().max_rate_rad_s:g}, "
          f"angle_tolerance_rad {ActuatorConfig().angle_tolerance_rad:g}, period {period_s * 1e3:g} ms")
    print(f"{'stream':<32} {'decode':>10} {'counter':>10} {'plausible':>12} {'accepted':>12}  (1 in ...)")
    worst = 0
    for name, s1, s2, s3, total, ok, tried in rows:
        one_in = f"{1 / total:,.0f}" if total else f"> {1 / (s1 * s2 / max(tried, 1)):,.0f} (none of {tried} passed stage 3)"
        print(f"{name:<32} {s1:>10.3e} {s2:>10.3e} {s3:>12.3e} {total:>12.3e}  {one_in}")
        if name == "COMMAND" and total > GOAL_COMMAND:
            worst = 1
    print(f"goal: a random COMMAND payload accepted at most {GOAL_COMMAND:g} of the time: "
          + ("met" if not worst else "MISSED"))
    return worst


if __name__ == "__main__":
    sys.exit(main())
