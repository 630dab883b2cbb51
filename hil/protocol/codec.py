"""Pure CAN codec for the hil bench: bytes <-> frozen dataclasses, compiled from ``bench.dbc``.

Everything here is pure: no I/O after import, no clock, no global mutable state. At import the
DBC is loaded once with cantools and every signal's bit layout, scaling and range is compiled
into shift/mask constants bound in per-message closures; ``encode_*``/``decode`` then work on
one 64-bit integer per frame (``int.from_bytes``): about 1 us per frame each way, against
about 5 us (encode) / 1.4 us (decode) for cantools alone and 8-12 us with its E2E helpers
(``bench/bench_codec.py``). The DBC
stays the single source of truth: frame ids, bit positions, scaling, ranges, enum tables,
E2E data ids (message attribute ``E2EDataID``) and nominal rates (``GenMsgCycleTime``) are all
read from it, and the import fails with ``ConfigError`` if the DBC and this module disagree.
``encode_with_cantools`` / ``decode_with_cantools`` are the slow reference path (cantools
codec plus ``cantools.autosar.end_to_end`` helpers) that the tests compare bit for bit.

E2E (AUTOSAR profile 2 style): byte 0 is CRC-8/AUTOSAR (poly 0x2F, init 0xFF, xor-out 0xFF)
over bytes 1..7 followed by the message's data id; the low nibble of byte 1 is a 4-bit rolling
counter. This equals profile 2 with a DataIDList whose 16 entries are all the same id, which
is how ``cantools.autosar.end_to_end.apply_profile2_crc(payload, data_id: int)`` computes it.
The CRC is table-driven here (the crccheck-based helper costs ~5 us per call).

Reserved bits are sent as 0 and ignored on receive (the CRC covers them).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from pathlib import Path
from types import MappingProxyType
from typing import Any, Final, NamedTuple, TypeAlias, TypeVar, cast

import cantools
from cantools.autosar.end_to_end import apply_profile2_crc, check_profile2_crc
from cantools.database.can import Database, Message

from hil.errors import ConfigError, ProtocolError

DBC_PATH: Final[Path] = Path(__file__).with_name("bench.dbc")

PAYLOAD_LENGTH: Final[int] = 8
COUNTER_MODULUS: Final[int] = 16


# --------------------------------------------------------------------------------------------
# Enums (values are checked against the DBC's VAL_ tables at import)


class Mode(IntEnum):
    """COMMAND.mode: what the controller asks the plant to do."""

    DISABLED = 0
    RUN = 1
    SAFE_STOP = 2
    REARM = 3


class NodeState(IntEnum):
    """*_STATUS.state: the sending node's state machine."""

    INIT = 0
    READY = 1
    RUNNING = 2
    SAFE_STOP = 3
    FAULT = 4


class Fault(IntEnum):
    """*_STATUS.fault: why a node left RUNNING (latched; NONE while healthy)."""

    NONE = 0
    WATCHDOG_TIMEOUT = 1  # plant: no valid COMMAND within its watchdog time
    SENSOR_TIMEOUT = 2  # controller: no valid SENSOR within its timeout
    HEARTBEAT_TIMEOUT = 3  # either: the peer's *_STATUS stopped arriving
    BAD_FRAME_LIMIT = 4  # either: too many rejected frames (see RejectKind)
    NUMERICAL = 5  # controller: non-finite or diverging internal state
    OUT_OF_RANGE = 6  # plant: angle/force envelope exceeded
    ACTUATOR_FAULT = 7  # controller: the actuator reported a safe state or a fault
    OPERATOR_STOP = 8  # either: a human asked for it
    INTERNAL = 9  # either: anything else (a bug)
    OVERRUN = 10  # controller: the real-time loop skipped more slots than its limit


class Node(IntEnum):
    """Sender of a Heartbeat frame; chooses PLANT_STATUS or CONTROLLER_STATUS."""

    PLANT = 0
    CONTROLLER = 1


class RejectKind(StrEnum):
    """Why a frame (or a value) was refused; the ``kind`` of every ProtocolError raised here."""

    BAD_LENGTH = "BAD_LENGTH"  # data length is not the DBC's DLC
    UNKNOWN_ID = "UNKNOWN_ID"  # arbitration id not in the DBC
    BAD_CRC = "BAD_CRC"  # E2E CRC mismatch
    BAD_ENUM = "BAD_ENUM"  # mode/state/fault raw value not in its VAL_ table
    OUT_OF_RANGE = "OUT_OF_RANGE"  # raw value outside the DBC [min|max] (narrower than its bits)
    STALE_COUNTER = "STALE_COUNTER"  # counter repeated or behind: replayed/old frame
    SKIPPED_COUNTER = "SKIPPED_COUNTER"  # counter jumped ahead: frames were lost


# --------------------------------------------------------------------------------------------
# Frames


def _check_counter(counter: int) -> None:
    if not (isinstance(counter, int) and 0 <= counter < COUNTER_MODULUS):
        raise ValueError(f"counter must be an int in 0..15, got {counter!r}")


def _check_u16(field: str, value: int) -> None:
    if not (isinstance(value, int) and 0 <= value <= 0xFFFF):
        raise ValueError(f"{field} must be an int in 0..65535, got {value!r}")


def _check_finite(field: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value)):
        raise ValueError(f"{field} must be a finite number, got {value!r}")


@dataclass(frozen=True, slots=True)
class Sensor:
    """SENSOR, plant -> controller. ``sample`` = sample index modulo 65536."""

    angle_rad: float
    sample: int
    counter: int

    def __post_init__(self) -> None:
        _check_finite("angle_rad", self.angle_rad)
        _check_u16("sample", self.sample)
        _check_counter(self.counter)


@dataclass(frozen=True, slots=True)
class Command:
    """COMMAND, controller -> plant. ``cycle`` = the Sensor.sample this command answers."""

    force_n: float
    mode: Mode
    cycle: int
    counter: int

    def __post_init__(self) -> None:
        _check_finite("force_n", self.force_n)
        if not isinstance(self.mode, Mode):
            raise ValueError(f"mode must be a Mode, got {self.mode!r}")
        _check_u16("cycle", self.cycle)
        _check_counter(self.counter)


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """PLANT_STATUS or CONTROLLER_STATUS heartbeat (``node`` picks which).

    ``rejected`` may exceed 65535 here; the encoder saturates it (and reports the clamp).
    """

    node: Node
    state: NodeState
    fault: Fault
    rejected: int
    counter: int

    def __post_init__(self) -> None:
        if not isinstance(self.node, Node):
            raise ValueError(f"node must be a Node, got {self.node!r}")
        if not isinstance(self.state, NodeState):
            raise ValueError(f"state must be a NodeState, got {self.state!r}")
        if not isinstance(self.fault, Fault):
            raise ValueError(f"fault must be a Fault, got {self.fault!r}")
        if not (isinstance(self.rejected, int) and self.rejected >= 0):
            raise ValueError(f"rejected must be an int >= 0, got {self.rejected!r}")
        _check_counter(self.counter)


@dataclass(frozen=True, slots=True)
class Truth:
    """PLANT_TRUTH, plant -> controller, for logging only; never used for control."""

    x1_rad: float
    x2_rad_s: float
    counter: int

    def __post_init__(self) -> None:
        _check_finite("x1_rad", self.x1_rad)
        _check_finite("x2_rad_s", self.x2_rad_s)
        _check_counter(self.counter)


Frame: TypeAlias = Sensor | Command | Heartbeat | Truth
_T = TypeVar("_T")


class EncodeResult(NamedTuple):
    """An encoded frame. ``clamped`` names the signals whose value was outside the DBC range
    and was clamped to it (empty tuple, i.e. falsy, when nothing was clamped)."""

    arbitration_id: int
    data: bytes
    clamped: tuple[str, ...]


def next_counter(counter: int) -> int:
    """The E2E counter that follows ``counter`` (mod 16)."""
    return (counter + 1) & 0xF


# --------------------------------------------------------------------------------------------
# Layout compiled from the DBC


class _Field:
    """One signal's bit layout and scaling, compiled from the DBC (little endian only)."""

    __slots__ = ("name", "shift", "mask", "sign", "scale", "offset", "lo", "hi",
                 "raw_lo", "raw_hi", "checked", "to_raw")

    def __init__(self, message: Message, name: str) -> None:
        try:
            sig = message.get_signal_by_name(name)
        except KeyError:
            raise ConfigError(f"{DBC_PATH.name}: {message.name} has no signal {name!r}") from None
        if sig.byte_order != "little_endian" or sig.is_float or sig.is_multiplexer:
            raise ConfigError(f"{DBC_PATH.name}: {message.name}.{name} must be a plain "
                              "little-endian integer signal")
        if sig.start + sig.length > 8 * message.length:
            raise ConfigError(f"{DBC_PATH.name}: {message.name}.{name} exceeds the payload")
        self.name = name
        self.shift = sig.start
        self.mask = (1 << sig.length) - 1
        self.sign = (1 << (sig.length - 1)) if sig.is_signed else 0
        self.scale = sig.scale
        self.offset = sig.offset
        bit_lo = -self.sign if sig.is_signed else 0
        bit_hi = (self.mask >> 1) if sig.is_signed else self.mask
        if sig.minimum is None or sig.maximum is None:
            self.lo = bit_lo * self.scale + self.offset
            self.hi = bit_hi * self.scale + self.offset
        else:
            self.lo, self.hi = sig.minimum, sig.maximum
        self.raw_lo = max(bit_lo, round((self.lo - self.offset) / self.scale))
        self.raw_hi = min(bit_hi, round((self.hi - self.offset) / self.scale))
        if self.raw_lo > self.raw_hi or self.scale <= 0:
            raise ConfigError(f"{DBC_PATH.name}: {message.name}.{name} has an empty range")
        # Only signals whose DBC range is narrower than their bits need a check on decode;
        # enum signals are checked against their value table instead (BAD_ENUM).
        self.checked = (self.raw_lo, self.raw_hi) != (bit_lo, bit_hi) and not sig.choices

        self.to_raw = self._make_to_raw()

    def raw(self, v: int) -> int:
        """The signal's raw integer out of the frame's 64-bit little-endian value ``v``."""
        return (((v >> self.shift) & self.mask) ^ self.sign) - self.sign

    def _make_to_raw(self) -> Callable[[float], tuple[int, bool]]:
        lo, hi, offset, scale = self.lo, self.hi, self.offset, self.scale
        raw_lo, raw_hi = self.raw_lo, self.raw_hi

        def to_raw(x: float) -> tuple[int, bool]:
            """Physical value -> (raw integer, clamped?): clamp to the DBC [min|max], then
            ``round((x - offset) / scale)`` exactly as cantools does."""
            clamped = False
            if x < lo:
                x, clamped = lo, True
            elif x > hi:
                x, clamped = hi, True
            r = round((x - offset) / scale)
            # Rounding at the edge of a float range can land one step outside: clamp the raw.
            if r < raw_lo:
                r = raw_lo
            elif r > raw_hi:
                r = raw_hi
            return r, clamped

        return to_raw

    def to_phys(self, r: int) -> float:
        """Raw integer -> physical value, the same expression as cantools (raw*scale+offset)."""
        return r * self.scale + self.offset

    def phys_getter(self) -> Callable[[int], float]:
        """A fast ``v -> physical value`` for this signal, ``v`` the frame as an integer."""
        shift, mask, sign, scale, offset = self.shift, self.mask, self.sign, self.scale, self.offset

        def phys(v: int) -> float:
            return ((((v >> shift) & mask) ^ sign) - sign) * scale + offset

        return phys

    def place(self, r: int) -> int:
        """Raw integer -> its bits in the frame integer (two's complement for signed)."""
        return (r & self.mask) << self.shift


class _Layout:
    """One message: id, data id, and the compiled fields the codec uses."""

    __slots__ = ("message", "frame_id", "data_id", "fields")

    def __init__(self, message: Message, names: tuple[str, ...]) -> None:
        self.message = message
        self.frame_id = message.frame_id
        if message.is_extended_frame or message.is_fd or message.length != PAYLOAD_LENGTH:
            raise ConfigError(f"{DBC_PATH.name}: {message.name} must be a classic CAN frame "
                              f"with an 11-bit id and DLC {PAYLOAD_LENGTH}")
        attrs = message.dbc.attributes if message.dbc is not None else {}
        if "E2EDataID" not in attrs:
            raise ConfigError(f"{DBC_PATH.name}: {message.name} has no E2EDataID attribute")
        self.data_id = int(attrs["E2EDataID"].value)
        if not 0 <= self.data_id <= 0xFF:
            raise ConfigError(f"{DBC_PATH.name}: {message.name} E2EDataID {self.data_id} "
                              "is not a byte")
        expected = {"crc", "counter", *names}
        actual = {s.name for s in message.signals}
        if actual != expected:
            raise ConfigError(f"{DBC_PATH.name}: {message.name} signals {sorted(actual)} "
                              f"!= expected {sorted(expected)}")
        crc, counter = _Field(message, "crc"), _Field(message, "counter")
        if (crc.shift, crc.mask, crc.sign) != (0, 0xFF, 0) or \
           (counter.shift, counter.mask, counter.sign) != (8, 0xF, 0):
            raise ConfigError(f"{DBC_PATH.name}: {message.name} E2E layout must be crc 0|8, "
                              "counter 8|4 (AUTOSAR profile 2)")
        self.fields = {n: _Field(message, n) for n in names}


def _load(path: Path) -> Database:
    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except Exception as exc:  # OSError, cantools' and textparser's parse errors, ValueError
        raise ConfigError(f"cannot load {path}: {exc}") from exc
    assert isinstance(db, Database)
    return db


def _check_enum(message: Message, signal: str, enum: type[IntEnum]) -> None:
    sig = message.get_signal_by_name(signal)
    dbc = {int(k): str(v) for k, v in (sig.choices or {}).items()}
    py = {int(m): m.name for m in enum}
    if dbc != py:
        raise ConfigError(f"{DBC_PATH.name}: {message.name}.{signal} values {dbc} "
                          f"!= {enum.__name__} {py}")
    if sig.is_signed or max(py) >= (1 << sig.length) or min(py) < 0:
        raise ConfigError(f"{DBC_PATH.name}: {message.name}.{signal} cannot hold {enum.__name__}")


DATABASE: Final[Database] = _load(DBC_PATH)

_SENSOR: Final = _Layout(DATABASE.get_message_by_name("SENSOR"), ("angle_rad", "sample"))
_COMMAND: Final = _Layout(DATABASE.get_message_by_name("COMMAND"), ("mode", "force_n", "cycle"))
_PLANT_STATUS: Final = _Layout(DATABASE.get_message_by_name("PLANT_STATUS"),
                               ("state", "fault", "rejected"))
_CONTROLLER_STATUS: Final = _Layout(DATABASE.get_message_by_name("CONTROLLER_STATUS"),
                                    ("state", "fault", "rejected"))
_TRUTH: Final = _Layout(DATABASE.get_message_by_name("PLANT_TRUTH"), ("x1_rad", "x2_rad_s"))
_LAYOUTS: Final = (_SENSOR, _COMMAND, _PLANT_STATUS, _CONTROLLER_STATUS, _TRUTH)

if len(DATABASE.messages) != len(_LAYOUTS):
    raise ConfigError(f"{DBC_PATH.name}: unexpected messages "
                      f"{sorted(m.name for m in DATABASE.messages)}")
if len({lay.data_id for lay in _LAYOUTS}) != len(_LAYOUTS):
    raise ConfigError(f"{DBC_PATH.name}: E2EDataID values must be distinct per message")
_check_enum(_COMMAND.message, "mode", Mode)
for _lay in (_PLANT_STATUS, _CONTROLLER_STATUS):
    _check_enum(_lay.message, "state", NodeState)
    _check_enum(_lay.message, "fault", Fault)
del _lay

SENSOR_ID: Final[int] = _SENSOR.frame_id
COMMAND_ID: Final[int] = _COMMAND.frame_id
PLANT_STATUS_ID: Final[int] = _PLANT_STATUS.frame_id
CONTROLLER_STATUS_ID: Final[int] = _CONTROLLER_STATUS.frame_id
PLANT_TRUTH_ID: Final[int] = _TRUTH.frame_id
FRAME_IDS: Final[frozenset[int]] = frozenset(lay.frame_id for lay in _LAYOUTS)
DATA_IDS: Final[Mapping[int, int]] = MappingProxyType({lay.frame_id: lay.data_id
                                                       for lay in _LAYOUTS})
"""E2E data id per arbitration id, from the DBC attribute ``E2EDataID``."""

_STATUS_LAYOUT: Final = {Node.PLANT: _PLANT_STATUS, Node.CONTROLLER: _CONTROLLER_STATUS}
for _node, _lay in _STATUS_LAYOUT.items():
    if _lay.message.senders != [_node.name]:
        raise ConfigError(f"{DBC_PATH.name}: {_lay.message.name} must be sent by {_node.name}, "
                          f"not {_lay.message.senders}")
del _node, _lay

# Enum lookup tables indexed by raw value (None = not a member -> BAD_ENUM).
def _lookup(enum: type[IntEnum]) -> tuple[Any, ...]:
    members = {int(m): m for m in enum}
    return tuple(members.get(i) for i in range(256))


_MODES: Final = _lookup(Mode)
_STATES: Final = _lookup(NodeState)
_FAULTS: Final = _lookup(Fault)


# --------------------------------------------------------------------------------------------
# CRC-8/AUTOSAR (poly 0x2F, init 0xFF, xor-out 0xFF), table driven


def _crc8_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ 0x2F) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return tuple(table)


_CRC_TABLE: Final = _crc8_table()


def profile2_crc(data: bytes, data_id: int) -> int:
    """E2E profile 2 CRC of ``data`` (bytes 1.. are covered; byte 0 is the CRC's own slot).

    Equals ``cantools.autosar.end_to_end.compute_profile2_crc(data, data_id)``.
    """
    t = _CRC_TABLE
    c = 0xFF
    for b in data[1:]:
        c = t[c ^ b]
    return t[c ^ data_id] ^ 0xFF


def _crc8(d: bytes, data_id: int) -> int:
    """profile2_crc unrolled for an 8-byte payload (the hot path)."""
    t = _CRC_TABLE
    c = t[0xFF ^ d[1]]
    c = t[c ^ d[2]]
    c = t[c ^ d[3]]
    c = t[c ^ d[4]]
    c = t[c ^ d[5]]
    c = t[c ^ d[6]]
    c = t[c ^ d[7]]
    return t[c ^ data_id] ^ 0xFF


def _seal(v: int, data_id: int) -> bytes:
    """Payload integer (byte 0 = 0) -> wire bytes with the CRC in byte 0."""
    crc = _crc8(v.to_bytes(PAYLOAD_LENGTH, "little"), data_id)
    return (v | crc).to_bytes(PAYLOAD_LENGTH, "little")


# --------------------------------------------------------------------------------------------
# Encoders and decoders, specialised per message with the DBC's constants bound in closures
# (a closure variable is much cheaper than an attribute lookup in the 1 kHz loop).

_ANGLE: Final = _SENSOR.fields["angle_rad"]
_FORCE: Final = _COMMAND.fields["force_n"]


def _int_getter(f: _Field, bits: int) -> tuple[int, int]:
    """(shift, mask) of an unsigned field that must hold every ``bits``-bit value the frame
    dataclass allows (the encoder then needs no mask)."""
    if f.sign or f.mask != (1 << bits) - 1 or f.checked:
        raise ConfigError(f"{DBC_PATH.name}: {f.name} must be an unsigned {bits}-bit signal "
                          "with its full range")
    return f.shift, f.mask


def _make_encoders() -> tuple[Callable[[Sensor], EncodeResult], Callable[[Command], EncodeResult],
                              Callable[[Heartbeat], EncodeResult], Callable[[Truth], EncodeResult]]:
    a_raw, a_place = _ANGLE.to_raw, _ANGLE.place
    smp_shift, _ = _int_getter(_SENSOR.fields["sample"], 16)
    s_id, s_did = _SENSOR.frame_id, _SENSOR.data_id

    f_raw, f_place = _FORCE.to_raw, _FORCE.place
    mode_shift, _ = _int_getter(_COMMAND.fields["mode"], 4)
    cyc_shift, _ = _int_getter(_COMMAND.fields["cycle"], 16)
    c_id, c_did = _COMMAND.frame_id, _COMMAND.data_id

    x1 = _TRUTH.fields["x1_rad"]
    x2 = _TRUTH.fields["x2_rad_s"]
    x1_raw, x1_place, x2_raw, x2_place = x1.to_raw, x1.place, x2.to_raw, x2.place
    t_id, t_did = _TRUTH.frame_id, _TRUTH.data_id

    status_parts = {}
    for node, lay in _STATUS_LAYOUT.items():
        rej = lay.fields["rejected"]
        status_parts[node] = (lay.frame_id, lay.data_id, _int_getter(lay.fields["state"], 4)[0],
                              _int_getter(lay.fields["fault"], 8)[0], rej.shift, rej.raw_hi)

    def encode_sensor(s: Sensor) -> EncodeResult:
        """Sensor -> SENSOR frame; an out-of-range angle is clamped and reported."""
        r, c = a_raw(s.angle_rad)
        v = (s.counter << 8) | a_place(r) | (s.sample << smp_shift)
        return EncodeResult(s_id, _seal(v, s_did), ("angle_rad",) if c else ())

    def encode_command(cmd: Command) -> EncodeResult:
        """Command -> COMMAND frame; an out-of-range force is clamped and reported."""
        r, c = f_raw(cmd.force_n)
        v = (cmd.counter << 8) | (cmd.mode << mode_shift) | f_place(r) | (cmd.cycle << cyc_shift)
        return EncodeResult(c_id, _seal(v, c_did), ("force_n",) if c else ())

    def encode_status(st: Heartbeat) -> EncodeResult:
        """Heartbeat -> PLANT_STATUS or CONTROLLER_STATUS (by ``node``); ``rejected`` saturates."""
        fid, did, state_shift, fault_shift, rej_shift, rej_max = status_parts[st.node]
        rej = st.rejected
        c = rej > rej_max
        v = ((st.counter << 8) | (st.state << state_shift) | (st.fault << fault_shift)
             | ((rej_max if c else rej) << rej_shift))
        return EncodeResult(fid, _seal(v, did), ("rejected",) if c else ())

    def encode_truth(t: Truth) -> EncodeResult:
        """Truth -> PLANT_TRUTH frame; out-of-range states are clamped and reported."""
        r1, c1 = x1_raw(t.x1_rad)
        r2, c2 = x2_raw(t.x2_rad_s)
        v = (t.counter << 8) | x1_place(r1) | x2_place(r2)
        clamped = (("x1_rad", "x2_rad_s") if c2 else ("x1_rad",)) if c1 else \
            (("x2_rad_s",) if c2 else ())
        return EncodeResult(t_id, _seal(v, t_did), clamped)

    return encode_sensor, encode_command, encode_status, encode_truth


encode_sensor, encode_command, encode_status, encode_truth = _make_encoders()


def encode(frame: Frame) -> EncodeResult:
    """Any frame dataclass -> its wire form."""
    if isinstance(frame, Sensor):
        return encode_sensor(frame)
    if isinstance(frame, Command):
        return encode_command(frame)
    if isinstance(frame, Heartbeat):
        return encode_status(frame)
    if isinstance(frame, Truth):
        return encode_truth(frame)
    raise TypeError(f"not a frame: {frame!r}")


def _unchecked(cls: type[_T]) -> Callable[..., _T]:
    """A constructor for a frozen slotted frame dataclass that skips ``__post_init__``.

    Only for ``decode``, whose values are valid by construction (every raw value the DBC
    allows is a valid field value; enums are looked up first). It sets the slots through
    their descriptors: 0.25 us instead of 0.65 us per frame. Tests check it builds objects
    equal to the validated constructor's.
    """
    new = object.__new__
    names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    sets = [getattr(cls, n).__set__ for n in names]
    if len(sets) == 3:
        s0, s1, s2 = sets

        def build3(a: Any, b: Any, c: Any) -> _T:
            o: _T = new(cls)
            s0(o, a)
            s1(o, b)
            s2(o, c)
            return o

        return build3
    if len(sets) == 4:
        s0, s1, s2, s3 = sets

        def build4(a: Any, b: Any, c: Any, d: Any) -> _T:
            o: _T = new(cls)
            s0(o, a)
            s1(o, b)
            s2(o, c)
            s3(o, d)
            return o

        return build4
    if len(sets) == 5:
        s0, s1, s2, s3, s4 = sets

        def build5(a: Any, b: Any, c: Any, d: Any, e: Any) -> _T:
            o: _T = new(cls)
            s0(o, a)
            s1(o, b)
            s2(o, c)
            s3(o, d)
            s4(o, e)
            return o

        return build5
    raise ConfigError(f"no unchecked constructor for {cls.__name__} with {len(sets)} fields")


def _make_decoders() -> dict[int, tuple[_Layout, Callable[[int], Frame]]]:
    new_sensor, new_command = _unchecked(Sensor), _unchecked(Command)
    new_status, new_truth = _unchecked(Heartbeat), _unchecked(Truth)
    a_phys = _ANGLE.phys_getter()
    smp_shift, smp_mask = _int_getter(_SENSOR.fields["sample"], 16)

    def decode_sensor(v: int) -> Sensor:
        return new_sensor(a_phys(v), (v >> smp_shift) & smp_mask, (v >> 8) & 0xF)

    f_phys = _FORCE.phys_getter()
    mode_shift, mode_mask = _int_getter(_COMMAND.fields["mode"], 4)
    cyc_shift, cyc_mask = _int_getter(_COMMAND.fields["cycle"], 16)
    modes = _MODES

    def decode_command(v: int) -> Command:
        mode = modes[(v >> mode_shift) & mode_mask]
        if mode is None:
            raise ProtocolError(RejectKind.BAD_ENUM,
                                f"COMMAND.mode {(v >> mode_shift) & mode_mask} is not a Mode")
        return new_command(f_phys(v), mode, (v >> cyc_shift) & cyc_mask, (v >> 8) & 0xF)

    x1_phys = _TRUTH.fields["x1_rad"].phys_getter()
    x2_phys = _TRUTH.fields["x2_rad_s"].phys_getter()

    def decode_truth(v: int) -> Truth:
        return new_truth(x1_phys(v), x2_phys(v), (v >> 8) & 0xF)

    def status_decoder(lay: _Layout, node: Node) -> Callable[[int], Heartbeat]:
        st_shift, st_mask = _int_getter(lay.fields["state"], 4)
        fa_shift, fa_mask = _int_getter(lay.fields["fault"], 8)
        rj_shift, rj_mask = _int_getter(lay.fields["rejected"], 16)
        states, faults, name = _STATES, _FAULTS, lay.message.name

        def decode_status(v: int) -> Heartbeat:
            state = states[(v >> st_shift) & st_mask]
            fault = faults[(v >> fa_shift) & fa_mask]
            if state is None:
                raise ProtocolError(RejectKind.BAD_ENUM,
                                    f"{name}.state {(v >> st_shift) & st_mask} is not a NodeState")
            if fault is None:
                raise ProtocolError(RejectKind.BAD_ENUM,
                                    f"{name}.fault {(v >> fa_shift) & fa_mask} is not a Fault")
            return new_status(node, state, fault, (v >> rj_shift) & rj_mask, (v >> 8) & 0xF)

        return decode_status

    return {
        SENSOR_ID: (_SENSOR, decode_sensor),
        COMMAND_ID: (_COMMAND, decode_command),
        PLANT_STATUS_ID: (_PLANT_STATUS, status_decoder(_PLANT_STATUS, Node.PLANT)),
        CONTROLLER_STATUS_ID: (_CONTROLLER_STATUS,
                               status_decoder(_CONTROLLER_STATUS, Node.CONTROLLER)),
        PLANT_TRUTH_ID: (_TRUTH, decode_truth),
    }


_DECODERS: Final = _make_decoders()
# Fields whose DBC range is narrower than their bits (none in bench.dbc today).
_RANGE_CHECKED: Final = {
    lay.frame_id: tuple(f for f in lay.fields.values() if f.checked) for lay in _LAYOUTS
}


def decode(arbitration_id: int, data: bytes | bytearray | memoryview) -> Frame:
    """Wire frame -> dataclass. Raises ``ProtocolError`` (``.kind`` a RejectKind) and nothing
    else for any input. Checks, in order: id (UNKNOWN_ID), length (BAD_LENGTH), CRC
    (BAD_CRC), DBC ranges (OUT_OF_RANGE, only for signals narrower than their bits), enum
    values (BAD_ENUM). The counter sequence is the caller's job (see CounterCheck)."""
    try:
        lay, dec = _DECODERS[arbitration_id]
    except (KeyError, TypeError):
        raise ProtocolError(RejectKind.UNKNOWN_ID,
                            f"unknown arbitration id {arbitration_id!r}") from None
    if type(data) is not bytes:
        if not isinstance(data, (bytearray, memoryview)):
            raise ProtocolError(RejectKind.BAD_LENGTH,
                                f"data is not bytes-like: {type(data).__name__}")
        data = bytes(data)
    if len(data) != PAYLOAD_LENGTH:
        raise ProtocolError(RejectKind.BAD_LENGTH,
                            f"{lay.message.name}: {len(data)} data bytes, "
                            f"expected {PAYLOAD_LENGTH}")
    if _crc8(data, lay.data_id) != data[0]:
        raise ProtocolError(RejectKind.BAD_CRC, f"{lay.message.name}: CRC mismatch")
    v = int.from_bytes(data, "little")
    for f in _RANGE_CHECKED[arbitration_id]:
        r = f.raw(v)
        if not f.raw_lo <= r <= f.raw_hi:
            raise ProtocolError(RejectKind.OUT_OF_RANGE, f"{lay.message.name}.{f.name} raw {r} "
                                f"outside [{f.raw_lo}, {f.raw_hi}]")
    return dec(v)


# --------------------------------------------------------------------------------------------
# Quantisation: the wire's scaling, for in-process simulation


def quantise_angle(rad: float) -> float:
    """The angle SENSOR carries for ``rad``: clamped to the DBC range and rounded to 1e-7 rad.
    Bit for bit equal to ``decode(encode_sensor(Sensor(rad, ...))).angle_rad``."""
    _check_finite("rad", rad)
    return _ANGLE.to_phys(_ANGLE.to_raw(rad)[0])


def quantise_force(n: float) -> float:
    """The force COMMAND carries for ``n``: clamped to the DBC range and rounded to 1e-4 N.
    Bit for bit equal to ``decode(encode_command(Command(n, ...))).force_n``."""
    _check_finite("n", n)
    return _FORCE.to_phys(_FORCE.to_raw(n)[0])


# The forces COMMAND can carry [N]; a command beyond them is clamped (quantise_force).
FORCE_RANGE_N: Final = (_FORCE.to_phys(_FORCE.raw_lo), _FORCE.to_phys(_FORCE.raw_hi))


# --------------------------------------------------------------------------------------------
# Rolling counter check


@dataclass(frozen=True, slots=True)
class CounterCheck:
    """Rolling E2E counter state for every stream, immutable: ``check`` returns a new state.

    A stream is one (message, sender); in bench.dbc every message has exactly one sender, so
    the arbitration id is the stream key. Run it only on frames that passed ``decode`` (CRC ok).

    Policy, with ``d = (counter - last) mod 16``:
      * first frame of a stream (or after ``forget``): accepted, the stream synchronises to it;
      * ``d == 1``: accepted;
      * ``d == 0`` (repeat) or ``9 <= d <= 15`` (1..7 behind: reordered or replayed):
        STALE_COUNTER, rejected, state unchanged;
      * ``2 <= d <= 8`` (1..7 frames lost): SKIPPED_COUNTER, rejected, and the stream
        resynchronises to this counter, so the next frame in sequence is accepted again.
    A 4-bit counter cannot see more than 7 lost frames; that is the receive timeouts' job.
    """

    last: tuple[tuple[Hashable, int], ...] = ()

    def check(self, key: Hashable, counter: int) -> tuple[CounterCheck, RejectKind | None]:
        """-> (new state, None if accepted else STALE_COUNTER / SKIPPED_COUNTER)."""
        if not 0 <= counter <= 0xF:
            raise ValueError(f"counter must be in 0..15, got {counter!r}")
        for i, (k, prev) in enumerate(self.last):
            if k == key:
                d = (counter - prev) & 0xF
                if d == 1:
                    return CounterCheck(self.last[:i] + ((key, counter),) + self.last[i + 1:]), None
                if d == 0 or d > 8:
                    return self, RejectKind.STALE_COUNTER
                return (CounterCheck(self.last[:i] + ((key, counter),) + self.last[i + 1:]),
                        RejectKind.SKIPPED_COUNTER)
        return CounterCheck(self.last + ((key, counter),)), None

    def forget(self, key: Hashable) -> CounterCheck:
        """State without ``key``: its next frame is accepted and resynchronises it."""
        return CounterCheck(tuple(p for p in self.last if p[0] != key))


# --------------------------------------------------------------------------------------------
# Reference path through cantools (slow; for tests and the benchmark)


def _layout_of(frame: Frame) -> _Layout:
    if isinstance(frame, Sensor):
        return _SENSOR
    if isinstance(frame, Command):
        return _COMMAND
    if isinstance(frame, Heartbeat):
        return _STATUS_LAYOUT[frame.node]
    if isinstance(frame, Truth):
        return _TRUTH
    raise TypeError(f"not a frame: {frame!r}")


def _signal_values(frame: Frame) -> dict[str, float | int]:
    if isinstance(frame, Sensor):
        return {"angle_rad": frame.angle_rad, "sample": frame.sample}
    if isinstance(frame, Command):
        return {"force_n": frame.force_n, "mode": int(frame.mode), "cycle": frame.cycle}
    if isinstance(frame, Heartbeat):
        return {"state": int(frame.state), "fault": int(frame.fault), "rejected": frame.rejected}
    return {"x1_rad": frame.x1_rad, "x2_rad_s": frame.x2_rad_s}


def encode_with_cantools(frame: Frame) -> bytes:
    """Reference encoder: cantools ``encode_message(strict=True)`` + ``apply_profile2_crc``.
    In-range values only (cantools raises EncodeError otherwise)."""
    lay = _layout_of(frame)
    values = {"crc": 0, "counter": frame.counter, **_signal_values(frame)}
    payload = DATABASE.encode_message(lay.frame_id, values, strict=True)
    sealed = apply_profile2_crc(payload, lay.data_id)
    assert sealed is not None
    return bytes(sealed)


def decode_with_cantools(arbitration_id: int, data: bytes) -> Frame:
    """Reference decoder: ``check_profile2_crc`` + cantools ``decode_message``."""
    lay, _ = _DECODERS[arbitration_id]
    if len(data) != PAYLOAD_LENGTH:
        raise ProtocolError(RejectKind.BAD_LENGTH, "bad length")
    if not check_profile2_crc(data, lay.data_id):
        raise ProtocolError(RejectKind.BAD_CRC, "bad CRC")
    s = cast(dict[str, Any], lay.message.decode(data, decode_choices=False, scaling=True))
    counter = int(s["counter"])
    try:
        if lay is _SENSOR:
            return Sensor(s["angle_rad"], s["sample"], counter)
        if lay is _COMMAND:
            return Command(s["force_n"], Mode(s["mode"]), s["cycle"], counter)
        if lay is _TRUTH:
            return Truth(s["x1_rad"], s["x2_rad_s"], counter)
        node = Node.PLANT if lay is _PLANT_STATUS else Node.CONTROLLER
        return Heartbeat(node, NodeState(s["state"]), Fault(s["fault"]), s["rejected"], counter)
    except ValueError as exc:
        raise ProtocolError(RejectKind.BAD_ENUM, str(exc)) from None


# --------------------------------------------------------------------------------------------
# Documentation


def _fmt(x: object) -> str:
    return repr(x) if isinstance(x, float) else str(x)


def describe_protocol() -> str:
    """A markdown table of every frame and signal, generated from bench.dbc (for the README)."""
    rows = [
        "| Frame | ID | Direction | Rate | E2E data ID | Signal | Bytes | Bits (start, len) "
        "| Type | Scale | Offset | Unit | Range | Values / note |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for lay in sorted(_LAYOUTS, key=lambda x: x.frame_id):
        m = lay.message
        receivers = sorted({r for s in m.signals for r in s.receivers})
        direction = f"{', '.join(m.senders)} → {', '.join(receivers)}"
        rate = f"{m.cycle_time} ms" if m.cycle_time else "–"
        if m.send_type and m.send_type != "Cyclic":
            rate += f" ({m.send_type})"
        for s in sorted(m.signals, key=lambda s: s.start):
            first, last = s.start // 8, (s.start + s.length - 1) // 8
            nbytes = str(first) if first == last else f"{first}–{last}"
            kind = f"{'int' if s.is_signed else 'uint'}{s.length}"
            if s.choices:
                note = ", ".join(f"{int(k)} {v}" for k, v in sorted(s.choices.items()))
            elif s.name == "crc":
                note = "CRC-8/AUTOSAR (poly 0x2F) over bytes 1..7 + data ID"
            elif s.name == "counter":
                note = "E2E rolling counter, mod 16"
            else:
                note = (s.comment or "").rstrip(".")
            lo = s.minimum if s.minimum is not None else "–"
            hi = s.maximum if s.maximum is not None else "–"
            rows.append(
                f"| {m.name} | 0x{m.frame_id:03X} | {direction} | {rate} | {lay.data_id} "
                f"| `{s.name}` | {nbytes} | {s.start}, {s.length} | {kind} | {_fmt(s.scale)} "
                f"| {_fmt(s.offset)} | {s.unit or '–'} | {_fmt(lo)} … {_fmt(hi)} | {note} |"
            )
    rows.append("")
    rows.append(
        f"Classic CAN, 11-bit ids, DLC {PAYLOAD_LENGTH}, little endian. E2E: AUTOSAR profile 2 "
        "style, CRC in byte 0, counter in the low nibble of byte 1; unused bits are 0 on send and "
        "ignored on receive. Rates are nominal (`GenMsgCycleTime`); the runner's period sets the "
        f"real one. Source: `hil/protocol/{DBC_PATH.name}`."
    )
    return "\n".join(rows)
