"""The moteus register protocol ("multiplex"), written from moteus' reference documentation
(pure; the emulator's side - the controller's side builds its frames with the `moteus` library).

A CAN FD frame is a sequence of subframes, each starting with an opcode byte:

    0x00-0x0f  write   0x00 int8, 0x04 int16, 0x08 int32, 0x0c float   (low 2 bits: count)
    0x10-0x1f  read    0x10 int8, 0x14 int16, 0x18 int32, 0x1c float
    0x20-0x2f  reply   0x20 int8, 0x24 int16, 0x28 int32, 0x2c float
    0x30 write error, 0x31 read error (register, error code: varuints)
    0x50       NOP (also the padding up to a valid CAN FD length)

The count is the opcode's low two bits (1..3), or, when they are 0, a varuint after it; then
the first register (varuint), then (write, reply) the values, little endian. A varuint is 7
bits per byte, least significant first, the high bit set on every byte but the last.

Integer types are scaled per register class (``SCALES``); the smallest value of each integer
type (0x80, 0x8000, 0x80000000) stands for NaN (no value / use the default).

Arbitration id (29 bits): bits 0-6 destination, 8-14 source, bit 15 = reply requested, bits
16-28 the CAN prefix (0 here). A reply goes from the servo (source) back to the requester.
"""

from __future__ import annotations

import math
import struct
from enum import IntEnum
from typing import NamedTuple

from hil.errors import ProtocolError


class Type(IntEnum):
    """The value types, in opcode order (opcode = base | type << 2 | count)."""

    INT8 = 0
    INT16 = 1
    INT32 = 2
    FLOAT = 3


WRITE, READ, REPLY = 0x00, 0x10, 0x20
WRITE_ERROR, READ_ERROR, NOP = 0x30, 0x31, 0x50
REPLY_BIT = 0x8000
BAD_FRAME = "BAD_FRAME"           # a reject kind: a frame that does not parse
INT_STRUCT = {Type.INT8: struct.Struct("<b"), Type.INT16: struct.Struct("<h"),
              Type.INT32: struct.Struct("<i"), Type.FLOAT: struct.Struct("<f")}
INT_NAN = {Type.INT8: -0x80, Type.INT16: -0x8000, Type.INT32: -0x80000000}
INT_MAX = {Type.INT8: 0x7F, Type.INT16: 0x7FFF, Type.INT32: 0x7FFFFFFF}


class Reg(IntEnum):
    """The registers this emulator knows (moteus' numbers)."""

    MODE = 0x000
    POSITION = 0x001
    VELOCITY = 0x002
    TORQUE = 0x003
    Q_CURRENT = 0x004
    D_CURRENT = 0x005
    ABS_POSITION = 0x006
    MOTOR_TEMPERATURE = 0x00A
    TRAJECTORY_COMPLETE = 0x00B
    HOME_STATE = 0x00C
    VOLTAGE = 0x00D
    TEMPERATURE = 0x00E
    FAULT = 0x00F
    COMMAND_POSITION = 0x020
    COMMAND_VELOCITY = 0x021
    COMMAND_FEEDFORWARD_TORQUE = 0x022
    COMMAND_KP_SCALE = 0x023
    COMMAND_KD_SCALE = 0x024
    COMMAND_MAXIMUM_TORQUE = 0x025
    COMMAND_STOP_POSITION = 0x026
    COMMAND_TIMEOUT = 0x027
    COMMAND_VELOCITY_LIMIT = 0x028
    COMMAND_ACCEL_LIMIT = 0x029
    ENCODER_0_POSITION = 0x050
    ENCODER_0_VELOCITY = 0x051
    ENCODER_1_POSITION = 0x052
    ENCODER_1_VELOCITY = 0x053
    MILLISECOND_COUNTER = 0x070
    MODEL_NUMBER = 0x100
    FIRMWARE_VERSION = 0x101
    REGISTER_MAP_VERSION = 0x102
    MULTIPLEX_ID = 0x110
    SERIAL_NUMBER1 = 0x120
    SERIAL_NUMBER2 = 0x121
    SERIAL_NUMBER3 = 0x122


class Mode(IntEnum):
    """Register 0x000."""

    STOPPED = 0
    FAULT = 1
    ENABLING = 2
    CALIBRATING = 3
    CALIBRATION_COMPLETE = 4
    PWM = 5
    VOLTAGE = 6
    VOLTAGE_FOC = 7
    VOLTAGE_DQ = 8
    CURRENT = 9
    POSITION = 10
    TIMEOUT = 11
    ZERO_VELOCITY = 12
    STAY_WITHIN = 13
    MEASURE_INDUCTANCE = 14
    BRAKE = 15


FAULT_NAMES = {32: "calibration fault", 33: "motor driver fault", 34: "over voltage",
               35: "encoder fault", 36: "motor not configured", 37: "pwm cycle overrun",
               38: "over temperature", 39: "outside limit", 40: "under voltage",
               41: "config changed", 42: "theta invalid", 43: "position invalid",
               44: "driver enable fault"}


def fault_text(code: int) -> str:
    return f"{code} ({FAULT_NAMES.get(code, 'unknown fault')})"


# (int8, int16, int32) scale of each register class, from moteus' register reference
_POS, _VEL, _TORQUE = (0.01, 0.0001, 0.00001), (0.1, 0.00025, 0.00001), (0.5, 0.01, 0.001)
_CURRENT, _VOLT, _TEMP = (1.0, 0.1, 0.001), (0.5, 0.1, 0.001), (1.0, 0.1, 0.001)
_PWM, _TIME, _ACCEL = (1 / 127, 1 / 32767, 1 / 2147483647), (0.01, 0.001, 0.000001), (0.05, 0.001, 0.00001)
_INT = (1.0, 1.0, 1.0)
SCALES: dict[int, tuple[float, float, float]] = {
    Reg.MODE: _INT, Reg.POSITION: _POS, Reg.VELOCITY: _VEL, Reg.TORQUE: _TORQUE,
    Reg.Q_CURRENT: _CURRENT, Reg.D_CURRENT: _CURRENT, Reg.ABS_POSITION: _POS,
    Reg.MOTOR_TEMPERATURE: _TEMP, Reg.TRAJECTORY_COMPLETE: _INT, Reg.HOME_STATE: _INT,
    Reg.VOLTAGE: _VOLT, Reg.TEMPERATURE: _TEMP, Reg.FAULT: _INT,
    Reg.COMMAND_POSITION: _POS, Reg.COMMAND_VELOCITY: _VEL,
    Reg.COMMAND_FEEDFORWARD_TORQUE: _TORQUE, Reg.COMMAND_KP_SCALE: _PWM,
    Reg.COMMAND_KD_SCALE: _PWM, Reg.COMMAND_MAXIMUM_TORQUE: _TORQUE,
    Reg.COMMAND_STOP_POSITION: _POS, Reg.COMMAND_TIMEOUT: _TIME,
    Reg.COMMAND_VELOCITY_LIMIT: _VEL, Reg.COMMAND_ACCEL_LIMIT: _ACCEL,
    Reg.ENCODER_0_POSITION: _POS, Reg.ENCODER_0_VELOCITY: _VEL,
    Reg.ENCODER_1_POSITION: _POS, Reg.ENCODER_1_VELOCITY: _VEL,
    Reg.MILLISECOND_COUNTER: _INT, Reg.MODEL_NUMBER: _INT, Reg.FIRMWARE_VERSION: _INT,
    Reg.REGISTER_MAP_VERSION: _INT, Reg.MULTIPLEX_ID: _INT, Reg.SERIAL_NUMBER1: _INT,
    Reg.SERIAL_NUMBER2: _INT, Reg.SERIAL_NUMBER3: _INT,
}


# ------------------------------------------------------------------------------ values

def to_wire(reg: int, typ: Type, value: float) -> bytes:
    """A register value in type ``typ`` (scaled, saturated; NaN -> the type's NaN code)."""
    if typ is Type.FLOAT:
        return INT_STRUCT[typ].pack(value)
    if math.isnan(value):
        return INT_STRUCT[typ].pack(INT_NAN[typ])
    raw = value / SCALES[reg][typ]
    hi = INT_MAX[typ]
    q = hi if raw >= hi else (-hi if raw <= -hi else round(raw))
    return INT_STRUCT[typ].pack(q)


def from_wire(reg: int, typ: Type, raw: bytes) -> float:
    """The value of ``raw`` (one value of type ``typ``) for register ``reg``."""
    (v,) = INT_STRUCT[typ].unpack(raw)
    if typ is Type.FLOAT:
        return float(v)
    if v == INT_NAN[typ]:
        return math.nan
    return v * SCALES[reg][typ]


# ------------------------------------------------------------------------------ frames

class Read(NamedTuple):
    typ: Type
    start: int
    n: int                       # registers read from start on


class Request(NamedTuple):
    """One received frame, decoded: the writes (register -> value) and the reads, in order."""

    writes: dict[int, float]
    reads: tuple[Read, ...]


def varuint(data: bytes, i: int) -> tuple[int, int]:
    """-> (value, index after it); ProtocolError if the frame ends inside it."""
    v = shift = 0
    while True:
        if i >= len(data):
            raise ProtocolError(BAD_FRAME, "frame ends inside a varuint")
        b = data[i]
        i += 1
        v |= (b & 0x7F) << shift
        if not b & 0x80:
            return v, i
        shift += 7
        if shift > 28:
            raise ProtocolError(BAD_FRAME, "varuint longer than 5 bytes")


def put_varuint(out: bytearray, v: int) -> None:
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return


def _count(data: bytes, op: int, i: int) -> tuple[int, int]:
    n = op & 0x03
    if n:
        return n, i
    return varuint(data, i)


def parse_request(data: bytes) -> Request:
    """A frame a client sent -> its writes and reads. ProtocolError (the whole frame is
    refused, nothing applied) on a truncated subframe, an opcode a client does not send, or a
    write of a register this emulator does not know."""
    writes: dict[int, float] = {}
    reads: list[Read] = []
    i, n = 0, len(data)
    while i < n:
        op = data[i]
        i += 1
        if op == NOP:
            continue
        kind = op & 0xF0
        if kind not in (WRITE, READ):
            raise ProtocolError(BAD_FRAME, f"subframe opcode 0x{op:02x} is not a write or read")
        typ = Type((op >> 2) & 0x03)
        count, i = _count(data, op, i)
        start, i = varuint(data, i)
        if kind == READ:
            reads.append(Read(typ, start, count))
            continue
        size = INT_STRUCT[typ].size
        if i + size * count > n:
            raise ProtocolError(BAD_FRAME, f"write of {count} registers from 0x{start:03x} is truncated")
        for r in range(start, start + count):
            if r not in SCALES:
                raise ProtocolError(BAD_FRAME, f"write of unknown register 0x{r:03x}")
            writes[r] = from_wire(r, typ, data[i:i + size])
            i += size
    return Request(writes, tuple(reads))


def build_reply(reads: tuple[Read, ...], value_of: dict[int, float]) -> bytes:
    """The reply subframes answering ``reads``: each run of known registers in the requested
    type, each unknown register as a read error (0x31, error 1)."""
    out = bytearray()
    for rd in reads:
        run: list[int] = []
        for r in range(rd.start, rd.start + rd.n):
            if r in value_of:
                run.append(r)
                continue
            _reply_run(out, rd.typ, run, value_of)
            run = []
            out.append(READ_ERROR)
            put_varuint(out, r)
            put_varuint(out, 1)
        _reply_run(out, rd.typ, run, value_of)
    return bytes(out)


def _reply_run(out: bytearray, typ: Type, regs: list[int], value_of: dict[int, float]) -> None:
    if not regs:
        return
    n = len(regs)
    op = REPLY | typ << 2 | (n if n <= 3 else 0)
    out.append(op)
    if n > 3:
        put_varuint(out, n)
    put_varuint(out, regs[0])
    for r in regs:
        out += to_wire(r, typ, value_of[r])


def pad_fd(data: bytes) -> bytes:
    """Pad with NOPs (0x50) to the next valid CAN FD length, as moteus' own transports do."""
    from hil.transport import CANFD_LENGTHS
    n = len(data)
    if n > CANFD_LENGTHS[-1]:
        raise ProtocolError(BAD_FRAME, f"{n} bytes do not fit one CAN FD frame")
    size = next(s for s in CANFD_LENGTHS if s >= n)
    return data + bytes((NOP,)) * (size - n)


def can_id(source: int, destination: int, reply: bool = False) -> int:
    """The 29-bit arbitration id (prefix 0), with CAN_EFF_FLAG as the bench's frames carry it."""
    from hil.transport import CAN_EFF_FLAG
    return CAN_EFF_FLAG | (REPLY_BIT if reply else 0) | (source & 0x7F) << 8 | (destination & 0x7F)


def split_id(arbitration_id: int) -> tuple[int, int, bool, int]:
    """-> (source, destination, reply requested, prefix)."""
    a = arbitration_id & 0x1FFFFFFF
    return (a >> 8) & 0x7F, a & 0x7F, bool(a & REPLY_BIT), (a >> 16) & 0x1FFF
