"""Per-frame cost of the transport: its fast paths against python-can's own send() / recv().

Run: .venv/bin/python bench/bench_transport.py [--frames 5000] [--rounds 3] [--where netns|vcan|all]

  netns  udp_multicast inside a private network namespace this script creates (unshare -n;
         multicast never leaves it)
  vcan   SocketCAN vcan0 (the User-Mode-Linux guest when the host has none)
For each: a peer sends --frames frames, one at a time; the measured transport sends one frame
(the loop's COMMAND) and drains its socket with poll() (the loop's receive: the frame, plus the
empty read that ends the drain). Median microseconds per call, the fast path (hil.transport's
own recvmsg / send on the bus's socket) and python-can's path (CanTransport(fast=False):
python-can's recv() with its select(), its send()) timed in alternating rounds of one run, and
their ratio (goal: the fast path at most 0.7x python-can's per poll).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
GOAL = 0.7
CHANNEL = {"netns": "udp_multicast:239.74.163.88", "vcan": "socketcan:vcan0"}


def _one_round(where: str, fast: bool, frames: int) -> tuple[float, float]:
    import can

    from hil.transport import CanTransport, open_bus, parse_bus

    spec = parse_bus(CHANNEL[where])
    peer = open_bus(spec)
    me = CanTransport(can.Bus(interface=spec.interface, channel=spec.channel), spec,
                      echo_filter=spec.interface == "udp_multicast", fast=fast)
    if fast:
        assert me._sock is not None or me._udp is not None, "no fast path on this bus"
    send_us: list[float] = []
    poll_us: list[float] = []
    data = bytes(range(8))
    ns = time.perf_counter_ns
    try:
        for k in range(frames):
            peer.send(0x101, k.to_bytes(4, "little") + data[4:])
            deadline = time.monotonic() + 0.5
            while True:          # the frame is in the socket before the timed drain starts
                time.sleep(50e-6)
                t0 = ns()
                got = me.poll(0)
                while me.poll(0) is not None:
                    pass
                t1 = ns()
                if got is not None or time.monotonic() > deadline:
                    break
            if got is None:
                raise SystemExit(f"{where}: frame {k} never arrived")
            poll_us.append((t1 - t0) / 1e3)
            t0 = ns()
            me.send(0x102, data)
            send_us.append((ns() - t0) / 1e3)
            while peer.poll(0) is not None:   # keep the peer's socket empty
                pass
    finally:
        me.close()
        peer.close()
    return statistics.median(send_us), statistics.median(poll_us)


def measure(where: str, frames: int, rounds: int) -> bool:
    res: dict[bool, list[tuple[float, float]]] = {True: [], False: []}
    for _ in range(rounds):
        for fast in (True, False):
            res[fast].append(_one_round(where, fast, frames))
    med = {f: (statistics.median(s for s, _ in v), statistics.median(p for _, p in v))
           for f, v in res.items()}
    ratio = med[True][1] / med[False][1]
    print(f"{where} ({CHANNEL[where]}), {frames} frames x {rounds} rounds, medians of the rounds' medians:")
    print(f"  send   fast {med[True][0]:6.1f} us   python-can {med[False][0]:6.1f} us   "
          f"ratio {med[True][0] / med[False][0]:.2f}")
    print(f"  poll   fast {med[True][1]:6.1f} us   python-can {med[False][1]:6.1f} us   "
          f"ratio {ratio:.2f} (goal <= {GOAL}: {'met' if ratio <= GOAL else 'MISSED'})")
    return ratio <= GOAL


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--where", choices=("all", "netns", "vcan"), default="all")
    args = ap.parse_args()
    from hil.transport import in_private_netns, vcan_present

    ok = True
    if args.where in ("all", "netns"):
        if in_private_netns():
            ok &= measure("netns", args.frames, args.rounds)
        elif shutil.which("unshare") and shutil.which("ip") and os.geteuid() == 0:
            setup = "ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec \"$@\""
            rc = subprocess.run(["unshare", "-n", "sh", "-c", setup, "netns", sys.executable, __file__,
                                 "--where", "netns", "--frames", str(args.frames),
                                 "--rounds", str(args.rounds)]).returncode
            ok &= rc == 0
        else:
            print("netns: needs root, unshare and ip; left out")
    if args.where in ("all", "vcan"):
        if vcan_present():
            ok &= measure("vcan", args.frames, args.rounds)
        elif os.environ.get("HIL_GUEST") != "uml":
            rc = subprocess.run([str(ROOT / "hil/guest/vcan-guest"), sys.executable, __file__,
                                 "--where", "vcan", "--frames", str(args.frames),
                                 "--rounds", str(args.rounds)], cwd=ROOT).returncode
            ok &= rc == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
