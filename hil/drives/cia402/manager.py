"""The controller's side of a CiA 402 axis: a CANopen manager built on the `canopen` library.

Bring-up (``Cia402Manager.bring_up``), all with the library's NMT master, SDO client and PDO
maps, while its notifier thread receives:

1. NMT reset node, wait for each node's boot-up, NMT pre-operational;
2. SDO upload of device type 0x1000 (profile 402 resp. 406), identity 0x1018, 0x6502
   (cyclic synchronous torque supported), rated torque 0x6076, encoder resolution 0x6001;
3. SDO download of the drive's settings: 0x6060 = 10, max torque 0x6072, torque slope 0x6087
   (the quick-stop ramp), 0x6007 = 1 (heartbeat loss -> fault), heartbeat consumer 0x1016
   (the manager's node id and the consumer time), producer heartbeats 0x1017;
4. the PDO maps by SDO: drive RPDO1 = controlword 0x6040 + target torque 0x6071, TPDO1 =
   statusword 0x6041 + position 0x6064, TPDO2 = velocity 0x606C + torque 0x6077 + error
   code 0x603F, encoder TPDO1 = position value 0x6004, all transmission type 1 (every SYNC);
   the others disabled; then NMT start;
5. the power state machine by SDO: a drive in Fault stops the bring-up with its error code
   (a fault reset is sent only when asked: ``rearm=True``); Shutdown -> Ready to switch on,
   Switch on -> Switched on, Enable operation -> Operation enabled, each read back from
   the statusword.

Then the notifier stops and the runner owns the bus: per cycle it sends SYNC (with a counter
1..240) and RPDO1 and unpacks the TPDOs with layouts compiled from the library's PDO maps
(``pdo.PdoLayout``); every other frame (EMCY, heartbeats, SDO) goes to the library through
``feed`` (``Network.notify``), so EMCY is consumed by the library's EmcyConsumer.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

import can
import canopen
from canopen.emcy import EmcyError
from canopen.sdo import SdoAbortedError, SdoCommunicationError, SdoVariable

from hil.drives.cia402 import profile as P
from hil.drives.cia402.pdo import PdoLayout, maps_of
from hil.drives.cia402.scaling import Cia402Params, counts_to_angle, force_to_permille
from hil.errors import HilError

S = P.DriveState
T = TypeVar("T")

# The PDO maps the manager writes by SDO (all transmission type 1: every SYNC). 0x2002, the
# emulator's SYNC counter, is mapped only when the node has it (the emulator; lockstep).
PDO_PLAN: dict[str, dict[int, tuple[int, ...]]] = {
    "drive RPDO": {1: (P.CONTROLWORD, P.TARGET_TORQUE)},
    "drive TPDO": {1: (P.STATUSWORD, P.POSITION_ACTUAL, P.SAMPLE_COUNTER),
                   2: (P.VELOCITY_ACTUAL, P.TORQUE_ACTUAL, P.ERROR_CODE)},
    "encoder TPDO": {1: (P.ENC_POSITION, P.SAMPLE_COUNTER)},
}
# What bring-up reads and writes by SDO (index, sub, what)
SDO_PLAN: tuple[tuple[str, int, int, str], ...] = (
    ("both", P.DEVICE_TYPE, 0, "read: profile 402 / 406"),
    ("both", P.IDENTITY, 0, "read: vendor, product, revision, serial"),
    ("drive", P.SUPPORTED_MODES, 0, "read: bit 9 (cyclic synchronous torque) required"),
    ("drive", P.RATED_TORQUE, 0, "read: scales 0x6071"),
    ("drive", P.ENCODER_RESOLUTION, 1, "read: motor position/velocity in rad (optional)"),
    ("encoder", P.ENC_UNITS_PER_REV, 0, "read: scales 0x6004"),
    ("drive", P.MODES_OF_OPERATION, 0, "write 10 (cyclic synchronous torque)"),
    ("drive", P.MAX_TORQUE, 0, "write: the torque limit"),
    ("drive", P.TORQUE_SLOPE, 0, "write: the quick-stop / fault ramp"),
    ("drive", P.ABORT_CONNECTION_OPTION, 0, "write 1: heartbeat loss -> fault"),
    ("drive", P.CONSUMER_HEARTBEAT, 1, "write: (manager id << 16) + consumer time [ms]"),
    ("both", P.PRODUCER_HEARTBEAT, 0, "write: heartbeat period [ms]"),
    ("both", P.SYNC_OVERFLOW, 0, "write 240 (SYNC counter 1..240), when present"),
    ("drive", P.CONTROLWORD, 0, "write 0x06, 0x07, 0x0F (bring-up); 0x80 only with --rearm"),
    ("drive", P.STATUSWORD, 0, "read back after each controlword"),
)


class DriveError(HilError):
    """A CiA 402 axis could not be brought up, or faulted; the message says which node and why."""


@dataclass(frozen=True, slots=True)
class Identity:
    vendor_id: int
    product_code: int
    revision: int
    serial: int

    def __str__(self) -> str:
        return (f"vendor 0x{self.vendor_id:08X}, product 0x{self.product_code:08X}, revision "
                f"0x{self.revision:08X}, serial {self.serial}")


@dataclass
class EmcyLog:
    """EMCY frames consumed by the library, as (node id, code, register, text)."""

    entries: list[tuple[int, int, int, str]] = field(default_factory=list)

    def callback(self, node_id: int) -> Callable[[EmcyError], None]:
        def on(err: EmcyError) -> None:
            self.entries.append((node_id, err.code, err.register, err.get_desc()))
        return on


def _sdo(what: str, node_id: int | None, fn: Callable[[], T]) -> T:
    """fn's SDO transfer, its failure as a DriveError naming the node (canopen types a node's
    id as optional; the manager's nodes always have one)."""
    try:
        return fn()
    except SdoAbortedError as e:
        raise DriveError(f"node {node_id}: SDO {what} refused: {e}") from None
    except SdoCommunicationError as e:
        raise DriveError(f"node {node_id}: SDO {what}: no answer ({e})") from None


def _variable(node: canopen.RemoteNode, index: int, sub: int = 0) -> SdoVariable:
    """The SDO variable index:sub (sub 0 of a plain variable is the variable itself)."""
    entry = node.sdo[index]
    return entry if isinstance(entry, SdoVariable) else entry[sub]


def _label(index: int, sub: int) -> str:
    return f"0x{index:04X}" + (f":{sub}" if sub else "")


def _upload(node: canopen.RemoteNode, index: int, sub: int = 0) -> int:
    """An integer object read by SDO (DriveError naming the node and object if it fails)."""
    var = _variable(node, index, sub)
    return int(_sdo(f"upload {_label(index, sub)}", node.id, lambda: var.raw))


def _download(node: canopen.RemoteNode, index: int, sub: int, value: int) -> None:
    """An integer object written by SDO (DriveError naming the node, object and value)."""
    var = _variable(node, index, sub)

    def write() -> None:
        var.raw = value
    _sdo(f"download {_label(index, sub)} = {value}", node.id, write)


def _on_boot_up(ev: threading.Event) -> Callable[[int], None]:
    """A heartbeat callback that sets ev on the boot-up (NMT state 0)."""
    def on(state: int) -> None:
        if state == 0:
            ev.set()
    return on


class Cia402Manager:
    """One drive + one encoder; see the module docstring."""

    def __init__(self, bus: can.BusABC, params: Cia402Params, *, sdo_timeout_s: float = 1.0
                 ) -> None:
        self.params = params
        self.bus = bus
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = 0.05
        self.drive = canopen.RemoteNode(params.drive_node_id, str(P.DRIVE_EDS))
        self.encoder = canopen.RemoteNode(params.encoder_node_id, str(P.ENCODER_EDS))
        for node in (self.drive, self.encoder):
            node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
            node.sdo.MAX_RETRIES = 2
            self.network.add_node(node)
        self.emcy = EmcyLog()
        self.drive.emcy.add_callback(self.emcy.callback(params.drive_node_id))
        self.encoder.emcy.add_callback(self.emcy.callback(params.encoder_node_id))
        self.identity: dict[int, Identity] = {}
        self.rated_torque_mnm = 0
        self.units_per_rev = 0
        self.rpdo: PdoLayout | None = None
        self.tpdo1: PdoLayout | None = None
        self.tpdo2: PdoLayout | None = None
        self.enc_tpdo: PdoLayout | None = None
        self.hot_ids: frozenset[int] = frozenset()
        self.has_counter = False
        self.increments_per_rev = 0
        self.transitions: list[str] = []

    # ------------------------------------------------------------------ bring-up
    def bring_up(self, consumer_time_ms: int, *, rearm: bool = False, lockstep: bool = False,
                 boot_timeout_s: float = 10.0) -> None:
        """Steps 1-5 of the module docstring; DriveError with the reason if any fails."""
        net = self.network
        net.connect()
        try:
            self._reset(boot_timeout_s)
            self._identify()
            self._configure(consumer_time_ms)
            self._map_pdos(lockstep)
            for node in (self.drive, self.encoder):
                node.nmt.state = "OPERATIONAL"
            self._enable(rearm)
        finally:
            self.stop_notifier()

    def start_notifier(self) -> None:
        """The library's receive thread again (SDO needs it), e.g. for the bring-down."""
        if self.network.notifier is None:
            self.network.notifier = can.Notifier(self.bus, self.network.listeners,
                                                 self.network.NOTIFIER_CYCLE)

    def stop_notifier(self) -> None:
        if self.network.notifier is not None:
            self.network.notifier.stop(self.network.NOTIFIER_SHUTDOWN_TIMEOUT)
            self.network.notifier = None

    def _reset(self, timeout_s: float) -> None:
        booted = {self._id(n): threading.Event() for n in (self.drive, self.encoder)}
        for node in (self.drive, self.encoder):
            node.nmt.add_heartbeat_callback(_on_boot_up(booted[self._id(node)]))
        for node in (self.drive, self.encoder):
            node.nmt.state = "RESET"
        deadline = time.monotonic() + timeout_s
        for node_id, ev in booted.items():
            if not ev.wait(max(deadline - time.monotonic(), 0.0)):
                raise DriveError(f"node {node_id}: no boot-up within {timeout_s:g} s of NMT reset "
                                 "(wiring, bit rate, node id?)")
        for node in (self.drive, self.encoder):
            node.nmt.state = "PRE-OPERATIONAL"

    def _identify(self) -> None:
        for node, profile in ((self.drive, P.PROFILE_DRIVE), (self.encoder, P.PROFILE_ENCODER)):
            dt = _upload(node, P.DEVICE_TYPE)
            if P.profile_of(dt) != profile:
                raise DriveError(f"node {node.id}: device type 0x{dt:08X} is profile "
                                 f"{P.profile_of(dt)}, expected {profile}")
            self.identity[self._id(node)] = Identity(*(_upload(node, P.IDENTITY, s)
                                                       for s in (1, 2, 3, 4)))
        d = self.drive
        modes = _upload(d, P.SUPPORTED_MODES)
        if not modes & P.SUPPORTS_CST:
            raise DriveError(f"node {d.id}: 0x6502 = 0x{modes:08X}: cyclic synchronous torque "
                             "(bit 9) not supported")
        self.rated_torque_mnm = _upload(d, P.RATED_TORQUE)
        if self.rated_torque_mnm <= 0:
            raise DriveError(f"node {d.id}: rated torque 0x6076 is {self.rated_torque_mnm}")
        try:   # optional: motor position/velocity in rad need the increments per revolution
            inc = int(_variable(d, P.ENCODER_RESOLUTION, 1).raw)
            revs = int(_variable(d, P.ENCODER_RESOLUTION, 2).raw)
            self.increments_per_rev = inc // revs if revs else 0
        except (SdoAbortedError, SdoCommunicationError, KeyError):
            self.increments_per_rev = 0
        e = self.encoder
        self.units_per_rev = _upload(e, P.ENC_UNITS_PER_REV)
        if self.units_per_rev < 2:
            raise DriveError(f"node {e.id}: 0x6001 measuring units per revolution is "
                             f"{self.units_per_rev}")

    def _configure(self, consumer_time_ms: int) -> None:
        p, d = self.params, self.drive
        if not 0 < consumer_time_ms <= 0xFFFF:
            raise DriveError(f"heartbeat consumer time must be in 1..65535 ms, got "
                             f"{consumer_time_ms}")
        writes = ((P.MODES_OF_OPERATION, 0, P.MODE_CST), (P.MAX_TORQUE, 0, p.max_torque_permille),
                  (P.TORQUE_SLOPE, 0, p.torque_slope_permille_s),
                  (P.ABORT_CONNECTION_OPTION, 0, 1),
                  (P.CONSUMER_HEARTBEAT, 1, p.manager_node_id << 16 | consumer_time_ms))
        for index, sub, value in writes:
            _download(d, index, sub, value)
        for node in (self.drive, self.encoder):
            _download(node, P.PRODUCER_HEARTBEAT, 0, p.heartbeat_period_ms)
            if P.SYNC_OVERFLOW in node.object_dictionary:
                _download(node, P.SYNC_OVERFLOW, 0, 240)

    @staticmethod
    def _id(node: canopen.RemoteNode) -> int:
        """canopen types a node's id as optional; the manager's nodes are made with one."""
        assert node.id is not None
        return node.id

    def _map_pdos(self, lockstep: bool) -> None:
        d, e = self.drive, self.encoder
        extra: tuple[int, ...] = ()
        self.has_counter = all(self._has(node, P.SAMPLE_COUNTER) for node in (d, e))
        if self.has_counter:   # the emulator's 0x2002 tells which SYNC a TPDO answers
            extra = (P.SAMPLE_COUNTER,)
        elif lockstep:
            raise DriveError(f"nodes {d.id}/{e.id}: lockstep needs the emulator's SYNC counter "
                             "object 0x2002 (a real drive runs in real time)")
        def maps(name: str) -> dict[int, tuple[int, ...]]:
            return {n: tuple(o for o in objs if o != P.SAMPLE_COUNTER or extra)
                    for n, objs in PDO_PLAN[name].items()}

        plan = ((d.rpdo, maps("drive RPDO")), (d.tpdo, maps("drive TPDO")),
                (e.tpdo, maps("encoder TPDO")))
        for pdos, wanted in plan:
            node_id = pdos.node.id
            _sdo("upload of the PDO configuration", node_id, pdos.read)
            for number, pdo_map in maps_of(pdos).items():
                pdo_map.clear()
                objects = wanted.get(number, ())
                for index in objects:
                    pdo_map.add_variable(index)
                pdo_map.enabled = bool(objects)
                pdo_map.trans_type = 1
                if pdo_map.cob_id is None or not pdo_map.cob_id:
                    pdo_map.cob_id = pdo_map.predefined_cob_id
            _sdo("download of the PDO mapping", node_id, pdos.save)
        self.rpdo = PdoLayout.of(maps_of(d.rpdo)[1])
        self.tpdo1 = PdoLayout.of(maps_of(d.tpdo)[1])
        self.tpdo2 = PdoLayout.of(maps_of(d.tpdo)[2])
        self.enc_tpdo = PdoLayout.of(maps_of(e.tpdo)[1])
        self.hot_ids = frozenset({self.tpdo1.cob_id, self.tpdo2.cob_id, self.enc_tpdo.cob_id})

    @staticmethod
    def _has(node: canopen.RemoteNode, index: int) -> bool:
        try:
            node.sdo[index].raw
        except (SdoAbortedError, SdoCommunicationError, KeyError):
            return False
        return True

    def statusword(self) -> int:
        return _upload(self.drive, P.STATUSWORD)

    def controlword(self, cw: int) -> None:
        _download(self.drive, P.CONTROLWORD, 0, cw)

    def _enable(self, rearm: bool, timeout_s: float = 2.0) -> None:
        state = P.decode_statusword(self.statusword())
        if state in (S.FAULT, S.FAULT_REACTION_ACTIVE):
            code = _upload(self.drive, P.ERROR_CODE)
            if not rearm:
                raise DriveError(f"node {self.drive.id}: drive is in Fault, error code 0x{code:04X}"
                                 " (fault reset only on an explicit re-arm: --rearm)")
            self.controlword(0x00)
            self.controlword(P.CW_FAULT_RESET)
            self._expect(S.SWITCH_ON_DISABLED, "fault reset", timeout_s)
        elif state is S.OPERATION_ENABLED or state is S.SWITCHED_ON or \
                state is S.READY_TO_SWITCH_ON or state is S.QUICK_STOP_ACTIVE:
            self.controlword(P.CW_DISABLE_VOLTAGE)   # start from a known state
            self._expect(S.SWITCH_ON_DISABLED, "disable voltage", timeout_s)
        for cw, want, name in ((P.CW_SHUTDOWN, S.READY_TO_SWITCH_ON, "shutdown"),
                               (P.CW_SWITCH_ON, S.SWITCHED_ON, "switch on"),
                               (P.CW_ENABLE_OPERATION, S.OPERATION_ENABLED, "enable operation")):
            self.controlword(cw)
            self._expect(want, name, timeout_s)

    def _expect(self, want: P.DriveState, after: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            sw = self.statusword()
            got = P.decode_statusword(sw)
            if got is want:
                self.transitions.append(f"{after} -> {want.name}")
                return
            if time.monotonic() > deadline:
                raise DriveError(f"node {self.drive.id}: after {after} the statusword is "
                                 f"0x{sw:04X} ({got.name}), expected {want.name}")
            time.sleep(0.01)

    # ------------------------------------------------------------------ per cycle
    @staticmethod
    def sync_frame(counter: int) -> tuple[int, bytes]:
        return P.SYNC_ID, bytes((counter,))

    def command_frame(self, force_n: float, cw: int = P.CW_ENABLE_OPERATION
                      ) -> tuple[int, bytes, bool]:
        """RPDO1: controlword + target torque for force_n -> (cob id, data, clamped?)."""
        p = self.params
        permille, clamped = force_to_permille(force_n, self.rated_torque_mnm,
                                              p.max_torque_permille, p)
        assert self.rpdo is not None
        return self.rpdo.cob_id, self.rpdo.pack(cw, permille), clamped

    def angle_rad(self, counts: int) -> float:
        return counts_to_angle(counts, self.units_per_rev)

    def heartbeat_frame(self) -> tuple[int, bytes]:
        return P.HEARTBEAT_BASE + self.params.manager_node_id, b"\x05"

    def feed(self, can_id: int, data: bytes, t_s: float) -> None:
        """A frame that is not one of the cycle's TPDOs: to the library (EMCY, heartbeat...)."""
        self.network.notify(can_id, bytearray(data), t_s)

    def nmt_frame(self, command: int) -> tuple[int, bytes]:
        """NMT command to both nodes (0x80 pre-operational, 0x02 stop, 0x01 start)."""
        return P.NMT_ID, bytes((command, 0))

    def close(self) -> None:
        self.stop_notifier()
        for node in (self.drive, self.encoder):
            node.remove_network()
        self.network.bus = None


__all__ = ["Cia402Manager", "DriveError", "Identity"]
