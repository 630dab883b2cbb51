"""One-line progress of a running loop: cycles done and lateness so far, on stderr.

    progress = CycleProgress(total=20000, label="hil control")
    sink = logs.recorder.fanout(recorder.cycle, progress)     # once per cycle, after the command
    ...
    progress.close()                                          # the final line

On a terminal the line is rewritten in place about once a second; otherwise (a log file, a
pipe) a full line is written every `interval_s` (default 2 s), each starting with PREFIX so a
parent process can pick the latest one out of a child's output (hil demo does).  The per-cycle
cost is a few integer operations; the clock is read every 64 cycles. ``background=True``
writes the line from a helper thread (SCHED_OTHER), so that a paused terminal or an unread
pipe blocks that thread, never the loop (the newest line wins; the final one is always
written). It is not the default yet: a second Python thread in a SCHED_FIFO process shares
the GIL with the loop, and that has not been measured in the guest.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from typing import Any, TextIO

PREFIX = "progress:"


class CycleProgress:
    def __init__(self, total: int | None, label: str, *, stream: TextIO | None = None,
                 interval_s: float | None = None, clock: Callable[[], float] = time.monotonic,
                 background: bool = False) -> None:
        self.total = total
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval_s = (1.0 if self.tty else 2.0) if interval_s is None else float(interval_s)
        self.clock = clock
        self.cycles = 0
        self.timed = 0                # cycles with timing (real-time and bus runs)
        self.late_sum_ns = 0
        self.late_max_ns = 0
        self.overruns = 0
        self._t0 = clock()
        self._next = self._t0 + self.interval_s
        self._closed = False
        # background=True: written off the caller's thread (not the default: see the module doc)
        self._writer = _LineWriter(self._write) if background else None

    def __call__(self, record: Any) -> None:
        """A CycleRecord (hil.cycle): (cycle, timing, diagnostics, truth)."""
        self.cycles += 1
        tm = record[1]
        if tm[0]:
            late = tm[1] - tm[0]
            self.timed += 1
            self.late_sum_ns += late
            if late > self.late_max_ns:
                self.late_max_ns = late
            if tm[5]:
                self.overruns += 1
        if not self.cycles & 63 and self.clock() >= self._next:
            self._next = self.clock() + self.interval_s
            self._emit(final=False)

    def line(self) -> str:
        done = f"{self.cycles}" if self.total is None else \
            f"{self.cycles}/{self.total} cycles ({100 * self.cycles / max(1, self.total):.0f} %)"
        out = f"{PREFIX} {self.label}: {done}, {self.clock() - self._t0:.1f} s"
        if self.timed:
            out += (f"; lateness so far mean {self.late_sum_ns / self.timed / 1e3:.0f} µs, "
                    f"max {self.late_max_ns / 1e3:.0f} µs, overruns {self.overruns}")
        return out

    def _emit(self, final: bool) -> None:
        text = self.line()
        if self._writer is None:
            self._write(text, final)
        else:
            self._writer.post(text, final)

    def _write(self, text: str, final: bool) -> None:
        if self.tty:
            self.stream.write("\r\033[K" + text + ("\n" if final else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        """The last line (idempotent); nothing when no cycle ran."""
        if not self._closed and self.cycles:
            self._emit(final=True)
        self._closed = True
        if self._writer is not None:
            self._writer.close()


class _LineWriter:
    """A daemon thread that writes the newest posted line; ``close`` waits (bounded) for the
    final one."""

    def __init__(self, write: Callable[[str, bool], None]) -> None:
        self._write = write
        self._line: tuple[str, bool] | None = None
        self._done = False
        self._cv = threading.Condition()
        self._thread = threading.Thread(target=self._run, name="hil-progress", daemon=True)
        self._thread.start()

    def post(self, text: str, final: bool) -> None:
        with self._cv:
            self._line = (text, final)
            self._cv.notify()

    def close(self, timeout_s: float = 5.0) -> None:
        with self._cv:
            self._done = True
            self._cv.notify()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        from hil.realtime import leave_realtime
        leave_realtime()   # never compete with a real-time control loop at its own priority
        while True:
            with self._cv:
                while self._line is None and not self._done:
                    self._cv.wait()
                line, self._line = self._line, None
                done = self._done
            if line is not None:
                try:
                    self._write(*line)
                except (OSError, ValueError):
                    pass   # stderr closed or broken: progress is advisory
            if done and line is None:
                return
