"""The drive-protocol layer: how a node talks to an actuator, whatever protocol it speaks.

Two sides, one per node, each a small object with no I/O and no clock of its own (frames
are ``(arbitration_id, data)`` pairs; times are passed in, in ns):

* ``Drive`` - the controller node's view of the actuator (``controller_drive(config)``);
* ``DriveEmulator`` - the emulated actuator inside the plant node (``emulator_drive(...)``).

The runners in ``hil.nodes`` own the bus, the clock and the loop; they call these objects
and send what they return. Implementations: ``bench`` (hil/drives/bench.py, the bench's own
DBC protocol with AUTOSAR E2E), ``cia402`` (hil/drives/cia402/: CiA 402 servo drive and
CiA 406 encoder over CANopen with the `canopen` library; its emulator is SYNC-paced and runs
in hil.drives.cia402.runners.run_axis), ``odrive`` (hil/drives/odrive/: ODrive CANSimple
from ODrive's DBC, plant-paced by the pendulum axis' encoder estimates) and ``moteus``
(hil/drives/moteus/: one moteus servo over CAN FD, frames built by the `moteus` library; its
emulator runs in hil.drives.moteus.runners.run_servo).

Units: the controller speaks force [N] and the pendulum angle [rad]; a drive that takes a
torque converts through ``ActuatorConfig`` (``torque_nm = force_n * pulley_radius_m /
gear_ratio``; the bench's COMMAND carries newtons, so the bench uses no transmission).

The controller side, ``Drive``, in call order:

``bring_up(io, deadline_ns)``
    Configure and enable the actuator before the first cycle (CANopen: NMT reset /
    pre-operational, SDO writes of the PDO maps, modes of operation, torque limits and the
    heartbeat consumer time, NMT start, controlword 0x06 -> 0x07 -> 0x0F until the
    statusword says "operation enabled"). Called once by the runner, before the loop,
    through ``io`` (send / recv / poll of a FrameTransport; SDO is request/response, so it
    may block until ``deadline_ns``). Raises TransportError when the actuator does not
    answer and ConfigError when it refuses a setting: nothing has moved then. The bench:
    nothing to configure (its plant enables on the first RUN command).
``begin_cycle(k) -> frames``
    Frames that open cycle k, sent by the runner before it waits for the measurement of k
    (CANopen: the SYNC the controller produces at the loop rate; it paces the drive's
    synchronous PDOs). The bench: none (its plant paces the cycle with SENSOR). Where
    ``sync_ends_cycle`` is set the real-time loop sends them at the end of cycle k - 1,
    after the set-point, and its answer comes in the loop's idle time: CiA 402, whose
    set-point acts at the next SYNC anyway (cyclic synchronous modes: the sample-to-
    actuation delay is the same one period as with the SYNC at the wake-up, where the
    answer was waited for inside the cycle); moteus, whose set-point carries the query
    (begin_cycle then sends nothing). ``sample_is_slot``: a measurement's ``sample`` is the
    slot whose SYNC it answers (CiA 402), so a late answer to an earlier one is told apart.
``on_frame(rx) -> Measurement | None``
    Every received frame, at once, in arrival order (hot path: no allocation beyond the
    decoded frame). Validates it (E2E / lengths / counters; plausibility: an angle jump no
    pendulum makes in the elapsed samples, a sample index too far from the last one); a
    rejected frame is counted in ``rejects`` by kind (and in ``rejected``, the running
    total; a frame with one of this side's own ids is FOREIGN_SENDER) and never raises.
    Returns a Measurement when one is complete (CANopen: the encoder TPDO and the drive TPDO
    of the same SYNC). Keeps the actuator's last reported state for ``status()`` and the
    arrival time of its heartbeat in ``peer_heartbeat_ns`` (the node supervises it).
``resync()``
    Forget the last measurement: the next one is taken without the plausibility check
    against it (the runner calls it when it restarts locking onto a stream that broke before
    the loop began; a SYNC-paced drive has nothing to forget).
``setpoint(force_n, sample) -> frames``
    The set-point answering measurement ``sample``: the force converted to what the drive
    takes (CANopen: target torque 0x6071 in an RPDO; the bench: COMMAND RUN). Values outside
    the actuator's limit (``ActuatorConfig.max_force_n``) or the wire's range are clamped
    and counted in ``clamped``.
``safe_setpoint(sample) -> frames``
    What to send instead once the node has stopped controlling (bench: COMMAND SAFE_STOP
    0 N; CANopen: controlword quick stop 0x02).
``rearm(sample) -> frames``
    The explicit re-arm of a latched actuator (bench: COMMAND REARM; CANopen: fault reset,
    the rising edge of controlword bit 7, then the enable sequence). Sent only when the
    operator asks for it (``hil control --on-actuator-fault wait``, then SIGUSR1).
``hold() -> frames``
    What keeps an armed actuator waiting for the first set-point, sent once a period while the
    real-time loop locks its phase to the measurement stream (ODrive: torque 0, its axis
    watchdog being fed by set-points only; the others: none - the bench's plant arms on its
    first COMMAND, CiA 402 needs no phase lock, moteus' watchdog starts with its first command).
``heartbeat(state, fault) -> frames``
    The controller node's own heartbeat (bench: CONTROLLER_STATUS; CANopen: NMT heartbeat
    0x700 + the manager's id), sent by the runner every ``heartbeat_period_ns`` and at once
    on a state change.
``status() -> DriveStatus``
    The actuator's state as last reported (bench: PLANT_STATUS; CANopen: statusword 0x6041,
    EMCY, the drive's heartbeat). The runner acts on it every cycle (see hil.nodes).
``bring_down(io, deadline_ns, sample)``
    Quick stop and disable when a run ends early (bench: SAFE_STOP answering ``sample``,
    three times; CANopen: quick stop, then disable voltage). Never raises for a busy or
    silent bus.
``link``
    What the wire does to values (the codec's or PDO's scaling, the encoder's
    quantisation), applied by the in-process lockstep so that it matches a run over CAN
    bit for bit.

The emulator side, ``DriveEmulator``, mirrors it: ``on_frame(id, data, now_ns, plant_ns)``
takes the controller's frames (validation and counting as above; a set-point beyond
``max_force_n``, or a stop/re-arm carrying a force, is implausible and rejected) and returns
the accepted ``Setpoint`` (the force the plant applies from now on, and the sample it
answers);
``applied_force(plant_ns)`` is the force at the actuator (it ramps to zero in a safe state);
``watchdog_deadline_ns()`` / ``check_watchdog(now_ns, plant_ns)`` supervise the controller
(bench: no valid COMMAND for ``SafetyParams.watchdog_ns``; CANopen: the heartbeat consumer
time 0x1016), latching the safe state until an explicit re-arm (bench: COMMAND REARM;
CANopen: fault reset); ``measurement_frames(angle_rad, sample)`` are what the plant
publishes per sample (bench: SENSOR; CANopen: the TPDOs), ``truth_frames(x)`` the true state
for logging only (bench: PLANT_TRUTH, sent first; may be none);
``status_frame()`` its heartbeat; ``peer_heartbeat_ns`` when the controller's heartbeat last
arrived. ``paced_by`` says who paces a lockstep cycle: the plant
(``Pacing.PLANT``: the bench's plant publishes sample k, waits for its set-point, advances)
or the controller's SYNC (``Pacing.SYNC``: a SYNC-driven emulator advances one period and
publishes on each SYNC; its ``on_frame`` returns the held set-point when the SYNC comes).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING, NamedTuple, Protocol

from hil.errors import ConfigError
from hil.protocol import Fault, NodeState
from plant_emulator.sensor import SensorParams

if TYPE_CHECKING:
    from hil.drives.cia402.scaling import Cia402Params
    from hil.transport import FrameTransport, RxFrame
    from plant_emulator.emulation import Emulation

Frame = tuple[int, bytes]           # (arbitration_id, data), ready to send
FOREIGN_SENDER = "FOREIGN_SENDER"   # a frame with an id only this side sends: someone spoofs it
IMPLAUSIBLE = "IMPLAUSIBLE"         # a value no actuator or pendulum can produce (issue 16)


class ActuatorKind(Enum):
    """``actuator.kind`` in a scenario, ``--actuator`` on the command line."""

    BENCH = "bench"
    CIA402 = "cia402"
    ODRIVE = "odrive"
    MOTEUS = "moteus"


class Pacing(Enum):
    """Who paces a lockstep cycle: the plant's measurement stream, or the controller's SYNC."""

    PLANT = "plant"
    SYNC = "sync"


@dataclass(frozen=True, slots=True)
class ActuatorConfig:
    """[actuator]: which drive protocol, where on the bus, and the transmission.

    force_n = torque_nm * gear_ratio / pulley_radius_m (a belt or rack over a pulley of
    radius pulley_radius_m on the gearbox output; gear_ratio = motor turns per output turn).
    """

    kind: ActuatorKind = ActuatorKind.BENCH
    node_id: int = 1                 # CANopen node id of the drive (1..127)
    encoder_node_id: int = 2         # CANopen node id of the pendulum's angle encoder
    pulley_radius_m: float = 0.05
    gear_ratio: float = 1.0
    max_force_n: float = 5000.0      # the actuator's limit: set-points clamped to it, beyond it rejected
    max_rate_rad_s: float = 1000.0   # plausibility: the fastest angle rate (the emulated pendulum reaches
                                     # hundreds of rad/s when driven at max_force_n the wrong way)
    angle_tolerance_rad: float = 0.01  # plausibility: noise allowed on top of max_rate_rad_s
    heartbeat_rate_ms: int = 100     # odrive: the emulated axes' heartbeat period (ODrive's heartbeat_rate_ms)
    encoder_every: int = 1           # odrive: encoder estimates every N samples (encoder_rate_ms = N periods)

    def __post_init__(self) -> None:
        if not isinstance(self.kind, ActuatorKind):
            raise ConfigError(f"kind must be one of {', '.join(k.value for k in ActuatorKind)}, "
                              f"got {self.kind!r}")
        for name in ("node_id", "encoder_node_id"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 127:
                raise ConfigError(f"{name} must be a CANopen node id in 1..127, got {v!r}")
        for name in ("heartbeat_rate_ms", "encoder_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {v!r}")
        if self.node_id == self.encoder_node_id:
            raise ConfigError(f"encoder_node_id must differ from node_id, both are {self.node_id}")
        for name in ("pulley_radius_m", "gear_ratio", "max_force_n", "max_rate_rad_s",
                     "angle_tolerance_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a positive number, got {v!r}")

    @property
    def can_fd(self) -> bool:
        """The protocol needs a CAN FD bus (moteus; its ids are extended)."""
        return self.kind is ActuatorKind.MOTEUS

    def max_angle_step_rad(self, period_s: float, samples: int) -> float:
        """The largest plausible change of the angle over ``samples`` periods."""
        return self.max_rate_rad_s * period_s * samples + self.angle_tolerance_rad

    def torque_nm(self, force_n: float) -> float:
        return force_n * self.pulley_radius_m / self.gear_ratio

    def force_n(self, torque_nm: float) -> float:
        return torque_nm * self.gear_ratio / self.pulley_radius_m


@dataclass(frozen=True, slots=True)
class SafetyParams:
    """The emulated actuator's supervision of its controller (watchdog and safe-state ramp)."""

    watchdog_ns: int              # no valid set-point (or heartbeat) for this long -> safe state
    ramp_ns: int = 50_000_000     # safe state: force ramps to zero over this plant time

    def __post_init__(self) -> None:
        if not (isinstance(self.watchdog_ns, int) and self.watchdog_ns > 0):
            raise ConfigError(f"watchdog must be > 0, got {self.watchdog_ns!r} ns")
        if not (isinstance(self.ramp_ns, int) and self.ramp_ns >= 0):
            raise ConfigError(f"safe-state ramp must be >= 0, got {self.ramp_ns!r} ns")


class Measurement(NamedTuple):
    """One sample as the controller receives it."""

    sample: int                       # sample index modulo the drive's sample_modulus
    angle_rad: float                  # the pendulum angle y
    motor_position_rad: float | None  # where the actuator has them (not the bench)
    motor_velocity_rad_s: float | None
    stamp_ns: int                     # bus arrival stamp (monotonic)
    rx_ns: int                        # when the runner received it


class Setpoint(NamedTuple):
    """A set-point the emulated actuator accepted: the force and the sample it answers."""

    force_n: float
    sample: int


class DriveStatus(NamedTuple):
    """The actuator's state as last reported; ``state`` in the bench's NodeState vocabulary
    (INIT until it reported anything)."""

    state: NodeState
    fault: Fault
    detail: str = ""                  # protocol-specific text (e.g. an EMCY error code)

    @property
    def safe(self) -> bool:
        """The actuator reports a safe state or a fault: it does not obey set-points."""
        return self.state in LATCHED


INIT_STATUS = DriveStatus(NodeState.INIT, Fault.NONE)
LATCHED = (NodeState.SAFE_STOP, NodeState.FAULT)   # the safe states: set-points are not obeyed


@dataclass(frozen=True)
class Link:
    """What the wire does to values: the drive's quantisation, or nothing."""

    sensor: Callable[[float], float]
    command: Callable[[float], float]


IDEAL_LINK = Link(float, float)


class Drive(Protocol):
    """The controller node's side; see the module docstring for each call."""

    kind: ActuatorKind
    own_ids: frozenset[int]            # ids this side sends (received from others: a spoof)
    sample_modulus: int
    heartbeat_period_ns: int
    link: Link
    rejects: Counter[str]
    clamped: Counter[str]
    peer_heartbeat_ns: int | None      # when the actuator's heartbeat last arrived

    @property
    def rejected(self) -> int:
        """The running total of rejects."""

    def bring_up(self, io: FrameTransport, deadline_ns: int) -> None: ...

    def begin_cycle(self, k: int) -> Sequence[Frame]: ...

    def on_frame(self, rx: RxFrame) -> Measurement | None: ...

    def resync(self) -> None: ...

    def setpoint(self, force_n: float, sample: int) -> Sequence[Frame]: ...

    def safe_setpoint(self, sample: int) -> Sequence[Frame]: ...

    def rearm(self, sample: int) -> Sequence[Frame]: ...

    def hold(self) -> Sequence[Frame]: ...

    def heartbeat(self, state: NodeState, fault: Fault) -> Sequence[Frame]: ...

    def status(self) -> DriveStatus: ...

    def truth(self) -> tuple[float, float] | None: ...

    def bring_down(self, io: FrameTransport, deadline_ns: int, sample: int) -> None: ...


class DriveEmulator(Protocol):
    """The emulated actuator's side; see the module docstring."""

    kind: ActuatorKind
    paced_by: Pacing
    own_ids: frozenset[int]
    heartbeat_period_ns: int
    state: NodeState
    fault: Fault
    changed: bool                      # state changed since the last status_frame()
    rejects: Counter[str]
    peer_heartbeat_ns: int | None      # when the controller's heartbeat last arrived
    commands: int                      # valid set-points accepted

    @property
    def rejected(self) -> int:
        """The running total of rejects."""

    def on_frame(self, arbitration_id: int, data: bytes, now_ns: int, plant_ns: int
                 ) -> Setpoint | None: ...

    def applied_force(self, plant_ns: int) -> float: ...

    def watchdog_deadline_ns(self) -> int | None: ...

    def check_watchdog(self, now_ns: int, plant_ns: int) -> bool: ...

    def enter_safe(self, fault: Fault, plant_ns: int, state: NodeState = NodeState.SAFE_STOP) -> None: ...

    def measurement_frames(self, angle_rad: float, sample: int) -> Sequence[Frame]: ...

    def truth_frames(self, x: tuple[float, float]) -> Sequence[Frame]: ...

    def status_frame(self) -> Frame: ...


def cia402_params(config: ActuatorConfig) -> Cia402Params:
    """The CiA 402 axis settings (hil.drives.cia402.scaling.Cia402Params) of ``config``."""
    from hil.drives.cia402.scaling import Cia402Params
    return Cia402Params(drive_node_id=config.node_id, encoder_node_id=config.encoder_node_id,
                        pulley_radius_m=config.pulley_radius_m, gear_ratio=config.gear_ratio)


def controller_drive(config: ActuatorConfig, period_s: float, max_gap_samples: int, *,
                     sensor: SensorParams | None = None, lockstep: bool = False,
                     heartbeat_timeout_ms: int | None = None, rearm: bool = False) -> Drive:
    """The controller-side drive for ``config.kind``; measurements more than max_gap_samples
    after the last one (or before it) are implausible. CiA 402 only: ``lockstep`` (map the
    emulator's SYNC counter), the drive's heartbeat consumer time (default 1000 ms in
    lockstep; in real time 50 ms, or 3 of the manager's heartbeat intervals if longer) and
    ``rearm`` (a fault reset at bring-up)."""
    if config.kind is ActuatorKind.BENCH:
        from hil.drives.bench import BenchDrive
        return BenchDrive(config, period_s, max_gap_samples)
    if config.kind is ActuatorKind.ODRIVE:
        from hil.drives.odrive.drive import OdriveDrive
        return OdriveDrive(config, period_s, max_gap_samples,
                           (sensor or SensorParams()).counts_per_rev, rearm=rearm)
    if config.kind is ActuatorKind.MOTEUS:
        from hil.drives.moteus.drive import MoteusDrive
        return MoteusDrive(config, period_s, lockstep=lockstep)
    from hil.drives.cia402.drive import Cia402Drive
    cia = cia402_params(config)
    # the loop sends its heartbeat in a cycle: every heartbeat period, or every cycle if longer
    beat_ms = max(cia.heartbeat_period_ms, math.ceil(period_s * 1000))
    ms = heartbeat_timeout_ms if heartbeat_timeout_ms is not None else \
        (1000 if lockstep else max(50, 3 * beat_ms))
    if isinstance(ms, bool) or not isinstance(ms, int) or not 1 <= ms <= 0xFFFF:
        raise ConfigError(f"--heartbeat-consumer-ms must be an integer in 1..65535, got {ms!r}")
    if ms < 2 * beat_ms:
        raise ConfigError(f"--heartbeat-consumer-ms {ms} is under two of the manager's heartbeat "
                          f"intervals ({beat_ms} ms: the heartbeat period, or the loop's period "
                          f"if longer): the drive would fault on a heartbeat on time")
    units = (sensor or SensorParams()).counts_per_rev
    return Cia402Drive(cia, units, lockstep=lockstep, consumer_time_ms=ms, rearm=rearm)


def emulator_drive(config: ActuatorConfig, safety: SafetyParams,
                   emulation: Emulation | None = None) -> DriveEmulator:
    """The emulated actuator for ``config.kind`` (plant-paced kinds only); the odrive's needs
    the emulation (its encoder counts, the plant for the cart it reports, the period)."""
    if config.kind is ActuatorKind.BENCH:
        from hil.drives.bench import BenchEmulator
        return BenchEmulator(safety, config.max_force_n)
    if config.kind is ActuatorKind.ODRIVE:
        from hil.drives.odrive.emulator import OdriveEmulator
        if emulation is None:
            raise ConfigError("the odrive emulator needs the plant emulation")
        return OdriveEmulator(config, safety, emulation.sensor.counts_per_rev,  # type: ignore[return-value]
                              emulation.plant, emulation.period_s)    # state is derived from the axes
    raise ConfigError(f"actuator.kind {config.kind.value!r} is SYNC-paced: its emulator runs in "
                      "hil.drives.cia402.runners.run_axis / hil.drives.moteus.runners.run_servo "
                      "('hil emulate' selects it)")


def link_of(config: ActuatorConfig, sensor: SensorParams | None = None) -> Link:
    """The in-process lockstep's link for ``config.kind`` (bit-identical to the wire); CiA
    402 needs the sensor (its counts per revolution are the encoder's 0x6001)."""
    if config.kind is ActuatorKind.BENCH:
        from hil.drives.bench import bench_link
        return bench_link(config.max_force_n)
    if config.kind is ActuatorKind.ODRIVE:
        from hil.drives.odrive.protocol import OdriveLink
        wire = OdriveLink((sensor or SensorParams()).counts_per_rev, config.max_force_n,
                          config.pulley_radius_m, config.gear_ratio)
        return Link(wire.sensor, wire.command)
    if config.kind is ActuatorKind.MOTEUS:
        from hil.drives.moteus.scaling import moteus_link
        return moteus_link(config)
    from hil.drives.cia402.scaling import Cia402Link
    link = Cia402Link(cia402_params(config), (sensor or SensorParams()).counts_per_rev)
    return Link(link.sensor, link.command)


class WireFrames(NamedTuple):
    """An actuator protocol's frames as the bus faults (hil.faults.bus) see them."""

    names: dict[str, int]        # a fault's target name -> arbitration id (CAN_EFF_FLAG for 29 bits)
    pacing_id: int | None        # lockstep position: each frame of this id is one sample (None:
                                 # the bench's frames carry their sample index)
    origin_id: int               # real time: t = 0 is the first frame of this id (the set-point)
    e2e: bool                    # CRC and counter in the payload (the bench's AUTOSAR E2E)
    forge: Callable[[int, bytes, float], bytes]   # (id, the real frame's data, value) -> what a
                                 # spoofer sends ahead of it: value a force [N] in a set-point, an
                                 # angle [rad] in the bench's SENSOR
    spoofable: frozenset[int]    # the ids forge() can write


# the targets a bus fault may name, per protocol, besides "setpoint" and "measurement" (every
# protocol's: the bench's COMMAND / SENSOR, CiA 402's RPDO1 / ENCODER_TPDO1, ODrive's
# Set_Input_Torque / Get_Encoder_Estimates, moteus' COMMAND / REPLY)
WIRE_NAMES: dict[str, tuple[str, ...]] = {
    "cia402": ("SYNC", "RPDO1", "TPDO1", "ENCODER_TPDO1", "HEARTBEAT", "DRIVE_HEARTBEAT", "EMCY"),
    "odrive": ("Set_Input_Torque", "Get_Encoder_Estimates", "Heartbeat", "Set_Axis_State"),
    "moteus": ("COMMAND", "REPLY"),
}
ALIASES = ("setpoint", "measurement")
_ALIASED = {"bench": ("COMMAND", "SENSOR"), "cia402": ("RPDO1", "ENCODER_TPDO1"),
            "odrive": ("Set_Input_Torque", "Get_Encoder_Estimates"), "moteus": ("COMMAND", "REPLY")}


def wire_frames(config: ActuatorConfig, lockstep: bool) -> WireFrames:
    """The frames of ``config``'s protocol by name. CiA 402: SYNC, RPDO1 (the drive's controlword
    + target torque), TPDO1 (its statusword + motor position), ENCODER_TPDO1 (the pendulum angle),
    HEARTBEAT (the manager's), DRIVE_HEARTBEAT, EMCY (the drive's); a lockstep sample is a SYNC.
    ODrive: Set_Input_Torque (motor axis), Get_Encoder_Estimates (the pendulum axis: the angle),
    Heartbeat and Set_Axis_State (motor axis); a sample is a Set_Input_Torque. moteus: COMMAND
    (the position command; it carries the next query, and has the query's id), REPLY (the
    servo's); a sample is a COMMAND. Every protocol also names its set-point and measurement frames "setpoint" and
    "measurement", so one fault can be written for every actuator."""
    frames = _wire_frames(config, lockstep)
    setpoint, measurement = _ALIASED[config.kind.value]
    frames.names.update(setpoint=frames.names[setpoint], measurement=frames.names[measurement])
    return frames


def _wire_frames(config: ActuatorConfig, lockstep: bool) -> WireFrames:
    kind = config.kind
    if kind is ActuatorKind.BENCH:
        from hil.protocol import COMMAND_ID
        from hil.protocol.codec import DATABASE
        from hil.protocol import FRAME_IDS
        from hil.drives.bench import forge_bench
        from hil.protocol import SENSOR_ID
        names = {DATABASE.get_message_by_frame_id(i).name: i for i in sorted(FRAME_IDS)}
        return WireFrames(names, None, COMMAND_ID, True, forge_bench, frozenset({COMMAND_ID, SENSOR_ID}))
    if kind is ActuatorKind.CIA402:
        from hil.drives.cia402 import profile as CP
        p = cia402_params(config)
        d, e, m = p.drive_node_id, p.encoder_node_id, p.manager_node_id
        names = {"SYNC": CP.SYNC_ID, "RPDO1": CP.RPDO_BASE[0] + d, "TPDO1": CP.TPDO_BASE[0] + d,
                 "ENCODER_TPDO1": CP.TPDO_BASE[0] + e, "HEARTBEAT": CP.HEARTBEAT_BASE + m,
                 "DRIVE_HEARTBEAT": CP.HEARTBEAT_BASE + d, "EMCY": CP.EMCY_BASE + d}
        from hil.drives.cia402.scaling import force_to_permille

        def forge_rpdo(aid: int, real: bytes, force_n: float) -> bytes:   # its controlword, the torque
            permille, _ = force_to_permille(force_n, p.rated_torque_mnm, p.max_torque_permille, p)
            return real[:2] + permille.to_bytes(2, "little", signed=True) + real[4:]
        return WireFrames(names, CP.SYNC_ID, names["RPDO1"], False, forge_rpdo, frozenset({names["RPDO1"]}))
    if kind is ActuatorKind.ODRIVE:
        from hil.drives.odrive.protocol import Cmd, arbitration_id, encode
        mo, en = config.node_id, config.encoder_node_id
        names = {"Set_Input_Torque": arbitration_id(mo, Cmd.SET_INPUT_TORQUE),
                 "Get_Encoder_Estimates": arbitration_id(en, Cmd.GET_ENCODER_ESTIMATES),
                 "Heartbeat": arbitration_id(mo, Cmd.HEARTBEAT),
                 "Set_Axis_State": arbitration_id(mo, Cmd.SET_AXIS_STATE)}
        torque = names["Set_Input_Torque"]

        def forge_torque(aid: int, real: bytes, force_n: float) -> bytes:
            return encode(mo, Cmd.SET_INPUT_TORQUE, Input_Torque=config.torque_nm(force_n))[1]
        return WireFrames(names, torque, torque, False, forge_torque, frozenset({torque}))
    from hil.drives.moteus.scaling import CLIENT_ID, servo_id_of
    from hil.transport import CAN_EFF_FLAG
    sid = servo_id_of(config)
    command = CAN_EFF_FLAG | 0x8000 | CLIENT_ID << 8 | sid    # it carries the next query
    names = {"COMMAND": command, "REPLY": CAN_EFF_FLAG | sid << 8 | CLIENT_ID}

    def forge_command(aid: int, real: bytes, force_n: float) -> bytes:
        from hil.drives.moteus.drive import MoteusDrive
        period_s = 0.001                 # any whole millisecond: the command carries no time
        return MoteusDrive(config, period_s, lockstep=lockstep).setpoint(force_n, 0)[0][1]
    return WireFrames(names, command, command, False, forge_command, frozenset({command}))


def check_available(config: ActuatorConfig) -> None:
    """ConfigError now (before anything moves) if ``config`` cannot be built."""
    if config.kind is ActuatorKind.CIA402:
        cia402_params(config)
    elif config.kind is ActuatorKind.ODRIVE:
        from hil.drives.odrive.protocol import check_node_id
        check_node_id("node_id", config.node_id)
        check_node_id("encoder_node_id", config.encoder_node_id)
    elif config.kind is ActuatorKind.MOTEUS:
        from hil.drives.moteus.scaling import servo_id_of
        servo_id_of(config)


KINDS = tuple(k.value for k in ActuatorKind)
