"""Find the moteus servos on a CAN FD bus and say what they are (``hil actuator probe
--actuator moteus``).

One query of the identification registers - model number 0x100, firmware version 0x101,
register map version 0x102, multiplex id 0x110, serial number 0x120-0x122 - plus mode, fault,
voltage and temperature, built by the `moteus` library and sent to the broadcast id 0x7F (or
to each id asked for); every servo that answers is listed. Nothing is written.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import moteus
from moteus import multiplex as mp

from hil.drives.moteus.drive import ParseInput, frame_of
from hil.drives.moteus.registers import Mode, Reg, fault_text, split_id
from hil.drives.moteus.scaling import BROADCAST_ID, CLIENT_ID
from hil.transport import CAN_EFF_FLAG, FrameTransport

IDENT = {Reg.MODE: mp.INT8, Reg.VOLTAGE: mp.F32, Reg.TEMPERATURE: mp.F32, Reg.FAULT: mp.INT8,
         Reg.MODEL_NUMBER: mp.INT32, Reg.FIRMWARE_VERSION: mp.INT32,
         Reg.REGISTER_MAP_VERSION: mp.INT32, Reg.MULTIPLEX_ID: mp.INT8,
         Reg.SERIAL_NUMBER1: mp.INT32, Reg.SERIAL_NUMBER2: mp.INT32, Reg.SERIAL_NUMBER3: mp.INT32}


@dataclass(frozen=True)
class ServoInfo:
    servo_id: int
    model: str
    firmware: str
    register_map: int | None
    serial: str
    mode: str
    fault: str
    voltage_v: float | None
    temperature_c: float | None

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def _int(values: dict[int, object], reg: Reg) -> int | None:
    v = values.get(int(reg))
    return None if v is None or v != v else int(v)  # type: ignore[call-overload]


def _info(servo_id: int, values: dict[int, object]) -> ServoInfo:
    fw = _int(values, Reg.FIRMWARE_VERSION)
    serial = [_int(values, r) for r in (Reg.SERIAL_NUMBER1, Reg.SERIAL_NUMBER2, Reg.SERIAL_NUMBER3)]
    mode = _int(values, Reg.MODE)
    fault = _int(values, Reg.FAULT) or 0
    model = _int(values, Reg.MODEL_NUMBER)
    volt, temp = values.get(int(Reg.VOLTAGE)), values.get(int(Reg.TEMPERATURE))
    return ServoInfo(
        servo_id, "?" if model is None else f"0x{model:04x}",
        "?" if fw is None else f"{fw >> 16 & 0xFF}.{fw >> 8 & 0xFF}.{fw & 0xFF} (0x{fw:06x})",
        _int(values, Reg.REGISTER_MAP_VERSION),
        "?" if None in serial else "".join(f"{s & 0xFFFFFFFF:08x}" for s in serial),  # type: ignore[operator]
        "?" if mode is None else f"{mode} ({Mode(mode).name if mode in Mode._value2member_map_ else 'unknown'})",
        "none" if not fault else fault_text(fault),
        None if volt is None else float(volt), None if temp is None else float(temp))  # type: ignore[arg-type]


def probe(io: FrameTransport, servo_ids: Sequence[int] | None = None, *,
          listen_s: float = 0.5) -> list[ServoInfo]:
    """The servos that answer on ``io`` (a CAN FD transport with 29-bit ids), by id."""
    found: dict[int, ServoInfo] = {}
    for target in (servo_ids or (BROADCAST_ID,)):
        cmd = moteus.Controller(id=target, source_can_id=CLIENT_ID).make_custom_query(IDENT)
        io.send(*frame_of(cmd), time.monotonic_ns() + 20_000_000)
        until = time.monotonic() + listen_s
        while (left := until - time.monotonic()) > 0:
            rx = io.recv(left)
            if rx is None or not rx.arbitration_id & CAN_EFF_FLAG:
                continue
            src, dst, reply, _ = split_id(rx.arbitration_id)
            if dst != CLIENT_ID or reply or (target != BROADCAST_ID and src != target):
                continue
            try:
                values = cmd.parse(ParseInput(rx.arbitration_id & 0x1FFFFFFF, rx.data)).values
            except Exception:   # noqa: BLE001 - a frame that is not a moteus reply is skipped
                continue
            if int(Reg.MODEL_NUMBER) in values:
                found[src] = _info(src, values)
            if target != BROADCAST_ID and src in found:
                break
    return [found[k] for k in sorted(found)]


def format_table(infos: Sequence[ServoInfo]) -> list[str]:
    rows = [("id", "model", "firmware", "map", "serial", "mode", "fault", "V", "degC")]
    for i in infos:
        rows.append((str(i.servo_id), i.model, i.firmware, str(i.register_map), i.serial, i.mode,
                     i.fault, "?" if i.voltage_v is None else f"{i.voltage_v:.1f}",
                     "?" if i.temperature_c is None else f"{i.temperature_c:.1f}"))
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    return ["  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in rows]
