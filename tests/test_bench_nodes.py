"""The bench nodes' state machines without a bus: validation, counters, watchdog, safe state."""

from __future__ import annotations

import pytest

from hil.drives import ActuatorConfig, SafetyParams
from hil.drives.bench import FOREIGN_SENDER, BenchDrive, BenchEmulator, RxCheck, TxSeq
from hil.nodes.common import Supervision, default_timeout_ns
from hil.nodes.controller import ControllerNode
from hil.protocol import (
    COMMAND_ID,
    CONTROLLER_STATUS_ID,
    PLANT_STATUS_ID,
    SENSOR_ID,
    Command,
    Fault,
    Mode,
    Node,
    NodeState,
    Sensor,
    Heartbeat,
    decode,
    encode_command,
    encode_sensor,
    encode_status,
)
from hil.protocol.codec import profile2_crc
from hil.transport import RxFrame

MS = 1_000_000


def cmd(force: float, mode: Mode = Mode.RUN, cycle: int = 0, counter: int = 0) -> tuple[int, bytes]:
    r = encode_command(Command(force, mode, cycle, counter))
    return r.arbitration_id, r.data


class Commands:
    """A well-behaved controller's COMMAND stream."""

    def __init__(self) -> None:
        self.seq = TxSeq()

    def __call__(self, force: float, mode: Mode = Mode.RUN, cycle: int = 0) -> tuple[int, bytes]:
        return cmd(force, mode, cycle, self.seq.take(COMMAND_ID))


def plant(watchdog_ms: float = 5, ramp_ms: float = 10) -> BenchEmulator:
    return BenchEmulator(SafetyParams(round(watchdog_ms * MS), round(ramp_ms * MS)))


# ------------------------------------------------------------------------------- plant node

def test_first_run_command_starts_and_applies_force() -> None:
    node, c = plant(), Commands()
    assert node.state is NodeState.INIT and node.applied_force(0) == 0.0
    assert node.watchdog_deadline_ns() is None          # not armed before the first command
    got = node.on_frame(*c(12.5), now_ns=0, plant_ns=0)
    assert got is not None and got.force_n == 12.5 and got.sample == 0
    assert node.state is NodeState.RUNNING and node.applied_force(0) == 12.5
    assert node.watchdog_deadline_ns() == 5 * MS
    assert node.changed  # the state change is published at once


def test_watchdog_trips_latches_ramps_and_needs_rearm() -> None:
    node, c = plant(watchdog_ms=5, ramp_ms=10), Commands()
    node.on_frame(*c(20.0), now_ns=0, plant_ns=0)
    assert not node.check_watchdog(5 * MS - 1, 5 * MS - 1)
    assert node.check_watchdog(5 * MS, 5 * MS)
    assert (node.state, node.fault) == (NodeState.SAFE_STOP, Fault.WATCHDOG_TIMEOUT)
    assert node.watchdog_trips == 1
    # force ramps linearly from 20 N to 0 over 10 ms of plant time
    assert node.applied_force(5 * MS) == pytest.approx(20.0)
    assert node.applied_force(10 * MS) == pytest.approx(10.0)
    assert node.applied_force(15 * MS) == 0.0 and node.applied_force(99 * MS) == 0.0
    # RUN does not clear the latch; the fault stays in the status frame
    node.on_frame(*c(30.0), now_ns=6 * MS, plant_ns=6 * MS)
    assert node.state is NodeState.SAFE_STOP and node.ignored_latched == 1
    status = decode(*node.status_frame())
    assert isinstance(status, Heartbeat)
    assert (status.state, status.fault) == (NodeState.SAFE_STOP, Fault.WATCHDOG_TIMEOUT)
    assert node.watchdog_deadline_ns() is None   # already safe: not armed
    # explicit re-arm
    node.on_frame(*c(0.0, Mode.REARM), now_ns=7 * MS, plant_ns=7 * MS)
    assert (node.state, node.fault) == (NodeState.READY, Fault.NONE)
    node.on_frame(*c(3.0), now_ns=8 * MS, plant_ns=8 * MS)
    assert node.state is NodeState.RUNNING and node.applied_force(8 * MS) == 3.0


def test_zero_ramp_is_immediate_and_safe_stop_command_has_no_fault() -> None:
    node, c = plant(ramp_ms=0), Commands()
    node.on_frame(*c(5.0), now_ns=0, plant_ns=0)
    node.on_frame(*c(0.0, Mode.SAFE_STOP), now_ns=MS, plant_ns=MS)
    assert (node.state, node.fault) == (NodeState.SAFE_STOP, Fault.NONE)
    assert node.applied_force(MS) == 0.0


def test_disabled_holds_zero_force_and_keeps_watchdog_armed() -> None:
    node, c = plant(), Commands()
    node.on_frame(*c(5.0), now_ns=0, plant_ns=0)
    node.on_frame(*c(0.0, Mode.DISABLED), now_ns=MS, plant_ns=MS)
    assert node.state is NodeState.READY and node.applied_force(MS) == 0.0
    assert node.check_watchdog(6 * MS, 6 * MS)


def test_implausible_commands_are_rejected_and_counted() -> None:
    """Issue 16: a force beyond the actuator's limit, or a stop / re-arm carrying a force."""
    node, c = BenchEmulator(SafetyParams(5 * MS), max_force_n=100.0), Commands()
    assert node.on_frame(*c(100.0), now_ns=0, plant_ns=0) is not None      # at the limit: ok
    for cmd in (c(100.5), c(-1e4), c(5.0, Mode.DISABLED), c(1.0, Mode.SAFE_STOP), c(2.0, Mode.REARM)):
        assert node.on_frame(*cmd, now_ns=MS, plant_ns=MS) is None
    assert node.rx.rejects == {"IMPLAUSIBLE": 5} and node.rejected == 5
    assert node.state is NodeState.RUNNING and node.applied_force(MS) == 100.0


def test_invalid_frames_are_rejected_and_counted_by_kind() -> None:
    node, c = plant(), Commands()
    fid, good = c(1.0)
    assert node.on_frame(fid, good, 0, 0) is not None
    bad_crc = bytes([good[0] ^ 0x5A]) + good[1:]
    assert node.on_frame(fid, bad_crc, 1, 0) is None
    assert node.on_frame(fid, good, 2, 0) is None                  # replay: STALE_COUNTER
    assert node.on_frame(fid, good[:7], 3, 0) is None              # wrong length
    payload = bytearray(c(1.0)[1])
    payload[1] = (payload[1] & 0x0F) | (7 << 4)                    # mode 7: not a Mode
    payload[0] = profile2_crc(bytes(payload), 42)
    assert node.on_frame(fid, bytes(payload), 4, 0) is None
    fid2, skipped = cmd(1.0, counter=(decode(fid, good).counter + 5) & 0xF)
    assert node.on_frame(fid2, skipped, 5, 0) is None              # frames lost: SKIPPED
    sensor = encode_sensor(Sensor(0.1, 1, 0))
    assert node.on_frame(sensor.arbitration_id, sensor.data, 6, 0) is None  # someone sends as the plant
    assert node.on_frame(0x7FF, good, 7, 0) is None
    assert dict(node.rx.rejects) == {"BAD_CRC": 1, "STALE_COUNTER": 1, "BAD_LENGTH": 1,
                                     "BAD_ENUM": 1, "SKIPPED_COUNTER": 1, FOREIGN_SENDER: 1,
                                     "UNKNOWN_ID": 1}
    assert node.commands == 1 and node.last_valid_ns == 0  # rejected frames do not feed the watchdog
    assert decode(*node.status_frame()).rejected == 7  # type: ignore[union-attr]


def test_controller_status_is_kept_not_counted() -> None:
    node = plant()
    r = encode_status(Heartbeat(Node.CONTROLLER, NodeState.RUNNING, Fault.NONE, 0, 0))
    assert node.on_frame(r.arbitration_id, r.data, 0, 0) is None
    assert node.peer_status is not None and node.rx.total == 0


def test_params_are_validated() -> None:
    from hil.errors import ConfigError
    with pytest.raises(ConfigError, match="watchdog"):
        SafetyParams(0)
    with pytest.raises(ConfigError, match="ramp"):
        SafetyParams(MS, -1)


def test_default_timeouts() -> None:
    assert default_timeout_ns(MS, lockstep=False) == 5 * MS
    assert default_timeout_ns(50 * MS, lockstep=False) == 100 * MS      # capped
    assert default_timeout_ns(MS, lockstep=True) == 1000 * MS


# ------------------------------------------------------------------------------- controller node

def rx(fid: int, data: bytes, t: int) -> RxFrame:
    return RxFrame(fid, data, t, t)


def test_controller_runs_on_first_sensor_and_times_out_to_safe_stop() -> None:
    node = ControllerNode(5 * MS)
    assert node.sensor_deadline_ns() is None and not node.check_sensor_timeout(10**12)
    s = encode_sensor(Sensor(0.25, 7, 0))
    m = node.on_frame(rx(s.arbitration_id, s.data, 0))
    assert m is not None and (m.sample, m.angle_rad) == (7, 0.25)
    assert node.state is NodeState.RUNNING
    sensor, fresh = node.take_sensor()
    assert sensor is not None and sensor.sample == 7 and fresh
    assert node.take_sensor()[1] is False
    c = decode(*node.command_frames(3.0, 7)[0])
    assert isinstance(c, Command) and (c.mode, c.force_n, c.cycle) == (Mode.RUN, 3.0, 7)
    assert not node.check_sensor_timeout(5 * MS - 1)
    assert node.check_sensor_timeout(5 * MS)
    assert (node.state, node.fault) == (NodeState.SAFE_STOP, Fault.SENSOR_TIMEOUT)
    c2 = decode(*node.command_frames(3.0, 8)[0])
    assert isinstance(c2, Command) and (c2.mode, c2.force_n) == (Mode.SAFE_STOP, 0.0)
    assert c2.counter == (c.counter + 1) & 0xF
    st = decode(*node.status_frames()[0])
    assert isinstance(st, Heartbeat) and st.fault is Fault.SENSOR_TIMEOUT


def test_controller_stops_on_a_second_sender_of_its_own_frames() -> None:
    """Issue 16: a COMMAND or CONTROLLER_STATUS this node did not send means a second
    controller (or a spoofer) on the bus: counted FOREIGN_SENDER, and the node stops at once."""
    events: list[tuple[str, str, int, int]] = []
    node = ControllerNode(5 * MS, events=lambda *e: events.append(e))
    s = encode_sensor(Sensor(0.25, 7, 0))
    node.on_frame(rx(s.arbitration_id, s.data, 0))
    assert node.state is NodeState.RUNNING
    for i, fid in enumerate((COMMAND_ID, CONTROLLER_STATUS_ID)):
        data = encode_command(Command(1.0, Mode.RUN, 0, i)).data if fid == COMMAND_ID else \
            encode_status(Heartbeat(Node.CONTROLLER, NodeState.RUNNING, Fault.NONE, 0, i)).data
        assert node.on_frame(rx(fid, data, MS + i)) is None
    assert node.rejects[FOREIGN_SENDER] == 2
    assert (node.state, node.fault) == (NodeState.SAFE_STOP, Fault.BAD_FRAME_LIMIT)
    assert node.reason is not None and "another sender" in node.reason
    assert [e[0] for e in events] == ["BAD_FRAME_LIMIT"]
    c = decode(*node.command_frames(3.0, 8)[0])
    assert isinstance(c, Command) and c.mode is Mode.SAFE_STOP


def test_controller_clamps_to_the_actuator_limit_and_the_dbc_range() -> None:
    node = ControllerNode(5 * MS)
    c = decode(*node.command_frames(1e9, 0)[0])    # beyond max_force_n (5000 N by default)
    assert isinstance(c, Command) and c.force_n == ActuatorConfig().max_force_n
    assert node.clamped == {"max_force_n": 1}
    wide = ControllerNode(5 * MS, BenchDrive(ActuatorConfig(max_force_n=1e9)))
    wide.command_frames(1e9, 0)      # out of the DBC range: clamped and counted, never wrapped
    assert wide.clamped == {"force_n": 1}


def test_bad_frame_limit_counts_rejects_in_a_sliding_window() -> None:
    node = ControllerNode(5 * MS, supervision=Supervision(bad_frame_limit=3, bad_frame_window_ns=10 * MS))
    bad = bytes(8)                                  # a SENSOR with a wrong CRC
    for t in (0, 4 * MS, 8 * MS, 12 * MS, 16 * MS, 20 * MS):   # 3 per 10 ms at most: no trip
        node.on_frame(rx(SENSOR_ID, bad, t))
    assert node.reason is None and node.rejects["BAD_CRC"] == 6
    node.on_frame(rx(SENSOR_ID, bad, 21 * MS))      # 4 within 10 ms (12, 16, 20, 21)
    assert node.fault is Fault.BAD_FRAME_LIMIT and node.reason is not None
    assert "more than 3 rejected frames within 10 ms" in node.reason


def test_controller_heartbeat_timeout_and_actuator_state() -> None:
    node = ControllerNode(50 * MS, supervision=Supervision(peer_timeout_ns=20 * MS))
    s = encode_sensor(Sensor(0.0, 0, 0))
    node.on_frame(rx(s.arbitration_id, s.data, 0))           # armed at the first measurement
    st = encode_status(Heartbeat(Node.PLANT, NodeState.RUNNING, Fault.NONE, 0, 0))
    node.on_frame(rx(st.arbitration_id, st.data, 10 * MS))
    node.supervise(29 * MS)
    assert node.reason is None
    node.supervise(30 * MS)                                  # 20 ms after the last heartbeat
    assert node.fault is Fault.HEARTBEAT_TIMEOUT and node.reason == "no heartbeat from the peer for 20 ms"
    node2 = ControllerNode(50 * MS)
    node2.on_frame(rx(s.arbitration_id, s.data, 0))
    st = encode_status(Heartbeat(Node.PLANT, NodeState.SAFE_STOP, Fault.WATCHDOG_TIMEOUT, 0, 0))
    node2.on_frame(rx(st.arbitration_id, st.data, MS))
    node2.supervise(MS)
    assert node2.fault is Fault.ACTUATOR_FAULT and node2.reason is not None
    assert "SAFE_STOP (fault WATCHDOG_TIMEOUT)" in node2.reason


def test_implausible_sensor_jumps_and_gaps_are_rejected() -> None:
    drive = BenchDrive(ActuatorConfig(max_rate_rad_s=10.0, angle_tolerance_rad=0.001), 1e-3, 5)
    seq = TxSeq()

    def sensor(angle: float, sample: int) -> Any:
        return drive.on_frame(rx(SENSOR_ID, encode_sensor(Sensor(angle, sample, seq.take(SENSOR_ID))).data, 0))

    assert sensor(0.1, 100) is not None
    assert sensor(0.1 + 0.010, 101) is not None     # 10 rad/s * 1 ms + 1 mrad: at the bound
    assert sensor(0.2, 102) is None                 # a jump no pendulum makes in one period
    assert sensor(0.110 + 0.030, 104) is not None   # 3 periods after the last accepted one
    assert sensor(0.140, 110) is None               # 6 samples on: more than max_gap_samples
    assert sensor(0.140, 103) is None               # before the last one
    assert drive.rejects == {"IMPLAUSIBLE": 3}
    # after a gap too long to judge the stream goes on from the frame that ended it (not used)
    assert sensor(0.141, 111) is not None and sensor(0.142, 112) is not None
    assert sensor(0.300, 113) is None               # still judged: a jump is rejected
    assert sensor(0.143, 105) is None               # an old frame does not become the reference
    assert sensor(0.143, 114) is not None
    assert drive.rejects == {"IMPLAUSIBLE": 5}


def test_rxcheck_streams_are_independent() -> None:
    chk = RxCheck(frozenset())
    s0 = encode_sensor(Sensor(0.0, 0, 3))
    p0 = encode_status(Heartbeat(Node.PLANT, NodeState.RUNNING, Fault.NONE, 0, 3))
    assert chk.check(SENSOR_ID, s0.data) is not None
    assert chk.check(PLANT_STATUS_ID, p0.data) is not None
    assert chk.total == 0
