"""An independent moteus client, written from moteus' reference documentation (register
protocol, section "A.2 Register Usage" / the CAN framing): plain python-can CAN FD messages and
struct. It imports nothing from the project and nothing from the `moteus` library, so the
emulated servo is checked against the protocol as documented, not against our own code.

Framing: 29-bit id = reply-requested 0x8000 | source << 8 | destination. Subframes: write
0x00/0x04/0x08/0x0c (int8/int16/int32/float) | count (1..3), register, values; read
0x10/0x14/0x18/0x1c | count, register; reply 0x20/0x24/0x28/0x2c | count, register, values;
read error 0x31; NOP 0x50 pads to a CAN FD length. Registers: 0x000 mode (0 stopped, 1 fault,
10 position, 11 position timeout), 0x003 torque [N m], 0x00f fault, 0x022 feedforward torque,
0x023 kp scale, 0x024 kd scale, 0x052 encoder 1 position [rev]. int16 torque scale 0.01 N m.
"""

from __future__ import annotations

import math
import struct
from typing import Any

import can

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
TYPE_SIZE = {0: 1, 1: 2, 2: 4, 3: 4}
TYPE_FMT = {0: "<b", 1: "<h", 2: "<i", 3: "<f"}
MODE, TORQUE, FAULT, FF_TORQUE, ENC1_POS = 0x000, 0x003, 0x00F, 0x022, 0x052


class DocClient:
    def __init__(self, bus: can.BusABC, servo: int = 1, me: int = 0) -> None:
        self.bus, self.servo, self.me = bus, servo, me

    def _send(self, payload: bytes, reply: bool) -> None:
        n = next(size for size in FD_LENGTHS if size >= len(payload))
        self.bus.send(can.Message(
            arbitration_id=(0x8000 if reply else 0) | self.me << 8 | self.servo,
            is_extended_id=True, is_fd=True, bitrate_switch=True,
            data=payload + b"\x50" * (n - len(payload))))

    @staticmethod
    def query_bytes() -> bytes:
        return (bytes([0x11, MODE])               # read int8 x1 from 0x000: mode
                + bytes([0x1D, TORQUE])           # read float x1 from 0x003: torque
                + bytes([0x15, TORQUE])           # read int16 x1 from 0x003: torque again
                + bytes([0x11, FAULT])            # read int8 x1 from 0x00f: fault
                + bytes([0x1D, ENC1_POS]))        # read float x1 from 0x052: the pendulum

    def torque(self, torque_nm: float, query: bool = True) -> dict[int, Any] | None:
        payload = (bytes([0x01, MODE, 10])                                # write int8: mode 10
                   + bytes([0x0D, 0x20]) + struct.pack("<f", math.nan)    # position NaN
                   + bytes([0x0F, FF_TORQUE]) + struct.pack("<3f", torque_nm, 0.0, 0.0))
        return self._exchange(payload, query)

    def stop(self, query: bool = True) -> dict[int, Any] | None:
        return self._exchange(bytes([0x01, MODE, 0]), query)

    def query(self) -> dict[int, Any] | None:
        return self._exchange(b"", True)

    def _exchange(self, payload: bytes, query: bool) -> dict[int, Any] | None:
        self._send(payload + (self.query_bytes() if query else b""), query)
        if not query:
            return None
        while True:
            msg = self.bus.recv(2.0)
            if msg is None:
                raise AssertionError("no reply from the servo within 2 s")
            if msg.is_extended_id and msg.arbitration_id == (self.servo << 8 | self.me):
                assert msg.is_fd, "the reply is not a CAN FD frame"
                return parse_reply(bytes(msg.data))


def _varuint(data: bytes, i: int) -> tuple[int, int]:
    v = shift = 0
    while True:
        b = data[i]
        i += 1
        v |= (b & 0x7F) << shift
        if not b & 0x80:
            return v, i
        shift += 7


def parse_reply(data: bytes) -> dict[Any, Any]:
    """Reply subframes -> {register: raw value} (floats as float, ints as int); an int16 read
    of a register is stored under (register, 'int16'); read errors under ('error', register)."""
    out: dict[Any, Any] = {}
    i = 0
    while i < len(data):
        op = data[i]
        i += 1
        if op == 0x50:
            continue
        if op == 0x31:
            reg, i = _varuint(data, i)
            err, i = _varuint(data, i)
            out[("error", reg)] = err
            continue
        assert op & 0xF0 == 0x20, f"unexpected subframe 0x{op:02x} in a reply"
        typ = (op >> 2) & 3
        count = op & 3
        if count == 0:
            count, i = _varuint(data, i)
        reg, i = _varuint(data, i)
        for r in range(reg, reg + count):
            (v,) = struct.unpack_from(TYPE_FMT[typ], data, i)
            i += TYPE_SIZE[typ]
            out[(r, "int16") if typ == 1 else r] = v
    return out
