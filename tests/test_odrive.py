"""ODrive CANSimple: the codec against ODrive's documentation, the emulated two-axis ODrive,
lockstep on python-can's virtual bus against the in-process simulation, and an independent
client (plain python-can + struct, written from ODrive's CAN protocol documentation, nothing
of hil.drives) through bring-up, torque control, a watchdog axis error and Clear_Errors."""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.config import load_scenario, make_controller
from hil.drives import SafetyParams, controller_drive, link_of
from hil.drives.odrive import protocol as P
from hil.errors import ConfigError
from hil.lockstep import run_case
from hil.nodes import controller as cn
from hil.nodes import plant as pn
from hil.nodes.common import RunMode
from hil.signals import StopFlag
from plant_emulator.emulation import Emulation

SC = load_scenario("part-a", ["actuator.kind='odrive'"])
MOTOR, PEND = SC.actuator.node_id, SC.actuator.encoder_node_id
PERIOD_NS = round(SC.period_s * 1e9)


def bits(a: Any) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


# ------------------------------------------------------------------------------ the codec

def test_arbitration_id_is_the_docs_example() -> None:
    """ODrive's CAN protocol docs: axis 0x01, command 0x0C -> 0x2C."""
    assert P.arbitration_id(0x01, 0x0C) == 0x2C
    assert P.split_id(0x2C) == (0x01, 0x0C)
    assert P.arbitration_id(0x3F, 0x1F) == 0x7FF


def test_dbc_layouts_are_the_documented_ones() -> None:
    """The shipped DBC against the protocol table of ODrive's docs: little endian, float32
    estimates at bytes 0 and 4, heartbeat error u32 then state u8, Clear_Errors empty."""
    _, d = P.encode_estimates(PEND, 0.25, -1.5)
    assert d == struct.pack("<ff", 0.25, -1.5)
    _, d = P.encode(MOTOR, P.Cmd.SET_INPUT_TORQUE, Input_Torque=0.5)
    assert d[:4] == struct.pack("<f", 0.5)
    _, d = P.encode(MOTOR, P.Cmd.SET_AXIS_STATE, Axis_Requested_State=8)
    assert d[:4] == struct.pack("<I", 8)
    _, d = P.encode(MOTOR, P.Cmd.SET_CONTROLLER_MODE, Control_Mode=1, Input_Mode=1)
    assert d == struct.pack("<ii", 1, 1)
    assert P.encode(MOTOR, P.Cmd.CLEAR_ERRORS) == (MOTOR << 5 | 0x18, b"")
    hb = P.decode_heartbeat(struct.pack("<IB3x", 0x800, 1))
    assert (hb.axis_error, hb.axis_state) == (P.AxisError.WATCHDOG_TIMER_EXPIRED, P.AxisState.IDLE)
    assert P.cycle_time_ms(P.Cmd.HEARTBEAT) == 100 and P.cycle_time_ms(P.Cmd.GET_ENCODER_ESTIMATES) == 10
    assert P.error_names(0x801) == "INVALID_STATE|WATCHDOG_TIMER_EXPIRED"


@settings(max_examples=300, deadline=None)
@given(pos=st.floats(-1e4, 1e4, allow_nan=False), vel=st.floats(-1e4, 1e4, allow_nan=False))
def test_estimates_round_trip_as_float32(pos: float, vel: float) -> None:
    _, d = P.encode_estimates(1, pos, vel)
    assert P.decode_estimates(d) == struct.unpack("<ff", struct.pack("<ff", pos, vel))


def test_node_ids_are_checked() -> None:
    with pytest.raises(ConfigError, match="node_id must be a CANSimple node id in 0..63"):
        load_scenario("part-a", ["actuator.kind='odrive'", "actuator.node_id=64"])


# ------------------------------------------------------------------------------ the emulator

def emulator(**safety: int) -> Any:
    from hil.drives.odrive.emulator import OdriveEmulator
    return OdriveEmulator(SC.actuator, SafetyParams(safety.get("watchdog_ns", 100_000_000)),
                          SC.sensor.counts_per_rev, SC.plant, SC.period_s)


def test_emulator_state_machine_torque_limit_and_watchdog() -> None:
    emu = emulator(watchdog_ns=5_000_000)
    link = emu.link
    aid = P.arbitration_id
    # closed loop on the pendulum axis (no motor) is refused with INVALID_STATE
    emu.on_frame(*P.encode(PEND, P.Cmd.SET_AXIS_STATE, Axis_Requested_State=8), 0, 0)
    assert emu.pend.error == P.AxisError.INVALID_STATE and emu.pend.state is P.AxisState.IDLE
    emu.on_frame(*P.encode(PEND, P.Cmd.CLEAR_ERRORS), 0, 0)
    assert emu.pend.error == 0
    # no encoder stream before closed loop
    assert [f for f in emu.measurement_frames(0.1, 0) if f[0] & 0x1F == 0x09] == []
    emu.on_frame(*P.encode(MOTOR, P.Cmd.SET_CONTROLLER_MODE, Control_Mode=1, Input_Mode=1), 0, 0)
    emu.on_frame(*P.encode(MOTOR, P.Cmd.SET_AXIS_STATE, Axis_Requested_State=8), 0, 0)
    assert emu.motor.state is P.AxisState.CLOSED_LOOP_CONTROL
    frames = emu.measurement_frames(0.1, 0)
    enc = [f for f in frames if f[0] == aid(PEND, 0x09)]
    assert len(enc) == 1 and P.decode_estimates(enc[0][1])[0] == link.angle_turns(0.1)
    assert emu.measurement_frames(0.1, 0) == []          # each sample once
    # torque limit: beyond torque_nm(max_force_n) the axis clamps (counted)
    lim = link.torque_lim_nm
    sp = emu.on_frame(*P.encode(MOTOR, P.Cmd.SET_INPUT_TORQUE, Input_Torque=2 * lim), 1_000_000, 0)
    assert sp is not None and sp.force_n == pytest.approx(SC.actuator.max_force_n)
    assert emu.clamped["torque_lim"] == 1 and sp.sample == 0
    # watchdog: no frame for 5 ms in closed loop -> WATCHDOG_TIMER_EXPIRED, IDLE, no torque
    assert emu.watchdog_deadline_ns() == 6_000_000
    assert not emu.check_watchdog(5_999_999, 0)
    assert emu.check_watchdog(6_000_000, 0)
    assert emu.motor.error == P.AxisError.WATCHDOG_TIMER_EXPIRED
    assert emu.motor.state is P.AxisState.IDLE and emu.applied_force(0) == 0.0
    hb = P.decode_heartbeat(emu.status_frame()[1])
    assert hb.axis_error == 0x800 and hb.axis_state == 1
    # closed loop is refused until Clear_Errors
    emu.on_frame(*P.encode(MOTOR, P.Cmd.SET_AXIS_STATE, Axis_Requested_State=8), 7_000_000, 0)
    assert emu.motor.state is P.AxisState.IDLE
    emu.on_frame(*P.encode(MOTOR, P.Cmd.CLEAR_ERRORS), 7_000_000, 0)
    emu.on_frame(*P.encode(MOTOR, P.Cmd.SET_AXIS_STATE, Axis_Requested_State=8), 7_000_000, 0)
    assert emu.motor.state is P.AxisState.CLOSED_LOOP_CONTROL and emu.motor.error == 0
    # malformed frames are counted, never raise
    assert emu.on_frame(aid(MOTOR, 0x0E), b"\x00", 0, 0) is None
    assert emu.on_frame(aid(MOTOR, 0x0B), b"\x01", 0, 0) is None
    assert emu.on_frame(aid(MOTOR, 0x0E), struct.pack("<f", math.nan), 0, 0) is None
    assert emu.rejects["BAD_LENGTH"] == 2 and emu.rejects["IMPLAUSIBLE"] == 1
    assert emu.on_frame(aid(PEND, 0x09), bytes(8), 0, 0) is None and emu.rejects["FOREIGN_SENDER"] == 1


def test_encoder_rate_and_resolution_settings() -> None:
    from hil.drives.odrive.emulator import OdriveEmulator
    sc = load_scenario("part-a", ["actuator.kind='odrive'", "actuator.encoder_every=2",
                                  "sensor.counts_per_rev=8192"])
    emu = OdriveEmulator(sc.actuator, SafetyParams(10**9), 8192, sc.plant, sc.period_s)
    emu.on_frame(*P.encode(MOTOR, P.Cmd.SET_AXIS_STATE, Axis_Requested_State=8), 0, 0)
    sent = [k for k in range(6) if any(f[0] == P.arbitration_id(PEND, 9)
                                       for f in emu.measurement_frames(0.01 * k, k))]
    assert sent == [0, 2, 4]
    turns = emu.link.angle_turns(0.123)
    assert turns * 8192 == round(turns * 8192) == round(0.123 / (2 * math.pi) * 8192)


# ------------------------------------------------------------------------------ lockstep

@contextmanager
def emulated_odrive(transport: Any, case: int, steps: int, watchdog_ms: int = 1000,
                    finish_s: float = 30.0) -> Iterator[dict[str, Any]]:
    """The emulated ODrive in lockstep for `steps` cycles; at the end of the block it has
    finish_s to complete them, then it is stopped (0 when the controller stops early)."""
    params = pn.EmulatorParams(RunMode.LOCKSTEP, PERIOD_NS, steps,
                               SafetyParams(watchdog_ms * 1_000_000), actuator=SC.actuator)
    out: dict[str, Any] = {}
    stop = StopFlag()

    def body() -> None:
        out["run"] = pn.run_lockstep(transport, Emulation(SC.plant, SC.sensor, SC.period_s),
                                     tuple(SC.cases[case].x0), params, stop=stop)

    th = threading.Thread(target=body, daemon=True)
    th.start()
    try:
        yield out
    finally:
        th.join(finish_s)
        stop.set("test end")
        th.join(10)
        transport.close()


def run_controller(transport: Any, controller: Any, n: int, drive: Any) -> cn.ControllerRun:
    params = cn.ControllerParams(RunMode.LOCKSTEP, SC.period_s, n, 1_000_000_000)
    try:
        return cn.run_lockstep(transport, controller, params, drive=drive)
    finally:
        transport.close()


@pytest.mark.parametrize("case", [0, 1])
def test_lockstep_on_the_virtual_bus_is_bit_identical_to_sim(virtual_bus: Callable[..., Any],
                                                             case: int) -> None:
    """Part A, both cases, 3000 cycles (the whole 20 s run goes over vcan in
    tests/test_odrive_vcan.py) against run_case with the odrive link."""
    n = 3000
    ref = run_case(SC, SC.cases[case], make_controller(SC), steps=n)
    with emulated_odrive(virtual_bus(), case, n) as out:
        drive = controller_drive(SC.actuator, SC.period_s, 100, sensor=SC.sensor, lockstep=True)
        ctl = run_controller(virtual_bus(), make_controller(SC), n, drive)
    emu = out["run"]
    assert ctl.reason == f"completed {n} cycles", ctl.reason
    assert np.array_equal(bits(ctl.y), bits(ref.y))
    assert np.array_equal(bits(ctl.u), bits([d.u_n for d in ref.diagnostics]))
    assert np.array_equal(bits(emu.u), bits(ref.u))
    assert np.array_equal(bits(np.c_[emu.x1, emu.x2]), bits(ref.x))
    assert drive.rejected == 0 and emu.node.rejected == 0 and emu.node.watchdog_trips == 0
    assert all(m is not None for m in ctl.sample)


def test_link_quantises_like_the_wire() -> None:
    link = link_of(SC.actuator, SC.sensor)
    y = 0.3
    _, d = P.encode_estimates(PEND, P.OdriveLink(SC.sensor.counts_per_rev, 5000.0, 0.05, 1.0)
                              .angle_turns(y), 0.0)
    assert link.sensor(y) == P.decode_estimates(d)[0] * 2 * math.pi
    assert link.command(1e9) == SC.actuator.max_force_n * 1.0 or \
        abs(link.command(1e9) - SC.actuator.max_force_n) < 1e-3
    assert link.command(12.3) == struct.unpack("<f", struct.pack("<f", 12.3 * 0.05))[0] / 0.05


def test_watchdog_axis_error_stops_the_controller(virtual_bus: Callable[..., Any]) -> None:
    """The controller stalls longer than the axis watchdog: the ODrive reports
    WATCHDOG_TIMER_EXPIRED in its heartbeat and the controller node stops with it."""
    drive = controller_drive(SC.actuator, SC.period_s, 100, sensor=SC.sensor, lockstep=True)

    class Stall:
        def __init__(self) -> None:
            self.inner, self.k = make_controller(SC), 0

        def __getattr__(self, name: str) -> Any:
            return getattr(self.inner, name)

        def step(self, *a: Any) -> Any:
            self.k += 1
            if self.k == 200:
                time.sleep(0.4)
            return self.inner.step(*a)

    with emulated_odrive(virtual_bus(), 0, 2000, watchdog_ms=100, finish_s=0) as out:
        ctl = run_controller(virtual_bus(), Stall(), 2000, drive)
    assert ctl.exit_code == 1 and "WATCHDOG_TIMER_EXPIRED" in ctl.reason, ctl.reason
    assert out["run"].node.watchdog_trips == 1


# ------------------------------------------------------------------------------ independent client

def test_independent_client_bring_up_torque_watchdog_and_clear_errors(
        virtual_bus: Callable[..., Any]) -> None:
    """A host written from ODrive's CAN protocol documentation alone (python-can + struct):
    can_id = node_id << 5 | cmd; heartbeat 0x01 = axis error u32, axis state u8; 0x07
    Set_Axis_State u32; 0x0B Set_Controller_Mode i32 control mode, i32 input mode; 0x0E
    Set_Input_Torque f32 N·m; 0x09 encoder estimates f32 pos [turns], f32 vel [turns/s];
    0x18 Clear_Errors (no data). The emulated ODrive runs in real time (1 kHz) with a 50 ms
    axis watchdog."""
    emu_t = virtual_bus()
    params = pn.EmulatorParams(RunMode.REALTIME, PERIOD_NS, None, SafetyParams(50_000_000),
                               actuator=SC.actuator)
    stop, out = StopFlag(), {}
    th = threading.Thread(target=lambda: out.setdefault("run", pn.run_realtime(
        emu_t, Emulation(SC.plant, SC.sensor, SC.period_s), (0.2, 0.0), params, stop=stop)),
        daemon=True)
    th.start()
    bus = can.Bus(interface="virtual", channel=emu_t.spec.channel)

    def send(node: int, cmd: int, data: bytes = b"") -> None:
        bus.send(can.Message(arbitration_id=node << 5 | cmd, data=data, is_extended_id=False))

    def wait_for(pred: Callable[[can.Message], Any], timeout_s: float = 3.0) -> can.Message:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            msg = bus.recv(0.05)
            if msg is not None and pred(msg):
                return msg
        raise AssertionError("the emulated ODrive did not answer in time")

    def heartbeat(node: int, state: int | None = None, error: int | None = None) -> tuple[int, int]:
        def ok(m: can.Message) -> bool:
            if m.arbitration_id != node << 5 | 0x01:
                return False
            e, s = struct.unpack_from("<IB", m.data)
            return (state is None or s == state) and (error is None or e == error)
        m = wait_for(ok)
        return struct.unpack_from("<IB", m.data)

    try:
        assert heartbeat(MOTOR) == (0, 1)                          # IDLE, no error
        send(MOTOR, 0x0B, struct.pack("<ii", 1, 1))                 # torque control, passthrough
        send(MOTOR, 0x07, struct.pack("<I", 8))                     # closed loop
        assert heartbeat(MOTOR, state=8) == (0, 8)
        # torque control: 0.5 N·m answering each of 200 estimates of the pendulum axis (the
        # ODrive streams them at 1 kHz once armed); the pendulum moves from its 0.2 rad
        angles: list[float] = []
        end = time.monotonic() + 10.0
        while len(angles) < 200 and time.monotonic() < end:
            msg = bus.recv(0.01)
            if msg is not None and msg.arbitration_id == PEND << 5 | 0x09:
                angles.append(struct.unpack("<ff", msg.data)[0] * 2 * math.pi)
                send(MOTOR, 0x0E, struct.pack("<f", 0.5))
        assert len(angles) == 200 and abs(angles[0] - 0.2) < 0.05, angles[:3]
        assert abs(angles[-1] - angles[0]) > 0.01
        # silence beyond the 50 ms watchdog: axis error WATCHDOG_TIMER_EXPIRED (0x800), IDLE
        assert heartbeat(MOTOR, error=0x800) == (0x800, 1)
        send(MOTOR, 0x07, struct.pack("<I", 8))                     # refused while the error is set
        time.sleep(0.05)
        assert heartbeat(MOTOR) == (0x800, 1)
        send(MOTOR, 0x18)                                           # Clear_Errors
        assert heartbeat(MOTOR, error=0) == (0, 1)
        send(MOTOR, 0x07, struct.pack("<I", 8))
        assert heartbeat(MOTOR, state=8) == (0, 8)
        send(MOTOR, 0x07, struct.pack("<I", 1))                     # back to IDLE
        assert heartbeat(MOTOR, state=1) == (0, 1)
    finally:
        stop.set("test end")
        th.join(10)
        bus.shutdown()
        emu_t.close()
    assert out["run"].node.watchdog_trips == 1


def test_probe_finds_both_axes_with_version(virtual_bus: Callable[..., Any]) -> None:
    """hil actuator probe --actuator odrive's function on the emulated ODrive: both axes'
    heartbeats, and Get_Version (hardware 3.6, firmware 0.5.6)."""
    from hil.drives.odrive.probe import format_table, probe
    emu_t = virtual_bus()
    params = pn.EmulatorParams(RunMode.REALTIME, PERIOD_NS, None, SafetyParams(50_000_000),
                               actuator=SC.actuator, status_period_ns=20_000_000)
    stop = StopFlag()
    th = threading.Thread(target=lambda: pn.run_realtime(
        emu_t, Emulation(SC.plant, SC.sensor, SC.period_s), (0.2, 0.0), params, stop=stop),
        daemon=True)
    th.start()
    bus = can.Bus(interface="virtual", channel=emu_t.spec.channel)
    try:
        infos = probe(bus, listen_s=1.0)
    finally:
        stop.set("test end")
        th.join(10)
        bus.shutdown()
        emu_t.close()
    by_id = {i.node_id: i for i in infos}
    assert set(by_id) == {MOTOR, PEND}
    for i in infos:
        assert i.axis_state == "IDLE" and i.axis_error == "NONE"
        assert i.hardware == "3.6 (variant 56)" and i.firmware == "0.5.6" and i.protocol_version == 2
    assert "0.5.6" in "\n".join(format_table(infos))


def test_readme_protocol_table_is_generated() -> None:
    from pathlib import Path

    from hil.drives.odrive.describe import describe_odrive
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    assert describe_odrive() in readme, "README: re-run python -m hil.drives.odrive.describe"


@pytest.mark.slow
def test_realtime_pair_at_4_ms_keeps_the_armed_axis_watchdog_fed_while_it_locks(
        virtual_bus: Callable[..., Any]) -> None:
    """The controller arms the axis at bring-up, then locks its phase to the estimates for up to
    60 periods (240 ms at 4 ms) before its first set-point; ODrive's axis watchdog (here 50 ms)
    is fed by set-points only, so the drive's hold() (torque 0 once a period) must keep it fed.
    Without it the axis tripped WATCHDOG_TIMER_EXPIRED before cycle 0 (a real-time campaign case)."""
    sc = load_scenario("part-a", ["actuator.kind='odrive'", "period_s=0.004"])
    period_ns = round(sc.period_s * 1e9)
    emu_t, ctl_t = virtual_bus(), virtual_bus()
    params = pn.EmulatorParams(RunMode.REALTIME, period_ns, None, SafetyParams(50_000_000),
                               actuator=sc.actuator)
    stop, out = StopFlag(), {}
    th = threading.Thread(target=lambda: out.setdefault("emu", pn.run_realtime(
        emu_t, Emulation(sc.plant, sc.sensor, sc.period_s), (0.05, 0.0), params, stop=stop)),
        daemon=True)
    th.start()
    cparams = cn.ControllerParams(RunMode.REALTIME, sc.period_s, 100, 1_000_000_000)
    drive = controller_drive(sc.actuator, sc.period_s, cparams.max_gap_samples, sensor=sc.sensor)
    try:
        run = cn.run_realtime(ctl_t, make_controller(sc), cparams, drive=drive)
    finally:
        stop.set("test end")
        th.join(10)
        ctl_t.close()
        emu_t.close()
    assert run.reason == "completed 100 slots", run.reason
    emu = out["emu"]
    assert emu.node.watchdog_trips == 0 and emu.node.fault.name == "NONE"
    assert emu.node.commands > 100       # the held torque-0 set-points came before the loop's own
    assert [f[0] for f in drive.hold()] == [P.arbitration_id(MOTOR, P.Cmd.SET_INPUT_TORQUE)]
