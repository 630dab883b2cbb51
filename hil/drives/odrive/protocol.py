"""ODrive CANSimple (firmware 0.5.6, ODrive v3.x) read from ODrive's own DBC with cantools.

Arbitration id = node_id << 5 | cmd_id (11-bit; node id 0..63, one per axis). The DBC
(``odrive-cansimple.dbc``, see SOURCES.md) names each message per axis for node ids 0..7;
the layout does not depend on the node id, so messages are looked up by command id (the
Axis0 message) and sent under ``node_id << 5 | cmd``. ``odrive-get-version.dbc`` adds
Get_Version (0x00) from the 0.6 documentation. All pure: bytes in, values out.

float32 fields (Pos_Estimate, Vel_Estimate, Input_Torque) quantise exactly as on the wire:
``f32`` is that rounding, used by the in-process link too.
"""

from __future__ import annotations

import math
import struct
from enum import IntEnum, IntFlag
from pathlib import Path
from typing import NamedTuple, cast

import cantools

from hil.errors import ConfigError, ProtocolError

HERE = Path(__file__).parent
DBC = HERE / "odrive-cansimple.dbc"
VERSION_DBC = HERE / "odrive-get-version.dbc"
DATABASE = cast(cantools.database.can.Database, cantools.database.load_file(str(DBC)))
DATABASE.add_dbc_file(str(VERSION_DBC))
NODE_ID_MAX = 0x3F


class Cmd(IntEnum):
    """CANSimple command ids used here (the DBC has them all)."""

    GET_VERSION = 0x00
    HEARTBEAT = 0x01
    SET_AXIS_STATE = 0x07
    GET_ENCODER_ESTIMATES = 0x09
    SET_CONTROLLER_MODE = 0x0B
    SET_INPUT_TORQUE = 0x0E
    CLEAR_ERRORS = 0x18


class AxisState(IntEnum):
    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8


class ControlMode(IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1


class AxisError(IntFlag):
    """The axis error bits of the heartbeat (the DBC's value table of Axis_Error)."""

    NONE = 0
    INVALID_STATE = 0x1
    MOTOR_FAILED = 0x40
    ENCODER_FAILED = 0x100
    CONTROLLER_FAILED = 0x200
    WATCHDOG_TIMER_EXPIRED = 0x800
    ESTOP_REQUESTED = 0x4000


def arbitration_id(node_id: int, cmd: int) -> int:
    return node_id << 5 | cmd


def split_id(arbitration_id: int) -> tuple[int, int]:
    """(node_id, cmd_id) of an 11-bit CANSimple id."""
    return arbitration_id >> 5, arbitration_id & 0x1F


def check_node_id(name: str, v: object) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= NODE_ID_MAX:
        raise ConfigError(f"{name} must be a CANSimple node id in 0..{NODE_ID_MAX} for the odrive "
                          f"actuator, got {v!r}")
    return v


_MSG = {c: DATABASE.get_message_by_frame_id(int(c)) for c in Cmd}
_F32 = struct.Struct("<f")


def f32(x: float) -> float:
    """x rounded to IEEE 754 single precision, as a float32 field carries it."""
    return _F32.unpack(_F32.pack(x))[0]


def message(cmd: Cmd) -> cantools.database.Message:
    return _MSG[cmd]


def cycle_time_ms(cmd: Cmd) -> int:
    """The DBC's GenMsgCycleTime (heartbeat 100 ms, encoder estimates 10 ms: ODrive's defaults)."""
    return int(_MSG[cmd].cycle_time or 0)


def encode(node_id: int, cmd: Cmd, **signals: float) -> tuple[int, bytes]:
    """One frame: (node_id << 5 | cmd, the DBC's packing of ``signals``)."""
    m = _MSG[cmd]
    return arbitration_id(node_id, cmd), bytes(m.encode(signals)) if m.signals else b""


def _needed(m: cantools.database.Message) -> int:
    """Bytes the message's signals occupy (hosts send 4-byte Set_Axis_State / Set_Input_Torque
    where the DBC says 8)."""
    return max(((s.start + s.length + 7) // 8 for s in m.signals), default=0)


_NEEDED = {c: _needed(m) for c, m in _MSG.items()}


def decode(cmd: Cmd, data: bytes) -> dict[str, float]:
    """The DBC's decoding of one frame's data (raw numbers); ProtocolError BAD_LENGTH when it
    is shorter than its signals or longer than the DBC's length."""
    m = _MSG[cmd]
    if not _NEEDED[cmd] <= len(data) <= max(m.length, 8):
        raise ProtocolError("BAD_LENGTH", f"{m.name}: {len(data)} bytes, its signals need {_NEEDED[cmd]}")
    return m.decode(bytes(data).ljust(m.length, b"\0")[:m.length], decode_choices=False,  # type: ignore[return-value]
                    scaling=True)


class Heartbeat(NamedTuple):
    axis_error: int
    axis_state: int
    motor_error: bool
    encoder_error: bool
    controller_error: bool


def encode_heartbeat(node_id: int, axis_error: int, axis_state: int) -> tuple[int, bytes]:
    return encode(node_id, Cmd.HEARTBEAT, Axis_Error=axis_error, Axis_State=axis_state,
                  Motor_Error_Flag=0, Encoder_Error_Flag=0, Controller_Error_Flag=0,
                  Trajectory_Done_Flag=0)


def decode_heartbeat(data: bytes) -> Heartbeat:
    d = decode(Cmd.HEARTBEAT, data)
    return Heartbeat(int(d["Axis_Error"]), int(d["Axis_State"]), bool(d["Motor_Error_Flag"]),
                     bool(d["Encoder_Error_Flag"]), bool(d["Controller_Error_Flag"]))


def encode_estimates(node_id: int, pos_turns: float, vel_turns_s: float) -> tuple[int, bytes]:
    return encode(node_id, Cmd.GET_ENCODER_ESTIMATES, Pos_Estimate=pos_turns, Vel_Estimate=vel_turns_s)


def decode_estimates(data: bytes) -> tuple[float, float]:
    """(Pos_Estimate [turns], Vel_Estimate [turns/s])."""
    d = decode(Cmd.GET_ENCODER_ESTIMATES, data)
    return float(d["Pos_Estimate"]), float(d["Vel_Estimate"])


def error_names(axis_error: int) -> str:
    """'WATCHDOG_TIMER_EXPIRED|...' (bits without a name in hex), 'NONE' for 0."""
    if not axis_error:
        return "NONE"
    names = [f.name for f in AxisError if f and axis_error & f and f.name]
    rest = axis_error & ~sum(int(f) for f in AxisError)
    return "|".join(names + ([f"0x{rest:X}"] if rest else []))


def state_name(axis_state: int) -> str:
    try:
        return AxisState(axis_state).name
    except ValueError:
        return f"state {axis_state}"


# ---------------------------------------------------------------------------------- the link

class OdriveLink:
    """What the wire does to values, as pure functions shared by the drive, the emulator and
    the in-process lockstep: the pendulum angle quantised to the encoder's counts per
    revolution and carried as float32 turns; the force clamped to the actuator's limit,
    converted to torque through the transmission, carried as float32 N·m, clamped to the
    emulated ODrive's torque limit and converted back."""

    __slots__ = ("counts_per_rev", "max_force_n", "torque_per_n", "n_per_torque", "torque_lim_nm")

    def __init__(self, counts_per_rev: int, max_force_n: float, pulley_radius_m: float,
                 gear_ratio: float) -> None:
        self.counts_per_rev = counts_per_rev
        self.max_force_n = max_force_n
        self.torque_per_n = pulley_radius_m / gear_ratio
        self.n_per_torque = gear_ratio / pulley_radius_m
        self.torque_lim_nm = max_force_n * self.torque_per_n

    # -- angle: plant -> wire -> controller
    def angle_turns(self, angle_rad: float) -> float:
        """The emulated encoder: angle -> whole counts -> turns (as the float32 field carries it)."""
        cpr = self.counts_per_rev
        turns = angle_rad / (2.0 * math.pi)
        return f32(round(turns * cpr) / cpr if cpr else turns)

    @staticmethod
    def turns_angle(pos_turns: float) -> float:
        return pos_turns * (2.0 * math.pi)

    def sensor(self, angle_rad: float) -> float:
        return self.turns_angle(self.angle_turns(angle_rad))

    # -- force: controller -> wire -> actuator
    def torque_nm(self, force_n: float) -> float:
        """The set-point the controller sends: clamped to max_force_n, float32 N·m."""
        lim = self.max_force_n
        f = -lim if force_n < -lim else (lim if force_n > lim else force_n)
        return f32(f * self.torque_per_n)

    def applied_force_n(self, torque_nm: float) -> float:
        """The force the emulated axis applies for a received torque (its torque limit)."""
        lim = self.torque_lim_nm
        t = -lim if torque_nm < -lim else (lim if torque_nm > lim else torque_nm)
        return t * self.n_per_torque

    def command(self, force_n: float) -> float:
        return self.applied_force_n(self.torque_nm(force_n))
