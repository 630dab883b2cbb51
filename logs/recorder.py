"""The MCAP recorder: cheap calls on the control thread, serialisation and I/O on a writer thread.

    with Recorder("runs/x.mcap", config_doc=scenario.raw, model_doc=model_to_dict(model),
                  controller_kind="afwnc", n_theta_f=5, n_theta_g=5, source="control") as rec:
        ...                                   # control loop:
        rec.cycle(record)                     # a CycleRecord, once per period
        rec.frame(t_ns, 0x100, data, "rx")    # every CAN frame sent or received
        rec.event("SENSOR_TIMEOUT", "no SENSOR for 20 ms", code=2, cycle=k)   # rare
    # leaving the block (or rec.close()) drains the queue and finalises the file

Control-thread cost: ``cycle`` and ``frame`` are one ``len`` and one ``deque.append`` (well
under a microsecond; bench/bench_logs.py measures it).  The queue is bounded (queue_size
items); when it is full the item is dropped and counted (``on_full="drop"``, the default for
real-time loops) or the caller waits (``on_full="block"``, for lockstep runs that must not
lose data).  Drops are reported in ``stats()`` and in the file's ``hil.log_end`` metadata.
A writer that fails (disk full) says so on stderr at once; the caller's loop goes on, later
items are counted as lost, and ``close()`` raises LogError saying what was kept (``failure()``).

The writer thread packs each CycleRecord into the fixed-layout protobuf of logs/schema.py and
hands it to logs.mcapwriter (all indexes on; little GIL time per message and per chunk).  It cuts a chunk (zstd) when the
chunk holds ``chunk_bytes`` of records or is ``chunk_seconds`` old (also while the queue never
empties), and flushes the file after every chunk, so a process killed with SIGKILL leaves a
file readable up to its last complete chunk (``hil log info --recover``).  Bound on what
SIGKILL loses: the open chunk (at most ``chunk_seconds`` = 1 s of writing, or ``chunk_bytes``)
plus the queue (at most ``queue_size`` items: 16384 by default, 1024 with on_full="block").  ``close()`` (idempotent; also run at interpreter exit)
writes the summary, so a clean stop always gives a finalised, indexed file.  For SIGTERM to be
a clean stop the caller's main thread must turn it into an exception: ``hil.signals.stop_on_signals()``.

Clock.  Timestamps passed in (CycleTiming fields, frame and event times) are the bench's
monotonic clock (``time.monotonic_ns``).  MCAP ``log_time`` is that plus the offset to the
Unix epoch measured at construction, so tools show wall-clock dates; simulation cycles
(NO_TIMING) get ``log_time = wall_start_ns + round(t_s * 1e9)``.  ``log_time`` is kept
non-decreasing per channel (a stamp that goes back is clamped; the payload keeps the raw one).

Reproducible logs.  With ``SOURCE_DATE_EPOCH`` set in the environment (the reproducible-builds
convention, seconds since the epoch) a simulation log is byte-identical from run to run: the
wall start is that time, and what differs between runs of the same code (monotonic start, pid,
git revision, queue high water, end time) is written as "" (git_revision "reproducible"), and
chunks are cut by size only.  ``python -m logs.golden`` uses it.
"""

from __future__ import annotations

import atexit
import contextlib
import datetime as _dt
import json
import math
import os
import platform
import signal
import subprocess
import threading
import time
import weakref
from collections import deque
from pathlib import Path
from typing import Any, Literal, NamedTuple


from hil import __version__ as HIL_VERSION
from hil.cycle import CycleRecord
from hil.errors import LogError
from logs import schema
from logs.mcapwriter import McapWriter

DEFAULT_QUEUE_SIZE = 16384     # on_full="drop": room for a writer stall of a few seconds at 1 kHz
BLOCK_QUEUE_SIZE = 1024        # on_full="block": the producer waits anyway, a long queue only adds loss
DEFAULT_CHUNK_BYTES = 512 * 1024
DEFAULT_CHUNK_SECONDS = 1.0
_POLL_S = 0.004               # writer-thread sleep when the queue is empty
_BATCH = 16                   # items per writer-thread burst (the GIL is released between bursts)
_WAKE_ITEMS = 32              # real time: a parked writer is woken when this many items wait
_CLOCK_EVERY = 4              # real time: items of a burst between two reads of the clock (one is
                              # a system call of ~9 us in the guest, more than an item's writing)
_GUARD_NS = 200_000           # real time: the writer stops this long before the loop's next slot
_CHUNK_SLACK = 64 * 1024      # chunk buffer beyond chunk_bytes: the message that crosses it
_BEHIND_SLEEP_S = 0.0005      # real time, the loop far behind: the writer's pause between bursts
_OPEN, _SHUT, _BEHIND = range(3)   # the real-time loop's window for the writer (Recorder._window)


class _Event(NamedTuple):
    timestamp_ns: int | None
    cycle: int
    source: str
    kind: str
    code: int
    message: str


_git_cache: dict[str, tuple[str, bool | None]] = {}


def git_revision(where: str | Path | None = None) -> tuple[str, bool | None]:
    """(commit, dirty) of the checkout holding this package, ("unknown", None) if none.

    Read-only git commands only (``--no-optional-locks``: never rewrites the index).
    """
    where = str(Path(where or __file__).resolve().parent)
    if where in _git_cache:
        return _git_cache[where]
    out: tuple[str, bool | None] = ("unknown", None)
    try:
        rev = subprocess.run(["git", "--no-optional-locks", "-C", where, "rev-parse", "HEAD"],
                             capture_output=True, text=True, timeout=5)
        if rev.returncode == 0:
            st = subprocess.run(["git", "--no-optional-locks", "-C", where, "status", "--porcelain",
                                 "--untracked-files=no"], capture_output=True, text=True, timeout=5)
            out = (rev.stdout.strip(), bool(st.stdout.strip()) if st.returncode == 0 else None)
    except (OSError, subprocess.SubprocessError):
        pass
    _git_cache[where] = out
    return out


def reproducible_epoch_ns() -> int | None:
    """SOURCE_DATE_EPOCH (seconds) in ns, when set: the recorder then writes reproducible logs."""
    v = os.environ.get("SOURCE_DATE_EPOCH", "").strip()
    if not v:
        return None
    try:
        return int(v) * 1_000_000_000
    except ValueError:
        raise LogError(f"SOURCE_DATE_EPOCH must be whole seconds since the epoch, got {v!r}") from None


def default_dbc_text() -> str:
    from hil.protocol import DBC_PATH
    return Path(DBC_PATH).read_text()


def _json_default(o: Any) -> Any:
    if isinstance(o, (_dt.date, _dt.time, _dt.datetime)):
        return o.isoformat()
    if hasattr(o, "value"):          # enums
        return o.value
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    return str(o)


def _json_bytes(doc: Any) -> bytes:
    return (json.dumps(doc, indent=1, sort_keys=False, default=_json_default, allow_nan=True) + "\n").encode()


_open_recorders: "weakref.WeakSet[Recorder]" = weakref.WeakSet()


@atexit.register
def _close_all() -> None:  # pragma: no cover - exercised by the subprocess tests
    for r in list(_open_recorders):
        with contextlib.suppress(Exception):
            r.close()


class RecorderStats(NamedTuple):
    cycles_written: int
    frames_written: int
    events_written: int
    dropped_cycles: int
    dropped_frames: int
    dropped_events: int
    chunks: int
    queue_high_water: int
    error: str | None


class Recorder:
    """Writes one run of one case to an MCAP file; see the module docstring."""

    def __init__(self, path: str | Path, *, config_doc: dict[str, Any], model_doc: dict[str, Any],
                 controller_kind: str, design_doc: dict[str, Any] | None = None, n_theta_f: int, n_theta_g: int,
                 source: str = "unknown", case_index: int | None = None, case_name: str | None = None,
                 x0: tuple[float, ...] | list[float] | None = None, period_s: float | None = None,
                 dbc_text: str | None = None, extra_metadata: dict[str, str] | None = None,
                 queue_size: int | None = None, on_full: Literal["drop", "block"] = "drop",
                 chunk_bytes: int = DEFAULT_CHUNK_BYTES, chunk_seconds: float = DEFAULT_CHUNK_SECONDS,
                 wall_start_ns: int | None = None, monotonic_to_epoch_ns: int | None = None,
                 compression_level: int = 3) -> None:
        if on_full not in ("drop", "block"):
            raise ValueError(f"on_full must be 'drop' or 'block', got {on_full!r}")
        if queue_size is None:
            queue_size = BLOCK_QUEUE_SIZE if on_full == "block" else DEFAULT_QUEUE_SIZE
        if not (isinstance(queue_size, int) and queue_size > 0):
            raise ValueError(f"queue_size must be a positive int, got {queue_size!r}")
        self.path = Path(path)
        self._layout = schema.cycle_layout(n_theta_f, n_theta_g)
        self._encode = self._layout.encode
        if period_s is None:
            period_s = float(config_doc.get("period_s", 1e-3)) if isinstance(config_doc, dict) else 1e-3
        self._reproducible = reproducible_epoch_ns() is not None
        if wall_start_ns is None:
            wall_start_ns = reproducible_epoch_ns()
        wall = time.time_ns() if wall_start_ns is None else int(wall_start_ns)
        mono = 0 if self._reproducible else time.monotonic_ns()
        self._sim_base_ns = wall
        self._mono_offset_ns = (wall - mono) if monotonic_to_epoch_ns is None else int(monotonic_to_epoch_ns)

        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._stream = open(self.path, "wb")
        except OSError as e:
            raise LogError(f"cannot create log file {self.path}: {e.strerror or e}") from None
        try:
            self._mcap = McapWriter(self._stream, compression_level=compression_level,
                                    chunk_capacity=int(chunk_bytes) + _CHUNK_SLACK,
                                    library=f"hil/{HIL_VERSION} logs.mcapwriter")
            fds = schema.descriptor_set_bytes(n_theta_f, n_theta_g)
            chan_meta = {"hil.schema_version": str(schema.SCHEMA_VERSION)}
            self._cycle_ch = self._mcap.register_channel(
                schema.CYCLE_TOPIC, "protobuf",
                self._mcap.register_schema(schema.CYCLE_MESSAGE, "protobuf", fds), chan_meta)
            self._frame_ch = self._mcap.register_channel(
                schema.FRAME_TOPIC, "protobuf",
                self._mcap.register_schema(schema.FRAME_MESSAGE, "protobuf", fds), chan_meta)
            self._event_ch = self._mcap.register_channel(
                schema.EVENT_TOPIC, "protobuf",
                self._mcap.register_schema(schema.EVENT_MESSAGE, "protobuf", fds), chan_meta)
            self._event_cls = schema.message_classes(fds)[schema.EVENT_MESSAGE]
            rev, dirty = ("reproducible", None) if self._reproducible else git_revision()
            created = _dt.datetime.fromtimestamp(wall / 1e9, _dt.timezone.utc).isoformat()
            for name, media, data in (
                    ("config.json", "application/json", _json_bytes(config_doc)),
                    ("model.json", "application/json", _json_bytes(model_doc)),
                    ("bench.dbc", "text/plain", (dbc_text if dbc_text is not None else default_dbc_text()).encode()),
                    *([("design.json", "application/json", _json_bytes(design_doc))] if design_doc is not None else [])):
                self._mcap.add_attachment(name, media, data, log_time=wall, create_time=wall)
            import numpy
            meta = {
                "schema_version": str(schema.SCHEMA_VERSION), "schema_package": schema.PACKAGE,
                "hil_version": HIL_VERSION, "git_revision": rev,
                "git_dirty": "unknown" if dirty is None else str(dirty).lower(),
                "source": source, "scenario": str(config_doc.get("name", "")) if isinstance(config_doc, dict) else "",
                "controller_kind": controller_kind, "period_s": repr(float(period_s)),
                "n_theta_f": str(n_theta_f), "n_theta_g": str(n_theta_g),
                "case_index": "" if case_index is None else str(int(case_index)),
                "case_name": case_name or "", "x0": json.dumps(None if x0 is None else [float(v) for v in x0]),
                "created_utc": created, "wall_start_ns": str(wall), "monotonic_start_ns": str(mono),
                "monotonic_to_epoch_ns": str(self._mono_offset_ns),
                "python": platform.python_version(), "numpy": numpy.__version__,
                "pid": "" if self._reproducible else str(os.getpid()),
            }
            for k, v in (extra_metadata or {}).items():
                meta[f"extra.{k}"] = str(v)
            self._mcap.add_metadata("hil.log", meta)
            self._stream.flush()
        except OSError as e:                  # a full disk before the run information fits
            with contextlib.suppress(OSError):
                self._stream.close()
            raise LogError(f"cannot write log file {self.path}: {e.strerror or e} (nothing was recorded)") from None
        except Exception:
            self._stream.close()
            raise

        self._q: deque[Any] = deque()
        self._qmax = queue_size
        self._block = on_full == "block"
        self._chunk_target = int(chunk_bytes)
        self._chunk_seconds = math.inf if self._reproducible else float(chunk_seconds)
        self.dropped_cycles = 0
        self.dropped_frames = 0
        self.dropped_events = 0
        self._lost = [0, 0, 0]          # cycles, frames, events the writer thread could not write
        self._n_cycles = self._n_frames = self._n_events = self._chunks = 0
        self._first_cycle: int | None = None
        self._last_cycle: int | None = None
        self._last_lt = {self._cycle_ch: 0, self._frame_ch: 0, self._event_ch: 0}
        self._high_water = 0
        self._error: BaseException | None = None
        self._failed_after: int | None = None     # cycles written when the writer failed
        self._stopping = False
        self._closed = False
        self._close_lock = threading.Lock()
        # real time: the writer works in the loop's idle time, from a recorded cycle until shortly
        # before the next slot (it holds the GIL while it encodes: a loop that wakes then waits)
        self._period_ns = round(float(period_s) * 1e9)
        self._guard_ns = min(_GUARD_NS, self._period_ns // 4)
        self._idle_until: int | None = None   # monotonic ns; None: not paced (a simulation)
        self._parked = False
        self._mid_chunk = False   # the writer waits out the loop's busy part between two slices of a chunk
        self._backlog = False     # the writer parked with items left (its window shut): the next cycle wakes it
        self._go = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"hil-recorder:{self.path.name}", daemon=True)
        self._thread.start()
        _open_recorders.add(self)

    # ---------------------------------------------------------------- control thread (cheap)

    def cycle(self, record: CycleRecord) -> None:
        """Queue one CycleRecord; never blocks with on_full='drop' (a full queue counts a drop).
        A real-time cycle (a scheduled time) opens the writer's window until shortly before the
        next slot, and wakes a parked writer when items have gathered, or at once when it waits in
        the middle of a chunk's compression or parked with items left when the last window shut
        (else a writer whose window is shorter than a wake's worth of items used one window in
        several: in the guest's soak it fell behind the loop and its log dropped 30-60 %)."""
        if len(self._q) < self._qmax:
            self._q.append(record)
        elif self._block and not self._closed:
            self._wait_room()
            self._q.append(record)
        else:
            self.dropped_cycles += 1
        due = record[1][0]
        if due:
            self._idle_until = due + self._period_ns - self._guard_ns
            if self._parked and (self._mid_chunk or self._backlog or len(self._q) >= _WAKE_ITEMS):
                self._parked = False
                self._go.set()

    def frame(self, timestamp_ns: int, arbitration_id: int, data: bytes, direction: str,
              is_extended_id: bool = False) -> None:
        """Queue one raw CAN frame; direction 'rx' (received) or 'tx' (sent). An id with bit 31
        set (CAN_EFF_FLAG, how hil.transport carries 29-bit ids) is logged as extended."""
        if arbitration_id & 0x80000000:
            arbitration_id, is_extended_id = arbitration_id & 0x1FFFFFFF, True
        if len(self._q) < self._qmax:
            self._q.append((timestamp_ns, arbitration_id, data, direction, is_extended_id))
        elif self._block and not self._closed:
            self._wait_room()
            self._q.append((timestamp_ns, arbitration_id, data, direction, is_extended_id))
        else:
            self.dropped_frames += 1

    def event(self, kind: str, message: str = "", *, code: int = 0, cycle: int = -1,
              source: str = "controller", timestamp_ns: int | None = None) -> None:
        """Queue a fault or operator event (a marker in the review); timestamp_ns None = the time
        of the last cycle written."""
        if len(self._q) < self._qmax or (self._block and not self._closed):
            if len(self._q) >= self._qmax:
                self._wait_room()
            self._q.append(_Event(timestamp_ns, int(cycle), str(source), str(kind), int(code), str(message)))
        else:
            self.dropped_events += 1

    def _wait_room(self) -> None:
        while len(self._q) >= self._qmax and self._thread.is_alive():
            time.sleep(0.0005)

    def _may_write(self) -> bool:
        """The writer may hold the GIL now: closing, not paced, in the real-time loop's idle
        time, or no cycle recorded for two periods (a loop holding, or far behind)."""
        return self._window() != _SHUT

    def _window(self) -> int:
        """_OPEN: not paced, closing, or in the real-time loop's idle time; _SHUT: the loop's busy
        part (from shortly before its next slot); _BEHIND: no cycle recorded for two periods."""
        until = self._idle_until
        if until is None or self._stopping:
            return _OPEN
        late = time.monotonic_ns() - until
        return _OPEN if late < 0 else _BEHIND if late > 2 * self._period_ns else _SHUT

    def _pause(self, park: bool) -> None:
        """Between two bursts of writing (park False: a shut window parks the writer at the top of
        its loop) or two slices of a chunk's compression (park True: wait here for the loop's next
        cycle).  In the window: sched_yield, not sleep(0), which sleeps the timer slack (~50-90 us; a
        timer interrupt in the guest).  The loop far behind may be waiting for the GIL: a yield hands
        the GIL back to this thread before the woken loop thread runs (in the guest that starved a
        1 kHz loop for 21-50 ms, burst after burst, until the queue was empty); a sleep lets it take
        the GIL.  A thread that wakes in the loop's busy part takes the GIL from the loop after the
        switch interval, so the writer waits for cycle() to wake it."""
        w = self._window()
        if w == _OPEN:
            os.sched_yield()
        elif w == _BEHIND:
            time.sleep(_BEHIND_SLEEP_S)
        elif park:
            self._mid_chunk = True
            try:
                while self._window() == _SHUT:
                    self._park()
            finally:
                self._mid_chunk = False

    def _park(self) -> None:
        """Wait to be woken by cycle() (paced), or _POLL_S."""
        self._parked = True
        self._go.wait(_POLL_S if self._idle_until is None else 20 * _POLL_S)
        self._go.clear()
        self._parked = False

    # ---------------------------------------------------------------- writer thread

    def _run(self) -> None:
        from hil.realtime import leave_realtime
        leave_realtime()   # never compete with a real-time control loop at its own priority
        q = self._q
        encode = self._encode
        add = self._mcap.add_message
        cyc_ch, frm_ch = self._cycle_ch, self._frame_ch
        last = self._last_lt
        sim_base, mono_off = self._sim_base_ns, self._mono_offset_ns
        enc_frame = schema.encode_frame
        dirs = schema.DIRECTIONS
        mcap = self._mcap
        chunk_t0: float | None = None
        failed = False
        may_write = self._may_write
        while True:
            if not q or not may_write():
                if self._stopping and not q:
                    break
                if chunk_t0 is not None and time.monotonic() - chunk_t0 >= self._chunk_seconds \
                        and not failed and may_write():
                    try:
                        self._cut_chunk()
                    except Exception as e:  # noqa: BLE001 - reported by close()
                        self._failed(e)
                        failed = True
                    chunk_t0 = None
                self._backlog = bool(q)
                self._park()
                self._backlog = False
                continue
            hw = len(q)
            if hw > self._high_water:
                self._high_water = hw
            for i in range(_BATCH):
                if not q or (i % _CLOCK_EVERY == 0 and not may_write()):
                    break
                item = q.popleft()
                if failed:
                    self._count_drop(item)
                    continue
                try:
                    if type(item) is tuple:        # a frame
                        ts, aid, data, direction, ext = item
                        lt = mono_off + ts
                        if lt < last[frm_ch]:
                            lt = last[frm_ch]
                        last[frm_ch] = lt
                        payload = enc_frame(ts, aid, data, dirs.get(direction, 0), ext)
                        add(frm_ch, lt, payload, self._n_frames & 0xFFFFFFFF)
                        self._n_frames += 1
                    elif type(item) is _Event:
                        payload = self._event_payload(item)
                        lt = last[cyc_ch] if item.timestamp_ns is None else mono_off + item.timestamp_ns
                        if lt < last[self._event_ch]:
                            lt = last[self._event_ch]
                        last[self._event_ch] = lt
                        add(self._event_ch, lt, payload, self._n_events & 0xFFFFFFFF)
                        self._n_events += 1
                    else:                          # a CycleRecord
                        payload = encode(item)
                        tm = item[1]
                        lt = (mono_off + tm[0]) if tm[0] else sim_base + round(item[2][0] * 1e9)
                        if lt < last[cyc_ch]:
                            lt = last[cyc_ch]
                        last[cyc_ch] = lt
                        k = item[0]
                        add(cyc_ch, lt, payload, k & 0xFFFFFFFF)
                        if self._first_cycle is None:
                            self._first_cycle = k
                        self._last_cycle = k
                        self._n_cycles += 1
                    if chunk_t0 is None:
                        chunk_t0 = time.monotonic()
                    if mcap.chunk_bytes >= self._chunk_target:
                        self._cut_chunk()
                        chunk_t0 = None
                except Exception as e:  # noqa: BLE001 - reported by close(); the loop goes on counting drops
                    self._failed(e)
                    failed = True
                    self._count_drop(item)
            if chunk_t0 is not None and not failed and time.monotonic() - chunk_t0 >= self._chunk_seconds \
                    and may_write():
                try:                       # flush by time even when the queue never empties
                    self._cut_chunk()
                except Exception as e:  # noqa: BLE001 - reported by close()
                    self._failed(e)
                    failed = True
                chunk_t0 = None
            self._pause(park=False)

    def _failed(self, e: BaseException) -> None:
        """The writer thread could not write (disk full, ...): say so at once; the caller's loop goes
        on, every later item is counted as lost, close() reports it."""
        self._error = e
        self._failed_after = self._n_cycles
        import sys
        with contextlib.suppress(Exception):
            print(f"warning: {self.path}: logging stopped after {self._n_cycles} cycles "
                  f"({getattr(e, 'strerror', None) or e!r}); the run goes on, the cycles written so far "
                  "are readable with --recover", file=sys.stderr, flush=True)

    def _count_drop(self, item: Any) -> None:
        """Writer-side drops (after a write failure); separate counters from the control thread's."""
        if type(item) is tuple:
            self._lost[1] += 1
        elif type(item) is _Event:
            self._lost[2] += 1
        else:
            self._lost[0] += 1

    def _event_payload(self, e: _Event) -> bytes:
        m = self._event_cls(timestamp_ns=e.timestamp_ns or 0, cycle=e.cycle, source=e.source, kind=e.kind,
                            code=e.code, message=e.message)
        return m.SerializeToString()

    def _cut_chunk(self) -> None:
        # compress the chunk (in slices, in the loop's idle time), write it and its message index, flush
        self._mcap.flush_chunk(lambda: self._pause(park=True))
        self._chunks += 1

    # ---------------------------------------------------------------- closing

    def stats(self) -> RecorderStats:
        lost = self._lost
        return RecorderStats(self._n_cycles, self._n_frames, self._n_events, self.dropped_cycles + lost[0],
                             self.dropped_frames + lost[1], self.dropped_events + lost[2], self._chunks,
                             self._high_water,
                             None if self._error is None else repr(self._error))

    def failure(self) -> str | None:
        """One line on a writer failure (None if none): what failed, what was kept, what was lost."""
        if self._error is None:
            return None
        st = self.stats()
        why = getattr(self._error, "strerror", None) or repr(self._error)
        return (f"{self.path}: logging stopped after {self._failed_after} cycles ({why}); "
                f"{st.cycles_written} cycles reached the writer, those in complete chunks are readable with "
                f"--recover; {st.dropped_cycles} cycles and {st.dropped_frames} frames were not recorded")

    def close(self, reason: str = "closed") -> RecorderStats:
        """Drain the queue, write the summary and close the file (idempotent).  Raises LogError if
        the writer failed (disk full, ...); the file is still finalised when possible."""
        with self._close_lock:
            if self._closed:
                return self.stats()
            blocked = False
            if threading.current_thread() is threading.main_thread():
                # a second Ctrl-C / SIGTERM while finalising would leave a broken file: hold them
                signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
                blocked = True
            try:
                self._stopping = True
                self._go.set()
                self._thread.join()
                self._closed = True
                self._qmax = 0             # late calls count as drops
                _open_recorders.discard(self)
                st = self.stats()
                try:
                    self._mcap.add_metadata("hil.log_end", {
                        "cycles": str(st.cycles_written), "frames": str(st.frames_written),
                        "events": str(st.events_written), "dropped_cycles": str(st.dropped_cycles),
                        "dropped_frames": str(st.dropped_frames), "dropped_events": str(st.dropped_events),
                        "first_cycle": "" if self._first_cycle is None else str(self._first_cycle),
                        "last_cycle": "" if self._last_cycle is None else str(self._last_cycle),
                        "queue_high_water": "" if self._reproducible else str(st.queue_high_water),
                        "reason": reason, "writer_error": st.error or "",
                        "wall_end_ns": "" if self._reproducible else str(time.time_ns()),
                    })
                    self._mcap.finish()
                    self._stream.close()
                except Exception as e:  # noqa: BLE001
                    with contextlib.suppress(Exception):
                        self._stream.close()
                    if self._error is None:
                        self._error, self._failed_after = e, self._n_cycles
                    raise LogError(f"{self.failure()}; the file was not finalised") from None
                if self._error is not None:
                    raise LogError(self.failure() or "")
                return st
            finally:
                if blocked:
                    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        reason = "closed" if exc_type is None else (
            "interrupted" if issubclass(exc_type, KeyboardInterrupt) else f"error: {exc_type.__name__}")
        self.close(reason)


def theta_widths(controller: Any, y0_rad: float = 0.0) -> tuple[int, int]:
    """(n_theta_f, n_theta_g) to declare for a controller's log.

    A controller whose parameter vectors grow (AFNC adds rules online) should offer
    ``theta_widths() -> (n_f, n_g)`` with its maximum sizes; otherwise one probe step from
    ``initial_state(y0)`` gives the sizes (controllers are pure, so the probe changes nothing).
    Vectors shorter than declared are logged NaN-padded, longer ones cut (logs/schema.py)."""
    fn = getattr(controller, "theta_widths", None)
    if callable(fn):
        n_f, n_g = fn()
        return int(n_f), int(n_g)
    _, _, d = controller.step(controller.initial_state(y0_rad), y0_rad, 0.0)
    return len(d.theta_f), len(d.theta_g)


def case_log_path(path: str | Path, index: int, n_cases: int) -> Path:
    """The log file of case ``index`` when a run of ``n_cases`` cases was asked to log to ``path``:
    path itself for one case; else ``{stem}-{index:02d}{suffix}`` (run.mcap -> run-00.mcap,
    run-01.mcap), the naming hil excite uses too.  A ``{case}`` in path is replaced by the index."""
    path = Path(path)
    if "{case}" in str(path):
        return Path(str(path).replace("{case}", f"{index:02d}"))
    return path if n_cases == 1 else path.with_name(f"{path.stem}-{index:02d}{path.suffix or '.mcap'}")


def default_log_path(scenario_name: str, index: int, *, root: str | Path = "runs",
                     when: float | None = None) -> Path:
    """runs/YYYYmmdd-HHMMSS-{scenario}-{index:02d}.mcap (local time), made unique with -2, -3, ..."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(time.time() if when is None else when))
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in scenario_name) or "run"
    base = Path(root) / f"{stamp}-{safe}-{index:02d}.mcap"
    p, k = base, 2
    while p.exists():
        p = base.with_name(f"{base.stem}-{k}{base.suffix}")
        k += 1
    return p


def fanout(*sinks: Any) -> Any:
    """One CycleRecord sink calling several (e.g. Recorder.cycle and LiveSink.cycle)."""
    sinks = tuple(s for s in sinks if s is not None)
    if len(sinks) == 1:
        return sinks[0]

    def sink(record: CycleRecord) -> None:
        for s in sinks:
            s(record)
    return sink


def nan_if_none(v: float | None) -> float:
    return math.nan if v is None else v
