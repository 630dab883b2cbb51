"""How long a real-time loop's wake-up waits behind ordinary work on its CPU, and what a page
fault costs: why the MCAP writer compresses a chunk in slices with a system call between them and
reuses one chunk buffer (logs/mcapwriter.py).

    hil/guest/vcan-guest .venv/bin/python bench/guest_preempt.py [SECONDS]   # in the guest
    .venv/bin/python bench/guest_preempt.py [SECONDS]                        # the host, one CPU

A SCHED_FIFO 50 loop sleeps to a 1 ms grid (as the nodes do) beside a SCHED_OTHER process on
the same CPU that runs: nothing, pure Python, a system call per iteration, zstd on 512 KiB.
Wake lateness median / p99 / max in us, one row each, side by side in one run. Needs root (the
real-time priority). In the User-Mode-Linux guest (2026-12-25, two runs): no hog p99 0.23-0.27 ms;
pure Python p99 2.7-2.8 ms, max 4.8-4.9 ms; zstd p99 2.8 ms, max 4.7-4.9 ms; a system call per
iteration p99 0.11-0.12 ms, max 0.14-0.21 ms (the guest kernel preempts user code at a system call,
else only milliseconds late); a page fault with its first touch 21-27 us against 3.6-6.4 us on the
host, where no hog makes a difference.
"""

from __future__ import annotations

import mmap
import os
import subprocess
import sys
import time

HOGS = {
    "none": None,
    "pure Python": "while True: pass",
    "system calls": "import os\nwhile True: os.getppid()",
    "zstd 512 KiB": "import random, zstandard\nc = zstandard.ZstdCompressor(level=3)\nr = random.Random(0)\n"
                    "raw = bytes(r.getrandbits(4) for _ in range(512 * 1024))\nwhile True: c.compress(raw)",
}


def _loop(seconds: float) -> str:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    try:
        lat = []
        t = time.monotonic_ns() + 1_000_000
        end = t + int(seconds * 1e9)
        while t < end:
            time.sleep(max(0.0, (t - time.monotonic_ns()) / 1e9))
            lat.append(time.monotonic_ns() - t)
            t += 1_000_000
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    lat.sort()
    n = len(lat)
    return f"median {lat[n // 2] / 1e3:7.1f}  p99 {lat[int(0.99 * n)] / 1e3:8.1f}  max {lat[-1] / 1e3:8.1f}"


def _page_fault_us(size: int = 4 << 20) -> float:
    m = mmap.mmap(-1, size)
    t = time.perf_counter()
    for i in range(0, size, mmap.PAGESIZE):
        m[i] = 1
    dt = time.perf_counter() - t
    m.close()
    return dt / (size // mmap.PAGESIZE) * 1e6


def main() -> int:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 3.0
    if os.geteuid() != 0:
        print("needs root (SCHED_FIFO)", file=sys.stderr)
        return 2
    cpu = sorted(os.sched_getaffinity(0))[-1]
    os.sched_setaffinity(0, {cpu})          # the hog inherits it: one CPU, as in the guest
    where = "User-Mode-Linux guest" if os.environ.get("HIL_GUEST") == "uml" else f"host CPU {cpu}"
    print(f"== 1 kHz SCHED_FIFO sleep loop beside a SCHED_OTHER hog, {seconds:g} s each, {where} ==")
    print("wake lateness, us:")
    for name, code in HOGS.items():
        hog = None if code is None else subprocess.Popen([sys.executable, "-c", code])
        try:
            if hog is not None:
                time.sleep(1.0)             # the hog running (imports done)
            print(f"  {name:13s} {_loop(seconds)}", flush=True)
        finally:
            if hog is not None:
                hog.kill()
                hog.wait()
    print(f"page fault and first touch: {min(_page_fault_us() for _ in range(3)):.1f} us a page")
    return 0


if __name__ == "__main__":
    sys.exit(main())
