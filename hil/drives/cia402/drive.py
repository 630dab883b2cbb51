"""CiA 402 over CANopen as a ``hil.drives.Drive`` (the controller node's side).

``bring_up`` is the manager's (hil/drives/cia402/manager.py: NMT, SDO configuration, PDO
maps, the power state machine to Operation enabled, all with the `canopen` library). Per
cycle the runner sends ``begin_cycle(k)`` (SYNC with counter k mod 240 + 1), feeds every
received frame to ``on_frame`` (the three TPDOs of the SYNC make a Measurement; EMCY,
heartbeats and anything else go to the library) and sends ``setpoint`` (RPDO1: controlword
Enable operation + target torque). ``status()`` reads the statusword of the last TPDO:
Operation enabled = RUNNING; quick stop and the other states after bring-up = SAFE_STOP (the
drive does not obey set-points); fault reaction / fault = FAULT, with the error code (from
0x603F in TPDO2, else the last EMCY). A fault reset is sent only on an explicit re-arm: at
bring-up when asked (``rearm=True``, ``hil control --rearm``), or during a run by ``rearm``
(``hil control --on-actuator-fault wait``, then SIGUSR1).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Sequence

import can
from canopen.emcy import EmcyError

from hil.drives import INIT_STATUS, ActuatorKind, DriveStatus, Frame, Link, Measurement, Pacing
from hil.drives.cia402 import profile as P
from hil.drives.cia402.manager import Cia402Manager, DriveError
from hil.drives.cia402.scaling import Cia402Link, Cia402Params
from hil.protocol import Fault, NodeState
from hil.errors import TransportError
from hil.transport import FrameTransport, RxFrame

S = P.DriveState
SAMPLE_MODULUS = 240                    # SYNC counter 1..240 (0x1019)
FOREIGN_SENDER = "FOREIGN_SENDER"


_REARM_STEP = {S.FAULT: P.CW_FAULT_RESET, S.QUICK_STOP_ACTIVE: P.CW_DISABLE_VOLTAGE,
               S.SWITCH_ON_DISABLED: P.CW_SHUTDOWN, S.READY_TO_SWITCH_ON: P.CW_ENABLE_OPERATION,
               S.SWITCHED_ON: P.CW_ENABLE_OPERATION, S.OPERATION_ENABLED: P.CW_ENABLE_OPERATION}


def error_text(code: int) -> str:
    return f"0x{code:04X} ({EmcyError(code, 0, b'', 0.0).get_desc()})"


class Cia402Drive:
    """The controller's side of a CiA 402 drive + CiA 406 encoder (see hil.drives.Drive)."""

    kind = ActuatorKind.CIA402
    paced_by = Pacing.SYNC
    sync_ends_cycle = True     # cyclic synchronous torque: the set-point acts at the next SYNC
    sample_is_slot = True      # a measurement's sample is the slot whose SYNC it answers
    sample_modulus = SAMPLE_MODULUS

    def __init__(self, params: Cia402Params, units_per_rev: int, *, lockstep: bool = False,
                 consumer_time_ms: int = 100, rearm: bool = False) -> None:
        self.params = params
        self.lockstep = lockstep
        self.consumer_time_ms = consumer_time_ms
        self.reset_fault_at_bring_up = rearm   # --rearm; not `rearm`, the Drive method
        self.heartbeat_period_ns = params.heartbeat_period_ms * 1_000_000
        wire = Cia402Link(params, units_per_rev)
        self.link = Link(wire.sensor, wire.command)
        d, e, m = params.drive_node_id, params.encoder_node_id, params.manager_node_id
        self.own_ids = frozenset({P.NMT_ID, P.SYNC_ID, P.RPDO_BASE[0] + d,
                                  P.HEARTBEAT_BASE + m, P.SDO_RX_BASE + d, P.SDO_RX_BASE + e})
        self.rejects: Counter[str] = Counter()
        self.clamped: Counter[str] = Counter()
        self.mgr: Cia402Manager | None = None
        self._status = INIT_STATUS
        self.drive_state: P.DriveState | None = None    # from the last TPDO1
        self._k = 0
        self._counter = 1
        self._unsynced = False     # a set-point went out after the last SYNC
        self._got: dict[int, bytes] = {}
        self._hot: frozenset[int] = frozenset()
        self.emcy_seen = 0
        self.bring_down_error = ""
        self.peer_heartbeat_ns: int | None = None     # the drive's heartbeat (0x700 + id)
        self.unmatched = 0       # TPDOs of a re-sent SYNC that made no whole set (dropped)
        self._drive_hb = P.HEARTBEAT_BASE + params.drive_node_id

    @property
    def rejected(self) -> int:
        return sum(self.rejects.values())

    # ------------------------------------------------------------------ bring-up / down
    def bring_up(self, io: FrameTransport, deadline_ns: int) -> None:
        """The manager's bring-up on io's python-can bus (DriveError with the reason)."""
        mgr = Cia402Manager(_bus_of(io), self.params)
        self.mgr = mgr
        mgr.bring_up(self.consumer_time_ms, rearm=self.reset_fault_at_bring_up,
                     lockstep=self.lockstep)
        assert mgr.tpdo1 and mgr.tpdo2 and mgr.enc_tpdo and mgr.rpdo
        self._t1, self._t2, self._te = mgr.tpdo1.cob_id, mgr.tpdo2.cob_id, mgr.enc_tpdo.cob_id
        self._u1, self._u2, self._ue = mgr.tpdo1.unpack, mgr.tpdo2.unpack, mgr.enc_tpdo.unpack
        self._hot = mgr.hot_ids
        self._status = DriveStatus(NodeState.RUNNING, Fault.NONE, "Operation enabled")

    def bring_down(self, io: FrameTransport, deadline_ns: int, sample: int = 0) -> None:
        """Quick stop by SDO (the drive ramps the torque to zero at 0x6087), wait for Switch
        on disabled (or Fault) until the deadline, then NMT pre-operational. One SYNC goes
        first, so the last set-point takes effect as every other did (the lockstep plant
        then has moved exactly one period per set-point). Never raises for a busy or silent
        bus."""
        mgr = self.mgr
        if mgr is None:
            return
        beat = mgr.heartbeat_frame()
        io.send(*beat, time.monotonic_ns() + 20_000_000)
        if self._unsynced:        # the last set-point takes effect (unless its SYNC went out)
            for f in self.begin_cycle(self._k + 1):
                io.send(*f, time.monotonic_ns() + 20_000_000)
        mgr.start_notifier()
        try:
            mgr.controlword(P.CW_QUICK_STOP)
            while time.monotonic_ns() < deadline_ns:
                self.drive_state = P.decode_statusword(mgr.statusword())
                if self.drive_state in (S.SWITCH_ON_DISABLED, S.FAULT):
                    break
                io.send(*beat, time.monotonic_ns() + 20_000_000)
                time.sleep(self.heartbeat_period_ns * 1e-9 / 2)
        except (DriveError, ValueError) as e:
            self.rejects["BRING_DOWN"] += 1
            self.bring_down_error = str(e)
        finally:
            mgr.stop_notifier()
        for _ in range(2):
            io.send(*mgr.nmt_frame(0x80), time.monotonic_ns() + 20_000_000)
        mgr.close()

    # ------------------------------------------------------------------ per cycle
    def begin_cycle(self, k: int) -> Sequence[Frame]:
        self._k = k
        self._counter = k % SAMPLE_MODULUS + 1
        self._unsynced = False
        self._got.clear()
        return ((P.SYNC_ID, bytes((self._counter,))),)

    def on_frame(self, rx: RxFrame) -> Measurement | None:
        can_id = rx.arbitration_id
        if can_id in self._hot:
            return self._tpdo(rx)
        if can_id in self.own_ids:
            self.rejects[FOREIGN_SENDER] += 1
            return None
        if can_id == self._drive_hb:
            self.peer_heartbeat_ns = rx.rx_ns
        mgr = self.mgr
        if mgr is not None:
            n = len(mgr.emcy.entries)
            mgr.feed(can_id, rx.data, rx.stamp_ns * 1e-9)
            if len(mgr.emcy.entries) > n:
                self.emcy_seen += 1
        return None

    def _tpdo(self, rx: RxFrame) -> Measurement | None:
        got, data, can_id = self._got, rx.data, rx.arbitration_id
        mgr = self.mgr
        assert mgr is not None
        if can_id == self._t2 and self._t1 not in got:   # TPDO2 follows its TPDO1
            self.unmatched += 1          # the tail of a re-sent set: benign, not a reject
            return None
        if can_id == self._t1:
            got.pop(self._t2, None)
        got[can_id] = data
        if len(got) < 3:
            return None
        sample = self._k % SAMPLE_MODULUS
        if mgr.has_counter:   # the emulator's 0x2002 (last byte): both nodes, one SYNC
            c1, ce = got[self._t1][-1:], got[self._te][-1:]
            if c1 != ce or not c1:
                self.unmatched += 1
                del got[self._te]
                return None
            sample = (c1[0] - 1) % SAMPLE_MODULUS
        try:
            sw, pos, *_ = self._u1(got[self._t1])
            vel, _tq, err = self._u2(got[self._t2])
            counts, *_ = self._ue(got[self._te])
        except Exception:   # struct.error: a TPDO of the wrong length, counted, never fatal
            self.rejects["BAD_LENGTH"] += 1
            got.clear()
            return None
        got.clear()
        self._update_status(int(sw), int(err))
        rad_per_inc = 2.0 * math.pi / mgr.increments_per_rev if mgr.increments_per_rev else None
        return Measurement(
            sample, mgr.angle_rad(int(counts)),
            None if rad_per_inc is None else pos * rad_per_inc,
            None if rad_per_inc is None else vel * rad_per_inc, rx.stamp_ns, rx.rx_ns)

    def _update_status(self, sw: int, err: int) -> None:
        try:
            state = P.decode_statusword(sw)
        except ValueError:
            self.rejects["BAD_STATUSWORD"] += 1
            return
        self.drive_state = state
        if state is S.OPERATION_ENABLED:
            if self._status.state is not NodeState.RUNNING:
                self._status = DriveStatus(NodeState.RUNNING, Fault.NONE, "Operation enabled")
            return
        mgr = self.mgr
        code = err
        if not code and mgr is not None:
            codes = [c for n, c, _, _ in mgr.emcy.entries if n == self.params.drive_node_id and c]
            code = codes[-1] if codes else 0
        name = state.name.replace("_", " ").capitalize()
        detail = f"{name} (statusword 0x{sw:04X})"
        if state in (S.FAULT, S.FAULT_REACTION_ACTIVE):
            fault = Fault.HEARTBEAT_TIMEOUT if code == P.ERR_HEARTBEAT else Fault.INTERNAL
            self._status = DriveStatus(NodeState.FAULT, fault, f"drive fault: {detail}"
                                       + (f", error code {error_text(code)}" if code else ""))
        else:
            self._status = DriveStatus(NodeState.SAFE_STOP, Fault.NONE, detail)

    def resync(self) -> None:
        """SYNC-paced: no phase lock, no plausibility reference to forget."""

    def setpoint(self, force_n: float, sample: int) -> Sequence[Frame]:
        assert self.mgr is not None
        cob, data, clamped = self.mgr.command_frame(force_n)
        if clamped:
            self.clamped["target_torque"] += 1
        self._unsynced = True
        return ((cob, data),)

    def safe_setpoint(self, sample: int) -> Sequence[Frame]:
        if self.mgr is None or self.mgr.rpdo is None:
            return ()
        cob, data, _ = self.mgr.command_frame(0.0, P.CW_QUICK_STOP)
        self._unsynced = True
        return ((cob, data),)

    def rearm(self, sample: int) -> Sequence[Frame]:
        """One step of the explicit re-arm, by RPDO (acts at the next SYNC), from the state the
        last statusword reported: Fault -> fault reset (bit 7), Quick stop -> disable voltage,
        Switch on disabled -> shutdown, Ready / Switched on -> enable operation, Operation
        enabled (done: the runner answers this sample before it sees the release) -> enable
        operation at zero torque; a fault reaction in progress -> quick stop (bit 7 clear, so
        the reset after it is a rising edge)."""
        if self.mgr is None or self.mgr.rpdo is None:
            return ()
        cw = _REARM_STEP.get(self.drive_state or S.FAULT, P.CW_QUICK_STOP)
        cob, data, _ = self.mgr.command_frame(0.0, cw)
        self._unsynced = True
        return ((cob, data),)

    def hold(self) -> Sequence[Frame]:
        return ()

    def heartbeat(self, state: NodeState, fault: Fault) -> Sequence[Frame]:
        return ((P.HEARTBEAT_BASE + self.params.manager_node_id, b"\x05"),)

    def status(self) -> DriveStatus:
        return self._status

    def truth(self) -> tuple[float, float] | None:
        return None


def _bus_of(io: object) -> can.BusABC:
    """The python-can bus under a FrameTransport (a CanTransport, or one wrapped by Tapped):
    the `canopen` library's services need it."""
    while io is not None and not hasattr(io, "bus"):
        io = getattr(io, "inner", None)
    bus = getattr(io, "bus", None)
    if not isinstance(bus, can.BusABC):
        raise TransportError("the cia402 drive needs a python-can bus under its transport, "
                             f"got {bus!r}")
    return bus
