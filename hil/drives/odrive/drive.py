"""ODrive CANSimple as a ``hil.drives.Drive`` (the controller node's side).

Bring-up (before the first cycle): wait for the motor axis' heartbeat; an axis error stops
the bring-up with its name (``--rearm``: Clear_Errors first, the only place besides the
explicit re-arm where it is sent); then Set_Input_Torque 0 (once), Set_Controller_Mode
TORQUE_CONTROL / PASSTHROUGH and Set_Axis_State CLOSED_LOOP_CONTROL, the last two re-sent
every 200 ms until a heartbeat says CLOSED_LOOP_CONTROL with no error (TransportError at the
deadline).

Pacing: the pendulum axis' cyclic Get_Encoder_Estimates. The motor axis' estimates come first
(kept as the motor position and velocity); the pendulum axis' frame completes a Measurement.
CANSimple carries no sample counter, so the sample index is this side's count of pendulum
frames since the bring-up (in lockstep the emulator publishes each sample exactly once).
Per cycle: Set_Input_Torque (force -> torque through the transmission, float32 N·m), which
also feeds the axis watchdog. Heartbeats (both axes) give ``status()``: an axis error ->
FAULT (its names in the detail), the motor axis out of closed loop -> SAFE_STOP; the node
then stops (or holds for a re-arm). The ODrive's cyclic frames are its sign of life
(``peer_heartbeat_ns``): the encoder stream at the loop rate, the heartbeat every 100 ms.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Sequence

from hil.drives import FOREIGN_SENDER, IMPLAUSIBLE, INIT_STATUS, ActuatorConfig, ActuatorKind, \
    DriveStatus, Frame, Link, Measurement, Pacing
from hil.drives.odrive import protocol as P
from hil.errors import ConfigError, HilError, ProtocolError, TransportError
from hil.protocol import Fault, NodeState
from hil.transport import FrameTransport, RxFrame

S = P.AxisState
SAMPLE_MODULUS = 1 << 16
REQUEST_EVERY_NS = 200_000_000


class OdriveError(HilError):
    """The ODrive refused the bring-up (an axis error); the message names the axis and error."""


def _fault_of(axis_error: int) -> Fault:
    return Fault.WATCHDOG_TIMEOUT if axis_error & P.AxisError.WATCHDOG_TIMER_EXPIRED else Fault.INTERNAL


class OdriveDrive:
    """The controller's side of a two-axis ODrive (see hil.drives.Drive)."""

    kind = ActuatorKind.ODRIVE
    paced_by = Pacing.PLANT
    sample_modulus = SAMPLE_MODULUS
    heartbeat_period_ns = 100_000_000      # the node's own heartbeat: CANSimple has none

    def __init__(self, config: ActuatorConfig, period_s: float, max_gap_samples: int,
                 counts_per_rev: int, *, rearm: bool = False) -> None:
        if max_gap_samples < 1:
            raise ConfigError(f"max_gap_samples must be >= 1, got {max_gap_samples!r}")
        self.m = P.check_node_id("node_id", config.node_id)
        self.e = P.check_node_id("encoder_node_id", config.encoder_node_id)
        self.config = config
        self.rearm_at_bring_up = rearm
        self.period_ns = round(period_s * 1e9)
        self.wire = P.OdriveLink(counts_per_rev, config.max_force_n, config.pulley_radius_m,
                                 config.gear_ratio)
        self.link = Link(self.wire.sensor, self.wire.command)
        self.max_step = [config.max_angle_step_rad(period_s, d) for d in range(max_gap_samples + 1)]
        aid = P.arbitration_id
        self.own_ids = frozenset(aid(n, c) for n in (self.m, self.e) for c in (
            P.Cmd.SET_AXIS_STATE, P.Cmd.SET_CONTROLLER_MODE, P.Cmd.SET_INPUT_TORQUE, P.Cmd.CLEAR_ERRORS))
        self._hb = {aid(self.m, P.Cmd.HEARTBEAT): self.m, aid(self.e, P.Cmd.HEARTBEAT): self.e}
        self._enc_m = aid(self.m, P.Cmd.GET_ENCODER_ESTIMATES)
        self._enc_e = aid(self.e, P.Cmd.GET_ENCODER_ESTIMATES)
        self._torque_id = aid(self.m, P.Cmd.SET_INPUT_TORQUE)
        self.rejects: Counter[str] = Counter()
        self.clamped: Counter[str] = Counter()
        self.total_rejects = 0
        self.peer_heartbeat_ns: int | None = None
        self.heartbeats: dict[int, P.Heartbeat] = {}
        self.motor: tuple[float, float] | None = None     # motor axis (pos, vel) [turns, turns/s]
        self.n = 0                      # pendulum frames since bring-up = the next sample index
        self.last: tuple[float, int] | None = None   # (angle, stamp) of the last measurement
        self.up = False
        self._status = INIT_STATUS

    @property
    def rejected(self) -> int:
        return self.total_rejects

    def _reject(self, kind: str) -> None:
        self.rejects[kind] += 1
        self.total_rejects += 1

    # ------------------------------------------------------------------ frames
    def _frames_bring_up(self) -> list[Frame]:
        """Torque control with passthrough input, then closed loop (no torque: exactly one
        Set_Input_Torque per cycle, the lockstep plant advances on each)."""
        m = self.m
        return [P.encode(m, P.Cmd.SET_CONTROLLER_MODE, Control_Mode=int(P.ControlMode.TORQUE_CONTROL),
                         Input_Mode=int(P.InputMode.PASSTHROUGH)),
                P.encode(m, P.Cmd.SET_AXIS_STATE, Axis_Requested_State=int(S.CLOSED_LOOP_CONTROL))]

    def _torque(self, torque_nm: float) -> Frame:
        return self._torque_id, P.encode(self.m, P.Cmd.SET_INPUT_TORQUE, Input_Torque=torque_nm)[1]

    def bring_up(self, io: FrameTransport, deadline_ns: int) -> None:
        """See the module docstring. Raises OdriveError (an axis error, no --rearm) or
        TransportError (no heartbeat, or closed loop not reached, by the deadline)."""
        now = time.monotonic_ns
        hb = self._wait(io, deadline_ns, lambda: self.m in self.heartbeats,
                        f"no heartbeat from the ODrive's motor axis (node {self.m})")
        if self.heartbeats[self.m].axis_error or self.heartbeats.get(self.e, hb).axis_error:
            if not self.rearm_at_bring_up:
                raise OdriveError(f"ODrive axis error at bring-up: {self._error_text()}; nothing was "
                                  "sent (Clear_Errors only with --rearm)")
            for n in (self.m, self.e):
                io.send(*P.encode(n, P.Cmd.CLEAR_ERRORS), now() + 20_000_000)
        next_req = 0
        while True:
            st = self.heartbeats.get(self.m)
            if st is not None and st.axis_state == S.CLOSED_LOOP_CONTROL and not st.axis_error:
                break
            if st is not None and st.axis_error and next_req:
                raise OdriveError(f"ODrive refused closed loop: {self._error_text()}")
            t = now()
            if t >= deadline_ns:
                raise TransportError(f"the ODrive's motor axis (node {self.m}) did not reach "
                                     "CLOSED_LOOP_CONTROL by the start timeout")
            if t >= next_req:
                if not next_req:      # the input torque is 0 before the motor arms
                    io.send(*self._torque(0.0), t + 20_000_000)
                for f in self._frames_bring_up():
                    io.send(*f, t + 20_000_000)
                next_req = t + REQUEST_EVERY_NS
                self.heartbeats.pop(self.m, None)     # wait for a heartbeat after the request
            rx = io.recv(min(next_req, deadline_ns) * 1e-9 - t * 1e-9)
            if rx is not None:
                self._on_other(rx)
        self.up = True
        self._status = DriveStatus(NodeState.RUNNING, Fault.NONE, "CLOSED_LOOP_CONTROL")

    def _wait(self, io: FrameTransport, deadline_ns: int, done, what: str) -> P.Heartbeat:
        while not done():
            left = deadline_ns - time.monotonic_ns()
            if left <= 0:
                raise TransportError(f"{what} by the start timeout")
            rx = io.recv(left * 1e-9)
            if rx is not None:
                self._on_other(rx)
        return self.heartbeats[self.m]

    def _error_text(self) -> str:
        parts = []
        for name, n in (("motor axis", self.m), ("pendulum axis", self.e)):
            h = self.heartbeats.get(n)
            if h is not None and h.axis_error:
                parts.append(f"{name} (node {n}) {P.error_names(h.axis_error)} in {P.state_name(h.axis_state)}")
        return ", ".join(parts) or "none"

    def begin_cycle(self, k: int) -> Sequence[Frame]:
        return ()

    def resync(self) -> None:
        """Forget the last pendulum estimate (the runner restarts its phase lock)."""
        self.last = None

    def on_frame(self, rx: RxFrame) -> Measurement | None:
        can_id = rx.arbitration_id
        if can_id == self._enc_e:
            return self._pendulum(rx) if self.up else None
        if can_id == self._enc_m:
            try:
                self.motor = P.decode_estimates(rx.data)
            except ProtocolError as e:
                self._reject(str(e.kind))
                return None
            self.peer_heartbeat_ns = rx.rx_ns
            return None
        self._on_other(rx)
        return None

    def _on_other(self, rx: RxFrame) -> None:
        can_id = rx.arbitration_id
        node = self._hb.get(can_id)
        if node is not None:
            try:
                self.heartbeats[node] = h = P.decode_heartbeat(rx.data)
            except ProtocolError as e:
                self._reject(str(e.kind))
                return
            self.peer_heartbeat_ns = rx.rx_ns
            if self.up:
                self._update_status(node, h)
        elif can_id in self.own_ids:
            self._reject(FOREIGN_SENDER)

    def _pendulum(self, rx: RxFrame) -> Measurement | None:
        try:
            pos, _vel = P.decode_estimates(rx.data)
        except ProtocolError as e:
            self._reject(str(e.kind))
            return None
        angle = self.wire.turns_angle(pos)
        last = self.last
        if last is not None:
            d = max(1, round((rx.stamp_ns - last[1]) / self.period_ns)) if self.period_ns else 1
            if abs(angle - last[0]) > self.max_step[min(d, len(self.max_step) - 1)]:
                self._reject(IMPLAUSIBLE)
                return None
        self.last = (angle, rx.stamp_ns)
        self.peer_heartbeat_ns = rx.rx_ns
        k = self.n
        self.n = (k + 1) % SAMPLE_MODULUS
        mp = self.motor
        two_pi = 2.0 * math.pi
        return Measurement(k, angle, None if mp is None else mp[0] * two_pi,
                           None if mp is None else mp[1] * two_pi, rx.stamp_ns, rx.rx_ns)

    def _update_status(self, node: int, h: P.Heartbeat) -> None:
        """status() from the last heartbeats of both axes: any axis error -> FAULT; the motor
        axis out of closed loop -> SAFE_STOP; else RUNNING."""
        beats = self.heartbeats
        error = next((beats[n].axis_error for n in (self.m, self.e) if n in beats
                      and beats[n].axis_error), 0)
        motor = beats.get(self.m)
        if error:
            self._status = DriveStatus(NodeState.FAULT, _fault_of(error),
                                       f"ODrive axis error: {self._error_text()}")
        elif motor is not None and motor.axis_state != S.CLOSED_LOOP_CONTROL:
            self._status = DriveStatus(NodeState.SAFE_STOP, Fault.NONE,
                                       f"motor axis in {P.state_name(motor.axis_state)}")
        else:
            self._status = DriveStatus(NodeState.RUNNING, Fault.NONE, "CLOSED_LOOP_CONTROL")

    # ------------------------------------------------------------------ set-points
    def setpoint(self, force_n: float, sample: int) -> Sequence[Frame]:
        lim = self.config.max_force_n
        if not -lim <= force_n <= lim:
            self.clamped["max_force_n"] += 1
        return (self._torque(self.wire.torque_nm(force_n)),)

    def safe_setpoint(self, sample: int) -> Sequence[Frame]:
        """Torque 0 and the motor axis to IDLE (disarmed)."""
        return (self._torque(0.0),
                P.encode(self.m, P.Cmd.SET_AXIS_STATE, Axis_Requested_State=int(S.IDLE)))

    def rearm(self, sample: int) -> Sequence[Frame]:
        """One step of the explicit re-arm, from the last heartbeats: an axis error ->
        Clear_Errors (that axis); IDLE without error -> torque mode and closed loop. Always
        with a torque 0 (the lockstep plant advances on it)."""
        out: list[Frame] = []
        for n in (self.m, self.e):
            h = self.heartbeats.get(n)
            if h is not None and h.axis_error:
                out.append(P.encode(n, P.Cmd.CLEAR_ERRORS))
        if not out:
            out = self._frames_bring_up()
        return (*out, self._torque(0.0))

    def hold(self) -> Sequence[Frame]:
        """Torque 0: the armed axis' watchdog is fed by set-points only, and the real-time loop
        locks its phase for up to 60 periods before its first one."""
        return (self._torque(0.0),)

    def heartbeat(self, state: NodeState, fault: Fault) -> Sequence[Frame]:
        return ()        # CANSimple has no host heartbeat: every set-point feeds the axis watchdog

    def status(self) -> DriveStatus:
        return self._status

    def truth(self) -> tuple[float, float] | None:
        return None

    def bring_down(self, io: FrameTransport, deadline_ns: int, sample: int) -> None:
        """Torque 0 and IDLE, twice (one lost frame must not leave the motor armed)."""
        for _ in range(2):
            for f in self.safe_setpoint(sample):
                io.send(*f, deadline_ns)
