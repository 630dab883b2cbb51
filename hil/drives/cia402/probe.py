"""Find the CANopen nodes on a bus and say what they are (``hil actuator probe``).

With the `canopen` library only: the node scanner's SDO request to every node id (or just
``node_ids``), plus whatever heartbeats, boot-ups, EMCY or PDOs arrive while listening; then
per node an SDO upload of device type 0x1000, identity 0x1018, error register 0x1001, the
device name 0x1008 when it has one, and for a CiA 402 drive the statusword 0x6041. The NMT
state comes from the node's heartbeat (none within the listening time: "no heartbeat").
Nothing is written to any node.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from hil.drives.cia402 import profile as P


@dataclass(frozen=True)
class NodeInfo:
    node_id: int
    device_type: str
    profile: int
    vendor_id: str
    product_code: str
    revision: str
    serial: int
    error_register: str
    nmt_state: str
    cia402_state: str | None
    name: str | None

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def _u32(data: bytes) -> int:
    return int(struct.unpack("<I", bytes(data[:4]).ljust(4, b"\0"))[0])


def _upload(node: canopen.RemoteNode, index: int, sub: int = 0) -> bytes | None:
    try:
        return bytes(node.sdo.upload(index, sub))
    except (SdoAbortedError, SdoCommunicationError):
        return None


def probe(bus: can.BusABC, node_ids: Sequence[int] | None = None, *, listen_s: float = 0.5,
          sdo_timeout_s: float = 0.3) -> list[NodeInfo]:
    """The nodes that answer on ``bus`` (a python-can bus), sorted by node id."""
    net = canopen.Network(bus)
    net.NOTIFIER_CYCLE = 0.05
    net.connect()
    nodes: dict[int, canopen.RemoteNode] = {}
    try:
        wanted = list(range(1, 128)) if node_ids is None else list(node_ids)
        for nid in wanted:
            node = canopen.RemoteNode(nid, canopen.ObjectDictionary())
            node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
            net.add_node(node)
            nodes[nid] = node
        if node_ids is None:
            net.scanner.search()
        else:
            for nid in wanted:
                net.send_message(P.SDO_RX_BASE + nid, b"\x40\x00\x10\x00\x00\x00\x00\x00")
        time.sleep(listen_s)   # scanner answers, heartbeats
        found = sorted(set(net.scanner.nodes) & set(wanted))
        out = []
        for nid in found:
            info = _describe(nid, nodes[nid])
            if info is not None:
                out.append(info)
        return out
    finally:
        for node in nodes.values():
            node.remove_network()
        if net.notifier is not None:
            net.notifier.stop(net.NOTIFIER_SHUTDOWN_TIMEOUT)
        net.bus = None


def _describe(node_id: int, node: canopen.RemoteNode) -> NodeInfo | None:
    dt_raw = _upload(node, P.DEVICE_TYPE)
    if dt_raw is None:
        return None
    dt = _u32(dt_raw)
    ident = [_upload(node, P.IDENTITY, s) for s in (1, 2, 3, 4)]
    ids = [None if v is None else _u32(v) for v in ident]
    er = _upload(node, P.ERROR_REGISTER)
    name = _upload(node, 0x1008)
    state = None
    if P.profile_of(dt) == P.PROFILE_DRIVE:
        sw = _upload(node, P.STATUSWORD)
        if sw is not None and len(sw) >= 2:
            value = int(struct.unpack("<H", sw[:2])[0])
            try:
                state = f"{P.decode_statusword(value).name} (statusword 0x{value:04X})"
            except ValueError:
                state = f"unknown (statusword 0x{value:04X})"
    ts = node.nmt.timestamp
    nmt = node.nmt.state if ts is not None else "no heartbeat"

    def hex32(v: int | None) -> str:
        return "-" if v is None else f"0x{v:08X}"

    return NodeInfo(
        node_id, f"0x{dt:08X}", P.profile_of(dt), hex32(ids[0]), hex32(ids[1]), hex32(ids[2]),
        -1 if ids[3] is None else ids[3],
        "-" if er is None else f"0x{er[0]:02X}", nmt, state,
        None if name is None else name.decode("latin-1", "replace").rstrip("\0"))


def format_table(infos: Sequence[NodeInfo]) -> list[str]:
    head = (f"{'node':>4}  {'device type':<11} {'profile':>7}  {'vendor':<10} {'product':<10} "
            f"{'revision':<10} {'serial':>6}  {'err reg':<7} {'NMT':<16} CiA 402 state / name")
    lines = [head, "-" * len(head)]
    for i in infos:
        extra = i.cia402_state or ""
        if i.name:
            extra = f"{extra}  {i.name}" if extra else i.name
        lines.append(f"{i.node_id:>4}  {i.device_type:<11} {i.profile:>7}  {i.vendor_id:<10} "
                     f"{i.product_code:<10} {i.revision:<10} {i.serial:>6}  {i.error_register:<7} "
                     f"{i.nmt_state:<16} {extra}")
    return lines
