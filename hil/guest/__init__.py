"""Run commands inside a User-Mode-Linux guest that has a real SocketCAN ``vcan0``.

The work is done by the bash script ``vcan-guest`` beside this file (see its
``--help`` and README.md here); this module only finds and calls it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path

__all__ = ["script_path", "vcan_available", "run_in_guest", "priority_prefix", "GUEST_NICE",
           "in_guest", "realtime_period_s", "GUEST_REALTIME_PERIOD_S"]

GUEST_NICE = -20   # host niceness of the guest (root): ordinary load gets about 1 % of its CPU

# The period of real-time emulator + controller pairs in the guest. Every guest system call is
# a ptrace round trip on the host (15 us measured here, 0.27 us on the host; the CI machine
# ran the guest 2.6x slower still), and the pair shares one vCPU. Measured on the 2-core VM
# with bench/guest_rate.sh (5 s of Part A case 0), slots overrun / cycles run:
#   1 ms: 1-15 of 5000 idle, but 694 of 3972 in another run; 293 of 4265 with stress-ng on
#         both CPUs; on the CI machine every cycle overran and the runs diverged (a skipped
#         slot is a period the observer does not integrate);
#   2 ms: 0-10 of 2500 idle, 99-109 of 2360 loaded;  5 ms: 0 of 1000 idle, 3-9 loaded.
# Not longer than 2 ms: the loop's tolerance of command delay shrinks with the period
# (bench/bench_delay_margin.py: Part A case 0 holds a constant command delay of 4.75 ms at a
# 1 ms period, 3.75 ms at 2 ms, 2.75 at 3, 1.75 at 4, 0.5 at 5, where the pair's half-period
# phase alone is 2.5 ms: measured, both 5 ms demo rows diverged).
GUEST_REALTIME_PERIOD_S = 0.002


def in_guest() -> bool:
    """This process runs inside the project's guest (vcan-guest sets HIL_GUEST=uml)."""
    return os.environ.get("HIL_GUEST") == "uml"


def realtime_period_s(period_s: float) -> float:
    """The period for a real-time pair here: ``period_s``, raised to GUEST_REALTIME_PERIOD_S
    inside the guest (a faster pair overruns its slots there)."""
    return max(period_s, GUEST_REALTIME_PERIOD_S) if in_guest() else period_s


def script_path() -> Path:
    """Path of the ``vcan-guest`` script."""
    return Path(__file__).resolve().with_name("vcan-guest")


def vcan_available(channel: str = "vcan0") -> bool:
    """True when this (host or guest) kernel has the SocketCAN interface ``channel``."""
    return Path("/sys/class/net", channel).exists()


def priority_prefix() -> list[str]:
    """The command prefix that runs the guest ahead of ordinary host load: ``nice -n -20`` as
    root, else nothing (callers say which).

    The guest is one host process (plus its helpers) with one vCPU, pinned to one host CPU by
    the script (HIL_UML_CPU). Measured on the 2-core VM with a CPU hog on each core, the
    longest stall of a busy guest in 15 s: 6.6 ms at nice -20; 66 ms at SCHED_FIFO (``chrt -f
    20``, what this used to be): a pinned real-time task that keeps its CPU busy is throttled
    for about 50 ms every second (the kernel's sched_rt_runtime_us / fair server), which trips
    a 50 ms watchdog; unpinned at SCHED_FIFO a guest system call costs 88 us instead of 19."""
    nice = shutil.which("nice")
    if os.geteuid() == 0 and nice is not None:
        return [nice, "-n", str(GUEST_NICE)]
    return []


def run_in_guest(argv: Sequence[str], env: Mapping[str, str] | None = None) -> int:
    """Run ``argv`` in the guest, in the current directory; return its exit status.

    ``env`` replaces the environment the script sees (default: this process's);
    the script passes its usual subset of it (PATH, HOME, VIRTUAL_ENV, PYTHONPATH,
    HIL_*, CI, ...) on to the command. Output goes to this process's stdout/stderr.
    Exit status 124 means the guest timed out, 125 that it could not run the command.
    The guest runs at the host priority of priority_prefix() (nice -20 as root).
    """
    if not argv:
        raise ValueError("run_in_guest needs a command")
    cmd = [*priority_prefix(), "bash", str(script_path()), "--", *[os.fspath(a) for a in argv]]
    return subprocess.run(cmd, env=None if env is None else dict(env), check=False).returncode
