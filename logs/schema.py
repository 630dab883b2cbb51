"""The hil log schema, version 1: protobuf messages with a fixed wire layout.

Three channels, each a protobuf message described by a FileDescriptorSet embedded in the
MCAP schema record (so Foxglove, ``rerun mcap convert`` and any protobuf reader decode them):

    /hil/cycle  hil.logs.v1.Cycle     one message per control period (this module's CYCLE_FIELDS)
    /hil/can    hil.logs.v1.CanFrame  every CAN frame sent or received, raw (re-decode with the DBC)
    /hil/event  hil.logs.v1.Event     fault and operator events (rare)

Arrays are flattened into named scalar fields (``theta_f_0``, ``theta_f_1``, ...), so every
value plots as its own series.  The number of theta fields is fixed per log (the Recorder's
n_theta_f / n_theta_g) and the generated descriptor holds exactly that many.

Wire layout.  The writer always emits every field of Cycle, in field-number order, with fixed
widths (double / sfixed64 / fixed64 / fixed32, bool as a one-byte varint), so every Cycle
message of a log has the same length and the same tag bytes.  That is ordinary protobuf (any
decoder reads it), and it lets ``logs.reader`` decode a whole chunk at once with a numpy
structured dtype instead of parsing message by message.  A message that does not have that
layout (another writer) is decoded with the protobuf runtime instead.

Versioning.  ``SCHEMA_VERSION`` is stored in the ``hil.log`` metadata record and in the
package name (``hil.logs.v1``).  Adding channels or metadata keys keeps the version; changing,
renumbering or removing a field of an existing message bumps it.  Readers refuse a version
newer than theirs with a LogError.  See logs/SCHEMA.md.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from controller.protocol import Diagnostics
from hil.cycle import CycleRecord, CycleTiming

SCHEMA_VERSION = 1
PACKAGE = f"hil.logs.v{SCHEMA_VERSION}"
CYCLE_MESSAGE = f"{PACKAGE}.Cycle"
FRAME_MESSAGE = f"{PACKAGE}.CanFrame"
EVENT_MESSAGE = f"{PACKAGE}.Event"
CYCLE_TOPIC = "/hil/cycle"
FRAME_TOPIC = "/hil/can"
EVENT_TOPIC = "/hil/event"

THETA_F_BASE = 1000      # theta_f_i has field number 1000 + i
THETA_G_BASE = 2000      # theta_g_i has field number 2000 + i
MAX_THETA = 999

# wire types and widths of the fixed-layout kinds
_KINDS: dict[str, tuple[int, str, str, int]] = {
    # kind: (wire type, struct code, numpy dtype, FieldDescriptorProto type)
    "double": (1, "d", "<f8", descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE),
    "sfixed64": (1, "q", "<i8", descriptor_pb2.FieldDescriptorProto.TYPE_SFIXED64),
    "fixed64": (1, "Q", "<u8", descriptor_pb2.FieldDescriptorProto.TYPE_FIXED64),
    "fixed32": (5, "I", "<u4", descriptor_pb2.FieldDescriptorProto.TYPE_FIXED32),
    "bool": (0, "B", "u1", descriptor_pb2.FieldDescriptorProto.TYPE_BOOL),
}


@dataclass(frozen=True, slots=True)
class Field:
    name: str
    number: int
    kind: str
    unit: str
    doc: str


CYCLE_FIELDS: tuple[Field, ...] = (
    Field("cycle", 1, "fixed64", "", "sample index k (0 at the first cycle of the run)"),
    Field("t_s", 2, "double", "s", "controller time t_k = k * period, as passed to step()"),
    Field("scheduled_ns", 3, "sfixed64", "ns", "deadline the loop aimed at (monotonic clock; 0 in simulation)"),
    Field("woke_ns", 4, "sfixed64", "ns", "when the loop woke (0 in simulation)"),
    Field("sensor_rx_ns", 5, "sfixed64", "ns", "when the SENSOR frame used this cycle arrived (0 in simulation)"),
    Field("command_tx_ns", 6, "sfixed64", "ns", "when the COMMAND frame left (0 in simulation)"),
    Field("compute_ns", 7, "sfixed64", "ns", "time inside controller.step (0 in simulation)"),
    Field("overrun", 8, "bool", "", "the cycle missed its slot"),
    Field("y_rad", 9, "double", "rad", "measurement y = x1 as the controller saw it"),
    Field("yd_rad", 10, "double", "rad", "reference y_d"),
    Field("yd_dot", 11, "double", "rad/s", "first derivative of y_d"),
    Field("yd_ddot", 12, "double", "rad/s^2", "second derivative of y_d"),
    Field("x_hat1_rad", 13, "double", "rad", "observer estimate of x1 used for this command"),
    Field("x_hat2_rad_s", 14, "double", "rad/s", "observer estimate of x2"),
    Field("x1_rad", 15, "double", "rad", "emulator's true x1 (NaN when unknown)"),
    Field("x2_rad_s", 16, "double", "rad/s", "emulator's true x2 (NaN when unknown)"),
    Field("f_hat", 17, "double", "rad/s^2", "f_hat(x_hat)"),
    Field("g_hat", 18, "double", "rad/(s^2 N)", "g_hat(x_hat), after the epsilon floor"),
    Field("u_c_n", 19, "double", "N", "certainty-equivalence force before the limit, eq. (11)"),
    Field("u_a", 20, "double", "", "robust H-infinity term s / r, eq. (12)"),
    Field("u_n", 21, "double", "N", "the command sent"),
    Field("s", 22, "double", "", "B^T P e, the measurable error that drives adaptation"),
    Field("status", 23, "fixed32", "", "controller.protocol.Status flags (SATURATED=1, G_FLOOR=2, "
          "G_PROJECTED=4, THETA_BOUNDED=8, NUMERICAL=16)"),
    Field("obs_err_rad", 24, "double", "rad", "observer output error y - x_hat1"),
)

# the reader's keys that are not plain CYCLE_FIELDS
DERIVED_KEYS = ("theta_f", "theta_g")


def theta_fields(n_f: int, n_g: int) -> tuple[Field, ...]:
    if not (0 <= n_f <= MAX_THETA and 0 <= n_g <= MAX_THETA):
        raise ValueError(f"n_theta_f and n_theta_g must be in 0..{MAX_THETA}, got {n_f}, {n_g}")
    return tuple(Field(f"theta_f_{i}", THETA_F_BASE + i, "double", "", f"adaptive parameter {i} of f_hat")
                 for i in range(n_f)) + tuple(
        Field(f"theta_g_{i}", THETA_G_BASE + i, "double", "", f"adaptive parameter {i} of g_hat")
        for i in range(n_g))


def cycle_fields(n_f: int, n_g: int) -> tuple[Field, ...]:
    return CYCLE_FIELDS + theta_fields(n_f, n_g)


def _varint(v: int) -> bytes:
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _tag(number: int, wire_type: int) -> bytes:
    return _varint((number << 3) | wire_type)


# --------------------------------------------------------------------------------------------
# Descriptors


def _field_proto(msg: descriptor_pb2.DescriptorProto, name: str, number: int, ftype: int,
                 type_name: str = "") -> None:
    f = msg.field.add()
    f.name, f.number, f.type = name, number, ftype
    f.label = descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL
    if type_name:
        f.type_name = type_name


@lru_cache(maxsize=64)
def file_descriptor(n_f: int, n_g: int) -> descriptor_pb2.FileDescriptorProto:
    T = descriptor_pb2.FieldDescriptorProto
    fd = descriptor_pb2.FileDescriptorProto(name=f"hil/logs/v{SCHEMA_VERSION}/log_f{n_f}_g{n_g}.proto",
                                            package=PACKAGE, syntax="proto3")
    cyc = fd.message_type.add(name="Cycle")
    for fl in cycle_fields(n_f, n_g):
        _field_proto(cyc, fl.name, fl.number, _KINDS[fl.kind][3])
    direction = fd.enum_type.add(name="Direction")
    for name, num in (("DIRECTION_UNSPECIFIED", 0), ("RX", 1), ("TX", 2)):
        direction.value.add(name=name, number=num)
    frame = fd.message_type.add(name="CanFrame")
    _field_proto(frame, "timestamp_ns", 1, T.TYPE_SFIXED64)
    _field_proto(frame, "arbitration_id", 2, T.TYPE_FIXED32)
    _field_proto(frame, "direction", 3, T.TYPE_ENUM, f".{PACKAGE}.Direction")
    _field_proto(frame, "is_extended_id", 4, T.TYPE_BOOL)
    _field_proto(frame, "data", 5, T.TYPE_BYTES)
    ev = fd.message_type.add(name="Event")
    _field_proto(ev, "timestamp_ns", 1, T.TYPE_SFIXED64)
    _field_proto(ev, "cycle", 2, T.TYPE_SFIXED64)
    _field_proto(ev, "source", 3, T.TYPE_STRING)
    _field_proto(ev, "kind", 4, T.TYPE_STRING)
    _field_proto(ev, "code", 5, T.TYPE_SFIXED64)
    _field_proto(ev, "message", 6, T.TYPE_STRING)
    return fd


def descriptor_set_bytes(n_f: int, n_g: int) -> bytes:
    """The schema record's data: a serialized FileDescriptorSet (what Foxglove expects)."""
    return descriptor_pb2.FileDescriptorSet(file=[file_descriptor(n_f, n_g)]).SerializeToString()


def message_classes(schema_data: bytes) -> dict[str, Any]:
    """Protobuf message classes (full name -> class) from a schema record's FileDescriptorSet."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    out = {}
    for f in fds.file:
        for m in f.message_type:
            full = f"{f.package}.{m.name}" if f.package else m.name
            out[full] = message_factory.GetMessageClass(pool.FindMessageTypeByName(full))
    return out


def proto_text(n_f: int, n_g: int) -> str:
    """The schema as .proto source, for the documentation (logs/SCHEMA.md)."""
    lines = ['syntax = "proto3";', f"package {PACKAGE};", "", "message Cycle {"]
    names = {"fixed64": "fixed64", "double": "double", "sfixed64": "sfixed64", "fixed32": "fixed32",
             "bool": "bool"}
    for fl in cycle_fields(n_f, n_g):
        unit = f" [{fl.unit}]" if fl.unit else ""
        lines.append(f"  {names[fl.kind]} {fl.name} = {fl.number};  // {fl.doc}{unit}")
    lines += ["}", "", "enum Direction {", "  DIRECTION_UNSPECIFIED = 0;", "  RX = 1;", "  TX = 2;", "}", "",
              "message CanFrame {",
              "  sfixed64 timestamp_ns = 1;   // bench monotonic clock [ns]",
              "  fixed32 arbitration_id = 2;",
              "  Direction direction = 3;",
              "  bool is_extended_id = 4;",
              "  bytes data = 5;",
              "}", "",
              "message Event {",
              "  sfixed64 timestamp_ns = 1;   // bench monotonic clock [ns]",
              "  sfixed64 cycle = 2;          // cycle the event belongs to, -1 if none",
              "  string source = 3;           // controller | plant | recorder | operator",
              "  string kind = 4;             // e.g. a hil.protocol.Fault name",
              "  sfixed64 code = 5;           // e.g. the Fault value",
              "  string message = 6;",
              "}"]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# Cycle: fixed-layout encoder and vectorised decoder


@dataclass(frozen=True)
class CycleLayout:
    n_f: int
    n_g: int
    fields: tuple[Field, ...]
    size: int                       # bytes of every encoded Cycle
    dtype: np.dtype                 # structured dtype over one encoded Cycle
    tag_positions: np.ndarray       # byte offsets of tag bytes
    tag_bytes: np.ndarray           # their expected values
    encode: Callable[[Any], bytes]  # CycleRecord -> bytes


def _fit(values: tuple[float, ...], n: int) -> tuple[float, ...]:
    """A theta vector of another length than declared: NaN-padded or cut (a growing network)."""
    if len(values) >= n:
        return tuple(values[:n])
    return tuple(values) + (math.nan,) * (n - len(values))


def _positions(record: Any) -> dict[str, int]:
    """NamedTuple field name -> its position."""
    return {name: i for i, name in enumerate(record._fields)}


@lru_cache(maxsize=64)
def cycle_layout(n_f: int, n_g: int) -> CycleLayout:
    fields = cycle_fields(n_f, n_g)
    fmt = ["<"]
    dt: list[tuple[str, str]] = []
    tag_pos: list[int] = []
    tag_val: list[int] = []
    args: list[str] = []
    off = 0
    # the value expressions, by field name, in terms of r (CycleRecord), tm, d, tr, yd, xh, tf,
    # tg; the generated code indexes the tuples (one pack call), the positions come from the
    # field names
    r_, tm_, d_ = _positions(CycleRecord), _positions(CycleTiming), _positions(Diagnostics)
    expr = {
        "cycle": f"r[{r_['cycle']}]", "t_s": f"d[{d_['t_s']}]",
        "scheduled_ns": f"tm[{tm_['scheduled_ns']}]", "woke_ns": f"tm[{tm_['woke_ns']}]",
        "sensor_rx_ns": f"tm[{tm_['sensor_rx_ns']}]", "command_tx_ns": f"tm[{tm_['command_tx_ns']}]",
        "compute_ns": f"tm[{tm_['compute_ns']}]", "overrun": f"1 if tm[{tm_['overrun']}] else 0",
        "y_rad": f"d[{d_['y_rad']}]", "yd_rad": "yd[0]", "yd_dot": "yd[1]", "yd_ddot": "yd[2]",
        "x_hat1_rad": "xh[0]", "x_hat2_rad_s": "xh[1]", "x1_rad": "x1", "x2_rad_s": "x2",
        "f_hat": f"d[{d_['f_hat']}]", "g_hat": f"d[{d_['g_hat']}]", "u_c_n": f"d[{d_['u_c_n']}]",
        "u_a": f"d[{d_['u_a']}]", "u_n": f"d[{d_['u_n']}]", "s": f"d[{d_['s']}]",
        "status": f"d[{d_['status']}]", "obs_err_rad": f"d[{d_['y_rad']}] - xh[0]",
    }
    for i in range(n_f):
        expr[f"theta_f_{i}"] = f"tf[{i}]"
    for i in range(n_g):
        expr[f"theta_g_{i}"] = f"tg[{i}]"
    for fl in fields:
        wt, code, npt, _ = _KINDS[fl.kind]
        tag = _tag(fl.number, wt)
        fmt.append(f"{len(tag)}s")
        args.append(repr(tag))
        dt.append((f"_tag_{fl.name}", f"V{len(tag)}"))
        for j, b in enumerate(tag):
            tag_pos.append(off + j)
            tag_val.append(b)
        off += len(tag)
        fmt.append(code)
        args.append(expr[fl.name])
        dt.append((fl.name, npt))
        off += struct.calcsize("<" + code)
    packer = struct.Struct("".join(fmt))
    src = (
        "def encode(r):\n"
        f"    tm = r[{r_['timing']}]; d = r[{r_['diag']}]; tr = r[{r_['truth']}]\n"
        "    x1, x2 = (nan, nan) if tr is None else tr\n"
        f"    yd = d[{d_['yd']}]; xh = d[{d_['x_hat']}]; tf = d[{d_['theta_f']}]; tg = d[{d_['theta_g']}]\n"
        f"    if len(tf) != {n_f}: tf = fit(tf, {n_f})\n"
        f"    if len(tg) != {n_g}: tg = fit(tg, {n_g})\n"
        f"    return pack({', '.join(args)})\n")
    ns: dict[str, Any] = {"pack": packer.pack, "nan": math.nan, "fit": _fit}
    exec(compile(src, f"<hil cycle encoder f{n_f} g{n_g}>", "exec"), ns)  # generated: one pack call
    dtype = np.dtype(dt)
    assert dtype.itemsize == packer.size == off
    return CycleLayout(n_f, n_g, fields, off, dtype, np.array(tag_pos, dtype=np.intp),
                       np.array(tag_val, dtype=np.uint8), ns["encode"])


# --------------------------------------------------------------------------------------------
# CanFrame and Event: small hand-written encoders (the layout of CanFrame is fixed per DLC)

DIRECTIONS = {"rx": 1, "tx": 2}
DIRECTION_NAMES = {1: "rx", 2: "tx", 0: "?"}
_FRAME_HEAD = struct.Struct("<1sq1sI1sB1sB1sB")
_FT1, _FT2, _FT3, _FT4, _FT5 = (_tag(1, 1), _tag(2, 5), _tag(3, 0), _tag(4, 0), _tag(5, 2))


def encode_frame(timestamp_ns: int, arbitration_id: int, data: bytes, direction: int,
                 is_extended_id: bool) -> bytes:
    """CanFrame with every field present; data up to 127 bytes (CAN FD has at most 64)."""
    return _FRAME_HEAD.pack(_FT1, timestamp_ns, _FT2, arbitration_id, _FT3, direction, _FT4,
                            1 if is_extended_id else 0, _FT5, len(data)) + bytes(data)


FRAME_HEAD_SIZE = _FRAME_HEAD.size


def frame_dtype(dlc: int) -> np.dtype:
    fields = [("_t1", "V1"), ("timestamp_ns", "<i8"), ("_t2", "V1"), ("arbitration_id", "<u4"),
              ("_t3", "V1"), ("direction", "u1"), ("_t4", "V1"), ("is_extended_id", "u1"),
              ("_t5", "V1"), ("dlc", "u1")]
    if dlc:
        fields.append(("data", f"V{dlc}"))
    return np.dtype(fields)


FRAME_TAGS = {0: _FT1[0], 9: _FT2[0], 14: _FT3[0], 16: _FT4[0], 18: _FT5[0]}
