"""The moteus profile: the register protocol against the `moteus` library, the emulated
servo's modes and watchdog, and lockstep over python-can's virtual bus (CAN FD, 29-bit ids)
bit-identical to ``hil sim --actuator moteus``. The same over a real vcan0, and the
independent client over it: tests/test_moteus_vcan.py."""

from __future__ import annotations

import math
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import can
import moteus
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from moteus import multiplex as mp

from hil.cli import main
from hil.config import load_scenario, make_controller
from hil.drives import controller_drive, link_of
from hil.drives.moteus import registers as R
from hil.drives.moteus.drive import MoteusDrive
from hil.drives.moteus.registers import Mode, Reg
from hil.drives.moteus.runners import ServoRun, ServoRunParams, run_servo
from hil.drives.moteus.servo import UNSUPPORTED, MoteusServo, ServoParams
from hil.errors import ConfigError
from hil.lockstep import run_case
from hil.nodes import controller as cn
from hil.nodes.common import RunMode
from hil.protocol import Fault, NodeState
from hil.signals import StopFlag
from hil.transport import CAN_EFF_FLAG, RxFrame
from moteus_doc_client import DocClient
from plant_emulator.emulation import Emulation

SC = load_scenario("part-a", ["actuator.kind='moteus'"])
PERIOD_NS = round(SC.period_s * 1e9)
SERVO = ServoParams.of(SC.actuator, 1_000_000_000)


def bits(a: Any) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


@pytest.fixture(autouse=True)
def _fast_switch() -> Iterator[None]:
    """Two loops in two threads: the default 5 ms GIL switch interval would pace them."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    yield
    sys.setswitchinterval(old)


@contextmanager
def emulated_servo(open_bus: Callable[..., Any], *, case: int = 0, lockstep: bool = True,
                   watchdog_ns: int = 1_000_000_000, fault_at: int | None = None,
                   steps: int | None = None, keep_trace: bool = True) -> Iterator[dict[str, Any]]:
    """run_servo in a thread on an FD transport; yields {'run': ServoRun} (set when it ends)."""
    t = open_bus(fd=True, extended=True)
    stop = StopFlag()
    ready = threading.Event()
    out: dict[str, Any] = {}

    def body() -> None:
        out["run"] = run_servo(t, Emulation(SC.plant, SC.sensor, SC.period_s),
                               tuple(SC.cases[case].x0), SC.actuator,
                               ServoParams.of(SC.actuator, watchdog_ns),
                               ServoRunParams(PERIOD_NS, lockstep, steps=steps,
                                              fault_at_sample=fault_at, keep_trace=keep_trace),
                               stop=stop, ready=ready.set)

    th = threading.Thread(target=body, daemon=True)
    th.start()
    assert ready.wait(10)
    try:
        yield out
    finally:
        th.join(3)
        stop.set("test end")
        th.join(10)
        t.close()


# ------------------------------------------------------------------------- register protocol

@given(st.sampled_from([Reg.POSITION, Reg.VELOCITY, Reg.TORQUE, Reg.COMMAND_TIMEOUT,
                        Reg.COMMAND_KP_SCALE, Reg.VOLTAGE]),
       st.sampled_from(list(R.Type)), st.floats(-1e3, 1e3))
def test_values_cross_like_the_library_scales_them(reg: Reg, typ: R.Type, value: float) -> None:
    """Our reply encoding, parsed by the moteus library, gives the value at the register's
    resolution (float32 for float, the documented scale for the integer types)."""
    reply = R.build_reply((R.Read(typ, int(reg), 1),), {int(reg): value})
    got = moteus.parse_registers(reply).response[int(reg)] if hasattr(moteus, "parse_registers") \
        else moteus.protocol.parse_registers(reply).response[int(reg)]
    if typ is R.Type.FLOAT:
        assert got == np.float32(value)
        return
    scale = R.SCALES[reg][typ]
    hi = R.INT_MAX[typ] * scale
    want = max(-hi, min(hi, round(value / scale) * scale))
    assert got == pytest.approx(want, abs=scale * 1e-6 + abs(want) * 1e-12)


def test_frames_the_library_builds_parse_to_its_values() -> None:
    c = moteus.Controller(id=3)
    cmd = c.make_position(position=math.nan, velocity=0.0, feedforward_torque=-1.25, kp_scale=0.0,
                          kd_scale=0.0, maximum_torque=2.0, watchdog_timeout=0.25, query=True)
    req = R.parse_request(bytes(cmd.data))
    w = {r: 0.5 if math.isnan(v) else v for r, v in req.writes.items()}   # NaN == NaN for ==
    assert w[Reg.MODE] == Mode.POSITION and math.isnan(req.writes[Reg.COMMAND_POSITION])
    assert w[Reg.COMMAND_FEEDFORWARD_TORQUE] == -1.25 and w[Reg.COMMAND_KP_SCALE] == 0.0
    assert w[Reg.COMMAND_MAXIMUM_TORQUE] == 2.0 and w[Reg.COMMAND_TIMEOUT] == np.float32(0.25)
    read = {r for rd in req.reads for r in range(rd.start, rd.start + rd.n)}
    assert read >= {Reg.MODE, Reg.POSITION, Reg.VELOCITY, Reg.TORQUE, Reg.FAULT}
    # moteus' own id rule: destination | 0x8000 (reply) | source << 8
    from hil.drives.moteus.drive import frame_of
    aid, data = frame_of(cmd)
    assert aid == CAN_EFF_FLAG | 0x8003 and len(data) in (12, 16, 20, 24, 32, 48, 64)
    assert repr(R.parse_request(data)) == repr(R.parse_request(bytes(cmd.data)))   # NOP padding
    assert data[len(cmd.data):] == b"\x50" * (len(data) - len(cmd.data))


@pytest.mark.parametrize("bad, why", [
    (b"\x0d\x22", "truncated"), (b"\x21\x00\x05", "not a write or read"),
    (b"\x0d\x7f\x00\x00\x00\x00", "unknown register"), (b"\x11\x80", "varuint")])
def test_malformed_frames_are_refused_whole(bad: bytes, why: str) -> None:
    with pytest.raises(R.ProtocolError, match=why):
        R.parse_request(bad)
    servo = MoteusServo(SERVO)
    assert servo.handle(R.can_id(0, 1, True), bad, 0, 0).reply is None
    assert servo.rejects == {"BAD_FRAME": 1} and servo.mode is Mode.STOPPED


def test_unknown_registers_are_read_errors() -> None:
    reply = R.build_reply((R.Read(R.Type.FLOAT, 0x03B, 2),), {0x03C: 1.5})
    parsed = moteus.protocol.parse_registers(reply)
    assert parsed.response == {0x03C: 1.5} and len(parsed.errors) == 1


# ------------------------------------------------------------------------- the emulated servo

def _cmd(servo: MoteusServo, torque_nm: float, now_ns: int, **kw: Any) -> Any:
    c = moteus.Controller(id=1).make_position(position=math.nan, feedforward_torque=torque_nm,
                                              kp_scale=kw.pop("kp", 0.0), kd_scale=0.0,
                                              query=True, **kw)
    out = servo.handle(0x8001, bytes(c.data), now_ns, 0)
    return None if out.reply is None else moteus.protocol.parse_registers(out.reply[1]).response


def test_watchdog_timeout_latches_until_a_stop() -> None:
    servo = MoteusServo(ServoParams.of(SC.actuator, 100_000_000, ramp_ns=0))
    r = _cmd(servo, 0.5, 0)
    assert r[Reg.MODE] == Mode.POSITION and r[Reg.TORQUE] == 0.5
    assert not servo.check_watchdog(99_999_999, 0)
    assert servo.check_watchdog(100_000_000, 0) and servo.mode is Mode.TIMEOUT
    assert servo.applied_torque(0) == 0.0 and servo.fault is Fault.WATCHDOG_TIMEOUT
    assert _cmd(servo, 0.5, 110_000_000)[Reg.MODE] == Mode.TIMEOUT    # ignored while latched
    assert servo.ignored_latched == 1
    stop = moteus.Controller(id=1).make_stop(query=True)
    r = moteus.protocol.parse_registers(servo.handle(0x8001, bytes(stop.data), 0, 0).reply[1]).response
    assert r[Reg.MODE] == Mode.STOPPED and r[Reg.FAULT] == 0
    assert _cmd(servo, -0.25, 200_000_000)[Reg.TORQUE] == -0.25


def test_command_watchdog_timeout_and_limits() -> None:
    servo = MoteusServo(ServoParams.of(SC.actuator, 100_000_000))
    _cmd(servo, 0.5, 0, watchdog_timeout=0.02)
    assert servo.watchdog_deadline_ns() == 20_000_000            # 0x027 of the command
    _cmd(servo, 0.5, 0, watchdog_timeout=math.nan)
    assert servo.watchdog_deadline_ns() is None                  # NaN: no timeout
    r = _cmd(servo, 5.0, 0, maximum_torque=1.0)
    assert r[Reg.TORQUE] == 1.0 and servo.clamped == 1
    _cmd(servo, 0.1, 0, kp=1.0)                                  # a position loop: refused
    assert servo.rejects[UNSUPPORTED] == 1 and servo.torque_nm == 1.0
    assert servo.handle(0x8101, b"\x11\x00", 0, 0).reply is None  # from the servo's own id
    assert servo.rejects["FOREIGN_SENDER"] == 1
    assert servo.handle(0x8002, b"\x11\x00", 0, 0).reply is None  # another servo's frame


def test_drive_status_follows_the_mode() -> None:
    d = MoteusDrive(SC.actuator, SC.period_s)
    servo = MoteusServo(SERVO)

    def reply(mode: Mode, fault: int = 0) -> None:
        servo.mode, servo.fault_code = mode, fault
        out = servo.handle(d.begin_cycle(0)[0][0], d.begin_cycle(0)[0][1], 0, 0)
        assert out.reply is not None
        d.on_frame(RxFrame(out.reply[0], out.reply[1], 1, 1, True))

    reply(Mode.STOPPED)
    assert d.status().state is NodeState.READY and not d.status().safe
    reply(Mode.POSITION)
    assert d.status().state is NodeState.RUNNING
    reply(Mode.TIMEOUT)
    assert d.status().safe and d.status().fault is Fault.WATCHDOG_TIMEOUT
    reply(Mode.FAULT, 33)
    assert d.status().state is NodeState.FAULT and "33 (motor driver fault)" in d.status().detail
    d.on_frame(RxFrame(d.begin_cycle(0)[0][0], b"\x11\x00", 1, 1, True))
    assert d.rejects["FOREIGN_SENDER"] == 1
    d.on_frame(RxFrame(CAN_EFF_FLAG | 0x100, b"\x21\x00", 1, 1, True))   # no fault, no angle
    assert d.rejects["BAD_REPLY"] == 1
    with pytest.raises(ConfigError, match="whole number of milliseconds"):
        MoteusDrive(SC.actuator, 0.0005)
    with pytest.raises(ConfigError, match="node_id must be a moteus id"):
        load_scenario("part-a", ["actuator.kind='moteus'", "actuator.node_id=127"])


def test_the_link_quantises_as_the_wire() -> None:
    link = link_of(SC.actuator, SC.sensor)
    a = 0.523598775598
    assert link.sensor(a) == float(np.float32(a / (2 * math.pi))) * (2 * math.pi) != a
    f = 123.456
    assert link.command(f) == SC.actuator.force_n(float(np.float32(SC.actuator.torque_nm(f))))
    assert link.command(1e9) == SC.actuator.force_n(float(np.float32(SC.actuator.torque_nm(
        SC.actuator.max_force_n))))


# ------------------------------------------------------------------------------ lockstep

def _lockstep(virtual_bus: Any, case: int, n: int, keep_trace: bool = True) -> tuple[Any, ServoRun]:
    with emulated_servo(virtual_bus, case=case, steps=n, keep_trace=keep_trace) as emu:
        t = virtual_bus(fd=True, extended=True)
        drive = controller_drive(SC.actuator, SC.period_s, 100, lockstep=True)
        run = cn.run_lockstep(t, make_controller(SC), cn.ControllerParams(
            RunMode.LOCKSTEP, SC.period_s, n, 2_000_000_000), drive=drive)
        t.close()
    return run, emu["run"]


def test_an_untraced_servo_counts_its_samples_and_keeps_no_per_sample_list(virtual_bus: Any) -> None:
    """keep_trace off (a soak's emulator: flat memory over an hour) keeps no trace; the run and
    its sample count are the same."""
    n = 300
    run, er = _lockstep(virtual_bus, 0, n, keep_trace=False)
    ref = run_case(SC, SC.cases[0], make_controller(SC), steps=n)
    assert run.exit_code == 0 and er.reason == f"completed {n} samples", er.reason
    assert np.array_equal(bits(run.u), bits([d.u_n for d in ref.diagnostics]))
    assert er.samples == n and er.summary()["samples"] == n and er.trace.u == [] and er.trace.x1 == []


def _assert_identical(run: Any, er: ServoRun, case: int, n: int) -> None:
    ref = run_case(SC, SC.cases[case], make_controller(SC), steps=n)
    assert run.exit_code == 0, run.reason
    assert er.reason == f"completed {n} samples", er.reason
    assert np.array_equal(bits(run.y), bits(ref.y)), f"case {case}: measurements differ"
    assert np.array_equal(bits(run.u), bits([d.u_n for d in ref.diagnostics]))
    assert np.array_equal(bits(er.trace.u), bits(ref.u)), "applied forces differ"
    assert np.array_equal(bits(np.c_[er.trace.x1, er.trace.x2]), bits(ref.x))
    assert er.servo is not None and er.servo.rejected == 0 and er.servo.mode is Mode.STOPPED


def test_lockstep_over_the_virtual_fd_bus_is_bit_identical_to_sim(virtual_bus: Any) -> None:
    n = 1500
    run, er = _lockstep(virtual_bus, 0, n)
    _assert_identical(run, er, 0, n)


@pytest.mark.slow
@pytest.mark.parametrize("case", [0, 1])
def test_part_a_lockstep_over_the_virtual_fd_bus_whole_run(virtual_bus: Any, case: int) -> None:
    """Part A, both cases, all 20000 cycles, over the in-process CAN FD bus."""
    run, er = _lockstep(virtual_bus, case, SC.steps)
    _assert_identical(run, er, case, SC.steps)


def test_a_servo_fault_stops_the_controller_with_the_reason(virtual_bus: Any) -> None:
    with emulated_servo(virtual_bus, fault_at=200) as emu:
        t = virtual_bus(fd=True, extended=True)
        run = cn.run_lockstep(t, make_controller(SC), cn.ControllerParams(
            RunMode.LOCKSTEP, SC.period_s, 1000, 2_000_000_000),
            drive=controller_drive(SC.actuator, SC.period_s, 100, lockstep=True))
        t.close()
    assert run.exit_code == 1
    assert "moteus fault 33 (motor driver fault)" in run.reason, run.reason
    assert len(run.u) == 200                # no step on the faulted sample
    er: ServoRun = emu["run"]
    assert er.reason == "the controller stopped the servo and went quiet", er.reason
    assert er.servo is not None and er.servo.mode is Mode.STOPPED   # the bring-down's stop


def test_the_controller_stops_on_the_servo_watchdog(virtual_bus: Any) -> None:
    """A servo whose watchdog is shorter than the controller's pace: mode 11 -> the runner
    stops with WATCHDOG_TIMEOUT, the stop command clears the servo."""
    ch = f"mt-{id(virtual_bus)}"
    with emulated_servo(lambda **kw: virtual_bus(ch, **kw), lockstep=True, watchdog_ns=30_000_000):
        t = virtual_bus(ch, fd=True, extended=True)

        class Slow:
            """A controller step that takes 50 ms once, at cycle 20."""
            def __init__(self) -> None:
                self.inner = make_controller(SC)
                self.k = 0

            def __getattr__(self, name: str) -> Any:
                return getattr(self.inner, name)

            def step(self, *a: Any) -> Any:
                self.k += 1
                if self.k == 20:
                    time.sleep(0.05)
                return self.inner.step(*a)

        run = cn.run_lockstep(t, Slow(), cn.ControllerParams(
            RunMode.LOCKSTEP, SC.period_s, 200, 2_000_000_000),
            drive=controller_drive(SC.actuator, SC.period_s, 100, lockstep=True))
        t.close()
    assert run.exit_code == 1 and "position timeout" in run.reason, run.reason


# ------------------------------------------------------------------------------ the doc client

def doc_client_session(client: DocClient, watchdog_s: float) -> None:
    """Torque command, query, watchdog timeout, the latch, stop, re-enable (realtime servo)."""
    from moteus_doc_client import ENC1_POS, FAULT, MODE, TORQUE
    r = client.query()
    assert r is not None and r[MODE] == 0 and r[FAULT] == 0
    angle0 = r[ENC1_POS]
    assert abs(angle0 * 2 * math.pi - SC.cases[0].x0[0]) < 1e-3   # the pendulum in revolutions
    r = client.torque(0.5)
    assert r is not None and r[MODE] == 10 and r[TORQUE] == 0.5 and r[(TORQUE, "int16")] == 50
    for _ in range(20):
        client.torque(0.5, query=False)
        time.sleep(0.005)
    r = client.query()
    assert r is not None and r[MODE] == 10 and r[ENC1_POS] != angle0   # the plant integrates
    time.sleep(watchdog_s * 2 + 0.3)
    r = client.query()
    assert r is not None and r[MODE] == 11 and r[TORQUE] == 0.0      # position timeout, ramped
    r = client.torque(0.5)
    assert r is not None and r[MODE] == 11                           # latched: ignored
    r = client.stop()
    assert r is not None and r[MODE] == 0 and r[FAULT] == 0 and r[TORQUE] == 0.0
    r = client.torque(-0.25)
    assert r is not None and r[MODE] == 10 and r[TORQUE] == -0.25
    assert client.stop() is not None


def test_independent_client_on_the_virtual_bus(virtual_bus: Any) -> None:
    ch = f"doc-{id(virtual_bus)}"
    with emulated_servo(lambda **kw: virtual_bus(ch, **kw), lockstep=False,
                        watchdog_ns=200_000_000):
        with can.Bus(interface="virtual", channel=ch) as bus:
            doc_client_session(DocClient(bus), 0.2)


# ------------------------------------------------------------------------------ CLI

def test_hil_sim_actuator_moteus(capsys: Any) -> None:
    assert main(["sim", "part-a", "--actuator", "moteus", "--set", "duration_s=1", "--json"]) == 0
    out = capsys.readouterr().out
    assert '"ok": true' in out


@pytest.mark.slow
def test_probe_lists_the_servo_by_its_identification_registers(virtual_bus: Any) -> None:
    from hil.drives.moteus.probe import format_table, probe
    ch = f"probe-{id(virtual_bus)}"
    with emulated_servo(lambda **kw: virtual_bus(ch, **kw), lockstep=False):
        t = virtual_bus(ch, fd=True, extended=True)
        found = probe(t, listen_s=0.3)                 # broadcast 0x7F
        one = probe(t, [1], listen_s=0.3)
        none = probe(t, [5], listen_s=0.2)
        t.close()
    assert [i.servo_id for i in found] == [1] and one == found and none == []
    info = found[0]
    assert info.firmware == "0.1.10 (0x00010a)" and info.register_map == 5
    assert info.serial == "0048494c0000000000000001" and info.mode == "0 (STOPPED)"
    assert info.fault == "none" and info.voltage_v == 24.0
    assert "firmware" in format_table(found)[0]


def test_readme_has_the_generated_protocol_table() -> None:
    from pathlib import Path

    from hil.drives.moteus.describe import describe_moteus
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert describe_moteus() in readme, "README: re-run python -m hil.drives.moteus.describe"


def _reply_to_query(values: dict[int, float]) -> bytes:
    """The emulated servo's reply to the drive's query (what a real servo sends: the queried
    registers in the query's types, NOP-padded to a CAN FD length)."""
    drive = MoteusDrive(load_scenario("part-a", ["actuator.kind='moteus'"]).actuator, 0.001)
    (query,) = drive.begin_cycle(0)
    req = R.parse_request(query[1])
    return R.pad_fd(R.build_reply(tuple(req.reads), values))


_FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=32)


@given(pos=_FLOATS, vel=_FLOATS, torque=_FLOATS, pend=_FLOATS,
       mode=st.integers(-128, 127), fault=st.integers(-128, 127), ms=st.integers(-2**31, 2**31 - 1))
def test_the_precompiled_reply_parse_is_the_librarys(pos: float, vel: float, torque: float,
                                                    pend: float, mode: int, fault: int, ms: int) -> None:
    """hil.drives.moteus.compiled gives what moteus.protocol.parse_reply gives, register for
    register and bit for bit (NaN and infinities included), once compiled from a first reply."""
    from moteus.protocol import parse_reply

    from hil.drives.moteus.compiled import ReplyDecoder

    values = {int(Reg.MODE): mode, int(Reg.POSITION): pos, int(Reg.VELOCITY): vel,
              int(Reg.TORQUE): torque, int(Reg.FAULT): fault, int(Reg.ENCODER_1_POSITION): pend,
              int(Reg.ENCODER_1_VELOCITY): vel, int(Reg.MILLISECOND_COUNTER): ms}
    dec = ReplyDecoder()
    dec.decode(_reply_to_query({k: 0.0 for k in values}))       # compiles the framing
    data = _reply_to_query(values)
    ours, lib = dec.decode(data), parse_reply(data)
    assert dec.compiled == 1 and list(ours) == list(lib)
    assert [struct.pack("<d", float(v)) for v in ours.values()] == \
        [struct.pack("<d", float(v)) for v in lib.values()]


def test_a_reply_of_another_framing_goes_to_the_library_and_a_bad_one_raises_as_it() -> None:
    from moteus.protocol import parse_reply

    from hil.drives.moteus.compiled import ReplyDecoder

    good = _reply_to_query({int(Reg.MODE): 10, int(Reg.POSITION): 0.5})
    dec = ReplyDecoder()
    assert dec.decode(good) == parse_reply(good) and dec.fallbacks == 1
    other = bytes([0x21, int(Reg.MODE), 10]) + bytes(good[3:])  # one int8 block more in front
    assert dec.decode(other) == parse_reply(other) and dec.fallbacks == 2
    with_error = bytes([0x31, 0x05, 0x01]) + bytes(good)          # a read error: never compiled
    assert dec.decode(with_error) == parse_reply(with_error) and dec.decode(with_error) == \
        parse_reply(with_error) and dec.fallbacks == 4
    truncated = bytes(good[:5])
    with pytest.raises(Exception) as ours:
        dec.decode(truncated)
    with pytest.raises(Exception) as lib:
        parse_reply(truncated)
    assert type(ours.value) is type(lib.value)


@given(force=st.floats(-40.0, 40.0) | st.sampled_from([0.0, -0.0, 1e-30, 39.999]),
       lockstep=st.booleans())
def test_the_precompiled_position_command_is_the_librarys(force: float, lockstep: bool) -> None:
    """MoteusDrive.setpoint's frame = moteus.Controller.make_position's for the same torque
    (position NaN, velocity 0, kp = kd = 0, with the next query), byte for byte."""
    from hil.drives.moteus.drive import frame_of, query_resolution
    from hil.drives.moteus.scaling import CLIENT_ID

    act = load_scenario("part-a", ["actuator.kind='moteus'"]).actuator
    drive = MoteusDrive(act, 0.001, lockstep=lockstep)
    ((aid, data),) = drive.setpoint(force, 0)
    f = min(max(force, -act.max_force_n), act.max_force_n)
    lib = moteus.Controller(id=drive.servo_id, query_resolution=query_resolution(),
                            source_can_id=CLIENT_ID)
    want = frame_of(lib.make_position(position=math.nan, velocity=0.0,
                                      feedforward_torque=act.torque_nm(f), kp_scale=0.0,
                                      kd_scale=0.0, query=True))
    assert (aid, bytes(data)) == (want[0], bytes(want[1]))
