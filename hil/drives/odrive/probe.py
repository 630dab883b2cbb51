"""Find the ODrive axes on a bus and say what they are (``hil actuator probe --actuator odrive``).

Listens for CANSimple heartbeats (cmd 0x01: axis error, axis state) of every node id (or
just ``node_ids``) and asks each axis seen, and each id asked for, for Get_Version (cmd 0x00):
an RTR frame, as ODrive's documentation says, and a 0-byte data frame (the emulated ODrive
answers that one: the bench's transport drops remote frames). Firmware 0.5.x has no
Get_Version, so an axis without an answer says "no Get_Version answer". Nothing that changes
an axis is sent.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import can

from hil.drives.odrive import protocol as P


@dataclass(frozen=True)
class AxisInfo:
    node_id: int
    axis_state: str
    axis_error: str
    hardware: str | None      # "3.6 (variant 56)"
    firmware: str | None      # "0.5.6"
    protocol_version: int | None

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def probe(bus: can.BusABC, node_ids: Sequence[int] | None = None, *,
          listen_s: float = 0.5) -> list[AxisInfo]:
    """The axes that sent a heartbeat or answered Get_Version within listen_s, by node id."""
    beats: dict[int, P.Heartbeat] = {}
    versions: dict[int, dict[str, float]] = {}
    asked: set[int] = set()
    wanted = set(node_ids) if node_ids else None

    def ask(node: int) -> None:
        asked.add(node)
        aid = P.arbitration_id(node, P.Cmd.GET_VERSION)
        bus.send(can.Message(arbitration_id=aid, is_remote_frame=True, dlc=8, is_extended_id=False))
        bus.send(can.Message(arbitration_id=aid, data=b"", is_extended_id=False))

    for node in sorted(wanted or ()):
        ask(node)
    end = time.monotonic() + listen_s
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            continue
        node, cmd = P.split_id(msg.arbitration_id)
        if wanted is not None and node not in wanted:
            continue
        try:
            if cmd == P.Cmd.HEARTBEAT:
                beats[node] = P.decode_heartbeat(bytes(msg.data))
                if node not in asked:
                    ask(node)
            elif cmd == P.Cmd.GET_VERSION and len(msg.data) == 8:
                versions[node] = P.decode(P.Cmd.GET_VERSION, bytes(msg.data))
        except Exception:   # a frame of another protocol on the same id: not an ODrive axis
            continue
    out = []
    for node in sorted(set(beats) | set(versions)):
        h, v = beats.get(node), versions.get(node)
        out.append(AxisInfo(
            node, P.state_name(h.axis_state) if h else "no heartbeat",
            P.error_names(h.axis_error) if h else "-",
            None if v is None else f"{int(v['Hw_Version_Major'])}.{int(v['Hw_Version_Minor'])} "
                                   f"(variant {int(v['Hw_Version_Variant'])})",
            None if v is None else f"{int(v['Fw_Version_Major'])}.{int(v['Fw_Version_Minor'])}."
                                   f"{int(v['Fw_Version_Revision'])}"
                                   + (" (unreleased)" if v["Fw_Version_Unreleased"] else ""),
            None if v is None else int(v["Protocol_Version"])))
    return out


def format_table(infos: Sequence[AxisInfo]) -> list[str]:
    rows = [f"{'node':>4}  {'axis state':<22} {'axis error':<24} {'hardware':<16} firmware"]
    for i in infos:
        rows.append(f"{i.node_id:>4}  {i.axis_state:<22} {i.axis_error:<24} "
                    f"{i.hardware or '-':<16} {i.firmware or 'no Get_Version answer'}")
    return rows
