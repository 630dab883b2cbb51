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

__all__ = ["script_path", "vcan_available", "run_in_guest", "priority_prefix", "GUEST_NICE"]

GUEST_NICE = -20   # host niceness of the guest (root): ordinary load gets about 1 % of its CPU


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
