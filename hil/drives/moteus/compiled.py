"""moteus frames of the hot path as the `moteus` library makes them, precompiled: the reply
parse (``moteus.protocol.parse_reply``) and the position command with a feedforward torque
(``moteus.Controller.make_position``).

A servo answers one query with the same framing every time: the same reply blocks (header
byte, register count, start register), the same types and the same NOP padding; only the
values change. ``ReplyDecoder`` compiles the first reply's framing into one ``struct`` format
(the framing bytes skipped) and the (register, resolution) of each value; a reply with that
framing (same length, same framing bytes) is decoded with one unpack and each value scaled as
the library's ``scale_register`` scales it (``scaler``: the form it takes for that register,
checked against it), anything else by ``parse_reply`` itself (and its framing compiled in turn
when it holds only reply blocks and padding). ``PositionCommand`` is the library's frame for
one set of fixed arguments with the torque's four bytes (float32) written in place.
``tests/test_moteus.py`` checks both bit for bit against the library; ``bench/bench_moteus.py``
times them side by side.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from operator import itemgetter
from typing import Any, NamedTuple

from moteus import multiplex as mp
from moteus.protocol import parse_reply, scale_register

_CODES = {mp.INT8: ("b", 1), mp.INT16: ("h", 2), mp.INT32: ("i", 4), mp.F32: ("f", 4)}


_SENTINEL = {mp.INT8: -128, mp.INT16: -32768, mp.INT32: -2147483648}   # "no value" (NaN)


def scaler(register: int, resolution: int) -> Callable[[Any], Any]:
    """``scale_register(register, resolution, v)`` as one of the three forms it takes (int(v);
    the value as it is; v times the resolution's scale, the minimum value meaning NaN), picked
    by asking the library itself: each form is checked against it on probe values, and a
    register none fits keeps the library's own function."""
    def lib(v: Any) -> Any:
        return scale_register(register, resolution, v)

    floats = resolution == mp.F32
    probes = [2.5, -3.75, 0.0, 1e30] if floats else [2, -3, 0, 127, _SENTINEL[resolution]]
    two = lib(2.5 if floats else 2)
    sentinel = _SENTINEL.get(resolution)
    candidates: list[Callable[[Any], Any]] = [int] if floats else [lambda v: v]
    if isinstance(two, float):
        factor = two / (2.5 if floats else 2)         # exact: the library multiplies by it
        if floats:
            candidates.append(lambda v: v * factor)
        else:
            candidates.append(lambda v: math.nan if v == sentinel else v * factor)
    for form in candidates:
        if all(_same(form(v), lib(v)) for v in probes):
            return form
    return lib


def _same(a: Any, b: Any) -> bool:
    return type(a) is type(b) and (a == b or (a != a and b != b))


class _Layout(NamedTuple):
    size: int
    unpack: Any                       # struct.Struct.unpack of the whole frame
    slots: tuple[tuple[int, Callable[[Any], Any]], ...]   # (register, its scaler), frame order
    framing: Any                      # itemgetter of the framing bytes' positions
    expect: Any                       # what it gives on a frame with this framing


def compile_framing(data: bytes) -> _Layout | None:
    """The layout of a reply made of reply blocks and NOP padding only (else None), walked
    as ``moteus.multiplex.parse_frame`` walks it."""
    fmt, slots, framing = ["<"], [], []
    i, n = 0, len(data)
    while i < n:
        cmd = data[i]
        framing.append(i)
        fmt.append("x")
        i += 1
        if cmd == mp.NOP:
            continue
        if cmd & 0xF0 != mp.REPLY_BASE:
            return None
        typ, count = (cmd >> 2) & 0x3, cmd & 0x3
        if count == 0:
            counted, i = _framing_varuint(data, i, framing, fmt)
            if counted is None:
                return None
            if counted == 0:          # an empty block: no register follows
                continue
            count = counted
        reg, i = _framing_varuint(data, i, framing, fmt)
        if reg is None:
            return None
        code, size = _CODES[typ]
        if i + count * size > n:
            return None
        for m in range(count):
            slots.append((reg + m, scaler(reg + m, typ)))
        fmt.append(code * count)
        i += count * size
    if not framing:
        return None
    get = itemgetter(*framing)
    return _Layout(n, struct.Struct("".join(fmt)).unpack, tuple(slots), get, get(data))


def _framing_varuint(data: bytes, i: int, framing: list[int], fmt: list[str]) -> tuple[int | None, int]:
    """The varuint at i, its bytes counted as framing -> (value or None, the offset after)."""
    value, j = mp.read_varuint(i, data)
    if value is None:
        return None, i
    framing += range(i, j)
    fmt.append("x" * (j - i))
    return value, j


class ReplyDecoder:
    """``decode(data)`` = ``parse_reply(data)``: {register: scaled value}; raises as it does."""

    __slots__ = ("_layout", "compiled", "fallbacks")

    def __init__(self) -> None:
        self._layout: _Layout | None = None
        self.compiled = 0             # replies decoded by the compiled layout
        self.fallbacks = 0            # replies the library parsed (a new or other framing)

    def decode(self, data: bytes) -> dict[int, Any]:
        lay = self._layout
        if lay is not None and len(data) == lay.size and lay.framing(data) == lay.expect:
            self.compiled += 1
            return {reg: scale(v) for (reg, scale), v in zip(lay.slots, lay.unpack(data))}
        self.fallbacks += 1
        values: dict[int, Any] = parse_reply(data)
        self._layout = compile_framing(bytes(data))
        return values


class PositionCommand:
    """``make_position(feedforward_torque=t, **fixed)``'s frame data for any t, built by the
    library once and the float32 torque written in place (its resolution must be F32, the
    library's default; else ValueError)."""

    __slots__ = ("_template", "_offset")

    def __init__(self, make: Callable[..., Any], **fixed: Any) -> None:
        one, two = struct.pack("<f", 1.0), struct.pack("<f", -2.0)
        a = bytes(make(feedforward_torque=1.0, **fixed).data)
        b = bytes(make(feedforward_torque=-2.0, **fixed).data)
        slots = [o for o in range(len(a) - 3) if a[o:o + 4] == one and len(b) == len(a)
                 and b[o:o + 4] == two and a[:o] == b[:o] and a[o + 4:] == b[o + 4:]]
        if len(slots) != 1:
            raise ValueError("the feedforward torque is not one float32 field of the command")
        self._template, self._offset = bytearray(a), slots[0]

    def data(self, torque_nm: float) -> bytes:
        buf = self._template
        struct.pack_into("<f", buf, self._offset, torque_nm)
        return bytes(buf)
