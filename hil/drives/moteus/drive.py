"""moteus over CAN FD as a ``hil.drives.Drive`` (the controller node's side).

The frames are built and parsed by the `moteus` library (``moteus.Controller.make_query`` /
``make_position`` / ``make_stop``; replies by ``moteus.protocol.parse_reply``; the reply parse
and the position command precompiled from the library's in hil.drives.moteus.compiled) and sent through the
bench's transport, not moteus' own. The cycle is paced by the controller (``Pacing.SYNC``):

* ``begin_cycle(k)``: a query (reply bit 0x8000 set): mode, position, velocity, torque,
  fault, and the pendulum's encoder (encoder 1 position / velocity, 0x052 / 0x053) and the
  servo's millisecond counter (0x070);
* the reply -> a Measurement. Its sample is the servo's clock in periods (millisecond
  counter / period): the emulated servo's clock is the plant's, so in lockstep a late
  duplicate reply (to a re-sent query) is recognised and dropped, never stepped on;
* ``setpoint``: a position-mode command with position NaN, kp_scale = kd_scale = 0 and the
  feedforward torque (force -> torque through the transmission), carrying the query itself
  (one frame, one reply per cycle, as moteus clients run: ``set_position(..., query=True)``):
  its reply is the next sample, so the next ``begin_cycle`` sends nothing unless the runner
  re-sends (lockstep) or skipped slots (real time, ``sync_ends_cycle``: the reply comes in
  the loop's idle time; before 2026-12-26 a real-time slot queried at its wake-up and waited
  for the reply inside the period, a sample up to a period fresher, and overran 2-4x as often
  in the guest);
* ``safe_setpoint`` / ``rearm`` / ``bring_down``: the stop command (mode 0; it also clears a
  latched fault or watchdog timeout, which is moteus' re-arm).

``status()``: mode 10 (position) = RUNNING; 0 (stopped) = READY (the next command enables
it); 11 (position timeout: moteus' watchdog) = SAFE_STOP, fault WATCHDOG_TIMEOUT; 1 (fault) =
FAULT with the fault code; any other mode = SAFE_STOP (someone else commands the servo).
moteus sends no heartbeat: every reply counts as one (``peer_heartbeat_ns``), and the
controller sends none (the command stream is what moteus' watchdog watches).
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from collections.abc import Sequence
from typing import Any

import moteus
from moteus import multiplex as mp

from hil.drives import (
    FOREIGN_SENDER,
    INIT_STATUS,
    ActuatorConfig,
    ActuatorKind,
    DriveStatus,
    Frame,
    Measurement,
    Pacing,
)
from hil.drives.moteus.registers import Mode, Reg, fault_text, pad_fd, split_id
from hil.drives.moteus.compiled import PositionCommand, ReplyDecoder
from hil.drives.moteus.scaling import CLIENT_ID, TAU, clamp, moteus_link, servo_id_of
from hil.errors import ConfigError
from hil.protocol import Fault, NodeState
from hil.transport import CAN_EFF_FLAG, FrameTransport, RxFrame

SAMPLE_MODULUS = 1 << 16
REPLY_PERIOD_NS = 10_000_000        # the heartbeat schedule's period (the drive sends none)
PENDULUM_POSITION, PENDULUM_VELOCITY = Reg.ENCODER_1_POSITION, Reg.ENCODER_1_VELOCITY


def query_resolution() -> moteus.QueryResolution:
    """What every query asks for (float32 values, the mode and fault as int8)."""
    qr = moteus.QueryResolution()
    qr.mode, qr.fault = mp.INT8, mp.INT8
    qr.position = qr.velocity = qr.torque = mp.F32
    qr.voltage = qr.temperature = mp.IGNORE
    qr._extra = {int(PENDULUM_POSITION): mp.F32, int(PENDULUM_VELOCITY): mp.F32,
                 int(Reg.MILLISECOND_COUNTER): mp.INT32}
    return qr


def frame_of(cmd: Any) -> Frame:
    """A moteus.Command -> (29-bit id with CAN_EFF_FLAG, data padded to a CAN FD length): the
    id as moteus' transports form it (destination | reply 0x8000 | source << 8 | prefix << 16)."""
    aid = (int(cmd.destination) | (0x8000 if cmd.reply_required else 0) | cmd.source << 8
           | cmd.can_prefix << 16)
    return CAN_EFF_FLAG | aid, pad_fd(bytes(cmd.data))


class ParseInput:
    """What moteus' parse() reads from a received frame."""

    __slots__ = ("arbitration_id", "data")

    def __init__(self, arbitration_id: int, data: bytes) -> None:
        self.arbitration_id = arbitration_id
        self.data = data


class MoteusDrive:
    """The controller's side of one moteus servo (see the module docstring)."""

    kind = ActuatorKind.MOTEUS
    paced_by = Pacing.SYNC
    sync_ends_cycle = True     # the set-point carries the next slot's query
    sample_modulus = SAMPLE_MODULUS
    heartbeat_period_ns = REPLY_PERIOD_NS

    def __init__(self, config: ActuatorConfig, period_s: float, *, lockstep: bool = False) -> None:
        self.config = config
        self.servo_id = servo_id_of(config)
        period_ns = round(period_s * 1e9)
        if period_ns % 1_000_000:
            raise ConfigError(f"period_s must be a whole number of milliseconds for the moteus "
                              f"profile (the servo's millisecond counter numbers the samples), "
                              f"got {period_s!r}")
        self.period_ms = period_ns // 1_000_000
        self.lockstep = lockstep
        self.link = moteus_link(config)
        self.ctl = moteus.Controller(id=self.servo_id, query_resolution=query_resolution(),
                                     source_can_id=CLIENT_ID)
        self._query_cmd = self.ctl.make_query()
        self._query = frame_of(self._query_cmd)
        self._decode = ReplyDecoder().decode   # the library's parse, precompiled
        # the set-point: position NaN, kp = kd = 0, the feedforward torque (the library's frame)
        fixed = dict(position=math.nan, velocity=0.0, kp_scale=0.0, kd_scale=0.0, query=True)
        self._position = PositionCommand(self.ctl.make_position, **fixed)
        self._position_id = frame_of(self.ctl.make_position(feedforward_torque=0.0, **fixed))[0]
        self._stop = frame_of(self.ctl.make_stop())
        self.reply_id = CAN_EFF_FLAG | self.servo_id << 8 | CLIENT_ID
        self.own_ids = frozenset({self._query[0], self._stop[0]})
        self.rejects: Counter[str] = Counter()
        self.clamped: Counter[str] = Counter()
        self.peer_heartbeat_ns: int | None = None
        self._status = INIT_STATUS
        self.commanded = False            # a position command was sent
        self.mode: int | None = None      # from the last reply
        self.fault_code = 0
        self._k = 0
        self._queried: int | None = None  # lockstep: the sample the last command's query answers
        self._answered = -1               # the last sample returned (lockstep: drop repeats)
        self.stale_replies = 0            # lockstep: replies to a re-sent query, dropped
        self.bring_down_sent = 0

    @property
    def rejected(self) -> int:
        return sum(self.rejects.values())

    def bring_up(self, io: FrameTransport, deadline_ns: int) -> None:
        """Nothing to configure: moteus takes position commands from mode stopped; its limits
        and encoder sources are its own configuration (README: a real rig)."""

    def begin_cycle(self, k: int) -> Sequence[Frame]:
        self._k = k
        if self._queried == k:          # the set-point of k - 1 asked already
            self._queried = None
            return ()
        return (self._query,)

    def resync(self) -> None:
        """Controller-paced (Pacing.SYNC): no phase lock, nothing to forget."""

    def on_frame(self, rx: RxFrame) -> Measurement | None:
        aid = rx.arbitration_id
        if aid in self.own_ids:
            self.rejects[FOREIGN_SENDER] += 1
            return None
        if aid != self.reply_id:
            src, dst, _, _ = split_id(aid)
            if aid & CAN_EFF_FLAG and dst == CLIENT_ID and src == self.servo_id:
                self.rejects["BAD_ID"] += 1     # our servo, but a reply bit or prefix we never use
            return None                         # other devices on the bus: not ours
        try:
            values = self._decode(rx.data)
            mode = int(values[int(Reg.MODE)])
            fault = int(values[int(Reg.FAULT)])
            angle_rev = values[int(PENDULUM_POSITION)]
            ms = int(values[int(Reg.MILLISECOND_COUNTER)])
        except (struct.error, KeyError, ValueError, TypeError, IndexError, OverflowError,
                RuntimeError):
            self.rejects["BAD_REPLY"] += 1      # truncated, or without the registers we asked for
            return None
        self.peer_heartbeat_ns = rx.rx_ns
        self._update_status(mode, fault)
        sample = (ms // self.period_ms) % SAMPLE_MODULUS
        if self.lockstep:
            if sample == self._answered:
                self.stale_replies += 1
                return None
            self._answered = sample
        if not math.isfinite(angle_rev):
            self.rejects["IMPLAUSIBLE"] += 1
            return None
        pos, vel = values.get(int(Reg.POSITION)), values.get(int(Reg.VELOCITY))
        return Measurement(sample, angle_rev * TAU,
                           None if pos is None or not math.isfinite(pos) else pos * TAU,
                           None if vel is None or not math.isfinite(vel) else vel * TAU,
                           rx.stamp_ns, rx.rx_ns)

    def _update_status(self, mode: int, fault: int) -> None:
        self.mode, self.fault_code = mode, fault
        if mode == Mode.POSITION:
            st = DriveStatus(NodeState.RUNNING, Fault.NONE, "position mode")
        elif mode == Mode.STOPPED:
            st = DriveStatus(NodeState.READY, Fault.NONE, "stopped")
        elif mode == Mode.TIMEOUT:
            st = DriveStatus(NodeState.SAFE_STOP, Fault.WATCHDOG_TIMEOUT,
                             "moteus position timeout (mode 11): no command within its watchdog")
        elif mode == Mode.FAULT:
            st = DriveStatus(NodeState.FAULT, Fault.INTERNAL, f"moteus fault {fault_text(fault)}")
        elif mode in (Mode.ENABLING, Mode.CALIBRATING, Mode.CALIBRATION_COMPLETE):
            st = DriveStatus(NodeState.INIT, Fault.NONE, f"mode {mode}")
        else:
            name = Mode(mode).name if mode in Mode._value2member_map_ else "unknown"
            st = DriveStatus(NodeState.SAFE_STOP, Fault.NONE,
                             f"moteus in mode {mode} ({name}): not this controller's command")
        self._status = st

    def setpoint(self, force_n: float, sample: int) -> Sequence[Frame]:
        lim = self.config.max_force_n
        if not -lim <= force_n <= lim:
            self.clamped["max_force_n"] += 1
            force_n = clamp(force_n, lim)
        self.commanded = True
        data = pad_fd(self._position.data(self.config.torque_nm(force_n)))
        self._queried = self._k + 1
        return ((self._position_id, data),)

    def safe_setpoint(self, sample: int) -> Sequence[Frame]:
        return (self._stop,)

    def rearm(self, sample: int) -> Sequence[Frame]:
        """moteus leaves a fault or a position timeout on a stop command."""
        return (self._stop,)

    def hold(self) -> Sequence[Frame]:
        return ()

    def heartbeat(self, state: NodeState, fault: Fault) -> Sequence[Frame]:
        return ()

    def status(self) -> DriveStatus:
        return self._status

    def truth(self) -> tuple[float, float] | None:
        return None

    def bring_down(self, io: FrameTransport, deadline_ns: int, sample: int) -> None:
        """The stop command, once (in lockstep every command advances the emulated plant one
        period, so a run ends one period after its last set-point, as every cycle did)."""
        if io.send(*self._stop, deadline_ns):
            self.bring_down_sent += 1
