"""The node skeleton both nodes share: run modes and timeout defaults, the heartbeat schedule,
the frame tap (Tapped: every frame to the recorder), the clean-stop flag that SIGINT/SIGTERM set,
and the summary helpers. The protocol itself is the drive's (hil.drives)."""

from __future__ import annotations

import contextlib
from array import array
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from enum import Enum
from typing import Any

from hil.drives import FOREIGN_SENDER
from hil.errors import ConfigError
from hil.protocol import Fault
from hil.transport import FrameTransport, RxFrame


def int_trace() -> array:
    """A per-cycle trace of integers: 8 bytes an entry (a list of ints costs about 36)."""
    return array("q")


def float_trace() -> array:
    """A per-cycle trace of floats: 8 bytes an entry (a list of floats costs 32)."""
    return array("d")

FrameSink = Callable[[int, int, bytes, str], None]

class RunMode(Enum):
    """lockstep: one period per exchanged frame pair, bit-reproducible; realtime: the clock."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


WATCHDOG_CAP_NS = 100_000_000       # 100 ms: the longest real-time watchdog / sensor timeout
DEFAULT_TIMEOUT_PERIODS = 5         # default watchdog / sensor timeout, in periods
LOCKSTEP_TIMEOUT_NS = 1_000_000_000  # default in lockstep (timing must not change the outcome)
SEND_BUDGET_NS = 20_000_000         # lockstep and stop frames: how long a busy bus is retried
PROBE_NS = 5_000_000                # lockstep stall probe: its sleep ...
STALL_NS = 20_000_000               # ... and the oversleep that counts as a stall of the process


def default_timeout_ns(period_ns: int, lockstep: bool) -> int:
    """Default watchdog / sensor timeout: 5 periods capped at 100 ms; 1 s in lockstep."""
    if lockstep:
        return LOCKSTEP_TIMEOUT_NS
    return min(DEFAULT_TIMEOUT_PERIODS * period_ns, WATCHDOG_CAP_NS)


DEFAULT_PEER_TIMEOUT_BEATS = 10     # peer heartbeat timeout, in the peer's heartbeat periods
DEFAULT_BAD_FRAME_LIMIT = 10        # more than this many rejected frames ...
DEFAULT_BAD_FRAME_WINDOW_NS = 100_000_000   # ... within 100 ms -> BAD_FRAME_LIMIT


def default_peer_timeout_ns(heartbeat_period_ns: int, lockstep: bool) -> int:
    """Default peer heartbeat timeout: 10 heartbeat periods (100 ms for the bench); 1 s in lockstep."""
    if lockstep:
        return LOCKSTEP_TIMEOUT_NS
    return DEFAULT_PEER_TIMEOUT_BEATS * heartbeat_period_ns


@dataclass(frozen=True, slots=True)
class Supervision:
    """How a node supervises its peer (both nodes, issue 16).

    peer_timeout_ns: no heartbeat from the peer for this long, once the node runs (the
    controller from its first measurement, the plant from the first valid command) ->
    fault HEARTBEAT_TIMEOUT; None = the peer's heartbeat is not supervised.
    bad_frame_limit / bad_frame_window_ns: more than bad_frame_limit rejected frames within
    the window -> fault BAD_FRAME_LIMIT. Any frame with one of this node's own ids
    (FOREIGN_SENDER: a second controller, or a second plant, on the bus) is the same fault at
    once: two senders of one stream make the peer's counter check reject both.
    """

    peer_timeout_ns: int | None = None
    bad_frame_limit: int = DEFAULT_BAD_FRAME_LIMIT
    bad_frame_window_ns: int = DEFAULT_BAD_FRAME_WINDOW_NS

    def __post_init__(self) -> None:
        if self.peer_timeout_ns is not None and not (
                isinstance(self.peer_timeout_ns, int) and self.peer_timeout_ns > 0):
            raise ConfigError(f"--peer-timeout-ms must be > 0, got {self.peer_timeout_ns!r} ns")
        if isinstance(self.bad_frame_limit, bool) or not isinstance(self.bad_frame_limit, int) \
                or self.bad_frame_limit < 0:
            raise ConfigError(f"--bad-frame-limit must be an integer >= 0, got {self.bad_frame_limit!r}")
        if not (isinstance(self.bad_frame_window_ns, int) and self.bad_frame_window_ns > 0):
            raise ConfigError(f"--bad-frame-window-ms must be > 0, got {self.bad_frame_window_ns!r} ns")


class PeerSupervisor:
    """Supervision of the peer node (see Supervision): ``rejected`` after every frame the
    drive refused, ``check`` once per cycle; both return (fault, reason) when it trips."""

    __slots__ = ("sup", "armed_ns", "_times", "_foreign")

    def __init__(self, sup: Supervision) -> None:
        self.sup = sup
        self.armed_ns: int | None = None
        self._times: deque[int] = deque(maxlen=sup.bad_frame_limit + 1)
        self._foreign = 0

    def arm(self, now_ns: int) -> None:
        if self.armed_ns is None:
            self.armed_ns = now_ns

    def rejected(self, now_ns: int, rejects: Counter[str]) -> tuple[Fault, str] | None:
        foreign = rejects.get(FOREIGN_SENDER, 0)
        if foreign > self._foreign:
            self._foreign = foreign
            return Fault.BAD_FRAME_LIMIT, ("a frame with this node's own id arrived from another "
                                          "sender (a second node of the same kind on the bus?)")
        t = self._times
        t.append(now_ns)
        if len(t) == t.maxlen and now_ns - t[0] <= self.sup.bad_frame_window_ns:
            return Fault.BAD_FRAME_LIMIT, (
                f"more than {self.sup.bad_frame_limit} rejected frames within "
                f"{self.sup.bad_frame_window_ns / 1e6:g} ms ({format_counts(dict(rejects))})")
        return None

    def deadline_ns(self, peer_heartbeat_ns: int | None) -> int | None:
        timeout, armed = self.sup.peer_timeout_ns, self.armed_ns
        if timeout is None or armed is None:
            return None
        last = armed if peer_heartbeat_ns is None or peer_heartbeat_ns < armed else peer_heartbeat_ns
        return last + timeout

    def check(self, now_ns: int, peer_heartbeat_ns: int | None) -> tuple[Fault, str] | None:
        due = self.deadline_ns(peer_heartbeat_ns)
        if due is None or now_ns < due:
            return None
        assert self.sup.peer_timeout_ns is not None
        return Fault.HEARTBEAT_TIMEOUT, (f"no heartbeat from the peer for "
                                         f"{self.sup.peer_timeout_ns / 1e6:g} ms")


@contextlib.contextmanager
def internal_fault(on_error: Callable[[Exception], None]) -> Iterator[None]:
    """A bug in a node's loop (any Exception): ``on_error`` puts the node in its safe state
    and tells the peer (fault INTERNAL), as far as it still can; then the error propagates."""
    try:
        yield
    except Exception as e:
        with contextlib.suppress(Exception):
            on_error(e)
        raise


class StallProbe:
    """How long this process did not run, for lockstep timeouts: a thread sleeps PROBE_NS at a
    time and adds every oversleep of at least STALL_NS to ``total`` (a process not scheduled on a
    loaded machine, a guest the host did not run). A stall is not a lost frame: the peer did not
    run either, or its frames wait unread in the socket. A lockstep timeout armed at
    ``mark = probe.total`` is due ``probe.since(mark)`` later, so a stall delays it by its length
    instead of tripping it, and a frame really lost still trips it (the loop listens throughout;
    the small oversleeps of a busy machine are not counted). Real-time loops do not use it: there
    a stall is what the timeouts are for."""

    def __init__(self, enabled: bool = True, on_start: Callable[[], None] | None = None) -> None:
        """enabled=False (a simulated clock, which does not stall): no thread, total stays 0.
        ``on_start`` runs first in the probe's thread (a real-time priority: the campaign's
        real-time runner measures the machine's stalls with it)."""
        import threading
        self.total = 0
        self.worst_ns = 0                      # the longest oversleep, counted or not ...
        self.worst_at_ns: int | None = None    # ... and when the probe woke from it
        self._slept_at: int | None = None      # when the probe last went to sleep
        self._on_start = on_start
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if enabled:
            self._thread = threading.Thread(target=self._run, name="stall-probe", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        import time
        if self._on_start is not None:
            self._on_start()
        while not self._stop.is_set():
            self._slept_at = t0 = time.monotonic_ns()
            time.sleep(PROBE_NS * 1e-9)
            t1 = time.monotonic_ns()
            late = t1 - t0 - PROBE_NS
            if late > self.worst_ns:
                self.worst_ns, self.worst_at_ns = late, t1
            if late >= STALL_NS:
                self.total += late

    def since(self, mark: int, now_ns: int) -> int:
        """The stalls since ``mark``, the one going on included: the loop may run again before
        the probe does after a stall (the probe late by STALL_NS or more right now)."""
        late = now_ns - self._slept_at - PROBE_NS if self._slept_at is not None else 0
        return self.total - mark + (late if late >= STALL_NS else 0)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)

    def __enter__(self) -> "StallProbe":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class HeartbeatSchedule:
    """When a node sends its heartbeat: every period_ns, and at once after a state change."""

    __slots__ = ("period_ns", "next_ns")

    def __init__(self, period_ns: int, start_ns: int) -> None:
        self.period_ns = period_ns
        self.next_ns = start_ns

    def due(self, now_ns: int, changed: bool) -> bool:
        """True (and the next beat scheduled) when a heartbeat should go out at now_ns."""
        if changed or now_ns >= self.next_ns:
            self.next_ns = now_ns + self.period_ns
            return True
        return False


def send_all(send: Callable[..., bool], frames: Iterable[tuple[int, bytes]], deadline_ns: int) -> None:
    """Send each frame with the same deadline (the cycle's send budget)."""
    for f in frames:
        send(f[0], f[1], deadline_ns)


class Tapped:
    """A FrameTransport that reports every frame to ``frames`` (the recorder) as it passes:
    t_ns on the monotonic clock, the bus arrival stamp for rx, when send() returned for tx.
    A plain pass-through when ``frames`` is None."""

    __slots__ = ("inner", "name", "stats", "send", "recv", "poll")

    def __init__(self, inner: FrameTransport, frames: FrameSink | None, now_ns: Callable[[], int]) -> None:
        self.inner, self.name, self.stats = inner, inner.name, inner.stats
        send, recv, poll = inner.send, inner.recv, inner.poll
        if frames is None:
            self.send, self.recv, self.poll = send, recv, poll
            return

        def send_(arbitration_id: int, data: bytes, deadline_ns: int | None = None) -> bool:
            ok = send(arbitration_id, data, deadline_ns)
            if ok:
                frames(now_ns(), arbitration_id, data, "tx")
            return ok

        def recv_(timeout_s: float | None, now_ns: int | None = None,
                  coarse: bool = False) -> RxFrame | None:
            rx = recv(timeout_s, now_ns, coarse)
            if rx is not None:
                frames(rx.stamp_ns, rx.arbitration_id, rx.data, "rx")
            return rx

        def poll_(rx_ns: int) -> RxFrame | None:
            rx = poll(rx_ns)
            if rx is not None:
                frames(rx.stamp_ns, rx.arbitration_id, rx.data, "rx")
            return rx

        self.send, self.recv, self.poll = send_, recv_, poll_

    def close(self) -> None:
        self.inner.close()


def bus_line(tr: dict[str, Any]) -> str:
    """The summary line of a transport's counters."""
    return (f"  bus: sent {tr['tx_frames']}, send errors {format_counts(tr['tx_errors'])}, "
            f"retries {tr['tx_retries']}, dropped {tr['tx_dropped']}; received "
            f"{tr['rx_frames']}, filtered {format_counts(tr['rx_dropped'])}")


def format_counts(counts: dict[str, int]) -> str:
    items = [f"{k} {v}" for k, v in sorted(counts.items()) if v]
    return ", ".join(items) if items else "none"
