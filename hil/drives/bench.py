"""The bench protocol (hil/protocol/bench.dbc) as a drive: both sides of the actuator link.

Every received frame is decoded and checked (length, CRC, enum, range, E2E counter); a frame
with an id only this side sends is a spoof (FOREIGN_SENDER); values no actuator or pendulum
produces are IMPLAUSIBLE (a RUN force beyond the actuator's max_force_n, a SAFE_STOP /
DISABLED / REARM carrying a force, a SENSOR sample more than max_gap_samples after the last or
before it, an angle jump beyond max_rate_rad_s * elapsed periods + angle_tolerance_rad).
Refusals are counted by kind.

``BenchDrive`` (controller side) keeps the newest SENSOR, PLANT_TRUTH and PLANT_STATUS and
builds COMMAND and CONTROLLER_STATUS. The plant paces the cycle; nothing to bring up.

``BenchEmulator`` (plant side) is the emulated actuator with its watchdog and latched safe
state:

    INIT --RUN--> RUNNING <--RUN-- READY          DISABLED: READY, force 0
      any state --SAFE_STOP command--> SAFE_STOP (fault NONE: a commanded stop)
      READY/RUNNING --no valid COMMAND for watchdog_ns--> SAFE_STOP, fault WATCHDOG_TIMEOUT
      SAFE_STOP/FAULT --REARM--> READY (fault cleared); RUN/DISABLED are ignored until then
      non-finite plant state --> FAULT, fault OUT_OF_RANGE

In SAFE_STOP/FAULT the force ramps linearly from the force applied at the trip to zero over
ramp_ns of plant time. The watchdog is armed from the first valid command on, in READY and
RUNNING.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

from hil.drives import (
    FOREIGN_SENDER,
    IMPLAUSIBLE,
    INIT_STATUS,
    LATCHED,
    ActuatorConfig,
    ActuatorKind,
    DriveStatus,
    Frame,
    Link,
    Measurement,
    Pacing,
    SafetyParams,
    Setpoint,
)
from hil.errors import ConfigError, ProtocolError
from hil.protocol import (
    COMMAND_ID,
    CONTROLLER_STATUS_ID,
    PLANT_STATUS_ID,
    PLANT_TRUTH_ID,
    SENSOR_ID,
    Command,
    CounterCheck,
    Fault,
    Heartbeat,
    Mode,
    Node,
    NodeState,
    Sensor,
    Truth,
    encode_command,
    encode_sensor,
    encode_status,
    encode_truth,
    quantise_angle,
    quantise_force,
)
from hil.protocol import decode as _decode
from hil.protocol.codec import DATABASE
from hil.transport import FrameTransport, RxFrame

CONTROLLER_IDS = frozenset({COMMAND_ID, CONTROLLER_STATUS_ID})
PLANT_IDS = frozenset({SENSOR_ID, PLANT_STATUS_ID, PLANT_TRUTH_ID})
ARMED = (NodeState.READY, NodeState.RUNNING)
SAMPLE_MODULUS = 1 << 16
DEFAULT_ACTUATOR = ActuatorConfig()


def clamp(force_n: float, limit_n: float) -> float:
    return -limit_n if force_n < -limit_n else (limit_n if force_n > limit_n else force_n)


def bench_link(max_force_n: float) -> Link:
    """The bench's wire, in process: the set-point clamped to the actuator's limit, then the
    codec's scaling (bit for bit what BenchDrive.setpoint -> COMMAND -> the plant delivers)."""
    return Link(quantise_angle, lambda force_n: quantise_force(clamp(force_n, max_force_n)))


def nominal_period_ns(arbitration_id: int) -> int:
    """The DBC's GenMsgCycleTime of a frame, in ns (e.g. 10 ms for the status heartbeats)."""
    ms = DATABASE.get_message_by_frame_id(arbitration_id).cycle_time or 0
    return int(ms) * 1_000_000


PLANT_STATUS_PERIOD_NS = nominal_period_ns(PLANT_STATUS_ID)
CONTROLLER_STATUS_PERIOD_NS = nominal_period_ns(CONTROLLER_STATUS_ID)


class RxCheck:
    """Decode and counter-check received frames; every refusal is counted by kind.

    ``own_ids`` are the ids this node transmits: receiving one means another node is sending
    as us (SocketCAN does not loop a socket's own frames back to it), counted FOREIGN_SENDER.
    """

    __slots__ = ("own_ids", "counters", "rejects", "total")

    def __init__(self, own_ids: frozenset[int]) -> None:
        self.own_ids = own_ids
        self.counters = CounterCheck()
        self.rejects: Counter[str] = Counter()
        self.total = 0                      # running sum of rejects

    def reject(self, kind: str) -> None:
        self.rejects[kind] += 1
        self.total += 1

    def check(self, arbitration_id: int, data: bytes) -> Sensor | Command | Heartbeat | Truth | None:
        try:
            frame = _decode(arbitration_id, data)
        except ProtocolError as e:
            self.reject(str(e.kind))
            return None
        if arbitration_id in self.own_ids:
            self.reject(FOREIGN_SENDER)
            return None
        self.counters, kind = self.counters.check(arbitration_id, frame.counter)
        if kind is not None:
            self.reject(str(kind))
            return None
        return frame


class TxSeq:
    """The next E2E counter of each stream this node sends."""

    __slots__ = ("_next",)

    def __init__(self) -> None:
        self._next: dict[int, int] = {}

    def take(self, arbitration_id: int) -> int:
        c = self._next.get(arbitration_id, 0)
        self._next[arbitration_id] = (c + 1) & 0xF
        return c


class BenchDrive:
    """The controller's side of the bench protocol (see hil.drives.Drive)."""

    kind = ActuatorKind.BENCH
    own_ids = CONTROLLER_IDS
    sample_modulus = SAMPLE_MODULUS
    heartbeat_period_ns = CONTROLLER_STATUS_PERIOD_NS

    def __init__(self, config: ActuatorConfig = DEFAULT_ACTUATOR, period_s: float = 1e-3,
                 max_gap_samples: int = SAMPLE_MODULUS // 2 - 1) -> None:
        if not 1 <= max_gap_samples < SAMPLE_MODULUS // 2:
            raise ConfigError(f"max_gap_samples must be in 1..{SAMPLE_MODULUS // 2 - 1}, "
                              f"got {max_gap_samples!r}")
        self.config = config
        self.link = bench_link(config.max_force_n)
        self.max_force_n = config.max_force_n
        # the largest plausible angle change after d samples, for d = 0 .. max_gap_samples
        self.max_step = [config.max_angle_step_rad(period_s, d) for d in range(max_gap_samples + 1)]
        self.rx = RxCheck(CONTROLLER_IDS)
        self.rejects = self.rx.rejects
        self.tx = TxSeq()
        self.clamped: Counter[str] = Counter()
        self.sensor: Sensor | None = None     # the reference of the plausibility check: the newest
                                              # valid SENSOR, or one after a gap too long to judge
        self.last_truth: Truth | None = None
        self.plant_status: Heartbeat | None = None
        self.peer_heartbeat_ns: int | None = None

    @property
    def rejected(self) -> int:
        return self.rx.total

    def bring_up(self, io: FrameTransport, deadline_ns: int) -> None:
        """Nothing to configure: the bench plant enables on the first RUN command."""

    def begin_cycle(self, k: int) -> Sequence[Frame]:
        return ()

    def on_frame(self, rx: RxFrame) -> Measurement | None:
        frame = self.rx.check(rx.arbitration_id, rx.data)
        if frame is None:
            return None
        if isinstance(frame, Sensor):
            last = self.sensor
            if last is not None:
                d = (frame.sample - last.sample) & 0xFFFF
                if d >= len(self.max_step) or abs(frame.angle_rad - last.angle_rad) > self.max_step[d]:
                    self.rx.reject(IMPLAUSIBLE)
                    if len(self.max_step) <= d < 0x8000:
                        # further on than the check can judge (a plant that ran on while this node
                        # was held up): not used, but the next one is judged against it (else every
                        # later SENSOR was rejected against the old one, up to a sensor timeout)
                        self.sensor = frame
                    return None
            self.sensor = frame
            return Measurement(frame.sample, frame.angle_rad, None, None, rx.stamp_ns, rx.rx_ns)
        if isinstance(frame, Truth):
            self.last_truth = frame
        elif isinstance(frame, Heartbeat):
            self.plant_status = frame
            self.peer_heartbeat_ns = rx.rx_ns
        return None

    def resync(self) -> None:
        self.sensor = None

    def _command(self, force_n: float, mode: Mode, sample: int) -> Frame:
        res = encode_command(Command(force_n, mode, sample & 0xFFFF, self.tx.take(COMMAND_ID)))
        for name in res.clamped:
            self.clamped[name] += 1
        return res.arbitration_id, res.data

    def setpoint(self, force_n: float, sample: int) -> Sequence[Frame]:
        lim = self.max_force_n
        if not -lim <= force_n <= lim:
            self.clamped["max_force_n"] += 1
            force_n = clamp(force_n, lim)
        return (self._command(force_n, Mode.RUN, sample),)

    def safe_setpoint(self, sample: int) -> Sequence[Frame]:
        return (self._command(0.0, Mode.SAFE_STOP, sample),)

    def rearm(self, sample: int) -> Sequence[Frame]:
        return (self._command(0.0, Mode.REARM, sample),)

    def hold(self) -> Sequence[Frame]:
        return ()

    def heartbeat(self, state: NodeState, fault: Fault) -> Sequence[Frame]:
        res = encode_status(Heartbeat(Node.CONTROLLER, state, fault, self.rx.total,
                                      self.tx.take(CONTROLLER_STATUS_ID)))
        return ((res.arbitration_id, res.data),)

    def status(self) -> DriveStatus:
        st = self.plant_status
        return INIT_STATUS if st is None else DriveStatus(st.state, st.fault)

    def truth(self) -> tuple[float, float] | None:
        t = self.last_truth
        return None if t is None else (t.x1_rad, t.x2_rad_s)

    def bring_down(self, io: FrameTransport, deadline_ns: int, sample: int) -> None:
        """SAFE_STOP, three times (one lost frame must not leave the plant running)."""
        for _ in range(3):
            for f in self.safe_setpoint(sample):
                io.send(*f, deadline_ns)


class BenchEmulator:
    """The emulated bench actuator (see the module docstring and hil.drives.DriveEmulator)."""

    kind = ActuatorKind.BENCH
    paced_by = Pacing.PLANT
    own_ids = PLANT_IDS
    heartbeat_period_ns = PLANT_STATUS_PERIOD_NS

    def __init__(self, params: SafetyParams, max_force_n: float = DEFAULT_ACTUATOR.max_force_n) -> None:
        self.params = params
        self.max_force_n = max_force_n
        self.peer_heartbeat_ns: int | None = None
        self.rx = RxCheck(PLANT_IDS)
        self.rejects = self.rx.rejects
        self.tx = TxSeq()
        self.state = NodeState.INIT
        self.fault = Fault.NONE
        self.force_n = 0.0               # force of the last accepted RUN command
        self.ramp_from_n = 0.0
        self.ramp_start_ns = 0           # plant time at which the ramp began
        self.last_valid_ns: int | None = None
        self.commands = 0                # valid COMMAND frames accepted
        self.ignored_latched = 0         # valid RUN/DISABLED ignored while latched
        self.watchdog_trips = 0
        self.peer_status: Heartbeat | None = None
        self.clamped: Counter[str] = Counter()   # transmitted values clamped to the DBC range
        self.changed = True              # state changed since the last PLANT_STATUS

    # ------------------------------------------------------------------ inputs
    def on_frame(self, arbitration_id: int, data: bytes, now_ns: int, plant_ns: int) -> Setpoint | None:
        """A received frame at now_ns (plant time plant_ns) -> the accepted set-point or None."""
        frame = self.rx.check(arbitration_id, data)
        if frame is None:
            return None
        if isinstance(frame, Heartbeat):
            self.peer_status = frame
            self.peer_heartbeat_ns = now_ns
            return None
        if not isinstance(frame, Command):  # pragma: no cover - PLANT_IDS covers the rest
            return None
        if (abs(frame.force_n) > self.max_force_n if frame.mode is Mode.RUN
                else frame.force_n != 0.0):
            self.rx.reject(IMPLAUSIBLE)     # beyond the actuator's limit, or a stop with a force
            return None
        self.last_valid_ns = now_ns
        self.commands += 1
        self._apply(frame, plant_ns)
        return Setpoint(self.applied_force(plant_ns), frame.cycle)

    def _apply(self, cmd: Command, plant_ns: int) -> None:
        mode = cmd.mode
        if mode is Mode.RUN or mode is Mode.DISABLED:
            if self.state in LATCHED:
                self.ignored_latched += 1
                return
            new = NodeState.RUNNING if mode is Mode.RUN else NodeState.READY
            self.force_n = cmd.force_n if mode is Mode.RUN else 0.0
            self._set(new)
        elif mode is Mode.SAFE_STOP:
            if self.state not in LATCHED:
                self.enter_safe(Fault.NONE, plant_ns)
        elif mode is Mode.REARM:
            if self.state in LATCHED:
                self.fault = Fault.NONE
                self.force_n = 0.0
                self._set(NodeState.READY)
                self.changed = True

    def _set(self, state: NodeState) -> None:
        if state is not self.state:
            self.state = state
            self.changed = True

    def enter_safe(self, fault: Fault, plant_ns: int, state: NodeState = NodeState.SAFE_STOP) -> None:
        """Latch the safe state (force ramps to zero from what is applied now)."""
        self.ramp_from_n = self.applied_force(plant_ns)
        self.ramp_start_ns = plant_ns
        if self.fault is Fault.NONE:
            self.fault = fault
        self.force_n = 0.0
        self._set(state)
        self.changed = True

    def watchdog_deadline_ns(self) -> int | None:
        if self.state in ARMED and self.last_valid_ns is not None:
            return self.last_valid_ns + self.params.watchdog_ns
        return None

    def check_watchdog(self, now_ns: int, plant_ns: int) -> bool:
        """Trip the watchdog if its deadline has passed -> True when it tripped now."""
        due = self.watchdog_deadline_ns()
        if due is None or now_ns < due:
            return False
        self.watchdog_trips += 1
        self.enter_safe(Fault.WATCHDOG_TIMEOUT, plant_ns)
        return True

    # ------------------------------------------------------------------ outputs
    def applied_force(self, plant_ns: int) -> float:
        """The force the actuator applies at plant time plant_ns."""
        state = self.state
        if state is NodeState.RUNNING:
            return self.force_n
        if state in LATCHED:
            ramp = self.params.ramp_ns
            if ramp == 0:
                return 0.0
            frac = (plant_ns - self.ramp_start_ns) / ramp
            return 0.0 if frac >= 1.0 else self.ramp_from_n * (1.0 - max(frac, 0.0))
        return 0.0

    @property
    def rejected(self) -> int:
        return self.rx.total

    def status_frame(self) -> Frame:
        res = encode_status(Heartbeat(Node.PLANT, self.state, self.fault, self.rx.total,
                                      self.tx.take(PLANT_STATUS_ID)))
        for name in res.clamped:
            self.clamped[name] += 1
        self.changed = False
        return res.arbitration_id, res.data

    def sensor_frame(self, angle_rad: float, sample: int) -> Frame:
        res = encode_sensor(Sensor(angle_rad, sample & 0xFFFF, self.tx.take(SENSOR_ID)))
        for name in res.clamped:
            self.clamped[name] += 1
        return res.arbitration_id, res.data

    def truth_frame(self, x: tuple[float, float]) -> Frame:
        res = encode_truth(Truth(x[0], x[1], self.tx.take(PLANT_TRUTH_ID)))
        for name in res.clamped:
            self.clamped[name] += 1
        return res.arbitration_id, res.data

    def measurement_frames(self, angle_rad: float, sample: int) -> Sequence[Frame]:
        return (self.sensor_frame(angle_rad, sample),)

    def truth_frames(self, x: tuple[float, float]) -> Sequence[Frame]:
        return (self.truth_frame(x),)


def forge_bench(arbitration_id: int, real: bytes, value: float) -> bytes:
    """What a third node that sniffed the bus sends ahead of a real COMMAND or SENSOR: the same
    sample and the counter the real sender is about to use, with ``value`` in it (a force, or an
    angle): E2E cannot tell it from the real one."""
    sample, counter = real[6] | real[7] << 8, real[1] & 0xF
    if arbitration_id == COMMAND_ID:
        return encode_command(Command(value, Mode.RUN, sample, counter)).data
    return encode_sensor(Sensor(value, sample, counter)).data
