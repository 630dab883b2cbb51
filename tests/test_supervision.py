"""The nodes act on what they see of each other (issue 9 item 3, issue 16 items 1-3), without
SocketCAN: the real runners against the real emulated actuator (hil.drives.bench), on a
simulated clock, or over python-can's virtual bus."""

from __future__ import annotations

import threading
from collections import deque
from typing import Any

import numpy as np
import pytest

from controller.protocol import NUMERICAL
from hil.clock import SimulatedClock
from hil.config import load_scenario, make_controller
from hil.cycle import CycleRecord
from hil.drives import SafetyParams
from hil.drives.bench import BenchEmulator, TxSeq
from hil.nodes import controller as cn
from hil.nodes import plant as pn
from hil.nodes.common import RunMode, Supervision
from hil.protocol import (
    COMMAND_ID,
    CONTROLLER_STATUS_ID,
    PLANT_STATUS_ID,
    Command,
    Fault,
    Heartbeat,
    Mode,
    Node,
    NodeState,
    decode,
    encode_command,
    encode_status,
)
from hil.signals import StopFlag
from hil.transport import RxFrame, TransportStats
from plant_emulator.emulation import Emulation, PlantState

MS = 1_000_000
SC = load_scenario("part-a")


def bits(a: Any) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


class Bus:
    """In-memory transport on a simulated clock: a frame becomes visible at its time."""

    name = "fake"

    def __init__(self, clock: SimulatedClock) -> None:
        self.clock = clock
        self.stats = TransportStats()
        self.pending: deque[tuple[int, int, bytes]] = deque()
        self.sent: list[tuple[int, int, bytes]] = []
        self.on_send: Any = None

    def deliver(self, t: int, fid: int, data: bytes) -> None:
        self.pending.append((t, fid, data))

    def send(self, arbitration_id: int, data: bytes, deadline_ns: int | None = None) -> bool:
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
                self.clock.sleep_until(max(t, now))
                return self.poll(self.clock.now_ns())
        if timeout_s is not None:
            self.clock.sleep_until(now + round(timeout_s * 1e9))
        return None

    def close(self) -> None:
        pass

    def commands(self) -> list[Command]:
        out = [decode(f, d) for _, f, d in self.sent if f == COMMAND_ID]
        assert all(isinstance(c, Command) for c in out)
        return out  # type: ignore[return-value]


class Plant:
    """The emulated bench actuator (BenchEmulator) and the pendulum, answering the controller
    on a simulated clock: sample k + 1 (and PLANT_STATUS) half a period after the set-point
    for k. ``on_sample(k, plant)`` runs before sample k is published."""

    def __init__(self, bus: Bus, on_sample: Any = None) -> None:
        self.bus, self.on_sample = bus, on_sample
        self.emu = BenchEmulator(SafetyParams(10_000 * MS))
        self.sim = Emulation(SC.plant, SC.sensor, SC.period_s)
        self.ps: PlantState = self.sim.initial(SC.cases[0].x0)
        self.k = 0
        self.send_status = True
        bus.on_send = self.on_frame

    def publish(self, t: int) -> None:
        if self.on_sample is not None:
            self.on_sample(self.k, self)
        self.ps, y = self.sim.sample(self.ps)
        if self.send_status:
            self.bus.deliver(t, *self.emu.status_frame())
        for f in self.emu.measurement_frames(y, self.k):
            self.bus.deliver(t, *f)

    def on_frame(self, fid: int, data: bytes) -> None:
        now = self.bus.clock.now_ns()
        sp = self.emu.on_frame(fid, data, now, self.k * MS)
        if sp is None or sp.sample != self.k & 0xFFFF:
            return
        self.ps = self.sim.advance(self.ps, self.emu.applied_force(self.k * MS))
        self.k += 1
        self.publish(now + MS // 2)


def _controller_run(policy: cn.OnActuatorFault, n: int, on_sample: Any, rearm: StopFlag | None = None
                    ) -> tuple[cn.ControllerRun, Bus, list[CycleRecord], list[tuple[str, str, int, int]]]:
    clock = SimulatedClock(0)
    bus = Bus(clock)
    plant = Plant(bus, on_sample)
    plant.publish(MS)
    records: list[CycleRecord] = []
    events: list[tuple[str, str, int, int]] = []
    c = cn.run_realtime(bus, make_controller(SC),
                        cn.ControllerParams(RunMode.REALTIME, SC.period_s, n, 5 * MS,
                                            on_actuator_fault=policy),
                        clock=clock, sink=records.append, events=lambda *e: events.append(e),
                        rearm=rearm)
    return c, bus, records, events


def test_plant_fault_stops_the_controller_with_the_reason_and_no_step_after_it() -> None:
    def fault_at_300(k: int, plant: Plant) -> None:
        if k == 300:
            plant.emu.enter_safe(Fault.OUT_OF_RANGE, k * MS, NodeState.FAULT)

    c, bus, records, events = _controller_run(cn.OnActuatorFault.STOP, 1000, fault_at_300)
    assert c.exit_code == 1
    assert c.reason == ("the actuator reported FAULT (fault OUT_OF_RANGE); adaptation frozen; "
                        "safe stop sent")
    assert c.node is not None and (c.node.state, c.node.fault) == (NodeState.SAFE_STOP, Fault.ACTUATOR_FAULT)
    # the status came with sample 300: no controller step from that slot on
    assert [r.cycle for r in records] == list(range(300))
    modes = [cmd.mode for cmd in bus.commands()]
    assert modes.count(Mode.RUN) == 300 and set(modes[300:]) == {Mode.SAFE_STOP}
    assert [e[0] for e in events] == ["ACTUATOR_FAULT"] and events[0][3] == 300


def test_plant_fault_freezes_adaptation_until_an_explicit_rearm() -> None:
    """Issue 9: plant FAULT on the bench profile -> the controller stops adapting (theta
    unchanged after it), holds with the safe set-point, and resumes after the re-arm from the
    frozen state."""
    rearm = StopFlag()

    def script(k: int, plant: Plant) -> None:
        if k == 300:
            plant.emu.enter_safe(Fault.OUT_OF_RANGE, k * MS, NodeState.FAULT)
        if k == 340:
            rearm.set("SIGUSR1")          # the operator re-arms 40 samples later

    c, bus, records, events = _controller_run(cn.OnActuatorFault.WAIT, 1000, script, rearm)
    assert c.exit_code == 0 and c.reason == "completed 1000 slots"
    assert [e[0] for e in events] == ["ACTUATOR_FAULT", "HOLD", "REARM", "REARMED"]
    cycles = [r.cycle for r in records]
    assert cycles[:300] == list(range(300)) and 300 not in cycles and c.held >= 40
    resumed = cycles.index(next(k for k in cycles if k > 300))
    assert cycles[resumed:] == list(range(cycles[resumed], 1000))
    # what was sent while held: the safe set-point, then REARM until the plant said READY
    modes = [cmd.mode for cmd in bus.commands()]
    first_held = modes.index(Mode.SAFE_STOP)
    held = modes[first_held:first_held + c.held]
    assert held[0] is Mode.SAFE_STOP and held[-1] is Mode.REARM and Mode.RUN not in held
    assert set(held) == {Mode.SAFE_STOP, Mode.REARM}
    # theta unchanged while held: the pure controller stepped only on the recorded cycles'
    # inputs reproduces every recorded cycle bit for bit, before and after the hold
    ctl = make_controller(SC)
    state = ctl.initial_state(records[0].diag.y_rad)
    for r in records:
        state, u, d = ctl.step(state, r.diag.y_rad, r.diag.t_s)
        assert bits([u, *d.theta_f, *d.theta_g]).tolist() == \
            bits([r.diag.u_n, *r.diag.theta_f, *r.diag.theta_g]).tolist()
    before, after = records[299].diag, records[resumed].diag
    assert after.theta_f != before.theta_f           # adapting again after the re-arm


def test_missing_plant_heartbeat_is_a_fault_of_the_controller() -> None:
    clock = SimulatedClock(0)
    bus = Bus(clock)
    plant = Plant(bus)
    plant.send_status = False
    seq = TxSeq()

    def no_status(k: int, p: Plant) -> None:             # the plant's heartbeat stops at 200
        if k < 200:
            bus.deliver(k * MS + MS // 2, *encode_status(
                Heartbeat(Node.PLANT, NodeState.RUNNING, Fault.NONE, 0, seq.take(PLANT_STATUS_ID)))[:2])

    plant.on_sample = no_status
    plant.publish(MS)
    c = cn.run_realtime(bus, make_controller(SC),
                        cn.ControllerParams(RunMode.REALTIME, SC.period_s, 1000, 5 * MS,
                                            supervision=Supervision(peer_timeout_ns=20 * MS)),
                        clock=clock)
    assert c.exit_code == 1 and c.reason == "no heartbeat from the peer for 20 ms; safe stop sent"
    assert c.node is not None and c.node.fault is Fault.HEARTBEAT_TIMEOUT
    assert 218 <= len(c.cycle) <= 222                   # 20 ms after the last one (sample 199)


def _emulator_run(frames: list[tuple[int, int, bytes]], sup: Supervision, steps: int = 100
                  ) -> tuple[pn.EmulatorRun, Bus]:
    clock = SimulatedClock(0)
    bus = Bus(clock)
    for f in frames:
        bus.deliver(*f)
    e = pn.run_realtime(bus, Emulation(SC.plant, SC.sensor, SC.period_s), (0.1, 0.0),
                        pn.EmulatorParams(RunMode.REALTIME, MS, steps, SafetyParams(50 * MS),
                                          supervision=sup), clock=clock)
    return e, bus


def _statuses(bus: Bus) -> list[tuple[int, Heartbeat]]:
    out = [(t, decode(f, d)) for t, f, d in bus.sent if f == PLANT_STATUS_ID]
    assert all(isinstance(s, Heartbeat) for _, s in out)
    return out  # type: ignore[return-value]


def test_plant_latches_on_a_missing_controller_heartbeat() -> None:
    seq = TxSeq()
    frames = [(k * MS + 300_000, *encode_command(Command(1.0, Mode.RUN, k, seq.take(COMMAND_ID)))[:2])
              for k in range(60)]
    for k in range(0, 10):   # heartbeats for 10 ms, then none
        frames.append((k * MS + 400_000, *encode_status(Heartbeat(
            Node.CONTROLLER, NodeState.RUNNING, Fault.NONE, 0, seq.take(CONTROLLER_STATUS_ID)))[:2]))
    frames.sort()
    e, bus = _emulator_run(frames, Supervision(peer_timeout_ns=20 * MS))
    assert e.supervision == ["HEARTBEAT_TIMEOUT: no heartbeat from the peer for 20 ms"]
    assert e.node is not None and (e.node.state, e.node.fault) == (NodeState.SAFE_STOP, Fault.HEARTBEAT_TIMEOUT)
    trip = next(t for t, s in _statuses(bus) if s.fault is Fault.HEARTBEAT_TIMEOUT)
    assert 29 * MS <= trip <= 31 * MS          # the last heartbeat at 9.4 ms + 20 ms, at a tick
    assert e.u[-1] == 0.0                     # ramped to zero


def test_plant_latches_on_a_flood_of_bad_frames() -> None:
    seq = TxSeq()
    frames = [(k * MS + 300_000, *encode_command(Command(1.0, Mode.RUN, k, seq.take(COMMAND_ID)))[:2])
              for k in range(80)]
    frames += [(20 * MS + i * 200_000, COMMAND_ID, bytes(8)) for i in range(30)]   # 5 kHz of junk
    frames.sort()
    e, bus = _emulator_run(frames, Supervision())
    assert len(e.supervision) == 1 and e.supervision[0].startswith(
        "BAD_FRAME_LIMIT: more than 10 rejected frames within 100 ms")
    assert e.node is not None and e.node.fault is Fault.BAD_FRAME_LIMIT
    trip = next(t for t, s in _statuses(bus) if s.fault is Fault.BAD_FRAME_LIMIT)
    assert 22 * MS <= trip <= 23 * MS         # the 11th junk frame arrives at 22.0 ms


def test_emulator_last_status_says_it_stopped() -> None:
    seq = TxSeq()
    frames = [(k * MS + 300_000, *encode_command(Command(1.0, Mode.RUN, k, seq.take(COMMAND_ID)))[:2])
              for k in range(30)]
    e, bus = _emulator_run(frames, Supervision(), steps=20)
    last = _statuses(bus)[-1][1]
    assert e.reason == "completed 20 samples"
    assert (last.state, last.fault) == (NodeState.SAFE_STOP, Fault.NONE)


def test_lockstep_controller_stops_on_a_plant_fault_over_the_virtual_bus(virtual_bus: Any) -> None:
    """The real plant runner: its state goes non-finite at sample 200 -> FAULT OUT_OF_RANGE
    in PLANT_STATUS -> the controller stops with the reason, exit 1."""

    class Diverging(Emulation):
        def advance(self, s: PlantState, u_n: float) -> PlantState:
            nxt = super().advance(s, u_n)
            return PlantState(nxt.k, nxt.t_s, (float("nan"), 0.0), nxt.sensor) if nxt.k == 200 else nxt

    plant_bus, ctl_bus = virtual_bus(), virtual_bus()
    out: dict[str, Any] = {}
    stop = StopFlag()

    def emulator() -> None:
        out["e"] = pn.run_lockstep(plant_bus, Diverging(SC.plant, SC.sensor, SC.period_s), (0.5, 0.0),
                                   pn.EmulatorParams(RunMode.LOCKSTEP, MS, 1000, SafetyParams(1000 * MS)),
                                   stop=stop)

    th = threading.Thread(target=emulator)
    th.start()
    try:
        c = cn.run_lockstep(ctl_bus, make_controller(SC),
                            cn.ControllerParams(RunMode.LOCKSTEP, SC.period_s, 1000, 1000 * MS))
    finally:
        stop.set("end of the test")
        th.join(30)
        plant_bus.close()
        ctl_bus.close()
    assert out["e"].reason == "plant state not finite"
    assert c.exit_code == 1 and c.reason.startswith("the actuator reported FAULT (fault OUT_OF_RANGE)")
    assert len(c.cycle) == 200


class Failing:
    """A controller that reports NUMERICAL (or raises) from cycle ``at`` on."""

    def __init__(self, raise_: bool, at: int = 100) -> None:
        self.inner, self.raise_, self.at, self.k = make_controller(SC), raise_, at, 0
        self.name, self.period_s = self.inner.name, self.inner.period_s

    def initial_state(self, y0_rad: float) -> Any:
        return self.inner.initial_state(y0_rad)

    def adapted_parameters(self) -> int:
        return self.inner.adapted_parameters()

    def step(self, state: Any, y_rad: float, t_s: float) -> Any:
        self.k += 1
        state, u, d = self.inner.step(state, y_rad, t_s)
        if self.k > self.at:
            if self.raise_:
                raise RuntimeError("a bug in the controller")
            return state, 0.0, d._replace(status=d.status | NUMERICAL, u_n=0.0)
        return state, u, d


def test_numerical_trouble_in_the_controller_is_the_fault_numerical() -> None:
    clock = SimulatedClock(0)
    bus = Bus(clock)
    Plant(bus).publish(MS)
    c = cn.run_realtime(bus, Failing(False), cn.ControllerParams(RunMode.REALTIME, SC.period_s, 1000, 5 * MS),
                        clock=clock)
    assert c.exit_code == 1 and c.node is not None and c.node.fault is Fault.NUMERICAL
    assert c.reason.startswith("the controller's state went non-finite at cycle 100")
    assert len(c.cycle) == 101 and c.numerical == 1
    assert bus.commands()[100].mode is Mode.SAFE_STOP       # the numerical cycle's own answer


def test_a_bug_in_the_loop_sends_the_safe_stop_and_fault_internal_then_raises() -> None:
    clock = SimulatedClock(0)
    bus = Bus(clock)
    Plant(bus).publish(MS)
    with pytest.raises(RuntimeError, match="a bug in the controller"):
        cn.run_realtime(bus, Failing(True), cn.ControllerParams(RunMode.REALTIME, SC.period_s, 1000, 5 * MS),
                        clock=clock)
    assert bus.commands()[-1].mode is Mode.SAFE_STOP
    last = decode(*bus.sent[-1][1:])
    assert isinstance(last, Heartbeat) and (last.state, last.fault) == (NodeState.SAFE_STOP, Fault.INTERNAL)


def test_a_bug_in_the_plant_loop_publishes_fault_internal_then_raises() -> None:
    class Broken(Emulation):
        def sample(self, s: PlantState) -> tuple[PlantState, float]:
            if s.k >= 5:
                raise RuntimeError("a bug in the plant")
            return super().sample(s)

    clock = SimulatedClock(0)
    bus = Bus(clock)
    seq = TxSeq()
    for k in range(10):
        bus.deliver(k * MS + 300_000, *encode_command(Command(1.0, Mode.RUN, k, seq.take(COMMAND_ID)))[:2])
    with pytest.raises(RuntimeError, match="a bug in the plant"):
        pn.run_lockstep(bus, Broken(SC.plant, SC.sensor, SC.period_s), (0.1, 0.0),
                        pn.EmulatorParams(RunMode.LOCKSTEP, MS, 100, SafetyParams(1000 * MS)), clock=clock)
    last = _statuses(bus)[-1][1]
    assert (last.state, last.fault) == (NodeState.FAULT, Fault.INTERNAL)


def test_start_up_flush_drops_the_backlog_but_not_a_second_senders_frames() -> None:
    clock = SimulatedClock(0)
    bus = Bus(clock)
    plant = Plant(bus)
    for k in range(5):                       # a backlog of old SENSOR frames: dropped unread
        plant.publish(0)
    bus.deliver(0, *encode_command(Command(1.0, Mode.RUN, 0, 0))[:2])   # someone else's COMMAND
    c = cn.run_realtime(bus, make_controller(SC), cn.ControllerParams(RunMode.REALTIME, SC.period_s, 100, 5 * MS),
                        clock=clock)
    assert c.flushed == 11                   # 5 x (PLANT_STATUS, SENSOR) + the COMMAND
    assert c.exit_code == 1 and "another sender" in c.reason and c.reason.endswith("before the loop started")
    assert c.node is not None and c.node.rejects == {"FOREIGN_SENDER": 1} and c.node.sensors == 0
