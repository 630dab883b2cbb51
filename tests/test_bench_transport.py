"""Transport, clock and real-time loop pieces, without SocketCAN (python-can virtual + fakes)."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import threading
from typing import Any

import can
import pytest

import hil.transport as tr
from hil.clock import MonotonicClock, SimulatedClock
from hil.errors import ConfigError, TransportError
from hil.realtime import FixedRateSchedule, RealtimeSetupError, RtOptions, apply_rt, stats_us
from hil.transport import BusSpec, CanTransport, open_bus, parse_bus, resolve_bus


# ------------------------------------------------------------------------------- --bus

@pytest.mark.parametrize(("text", "spec"), [
    ("socketcan:vcan0", BusSpec("socketcan", "vcan0")),
    ("virtual:bench", BusSpec("virtual", "bench")),
    (" udp_multicast:ff15:7079:7468:6f6e:6465:6d6f:6d63:6173 ",
     BusSpec("udp_multicast", "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173")),
])
def test_parse_bus(text: str, spec: BusSpec) -> None:
    assert parse_bus(text) == spec
    assert str(spec) == text.strip()


@pytest.mark.parametrize("text", ["vcan0", "socketcan:", ":vcan0", "", "nosuchiface:x"])
def test_parse_bus_refuses_with_a_clear_message(text: str) -> None:
    with pytest.raises(TransportError, match="--bus"):
        parse_bus(text)


def test_auto_prefers_vcan0_then_hil_bus_then_explains(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(tr, "vcan_present", lambda channel="vcan0": True)
    c = resolve_bus("auto", env={})
    assert c.spec == BusSpec("socketcan", "vcan0") and "vcan0 exists" in c.reason
    monkeypatch.setattr(tr, "vcan_present", lambda channel="vcan0": False)
    c = resolve_bus("auto", env={"HIL_BUS": "virtual:x"})
    assert c.spec == BusSpec("virtual", "x") and "HIL_BUS" in c.reason
    with pytest.raises(TransportError, match="vcan-guest"):
        resolve_bus("auto", env={})
    assert resolve_bus("virtual:y", env={}).reason == "from --bus"


def test_open_errors_are_transport_errors() -> None:
    if not tr.vcan_present("vcan9"):
        with pytest.raises(TransportError, match="vcan9"):
            open_bus(BusSpec("socketcan", "vcan9"))


@pytest.mark.skipif(tr.in_private_netns(), reason="already in a private network namespace")
def test_multicast_refused_in_the_machines_own_namespace() -> None:
    with pytest.raises(TransportError, match="private network namespace"):
        open_bus(BusSpec("udp_multicast", "239.74.163.2"))


# ------------------------------------------------------------------------------- send

class FlakyBus(can.BusABC):
    """A bus whose send fails ``fail`` times with ``exc`` before working."""

    def __init__(self, fail: int, exc: Exception) -> None:
        self.fail, self.exc, self.sent = fail, exc, []
        self._is_shutdown = False
        self.channel_info = "flaky"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail:
            self.fail -= 1
            raise self.exc
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False

    def shutdown(self) -> None:
        self._is_shutdown = True


def test_enobufs_is_counted_and_retried_within_the_budget() -> None:
    bus = FlakyBus(3, can.CanOperationError("Failed to transmit: No buffer space available",
                                            errno.ENOBUFS))
    t = CanTransport(bus, BusSpec("flaky", "x"))
    assert t.send(0x101, bytes(8), deadline_ns=MonotonicClock().now_ns() + 50_000_000)
    assert len(bus.sent) == 1 and bus.sent[0].arbitration_id == 0x101
    assert t.stats.tx_errors == {"ENOBUFS": 3} and t.stats.tx_retries == 3
    assert t.stats.tx_frames == 1 and t.stats.tx_dropped == 0
    t.close()


@pytest.mark.parametrize("exc", [can.CanOperationError("Transmit buffer full"),
                                 can.CanTimeoutError(), OSError(errno.ENOBUFS, "nobufs")])
def test_a_full_bus_drops_the_frame_at_the_deadline_and_never_raises(exc: Exception) -> None:
    clock = SimulatedClock(1000)
    t = CanTransport(FlakyBus(10**9, exc), BusSpec("flaky", "x"), clock=clock)
    assert t.send(0x100, bytes(8), deadline_ns=1000 + 450_000) is False
    assert t.stats.tx_dropped == 1 and t.stats.tx_frames == 0
    assert sum(t.stats.tx_errors.values()) == 6        # 0, 100, ..., 500 us: then out of budget
    assert clock.now_ns() == 1000 + 450_000             # backed off on the simulated clock
    t.close()


@pytest.mark.parametrize("exc", [OSError(errno.ENETDOWN, "Network is down"),
                                 can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN),
                                 OSError(errno.ENXIO, "No such device or address")])
def test_a_down_interface_drops_the_frame_at_once_without_retrying(exc: Exception) -> None:
    """ip link set vcan0 down: a retry cannot succeed within the cycle, so the frame is dropped
    and counted on the first attempt and no time is spent (before, the cycle spun to its
    deadline and its loop skipped slots: the real-time campaign's rt-bus-down case then stopped
    on OVERRUN instead of its sensor timeout)."""
    clock = SimulatedClock(1000)
    t = CanTransport(FlakyBus(10**9, exc), BusSpec("flaky", "x"), clock=clock)
    assert t.send(0x100, bytes(8), deadline_ns=1000 + 450_000) is False
    assert t.stats.tx_dropped == 1 and t.stats.tx_frames == 0 and t.stats.tx_retries == 0
    assert sum(t.stats.tx_errors.values()) == 1 and clock.now_ns() == 1000
    t.close()


# ------------------------------------------------------------------------------- receive

def test_recv_drops_extended_remote_error_and_fd_frames(virtual_bus: Any) -> None:
    rx, tx = virtual_bus(), virtual_bus()
    raw = tx.bus
    raw.send(can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=True))
    raw.send(can.Message(arbitration_id=0x100, is_remote_frame=True, dlc=8, is_extended_id=False))
    raw.send(can.Message(arbitration_id=0x100, is_error_frame=True, is_extended_id=False))
    raw.send(can.Message(arbitration_id=0x100, data=bytes(12), is_fd=True, is_extended_id=False))
    assert tx.send(0x101, b"\x01" * 8)
    got = rx.recv(1.0)
    assert got is not None and (got.arbitration_id, got.data) == (0x101, b"\x01" * 8)
    assert dict(rx.stats.rx_dropped) == {"extended": 1, "remote": 1, "error": 1, "fd": 1}
    assert rx.recv(0.0) is None and rx.poll(0) is None
    assert rx.stats.rx_frames == 1
    rx.close()
    tx.close()


def test_echo_filter_drops_own_frames_only(virtual_bus: Any) -> None:
    a = virtual_bus()
    loop = CanTransport(can.Bus(interface="virtual", channel=a.spec.channel,
                                receive_own_messages=True), a.spec, echo_filter=True)
    assert loop.send(0x110, b"\x02" * 8)
    assert a.send(0x110, b"\x03" * 8)
    got = loop.recv(1.0)
    assert got is not None and got.data == b"\x03" * 8  # its own 0x02 frame was dropped
    assert loop.stats.rx_dropped["echo"] == 1
    loop.close()
    a.close()


def test_close_is_idempotent(virtual_bus: Any) -> None:
    """The first close() shuts the python-can bus down; a second one does nothing."""
    t = virtual_bus()
    calls = []
    real = t.bus.shutdown
    t.bus.shutdown = lambda: (calls.append(1), real())[1]
    with t:                                     # the context manager closes too
        pass
    assert calls == [1] and t.bus._is_shutdown
    t.close()
    assert calls == [1]


# ------------------------------------------------------------------------------- clock and loop

def test_simulated_clock() -> None:
    c = SimulatedClock(5)
    assert c.sleep_until(3) == 5 and c.sleep_until(20) == 20 and c.now_ns() == 20
    c.advance(5)
    assert c.now_ns() == 25
    with pytest.raises(ValueError):
        c.advance(-1)


def test_monotonic_clock_never_wakes_early() -> None:
    c = MonotonicClock()
    t = c.now_ns() + 2_000_000
    assert c.sleep_until(t) >= t


def test_schedule_skips_to_the_next_future_slot_and_counts() -> None:
    clock = SimulatedClock(0)
    s = FixedRateSchedule(1000, 0)
    assert s.wait(clock) == (0, 0, 0)
    assert s.finish(999) is False and s.slot == 1          # on time
    slot, due, woke = s.wait(clock)
    assert (slot, due, woke) == (1, 1000, 1000)
    assert s.finish(3500) is True                          # ran into slots 2 and 3
    assert s.slot == 4 and s.overruns == 1 and s.skipped == 2
    assert s.wait(clock)[1] == 4000
    assert s.finish(5000) is True and s.slot == 6 and s.skipped == 3  # ended exactly on slot 5
    with pytest.raises(ConfigError):
        FixedRateSchedule(0, 0)


def test_rt_options_are_validated() -> None:
    with pytest.raises(ConfigError, match="rt-priority"):
        RtOptions(priority=1000)
    with pytest.raises(ConfigError, match="--cpu"):
        RtOptions(cpu=10_000)
    assert not RtOptions().any and apply_rt(RtOptions()) == []


def test_refused_rt_settings_say_why_and_what_to_do(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*a: Any) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")
    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    with pytest.raises(RealtimeSetupError, match="SCHED_FIFO.*Operation not permitted.*RLIMIT_RTPRIO"):
        apply_rt(RtOptions(priority=10))
    with pytest.raises(RealtimeSetupError, match="affinity"):
        apply_rt(RtOptions(cpu=sorted(os.sched_getaffinity(0))[0]))


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root")
def test_a_real_time_process_hands_the_gil_over_quickly() -> None:
    """Under SCHED_FIFO the GIL switch interval drops from CPython's 5 ms to 0.1 ms (a loop
    waking while its log writer thread holds the GIL would wait up to the interval)."""
    code = ("import sys; from hil.realtime import RtOptions, apply_rt; a = sys.getswitchinterval(); "
            "apply_rt(RtOptions(cpu=None)); b = sys.getswitchinterval(); apply_rt(RtOptions(priority=1)); "
            "print(a, b, sys.getswitchinterval())")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert [float(x) for x in res.stdout.split()] == pytest.approx([0.005, 0.005, 100e-6], rel=0.01)


def test_stats_us() -> None:
    s = stats_us([1000, 2000, 3000])
    assert s is not None and s["min"] == 1.0 and s["median"] == 2.0 and s["max"] == 3.0
    assert stats_us([]) is None


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root")
def test_a_runner_ends_its_thread_at_an_ordinary_priority() -> None:
    """What follows a real-time loop (reports, exit) must not starve a peer on its CPU."""
    from hil.realtime import quiet

    seen: dict[str, int] = {}

    @quiet
    def loop() -> None:
        seen["inside"] = os.sched_getscheduler(0)

    def body() -> None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        loop()
        seen["after"] = os.sched_getscheduler(0)

    th = threading.Thread(target=body)
    th.start()
    th.join(10)
    assert seen == {"inside": os.SCHED_FIFO, "after": os.SCHED_OTHER}


# ------------------------------------------------------------------------------- udp_multicast

_UDP_SCRIPT = r'''
import json, socket, time
import can
import hil.transport as tr
spec = tr.parse_bus("udp_multicast:239.74.163.77")
fast = tr.open_bus(spec)
slow = tr.CanTransport(can.Bus(interface="udp_multicast", channel=spec.channel), spec,
                       echo_filter=True, fast=False)
raw = can.Bus(interface="udp_multicast", channel=spec.channel)
out = {"fast_path": fast._udp is not None, "slow_path": slow._udp is not None}
raw.send(can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=True))
raw.send(can.Message(arbitration_id=0x100, is_remote_frame=True, dlc=8, is_extended_id=False))
raw.send(can.Message(arbitration_id=0x100, is_error_frame=True, is_extended_id=False))
junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
junk.sendto(b"not msgpack", (spec.channel, raw._multicast.port))
raw.send(can.Message(arbitration_id=0x101, data=b"\x01" * 8, is_extended_id=False))
assert fast.send(0x102, b"\x02" * 8) and slow.send(0x103, b"\x03" * 4)
time.sleep(0.2)
for name, t in (("fast", fast), ("slow", slow)):
    now = time.monotonic_ns()
    got = []
    for _ in range(20):   # python-can's path returns None at a datagram it cannot unpack
        if (f := t.poll(now)) is not None:
            got.append([f.arbitration_id, f.data.hex(), 0 < now - f.stamp_ns < 5_000_000_000])
    out[name] = {"got": got, "dropped": dict(t.stats.rx_dropped), "errors": dict(t.stats.rx_errors)}
# recv after a drain: it waits first (no read that would fail), a poll still reads
class Counting:   # the system calls that read (one recvmmsg each)
    def __init__(self, batch):
        self.batch, self.reads, self.count = batch, 0, batch.count
    def read(self, wait=False):
        self.reads += 1
        return self.batch.read(wait)
out["batched"] = fast._batch is not None
fast._batch = Counting(fast._batch)
while fast.poll(time.monotonic_ns()) is not None:
    pass
raw.send(can.Message(arbitration_id=0x104, data=b"\x04", is_extended_id=False))
time.sleep(0.1)
polled = fast.recv(0)
assert fast.poll(time.monotonic_ns()) is None   # drained again
import threading
later = threading.Timer(0.1, lambda: raw.send(can.Message(arbitration_id=0x105, data=b"\x05",
                                                          is_extended_id=False)))
later.start()
reads0 = fast._batch.reads
waited = fast.recv(5.0, time.monotonic_ns())
reads_for_wait = fast._batch.reads - reads0
later.join()
# a poll after other work sees what came in meanwhile (the batch that read 0x105 did not fill
# up: it emptied the socket then, not now)
raw.send(can.Message(arbitration_id=0x106, data=b"\x06", is_extended_id=False))
time.sleep(0.1)
again = fast.poll(time.monotonic_ns())
out["after_drain"] = {"polled": polled is not None and polled.arbitration_id,
                      "waited": waited is not None and waited.arbitration_id,
                      "reads_for_wait": reads_for_wait,
                      "polled_later": again is not None and again.arbitration_id,
                      "timed_out": fast.recv(0.05) is None}
print(json.dumps(out))
for b in (fast, slow, raw):
    b.shutdown() if b is raw else b.close()
'''


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("ip") is None,
                    reason="needs root, unshare and ip for a private network namespace")
def test_udp_multicast_fast_path_matches_python_can_in_a_private_namespace() -> None:
    """The udp_multicast fast path (one non-blocking recvmmsg for the datagrams waiting,
    python-can's own unpack_message) delivers and drops what python-can's recv() path does, and
    counts a datagram that is not python-can's format instead of failing; on a drained socket
    recv() waits before it reads (no read that would fail), and recv(0) still reads."""
    script = 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"'
    res = subprocess.run(["unshare", "--net", "--", "sh", "-c", script, "netns", sys.executable,
                          "-c", _UDP_SCRIPT], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.splitlines()[-1])
    assert out["fast_path"] is True and out["slow_path"] is False and out["batched"] is True
    fast = out["fast"]
    # its own 0x102 is an echo; the other transport's 0x103 and the raw 0x101 are delivered
    assert fast["got"] == [[0x101, "01" * 8, True], [0x103, "03" * 4, True]]
    assert fast["dropped"] == {"extended": 1, "remote": 1, "error": 1, "echo": 1}
    assert fast["errors"] == {"CanOperationError": 1}
    slow = out["slow"]
    assert slow["got"] == [[0x101, "01" * 8, True], [0x102, "02" * 8, True]]   # its 0x103: echo
    assert slow["dropped"] == fast["dropped"] and slow["errors"] == fast["errors"]
    # recv on a drained socket selects first: one read for the frame it waited for
    assert out["after_drain"] == {"polled": 0x104, "waited": 0x105, "reads_for_wait": 1,
                                  "polled_later": 0x106, "timed_out": True}
