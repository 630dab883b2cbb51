"""The runners without SocketCAN: lockstep over python-can's virtual bus (two threads, one
process), and the real-time loops on a simulated clock (bit-identical to the simulation)."""

from __future__ import annotations

import dataclasses
import threading
from collections import deque
from typing import Any

import numpy as np
import pytest

from hil.clock import SimulatedClock
from hil.config import load_scenario, make_controller
from hil.cycle import CycleRecord
from hil.lockstep import run_case
from hil.nodes import controller as cn
from hil.drives.bench import TxSeq
from hil.nodes.common import RunMode
from hil.signals import StopFlag
from hil.protocol import (
    COMMAND_ID,
    PLANT_STATUS_ID,
    Command,
    Fault,
    Mode,
    NodeState,
    Sensor,
    Heartbeat,
    Truth,
    decode,
    encode_command,
    encode_sensor,
    encode_truth,
)
from hil.transport import RxFrame, TransportStats
from hil.drives import SafetyParams
from hil.nodes import plant as pn
from plant_emulator.emulation import Emulation

MS = 1_000_000
SC = load_scenario("part-a")


def emulator_params(mode: RunMode, steps: int | None, watchdog_ms: float = 1000) -> pn.EmulatorParams:
    return pn.EmulatorParams(mode, MS, steps, SafetyParams(round(watchdog_ms * MS), 10 * MS))


def bits(a: Any) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


# ------------------------------------------------------------------------------- lockstep

@pytest.mark.parametrize("case", [0, 1])
def test_lockstep_over_virtual_bus_is_bit_identical_to_run_case(virtual_bus: Any, case: int) -> None:
    n = 1500
    ref = run_case(SC, SC.cases[case], make_controller(SC), steps=n)
    plant_bus, ctl_bus = virtual_bus(), virtual_bus()
    out: dict[str, Any] = {}

    def emulator() -> None:
        out["e"] = pn.run_lockstep(plant_bus, Emulation(SC.plant, SC.sensor, SC.period_s),
                                   (SC.cases[case].x0[0], SC.cases[case].x0[1]),
                                   emulator_params(RunMode.LOCKSTEP, n))

    th = threading.Thread(target=emulator)
    th.start()
    records: list[CycleRecord] = []
    c = cn.run_lockstep(ctl_bus, make_controller(SC),
                        cn.ControllerParams(RunMode.LOCKSTEP, SC.period_s, n, 1000 * MS),
                        sink=records.append)
    th.join(30)
    plant_bus.close()
    ctl_bus.close()
    e = out["e"]
    assert e.reason == f"completed {n} samples" and c.reason == f"completed {n} cycles"
    assert np.array_equal(bits(e.u), bits(ref.u))                       # what the plant applied
    assert np.array_equal(bits(np.c_[e.x1, e.x2]), bits(ref.x))
    assert np.array_equal(bits(c.y), bits(ref.y))                        # what the controller saw
    assert np.array_equal(bits([float(np.float64(v)) for v in c.u]),
                          bits([d.u_n for d in ref.diagnostics]))
    assert [r.cycle for r in records] == list(range(n))
    assert records[5].diag.u_n == ref.diagnostics[5].u_n
    assert records[5].truth is not None                                  # PLANT_TRUTH arrived first
    assert records[5].truth[0] == pytest.approx(ref.x[5, 0], abs=1e-6)
    assert e.node is not None and e.node.rx.total == 0 and c.node is not None and not c.node.rejects


def test_lockstep_controller_times_out_without_a_plant(virtual_bus: Any) -> None:
    bus = virtual_bus()
    c = cn.run_lockstep(bus, make_controller(SC),
                        cn.ControllerParams(RunMode.LOCKSTEP, SC.period_s, 10, 1000 * MS,
                                            start_timeout_ns=50 * MS))
    bus.close()
    assert c.exit_code == 1 and "no valid SENSOR" in c.reason


def test_lockstep_emulator_stops_on_the_stop_flag(virtual_bus: Any) -> None:
    bus = virtual_bus()
    stop = StopFlag()
    stop.set("SIGTERM")
    e = pn.run_lockstep(bus, Emulation(SC.plant, SC.sensor, SC.period_s), (0.5, 0.0),
                        emulator_params(RunMode.LOCKSTEP, 10), stop=stop)
    bus.close()
    assert e.reason == "stopped by SIGTERM"


# ------------------------------------------------------------------------------- fakes

class FakeTransport:
    """In-memory transport on a simulated clock: frames become visible at their time."""

    name = "fake"

    def __init__(self, clock: SimulatedClock, on_send: Any = None, fail: Any = None) -> None:
        self.clock = clock
        self.stats = TransportStats()
        self.pending: deque[tuple[int, int, bytes]] = deque()   # (time, id, data)
        self.sent: list[tuple[int, int, bytes]] = []
        self.on_send = on_send
        self.fail = fail

    def deliver(self, t: int, fid: int, data: bytes) -> None:
        self.pending.append((t, fid, data))

    def send(self, arbitration_id: int, data: bytes, deadline_ns: int | None = None) -> bool:
        if self.fail is not None and self.fail(arbitration_id):
            self.stats.tx_errors["ENOBUFS"] += 1
            self.stats.tx_dropped += 1
            return False
        self.stats.tx_frames += 1
        self.sent.append((self.clock.now_ns(), arbitration_id, data))
        if self.on_send is not None:
            self.on_send(arbitration_id, data)
        return True

    def poll(self, rx_ns: int) -> RxFrame | None:
        if self.pending and self.pending[0][0] <= rx_ns:
            t, fid, data = self.pending.popleft()
            self.stats.rx_frames += 1
            return RxFrame(fid, data, rx_ns, t)
        return None

    def recv(self, timeout_s: float | None, now_ns: int | None = None,
             coarse: bool = False) -> RxFrame | None:
        now = self.clock.now_ns() if now_ns is None else now_ns
        if self.pending:
            t = self.pending[0][0]
            if timeout_s is None or t <= now + timeout_s * 1e9:
                self.clock.sleep_until(t)
                return self.poll(self.clock.now_ns())
        if timeout_s is not None:
            self.clock.sleep_until(now + round(timeout_s * 1e9))
        return None

    def close(self) -> None:
        pass


# ------------------------------------------------------------------------------- real time

def answering_plant(clock: SimulatedClock, stall_ns: Any = None) -> tuple[FakeTransport, list[float]]:
    """A plant on the simulated clock that answers each RUN command: it applies the force,
    advances one period and puts the next sample on the bus half a period later. stall_ns(k):
    how long the controller's cycle k takes past its send (the clock advances by that much:
    a slow machine). -> (transport, forces applied)."""
    case = SC.cases[0]
    emu = Emulation(SC.plant, SC.sensor, SC.period_s)
    state = {"ps": emu.initial(case.x0), "k": 0}
    seq = TxSeq()
    applied: list[float] = []

    def publish(t: int) -> None:
        ps, y = emu.sample(state["ps"])
        state["ps"] = ps
        k = state["k"]
        fake.deliver(t, *encode_truth(Truth(ps.x[0], ps.x[1], seq.take(0x120)))[:2])
        fake.deliver(t, *encode_sensor(Sensor(y, k & 0xFFFF, seq.take(0x100)))[:2])

    def on_send(fid: int, data: bytes) -> None:
        if fid != COMMAND_ID:
            return
        c = decode(fid, data)
        assert isinstance(c, Command)
        if c.mode is not Mode.RUN:
            return
        assert c.cycle == state["k"] & 0xFFFF
        applied.append(c.force_n)
        state["ps"] = emu.advance(state["ps"], c.force_n)
        state["k"] += 1
        # the next sample is on the bus half a period later (before the next slot)
        publish(clock.now_ns() + MS // 2)
        if stall_ns is not None:
            clock.advance(stall_ns(state["k"] - 1))

    fake = FakeTransport(clock, on_send)
    publish(MS)          # after the start: what is buffered before the loop is flushed
    return fake, applied


def test_realtime_controller_on_a_simulated_clock_equals_lockstep() -> None:
    """The definition of done of the architecture: the same commands under real time with a
    simulated clock as in the in-process lockstep simulation."""
    n = 1500
    ref = run_case(SC, SC.cases[0], make_controller(SC), steps=n)
    clock = SimulatedClock(0)
    fake, applied = answering_plant(clock)
    c = cn.run_realtime(fake, make_controller(SC),
                        cn.ControllerParams(RunMode.REALTIME, SC.period_s, n, 5 * MS), clock=clock)
    # stale by its bus stamp: only slot 0's sample (this fake plant publishes sample k + 1 only
    # after the command for k, so sample 0 is 2.5 ms old at slot 0)
    assert c.reason == f"completed {n} slots" and c.overruns == 0 and c.stale == 1
    assert np.array_equal(bits(applied), bits(ref.u))
    # phase lock: sample 0 at 1 ms, then 2 silent periods end the lock -> first slot at 3.5 ms
    assert c.scheduled_ns[0] == 3 * MS + MS // 2 and c.scheduled_ns[1] - c.scheduled_ns[0] == MS
    assert c.flushed == 0
    assert all(w == s for w, s in zip(c.woke_ns, c.scheduled_ns))     # simulated: never late
    last = decode(*fake.sent[-1][1:])
    assert isinstance(last, Heartbeat)
    modes = [decode(f, d).mode for _, f, d in fake.sent if f == COMMAND_ID]  # type: ignore[union-attr]
    assert modes[-1] is Mode.SAFE_STOP and modes.count(Mode.RUN) == n


def test_a_run_without_its_trace_sends_the_same_commands_and_counts_its_cycles() -> None:
    """keep_trace=False (a soak: memory stays flat): the same commands bit for bit, the cycles
    counted, nothing kept per cycle."""
    n = 300
    runs = []
    for keep in (True, False):
        clock = SimulatedClock(0)
        fake, applied = answering_plant(clock)
        c = cn.run_realtime(fake, make_controller(SC),
                            cn.ControllerParams(RunMode.REALTIME, SC.period_s, n, 5 * MS,
                                                keep_trace=keep), clock=clock)
        runs.append((c, bits(applied)))
    (kept, u_kept), (bare, u_bare) = runs
    assert np.array_equal(u_kept, u_bare)
    assert kept.cycles == bare.cycles == len(kept.cycle) == n and len(bare.cycle) == 0
    assert bare.summary()["cycles"] == n


def test_realtime_controller_stops_with_overrun_when_it_cannot_hold_its_period() -> None:
    """From cycle 200 on every cycle takes 1.2 periods: each skips the next slot (half the
    slots skipped). With --skip-limit 0.2 the loop stops with OVERRUN at the first full
    second (1000 slots), where 400 of them were skipped."""
    clock = SimulatedClock(0)
    fake, _ = answering_plant(clock, lambda k: 0 if k < 200 else MS + MS // 5)
    c = cn.run_realtime(fake, make_controller(SC),
                        cn.ControllerParams(RunMode.REALTIME, SC.period_s, 5000, 5 * MS,
                                            skip_limit=0.2), clock=clock)
    assert c.exit_code == 1 and c.node is not None and c.node.fault is Fault.OVERRUN
    assert "cannot hold its period" in c.reason and "--skip-limit 0.2" in c.reason
    # slots 0-199 ran, then 200, 202, ...: at slot 1000 the window (0, 1000] lost 400 slots
    assert c.skipped == 400 and c.overruns == 400
    assert "400 of the last 1000 slots" in c.reason
    modes = [decode(f, d).mode for _, f, d in fake.sent if f == COMMAND_ID]  # type: ignore[union-attr]
    assert modes[-1] is Mode.SAFE_STOP


def test_realtime_controller_rides_out_overruns_under_its_skip_limit() -> None:
    """One slot in ten skipped (every tenth cycle takes 1.5 periods): under the 0.2 limit the
    run completes, every skip counted; without a limit a loop skipping half its slots runs on."""
    for stall, limit, skipped in ((lambda k: 3 * MS // 2 if k % 10 == 9 else 0, 0.2, None),
                                  (lambda k: MS + MS // 5, None, None)):
        clock = SimulatedClock(0)
        fake, _ = answering_plant(clock, stall)
        c = cn.run_realtime(fake, make_controller(SC),
                            cn.ControllerParams(RunMode.REALTIME, SC.period_s, 3000, 5 * MS,
                                                skip_limit=limit), clock=clock)
        assert c.reason == "completed 3000 slots" and c.exit_code == 0, c.reason
        assert c.skipped > 0 and len(c.cycle) + c.skipped == 3000


def test_skip_limit_counts_the_slots_of_its_window() -> None:
    from hil.errors import ConfigError
    from hil.realtime import SkipLimit

    lim = SkipLimit(0.25, 100)
    ran = [s for s in range(1000) if s % 4 != 3]      # exactly 1 in 4 skipped: never over 25 %
    assert all(lim.ran(s) is None for s in ran)
    lim = SkipLimit(0.25, 100)
    assert all(lim.ran(s) is None for s in range(500))
    # slots 500-525 skipped: over 25 % of the 100-slot window until the window (s - 100, s]
    # holds at most 25 of them, from slot 600 on
    assert lim.ran(526) == (26, 100)
    after = {s: lim.ran(s) for s in range(527, 700)}
    assert after[527] == (26, 100) and after[599] == (26, 100)
    assert all(v is None for s, v in after.items() if s >= 600)
    # nothing is judged before a full window: 98 of the first 99 slots skipped pass, 98 of 100 not
    lim = SkipLimit(0.2, 100)
    assert lim.ran(0) is None and lim.ran(98) is None
    lim = SkipLimit(0.2, 100)
    assert lim.ran(0) is None and lim.ran(99) == (98, 100)
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ConfigError, match="--skip-limit must be in"):
            SkipLimit(bad, 10)
    with pytest.raises(ConfigError, match="--skip-limit"):
        cn.ControllerParams(RunMode.REALTIME, SC.period_s, 10, 5 * MS, skip_limit=2.0)


def test_realtime_controller_sends_safe_stop_when_sensors_stop() -> None:
    clock = SimulatedClock(0)
    fake = FakeTransport(clock)
    seq = TxSeq()
    for k in range(60):
        fake.deliver(k * MS, *encode_sensor(Sensor(0.01, k, seq.take(0x100)))[:2])
    c = cn.run_realtime(fake, make_controller(SC),
                        cn.ControllerParams(RunMode.REALTIME, SC.period_s, 1000, 5 * MS), clock=clock)
    assert c.exit_code == 1 and "sensor timeout" in c.reason
    assert c.node is not None and c.node.fault is Fault.SENSOR_TIMEOUT
    stops = [(t, decode(f, d)) for t, f, d in fake.sent if f == COMMAND_ID]
    first_stop = next(t for t, m in stops if m.mode is Mode.SAFE_STOP)  # type: ignore[union-attr]
    # last sensor at 59 ms; the loop wakes at x.5 ms; timeout 5 ms -> safe stop at 64.5 ms
    assert first_stop - 59 * MS <= 5 * MS + MS
    assert c.stale >= 4


@pytest.mark.parametrize("one_before_the_stall", [False, True])
def test_realtime_controller_relocks_when_the_stream_breaks_while_locking(one_before_the_stall: bool) -> None:
    """A streaming plant that stalls during the phase lock (20 ms silence, its sample index
    jumping by 20, far beyond the 5 ms timeout's plausible gap): the lock starts again on the
    resumed stream instead of rejecting it as IMPLAUSIBLE and stopping on SENSOR_TIMEOUT; also
    when the stall comes right after the first fresh SENSOR (sample 10: not a plant waiting
    for its first command, which would send sample 0)."""
    clock = SimulatedClock(0)
    fake = FakeTransport(clock)
    seq = TxSeq()
    samples = [*range(1, 11), *range(31, 200)]          # 1..10 ms, then nothing until 31 ms
    if one_before_the_stall:
        samples = [10, *range(31, 200)]
    for k in samples:
        fake.deliver(k * MS, *encode_sensor(Sensor(0.01, k, seq.take(0x100)))[:2])
    c = cn.run_realtime(fake, make_controller(SC),
                        cn.ControllerParams(RunMode.REALTIME, SC.period_s, 20, 5 * MS), clock=clock)
    assert c.reason == "completed 20 slots" and c.exit_code == 0, c.reason
    assert c.relocks == 1 and c.summary()["phase_relocks"] == 1
    assert c.node is not None and not c.node.rejects, dict(c.node.rejects)
    # locked on samples 31..80 of the resumed stream: slot 0 half a period after sample 81
    assert c.scheduled_ns[0] == 81 * MS + MS // 2 and c.stale == 0


def test_realtime_controller_relocks_when_the_stream_jumps_while_locking() -> None:
    """A plant held up while the controller's process ran at its priority (one CPU, equal
    SCHED_FIFO priorities) resumes with its sample index 20 on and no silence the controller
    could see: the lock starts again on the resumed stream (one SENSOR counted IMPLAUSIBLE, the
    one that showed the jump) instead of rejecting every later sample against the one before
    the jump and stopping on the bad-frame limit (seen in the guest: `hil soak` failed before
    its loop started, "more than 10 rejected frames within 100 ms (IMPLAUSIBLE 11)")."""
    clock = SimulatedClock(0)
    fake = FakeTransport(clock)
    seq = TxSeq()
    for i, k in enumerate([*range(1, 11), *range(31, 200)]):   # 1 ms apart throughout
        fake.deliver((i + 1) * MS, *encode_sensor(Sensor(0.01, k, seq.take(0x100)))[:2])
    c = cn.run_realtime(fake, make_controller(SC),
                        cn.ControllerParams(RunMode.REALTIME, SC.period_s, 20, 5 * MS), clock=clock)
    assert c.reason == "completed 20 slots" and c.exit_code == 0, c.reason
    assert c.relocks == 1
    assert c.node is not None and dict(c.node.rejects) == {"IMPLAUSIBLE": 1}


def test_realtime_emulator_watchdog_trips_at_its_deadline() -> None:
    clock = SimulatedClock(0)
    fake = FakeTransport(clock)
    seq = TxSeq()
    times = [k * MS + 300_000 for k in range(30)]
    for t in times:
        fake.deliver(t, *encode_command(Command(1.0, Mode.RUN, 0, seq.take(COMMAND_ID)))[:2])
    e = pn.run_realtime(fake, Emulation(SC.plant, SC.sensor, SC.period_s), (0.1, 0.0),
                        emulator_params(RunMode.REALTIME, 100, watchdog_ms=5), clock=clock)
    assert e.reason == "completed 100 samples"
    statuses = [(t, decode(f, d)) for t, f, d in fake.sent if f == PLANT_STATUS_ID]
    trip = next(t for t, s in statuses if s.fault is Fault.WATCHDOG_TIMEOUT)  # type: ignore[union-attr]
    assert trip == times[-1] + 5 * MS                  # woken at the deadline, said at once
    assert e.node is not None and e.node.state is NodeState.SAFE_STOP and e.node.watchdog_trips == 1
    # the plant started at the first command and ran on the clock: sample times 1 ms apart
    assert np.allclose(np.diff(e.t_s), 1e-3) and e.t_s[0] == pytest.approx(0.7e-3)
    assert e.u[0] == 1.0 and e.u[-1] == 0.0            # ramped to zero after the trip
    assert len(e.latency_ns) == 30
    # without its trace (a soak): the same frames on the bus, the samples counted, none kept
    clock = SimulatedClock(0)
    bare = FakeTransport(clock)
    seq = TxSeq()
    for t in times:
        bare.deliver(t, *encode_command(Command(1.0, Mode.RUN, 0, seq.take(COMMAND_ID)))[:2])
    params = dataclasses.replace(emulator_params(RunMode.REALTIME, 100, watchdog_ms=5),
                                 keep_trace=False)
    b = pn.run_realtime(bare, Emulation(SC.plant, SC.sensor, SC.period_s), (0.1, 0.0), params,
                        clock=clock)
    assert b.reason == e.reason and b.samples == e.samples == 100
    assert bare.sent == fake.sent and len(b.t_s) == len(b.latency_ns) == len(b.lateness_ns) == 0


def test_realtime_loops_keep_running_through_enobufs() -> None:
    clock = SimulatedClock(0)
    counter = {"n": 0}

    def every_third(fid: int) -> bool:
        counter["n"] += 1
        return counter["n"] % 3 == 0

    fake = FakeTransport(clock, fail=every_third)
    e = pn.run_realtime(fake, Emulation(SC.plant, SC.sensor, SC.period_s), (0.1, 0.0),
                        pn.EmulatorParams(RunMode.REALTIME, MS, None, SafetyParams(5 * MS),
                                          start_timeout_ns=50 * MS), clock=clock)
    assert e.reason == "no command within the start timeout"
    assert fake.stats.tx_errors["ENOBUFS"] > 10 and e.ticks >= 50


def test_sink_never_sees_io_and_gets_every_cycle() -> None:
    """The sink gets one plain CycleRecord per cycle, only after that cycle's COMMAND has gone out
    (it never stands between a measurement and its command)."""
    got: list[int] = []
    commands_out: list[int] = []
    clock = SimulatedClock(0)
    fake = FakeTransport(clock)
    seq = TxSeq()
    for k in range(80):
        fake.deliver(k * MS, *encode_sensor(Sensor(0.0, k, seq.take(0x100)))[:2])

    def sink(r: Any) -> None:
        assert type(r) is CycleRecord
        got.append(r.cycle)
        commands_out.append(sum(1 for _, fid, _ in fake.sent if fid == COMMAND_ID))

    c = cn.run_realtime(fake, make_controller(SC),
                        cn.ControllerParams(RunMode.REALTIME, SC.period_s, 8, 5 * MS),
                        clock=clock, sink=sink)
    assert got == list(range(8))
    assert commands_out == list(range(1, 9))     # record k arrives after command k was sent
    # sample 0 (at t = 0, buffered before the loop started) is flushed unread; phase lock on
    # samples 1..50 (arriving at k ms): slot 0 half a period after sample 51
    assert c.flushed == 1
    assert c.scheduled_ns[0] == 51 * MS + MS // 2 and c.stale == 0



def test_lockstep_controller_times_out_on_a_plant_out_of_sequence(virtual_bus: Any) -> None:
    """Valid SENSOR frames that never carry the expected sample are no progress."""
    ctl_bus, plant_bus = virtual_bus(), virtual_bus()
    seq = TxSeq()
    done = threading.Event()

    def wrong_plant() -> None:
        while not done.is_set():
            plant_bus.send(*encode_sensor(Sensor(0.1, 7, seq.take(0x100)))[:2])
            done.wait(0.005)

    th = threading.Thread(target=wrong_plant)
    th.start()
    try:
        c = cn.run_lockstep(ctl_bus, make_controller(SC),
                            cn.ControllerParams(RunMode.LOCKSTEP, SC.period_s, 10, 100 * MS))
    finally:
        done.set()
        th.join()
        ctl_bus.close()
        plant_bus.close()
    assert c.exit_code == 1 and "sensor timeout" in c.reason and c.out_of_sequence > 5
    assert c.node is not None and c.node.fault is Fault.SENSOR_TIMEOUT
