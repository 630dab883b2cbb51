"""Fault injection between a node and its bus: a FrameTransport around the real one.

``FaultyTransport(inner, faults, ...)`` is what a node is handed instead of its transport.
Each bus fault acts on the frames of its target id in the direction they pass this node:
frames the node sends (tx) and frames it receives (rx), so one wrapper around the sender or
the receiver of a frame covers a link in both directions. Spoof and babble are a third node
sharing this node's connection: what they inject goes out on the bus (the other node sees
it) and to this node's receive queue.

Position: in lockstep the sample index, read from the SENSOR.sample / COMMAND.cycle of the
frames passing (so resends and heartbeats do not shift a fault); in real time the clock
since the first COMMAND passed (the plant's time 0). The other actuators' protocols
(``frames``: hil.drives.wire_frames) carry no sample index: there a lockstep sample is one
frame of the protocol's pacing id (CiA 402's SYNC, ODrive's Set_Input_Torque, moteus' command;
a frame re-sent after a loss counts again), and t = 0 is the first set-point; their payload is
corrupted anywhere in its bytes (they have no CRC or counter to spare). Random choices
(probability, jitter, which bits to flip) are counter-based draws keyed by (seed, fault,
position, occurrence), so a lockstep run is reproducible whatever else crossed the wrapper.
Every fault reports its first frame and a summary through ``on_event(kind, message,
position)`` (the recorder's event channel).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from hil.clock import MONOTONIC, Clock
from hil.drives import ActuatorConfig, WireFrames, wire_frames
from hil.faults.spec import BUS_KINDS, FaultKind, FaultSpec
from hil.protocol import COMMAND_ID, DATA_IDS, SENSOR_ID
from hil.protocol.codec import profile2_crc
from hil.transport import FrameTransport, RxFrame, TransportStats
from plant_emulator.faults import uniform

EventHook = Callable[[str, str, int], None]
POSITION_IDS = (SENSOR_ID, COMMAND_ID)   # frames whose bytes 6-7 carry the sample index
REORDER_HOLD_NS = 1_000_000_000          # a held frame goes out anyway after this long


def reseal(arbitration_id: int, data: bytearray) -> bytes:
    """Recompute the E2E CRC (byte 0) after changing the payload."""
    data[0] = profile2_crc(bytes(data), DATA_IDS[arbitration_id])
    return bytes(data)


@dataclass
class _Active:
    """One bus fault as this wrapper runs it."""

    index: int
    spec: FaultSpec
    frame_id: int                  # the target's arbitration id (babble: unused)
    start: int
    end: int | None
    affected: int = 0
    burst_left: int = 0
    occurrence: dict[int, int] = field(default_factory=dict)   # position -> frames seen there
    counter_offset: int = 0
    last_counter: int | None = None
    babbled_at: int = -1

    def in_window(self, pos: int) -> bool:
        if pos < self.start or (self.end is not None and pos >= self.end):
            return False
        return self.spec.count is None or self.affected < self.spec.count


class FaultyTransport:
    """A FrameTransport that applies bus faults to one node's traffic (module docstring)."""

    def __init__(self, inner: FrameTransport, faults: Sequence[FaultSpec], *, lockstep: bool,
                 period_ns: int, seed: int = 0, clock: Clock = MONOTONIC,
                 on_event: EventHook | None = None, node: str = "",
                 frames: WireFrames | None = None) -> None:
        self.inner = inner
        self.frames = frames if frames is not None else wire_frames(ActuatorConfig(), lockstep)
        self.name = inner.name
        self.stats: TransportStats = inner.stats
        self.clock = clock
        self.lockstep = lockstep
        self.seed = seed
        self.node = node
        self.on_event = on_event
        names = self.frames.names
        self.faults = [_Active(i, f, names.get(f.target, -1), *f.window(period_ns, lockstep))
                       for i, f in enumerate(faults) if f.kind in BUS_KINDS]
        self._sample = -1
        self._origin_ns: int | None = None
        self._rx: list[tuple[int, int, int, bytes]] = []   # (due_ns, seq, id, data), delivered in order
        self._tx: list[tuple[int, int, int, bytes]] = []   # delayed sends
        self._seq = 0
        self._held: dict[tuple[str, int], tuple[int, bytes, int]] = {}   # reorder: (dir, id) -> frame
        self.injected = 0

    # ---------------------------------------------------------------- position
    @property
    def bus(self) -> object:
        """The python-can bus underneath (the canopen library sends and schedules on it)."""
        return getattr(self.inner, "bus", None)

    def _observe(self, arbitration_id: int, data: bytes, now: int) -> None:
        fr = self.frames
        if fr.pacing_id is not None:
            if arbitration_id == fr.pacing_id:
                self._sample += 1
            if self._origin_ns is None and arbitration_id == fr.origin_id:
                self._origin_ns = now
            return
        if arbitration_id in POSITION_IDS and len(data) == 8:
            s = data[6] | data[7] << 8
            if self._sample < 0:
                self._sample = s
            else:
                d = (s - self._sample) & 0xFFFF
                if 0 < d < 0x8000:
                    self._sample += d
            if self._origin_ns is None and arbitration_id == COMMAND_ID:
                self._origin_ns = now      # real time: t = 0 at the first COMMAND (plant time 0)

    def position(self, now: int) -> int:
        if self.lockstep:
            return self._sample
        return -1 if self._origin_ns is None else now - self._origin_ns

    def _event(self, kind: str, message: str, pos: int) -> None:
        if self.on_event is not None:
            self.on_event(kind, message, self._sample)

    def _hit(self, a: _Active, pos: int) -> None:
        a.affected += 1
        if a.affected == 1:
            self._event("FAULT_START", f"{self.node}: {a.spec.describe()}", pos)

    def _draw(self, a: _Active, pos: int, *extra: int) -> float:
        n = a.occurrence.get(pos, 0)
        return uniform(self.seed, a.index, pos, n, *extra)

    # ---------------------------------------------------------------- the faults
    def _apply(self, direction: str, arbitration_id: int, data: bytes, now: int
               ) -> list[tuple[int, bytes, int]]:
        """The frames (id, data, due_ns) that replace one frame passing in ``direction``."""
        self._observe(arbitration_id, data, now)
        pos = self.position(now)
        out = [(arbitration_id, data, now)]
        for a in self.faults:
            spec = a.spec
            kind = spec.kind
            if kind is FaultKind.BABBLE:
                if a.in_window(pos) and self._sample != a.babbled_at:
                    a.babbled_at = self._sample
                    for j in range(spec.frames_per_sample):
                        self._hit(a, pos)
                        self._inject(spec.frame_id, bytes(8), now)
                continue
            if arbitration_id != a.frame_id:
                continue
            if kind is FaultKind.SKIP_COUNTER and a.counter_offset:
                out = [(i, self._shift_counter(i, d, a.counter_offset), t) for i, d, t in out]
            if kind is FaultKind.STALE_COUNTER:
                prev, a.last_counter = a.last_counter, data[1] & 0xF
            if kind is FaultKind.SPOOF and direction == "tx":
                continue    # a spoofer answers what it sees arriving, at the receiver
            if kind is FaultKind.REORDER and (direction, arbitration_id) in self._held:
                out = out + [self._held.pop((direction, arbitration_id))[:2] + (now,)]
                continue    # the swap completes with the next frame of the stream
            if not a.in_window(pos) or not out:
                a.occurrence[pos] = a.occurrence.get(pos, 0) + 1
                continue
            draw = self._draw(a, pos)
            a.occurrence[pos] = a.occurrence.get(pos, 0) + 1
            if kind is FaultKind.DROP:
                if a.burst_left > 0 or draw < spec.probability:
                    a.burst_left = (spec.burst - 1) if a.burst_left == 0 else a.burst_left - 1
                    self._hit(a, pos)
                    out = []
            elif draw >= spec.probability:
                continue
            elif kind is FaultKind.DELAY:
                jitter = self._draw(a, pos, 7) * spec.jitter_ms
                self._hit(a, pos)
                out = [(i, d, t + round((spec.delay_ms + jitter) * 1e6)) for i, d, t in out]
            elif kind is FaultKind.DUPLICATE:
                self._hit(a, pos)
                out = out + out
            elif kind is FaultKind.REORDER:
                self._hit(a, pos)
                self._held[(direction, arbitration_id)] = (out[0][0], out[0][1], now + REORDER_HOLD_NS)
                out = out[1:]
            elif kind is FaultKind.CORRUPT:
                self._hit(a, pos)
                out = [(i, self._corrupt(a, pos, i, d), t) for i, d, t in out]
            elif kind is FaultKind.STALE_COUNTER:
                if prev is not None:
                    self._hit(a, pos)
                    out = [(i, self._set_counter(i, d, prev), t) for i, d, t in out]
            elif kind is FaultKind.SKIP_COUNTER:
                self._hit(a, pos)
                a.counter_offset += spec.skip
                out = [(i, self._shift_counter(i, d, spec.skip), t) for i, d, t in out]
            elif kind is FaultKind.SPOOF:
                self._hit(a, pos)
                self._inject(arbitration_id, self.frames.forge(arbitration_id, data, spec.value), now)
        # a frame held for reordering whose partner never came goes out late
        for key, (i, d, due) in list(self._held.items()):
            if now >= due and key[0] == direction:
                del self._held[key]
                out.append((i, d, now))
        return out

    def _corrupt(self, a: _Active, pos: int, arbitration_id: int, data: bytes) -> bytes:
        b = bytearray(data)
        f = a.spec.field
        lo, n = {"payload": (16, 48), "crc": (0, 8), "counter": (8, 4)}[f] if self.frames.e2e \
            else (0, 8 * len(data))
        bits: list[int] = []
        j = 0
        while len(bits) < a.spec.bits:       # distinct bits, drawn deterministically
            bit = lo + int(self._draw(a, pos, 100 + j) * n)
            j += 1
            if bit not in bits:
                bits.append(bit)
        for bit in bits:
            b[bit // 8] ^= 1 << (bit % 8)
        return reseal(arbitration_id, b) if f == "counter" else bytes(b)

    @staticmethod
    def _set_counter(arbitration_id: int, data: bytes, counter: int) -> bytes:
        b = bytearray(data)
        b[1] = (b[1] & 0xF0) | (counter & 0xF)
        return reseal(arbitration_id, b)

    def _shift_counter(self, arbitration_id: int, data: bytes, by: int) -> bytes:
        return self._set_counter(arbitration_id, data, (data[1] & 0xF) + by)

    def _inject(self, arbitration_id: int, data: bytes, now: int) -> None:
        """A third node's frame: on the bus, and in this node's receive queue first."""
        self.injected += 1
        self.inner.send(arbitration_id, data, now + 2_000_000)
        self._queue_rx(arbitration_id, data, now)

    def _queue_rx(self, arbitration_id: int, data: bytes, due: int) -> None:
        self._seq += 1
        self._rx.append((due, self._seq, arbitration_id, data))
        if len(self._rx) > 1 and due < self._rx[-2][0]:
            self._rx.sort()

    # ---------------------------------------------------------------- FrameTransport
    def _flush_tx(self, now: int) -> None:
        while self._tx and self._tx[0][0] <= now:
            _, _, i, d = self._tx.pop(0)
            self.inner.send(i, d, now + 2_000_000)

    def send(self, arbitration_id: int, data: bytes, deadline_ns: int | None = None) -> bool:
        now = self.clock.now_ns()
        self._flush_tx(now)
        for i, d, due in self._apply("tx", arbitration_id, bytes(data), now):
            if due <= now:
                self.inner.send(i, d, deadline_ns)
            else:
                self._seq += 1
                self._tx.append((due, self._seq, i, d))
                self._tx.sort()
        return True        # the node cannot know what the bus did to its frame

    def _ready(self, now: int) -> RxFrame | None:
        if self._rx and self._rx[0][0] <= now:
            due, _, i, d = self._rx.pop(0)
            return RxFrame(i, d, now, max(due, 0) if not self.lockstep else now)
        return None

    def _ingest(self, rx: RxFrame, now: int) -> None:
        # real time: a received frame is positioned (and delayed) from its arrival on the bus, not
        # from when the node got to it: after a stall of the node the frames queued in its socket
        # keep their times (else a drop from t would take frames that arrived before t)
        at = now if self.lockstep or rx.stamp_ns <= 0 else min(rx.stamp_ns, now)
        for i, d, due in self._apply("rx", rx.arbitration_id, rx.data, at):
            self._queue_rx(i, d, max(due, rx.stamp_ns))   # its (delayed) arrival time

    def poll(self, rx_ns: int) -> RxFrame | None:
        self._flush_tx(rx_ns)
        while True:
            got = self._ready(rx_ns)
            if got is not None:
                return got
            rx = self.inner.poll(rx_ns)
            if rx is None:
                return None
            self._ingest(rx, rx_ns)

    def recv(self, timeout_s: float | None, now_ns: int | None = None,
             coarse: bool = False) -> RxFrame | None:
        # coarse allows a late timeout: the injected delays keep their fine one
        clock = self.clock
        now = clock.now_ns() if now_ns is None else now_ns
        deadline = None if timeout_s is None else now + int(max(timeout_s, 0.0) * 1e9)
        while True:
            self._flush_tx(now)
            got = self._ready(now)
            if got is not None:
                return got
            wake = deadline
            for due in (self._rx[0][0] if self._rx else None, self._tx[0][0] if self._tx else None):
                if due is not None and (wake is None or due < wake):
                    wake = due
            wait = None if wake is None else max(wake - now, 0) * 1e-9
            rx = self.inner.recv(wait, now)
            now = clock.now_ns()
            if rx is not None:
                self._ingest(rx, now)
            elif deadline is not None and now >= deadline and not (self._rx and self._rx[0][0] <= now):
                return None

    def summary(self) -> list[dict[str, object]]:
        return [{"fault": a.index, "kind": a.spec.kind.value, "target": a.spec.target,
                 "affected": a.affected} for a in self.faults]

    def close(self) -> None:
        for a in self.faults:
            if a.affected:
                self._event("FAULT_SUMMARY", f"{self.node}: {a.spec.kind.value} {a.spec.target}: "
                            f"{a.affected} frames affected", self._sample)
        self.inner.close()
