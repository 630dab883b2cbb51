"""The emulated ODrive (one v3.x board, two axes) as a ``hil.drives.DriveEmulator``.

The motor axis (``ActuatorConfig.node_id``) drives the cart through the transmission; the
other axis (``encoder_node_id``) has no motor, only the encoder on the pendulum's pivot. It
is plant-paced (``Pacing.PLANT``) and runs in the plant node's runners (hil.nodes.plant):
each sample the plant hands it the angle and it publishes Get_Encoder_Estimates of the motor
axis, then of the pendulum axis (the one that paces the controller).

Axis state machine (each axis, CANSimple commands to its node id):

    IDLE --Set_Axis_State CLOSED_LOOP_CONTROL (no axis error; motor axis only)--> CLOSED_LOOP_CONTROL
    CLOSED_LOOP_CONTROL --Set_Axis_State IDLE--> IDLE
    any --watchdog timeout in closed loop--> IDLE, axis error WATCHDOG_TIMER_EXPIRED
    IDLE (error) --Clear_Errors--> IDLE (no error); closed loop is refused while an error is set
    the pendulum axis (no motor) refuses closed loop: axis error INVALID_STATE

Set_Input_Torque acts in CLOSED_LOOP_CONTROL with control mode TORQUE_CONTROL; the torque is
clamped to the torque limit (``torque_nm(max_force_n)``, counted in ``clamped``); out of closed
loop the motor is disarmed and applies nothing, at once (a real ODrive has no stop ramp, so
``SafetyParams.ramp_ns`` does not apply). Every Set_Input_Torque is answered with a Setpoint
(the force applied from now on), so a lockstep plant advances one period per cycle whatever
the axis state. Watchdog (ODrive's ``axis.config.watchdog_timeout``, here
``SafetyParams.watchdog_ns``): every frame addressed to an axis feeds it, as the firmware
does; it is checked in closed loop.

Settings: ``heartbeat_rate_ms`` (ODrive's ``heartbeat_rate_ms``, default the DBC's 100 ms) and
``encoder_every`` (encoder estimates every N samples: ``encoder_rate_ms`` = N periods; 1 in
lockstep). Encoder resolution: the scenario's ``sensor.counts_per_rev`` (the angle is
quantised to whole counts, then carried as float32 turns).

Deviations, said here so nobody is surprised: the cyclic encoder messages start when the
motor axis first enters closed loop (a real ODrive streams from power-up; lockstep needs the
first sample to reach a controller that is listening), and each sample is published once
(the lockstep plant's re-send of an unanswered sample is dropped: CANSimple has no sample
counter, so a copy would count as a new sample). Get_Version (0x00) is answered to a 0-byte
data frame (the bench's transport drops remote frames) with hardware 3.6, firmware 0.5.6.
The heartbeat of the pendulum axis and the Get_Version reply go out with the next encoder
frames (``status_frame`` is the motor axis' heartbeat).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence

from hil.drives import (
    FOREIGN_SENDER,
    IMPLAUSIBLE,
    ActuatorConfig,
    ActuatorKind,
    Frame,
    Pacing,
    SafetyParams,
    Setpoint,
)
from hil.drives.odrive import protocol as P
from hil.errors import ConfigError, ProtocolError
from hil.protocol import Fault, NodeState
from plant_emulator.pendulum import PendulumParams, cart_acceleration

S = P.AxisState
HEARTBEAT_MS = P.cycle_time_ms(P.Cmd.HEARTBEAT)
VERSION = dict(Protocol_Version=2, Hw_Version_Major=3, Hw_Version_Minor=6, Hw_Version_Variant=56,
               Fw_Version_Major=0, Fw_Version_Minor=5, Fw_Version_Revision=6,
               Fw_Version_Unreleased=0)
_FAULT_ERROR = {Fault.WATCHDOG_TIMEOUT: P.AxisError.WATCHDOG_TIMER_EXPIRED,
                Fault.HEARTBEAT_TIMEOUT: P.AxisError.WATCHDOG_TIMER_EXPIRED}


class Axis:
    """One axis' state: what its heartbeat says and what it was told."""

    __slots__ = ("node_id", "has_motor", "state", "error", "control_mode", "input_mode",
                 "torque_nm", "fed_ns")

    def __init__(self, node_id: int, has_motor: bool) -> None:
        self.node_id = node_id
        self.has_motor = has_motor
        self.state = S.IDLE
        self.error = 0
        self.control_mode = P.ControlMode.POSITION_CONTROL   # ODrive's default
        self.input_mode = P.InputMode.PASSTHROUGH
        self.torque_nm = 0.0
        self.fed_ns: int | None = None

    def heartbeat(self) -> Frame:
        return P.encode_heartbeat(self.node_id, self.error, int(self.state))


class OdriveEmulator:
    """The emulated two-axis ODrive (see the module docstring and hil.drives.DriveEmulator)."""

    kind = ActuatorKind.ODRIVE
    paced_by = Pacing.PLANT

    def __init__(self, config: ActuatorConfig, safety: SafetyParams, counts_per_rev: int,
                 plant: PendulumParams, period_s: float) -> None:
        m = P.check_node_id("node_id", config.node_id)
        e = P.check_node_id("encoder_node_id", config.encoder_node_id)
        hb = config.heartbeat_rate_ms
        if isinstance(hb, bool) or not isinstance(hb, int) or hb <= 0:
            raise ConfigError(f"heartbeat_rate_ms must be a positive integer, got {hb!r}")
        every = config.encoder_every
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ConfigError(f"encoder_every must be an integer >= 1, got {every!r}")
        self.config = config
        self.safety = safety
        self.link = P.OdriveLink(counts_per_rev, config.max_force_n, config.pulley_radius_m,
                                 config.gear_ratio)
        self.plant, self.period_s = plant, period_s
        self.heartbeat_period_ns = hb * 1_000_000
        self.encoder_every = every
        self.motor, self.pend = Axis(m, True), Axis(e, False)
        self.axes = {m: self.motor, e: self.pend}
        self.own_ids = frozenset(P.arbitration_id(n, c) for n in (m, e)
                                 for c in (P.Cmd.HEARTBEAT, P.Cmd.GET_ENCODER_ESTIMATES, P.Cmd.GET_VERSION))
        self._in_ids = {P.arbitration_id(n, c): (self.axes[n], c) for n in (m, e)
                        for c in (P.Cmd.SET_AXIS_STATE, P.Cmd.SET_CONTROLLER_MODE,
                                  P.Cmd.SET_INPUT_TORQUE, P.Cmd.CLEAR_ERRORS, P.Cmd.GET_VERSION)}
        self.rejects: Counter[str] = Counter()
        self.clamped: Counter[str] = Counter()
        self.total_rejects = 0
        self.peer_heartbeat_ns: int | None = None
        self.commands = 0                # Set_Input_Torque frames accepted
        self.ignored_latched = 0         # Set_Input_Torque while the motor axis is not in closed loop
        self.watchdog_trips = 0
        self.refused = Counter[str]()    # state requests refused, by reason
        self.fault = Fault.NONE
        self.ramp_start_ns: int | None = None  # plant time of the first fault (its latch)
        self.changed = True
        self.streaming = False           # encoder messages started (first closed loop)
        self.published = -1              # last sample whose encoder frames went out
        self.pending: list[Frame] = []   # pendulum heartbeat, Get_Version replies
        self.cart = (0.0, 0.0)           # cart position [m], velocity [m/s] (motor axis estimates)
        self._turns = 0.0                # pendulum angle of the last publication [turns]

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> NodeState:
        """The motor axis in the bench's vocabulary: error -> FAULT, closed loop -> RUNNING,
        IDLE after closed loop -> SAFE_STOP, IDLE before -> READY (INIT before any frame)."""
        if self.motor.error:
            return NodeState.FAULT
        if self.motor.state is S.CLOSED_LOOP_CONTROL:
            return NodeState.RUNNING
        if self.streaming:
            return NodeState.SAFE_STOP
        return NodeState.READY if self.peer_heartbeat_ns is not None else NodeState.INIT

    @property
    def rejected(self) -> int:
        return self.total_rejects

    def _reject(self, kind: str) -> None:
        self.rejects[kind] += 1
        self.total_rejects += 1

    def _set_state(self, axis: Axis, state: S, error: int = 0) -> None:
        if axis.state is not state or error & ~axis.error:
            self.changed = True
        axis.state = state
        axis.error |= error
        if state is not S.CLOSED_LOOP_CONTROL:
            axis.torque_nm = 0.0

    # ------------------------------------------------------------------ inputs
    def on_frame(self, arbitration_id: int, data: bytes, now_ns: int, plant_ns: int) -> Setpoint | None:
        hit = self._in_ids.get(arbitration_id)
        if hit is None:
            if arbitration_id in self.own_ids:
                self._reject(FOREIGN_SENDER)
            return None            # another node's frame: not for this board
        axis, cmd = hit
        if cmd is P.Cmd.GET_VERSION:     # the request is empty; with data it is another node's reply
            if data:
                self._reject(FOREIGN_SENDER)
            else:
                self.pending.append(P.encode(axis.node_id, P.Cmd.GET_VERSION, **VERSION))
            return None
        try:
            d = P.decode(cmd, data) if cmd is not P.Cmd.SET_INPUT_TORQUE else None
        except ProtocolError as e:
            self._reject(str(e.kind))
            return None
        axis.fed_ns = now_ns       # any frame to the axis feeds its watchdog (as the firmware)
        self.peer_heartbeat_ns = now_ns
        if cmd is P.Cmd.SET_INPUT_TORQUE:
            return self._torque(axis, data, plant_ns)
        assert d is not None
        if cmd is P.Cmd.SET_AXIS_STATE:
            self._request(axis, int(d.get("Axis_Requested_State", 0)))
        elif cmd is P.Cmd.SET_CONTROLLER_MODE:
            try:
                axis.control_mode = P.ControlMode(int(d["Control_Mode"]))
                axis.input_mode = P.InputMode(int(d["Input_Mode"]))
            except ValueError:
                self._reject("UNSUPPORTED_MODE")   # only torque control / passthrough is emulated
        elif cmd is P.Cmd.CLEAR_ERRORS:
            if axis.error:
                axis.error = 0
                self.changed = True
                if axis is self.motor:
                    self.fault = Fault.NONE
        return None

    def _request(self, axis: Axis, requested: int) -> None:
        if requested == S.IDLE:
            self._set_state(axis, S.IDLE)
        elif requested == S.CLOSED_LOOP_CONTROL:
            if axis.error:
                self.refused["closed loop with an axis error"] += 1
            elif not axis.has_motor:
                self.refused["closed loop on the axis without a motor"] += 1
                self._set_state(axis, S.IDLE, P.AxisError.INVALID_STATE)
            else:
                self._set_state(axis, S.CLOSED_LOOP_CONTROL)
                if axis is self.motor:
                    self.streaming = True
        else:
            self.refused[f"state {requested} (not emulated)"] += 1

    def _torque(self, axis: Axis, data: bytes, plant_ns: int) -> Setpoint | None:
        try:
            t = float(P.decode(P.Cmd.SET_INPUT_TORQUE, data)["Input_Torque"])
        except ProtocolError as e:
            self._reject(str(e.kind))
            return None
        if not math.isfinite(t) or axis is not self.motor:
            self._reject(IMPLAUSIBLE)
            return None
        self.commands += 1
        lim = self.link.torque_lim_nm
        if abs(t) > lim:
            self.clamped["torque_lim"] += 1
        if axis.state is S.CLOSED_LOOP_CONTROL and axis.control_mode is P.ControlMode.TORQUE_CONTROL:
            axis.torque_nm = t
        else:
            self.ignored_latched += 1
        return Setpoint(self.applied_force(plant_ns), self.published & 0xFFFF)

    def watchdog_deadline_ns(self) -> int | None:
        m = self.motor
        if m.state is S.CLOSED_LOOP_CONTROL and m.fed_ns is not None:
            return m.fed_ns + self.safety.watchdog_ns
        return None

    def check_watchdog(self, now_ns: int, plant_ns: int) -> bool:
        due = self.watchdog_deadline_ns()
        if due is None or now_ns < due:
            return False
        self.watchdog_trips += 1
        self.enter_safe(Fault.WATCHDOG_TIMEOUT, plant_ns, NodeState.FAULT)
        return True

    def enter_safe(self, fault: Fault, plant_ns: int, state: NodeState = NodeState.SAFE_STOP) -> None:
        """The motor axis to IDLE (disarmed at once); a fault sets its axis error
        (watchdog / heartbeat loss: WATCHDOG_TIMER_EXPIRED, anything else: ESTOP_REQUESTED)."""
        error = 0
        if fault not in (Fault.NONE, Fault.OPERATOR_STOP):
            error = int(_FAULT_ERROR.get(fault, P.AxisError.ESTOP_REQUESTED))
            if self.fault is Fault.NONE:
                self.fault = fault
                self.ramp_start_ns = plant_ns     # the latch (disarmed at once: no ramp)
        self.streaming = True       # stopped after running: SAFE_STOP, not READY
        self._set_state(self.motor, S.IDLE, error)

    # ------------------------------------------------------------------ outputs
    def applied_force(self, plant_ns: int) -> float:
        m = self.motor
        if m.state is not S.CLOSED_LOOP_CONTROL:
            return 0.0
        return self.link.applied_force_n(m.torque_nm)

    def truth_frames(self, x: tuple[float, float]) -> Sequence[Frame]:
        return ()     # CANSimple has no truth frame

    def measurement_frames(self, angle_rad: float, sample: int) -> Sequence[Frame]:
        out, self.pending = self.pending, []
        if not self.streaming or sample == self.published or sample % self.encoder_every:
            return out
        turns = self.link.angle_turns(angle_rad)
        # the encoder's own velocity estimate: the quantised angle's difference over the samples
        # since the last publication (the rate the controller could compute itself)
        dt = self.period_s * (sample - self.published if self.published >= 0 else 1)
        vel_turns_s = (turns - self._turns) / dt if self.published >= 0 else 0.0
        self._move_cart((turns * 2.0 * math.pi, vel_turns_s * 2.0 * math.pi), dt)
        self.published, self._turns = sample, turns
        turns_per_m = self.config.gear_ratio / (2.0 * math.pi * self.config.pulley_radius_m)
        pos, vel = self.cart
        out.append(P.encode_estimates(self.motor.node_id, pos * turns_per_m, vel * turns_per_m))
        out.append(P.encode_estimates(self.pend.node_id, turns, vel_turns_s))
        return out

    def _move_cart(self, x: tuple[float, float], dt: float) -> None:
        """The cart under the applied force over dt (semi-implicit Euler), for the motor axis'
        estimates only (the pendulum model has no cart state)."""
        acc = cart_acceleration(0.0, x, self.applied_force(0), self.plant)
        pos, vel = self.cart
        vel += acc * dt
        self.cart = (pos + vel * dt, vel)

    def status_frame(self) -> Frame:
        self.changed = False
        self.pending.append(self.pend.heartbeat())
        return self.motor.heartbeat()
