"""The CAN transport: a thin wrapper over a python-can bus, chosen by ``INTERFACE:CHANNEL``.

What it adds to ``can.BusABC``, and nothing more:

* ``--bus`` parsing and the shared ``auto`` default (``resolve_bus``): ``socketcan:vcan0``
  when this kernel has vcan0, else ``$HIL_BUS`` (what ``hil demo`` sets for the processes it
  starts inside its fallback), else a TransportError that says how to get a bus.
* a large socket receive buffer (vcan drops frames silently when a receiver's buffer is
  full): ``SO_RCVBUFFORCE`` when allowed, else ``SO_RCVBUF`` (capped by net.core.rmem_max);
  the size obtained is reported.
* ``send`` with a deadline: ``CanOperationError`` (ENOBUFS from a qdisc, "Transmit buffer
  full", ...) and ``CanTimeoutError`` are counted by kind and retried with a short back-off
  until the deadline (the caller's cycle budget); then the frame is dropped and counted.
  It never raises for a busy bus.
* ``recv`` with a timeout that drops extended-id, remote, error and FD frames before anyone
  decodes them (counted), and, for interfaces that loop a sender's frames back to itself
  (``udp_multicast``), the node's own frames.
* CAN FD (``fd=True``, python-can's socketcan with ``fd=True``; moteus speaks it): every
  frame is sent as a CAN FD frame with bit-rate switch (up to 64 bytes; the caller pads to
  a valid FD length), FD frames are received with ``RxFrame.fd`` set. ``extended=True``
  delivers 29-bit-id frames too. An id with bit 31 set (``CAN_EFF_FLAG``, SocketCAN's own
  convention) is a 29-bit extended id, both ways; classic 11-bit ids are unchanged.
* the rule that multicast never happens in the machine's own network namespace:
  ``udp_multicast`` is refused unless this process's namespace has no interface but
  loopback (``unshare -n``), so no multicast can leave it.

No decoding here: frames are ``(arbitration_id, bytes)``; the codec lives in hil.protocol.
"""

from __future__ import annotations

import errno
import os
import select
import socket
import struct
import time
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import can
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from hil.clock import MONOTONIC, Clock, MonotonicClock, wall_minus_monotonic_ns
from hil.errors import TransportError
from hil.mmsg import Ancillary, BatchReader, batch_reader

AUTO = "auto"
VCAN = "vcan0"
ENV_BUS = "HIL_BUS"                     # the bus 'auto' falls back to (set by hil demo)
DEFAULT_RCVBUF = 8 << 20                # bytes asked for; the kernel doubles what it grants
DEFAULT_SEND_BUDGET_NS = 2_000_000      # retry budget of send() when the caller gives no deadline
# send errors that are not a busy bus: the interface is down or gone, so a retry within the
# cycle cannot succeed (it would only spin the cycle past its slot): dropped at once, counted
NOT_BUSY = frozenset({"ENETDOWN", "ENXIO", "ENODEV"})
RETRY_BACKOFF_NS = 100_000              # sleep between send attempts
ECHO_WINDOW = 512                       # own frames remembered for loop-back suppression
ECHOING_INTERFACES = frozenset({"udp_multicast"})
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
CAN_FRAME = struct.Struct("=IB3x8s")           # struct can_frame (classic CAN, 16 bytes)
CANFD_FRAME = struct.Struct("=IBB2x64s")       # struct canfd_frame (id, len, flags, 64 bytes)
CAN_HEADER = struct.Struct("=IB")
CANFD_MTU = 72
CANFD_BRS = 0x01                               # canfd_frame.flags: bit-rate switch
CANFD_MAX_DLEN = 64
CANFD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)   # the DLC codes' lengths
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
TIMESPEC = struct.Struct("@ll")
TIMEVAL = struct.Struct("@ll")                 # struct timeval (SO_RCVTIMEO)
ANCILLARY_SIZE = socket.CMSG_SPACE(TIMESPEC.size)


@dataclass(frozen=True, slots=True)
class BusSpec:
    """A python-can interface and channel, e.g. ``socketcan:vcan0`` or ``virtual:bench``."""

    interface: str
    channel: str

    def __str__(self) -> str:
        return f"{self.interface}:{self.channel}"


def parse_bus(text: str) -> BusSpec:
    """``INTERFACE:CHANNEL`` -> BusSpec (the channel may itself contain ':', e.g. IPv6)."""
    interface, sep, channel = text.strip().partition(":")
    interface = interface.strip()
    if not sep or not interface or not channel.strip():
        raise TransportError(f"--bus must be 'auto' or INTERFACE:CHANNEL (e.g. socketcan:vcan0, "
                             f"virtual:bench), got {text!r}")
    if interface not in can.VALID_INTERFACES:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise TransportError(f"--bus {text}: unknown python-can interface {interface!r} "
                             f"(known: {known})")
    return BusSpec(interface, channel.strip())


def vcan_present(channel: str = VCAN) -> bool:
    """True when this kernel has the SocketCAN interface ``channel``."""
    return os.path.exists(f"/sys/class/net/{channel}")


@dataclass(frozen=True, slots=True)
class BusChoice:
    """The bus a run uses, and why (every run prints both)."""

    spec: BusSpec
    reason: str

    def __str__(self) -> str:
        return f"{self.spec} ({self.reason})"


def resolve_bus(text: str, env: Mapping[str, str] | None = None) -> BusChoice:
    """``--bus`` -> BusChoice. ``auto``: socketcan:vcan0 if present, else $HIL_BUS, else error."""
    env = os.environ if env is None else env
    if text.strip() != AUTO:
        return BusChoice(parse_bus(text), "from --bus")
    if vcan_present():
        where = " in the User-Mode-Linux guest" if env.get("HIL_GUEST") == "uml" else ""
        return BusChoice(BusSpec("socketcan", VCAN), f"auto: SocketCAN {VCAN} exists{where}")
    fallback = env.get(ENV_BUS, "").strip()
    if fallback and fallback != AUTO:
        return BusChoice(parse_bus(fallback), f"auto: no {VCAN} here; ${ENV_BUS}={fallback}")
    raise TransportError(
        f"--bus auto: this kernel has no SocketCAN {VCAN} and ${ENV_BUS} is not set. Run both "
        "processes inside the project's CAN harness (hil/guest/vcan-guest CMD ...), let "
        "'hil demo' pick a fallback, or pass --bus INTERFACE:CHANNEL")


def network_interfaces() -> list[str]:
    """The interfaces of this process's network namespace (/proc/self/net/dev; /sys/class/net
    shows the namespace sysfs was mounted in, not ours)."""
    try:
        with open("/proc/self/net/dev") as f:
            lines = f.read().splitlines()[2:]
    except OSError:
        return []
    return [ln.split(":", 1)[0].strip() for ln in lines if ":" in ln]


def in_private_netns() -> bool:
    """True when this process's network namespace has loopback only (CAN interfaces carry no
    IP and do not count): a namespace made for the purpose, never the machine's own."""
    names = network_interfaces()
    return "lo" in names and all(n == "lo" or n.startswith(("vcan", "vxcan")) for n in names)


class RxFrame(NamedTuple):
    """A received data frame. ``rx_ns``: the clock when recv() returned it;
    ``stamp_ns``: the bus's arrival timestamp on the monotonic clock (= rx_ns when the bus
    gives none or the transport runs on a simulated clock); ``fd``: it came as a CAN FD
    frame (only on a transport opened with ``fd=True``). A 29-bit id carries CAN_EFF_FLAG."""

    arbitration_id: int
    data: bytes
    rx_ns: int
    stamp_ns: int
    fd: bool = False


class TransportStats:
    """Counters of one transport; plain ints and Counters, cheap to bump in the loop."""

    __slots__ = ("tx_frames", "tx_retries", "tx_dropped", "tx_errors", "rx_frames", "rx_dropped",
                 "rx_errors")

    def __init__(self) -> None:
        self.tx_frames = 0                      # frames handed to the bus
        self.tx_retries = 0                     # extra send attempts
        self.tx_dropped = 0                     # frames given up when the budget ran out
        self.tx_errors: Counter[str] = Counter()  # failed attempts by kind (ENOBUFS, ...)
        self.rx_frames = 0                      # data frames delivered to the node
        self.rx_dropped: Counter[str] = Counter()  # extended / remote / error / fd / echo
        self.rx_errors: Counter[str] = Counter()   # recv() failures by kind

    def as_dict(self) -> dict[str, Any]:
        return {"tx_frames": self.tx_frames, "tx_retries": self.tx_retries,
                "tx_dropped": self.tx_dropped, "tx_errors": dict(self.tx_errors),
                "rx_frames": self.rx_frames, "rx_dropped": dict(self.rx_dropped),
                "rx_errors": dict(self.rx_errors)}


class FrameTransport(Protocol):
    """What the runners need: the CAN transport below, or a fake in tests."""

    name: str

    @property
    def stats(self) -> TransportStats: ...

    def send(self, arbitration_id: int, data: bytes, deadline_ns: int | None = None) -> bool: ...

    def recv(self, timeout_s: float | None, now_ns: int | None = None,
             coarse: bool = False) -> RxFrame | None: ...

    def poll(self, rx_ns: int) -> RxFrame | None: ...

    def close(self) -> None: ...


def _error_kind(exc: BaseException) -> str:
    code = getattr(exc, "error_code", None)
    if code is None and isinstance(exc, OSError):
        code = exc.errno
    if isinstance(code, int) and code in errno.errorcode:
        return errno.errorcode[code]
    if isinstance(exc, can.CanTimeoutError):
        return "TIMEOUT"
    text = str(exc).lower()
    if "buffer full" in text:
        return "TX_BUFFER_FULL"
    return type(exc).__name__


def _raw_socket(bus: can.BusABC) -> socket.socket | None:
    sock = getattr(bus, "socket", None)
    if isinstance(sock, socket.socket):
        return sock
    mc = getattr(bus, "_multicast", None)
    sock = getattr(mc, "_socket", None)
    return sock if isinstance(sock, socket.socket) else None


def _raise_rcvbuf(sock: socket.socket, size: int) -> int:
    """Ask for size bytes of receive buffer (force past rmem_max if permitted); -> granted."""
    for opt in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, size)
            break
        except OSError:
            continue
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


class CanTransport:
    """One node's python-can bus with the counting, retrying send and filtering recv above."""

    def __init__(self, bus: can.BusABC, spec: BusSpec, *, clock: Clock = MONOTONIC,
                 echo_filter: bool = False, rcvbuf_bytes: int | None = None,
                 fast: bool = True, fd: bool = False, extended: bool = False) -> None:
        self.bus = bus
        self.spec = spec
        self.name = str(spec)
        self.fd = fd                    # send CAN FD frames, deliver received ones
        self.extended = extended        # deliver 29-bit-id frames (id | CAN_EFF_FLAG)
        self.clock = clock
        self.stats = TransportStats()
        self._echo: Counter[tuple[int, bytes]] | None = Counter() if echo_filter else None
        self._echo_order: list[tuple[int, bytes]] = []
        self._real_clock = isinstance(clock, MonotonicClock)
        self._wall_offset_ns = wall_minus_monotonic_ns()
        self.rcvbuf_bytes: int | None = None
        sock = _raw_socket(bus)
        if sock is not None and rcvbuf_bytes:
            self.rcvbuf_bytes = _raise_rcvbuf(sock, rcvbuf_bytes)
        self._closed = False
        # Fast paths: python-can's recv() does a select() before each read and builds a checked
        # Message (a system call costs 10-40 us in the User-Mode-Linux guest; the loops drain the
        # socket every cycle). On a SocketcanBus we use its own socket directly: one non-blocking
        # send, one non-blocking recvmsg per frame. On a UdpMulticastBus likewise, with
        # python-can's own pack_message / unpack_message for its wire format.
        self._sock: socket.socket | None = None
        self._udp: tuple[socket.socket, Any, int] | None = None
        self._drained = False   # the last non-blocking read found the socket empty
        self._rcvtimeo: float | None = None   # SO_RCVTIMEO as last set (recv's coarse wait)
        name = type(bus).__name__
        if fast and sock is not None and name == "SocketcanBus":
            self._sock = sock
        elif fast and sock is not None and name == "UdpMulticastBus":
            mc = getattr(bus, "_multicast", None)
            dest = getattr(mc, "_send_destination", None)
            if dest is not None and getattr(mc, "timestamp_nanosecond", False):
                self._udp = (sock, dest, int(getattr(mc, "max_buffer", 4096)))
        # the fast paths drain with one recvmmsg for all the frames waiting (hil.mmsg): the
        # frames it read wait in _pending
        self._batch: BatchReader | None = None
        self._pending: deque[tuple[bytes, Ancillary]] = deque()
        if self._sock is not None:
            self._batch = batch_reader(self._sock, CANFD_MTU, ANCILLARY_SIZE)
        elif self._udp is not None:
            self._batch = batch_reader(self._udp[0], self._udp[2], ANCILLARY_SIZE)

    def describe(self) -> str:
        extra = f", SO_RCVBUF {self.rcvbuf_bytes} B" if self.rcvbuf_bytes else ""
        return f"{self.name}{', CAN FD' if self.fd else ''}{extra}"

    # ---------------------------------------------------------------- send
    def send(self, arbitration_id: int, data: bytes, deadline_ns: int | None = None) -> bool:
        """Send one frame (classic, or CAN FD on an fd transport); retry busy-bus errors until
        deadline_ns (None: 2 ms from now; 0 or past: one attempt); a down or missing interface
        (NOT_BUSY) is not retried. -> True if sent, False if
        dropped (counted). Never raises for a busy bus. A frame too long for the link (more than
        8 bytes classic, more than 64 or not a valid FD length) is a caller's bug: ValueError."""
        stats = self.stats
        sock = self._sock
        n = len(data)
        if n > 8 and (not self.fd or n not in CANFD_LENGTHS):
            raise ValueError(f"frame 0x{arbitration_id:X}: {n} data bytes "
                             + ("is not a CAN FD length" if self.fd else
                                "need a CAN FD transport (open_bus(..., fd=True))"))
        if sock is not None:
            frame = (CANFD_FRAME.pack(arbitration_id, n, CANFD_BRS, data) if self.fd
                     else CAN_FRAME.pack(arbitration_id, n, data))
            dontwait = socket.MSG_DONTWAIT

            def attempt() -> None:
                sock.send(frame, dontwait)
        else:
            ext = bool(arbitration_id & CAN_EFF_FLAG)
            msg = can.Message(arbitration_id=arbitration_id & 0x1FFFFFFF, data=data,
                              is_extended_id=ext, is_fd=self.fd, bitrate_switch=self.fd,
                              check=False)
            if self._udp is not None:
                udp, dest, _size = self._udp
                blob = pack_message(msg)

                def attempt() -> None:
                    udp.sendto(blob, socket.MSG_DONTWAIT, dest)
            else:
                bus_send = self.bus.send

                def attempt() -> None:
                    bus_send(msg)
        while True:
            try:
                attempt()
            except (can.CanError, OSError) as exc:
                kind = _error_kind(exc)
                stats.tx_errors[kind] += 1
                if kind in NOT_BUSY:
                    stats.tx_dropped += 1
                    return False
                now = self.clock.now_ns()
                if deadline_ns is None:
                    deadline_ns = now + DEFAULT_SEND_BUDGET_NS
                left = deadline_ns - now
                if left <= 0:
                    stats.tx_dropped += 1
                    return False
                stats.tx_retries += 1
                if self._real_clock:
                    time.sleep(min(left, RETRY_BACKOFF_NS) * 1e-9)
                else:
                    self.clock.sleep_until(now + min(left, RETRY_BACKOFF_NS))
                continue
            stats.tx_frames += 1
            if self._echo is not None:
                self._remember(arbitration_id, bytes(data))
            return True

    def _remember(self, arbitration_id: int, data: bytes) -> None:
        assert self._echo is not None
        key = (arbitration_id, data)
        self._echo[key] += 1
        self._echo_order.append(key)
        if len(self._echo_order) > ECHO_WINDOW:
            old = self._echo_order.pop(0)
            self._echo[old] -= 1
            if self._echo[old] <= 0:
                del self._echo[old]

    def _is_echo(self, arbitration_id: int, data: bytes) -> bool:
        if self._echo is None:
            return False
        key = (arbitration_id, data)
        n = self._echo.get(key, 0)
        if not n:
            return False
        if n == 1:
            del self._echo[key]
        else:
            self._echo[key] = n - 1
        try:
            self._echo_order.remove(key)
        except ValueError:  # pragma: no cover - kept consistent above
            pass
        return True

    # ---------------------------------------------------------------- receive
    def poll(self, rx_ns: int) -> RxFrame | None:
        """The next frame already received, without waiting and without reading the clock
        (``rx_ns`` is the caller's "now"): the real-time loops drain the socket with it."""
        stats = self.stats
        if self._sock is not None:
            return self._poll_socket(rx_ns)
        if self._udp is not None:
            return self._poll_udp(rx_ns)
        while True:
            try:
                msg = self.bus.recv(0.0)
            except (can.CanError, OSError, ValueError) as exc:
                stats.rx_errors[_error_kind(exc)] += 1
                return None
            if msg is None:
                return None
            frame = self._accept(msg, rx_ns)
            if frame is not None:
                return frame

    def _poll_socket(self, now: int | None, wait: bool = False) -> RxFrame | None:
        """The next data frame from the socket; ``now`` None: its kernel stamp is its rx time
        (``wait``: a blocking read, see recv's ``coarse``)."""
        sock = self._sock
        assert sock is not None
        stats = self.stats
        while True:
            got = self._read(sock, CANFD_MTU, wait)
            if got is None:
                return None
            cf, anc = got
            size = len(cf)
            is_fd = size == CANFD_MTU
            if size != CAN_FRAME.size and not (is_fd and self.fd):
                stats.rx_dropped["fd"] += 1
                continue
            can_id, length = CAN_HEADER.unpack_from(cf)
            if can_id & CAN_ERR_FLAG:
                stats.rx_dropped["error"] += 1
                continue
            if can_id & CAN_RTR_FLAG:
                stats.rx_dropped["remote"] += 1
                continue
            if can_id & CAN_EFF_FLAG and not self.extended:
                stats.rx_dropped["extended"] += 1
                continue
            data = cf[8:8 + min(length, CANFD_MAX_DLEN if is_fd else 8)]
            if self._echo is not None and self._is_echo(can_id, data):
                stats.rx_dropped["echo"] += 1
                continue
            stats.rx_frames += 1
            self._drained = False
            stamp = self._stamp(anc, now)
            return RxFrame(can_id, data, stamp if now is None else now, stamp, is_fd)

    def _read(self, sock: socket.socket, size: int, wait: bool = False) -> tuple[bytes, Ancillary] | None:
        """The next datagram -> (data, ancillary data); None when the socket is empty (drained)
        or failed (counted). One non-blocking recvmmsg reads every datagram waiting (a drain of
        n frames: two system calls, not n + 1); without recvmmsg, one recvmsg each. A batch that
        did not fill up is not taken to mean the socket is still empty later: a caller that
        polls again after other work must see what came in meanwhile."""
        pending = self._pending
        if pending:
            return pending.popleft()
        batch = self._batch
        try:
            if batch is None:
                data, anc, _flags, _addr = sock.recvmsg(size, ANCILLARY_SIZE, socket.MSG_DONTWAIT)
                return data, anc
            got = batch.read(wait)
        except BlockingIOError:
            self._drained = True
            return None
        except OSError as exc:
            self.stats.rx_errors[_error_kind(exc)] += 1
            return None
        if got is None:
            self._drained = True
            return None
        pending.extend(got)
        return pending.popleft()

    def _stamp(self, anc: list[tuple[int, int, bytes]], now: int | None) -> int:
        """The SO_TIMESTAMPNS stamp of a recvmsg() on the monotonic clock (now when it has none
        or it is not plausible; ``now`` None: the stamp as it is, the clock when there is none)."""
        if self._real_clock:
            for level, kind, value in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    sec, nsec = TIMESPEC.unpack_from(value)
                    t = sec * 1_000_000_000 + nsec - self._wall_offset_ns
                    if now is None:
                        return t
                    if -1_000_000 <= now - t < 10_000_000_000:
                        return t if t < now else now
        return self.clock.now_ns() if now is None else now

    def _poll_udp(self, now: int) -> RxFrame | None:
        assert self._udp is not None
        sock, _dest, size = self._udp
        stats = self.stats
        while True:
            got = self._read(sock, size)
            if got is None:
                return None
            blob, anc = got
            try:
                msg = unpack_message(blob, check=True)
            except Exception:  # noqa: BLE001 - not python-can's format: counted as python-can would
                stats.rx_errors["CanOperationError"] += 1
                continue
            frame = self._accept(msg, now, self._stamp(anc, now))
            if frame is not None:
                self._drained = False
                return frame

    def _accept(self, msg: can.Message, now: int, stamp: int | None = None) -> RxFrame | None:
        stats = self.stats
        if msg.is_error_frame:
            stats.rx_dropped["error"] += 1
        elif msg.is_remote_frame:
            stats.rx_dropped["remote"] += 1
        elif msg.is_extended_id and not self.extended:
            stats.rx_dropped["extended"] += 1
        elif msg.is_fd and not self.fd:
            stats.rx_dropped["fd"] += 1
        else:
            data = bytes(msg.data)
            can_id = msg.arbitration_id | (CAN_EFF_FLAG if msg.is_extended_id else 0)
            if self._is_echo(can_id, data):
                stats.rx_dropped["echo"] += 1
                return None
            stats.rx_frames += 1
            if stamp is not None:
                return RxFrame(can_id, data, now, stamp, bool(msg.is_fd))
            stamp = now
            if self._real_clock and msg.timestamp:
                stamp = int(msg.timestamp * 1e9) - self._wall_offset_ns
                if not -1_000_000 <= now - stamp < 10_000_000_000:
                    stamp = now  # a bus whose timestamps are not wall-clock time
                elif stamp > now:
                    stamp = now
            return RxFrame(can_id, data, now, stamp, bool(msg.is_fd))
        return None

    def recv(self, timeout_s: float | None, now_ns: int | None = None,
             coarse: bool = False) -> RxFrame | None:
        """The next data frame within timeout_s (None: wait forever, 0: poll). ``now_ns``: the
        caller's fresh clock read, saved here (in the User-Mode-Linux guest every clock read and
        every socket call is a system call of 20-40 us). ``coarse``: the timeout is only a safety
        bound and may end up to a kernel tick late (10 ms in the guest, HZ=100); on a SocketCAN
        socket the wait is then one blocking recvmmsg bounded by SO_RCVTIMEO (no select, which
        arms a fine timer, and no clock read: the frame's rx time is its kernel stamp), elsewhere
        as without it."""
        if coarse and timeout_s != 0 and self._sock is not None and self._batch is not None \
                and self._sock.gettimeout() is None:
            if timeout_s != self._rcvtimeo:
                us = 0 if timeout_s is None else max(1, int(timeout_s * 1e6))   # 0: no limit
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO,
                                      TIMEVAL.pack(us // 1_000_000, us % 1_000_000))
                self._rcvtimeo = timeout_s
            return self._poll_socket(None, True)
        clock = self.clock
        stats = self.stats
        now = clock.now_ns() if now_ns is None else now_ns
        sock = self._sock or (self._udp[0] if self._udp is not None else None)
        if sock is not None:   # one clock read per wake
            fast_poll = self._poll_socket if self._sock is not None else self._poll_udp
            end = None if timeout_s is None else now + int(max(timeout_s, 0.0) * 1e9)
            # the last read found the socket empty: wait first (no read that would fail)
            read = not self._drained or (end is not None and end <= now)
            while True:
                if read:
                    frame = fast_poll(now)
                    if frame is not None:
                        return frame
                    if end is not None and end <= now:
                        return None
                try:
                    ready, _, _ = select.select([sock], [], [], None if end is None
                                                else (end - now) * 1e-9)
                except (OSError, ValueError) as exc:
                    stats.rx_errors[_error_kind(exc)] += 1
                    return None
                now = clock.now_ns()
                read = bool(ready)
                if not ready and end is not None and end <= now:
                    return None
        deadline = None if timeout_s is None else now + int(max(timeout_s, 0.0) * 1e9)
        wait = timeout_s
        while True:
            try:
                msg = self.bus.recv(wait)
            except (can.CanError, OSError, ValueError) as exc:
                stats.rx_errors[_error_kind(exc)] += 1
                msg = None
                if deadline is not None:  # do not spin on a broken bus
                    left = deadline - clock.now_ns()
                    if left > 0:
                        time.sleep(min(left, 1_000_000) * 1e-9)
            if msg is not None:
                frame = self._accept(msg, clock.now_ns())
                if frame is not None:
                    return frame
            if deadline is None:
                wait = None
                continue
            left = deadline - clock.now_ns()
            if left <= 0:
                if msg is None:
                    return None
                wait = 0.0
            else:
                wait = left * 1e-9

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.bus.shutdown()

    def __enter__(self) -> CanTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_bus(spec: BusSpec, *, clock: Clock = MONOTONIC,
             rcvbuf_bytes: int | None = DEFAULT_RCVBUF, fd: bool = False,
             extended: bool = False) -> CanTransport:
    """Open ``spec`` with python-can; TransportError (with the reason) if it cannot be.
    ``fd``: a CAN FD bus (socketcan ``fd=True``: the interface needs the CAN FD MTU, 72);
    ``extended``: 29-bit ids are delivered too."""
    if spec.interface == "udp_multicast" and not in_private_netns():
        raise TransportError(
            f"refusing {spec}: multicast is only allowed inside a private network namespace "
            "(unshare -n, lo up, a 224.0.0.0/4 route on lo); 'hil demo' sets one up")
    kwargs: dict[str, Any] = {}
    if spec.interface in ("udp_multicast", "socketcan"):
        kwargs["fd"] = fd
    if fd and spec.interface == "socketcan":
        mtu = _mtu(spec.channel)
        if mtu is not None and mtu < CANFD_MTU:
            raise TransportError(f"cannot open bus {spec} for CAN FD: its MTU is {mtu}, CAN FD "
                                 f"needs {CANFD_MTU} (ip link set {spec.channel} down; ip link "
                                 f"set {spec.channel} mtu {CANFD_MTU} up)")
    try:
        bus = can.Bus(interface=spec.interface, channel=spec.channel, **kwargs)
    except Exception as exc:  # python-can raises many kinds (ImportError, OSError, CanError)
        hint = ""
        if spec.interface == "socketcan" and not vcan_present(spec.channel):
            hint = f" (this kernel has no interface {spec.channel}; see hil/guest/vcan-guest)"
        raise TransportError(f"cannot open bus {spec}: {exc}{hint}") from exc
    try:
        return CanTransport(bus, spec, clock=clock, echo_filter=spec.interface in ECHOING_INTERFACES,
                            rcvbuf_bytes=rcvbuf_bytes, fd=fd, extended=extended)
    except BaseException:
        bus.shutdown()
        raise


def _mtu(channel: str) -> int | None:
    """The MTU of network interface ``channel`` (None when it cannot be read)."""
    try:
        with open(f"/sys/class/net/{channel}/mtu") as f:
            return int(f.read().strip())
    except (OSError, ValueError):
        return None
