"""What a wait costs where the loops run: a ping-pong of two processes over vcan0, one way of
waiting per row, side by side in one run; and the single calls the loops make.

    hil/guest/vcan-guest .venv/bin/python bench/guest_waits.py [ROUND_TRIPS]   # default 2000

Rows: select with a fine timeout then a non-blocking read (what a wait with a deadline is),
select without a timeout, poll with a timeout, a blocking read with SO_RCVTIMEO (kernel-tick
granular: not usable for fine deadlines), a blocking read. "paced": the pinger sleeps to a 1 ms
grid first (clock_nanosleep), as the loops do. Median and p99 round trip in us. Needs vcan0 (the
guest, or a host that has it). In the User-Mode-Linux guest (2026-12-25): a clock read 9.5 us,
select(0) 20.6 us, a failing recv 11.3 us, select with a 1 us timeout 127 us; round trip
select with a fine timeout 158 us, select without 104 us, SO_RCVTIMEO 81 us, blocking 56 us:
arming a fine timer is what a wait costs there (README: Timing jitter and soak).
"""

from __future__ import annotations

import os
import select
import socket
import struct
import sys
import time

FRAME = struct.Struct("=IB3x8s")
TIMEVAL = struct.Struct("@ll")
WAIT_NS = 2_000_000
METHODS = ("select_fine", "select_none", "poll_fine", "rcvtimeo", "block")


def _sock(accept_id: int, method: str) -> socket.socket:
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.bind(("vcan0",))
    s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, struct.pack("=II", accept_id, 0x7FF))
    if method == "rcvtimeo":
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, TIMEVAL.pack(0, WAIT_NS // 1000))
    return s


def _wait_recv(s: socket.socket, method: str, poller: select.poll, end: int) -> bytes | None:
    if method == "select_fine":
        now = time.monotonic_ns()
        ready, _, _ = select.select([s], [], [], max(end - now, 0) * 1e-9)
        return s.recv(16, socket.MSG_DONTWAIT) if ready else None
    if method == "select_none":
        select.select([s], [], [], None)
        return s.recv(16, socket.MSG_DONTWAIT)
    if method == "poll_fine":
        now = time.monotonic_ns()
        return s.recv(16, socket.MSG_DONTWAIT) if poller.poll(max(end - now, 0) / 1e6) else None
    try:                               # rcvtimeo, block: the wait is in the read itself
        return s.recv(16)
    except BlockingIOError:
        return None


def _ponger(method: str, n: int) -> None:
    s = _sock(0x100, method)
    p = select.poll()
    p.register(s, select.POLLIN)
    for _ in range(n + 50):
        f = _wait_recv(s, method, p, time.monotonic_ns() + WAIT_NS)
        if f is not None:
            s.send(FRAME.pack(0x200, 8, f[8:16]))


def _pinger(method: str, n: int, paced: bool) -> str:
    s = _sock(0x200, method)
    p = select.poll()
    p.register(s, select.POLLIN)
    rtt, late, missed = [], [], 0
    t0 = time.monotonic_ns() + 20_000_000
    for i in range(n):
        if paced:
            due = t0 + i * 1_000_000
            now = time.monotonic_ns()
            if now < due:
                time.sleep((due - now) * 1e-9)
            late.append(time.monotonic_ns() - due)
        a = time.monotonic_ns()
        s.send(FRAME.pack(0x100, 8, struct.pack("=Q", i)))
        f = _wait_recv(s, method, p, a + WAIT_NS)
        if f is None:
            missed += 1
        else:
            rtt.append(time.monotonic_ns() - a)

    def q(v: list[int], f: float) -> float:
        return sorted(v)[int(f * (len(v) - 1))] / 1e3 if v else float("nan")
    row = f"{method:12s} {'paced' if paced else 'free '}  round trip median {q(rtt, .5):6.1f} p99 {q(rtt, .99):7.1f}"
    if paced:
        row += f" | wake-up late median {q(late, .5):6.1f} p99 {q(late, .99):7.1f}"
    return row + (f" | {missed} missed" if missed else "")


def _single_calls() -> None:
    s = _sock(0x300, "block")
    for name, fn, n in (("clock read", time.monotonic_ns, 20000),
                        ("select(0)", lambda: select.select([s], [], [], 0), 2000),
                        ("select, 1 us timeout", lambda: select.select([s], [], [], 1e-6), 2000)):
        a = time.perf_counter_ns()
        for _ in range(n):
            fn()
        print(f"{name:22s} {(time.perf_counter_ns() - a) / n / 1e3:7.2f} us", flush=True)
    a = time.perf_counter_ns()
    for _ in range(2000):
        try:
            s.recv(16, socket.MSG_DONTWAIT)
        except BlockingIOError:
            pass
    print(f"{'recv, socket empty':22s} {(time.perf_counter_ns() - a) / 2000 / 1e3:7.2f} us", flush=True)


def main() -> int:
    if not os.path.exists("/sys/class/net/vcan0"):
        print("no vcan0 here: run it in the guest (hil/guest/vcan-guest .venv/bin/python "
              "bench/guest_waits.py)", file=sys.stderr)
        return 2
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 2000
    _single_calls()
    for paced in (False, True):
        for method in METHODS:
            pid = os.fork()
            if pid == 0:
                try:
                    _ponger(method, n)
                finally:
                    os._exit(0)
            time.sleep(0.05)
            print(_pinger(method, n, paced), flush=True)
            os.kill(pid, 9)
            os.waitpid(pid, 0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
