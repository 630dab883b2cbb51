"""One line per 1 kHz real-time pair ('hil emulate' + 'hil control', as bench_cia402.py runs
them), for interleaved rounds: the way changes were judged in the guest, where one 10 s run
says little (the same code gave 0.8 % and 12 % in consecutive runs).

Run where vcan0 exists (in the User-Mode-Linux guest on a host without it):
  hil/guest/vcan-guest .venv/bin/python bench/probe_pair.py bench cia402 moteus odrive \\
      [--seconds 10] [--rounds 3] [--bus socketcan:vcan0]
Each round runs every KIND once, in the order given; an A/B of a change toggles it between
rounds (an environment variable the code under test reads, say).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
import bench_cia402 as shared  # noqa: E402  (the real-time pair)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kinds", nargs="+", choices=("bench", "cia402", "moteus", "odrive"))
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--bus", default="socketcan:vcan0")
    args = ap.parse_args()
    for r in range(1, args.rounds + 1):
        for kind in args.kinds:
            with tempfile.TemporaryDirectory() as d:
                _e, c = shared._rt_pair(kind, args.bus, args.seconds, Path(d))
            cycles = max(c.get("cycles") or 0, 1)
            late = c.get("lateness_us") or {}
            s2c = c.get("sensor_to_command_us") or {}
            print(f"round {r} {kind:7s} overruns {100 * (c.get('overruns') or 0) / cycles:5.2f} % "
                  f"stale {100 * (c.get('stale_sensor_cycles') or 0) / cycles:5.2f} %  wake "
                  f"lateness median {late.get('median', 0):6.1f} p99 {late.get('p99', 0):7.1f} us  "
                  f"sensor -> command median {s2c.get('median', 0):6.1f} us  exit {c.get('exit_code')}",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
