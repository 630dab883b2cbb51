"""The emulated CiA 402 servo drive and CiA 406 encoder: `canopen` LocalNodes on one network.

Their object dictionaries are the shipped EDS files; the `canopen` library answers SDO
(expedited and segmented), NMT commands and produces the heartbeat (0x1017) and EMCY. What
is added here is what a device does with its objects:

* NMT reset node / reset communication: the objects return to their defaults, a boot-up
  frame goes out and the node enters pre-operational (the library's NmtSlave sends it).
  PDOs are exchanged only in operational; the PDO maps are read back from the objects the
  manager wrote by SDO when the node enters operational (or on the next SYNC after a write).
* SYNC (0x080, optional counter 1..240): RPDOs received since the last SYNC take effect
  (transmission type 0..240; 254/255 take effect at once), the plant advances one period
  under the drive's force, is sampled, and every synchronous TPDO goes out. A SYNC whose
  counter repeats the last one only re-sends the TPDOs (a lockstep manager's retry).
* The drive: the CiA 402 power state machine (``profile.transition``) driven by the
  controlword 0x6040 (SDO or RPDO); torque only in Operation enabled with 0x6060 = 10, the
  target torque 0x6071 clamped to 0x6072 (statusword bit 11 "internal limit active" when it
  clamps); quick stop and fault reactions ramp the torque to zero at 0x6087; a fault (an
  injected one, or a heartbeat consumer timeout with 0x6007 = 1) sends EMCY with its error
  code and error register, sets 0x603F and the fault bit, and is latched until a fault reset
  (rising edge of controlword bit 7), which sends the EMCY "error reset".
* The heartbeat consumer 0x1016 (node id << 16 | time in ms) watches the manager's
  heartbeat from the first one received on; its clock is the runner's.

Everything runs in the caller's thread: the runner feeds every received frame to ``feed``
and calls ``poll(now_ns)``; nothing here reads a clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import canopen
from canopen.sdo import SdoAbortedError

from hil.drives.cia402 import profile as P
from hil.drives.cia402.pdo import PdoLayout, maps_of
from hil.drives.cia402.scaling import Cia402Params, angle_to_counts, permille_to_force
from plant_emulator.emulation import Emulation, PlantState
from plant_emulator.pendulum import cart_acceleration

S = P.DriveState
Send = Callable[[int, bytes], object]
Data = bytes | bytearray             # what the library passes to a subscriber (it only reads it)
ABORT_VALUE_RANGE = 0x06090030
INCREMENTS_PER_REV = 65536          # 0x608F default


def _decode(node: canopen.LocalNode, index: int, sub: int, data: bytes) -> int:
    obj = node.object_dictionary[index]
    if not isinstance(obj, canopen.objectdictionary.ODVariable):
        obj = obj[sub]
    return int(obj.decode_raw(data))


def _store(node: canopen.LocalNode, index: int, sub: int, value: int) -> None:
    """Set an object's value without running the write callbacks (device-internal)."""
    obj = node.object_dictionary[index]
    if not isinstance(obj, canopen.objectdictionary.ODVariable):
        obj = obj[sub]
    node.data_store.setdefault(index, {})[sub] = obj.encode_raw(value)


def _value(node: canopen.LocalNode, index: int, sub: int = 0) -> int:
    return _decode(node, index, sub, node.get_data(index, sub))


class _PdoSet:
    """One node's PDOs compiled from its own mapping objects."""

    def __init__(self) -> None:
        self.tpdos: list[tuple[PdoLayout, int, tuple[Callable[[], int], ...]]] = []
        self.rpdos: dict[int, tuple[PdoLayout, int]] = {}   # cob_id -> (layout, trans type)


class _Device:
    """What the drive and the encoder share: the LocalNode, NMT handling, PDO compilation."""

    eds: object = None

    def __init__(self, network: canopen.Network, node_id: int, send: Send) -> None:
        self.node = canopen.LocalNode(node_id, str(self.eds))
        self.node_id = node_id           # canopen types node.id as optional
        network.add_node(self.node)
        self.network = network
        self.send = send
        self.pdo = _PdoSet()
        self.dirty = True
        self.sync_count = 0
        self.sample_counter = 0          # 0x2002: the counter of the SYNC of this sample
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        network.subscribe(P.NMT_ID, self._on_nmt)
        self.defaults()

    # ---- to be filled in by the device
    def defaults(self) -> None:
        self.node.data_store.clear()

    def getter(self, index: int, sub: int) -> Callable[[], int]:
        if index == P.SAMPLE_COUNTER:
            return lambda: self.sample_counter
        return lambda: _value(self.node, index, sub)

    def on_rpdo(self, layout: PdoLayout, values: tuple[int | float, ...]) -> None:
        pass

    def read(self, index: int, sub: int) -> int | None:
        return None

    def write(self, index: int, sub: int, value: int) -> None:
        pass

    # ---- the library's hooks
    def _on_read(self, index: int, subindex: int, od: object) -> int | None:
        if index == P.SAMPLE_COUNTER:
            return self.sample_counter
        return self.read(index, subindex)

    def _on_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        if 0x1400 <= index <= 0x1BFF:
            self.dirty = True
            return
        self.write(index, subindex, _decode(self.node, index, subindex, data))

    def _on_nmt(self, can_id: int, data: Data, timestamp: float) -> None:
        if len(data) < 2 or data[1] not in (0, self.node.id):
            return
        cmd = data[0]
        if cmd in (0x81, 0x82):      # reset node / reset communication
            if cmd == 0x81:
                self.defaults()
            self.dirty = True
            nmt = self.node.nmt
            nmt.state = "INITIALISING"       # the library sends the boot-up frame
            nmt.state = "PRE-OPERATIONAL"    # and starts the heartbeat (0x1017)
        elif cmd == 0x01:
            self.dirty = True

    @property
    def operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL"

    def compile(self) -> None:
        """Read the PDO configuration back from the node's own objects (what SDO wrote)."""
        node = self.node
        self.pdo = pdo = _PdoSet()
        for pdo_map in maps_of(node.tpdo).values():
            pdo_map.read()
            if pdo_map.enabled and pdo_map.map:
                layout = PdoLayout.of(pdo_map)
                getters = tuple(self.getter(i, s) for i, s in layout.objects)
                pdo.tpdos.append((layout, pdo_map.trans_type or 0, getters))
        for pdo_map in maps_of(node.rpdo).values():
            pdo_map.read()
            if pdo_map.enabled and pdo_map.map:
                layout = PdoLayout.of(pdo_map)
                pdo.rpdos[layout.cob_id] = (layout, pdo_map.trans_type or 0)
        self.dirty = False

    def tpdo_frames(self) -> list[tuple[int, bytes]]:
        """The synchronous TPDOs due at this SYNC (type n: every n-th SYNC)."""
        if not self.operational:
            return []
        if self.dirty:
            self.compile()
        self.sync_count += 1
        out = []
        for layout, ttype, getters in self.pdo.tpdos:
            if 1 <= ttype <= 240 and self.sync_count % ttype == 0:
                out.append((layout.cob_id, layout.pack(*[g() for g in getters])))
        return out


@dataclass
class DriveCounters:
    rpdos: int = 0
    bad_rpdos: int = 0            # wrong length: counted, ignored
    syncs_without_rpdo: int = 0   # a SYNC in Operation enabled with no new RPDO (held)
    emcy_sent: int = 0
    heartbeat_timeouts: int = 0


class EmulatedDrive(_Device):
    """The CiA 402 servo drive in cyclic synchronous torque mode; see the module docstring."""

    eds = P.DRIVE_EDS

    def __init__(self, network: canopen.Network, params: Cia402Params, send: Send) -> None:
        self.params = params
        self.state = S.SWITCH_ON_DISABLED       # transitions 0 and 1 happen at power-on
        self.cw = 0
        self.target = 0                  # 0x6071 as last written
        self.torque = 0.0                # torque applied [per mille of rated], float in ramps
        self.limited = False
        self.ramp_from = 0.0
        self.ramp_start_ns: int | None = 0   # None: the ramp starts at the next period
        self.plant_ns = 0                # plant time of the current sample (set by the axis)
        self.error_code = P.ERR_NONE
        self.error_register = 0
        self.pending: dict[int, bytes] = {}
        self.last_heartbeat_ns: int | None = None
        self.heartbeat_timeout_ns: int | None = None   # when the consumer timed out
        self.fault_ns: int | None = None                # plant time of the last fault
        self.transitions: list[int] = []
        self.counters = DriveCounters()
        self.position_inc = 0
        self.velocity_inc_s = 0
        self.rx_ns = 0
        super().__init__(network, params.drive_node_id, send)
        network.subscribe(P.HEARTBEAT_BASE + params.manager_node_id, self._on_heartbeat)
        self._rated = _value(self.node, P.RATED_TORQUE)

    # ---- objects
    def defaults(self) -> None:
        super().defaults()
        p, n = self.params, self.node
        _store(n, P.RATED_TORQUE, 0, p.rated_torque_mnm)
        _store(n, P.RATED_CURRENT, 0, p.rated_current_ma)
        _store(n, P.TORQUE_CONSTANT, 0, p.torque_constant_unm_per_a)
        self._rated = p.rated_torque_mnm
        self._consumer_entry = _value(n, P.CONSUMER_HEARTBEAT, 1)   # kept by write(): judged per frame
        self.last_heartbeat_ns = None

    def read(self, index: int, sub: int) -> int | None:
        if index == P.STATUSWORD:
            return self.statusword
        if index == P.MODES_DISPLAY:
            return _value(self.node, P.MODES_OF_OPERATION)
        if index == P.POSITION_ACTUAL:
            return self.position_inc
        if index == P.VELOCITY_ACTUAL:
            return self.velocity_inc_s
        if index == P.TORQUE_ACTUAL:
            return round(self.torque)
        if index == P.CURRENT_ACTUAL:
            return self.current_permille
        if index == P.ERROR_CODE:
            return self.error_code
        if index == P.ERROR_REGISTER:
            return self.error_register
        if index == P.CONTROLWORD:
            return self.cw
        if index == P.TARGET_TORQUE:
            return self.target
        return None

    def write(self, index: int, sub: int, value: int) -> None:
        if index == P.MODES_OF_OPERATION and value not in (0, P.MODE_CST):
            raise SdoAbortedError(ABORT_VALUE_RANGE)   # only cyclic synchronous torque
        if index == P.CONTROLWORD:
            self.controlword(value)
        elif index == P.TARGET_TORQUE:
            self.target = value
        elif index == P.RATED_TORQUE:
            if value <= 0:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self._rated = value
        elif index == P.CONSUMER_HEARTBEAT and sub == 1:
            self._consumer_entry = value
        elif index == P.INJECT_FAULT and value:
            self.fault(value, self.plant_ns)

    def getter(self, index: int, sub: int) -> Callable[[], int]:
        fast = {P.STATUSWORD: lambda: self.statusword, P.POSITION_ACTUAL: lambda: self.position_inc,
                P.VELOCITY_ACTUAL: lambda: self.velocity_inc_s,
                P.TORQUE_ACTUAL: lambda: round(self.torque), P.ERROR_CODE: lambda: self.error_code}
        return fast.get(index) or super().getter(index, sub)

    @property
    def statusword(self) -> int:
        return P.statusword(self.state, internal_limit=self.limited)

    @property
    def current_permille(self) -> int:
        kt = _value(self.node, P.TORQUE_CONSTANT) * 1e-6          # N m / A
        amps = self.torque * self._rated * 1e-6 / kt
        return round(amps * 1e6 / _value(self.node, P.RATED_CURRENT))

    @property
    def rated_torque_mnm(self) -> int:
        return self._rated

    # ---- the state machine
    def controlword(self, cw: int) -> None:
        new, number = P.transition(self.state, cw, self.cw)
        self.cw = cw
        if number is None:
            return
        if number == 11:       # quick stop: ramp from the torque applied now
            self.ramp_from, self.ramp_start_ns = self.torque, None
        if number == 15:
            self.error_code, self.error_register = P.ERR_NONE, 0
            self.node.emcy.reset(0)
            self.counters.emcy_sent += 1
        if new is not S.OPERATION_ENABLED and new not in (S.QUICK_STOP_ACTIVE,):
            self.torque = 0.0
        self._enter(new, number)

    def _enter(self, state: P.DriveState, number: int) -> None:
        self.state = state
        self.transitions.append(number)

    def fault(self, code: int, plant_ns: int) -> None:
        """Transition 13: fault reaction (quick-stop ramp), EMCY with the code; latched."""
        if self.state in (S.FAULT, S.FAULT_REACTION_ACTIVE):
            return
        self.error_code = code & 0xFFFF
        self.error_register = P.error_register_bits(self.error_code)
        self.fault_ns = plant_ns
        self.ramp_from = self.torque if self.state in (S.OPERATION_ENABLED,
                                                       S.QUICK_STOP_ACTIVE) else 0.0
        self.torque = self.ramp_from
        self.ramp_start_ns = plant_ns
        self._enter(S.FAULT_REACTION_ACTIVE, 13)
        self.node.emcy.send(self.error_code, self.error_register)
        self.counters.emcy_sent += 1
        if self.ramp_from == 0.0:
            self._enter(S.FAULT, 14)

    def _on_heartbeat(self, can_id: int, data: Data, timestamp: float) -> None:
        self.last_heartbeat_ns = self.rx_ns

    def consumer_time_ns(self) -> int | None:
        """The 0x1016 entry for the manager, in ns (None: not configured)."""
        entry = self._consumer_entry
        node_id, ms = (entry >> 16) & 0x7F, entry & 0xFFFF
        if not ms or node_id != self.params.manager_node_id:
            return None
        return ms * 1_000_000

    def check_heartbeat(self, now_ns: int, plant_ns: int) -> bool:
        """The consumer: no heartbeat for the configured time -> 0x6007 reaction. -> tripped?"""
        if self.last_heartbeat_ns is None or self.state in (S.FAULT, S.FAULT_REACTION_ACTIVE):
            return False
        limit = self.consumer_time_ns()
        if limit is None or now_ns - self.last_heartbeat_ns <= limit:
            return False
        self.counters.heartbeat_timeouts += 1
        self.heartbeat_timeout_ns = now_ns
        self.last_heartbeat_ns = None       # re-armed by the next heartbeat
        reaction = _value(self.node, P.ABORT_CONNECTION_OPTION)
        if reaction == 1:
            self.fault(P.ERR_HEARTBEAT, plant_ns)
        elif reaction in (2, 3):
            self.node.emcy.send(P.ERR_HEARTBEAT, P.error_register_bits(P.ERR_HEARTBEAT))
            self.counters.emcy_sent += 1
            self.controlword(P.CW_DISABLE_VOLTAGE if reaction == 2 else P.CW_QUICK_STOP)
        return True

    # ---- PDOs and the period
    def on_rpdo_frame(self, can_id: int, data: Data, timestamp: float) -> None:
        if not self.operational:
            return
        if self.dirty:
            self.compile()
        entry = self.pdo.rpdos.get(can_id)
        if entry is None:
            return
        layout, ttype = entry
        if len(data) != layout.size:
            self.counters.bad_rpdos += 1
            return
        self.counters.rpdos += 1
        if ttype <= 240:
            self.pending[can_id] = bytes(data)
        else:
            self._apply_rpdo(layout, layout.unpack(data))

    def _apply_rpdo(self, layout: PdoLayout, values: tuple[int | float, ...]) -> None:
        for (index, sub), v in zip(layout.objects, values):
            if index == P.CONTROLWORD:
                self.controlword(int(v))
            elif index == P.TARGET_TORQUE:
                self.target = int(v)
            else:
                _store(self.node, index, sub, int(v))

    def on_sync(self, plant_ns: int, first: bool = False) -> None:
        """SYNC: synchronous RPDOs take effect; the torque of the coming period is set."""
        if self.state is S.OPERATION_ENABLED and not self.pending and not first:
            self.counters.syncs_without_rpdo += 1
        for cob_id, data in self.pending.items():
            layout = self.pdo.rpdos[cob_id][0]
            self._apply_rpdo(layout, layout.unpack(data))
        self.pending.clear()
        self.set_torque(plant_ns)

    def set_torque(self, plant_ns: int) -> None:
        """The torque held over the period starting at plant time plant_ns [per mille]."""
        st = self.state
        self.limited = False
        if st is S.OPERATION_ENABLED:
            if _value(self.node, P.MODES_OF_OPERATION) != P.MODE_CST:
                self.torque = 0.0
                return
            lim = _value(self.node, P.MAX_TORQUE)
            t = self.target
            if t > lim:
                t, self.limited = lim, True
            elif t < -lim:
                t, self.limited = -lim, True
            self.torque = float(t)
        elif st in (S.QUICK_STOP_ACTIVE, S.FAULT_REACTION_ACTIVE):
            if self.ramp_start_ns is None:
                self.ramp_start_ns = plant_ns
            slope = _value(self.node, P.TORQUE_SLOPE)    # per mille per second
            left = abs(self.ramp_from) - slope * (plant_ns - self.ramp_start_ns) * 1e-9
            if left <= 0.0:
                self.torque = 0.0
                self._enter(S.SWITCH_ON_DISABLED if st is S.QUICK_STOP_ACTIVE else S.FAULT,
                            12 if st is S.QUICK_STOP_ACTIVE else 14)
            else:
                self.torque = math.copysign(left, self.ramp_from)
        else:
            self.torque = 0.0

    def force_n(self) -> float:
        return permille_to_force(self.torque, self._rated, self.params)


class EmulatedEncoder(_Device):
    """The CiA 406 single-turn absolute encoder on the pendulum."""

    eds = P.ENCODER_EDS

    def __init__(self, network: canopen.Network, node_id: int, units_per_rev: int,
                 send: Send) -> None:
        self.units_per_rev = units_per_rev
        self.counts = 0
        super().__init__(network, node_id, send)

    def defaults(self) -> None:
        super().defaults()
        for index in (P.ENC_UNITS_PER_REV, P.ENC_TOTAL_RANGE, 0x6501):
            _store(self.node, index, 0, self.units_per_rev)

    def read(self, index: int, sub: int) -> int | None:
        return self.counts if index == P.ENC_POSITION else None

    def write(self, index: int, sub: int, value: int) -> None:
        if index == P.ENC_UNITS_PER_REV and value != self.units_per_rev:
            raise SdoAbortedError(ABORT_VALUE_RANGE)   # the emulated disc is fixed

    def getter(self, index: int, sub: int) -> Callable[[], int]:
        if index == P.ENC_POSITION:
            return lambda: self.counts
        return super().getter(index, sub)


@dataclass
class AxisTrace:
    """Per plant sample: time, true state, the measured angle as sent, the force after it."""

    t_s: list[float]
    x1: list[float]
    x2: list[float]
    y: list[float]
    u: list[float]


class EmulatedAxis:
    """The drive, the encoder and the pendulum they act on, one period per SYNC."""

    def __init__(self, bus_send: Send, emulation: Emulation, x0: tuple[float, float],
                 params: Cia402Params, network: canopen.Network | None = None) -> None:
        self.network = network if network is not None else canopen.Network()
        self.params = params
        self.emulation = emulation
        units = emulation.sensor.counts_per_rev
        if units < 2:
            from hil.errors import ConfigError
            raise ConfigError("the CiA 406 encoder needs sensor.counts_per_rev >= 2, got "
                              f"{units}")
        self.send = bus_send
        self.drive = EmulatedDrive(self.network, params, bus_send)
        self.encoder = EmulatedEncoder(self.network, params.encoder_node_id, units, bus_send)
        self.period_ns = round(emulation.period_s * 1e9)
        self.ps: PlantState = emulation.initial(x0)
        self.y = 0.0
        self.k = -1                     # samples taken (-1: before the first SYNC)
        self.cart = (0.0, 0.0)          # cart position [m], velocity [m/s]
        self.last_counter: int | None = None
        self.last_frames: list[tuple[int, bytes]] = []
        self.trace = AxisTrace([], [], [], [], [])
        self.keep_trace = True          # off (a soak): samples counted, not kept
        self.samples = 0                # periods advanced by a SYNC (free-run periods not counted)
        self.sync_repeats = 0
        self.sync_out_of_order = 0
        self.strict_sync = False        # lockstep: a SYNC advances only with the next counter
        self.syncs = 0
        self.rx_ns = 0
        self.invalid_samples = 0        # samples the sensor gave no value for: no encoder TPDO
        self.valid = True               # the current sample has a value
        for node in (self.drive, self.encoder):
            for base in P.RPDO_BASE:
                self.network.subscribe(base + node.node_id, self._on_rpdo)
        self.network.subscribe(P.SYNC_ID, self._on_sync)

    def boot(self) -> None:
        """Power-on: boot-up frames, then pre-operational with the heartbeat running."""
        for dev in (self.drive, self.encoder):
            dev.node.nmt.state = "INITIALISING"
            dev.node.nmt.state = "PRE-OPERATIONAL"
            hb = self.params.heartbeat_period_ms
            _store(dev.node, P.PRODUCER_HEARTBEAT, 0, hb)
            dev.node.nmt.start_heartbeat(hb)

    def stop(self) -> None:
        for dev in (self.drive, self.encoder):
            dev.node.nmt.stop_heartbeat()

    def feed(self, can_id: int, data: bytes, rx_ns: int) -> None:
        """One received frame (bus time rx_ns) into the library and the devices."""
        self.rx_ns = self.drive.rx_ns = rx_ns
        # the library's handlers only read the frame: bytes need no copy into a bytearray
        self.network.notify(can_id, cast(bytearray, data), rx_ns * 1e-9)

    @property
    def plant_ns(self) -> int:
        return max(self.k, 0) * self.period_ns

    def poll(self, now_ns: int) -> bool:
        """The heartbeat consumer; -> True when it tripped now."""
        return self.drive.check_heartbeat(now_ns, self.plant_ns)

    def _on_rpdo(self, can_id: int, data: Data, timestamp: float) -> None:
        if can_id & 0x7F == self.drive.node.id:
            self.drive.on_rpdo_frame(can_id, data, timestamp)

    def _on_sync(self, can_id: int, data: Data, timestamp: float) -> None:
        counter = data[0] if len(data) >= 1 else None
        if counter is not None and counter == self.last_counter:
            self.sync_repeats += 1
            for frame in self.last_frames:
                self.send(*frame)
            return
        if self.strict_sync and counter is not None and self.last_counter is not None \
                and counter != self.last_counter % 240 + 1:
            self.sync_out_of_order += 1   # lockstep: only the next counter advances the plant
            return
        self.last_counter = counter
        self.drive.sample_counter = self.encoder.sample_counter = counter or 0
        self.syncs += 1
        self.advance()
        frames = self.drive.tpdo_frames() + (self.encoder.tpdo_frames() if self.valid else [])
        self.last_frames = frames
        for frame in frames:
            self.send(*frame)

    def advance(self) -> None:
        """One period: the RPDOs take effect, the plant moves under the force they set (from
        the second SYNC on), and is sampled."""
        drive = self.drive
        drive.plant_ns = self.plant_ns
        if self.k >= 0:
            drive.on_sync(self.plant_ns)
            u = drive.force_n()
            ps = self.ps
            self.samples += 1
            if self.keep_trace:
                tr = self.trace
                tr.t_s.append(ps.t_s)
                tr.x1.append(ps.x[0])
                tr.x2.append(ps.x[1])
                tr.y.append(self.y)
                tr.u.append(u)
            self._move_cart(u)
            self.ps = self.emulation.advance(ps, u)
        else:
            drive.on_sync(0, first=True)
        self.k += 1
        self.ps, y = self.emulation.sample(self.ps)
        self.valid = math.isfinite(y)
        if self.valid:                  # a sensor that gave no value sends nothing
            self.encoder.counts = angle_to_counts(y, self.encoder.units_per_rev)
        else:
            self.invalid_samples += 1
        self.y = y

    def free_run(self) -> None:
        """One period with no SYNC (the manager is gone): the drive's ramp goes on."""
        drive = self.drive
        drive.set_torque(self.plant_ns)
        u = drive.force_n()
        self._move_cart(u)
        self.ps = self.emulation.advance(self.ps, u)
        self.k += 1

    def _move_cart(self, u_n: float) -> None:
        """Cart motion (for 0x6064 / 0x606C only): semi-implicit Euler over one period."""
        acc = cart_acceleration(self.ps.t_s, self.ps.x, u_n, self.emulation.plant)
        dt = self.emulation.period_s
        pos, vel = self.cart
        vel += acc * dt
        pos += vel * dt
        self.cart = (pos, vel)
        scale = self.params.gear_ratio / self.params.pulley_radius_m * INCREMENTS_PER_REV / (2 * math.pi)
        self.drive.position_inc = max(-2**31, min(2**31 - 1, round(pos * scale)))
        self.drive.velocity_inc_s = max(-2**31, min(2**31 - 1, round(vel * scale)))

