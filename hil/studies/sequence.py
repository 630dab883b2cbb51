"""Frame accounting by sequence number, and a timing tap between a node and its transport.

``SequenceTracker`` counts, from the 16-bit sample numbers a stream carries (SENSOR.sample,
COMMAND.cycle), the frames received, lost, duplicated, out of order and late. Pure: times are
passed in. ``Tap`` wraps a FrameTransport: it feeds the trackers of the streams it receives,
stamps each poll and send for the latency breakdown, remembers when each SENSOR sample was
sent, and can drop one outgoing frame on purpose (to prove the accounting sees it).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hil.errors import ConfigError, ProtocolError
from hil.protocol import COMMAND_ID, SENSOR_ID, Command, Sensor, decode
from hil.transport import FrameTransport, RxFrame, TransportStats

WRAP = 1 << 16
HALF = WRAP // 2
GAP_MEMORY = 4096        # a missing number this far behind the newest is final: lost
EVENT_MEMORY = 100_000   # gap / duplicate events kept with their times (the first and last half)


class EventLog:
    """Timed events (t_ns, n) in time order, in bounded memory: the first and the last
    EVENT_MEMORY // 2 kept as they are, those between only summed (count, sum of n, time span),
    so a window whose ends fall among the kept ones still sums exactly (``window_sum``)."""

    __slots__ = ("keep", "head", "tail", "mid_count", "mid_sum", "mid_from_ns", "mid_to_ns")

    def __init__(self, keep: int = EVENT_MEMORY // 2) -> None:
        self.keep = keep
        self.head: list[tuple[int, int]] = []
        self.tail: deque[tuple[int, int]] = deque()
        self.mid_count = self.mid_sum = 0
        self.mid_from_ns: int | None = None
        self.mid_to_ns: int | None = None

    def add(self, t_ns: int, n: int = 1) -> None:
        if len(self.head) < self.keep:
            self.head.append((t_ns, n))
            return
        self.tail.append((t_ns, n))
        if len(self.tail) > self.keep:
            t, k = self.tail.popleft()
            self.mid_count += 1
            self.mid_sum += k
            if self.mid_from_ns is None:
                self.mid_from_ns = t
            self.mid_to_ns = t

    def __len__(self) -> int:
        return len(self.head) + self.mid_count + len(self.tail)

    def as_dict(self) -> dict[str, Any]:
        return {"head": self.head, "tail": list(self.tail), "middle": {
            "count": self.mid_count, "sum": self.mid_sum,
            "from_ns": self.mid_from_ns, "to_ns": self.mid_to_ns}}


def window_sum(doc: dict[str, Any], lo: int, hi: int) -> int | None:
    """The sum of n over the events of an ``EventLog.as_dict()`` with lo < t <= hi; None when
    lo or hi falls among the summed middle ones (not known exactly)."""
    total = sum(int(n) for t, n in (*doc["head"], *doc["tail"]) if lo < t <= hi)
    mid = doc["middle"]
    if not mid["count"]:
        return total
    a, b = mid["from_ns"], mid["to_ns"]
    if lo < a and b <= hi:
        return total + int(mid["sum"])
    if hi < a or b <= lo:
        return total
    return None


class SequenceTracker:
    """Counts of one stream of 16-bit sequence numbers; ``period_ns`` sets "late".

    A frame is late when it arrives more than one period after the line of earliest arrivals
    (arrival - seq * period, running minimum): the sender keeps a fixed grid, so a frame
    behind that line by a period has missed the cycle that needed it.
    """

    __slots__ = ("period_ns", "received", "duplicated", "out_of_order", "late", "_hi", "_missing",
                 "_order", "_lost_final", "_base_ns", "first", "last", "first_ns", "last_ns", "gaps",
                 "dups")

    def __init__(self, period_ns: int) -> None:
        if period_ns <= 0:
            raise ConfigError(f"period_ns must be > 0, got {period_ns!r}")
        self.period_ns = period_ns
        self.received = 0
        self.duplicated = 0
        self.out_of_order = 0
        self.late = 0
        self._hi: int | None = None          # newest number, unwrapped
        self._missing: set[int] = set()      # numbers skipped that may still come
        self._order: deque[int] = deque()    # the same, oldest first (may hold filled ones)
        self._lost_final = 0
        self._base_ns: int | None = None     # running min of arrival - seq * period
        self.first: int | None = None
        self.last: int | None = None
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self.gaps = EventLog()     # (time, numbers skipped) of each jump
        self.dups = EventLog()     # (time, 1) of each duplicate

    def feed(self, seq16: int, t_ns: int) -> None:
        hi = self._hi
        if hi is None:
            n = seq16
            self._hi = self.first = n
            self.received = 1
            self.first_ns = t_ns
        else:
            d = (seq16 - hi) % WRAP
            if d >= HALF:
                d -= WRAP
            n = hi + d
            if d > 0:
                if d > 1:
                    gap = range(hi + 1, n)
                    self._missing.update(gap)
                    self._order.extend(gap)
                    self.gaps.add(t_ns, d - 1)
                self._hi = n
                self.received += 1
                order, missing = self._order, self._missing
                while order and order[0] < n - GAP_MEMORY:
                    m = order.popleft()
                    if m in missing:
                        missing.discard(m)
                        self._lost_final += 1
            elif n in self._missing:
                self._missing.discard(n)
                self.out_of_order += 1
                self.received += 1
            else:
                self.duplicated += 1
                self.dups.add(t_ns)
                self.last_ns = t_ns     # the window ends with the last frame of any kind
                return
        self.last = self._hi
        self.last_ns = t_ns
        grid = t_ns - n * self.period_ns
        if self._base_ns is None or grid < self._base_ns:
            self._base_ns = grid
        elif grid - self._base_ns > self.period_ns:
            self.late += 1

    @property
    def lost(self) -> int:
        """Numbers skipped and not (yet) received: lost on the way (or never sent)."""
        return self._lost_final + len(self._missing)

    @property
    def expected(self) -> int:
        return 0 if self._hi is None or self.first is None else self._hi - self.first + 1

    def as_dict(self) -> dict[str, int]:
        return {"expected": self.expected, "received": self.received, "lost": self.lost,
                "duplicated": self.duplicated, "out_of_order": self.out_of_order,
                "late": self.late}

    def window(self) -> dict[str, Any]:
        """The counts with the times of the first and last frame (for ``on_the_bus``)."""
        return {**self.as_dict(), "first_ns": self.first_ns, "last_ns": self.last_ns}

    def events(self) -> dict[str, Any]:
        return {"gaps": self.gaps.as_dict(), "dups": self.dups.as_dict()}


def on_the_bus(received: dict[str, Any], sent_events: dict[str, Any] | None) -> dict[str, Any]:
    """A stream's counts as the receiver saw them, less what the sender never sent (slots it
    skipped after an overrun; for COMMAND also samples it never answered) and what it sent
    twice (a COMMAND repeated when no new SENSOR came), within the receiver's window: the rest
    was lost or duplicated on the way. Without the sender's events the raw counts stay."""
    d = {k: v for k, v in received.items() if k not in ("first_ns", "last_ns")}
    lo, hi = received.get("first_ns"), received.get("last_ns")
    not_sent = repeated = None
    if sent_events is not None and lo is not None and hi is not None:
        not_sent = window_sum(sent_events["gaps"], lo, hi)
        repeated = window_sum(sent_events["dups"], lo, hi)
    if not_sent is None or repeated is None:
        # without the sender's events over the window the raw counts stay (lost = gaps of any kind)
        d["sender_accounted"] = False
        return d
    d.update({"expected": int(received["expected"]) - not_sent,
              "lost": max(0, int(received["lost"]) - not_sent),
              "duplicated": max(0, int(received["duplicated"]) - repeated),
              "not_sent_by_sender": not_sent, "repeated_by_sender": repeated,
              "sender_accounted": True})
    return d


@dataclass(frozen=True, slots=True)
class DropRule:
    """Drop one outgoing sample with this id: the first frame whose sequence number is
    ``after`` samples past the loop's first COMMAND (its cycle, as sent or received here), or
    later (a sender may skip a number, e.g. a slot lost to an overrun), and every repeat of
    that number (a controller re-sends its last COMMAND when no new SENSOR came: a repeat
    would otherwise deliver the dropped sample and nothing would be lost)."""

    arbitration_id: int
    after: int

    def __post_init__(self) -> None:
        if self.arbitration_id not in (SENSOR_ID, COMMAND_ID):
            raise ConfigError(f"drop rule: arbitration_id must be SENSOR or COMMAND, got "
                              f"{self.arbitration_id:#x}")
        if not 0 <= self.after < HALF:
            raise ConfigError(f"drop rule: after must be in 0..{HALF - 1}, got {self.after}")


def _seq_of(arbitration_id: int, data: bytes) -> int | None:
    try:
        f = decode(arbitration_id, data)
    except ProtocolError:
        return None
    if isinstance(f, Sensor):
        return f.sample
    if isinstance(f, Command):
        return f.cycle
    return None  # pragma: no cover - ids filtered by the caller


class Tap:
    """A FrameTransport around another one; see the module docstring.

    Per cycle (``take_cycle()`` resets): time spent inside poll() calls (and in recv() calls
    after the frame they waited for had arrived), the kernel stamp of
    the newest SENSOR polled, and when the first COMMAND send started (another actuator's
    protocol: its measurement and set-point frames, ``hil.drives.wire_frames``). ``sent_sensor_ns``
    (when ``keep_sent``) maps each SENSOR sample sent to the clock just before its send.
    """

    def __init__(self, inner: FrameTransport, now_ns: Callable[[], int], *, period_ns: int,
                 rx_ids: tuple[int, ...] = (), drop: DropRule | None = None,
                 keep_sent: bool = False, measurement_id: int = SENSOR_ID,
                 setpoint_id: int = COMMAND_ID) -> None:
        self.inner = inner
        # the frames the per-cycle figures follow (another actuator's protocol: its own)
        self.measurement_id, self.setpoint_id = measurement_id, setpoint_id
        self.name = inner.name
        self.now_ns = now_ns
        self.trackers = {i: SequenceTracker(period_ns) for i in rx_ids}
        self.sent = {i: SequenceTracker(period_ns) for i in (SENSOR_ID, COMMAND_ID)
                     if i not in rx_ids}
        self.drop = drop
        self.dropped_seq: int | None = None   # the sample dropped: its repeats are dropped too
        self.dropped_on_purpose = 0           # samples dropped (a repeat is not counted again)
        self.sent_sensor_ns: list[tuple[int, int]] | None = [] if keep_sent else None
        self.poll_ns = 0
        self.sensor_stamp_ns: int | None = None
        self.sensor_rx_ns: int | None = None
        self.sensor_seq: int | None = None
        self.command_send_ns: int | None = None
        self.stamps_from_bus = 0      # SENSOR frames whose stamp differs from the poll time

    @property
    def stats(self) -> TransportStats:
        return self.inner.stats

    @property
    def bus(self) -> object:
        """The python-can bus below (the canopen library's periodic heartbeat runs on it)."""
        return getattr(self.inner, "bus", None)

    def take_cycle(self) -> tuple[int, int | None, int | None, int | None]:
        """(ns inside poll(), stamp and sample of the newest SENSOR polled, start of the first
        COMMAND send) since the last call."""
        out = (self.poll_ns, self.sensor_stamp_ns, self.sensor_seq, self.command_send_ns)
        self.poll_ns = 0
        self.sensor_stamp_ns = self.sensor_rx_ns = self.sensor_seq = self.command_send_ns = None
        return out

    def _seen(self, rx: RxFrame | None) -> RxFrame | None:
        if rx is not None:
            # a frame that came in after the caller's "now" (rx_ns) carries rx_ns as its stamp
            # (the transport never stamps into the future): take the clock instead, later than
            # the true arrival but never earlier
            stamp = rx.stamp_ns
            if stamp == rx.rx_ns:
                stamp = self.now_ns()
            else:
                self.stamps_from_bus += 1
            tr = self.trackers.get(rx.arbitration_id)
            seq = None
            if tr is not None:
                seq = _seq_of(rx.arbitration_id, rx.data)
                if seq is not None:
                    tr.feed(seq, stamp)
            if rx.arbitration_id == self.measurement_id:
                self.sensor_stamp_ns, self.sensor_rx_ns = stamp, rx.rx_ns
                self.sensor_seq = seq
        return rx

    def poll(self, rx_ns: int) -> RxFrame | None:
        t0 = self.now_ns()
        rx = self.inner.poll(rx_ns)
        self.poll_ns += self.now_ns() - t0
        return self._seen(rx)

    def recv(self, timeout_s: float | None, now_ns: int | None = None,
             coarse: bool = False) -> RxFrame | None:
        rx = self._seen(self.inner.recv(timeout_s, now_ns, coarse))
        if rx is not None and rx.stamp_ns < rx.rx_ns:
            # the receive part of a frame waited for: from its arrival (or the call, when it
            # was already there) to the wake-up that read it (no clock read of its own)
            start = rx.stamp_ns if now_ns is None or now_ns < rx.stamp_ns else now_ns
            if rx.rx_ns > start:
                self.poll_ns += rx.rx_ns - start
        return rx

    def send(self, arbitration_id: int, data: bytes, deadline_ns: int | None = None) -> bool:
        t = self.now_ns()
        if arbitration_id == self.setpoint_id and self.command_send_ns is None:
            self.command_send_ns = t
        tr = self.sent.get(arbitration_id)
        seq = None
        if tr is not None:
            seq = _seq_of(arbitration_id, data)
            if seq is not None:
                tr.feed(seq, t)
                if self.sent_sensor_ns is not None and arbitration_id == SENSOR_ID:
                    self.sent_sensor_ns.append((seq, t))
        rule = self.drop
        if rule is not None and arbitration_id == rule.arbitration_id and seq is not None:
            if seq == self.dropped_seq:
                return True      # a repeat of the dropped sample: lost on the way as well
            if self.dropped_seq is None and self._due_to_drop(seq, rule):
                self.dropped_seq = seq
                self.dropped_on_purpose += 1
                return True      # sent, as far as this node knows: lost on the way
        return self.inner.send(arbitration_id, data, deadline_ns)

    def _due_to_drop(self, seq: int, rule: DropRule) -> bool:
        tr = self.sent.get(COMMAND_ID) or self.trackers.get(COMMAND_ID)
        if tr is None or tr.first is None:
            return False
        return (seq - (tr.first + rule.after)) % WRAP < HALF

    def close(self) -> None:
        self.inner.close()

    def report(self) -> dict[str, Any]:
        """What the other side needs to account for frames: this side's received streams
        (with their windows) and the gap/duplicate events of the streams it sent."""
        return {"streams": {f"{i:#x}": t.window() for i, t in self.trackers.items()},
                "sent": {f"{i:#x}": t.events() for i, t in self.sent.items()},
                "dropped_on_purpose": self.dropped_on_purpose}
