"""The fixed-rate loop's pieces: absolute deadlines with an explicit overrun policy, the OS
real-time settings (SCHED_FIFO, CPU affinity, mlockall), a quiet garbage collector, and the
statistics of the timing summary.

Overrun policy (``FixedRateSchedule``): slot k is due at ``start_ns + k * period_ns``. The
loop sleeps until the due time of its next slot and runs the cycle however late it wakes.
When the cycle ends after the following slot has begun, that cycle overran: the slots whose
start has passed are skipped (the loop goes to the next slot still in the future), the
overrun is counted and so is every skipped slot. A slot is never run twice, never run early,
and the schedule never drifts (deadlines are absolute, not "now + period").

A loop that overruns all the time no longer runs the controller it was designed as: each
skipped slot is a period its discrete-time laws never integrate. ``SkipLimit`` says when the
slots skipped over the last second pass a fraction of them (the controller stops there).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import functools
import os
import sys
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, ParamSpec, TypeVar

import numpy as np

from hil.clock import Clock
from hil.errors import ConfigError, HilError


class RealtimeSetupError(HilError):
    """The OS refused a real-time setting that was asked for (SCHED_FIFO, affinity, mlock)."""


class FixedRateSchedule:
    """Absolute monotonic deadlines; see the module docstring for the overrun policy."""

    __slots__ = ("period_ns", "start_ns", "slot", "overruns", "skipped")

    def __init__(self, period_ns: int, start_ns: int) -> None:
        if period_ns <= 0:
            raise ConfigError(f"period_ns must be > 0, got {period_ns!r}")
        self.period_ns = int(period_ns)
        self.start_ns = int(start_ns)
        self.slot = 0            # the next slot to run
        self.overruns = 0        # cycles that ended after the next slot had begun
        self.skipped = 0         # slots never run because of those overruns

    def due_ns(self, slot: int) -> int:
        return self.start_ns + slot * self.period_ns

    def wait(self, clock: Clock) -> tuple[int, int, int]:
        """Sleep until the next slot is due -> (slot, scheduled_ns, woke_ns)."""
        slot = self.slot
        due = self.start_ns + slot * self.period_ns
        return slot, due, clock.sleep_until(due)

    def finish(self, end_ns: int) -> bool:
        """The cycle of the current slot ended at end_ns; pick the next slot. -> overran?"""
        nxt = self.slot + 1
        due = self.start_ns + nxt * self.period_ns
        if end_ns < due:
            self.slot = nxt
            return False
        # first slot strictly in the future
        first_future = (end_ns - self.start_ns) // self.period_ns + 1
        self.skipped += first_future - nxt
        self.overruns += 1
        self.slot = first_future
        return True


SKIP_WINDOW_S = 1.0         # hil control --skip-limit: the fraction is of the last second's slots


class SkipLimit:
    """More than ``fraction`` of the slots of the last ``window`` skipped by overruns.

    ``ran(slot)`` once per cycle that ran, in slot order: (slots skipped, window) when the
    window ending at ``slot`` is over the limit, else None. Judged only over a full window, so
    a hiccup at start-up (measured in the guest under load: 12 of the first 53 slots skipped
    while the loop warmed up, then 11 % over the run) is not taken for a loop that cannot
    hold its rate."""

    __slots__ = ("fraction", "window", "_ran", "_first")

    def __init__(self, fraction: float, window_slots: int) -> None:
        if not 0 < fraction <= 1:
            raise ConfigError(f"--skip-limit must be in (0, 1], got {fraction!r}")
        if window_slots < 1:
            raise ConfigError(f"the skip window must hold at least 1 slot, got {window_slots}")
        self.fraction = float(fraction)
        self.window = int(window_slots)
        self._ran: deque[int] = deque()
        self._first: int | None = None

    def ran(self, slot: int) -> tuple[int, int] | None:
        if self._first is None:
            self._first = slot
        q = self._ran
        q.append(slot)
        while q[0] <= slot - self.window:
            q.popleft()
        if slot - self._first + 1 < self.window:
            return None
        skipped = self.window - len(q)
        return (skipped, self.window) if skipped > self.fraction * self.window else None


# ------------------------------------------------------------------------------- OS settings

@dataclass(frozen=True, slots=True)
class RtOptions:
    """--rt-priority N (SCHED_FIFO), --cpu N (affinity), --mlock."""

    priority: int | None = None
    cpu: int | None = None
    mlock: bool = False

    def __post_init__(self) -> None:
        if self.priority is not None:
            lo = os.sched_get_priority_min(os.SCHED_FIFO)
            hi = os.sched_get_priority_max(os.SCHED_FIFO)
            if not lo <= self.priority <= hi:
                raise ConfigError(f"--rt-priority must be in {lo}..{hi} (SCHED_FIFO), "
                                  f"got {self.priority}")
        if self.cpu is not None:
            allowed = sorted(os.sched_getaffinity(0))
            if self.cpu not in allowed:
                raise ConfigError(f"--cpu must be one of the CPUs this process may use "
                                  f"({', '.join(map(str, allowed))}), got {self.cpu}")

    @property
    def any(self) -> bool:
        return self.priority is not None or self.cpu is not None or self.mlock


MCL_CURRENT, MCL_FUTURE = 1, 2
# A thread that wants the GIL waits this long before it asks the holder to drop it (CPython's
# default is 5 ms): a real-time loop that wakes while its log writer thread runs Python code
# would otherwise start its cycle up to 5 ms late, whatever its SCHED_FIFO priority.
RT_SWITCH_INTERVAL_S = 100e-6


def _mlockall() -> None:
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        raise RealtimeSetupError(
            f"--mlock: the OS refused mlockall ({os.strerror(err)}); raise the locked-memory "
            "limit (ulimit -l / RLIMIT_MEMLOCK) or run with CAP_IPC_LOCK")


def apply_rt(opts: RtOptions) -> list[str]:
    """Apply the settings (affinity, then mlock, then SCHED_FIFO) -> what was done, one line
    each. RealtimeSetupError with the OS's reason and what to do when a setting is refused."""
    done: list[str] = []
    if opts.cpu is not None:
        try:
            os.sched_setaffinity(0, {opts.cpu})
        except OSError as e:
            raise RealtimeSetupError(f"--cpu {opts.cpu}: the OS refused the CPU affinity "
                                     f"({e.strerror})") from None
        done.append(f"pinned to CPU {opts.cpu}")
    if opts.mlock:
        _mlockall()
        done.append("memory locked (mlockall)")
    if opts.priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(opts.priority))
        except OSError as e:
            raise RealtimeSetupError(
                f"--rt-priority {opts.priority}: the OS refused SCHED_FIFO ({e.strerror}); run "
                "as root, grant CAP_SYS_NICE, or raise RLIMIT_RTPRIO (ulimit -r)") from None
        done.append(f"SCHED_FIFO priority {opts.priority}")
        sys.setswitchinterval(RT_SWITCH_INTERVAL_S)
    return done


def leave_realtime() -> None:
    """The calling thread only (Linux: pid 0 is the thread): SCHED_OTHER on every CPU the
    process may use. For helper threads of a real-time process (the log writer, progress
    reports): they inherit the loop's SCHED_FIFO priority and CPU, and would otherwise
    compete with it at equal priority on its own CPU."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        cpus = os.cpu_count() or 1
        os.sched_setaffinity(0, range(cpus))
    except OSError:
        pass   # not permitted: stay as inherited


@contextmanager
def quiet_gc() -> Iterator[None]:
    """Collect and freeze everything built during setup, and keep the collector off inside:
    a generation-2 pass over a large heap takes tens of milliseconds."""
    was = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was:
            gc.enable()


_P = ParamSpec("_P")
_R = TypeVar("_R")


def quiet(fn: Callable[_P, _R]) -> Callable[_P, _R]:
    """Run fn inside quiet_gc(): for runners, so the collection happens before the clock starts;
    the thread leaves SCHED_FIFO when fn returns (ordinary_priority)."""
    @functools.wraps(fn)
    def wrapper(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        try:
            with quiet_gc():
                return fn(*args, **kwargs)
        finally:
            ordinary_priority()
    return wrapper


def ordinary_priority() -> None:
    """The calling thread back to SCHED_OTHER (its CPUs as they are) when it runs at a real-time
    priority: what follows a loop (the garbage collection, reports, traces, the interpreter's
    exit) must not starve a peer on the same CPU. Measured in the one-vCPU guest: a CiA 402
    emulator that ended its loop at SCHED_FIFO 60 held the CPU for 184 ms while it wrote its
    report and exited, and the controller (50) missed its sensor timeout by that much."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass   # not permitted: stay as it is


# ------------------------------------------------------------------------------- statistics

def stats_us(values_ns: Any) -> dict[str, float] | None:
    """min / median / p99 / p99.9 / max of a set of durations, in microseconds."""
    a = np.asarray(values_ns, dtype=np.float64)
    if a.size == 0:
        return None
    q = np.percentile(a, [0, 50, 99, 99.9, 100]) / 1e3
    return {"n": int(a.size), "min": float(q[0]), "median": float(q[1]), "p99": float(q[2]),
            "p99.9": float(q[3]), "max": float(q[4])}


def format_stats(label: str, s: dict[str, float] | None) -> str:
    if s is None:
        return f"  {label:<28} (no samples)"
    return (f"  {label:<28} min {s['min']:8.1f}  median {s['median']:8.1f}  p99 {s['p99']:8.1f}  "
            f"p99.9 {s['p99.9']:8.1f}  max {s['max']:8.1f} us  (n={s['n']})")
