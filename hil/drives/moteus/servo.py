"""The emulated moteus servo (pure: no I/O, no clock; times are passed in, in ns).

It decodes the register protocol (hil.drives.moteus.registers), keeps moteus' mode and fault,
and answers the registers a client reads. What it implements:

* mode 0 (stop): the bridge off, torque 0 at once; clears a fault or a position timeout;
* mode 10 (position) with kp_scale = kd_scale = 0: the torque is the feedforward torque
  (0x022), clamped to the command's maximum torque (0x025) and the servo's own limit. Other
  kp/kd scales are refused (counted UNSUPPORTED): the paper's pendulum has no cart position
  for a position loop to act on, so registers 0x001 / 0x002 (motor position / velocity) read
  NaN. Other modes are refused too (UNSUPPORTED);
* the watchdog: in mode 10, no command for the command's watchdog timeout (0x027; 0 or
  absent: the servo's default, ``watchdog_ns``; NaN: none) -> mode 11 (position timeout), the
  torque ramps to zero over ``ramp_ns`` of plant time; latched until a stop command, position
  commands are ignored meanwhile;
* a fault (``fault(code)``, e.g. 33 motor driver fault): mode 1, torque 0, latched until stop;
* the pendulum angle on the auxiliary encoder: encoder 1 position (0x052) in revolutions
  (velocity 0x053: NaN, the sensor model measures the angle only); the millisecond counter
  (0x070) is the servo's clock = the plant's time; identification registers 0x100-0x122.

A frame that does not parse, or that comes from this servo's own id, is refused whole and
counted; frames for other ids are ignored.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import NamedTuple

from hil.drives import FOREIGN_SENDER, ActuatorConfig, ActuatorKind, Frame, Pacing
from hil.drives.moteus import registers as R
from hil.drives.moteus.registers import Mode, Reg
from hil.drives.moteus.scaling import BROADCAST_ID, TAU, max_torque_nm, servo_id_of
from hil.errors import ConfigError, ProtocolError
from hil.protocol import Fault, NodeState

UNSUPPORTED = "UNSUPPORTED"
PARSE_CACHE = 64                    # decoded frames kept (the query repeats every cycle)
LATCHED_MODES = (Mode.FAULT, Mode.TIMEOUT)
# what the emulated servo says it is (moteus-style identification; model 0x00 = emulated)
IDENTITY: dict[int, float] = {Reg.MODEL_NUMBER: 0.0, Reg.FIRMWARE_VERSION: float(0x010A), Reg.REGISTER_MAP_VERSION: 5.0,
            Reg.SERIAL_NUMBER1: float(0x48494C), Reg.SERIAL_NUMBER2: 0.0, Reg.SERIAL_NUMBER3: 1.0}


@dataclass(frozen=True, slots=True)
class ServoParams:
    servo_id: int
    max_torque_nm: float            # the servo's own torque limit
    watchdog_ns: int                # servo.default_timeout_s
    ramp_ns: int = 50_000_000       # position timeout: the torque ramps to zero over this
    voltage_v: float = 24.0
    temperature_c: float = 30.0

    def __post_init__(self) -> None:
        if not 1 <= self.servo_id <= 126:
            raise ConfigError(f"servo_id must be in 1..126, got {self.servo_id!r}")
        if not (math.isfinite(self.max_torque_nm) and self.max_torque_nm > 0):
            raise ConfigError(f"max_torque_nm must be a positive number, got {self.max_torque_nm!r}")
        if not self.watchdog_ns > 0:
            raise ConfigError(f"watchdog must be > 0, got {self.watchdog_ns!r} ns")
        if self.ramp_ns < 0:
            raise ConfigError(f"ramp must be >= 0, got {self.ramp_ns!r} ns")

    @classmethod
    def of(cls, config: ActuatorConfig, watchdog_ns: int, ramp_ns: int = 50_000_000) -> ServoParams:
        return cls(servo_id_of(config), max_torque_nm(config), watchdog_ns, ramp_ns)


class Outcome(NamedTuple):
    """What one received frame did: the reply to send (or None), whether it was a command
    (position or stop: in lockstep each advances the plant one period), and with
    ``handle(defer=True)`` the reads of a command to answer once the plant has advanced
    (``answer(pending, plant_ns)``)."""

    reply: Frame | None
    command: bool
    pending: tuple[int, tuple[R.Read, ...]] | None = None


NO_OUTCOME = Outcome(None, False)


class MoteusServo:
    """One emulated moteus (see the module docstring)."""

    kind = ActuatorKind.MOTEUS
    paced_by = Pacing.SYNC

    def __init__(self, params: ServoParams) -> None:
        self.params = params
        self.own_id_source = params.servo_id
        self.mode = Mode.STOPPED
        self.fault_code = 0
        self.torque_nm = 0.0              # the commanded (clamped) torque in mode 10
        self.ramp_from_nm = 0.0
        self.ramp_start_ns = 0
        self.last_command_ns: int | None = None
        self.timeout_ns: int | None = params.watchdog_ns
        self.rejects: Counter[str] = Counter()
        self.clamped = 0                  # commands whose torque the limits clamped
        self.commands = 0                 # valid commands (position or stop)
        self.ignored_latched = 0          # position commands ignored in mode 1 / 11
        self.watchdog_trips = 0
        self.tripped_ns: int | None = None  # plant time of the first watchdog trip (a stop clears the mode)
        self.tripped_clock_ns: int | None = None   # ... and the clock's time of it
        self.replies = 0
        self.angle_rad = 0.0              # the pendulum encoder's reading (set by the runner)
        self._parsed: dict[bytes, R.Request] = {}
        self._values = _static_values(params)

    @property
    def rejected(self) -> int:
        return sum(self.rejects.values())

    @property
    def state(self) -> NodeState:
        return {Mode.POSITION: NodeState.RUNNING, Mode.STOPPED: NodeState.READY,
                Mode.TIMEOUT: NodeState.SAFE_STOP}.get(self.mode, NodeState.FAULT)

    @property
    def fault(self) -> Fault:
        return {Mode.TIMEOUT: Fault.WATCHDOG_TIMEOUT, Mode.FAULT: Fault.INTERNAL}.get(self.mode, Fault.NONE)

    # ------------------------------------------------------------------ inputs
    def handle(self, arbitration_id: int, data: bytes, now_ns: int, plant_ns: int,
               defer: bool = False) -> Outcome:
        """A received frame at now_ns (monotonic; the watchdog's clock), plant time plant_ns.
        ``defer``: a command's reads are answered later (lockstep: after the advance)."""
        src, dst, reply, prefix = R.split_id(arbitration_id)
        sid = self.params.servo_id
        if prefix or dst not in (sid, BROADCAST_ID):
            return NO_OUTCOME
        if src == sid:
            self.rejects[FOREIGN_SENDER] += 1
            return NO_OUTCOME
        req = self._parsed.get(data)
        if req is None:
            try:
                req = R.parse_request(data)
            except ProtocolError as e:
                self.rejects[str(e.kind)] += 1
                return NO_OUTCOME
            if len(self._parsed) >= PARSE_CACHE:
                self._parsed.clear()
            self._parsed[bytes(data)] = req     # a client repeats its queries byte for byte
        command = False
        if Reg.MODE in req.writes:
            command = self._command(req.writes, now_ns, plant_ns)
            if not command:
                return NO_OUTCOME
        if not (reply and req.reads):
            return Outcome(None, command)
        if defer and command:
            return Outcome(None, command, (src, req.reads))
        return Outcome(self.answer((src, req.reads), plant_ns), command)

    def answer(self, pending: tuple[int, tuple[R.Read, ...]], plant_ns: int) -> Frame:
        """The reply to ``pending`` (requester, reads) with the registers at plant_ns."""
        self.replies += 1
        src, reads = pending
        return (R.can_id(self.params.servo_id, src),
                R.pad_fd(R.build_reply(reads, self.values(plant_ns))))

    def _command(self, w: dict[int, float], now_ns: int, plant_ns: int) -> bool:
        mode = w[Reg.MODE]
        if mode == Mode.STOPPED:
            self.mode, self.fault_code, self.torque_nm = Mode.STOPPED, 0, 0.0
            self.last_command_ns = None
            self.commands += 1
            return True
        if mode != Mode.POSITION:
            self.rejects[UNSUPPORTED] += 1
            return False
        if w.get(Reg.COMMAND_KP_SCALE, 1.0) != 0.0 or w.get(Reg.COMMAND_KD_SCALE, 1.0) != 0.0:
            self.rejects[UNSUPPORTED] += 1      # a position loop: the plant has no cart position
            return False
        self.commands += 1
        if self.mode in LATCHED_MODES:
            self.ignored_latched += 1
            return True                         # a valid command: the lockstep plant still advances
        ff = w.get(Reg.COMMAND_FEEDFORWARD_TORQUE, 0.0)
        ff = 0.0 if math.isnan(ff) else ff
        lim = self.params.max_torque_nm
        mt = w.get(Reg.COMMAND_MAXIMUM_TORQUE, math.nan)
        if not math.isnan(mt) and mt < lim:
            lim = max(mt, 0.0)
        if abs(ff) > lim:
            self.clamped += 1
            ff = lim if ff > 0 else -lim
        timeout = w.get(Reg.COMMAND_TIMEOUT, 0.0)
        self.timeout_ns = (None if math.isnan(timeout) else
                           self.params.watchdog_ns if timeout <= 0 else round(timeout * 1e9))
        self.mode, self.torque_nm, self.last_command_ns = Mode.POSITION, ff, now_ns
        return True

    def watchdog_deadline_ns(self) -> int | None:
        if self.mode is Mode.POSITION and self.last_command_ns is not None and self.timeout_ns:
            return self.last_command_ns + self.timeout_ns
        return None

    def check_watchdog(self, now_ns: int, plant_ns: int) -> bool:
        """Trip the watchdog if its deadline has passed -> True when it tripped now."""
        due = self.watchdog_deadline_ns()
        if due is None or now_ns < due:
            return False
        self.watchdog_trips += 1
        if self.tripped_ns is None:
            self.tripped_ns, self.tripped_clock_ns = plant_ns, now_ns
        self.ramp_from_nm, self.ramp_start_ns = self.torque_nm, plant_ns
        self.mode, self.torque_nm = Mode.TIMEOUT, 0.0
        return True

    def trip_fault(self, code: int) -> None:
        """A fault of the emulated hardware (moteus fault code, e.g. 33 motor driver fault)."""
        self.mode, self.fault_code, self.torque_nm = Mode.FAULT, code, 0.0

    # ------------------------------------------------------------------ outputs
    def applied_torque(self, plant_ns: int) -> float:
        if self.mode is Mode.POSITION:
            return self.torque_nm
        if self.mode is Mode.TIMEOUT and self.params.ramp_ns:
            frac = (plant_ns - self.ramp_start_ns) / self.params.ramp_ns
            return 0.0 if frac >= 1.0 else self.ramp_from_nm * (1.0 - max(frac, 0.0))
        return 0.0

    def values(self, plant_ns: int) -> dict[int, float]:
        """Every register this servo answers, now (one dict, updated in place)."""
        v = self._values
        v[Reg.MODE] = float(self.mode)
        v[Reg.TORQUE] = self.applied_torque(plant_ns)
        v[Reg.FAULT] = float(self.fault_code)
        v[Reg.ENCODER_1_POSITION] = self.angle_rad / TAU
        v[Reg.MILLISECOND_COUNTER] = float((plant_ns // 1_000_000) & 0x7FFFFFFF)
        return v


def _static_values(p: ServoParams) -> dict[int, float]:
    """The registers that do not change while the emulator runs."""
    nan = math.nan
    v: dict[int, float] = {
        Reg.POSITION: nan, Reg.VELOCITY: nan, Reg.Q_CURRENT: nan, Reg.D_CURRENT: nan,
        Reg.ABS_POSITION: nan, Reg.MOTOR_TEMPERATURE: nan, Reg.TRAJECTORY_COMPLETE: 0.0,
        Reg.HOME_STATE: 0.0, Reg.VOLTAGE: p.voltage_v, Reg.TEMPERATURE: p.temperature_c,
        Reg.ENCODER_0_POSITION: nan, Reg.ENCODER_0_VELOCITY: nan, Reg.ENCODER_1_VELOCITY: nan,
        Reg.MULTIPLEX_ID: float(p.servo_id)}
    v.update(IDENTITY)
    return v
