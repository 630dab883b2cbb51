"""The fault layer: the [[fault]] table, the bus wrapper (against a scripted transport and the
codec's own checks), and plant faults through the emulation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.clock import SimulatedClock
from hil.config import read_document, scenario_from_document
from hil.errors import ConfigError, ProtocolError
from hil.faults.bus import FaultyTransport
from hil.faults.spec import FaultKind, parse_fault
from hil.lockstep import run_case
from hil.drives.bench import RxCheck
from hil.protocol import (
    COMMAND_ID,
    PLANT_STATUS_ID,
    SENSOR_ID,
    Command,
    Fault,
    Mode,
    Node,
    NodeState,
    RejectKind,
    Sensor,
    Heartbeat,
    decode,
    encode_command,
    encode_sensor,
    encode_status,
)
from hil.transport import RxFrame, TransportStats
from plant_emulator.faults import PlantFault, PlantFaultKind, actuator_fault, gaussian, uniform

MS = 1_000_000


class Scripted:
    """A FrameTransport whose receive side replays a list and whose send side records."""

    name = "scripted"

    def __init__(self, clock: SimulatedClock, frames: list[tuple[int, bytes]] | None = None) -> None:
        self.clock = clock
        self.stats = TransportStats()
        self.inbox = list(frames or [])
        self.sent: list[tuple[int, bytes]] = []
        self.closed = False

    def send(self, arbitration_id: int, data: bytes, deadline_ns: int | None = None) -> bool:
        self.sent.append((arbitration_id, bytes(data)))
        return True

    def poll(self, rx_ns: int) -> RxFrame | None:
        if not self.inbox:
            return None
        i, d = self.inbox.pop(0)
        return RxFrame(i, d, rx_ns, rx_ns)

    def recv(self, timeout_s: float | None, now_ns: int | None = None,
             coarse: bool = False) -> RxFrame | None:
        if self.inbox:
            return self.poll(self.clock.now_ns())
        if timeout_s:
            self.clock.advance(int(timeout_s * 1e9))
        return None

    def close(self) -> None:
        self.closed = True


def sensors(n: int, start: int = 0) -> list[tuple[int, bytes]]:
    return [(SENSOR_ID, encode_sensor(Sensor(0.001 * k, k, k & 0xF)).data) for k in range(start, start + n)]


def fault(**kw: object):
    return parse_fault(kw, "fault[0]")


def drain(t: FaultyTransport) -> list[RxFrame]:
    out = []
    while (rx := t.recv(0.0)) is not None:
        out.append(rx)
    return out


def wrap(frames, *faults, lockstep=True, seed=0, clock=None):
    clock = clock or SimulatedClock()
    inner = Scripted(clock, frames)
    return FaultyTransport(inner, list(faults), lockstep=lockstep, period_ns=MS, seed=seed,
                           clock=clock), inner


# ------------------------------------------------------------------------------- the table

@pytest.mark.parametrize("entry, message", [
    ({"kind": "drop", "target": "SENSOR", "probability": 1.5}, "fault[0].probability must be in (0, 1], got 1.5"),
    ({"kind": "drop", "target": "SENSR"}, "fault[0].target must be a frame"),
    ({"kind": "delay", "target": "SENSOR"}, "fault[0].delay_ms is required for kind delay"),
    ({"kind": "drop", "target": "SENSOR", "delay_ms": 1}, "unknown key fault[0].delay_ms for kind drop"),
    ({"kind": "explode"}, "fault[0].kind must be one of"),
    ({"kind": "parameter_jump", "target": "mc", "value": 1.0}, "fault[0].target must be 'm' or 'l'"),
    ({"kind": "lost_torque", "value": 1.5}, "fault[0].value must be in [0, 1)"),
    ({"kind": "corrupt", "target": "COMMAND", "bits": 9}, "fault[0].bits must be in 1..8"),
    ({"kind": "drop", "target": "SENSOR", "start_sample": 1, "start_s": 0.1}, "not both"),
    ({"kind": "node_stop", "target": "plant"}, "needs duration_s"),
    ({"kind": "babble", "frame_id": SENSOR_ID}, "fault[0].frame_id must not be a frame"),
])
def test_bad_fault_entries_name_the_field_and_value(entry: dict, message: str) -> None:
    with pytest.raises(ConfigError) as e:
        parse_fault(entry, "fault[0]")
    assert message in str(e.value)


def test_scenario_fault_table_is_validated_before_anything_runs() -> None:
    doc = read_document("part-a")
    doc["fault"] = [{"kind": "sensor_offset", "start_sample": 10, "value": 0.01},
                    {"kind": "drop", "target": "COMMAND", "count": 0}]
    with pytest.raises(ConfigError, match=r"fault\[1\]\.count must be >= 1, got 0"):
        scenario_from_document(doc)
    doc["fault"] = doc["fault"][:1]
    assert scenario_from_document(doc).faults[0].kind is FaultKind.SENSOR_OFFSET


@pytest.mark.parametrize(("kind", "own"), [("cia402", "RPDO1"), ("odrive", "Set_Input_Torque"),
                                           ("moteus", "REPLY")])
def test_bus_faults_name_the_frames_of_the_actuators_own_protocol(kind: str, own: str) -> None:
    doc = read_document("part-a")
    doc["actuator"] = {"kind": kind}
    doc["fault"] = [{"kind": "sensor_offset", "start_sample": 10, "value": 0.01},
                    {"kind": "corrupt", "target": "SENSOR", "start_sample": 10}]
    with pytest.raises(ConfigError, match=rf"fault\[1\]\.target 'SENSOR' is not a frame of actuator.kind "
                                          rf"'{kind}' \(its frames: .*{own}"):
        scenario_from_document(doc)
    doc["fault"][1] = {"kind": "corrupt", "target": own, "start_sample": 10, "field": "crc"}
    with pytest.raises(ConfigError, match=rf"fault\[1\] \(corrupt {own}\): field crc acts on the bench "
                                          rf"protocol's E2E .* '{kind}' has none"):
        scenario_from_document(doc)
    doc["fault"][1] = {"kind": "skip_counter", "target": own, "start_sample": 10}
    with pytest.raises(ConfigError, match=r"kind skip_counter acts on the bench protocol's E2E"):
        scenario_from_document(doc)
    doc["fault"][1] = {"kind": "spoof", "target": "measurement", "start_sample": 10, "value": 1.0}
    with pytest.raises(ConfigError, match=rf"target 'measurement': a spoof on actuator.kind '{kind}' "
                                          r"forges .*setpoint only"):
        scenario_from_document(doc)
    doc["fault"][1] = {"kind": "corrupt", "target": own, "start_sample": 10}
    assert scenario_from_document(doc).faults[1].target == own
    doc["actuator"] = {"kind": "bench"}
    with pytest.raises(ConfigError, match=rf"target '{own}' is not a frame of actuator.kind 'bench'"):
        scenario_from_document(doc)


def test_run_case_refuses_bus_faults_with_a_clear_error() -> None:
    doc = read_document("part-a")
    doc["fault"] = [{"kind": "drop", "target": "SENSOR", "count": 1}]
    sc = scenario_from_document(doc)
    from hil.config import make_controller
    with pytest.raises(ConfigError, match=r"fault\[0\]\.kind drop needs a bus"):
        run_case(sc, sc.cases[0], make_controller(sc), steps=10)


# ------------------------------------------------------------------------------- the bus

def test_drop_takes_exactly_count_frames_of_the_target_and_nothing_else() -> None:
    status = (PLANT_STATUS_ID, encode_status(Heartbeat(Node.PLANT, NodeState.RUNNING, Fault.NONE, 0, 0)).data)
    frames = sensors(10)
    frames.insert(5, status)
    t, _ = wrap(frames, fault(kind="drop", target="SENSOR", start_sample=3, count=2))
    got = drain(t)
    samples = [decode(r.arbitration_id, r.data).sample for r in got if r.arbitration_id == SENSOR_ID]
    assert samples == [0, 1, 2, 5, 6, 7, 8, 9]
    assert sum(r.arbitration_id == PLANT_STATUS_ID for r in got) == 1
    assert t.summary()[0]["affected"] == 2


def test_corrupted_payload_and_crc_fail_the_crc_counter_corruption_fails_the_sequence() -> None:
    for field_ in ("payload", "crc"):
        t, _ = wrap(sensors(20), fault(kind="corrupt", target="SENSOR", field=field_, bits=3, start_sample=5, count=10))
        kinds = []
        for r in drain(t):
            try:
                decode(r.arbitration_id, r.data)
                kinds.append("ok")
            except ProtocolError as e:
                kinds.append(str(e.kind))
        assert kinds.count(RejectKind.BAD_CRC) == 10 and kinds.count("ok") == 10
    t, _ = wrap(sensors(20), fault(kind="corrupt", target="SENSOR", field="counter", start_sample=5, count=1))
    check = RxCheck(frozenset())
    accepted = [check.check(r.arbitration_id, r.data) is not None for r in drain(t)]
    assert accepted[5] is False and check.rejects.keys() <= {"STALE_COUNTER", "SKIPPED_COUNTER"}
    assert not check.rejects.get("BAD_CRC")


def test_duplicate_stale_and_skip_are_caught_by_the_counter_check_as_documented() -> None:
    cases = [(fault(kind="duplicate", target="SENSOR", start_sample=4, count=3), {"STALE_COUNTER": 3}),
             (fault(kind="stale_counter", target="SENSOR", start_sample=4, count=1),
              {"STALE_COUNTER": 1, "SKIPPED_COUNTER": 1}),
             (fault(kind="skip_counter", target="SENSOR", start_sample=4, count=1, skip=3),
              {"SKIPPED_COUNTER": 1})]
    for f, expected in cases:
        t, _ = wrap(sensors(12), f)
        check = RxCheck(frozenset())
        for r in drain(t):
            check.check(r.arbitration_id, r.data)
        assert dict(check.rejects) == expected, f.kind


def test_reorder_swaps_two_consecutive_frames_of_the_stream() -> None:
    t, _ = wrap(sensors(6), fault(kind="reorder", target="SENSOR", start_sample=2, count=1))
    assert [decode(r.arbitration_id, r.data).sample for r in drain(t)] == [0, 1, 3, 2, 4, 5]


def test_delay_in_real_time_holds_each_frame_for_its_delay() -> None:
    clock = SimulatedClock(10 * MS)
    first = (COMMAND_ID, encode_command(Command(0.0, Mode.RUN, 0, 0)).data)   # t = 0 of the run
    t, inner = wrap([first] + sensors(3), fault(kind="delay", target="SENSOR", start_s=0.0, delay_ms=2.0),
                    lockstep=False, clock=clock)
    assert t.recv(0.0).arbitration_id == COMMAND_ID
    assert t.poll(clock.now_ns()) is None         # all three read from the bus, none due yet
    got = t.recv(0.01)
    assert got is not None and got.rx_ns >= 12 * MS and got.stamp_ns == 12 * MS


def test_real_time_faults_position_a_received_frame_at_its_arrival_not_when_the_node_reads_it() -> None:
    """A node stalled past a drop's start reads the frames queued in its socket late: those that
    arrived before the start pass (positioned by their bus stamp), those after it are dropped."""
    clock = SimulatedClock(0)
    commands = [(COMMAND_ID, encode_command(Command(0.0, Mode.RUN, k, k & 0xF)).data) for k in range(10)]

    class Stamped(Scripted):          # command k arrived at 1 + k ms; the node reads them all at 20 ms
        def poll(self, rx_ns: int) -> RxFrame | None:
            if not self.inbox:
                return None
            k = 10 - len(self.inbox)
            i, d = self.inbox.pop(0)
            return RxFrame(i, d, rx_ns, (1 + k) * MS)

    t = FaultyTransport(Stamped(clock, commands), [fault(kind="drop", target="COMMAND", start_s=0.0055,
                                                         duration_s=1.0)],
                        lockstep=False, period_ns=MS, seed=0, clock=clock)
    clock.advance(20 * MS)
    got = drain(t)
    assert [decode(f.arbitration_id, f.data).cycle for f in got] == [0, 1, 2, 3, 4, 5]
    assert [f.stamp_ns for f in got] == [(1 + k) * MS for k in range(6)]


def test_random_drops_are_reproducible_and_independent_of_other_traffic() -> None:
    status = (PLANT_STATUS_ID, encode_status(Heartbeat(Node.PLANT, NodeState.RUNNING, Fault.NONE, 0, 0)).data)
    f = fault(kind="drop", target="SENSOR", start_sample=0, probability=0.3)
    a, _ = wrap(sensors(200), f, seed=7)
    noisy = sensors(200)
    for i in range(0, 400, 7):
        noisy.insert(i, status)
    b, _ = wrap(noisy, f, seed=7)
    c, _ = wrap(sensors(200), f, seed=8)
    kept = [[decode(r.arbitration_id, r.data).sample for r in drain(t) if r.arbitration_id == SENSOR_ID]
            for t in (a, b, c)]
    assert kept[0] == kept[1] and kept[0] != kept[2]
    assert 100 < len(kept[0]) < 180        # about 70 % kept


def test_spoof_goes_on_the_bus_and_arrives_first_with_the_right_counter() -> None:
    real = encode_command(Command(1.0, Mode.RUN, 7, 7 & 0xF)).data
    sens = sensors(8)
    t, inner = wrap(sens[:7] + [(COMMAND_ID, real)], fault(kind="spoof", target="COMMAND", start_sample=7, count=1, value=40.0))
    got = drain(t)
    cmds = [decode(r.arbitration_id, r.data) for r in got if r.arbitration_id == COMMAND_ID]
    assert [c.force_n for c in cmds] == [40.0, 1.0] and cmds[0].counter == cmds[1].counter
    assert [(i, decode(i, d).force_n) for i, d in inner.sent] == [(COMMAND_ID, 40.0)]


def test_babble_floods_an_unknown_id_each_sample_of_its_window() -> None:
    t, inner = wrap(sensors(10), fault(kind="babble", start_sample=2, duration_samples=3, frames_per_sample=4))
    got = drain(t)
    assert sum(r.arbitration_id == 0 for r in got) == 12 and len(inner.sent) == 12
    assert t.summary()[0]["affected"] == 12


# ------------------------------------------------------------------------------- the plant

def test_plant_fault_functions() -> None:
    f = lambda kind, v=0.0: PlantFault(kind, 0, None, v)  # noqa: E731
    assert actuator_fault(f(PlantFaultKind.ACTUATOR_SATURATION, 5.0), -9.0) == -5.0
    assert actuator_fault(f(PlantFaultKind.DEAD_BAND, 2.0), 1.5) == 0.0
    assert actuator_fault(f(PlantFaultKind.DEAD_BAND, 2.0), -3.0) == -1.0
    assert actuator_fault(f(PlantFaultKind.LOST_TORQUE, 0.25), 8.0) == 2.0
    assert actuator_fault(f(PlantFaultKind.SIGN_FLIP), 3.0) == -3.0
    assert uniform(1, 2, 3) == uniform(1, 2, 3) != uniform(1, 2, 4)
    g = np.array([gaussian(5, k) for k in range(20000)])
    assert abs(g.mean()) < 0.03 and abs(g.std() - 1.0) < 0.03


def _scenario(faults: list[dict]):
    doc = read_document("part-a")
    doc["duration_s"] = 0.6
    doc["fault"] = faults
    return scenario_from_document(doc)


def test_run_case_honours_sensor_and_actuator_faults_sample_by_sample() -> None:
    from hil.config import make_controller
    base = _scenario([])
    ref = run_case(base, base.cases[0], make_controller(base))
    sc = _scenario([{"kind": "sensor_offset", "start_sample": 100, "value": 0.01},
                    {"kind": "actuator_saturation", "start_sample": 200, "duration_samples": 50, "value": 0.1}])
    events: list[tuple[str, int]] = []
    r = run_case(sc, sc.cases[0], make_controller(sc), on_event=lambda k, m, c: events.append((k, c)))
    assert np.array_equal(r.y[:100], ref.y[:100])
    assert r.y[100] == pytest.approx(ref.y[100] + 0.01, abs=1e-7)
    from hil.protocol import quantise_force
    cmd = np.array([quantise_force(d.u_n) for d in r.diagnostics])
    assert np.all(np.abs(r.u[200:250]) <= 0.1) and np.any(np.abs(cmd[200:250]) > 0.1)
    assert np.array_equal(r.u[250:], cmd[250:]) and np.array_equal(r.u[:200], cmd[:200])
    assert events == [("FAULT_START", 100), ("FAULT_START", 200), ("FAULT_END", 250)]
    again = run_case(sc, sc.cases[0], make_controller(sc))
    assert np.array_equal(again.u, r.u)     # deterministic


def test_stuck_noise_and_parameter_jump() -> None:
    from hil.config import make_controller
    sc = _scenario([{"kind": "sensor_stuck", "start_sample": 50, "duration_samples": 20},
                    {"kind": "sensor_noise", "start_sample": 300, "duration_samples": 10, "value": 0.01},
                    {"kind": "parameter_jump", "target": "m", "start_sample": 400, "value": 0.4}])
    r = run_case(sc, sc.cases[0], make_controller(sc))
    assert np.all(r.y[50:70] == r.y[49]) and r.y[70] != r.y[49]
    base = _scenario([{"kind": "sensor_stuck", "start_sample": 50, "duration_samples": 20}])
    b = run_case(base, base.cases[0], make_controller(base))
    assert np.array_equal(b.y[:300], r.y[:300]) and np.max(np.abs(b.y[300:310] - r.y[300:310])) > 1e-3
    assert np.array_equal(b.x[:301], r.x[:301]) and not np.array_equal(b.x[301:], r.x[301:])
    jump = _scenario([{"kind": "parameter_jump", "target": "m", "start_sample": 400, "value": 0.4}])
    j = run_case(jump, jump.cases[0], make_controller(jump))
    nominal = _scenario([])
    n = run_case(nominal, nominal.cases[0], make_controller(nominal))
    assert np.array_equal(j.x[:401], n.x[:401]) and not np.array_equal(j.x[401], n.x[401])
    assert math.isfinite(r.metrics.max_abs_u)
