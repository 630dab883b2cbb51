"""Codec tests: round trips, fuzzing, E2E, counters, clamping, quantisation, cantools agreement."""

from __future__ import annotations

import dataclasses
import math
import struct
from typing import cast

import cantools
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from cantools.database.can import Database
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.errors import ConfigError, HilError, ProtocolError
from hil.protocol import (
    COMMAND_ID,
    CONTROLLER_STATUS_ID,
    DATA_IDS,
    DBC_PATH,
    FRAME_IDS,
    PLANT_STATUS_ID,
    PLANT_TRUTH_ID,
    SENSOR_ID,
    Command,
    CounterCheck,
    Fault,
    Frame,
    Mode,
    Node,
    NodeState,
    RejectKind,
    Sensor,
    Heartbeat,
    Truth,
    decode,
    describe_protocol,
    encode,
    encode_command,
    encode_sensor,
    encode_status,
    encode_truth,
    next_counter,
    quantise_angle,
    quantise_force,
)
from hil.protocol import codec

DB = cast(Database, cantools.database.load_file(str(DBC_PATH)))  # an independent load


def _range(message: str, signal: str) -> tuple[float, float]:
    sig = DB.get_message_by_name(message).get_signal_by_name(signal)
    assert sig.minimum is not None and sig.maximum is not None
    return float(sig.minimum), float(sig.maximum)


ANGLE_LO, ANGLE_HI = _range("SENSOR", "angle_rad")
FORCE_LO, FORCE_HI = _range("COMMAND", "force_n")
X1_LO, X1_HI = _range("PLANT_TRUTH", "x1_rad")
X2_LO, X2_HI = _range("PLANT_TRUTH", "x2_rad_s")


def bits(x: float) -> bytes:
    return struct.pack("<d", x)


def seal(arbitration_id: int, payload: bytes) -> bytes:
    """Put a correct E2E CRC on any 8-byte payload (computed by cantools' own helper)."""
    crc = compute_profile2_crc(payload, DATA_IDS[arbitration_id])
    assert crc is not None
    return bytes([crc]) + payload[1:]


# ---------------------------------------------------------------------------------- strategies

counters = st.integers(0, 15)
u16 = st.integers(0, 0xFFFF)
finite = st.floats(allow_nan=False, allow_infinity=False)


def in_range(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(min_value=lo, max_value=hi, allow_nan=False)


sensors_in = st.builds(Sensor, in_range(ANGLE_LO, ANGLE_HI), u16, counters)
commands_in = st.builds(Command, in_range(FORCE_LO, FORCE_HI), st.sampled_from(Mode), u16, counters)
statuses_in = st.builds(Heartbeat, st.sampled_from(Node), st.sampled_from(NodeState),
                        st.sampled_from(Fault), u16, counters)
truths_in = st.builds(Truth, in_range(X1_LO, X1_HI), in_range(X2_LO, X2_HI), counters)
frames_in = st.one_of(sensors_in, commands_in, statuses_in, truths_in)

sensors_any = st.builds(Sensor, finite, u16, counters)
commands_any = st.builds(Command, finite, st.sampled_from(Mode), u16, counters)
statuses_any = st.builds(Heartbeat, st.sampled_from(Node), st.sampled_from(NodeState),
                         st.sampled_from(Fault), st.integers(0, 10**12), counters)
truths_any = st.builds(Truth, finite, finite, counters)
frames_any = st.one_of(sensors_any, commands_any, statuses_any, truths_any)

known_ids = st.sampled_from(sorted(FRAME_IDS))


# ---------------------------------------------------------------------------------- the DBC

def test_dbc_is_the_source_of_ids_and_data_ids() -> None:
    by_name = {m.name: m for m in DB.messages}
    assert SENSOR_ID == by_name["SENSOR"].frame_id == 0x100
    assert COMMAND_ID == by_name["COMMAND"].frame_id == 0x101
    assert PLANT_STATUS_ID == by_name["PLANT_STATUS"].frame_id == 0x110
    assert CONTROLLER_STATUS_ID == by_name["CONTROLLER_STATUS"].frame_id == 0x111
    assert PLANT_TRUTH_ID == by_name["PLANT_TRUTH"].frame_id == 0x120
    for m in DB.messages:
        assert m.dbc is not None
        assert DATA_IDS[m.frame_id] == m.dbc.attributes["E2EDataID"].value
        assert not m.is_extended_frame and m.length == 8
    assert len(set(DATA_IDS.values())) == len(DATA_IDS)


def test_a_dbc_without_data_id_is_refused() -> None:
    text = DBC_PATH.read_text()
    broken = "\n".join(line for line in text.splitlines()
                       if not line.startswith('BA_ "E2EDataID" BO_ 256'))
    db = cast(Database, cantools.database.load_string(broken, database_format="dbc"))
    with pytest.raises(ConfigError, match="E2EDataID"):
        codec._Layout(db.get_message_by_name("SENSOR"), ("angle_rad", "sample"))


def test_a_dbc_with_moved_counter_is_refused() -> None:
    text = DBC_PATH.read_text().replace(" SG_ counter : 8|4@1+", " SG_ counter : 4|4@1+", 1)
    text = text.replace(" SG_ crc : 0|8@1+", " SG_ crc : 0|4@1+", 1)
    db = cast(Database, cantools.database.load_string(text, database_format="dbc"))
    with pytest.raises(ConfigError, match="E2E layout"):
        codec._Layout(db.get_message_by_name("SENSOR"), ("angle_rad", "sample"))


def test_errors_tree() -> None:
    assert issubclass(ProtocolError, HilError)
    err = ProtocolError(RejectKind.BAD_CRC, "x")
    assert err.kind is RejectKind.BAD_CRC


# ---------------------------------------------------------------------------------- round trip

# Floats on the wire grid, written as raw * scale: decode returns raw * scale + offset (the
# same expression as cantools), which is not always the double nearest to the decimal.
EXAMPLES = [
    Sensor(5235987 * 1e-07, 1234, 5),
    Sensor(-30000000 * 1e-07, 0, 0),
    Sensor(0.0, 0xFFFF, 15),
    Command(-123456 * 0.0001, Mode.RUN, 1234, 7),
    Command(0.0, Mode.DISABLED, 0, 0),
    Command(500000 * 0.0001, Mode.SAFE_STOP, 65535, 15),
    Command(-10000 * 0.0001, Mode.REARM, 3, 1),
    Heartbeat(Node.PLANT, NodeState.RUNNING, Fault.NONE, 3, 2),
    Heartbeat(Node.CONTROLLER, NodeState.FAULT, Fault.NUMERICAL, 65535, 9),
    Heartbeat(Node.PLANT, NodeState.SAFE_STOP, Fault.WATCHDOG_TIMEOUT, 0, 0),
    Truth(523599 * 1e-06, -125000 * 1e-05, 3),
    Truth(-8000000 * 1e-06, 8000000 * 1e-05, 15),
]


@pytest.mark.parametrize("frame", EXAMPLES, ids=repr)
def test_round_trip_examples(frame: Frame) -> None:
    fid, data, clamped = encode(frame)
    assert clamped == ()
    assert isinstance(data, bytes) and len(data) == 8
    back = decode(fid, data)
    assert back == frame
    assert dataclasses.replace(back) == back  # the unchecked constructor built a valid frame


def test_status_node_follows_the_id() -> None:
    p = encode_status(Heartbeat(Node.PLANT, NodeState.READY, Fault.NONE, 0, 0))
    c = encode_status(Heartbeat(Node.CONTROLLER, NodeState.READY, Fault.NONE, 0, 0))
    assert (p.arbitration_id, c.arbitration_id) == (PLANT_STATUS_ID, CONTROLLER_STATUS_ID)
    assert decode(*p[:2]).node is Node.PLANT  # type: ignore[union-attr]
    assert decode(*c[:2]).node is Node.CONTROLLER  # type: ignore[union-attr]
    assert p.data != c.data  # distinct data ids -> distinct CRCs for the same content


@settings(max_examples=400)
@given(frames_any)
def test_round_trip_is_exact_for_ints_and_quantises_floats(frame: Frame) -> None:
    res = encode(frame)
    back = decode(res.arbitration_id, res.data)
    assert type(back) is type(frame)
    assert back.counter == frame.counter
    # Encoding the decoded frame gives the same bytes: decode(encode(.)) is a projection.
    again = encode(back)
    assert again.data == res.data and again.clamped == ()
    assert decode(again.arbitration_id, again.data) == back
    if isinstance(frame, Sensor):
        assert isinstance(back, Sensor)
        assert back.sample == frame.sample
        assert bits(back.angle_rad) == bits(quantise_angle(frame.angle_rad))
        if ANGLE_LO <= frame.angle_rad <= ANGLE_HI:
            assert abs(back.angle_rad - frame.angle_rad) <= 0.5e-7 * (1 + 1e-9)
    elif isinstance(frame, Command):
        assert isinstance(back, Command)
        assert (back.mode, back.cycle) == (frame.mode, frame.cycle)
        assert bits(back.force_n) == bits(quantise_force(frame.force_n))
    elif isinstance(frame, Heartbeat):
        assert isinstance(back, Heartbeat)
        assert (back.node, back.state, back.fault) == (frame.node, frame.state, frame.fault)
        assert back.rejected == min(frame.rejected, 0xFFFF)
    else:
        assert isinstance(back, Truth)
        for x, y, lo, hi, lsb in ((frame.x1_rad, back.x1_rad, X1_LO, X1_HI, 1e-6),
                                  (frame.x2_rad_s, back.x2_rad_s, X2_LO, X2_HI, 1e-5)):
            assert abs(y - min(max(x, lo), hi)) <= 0.5 * lsb * (1 + 1e-9)


# ---------------------------------------------------------------------------------- fuzzing

@settings(max_examples=3000)
@given(st.one_of(known_ids, st.integers(-2, 0x800), st.integers(-2**70, 2**70)),
       st.binary(min_size=0, max_size=12))
@pytest.mark.slow
def test_fuzz_decode_raises_only_protocol_error(arbitration_id: int, data: bytes) -> None:
    try:
        frame = decode(arbitration_id, data)
    except ProtocolError as exc:
        assert isinstance(exc.kind, RejectKind)
    else:
        assert arbitration_id in FRAME_IDS and len(data) == 8
        assert dataclasses.replace(frame) == frame


@settings(max_examples=3000)
@given(known_ids, st.binary(min_size=8, max_size=8))
def test_fuzz_sealed_payloads_decode_or_bad_enum_and_agree_with_cantools(
        arbitration_id: int, payload: bytes) -> None:
    data = seal(arbitration_id, payload)
    try:
        frame = decode(arbitration_id, data)
    except ProtocolError as exc:
        assert exc.kind is RejectKind.BAD_ENUM
        with pytest.raises(ProtocolError) as ref:
            codec.decode_with_cantools(arbitration_id, data)
        assert ref.value.kind is RejectKind.BAD_ENUM
    else:
        assert frame == codec.decode_with_cantools(arbitration_id, data)
        assert dataclasses.replace(frame) == frame
        # Reserved bits are ignored on receive, sent as 0: re-encoding may differ only there.
        again = encode(frame).data
        assert decode(arbitration_id, again) == frame


@pytest.mark.parametrize("data", [None, "abcdefgh", 12345678, [1, 2, 3, 4, 5, 6, 7, 999],
                                  object(), b"", bytearray(9)])
@pytest.mark.parametrize("arbitration_id", [SENSOR_ID, COMMAND_ID, None, "0x100", [256], 1.5, -1])
def test_decode_odd_types_raise_protocol_error(arbitration_id: object, data: object) -> None:
    with pytest.raises(ProtocolError):
        decode(arbitration_id, data)  # type: ignore[arg-type]


def test_decode_accepts_bytearray_and_memoryview() -> None:
    res = encode_sensor(Sensor(0.25, 9, 3))
    assert decode(SENSOR_ID, bytearray(res.data)) == decode(SENSOR_ID, memoryview(res.data))


# ---------------------------------------------------------------------------------- rejects

@given(frames_in, st.integers(0, 63))
def test_any_single_bit_flip_is_bad_crc(frame: Frame, bit: int) -> None:
    fid, data, _ = encode(frame)
    bad = bytearray(data)
    bad[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(ProtocolError) as exc:
        decode(fid, bytes(bad))
    assert exc.value.kind is RejectKind.BAD_CRC


@given(frames_in, known_ids)
def test_frame_under_another_id_is_bad_crc(frame: Frame, other: int) -> None:
    fid, data, _ = encode(frame)
    if other == fid:
        return
    with pytest.raises(ProtocolError) as exc:
        decode(other, data)
    assert exc.value.kind is RejectKind.BAD_CRC


def test_corrupted_crc_byte() -> None:
    fid, data, _ = encode_command(Command(1.0, Mode.RUN, 1, 1))
    with pytest.raises(ProtocolError) as exc:
        decode(fid, bytes([data[0] ^ 0xFF]) + data[1:])
    assert exc.value.kind is RejectKind.BAD_CRC


@pytest.mark.parametrize("n", [0, 1, 7, 9, 12])
def test_bad_length(n: int) -> None:
    data = encode_sensor(Sensor(0.1, 1, 1)).data
    with pytest.raises(ProtocolError) as exc:
        decode(SENSOR_ID, (data * 2)[:n])
    assert exc.value.kind is RejectKind.BAD_LENGTH


@pytest.mark.parametrize("arbitration_id", [0, 0x0FF, 0x102, 0x7FF, 0x100 | 0x1000_0000])
def test_unknown_id(arbitration_id: int) -> None:
    data = encode_sensor(Sensor(0.1, 1, 1)).data
    with pytest.raises(ProtocolError) as exc:
        decode(arbitration_id, data)
    assert exc.value.kind is RejectKind.UNKNOWN_ID


@pytest.mark.parametrize("mode", range(4, 16))
def test_bad_mode(mode: int) -> None:
    good = encode_command(Command(1.0, Mode.RUN, 1, 1)).data
    payload = bytes([0, (good[1] & 0x0F) | (mode << 4)]) + good[2:]
    with pytest.raises(ProtocolError) as exc:
        decode(COMMAND_ID, seal(COMMAND_ID, payload))
    assert exc.value.kind is RejectKind.BAD_ENUM


@pytest.mark.parametrize(("state", "fault"), [(5, 0), (15, 0), (0, 11), (2, 255)])
def test_bad_state_or_fault(state: int, fault: int) -> None:
    for fid in (PLANT_STATUS_ID, CONTROLLER_STATUS_ID):
        payload = bytes([0, 3 | (state << 4), fault, 0, 0, 0, 0, 0])
        with pytest.raises(ProtocolError) as exc:
            decode(fid, seal(fid, payload))
        assert exc.value.kind is RejectKind.BAD_ENUM


# ---------------------------------------------------------------------------------- clamping

@pytest.mark.parametrize(("value", "expected"), [
    (1e9, ANGLE_HI), (-1e9, ANGLE_LO), (1e308, ANGLE_HI), (-1e308, ANGLE_LO),
    (ANGLE_HI + 1e-7, ANGLE_HI), (ANGLE_LO - 1e-7, ANGLE_LO),
])
def test_out_of_range_angle_is_clamped_and_reported(value: float, expected: float) -> None:
    res = encode_sensor(Sensor(value, 0, 0))
    assert res.clamped == ("angle_rad",)
    assert decode(*res[:2]).angle_rad == expected  # type: ignore[union-attr]


def test_out_of_range_force_is_clamped_and_reported_never_wrapped() -> None:
    hi = encode_command(Command(1e7, Mode.RUN, 0, 0))
    lo = encode_command(Command(-1e7, Mode.RUN, 0, 0))
    assert hi.clamped == lo.clamped == ("force_n",)
    assert decode(*hi[:2]).force_n == FORCE_HI  # type: ignore[union-attr]
    assert decode(*lo[:2]).force_n == FORCE_LO  # type: ignore[union-attr]
    ok = encode_command(Command(FORCE_HI, Mode.RUN, 0, 0))
    assert ok.clamped == () and decode(*ok[:2]).force_n == FORCE_HI  # type: ignore[union-attr]


def test_truth_clamps_each_signal() -> None:
    assert encode_truth(Truth(100.0, 0.0, 0)).clamped == ("x1_rad",)
    assert encode_truth(Truth(0.0, -1000.0, 0)).clamped == ("x2_rad_s",)
    res = encode_truth(Truth(-100.0, 1000.0, 0))
    assert res.clamped == ("x1_rad", "x2_rad_s")
    back = decode(*res[:2])
    assert (back.x1_rad, back.x2_rad_s) == (X1_LO, X2_HI)  # type: ignore[union-attr]


def test_rejected_count_saturates_and_reports() -> None:
    res = encode_status(Heartbeat(Node.PLANT, NodeState.RUNNING, Fault.NONE, 70_000, 0))
    assert res.clamped == ("rejected",)
    assert decode(*res[:2]).rejected == 0xFFFF  # type: ignore[union-attr]
    assert encode_status(Heartbeat(Node.PLANT, NodeState.RUNNING, Fault.NONE, 0xFFFF, 0)).clamped == ()


@given(frames_in)
def test_in_range_values_are_not_reported(frame: Frame) -> None:
    assert encode(frame).clamped == ()


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_refused_at_construction(bad: float) -> None:
    with pytest.raises(ValueError, match="angle_rad"):
        Sensor(bad, 0, 0)
    with pytest.raises(ValueError, match="force_n"):
        Command(bad, Mode.RUN, 0, 0)
    with pytest.raises(ValueError, match="x2_rad_s"):
        Truth(0.0, bad, 0)
    with pytest.raises(ValueError):
        quantise_angle(bad)
    with pytest.raises(ValueError):
        quantise_force(bad)


@pytest.mark.parametrize(("make", "field"), [
    (lambda: Sensor(0.0, 65536, 0), "sample"),
    (lambda: Sensor(0.0, -1, 0), "sample"),
    (lambda: Sensor(0.0, 0, 16), "counter"),
    (lambda: Command(0.0, 1, 0, 0), "mode"),  # type: ignore[arg-type]
    (lambda: Command(0.0, Mode.RUN, 70000, 0), "cycle"),
    (lambda: Heartbeat(Node.PLANT, NodeState.INIT, Fault.NONE, -1, 0), "rejected"),
    (lambda: Heartbeat(Node.PLANT, 1, Fault.NONE, 0, 0), "state"),  # type: ignore[arg-type]
    (lambda: Heartbeat(Node.PLANT, NodeState.INIT, 0, 0, 0), "fault"),  # type: ignore[arg-type]
    (lambda: Heartbeat(0, NodeState.INIT, Fault.NONE, 0, 0), "node"),  # type: ignore[arg-type]
])
def test_validation_names_the_field(make: object, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        make()  # type: ignore[operator]


# ---------------------------------------------------------------------------------- quantisation

@settings(max_examples=1000)
@given(st.one_of(finite, in_range(ANGLE_LO * 1.01, ANGLE_HI * 1.01), st.integers(-300, 300)))
def test_quantise_angle_equals_wire_bit_for_bit(x: float) -> None:
    wire = decode(*encode_sensor(Sensor(x, 0, 0))[:2]).angle_rad  # type: ignore[union-attr]
    q = quantise_angle(x)
    assert bits(q) == bits(wire)
    assert bits(quantise_angle(q)) == bits(q)  # idempotent
    assert ANGLE_LO <= q <= ANGLE_HI


@settings(max_examples=1000)
@given(st.one_of(finite, in_range(FORCE_LO * 1.01, FORCE_HI * 1.01), st.integers(-10**6, 10**6)))
def test_quantise_force_equals_wire_bit_for_bit(x: float) -> None:
    res = encode_command(Command(x, Mode.RUN, 0, 0))
    wire = decode(*res[:2]).force_n  # type: ignore[union-attr]
    q = quantise_force(x)
    assert bits(q) == bits(wire)
    assert bits(quantise_force(q)) == bits(q)
    assert FORCE_LO <= q <= FORCE_HI


def test_quantise_is_monotone_on_a_grid() -> None:
    xs = [i * 0.37e-7 for i in range(-2000, 2000)]
    qs = [quantise_angle(x) for x in xs]
    assert qs == sorted(qs)


# ---------------------------------------------------------------------------------- cantools

@pytest.mark.slow
@settings(max_examples=1000)
@given(frames_in)
def test_fast_path_agrees_with_cantools_bit_for_bit(frame: Frame) -> None:
    fid, data, _ = encode(frame)
    assert data == codec.encode_with_cantools(frame)
    fast, ref = decode(fid, data), codec.decode_with_cantools(fid, data)
    assert fast == ref
    for f in dataclasses.fields(fast):
        a, b = getattr(fast, f.name), getattr(ref, f.name)
        if isinstance(a, float):
            assert bits(a) == bits(b)


@settings(max_examples=1000)
@given(st.binary(min_size=2, max_size=8), st.integers(0, 255))
def test_table_crc_equals_cantools_profile2(payload: bytes, data_id: int) -> None:
    assert codec.profile2_crc(payload, data_id) == compute_profile2_crc(payload, data_id)
    if len(payload) == 8:
        assert codec._crc8(payload, data_id) == compute_profile2_crc(payload, data_id)


def test_layout_matches_cantools_signal_by_signal() -> None:
    """Each compiled field extracts the same raw value as cantools for a random payload."""
    import random
    rng = random.Random(1)
    for lay in codec._LAYOUTS:
        for _ in range(200):
            data = bytes(rng.randrange(256) for _ in range(8))
            ref = cast(dict[str, int], lay.message.decode(data, decode_choices=False,
                                                          scaling=False))
            v = int.from_bytes(data, "little")
            for name, f in lay.fields.items():
                assert f.raw(v) == ref[name]


# ---------------------------------------------------------------------------------- counters

def test_counter_sequence_accepts_next_and_wraps() -> None:
    chk = CounterCheck()
    c = 13
    for _ in range(40):
        chk, kind = chk.check(SENSOR_ID, c)
        assert kind is None
        c = next_counter(c)


def test_replayed_counter_is_stale_and_state_unchanged() -> None:
    chk, _ = CounterCheck().check(COMMAND_ID, 4)
    chk, _ = chk.check(COMMAND_ID, 5)
    again, kind = chk.check(COMMAND_ID, 5)
    assert kind is RejectKind.STALE_COUNTER and again == chk
    older, kind = chk.check(COMMAND_ID, 3)
    assert kind is RejectKind.STALE_COUNTER and older == chk
    nxt, kind = chk.check(COMMAND_ID, 6)
    assert kind is None


def test_skipped_counter_is_flagged_then_resynchronises() -> None:
    chk, _ = CounterCheck().check(SENSOR_ID, 14)
    chk2, kind = chk.check(SENSOR_ID, 1)  # 15 and 0 were lost
    assert kind is RejectKind.SKIPPED_COUNTER
    chk3, kind = chk2.check(SENSOR_ID, 2)
    assert kind is None
    # The old state is untouched (immutable): it still expects 15.
    assert chk.check(SENSOR_ID, 15)[1] is None


def test_streams_are_independent_and_forget_resyncs() -> None:
    chk = CounterCheck()
    chk, _ = chk.check(SENSOR_ID, 0)
    chk, _ = chk.check(PLANT_STATUS_ID, 9)
    chk, kind = chk.check(SENSOR_ID, 1)
    assert kind is None
    assert chk.check(PLANT_STATUS_ID, 9)[1] is RejectKind.STALE_COUNTER
    assert chk.forget(PLANT_STATUS_ID).check(PLANT_STATUS_ID, 9)[1] is None
    with pytest.raises(ValueError):
        chk.check(SENSOR_ID, 16)


@given(st.integers(0, 15), st.lists(st.integers(0, 15), max_size=60))
def test_counter_check_matches_the_documented_policy(first: int, seq: list[int]) -> None:
    chk, kind = CounterCheck().check("k", first)
    assert kind is None
    last = first
    for c in seq:
        new, kind = chk.check("k", c)
        d = (c - last) % 16
        if d == 1:
            assert kind is None
            last = c
        elif d == 0 or d >= 9:
            assert kind is RejectKind.STALE_COUNTER and new == chk
        else:
            assert kind is RejectKind.SKIPPED_COUNTER
            last = c
        chk = new


# ---------------------------------------------------------------------------------- docs

def test_describe_protocol_lists_every_frame_and_signal() -> None:
    text = describe_protocol()
    lines = [ln for ln in text.splitlines() if ln.startswith("| ") and not ln.startswith("| Frame")]
    n_signals = sum(len(m.signals) for m in DB.messages)
    assert len(lines) == n_signals
    for m in DB.messages:
        assert f"0x{m.frame_id:03X}" in text
        for s in m.signals:
            assert [ln for ln in lines if f"| {m.name} |" in ln and f"`{s.name}`" in ln]
    assert "1e-07" in text and "214.7483647" in text and "PLANT → CONTROLLER" in text
