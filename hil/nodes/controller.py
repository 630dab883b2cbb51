"""The controller as a CAN node: its state machine (ControllerNode) and its two runners.

ControllerNode (no I/O, no clock) speaks to the actuator through a drive (hil.drives; the
bench's by default), keeps the newest measurement and supervises the peer:

    INIT --first measurement--> RUNNING --any fault below--> SAFE_STOP (latched, first cause
    kept as the reason, said as an event): SENSOR_TIMEOUT (no measurement for
    sensor_timeout), HEARTBEAT_TIMEOUT (no actuator heartbeat for supervision.peer_timeout_ns),
    BAD_FRAME_LIMIT (too many rejected frames, or any frame with this node's own id: a second
    controller on the bus), ACTUATOR_FAULT (the actuator reports a safe state or a fault),
    NUMERICAL (the controller's state went non-finite), INTERNAL (a bug in the loop);
    a clean stop (SIGINT/SIGTERM) is OPERATOR_STOP. In SAFE_STOP every set-point is the safe one.

On a fault the run ends (exit 1) with the reason, the controller frozen (no step after it);
an ACTUATOR_FAULT under OnActuatorFault.WAIT holds instead: no step, the safe set-point each
cycle, until ``rearm`` is set (SIGUSR1), then the drive's re-arm until the actuator says it
left its safe state, then control resumes from the frozen state.

The control math stays in ``controller``: the one per-cycle path is hil.cycle.ControlLoop.

* ``run_lockstep``: one step per new measurement sample, as fast as the bus allows, with
  ``t = k * period_s`` and the decoded angle, exactly as ``hil.lockstep.run_case`` — so the
  commands are bit-identical to the in-process simulation. A re-sent SENSOR for the sample
  already answered gets the same command again (new counter).
* ``run_realtime``: a fixed-rate loop on absolute monotonic deadlines
  (hil.realtime.FixedRateSchedule; overrun policy: skip to the next slot, counted; past
  ``skip_limit`` of the last second's slots skipped it stops, fault OVERRUN). It first
  drops what the socket buffered before it was ready (``flushed``), then locks its phase to
  the fresh sensor stream: from the first 50 SENSOR frames (or those of the first 60
  periods), the earliest arrival relative to the sample grid, plus phase * period, so the
  fresh sample is normally there when the loop wakes (sample 0 followed by two silent
  periods ends the lock too: a plant that answers commands rather than streaming). A stream
  that stops for longer than the sensor timeout while locking (a plant still starting, a
  stalled machine) restarts the lock (``relocks``; the drive forgets its plausibility
  reference), so the loop starts on a steady stream or not at all (the start timeout). Each slot: drain the socket, take the
  newest valid measurement (stale when its bus stamp is older than a period, or already
  used), step with ``t = slot * period_s``, send the set-point (answering that sample),
  record the cycle's timing. With ``sensor_wait_ns`` (and a small phase) a slot whose
  measurement is not there yet waits for it up to that long after the slot's due time, so
  the command follows the sample at once instead of a phase later. A SYNC-paced drive needs
  no phase lock: its slot opens with the SYNC (or query), or, where the drive's
  ``sync_ends_cycle`` says so (CiA 402, moteus), that went out at the end of the cycle before,
  after its set-point; the slot then takes only the answer to it (stamped after it left; by
  its sample where ``sample_is_slot``), waiting until 0.6 period after the due time at most.

Both runners hand a ``hil.cycle.CycleRecord`` per stepped cycle to ``sink`` if one is given,
every frame received or sent to ``frames(t_ns, arbitration_id, data, "rx" | "tx")`` if one is
given (t_ns on the monotonic clock: the bus arrival stamp for rx, the time send() returned for
tx), and every node event to ``events(kind, message, code, cycle)``; none may block (the
recorder's ``cycle``, ``frame`` and ``event`` are deque appends).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from array import array
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from controller.protocol import NUMERICAL, Controller
from hil.clock import MONOTONIC, Clock
from hil.cycle import ControlLoop, CycleRecord, CycleTiming
from hil.drives import IMPLAUSIBLE, ActuatorConfig, Drive, Frame, Measurement, Pacing, controller_drive
from hil.drives.bench import BenchDrive
from hil.errors import ConfigError
from hil.nodes.common import (
    SEND_BUDGET_NS,
    StallProbe,
    FrameSink,
    HeartbeatSchedule,
    PeerSupervisor,
    RunMode,
    Supervision,
    Tapped,
    bus_line,
    float_trace,
    format_counts,
    int_trace,
    internal_fault,
    send_all,
)
from hil.protocol import Fault, NodeState
from hil.signals import StopFlag
from hil.realtime import SKIP_WINDOW_S, FixedRateSchedule, SkipLimit, format_stats, quiet, stats_us
from hil.transport import FrameTransport, RxFrame

PHASE_LOCK_SAMPLES = 50     # real time: SENSOR frames that fix the loop's phase, or as many
PHASE_LOCK_PERIODS = 60     # as arrive within this many periods
Sink = Callable[[CycleRecord], None]


class OnActuatorFault(Enum):
    """What the controller does when the actuator reports a safe state or a fault."""

    STOP = "stop"      # freeze, send the safe set-point, end the run (exit 1) with the reason
    WAIT = "wait"      # freeze and send the safe set-point until an explicit re-arm (SIGUSR1)


EventSink = Callable[[str, str, int, int], None]    # (kind, message, code, cycle)


class ControllerNode:
    """The controller's node state machine over a drive; see the module docstring. Times in ns."""

    def __init__(self, sensor_timeout_ns: int, drive: Drive | None = None,
                 supervision: Supervision = Supervision(),
                 events: EventSink | None = None) -> None:
        if sensor_timeout_ns <= 0:
            raise ConfigError(f"sensor timeout must be > 0, got {sensor_timeout_ns} ns")
        self.sensor_timeout_ns = sensor_timeout_ns
        self.drive: Drive = BenchDrive() if drive is None else drive
        self.peer = PeerSupervisor(supervision)
        self.events = events
        self.state = NodeState.INIT
        self.fault = Fault.NONE
        self.reason: str | None = None         # why the node stopped controlling (first cause)
        self.cycle = 0                         # the runner's current cycle, for events
        self.sensor: Measurement | None = None   # newest measurement
        self.sensor_ns = 0                    # its bus arrival stamp (freshness is judged by it)
        self.sensor_stamp_ns = 0              # the same stamp (the timing record's field)
        self.fresh = False                    # a measurement arrived since take_sensor()
        self.sensors = 0                      # measurements received
        self.changed = True

    @property
    def rejects(self) -> Any:
        return self.drive.rejects

    @property
    def clamped(self) -> Any:
        return self.drive.clamped

    def on_frame(self, rx: RxFrame) -> Measurement | None:
        drive = self.drive
        before = drive.rejected
        m = drive.on_frame(rx)
        if drive.rejected != before:
            trip = self.peer.rejected(rx.rx_ns, drive.rejects)
            if trip is not None:
                self.fail(*trip)
        if m is None:
            return None
        self.sensor = m
        self.sensor_ns = rx.stamp_ns
        self.sensor_stamp_ns = rx.stamp_ns
        self.fresh = True
        self.sensors += 1
        if self.state is NodeState.INIT:
            self._set(NodeState.RUNNING)
            self.peer.arm(rx.rx_ns)
        return m

    def take_sensor(self) -> tuple[Measurement | None, bool]:
        """(newest measurement, whether it is new since the last call)."""
        fresh, self.fresh = self.fresh, False
        return self.sensor, fresh

    def sensor_deadline_ns(self) -> int | None:
        if self.state is NodeState.RUNNING:
            return self.sensor_ns + self.sensor_timeout_ns
        return None

    def check_sensor_timeout(self, now_ns: int) -> bool:
        due = self.sensor_deadline_ns()
        if due is None or now_ns < due:
            return False
        self.fail(Fault.SENSOR_TIMEOUT, f"sensor timeout: no valid SENSOR for "
                                        f"{self.sensor_timeout_ns / 1e6:g} ms")
        return True

    def supervise(self, now_ns: int, sensor_timeout: bool = True) -> None:
        """The per-cycle checks: sensor timeout (real time; lockstep judges progress itself),
        the peer's heartbeat, the actuator's state."""
        if self.state is not NodeState.RUNNING:
            return
        if sensor_timeout and self.check_sensor_timeout(now_ns):
            return
        trip = self.peer.check(now_ns, self.drive.peer_heartbeat_ns)
        if trip is not None:
            self.fail(*trip)
            return
        st = self.drive.status()
        if st.safe:
            self.fail(Fault.ACTUATOR_FAULT,
                      f"the actuator reported {st.state.name} (fault {st.fault.name}"
                      f"{', ' + st.detail if st.detail else ''}); adaptation frozen")

    def fail(self, fault: Fault, reason: str) -> None:
        """Stop controlling: safe state, the first cause kept as the reason, an event logged."""
        if self.reason is None:
            self.reason = reason
        if self.state is not NodeState.SAFE_STOP:
            self.safe_stop(fault)
            self.event(fault.name, reason, int(fault))

    def event(self, kind: str, message: str, code: int = 0) -> None:
        if self.events is not None:
            self.events(kind, message, code, self.cycle)

    def resume(self) -> None:
        """After an explicit re-arm that the actuator confirmed: control again."""
        self.reason = None
        self.fault = Fault.NONE
        self._set(NodeState.RUNNING)
        self.event("REARMED", "the actuator was re-armed; control resumes with the frozen state")

    def safe_stop(self, fault: Fault) -> None:
        if self.fault is Fault.NONE:
            self.fault = fault
        self._set(NodeState.SAFE_STOP)

    def _set(self, state: NodeState) -> None:
        if state is not self.state:
            self.state = state
            self.changed = True

    def command_frames(self, force_n: float, sample: int) -> Sequence[Frame]:
        """The set-point answering ``sample``: force_n, or the safe set-point once stopped."""
        if self.state is NodeState.SAFE_STOP:
            return self.drive.safe_setpoint(sample)
        return self.drive.setpoint(force_n, sample)

    def status_frames(self) -> Sequence[Frame]:
        self.changed = False
        return self.drive.heartbeat(self.state, self.fault)


@dataclass(frozen=True, slots=True)
class ControllerParams:
    mode: RunMode
    period_s: float                 # the scenario's period: t = k * period_s
    steps: int                      # cycles (lockstep) or slots (real time) to run
    sensor_timeout_ns: int
    start_timeout_ns: int = 30_000_000_000   # wait this long for the first SENSOR
    phase: float = 0.5              # real time: slot 0 = first SENSOR arrival + phase * period
    sensor_wait_ns: int = 0         # real time: no new SENSOR at the wake -> wait this long for it
    status_period_ns: int | None = None   # heartbeat period (default: the drive's)
    supervision: Supervision = Supervision()
    on_actuator_fault: OnActuatorFault = OnActuatorFault.STOP
    skip_limit: float | None = None       # real time: stop (OVERRUN) past this fraction of skipped slots
    keep_trace: bool = True         # the per-cycle trace (--trace, the summary's statistics); off
                                    # for an unbounded run (a soak: about 80 B a cycle, 290 MB/h)

    def __post_init__(self) -> None:
        if not self.period_s > 0:
            raise ConfigError(f"period_s must be > 0, got {self.period_s!r}")
        if self.steps <= 0:
            raise ConfigError(f"--steps must be > 0, got {self.steps}")
        if self.sensor_timeout_ns <= 0:
            raise ConfigError(f"--sensor-timeout-ms must be > 0, got {self.sensor_timeout_ns / 1e6:g}")
        if self.start_timeout_ns <= 0:
            raise ConfigError(f"--start-timeout-s must be > 0, got {self.start_timeout_ns / 1e9:g}")
        if not 0.0 <= self.phase < 1.0:
            raise ConfigError(f"--phase must be in [0, 1), got {self.phase!r}")
        if not 0 <= self.sensor_wait_ns < self.period_ns:
            raise ConfigError(f"--sensor-wait must be in [0, 1) periods, got "
                              f"{self.sensor_wait_ns} ns")
        if self.skip_limit is not None:
            SkipLimit(self.skip_limit, 1)      # the same checks as the run's

    @property
    def period_ns(self) -> int:
        return round(self.period_s * 1e9)

    @property
    def max_gap_samples(self) -> int:
        """Measurements further apart than this are implausible: the sensor timeout (plus two
        periods) would have stopped the node first."""
        return min(self.sensor_timeout_ns // self.period_ns + 2, (1 << 15) - 1)


@dataclass
class ControllerRun:
    """Per-cycle timing and values of one controller run, and its counters."""

    mode: RunMode
    bus: str
    reason: str = ""
    exit_code: int = 0
    cycle: array = field(default_factory=int_trace)
    sample: array = field(default_factory=int_trace)
    y: array = field(default_factory=float_trace)
    u: array = field(default_factory=float_trace)           # the controller's command
    scheduled_ns: array = field(default_factory=int_trace)
    woke_ns: array = field(default_factory=int_trace)
    sensor_rx_ns: array = field(default_factory=int_trace)
    command_tx_ns: array = field(default_factory=int_trace)
    compute_ns: array = field(default_factory=int_trace)
    overrun: array = field(default_factory=int_trace)
    stale: int = 0                 # real time: cycles without a fresh measurement (by bus stamp)
    flushed: int = 0               # real time: frames buffered before the loop, dropped unread
    relocks: int = 0               # real time: phase locks restarted on a broken stream
    held: int = 0                  # cycles answered with the held (safe / re-arm) set-point
    resent: int = 0                # lockstep: commands re-sent for a re-sent SENSOR
    out_of_sequence: int = 0       # lockstep: SENSOR samples neither expected nor the last
    numerical: int = 0             # cycles whose diagnostics flagged NUMERICAL
    overruns: int = 0
    skipped: int = 0
    node: ControllerNode | None = None
    transport: dict[str, Any] = field(default_factory=dict)
    end_ns: int | None = None      # clock time the run ended (its safe stop / bring-down began)
    keep_trace: bool = True        # False: _record counts the cycle and keeps nothing
    cycles: int = 0                # cycles recorded (kept or not)

    def _record(self, k: int, sensor: Measurement, u: float, timing: CycleTiming) -> None:
        self.cycles += 1
        if not self.keep_trace:
            return
        self.cycle.append(k)
        self.sample.append(sensor.sample)
        self.y.append(sensor.angle_rad)
        self.u.append(u)
        self.scheduled_ns.append(timing.scheduled_ns)
        self.woke_ns.append(timing.woke_ns)
        self.sensor_rx_ns.append(timing.sensor_rx_ns)
        self.command_tx_ns.append(timing.command_tx_ns)
        self.compute_ns.append(timing.compute_ns)
        self.overrun.append(timing.overrun)

    def summary(self) -> dict[str, Any]:
        sched = np.asarray(self.scheduled_ns, dtype=np.int64)
        woke = np.asarray(self.woke_ns, dtype=np.int64)
        rx = np.asarray(self.sensor_rx_ns, dtype=np.int64)
        tx = np.asarray(self.command_tx_ns, dtype=np.int64)
        node = self.node
        d: dict[str, Any] = {
            "node": "controller", "mode": self.mode.value, "bus": self.bus, "reason": self.reason,
            "exit_code": self.exit_code, "cycles": self.cycles,
            "lateness_us": stats_us(woke - sched), "compute_us": stats_us(self.compute_ns),
            "sensor_to_command_us": stats_us(tx - rx), "overruns": self.overruns,
            "skipped_slots": self.skipped, "stale_sensor_cycles": self.stale,
            "commands_resent": self.resent, "out_of_sequence": self.out_of_sequence,
            "flushed_at_start": self.flushed, "phase_relocks": self.relocks, "held_cycles": self.held,
            "numerical": self.numerical, "transport": self.transport, "end_ns": self.end_ns,
        }
        if node is not None:
            d.update({"state": node.state.name, "fault": node.fault.name,
                      "sensors": node.sensors, "rejected": dict(node.rejects),
                      "clamped": dict(node.clamped)})
        return d

    def summary_lines(self) -> list[str]:
        s = self.summary()
        tr = s["transport"]
        what = "wake after SENSOR arrival" if self.mode is RunMode.LOCKSTEP else "wake lateness"
        lines = [f"controller ({s['mode']}) on {s['bus']}: {s['reason']}",
                 f"  cycles {s['cycles']}, valid sensor frames {s.get('sensors', 0)}, final state "
                 f"{s.get('state')} fault {s.get('fault')}",
                 "timing summary:",
                 format_stats(what, s["lateness_us"]),
                 format_stats("compute (controller.step)", s["compute_us"]),
                 format_stats("SENSOR rx -> COMMAND tx", s["sensor_to_command_us"])]
        if self.mode is RunMode.REALTIME:
            lines.append(f"  overruns {s['overruns']} (slots skipped {s['skipped_slots']}), "
                         f"cycles without a new sensor frame {s['stale_sensor_cycles']}, phase "
                         f"relocks {s['phase_relocks']}")
        else:
            lines.append(f"  commands re-sent {s['commands_resent']}, out-of-sequence sensor "
                         f"frames {s['out_of_sequence']}")
        lines.append(f"  frames rejected: {format_counts(s.get('rejected', {}))}; values clamped: "
                     f"{format_counts(s.get('clamped', {}))}; numerical cycles {s['numerical']}")
        if tr:
            lines.append(bus_line(tr))
        return lines

    def save_trace(self, path: str | Path) -> None:
        np.savez(path, cycle=np.asarray(self.cycle, dtype=np.int64),
                 sample=np.asarray(self.sample, dtype=np.int64), y=np.asarray(self.y),
                 u=np.asarray(self.u), scheduled_ns=np.asarray(self.scheduled_ns, dtype=np.int64),
                 woke_ns=np.asarray(self.woke_ns, dtype=np.int64),
                 sensor_rx_ns=np.asarray(self.sensor_rx_ns, dtype=np.int64),
                 command_tx_ns=np.asarray(self.command_tx_ns, dtype=np.int64),
                 compute_ns=np.asarray(self.compute_ns, dtype=np.int64),
                 overrun=np.asarray(self.overrun, dtype=bool))


def _finish(run: ControllerRun, node: ControllerNode, io: Tapped, clock: Clock,
            sample: int, stopping: bool) -> None:
    """Bring the actuator down (when the run ends early) and send a last heartbeat; fill in
    the counters."""
    now = clock.now_ns()
    run.end_ns = now
    if stopping or _sync_paced(node.drive):   # CANopen: always quick stop + NMT pre-operational
        node.drive.bring_down(io, now + SEND_BUDGET_NS * 25, sample)
    send_all(io.send, node.status_frames(), now + SEND_BUDGET_NS)
    run.transport = io.stats.as_dict()


def _internal(node: ControllerNode, io: Tapped, clock: Clock, e: Exception) -> None:
    node.fail(Fault.INTERNAL, f"internal error: {e!r}")
    now = clock.now_ns()
    node.drive.bring_down(io, now + SEND_BUDGET_NS, node.sensor.sample if node.sensor else 0)
    send_all(io.send, node.status_frames(), now + SEND_BUDGET_NS)


def _sync_paced(drive: Drive) -> bool:
    """The drive's cycle is paced by the controller's SYNC (CANopen), not by the plant."""
    return getattr(drive, "paced_by", Pacing.PLANT) is Pacing.SYNC


def _setup(transport: FrameTransport, params: ControllerParams, clock: Clock, mode: RunMode,
           drive: Drive | None, events: EventSink | None, frames: FrameSink | None
           ) -> tuple[ControllerNode, ControllerRun, Tapped]:
    if drive is None:
        drive = controller_drive(ActuatorConfig(), params.period_s, params.max_gap_samples)
    node = ControllerNode(params.sensor_timeout_ns, drive, params.supervision, events)
    run = ControllerRun(mode, transport.name, node=node, keep_trace=params.keep_trace)
    return node, run, Tapped(transport, frames, clock.now_ns)


class _Hold:
    """OnActuatorFault.WAIT: frozen (no controller step) and answering with the safe set-point
    until the operator asks for a re-arm (``rearm`` set, e.g. by SIGUSR1); then the drive's
    re-arm frames until the actuator reports it left the safe state, then control resumes."""

    __slots__ = ("node", "rearm", "sent")

    def __init__(self, node: ControllerNode, rearm: StopFlag | None) -> None:
        self.node, self.rearm, self.sent = node, rearm, False
        node.event("HOLD", "waiting for an explicit re-arm (SIGUSR1); adaptation frozen")

    def answer(self, sample: int) -> Sequence[Frame]:
        """The frames answering measurement ``sample`` while held."""
        node = self.node
        if not self.sent and self.rearm:
            self.sent = True
            node.event("REARM", f"re-arm requested ({self.rearm.reason})")
        return node.drive.rearm(sample) if self.sent else node.drive.safe_setpoint(sample)

    def released(self) -> bool:
        """The actuator confirmed the re-arm: control again (the caller drops the hold)."""
        if self.sent and not self.node.drive.status().safe:
            if self.rearm is not None:
                self.rearm.reason = None
            self.node.resume()
            return True
        return False


def _numerical(cycle: int) -> str:
    return (f"the controller's state went non-finite at cycle {cycle} (it commanded 0 N and "
            "held its state)")


def _stop_or_hold(run: ControllerRun, node: ControllerNode, params: ControllerParams,
                  rearm: StopFlag | None) -> _Hold | None:
    """The node stopped controlling: hold (an actuator fault under WAIT) or end the run."""
    if node.fault is Fault.ACTUATOR_FAULT and params.on_actuator_fault is OnActuatorFault.WAIT:
        return _Hold(node, rearm)
    run.reason = f"{node.reason}; safe stop sent"
    run.exit_code = 1
    return None


@quiet
def run_lockstep(transport: FrameTransport, controller: Controller, params: ControllerParams, *,
                 clock: Clock = MONOTONIC, stop: StopFlag | None = None,
                 sink: Sink | None = None, frames: FrameSink | None = None,
                 drive: Drive | None = None, events: EventSink | None = None,
                 rearm: StopFlag | None = None) -> ControllerRun:
    """One controller step per new measurement sample, as run_case does it."""
    stop = stop if stop is not None else StopFlag()
    node, run, io = _setup(transport, params, clock, RunMode.LOCKSTEP, drive, events, frames)
    # a stall of this process is not a lost SENSOR (StallProbe)
    with internal_fault(lambda e: _internal(node, io, clock, e)), StallProbe(clock is MONOTONIC) as stalls:
        drive = node.drive
        loop = ControlLoop(controller, sink)
        dt = params.period_s
        n = params.steps
        mod = drive.sample_modulus
        now_ns = clock.now_ns
        send, recv = io.send, io.recv
        budget = SEND_BUDGET_NS
        last_cmd = (0.0, 0)
        hold: _Hold | None = None
        k = 0
        start = now_ns()
        give_up = start + params.start_timeout_ns
        beat = HeartbeatSchedule(params.status_period_ns or drive.heartbeat_period_ns, start)
        progress_ns = start
        progress_mark = 0
        stopping = True
        drive.bring_up(io, give_up)
        sync_paced = _sync_paced(drive)
        send_all(send, drive.begin_cycle(0), start + budget)
        cycle_sent_ns = now_ns()
        resend_ns = 50_000_000            # SYNC-paced: re-send the cycle's SYNC (same counter)
        while k < n:
            node.cycle = k
            if stop:
                node.fail(Fault.OPERATOR_STOP, f"stopped by {stop.reason}")
                run.reason = f"stopped by {stop.reason}"
                break
            now = now_ns()
            # in lockstep only a measurement of the expected sample (or a re-send of the last one)
            # counts as progress: a plant that restarted or skipped samples times out too
            due_ns = progress_ns + params.sensor_timeout_ns + stalls.since(progress_mark, now)
            if node.state is NodeState.RUNNING and now >= due_ns:
                node.fail(Fault.SENSOR_TIMEOUT, f"sensor timeout: no valid SENSOR for the expected "
                                                f"sample for {params.sensor_timeout_ns / 1e6:g} ms")
            else:
                node.supervise(now, sensor_timeout=False)
            if hold is None and node.reason is not None:
                hold = _stop_or_hold(run, node, params, rearm)
                if hold is None:
                    break
            elif hold is not None:
                trip = node.peer.check(now, drive.peer_heartbeat_ns)
                if trip is not None:
                    run.reason, run.exit_code = f"{trip[1]} while waiting for a re-arm", 1
                    break
            if beat.due(now, node.changed):
                send_all(send, node.status_frames(), now + budget)
            if sync_paced and now >= cycle_sent_ns + resend_ns:
                send_all(send, drive.begin_cycle(k), now + budget)
                cycle_sent_ns = now
                run.resent += 1
            if node.state is NodeState.INIT:
                if now >= give_up:
                    run.reason = (f"no valid SENSOR within {params.start_timeout_ns / 1e9:g} s "
                                  "of the start")
                    run.exit_code = 1
                    stopping = False
                    break
                deadline = min(beat.next_ns, give_up)
            else:
                deadline = min(beat.next_ns, due_ns)
            if sync_paced:
                deadline = min(deadline, cycle_sent_ns + resend_ns)
            rx = recv(max(deadline - now, 0) * 1e-9)
            if rx is None:
                continue
            m = node.on_frame(rx)
            if m is None:
                continue
            node.fresh = False
            if sync_paced and hold is None:   # the drive's state rides in the measurement's TPDOs
                node.supervise(now_ns(), sensor_timeout=False)
                if node.reason is not None:
                    continue
            expected = k % mod
            if m.sample == expected or (k > 0 and m.sample == (k - 1) % mod):
                progress_ns, progress_mark = rx.rx_ns, stalls.total
            if m.sample == expected:
                if hold is not None:     # frozen: no step, the held answer; the plant still advances
                    send_all(send, hold.answer(k), now_ns() + budget)
                    run.held += 1
                    k += 1
                    if sync_paced and k < n:
                        send_all(send, drive.begin_cycle(k), now_ns() + budget)
                        cycle_sent_ns = now_ns()
                    if hold.released():
                        hold = None
                    continue
                t0 = now_ns()
                u, diag = loop.step(m.angle_rad, k * dt)
                t1 = now_ns()
                if diag.status & NUMERICAL:
                    node.fail(Fault.NUMERICAL, _numerical(k))
                send_all(send, node.command_frames(u, k), t1 + budget)
                t2 = now_ns()
                timing = CycleTiming(rx.stamp_ns, rx.rx_ns, rx.stamp_ns, t2, t1 - t0, False)
                run._record(k, m, u, timing)
                loop.record(k, timing, diag, drive.truth())
                last_cmd = (u, k)
                k += 1
                if k < n:
                    send_all(send, drive.begin_cycle(k), t2 + budget)
                    cycle_sent_ns = now_ns()
            elif k > 0 and m.sample == (k - 1) % mod:
                again = node.command_frames(*last_cmd) if hold is None else hold.answer(k - 1)
                send_all(send, again, now_ns() + budget)
                run.resent += 1
            else:
                run.out_of_sequence += 1
        else:
            run.reason = f"completed {k} cycles"
            stopping = False
        run.numerical = loop.numerical
        _finish(run, node, io, clock, k, stopping)
        return run


def flush(transport: FrameTransport, node: ControllerNode, now_ns: int,
          clock_ns: Callable[[], int] | None = None, limit: int = 1 << 20) -> int:
    """Drop what the socket buffered before the loop was ready (bus stamp up to now_ns) ->
    frames dropped. Frames with the node's own ids are not dropped unseen: old or not, they mean
    a second sender. It stops at the first frame stamped after now_ns: a reader slower than the
    stream (a loaded one-vCPU guest) would otherwise never find the socket empty. Each poll is
    given the clock's time (``clock_ns``): a transport stamps a frame no later than the time it
    is polled at, so polling at now_ns would stamp every frame "old"."""
    n = 0
    own = node.drive.own_ids
    while n < limit:
        rx = transport.poll(now_ns if clock_ns is None else clock_ns())
        if rx is None:
            break
        if rx.stamp_ns > now_ns:    # arrived after the loop was ready: the stream goes on
            node.on_frame(rx)
            break
        n += 1
        if rx.arbitration_id in own:
            node.on_frame(rx)
    return n


@quiet
def run_realtime(transport: FrameTransport, controller: Controller, params: ControllerParams, *,
                 clock: Clock = MONOTONIC, stop: StopFlag | None = None,
                 sink: Sink | None = None, frames: FrameSink | None = None,
                 drive: Drive | None = None, events: EventSink | None = None,
                 rearm: StopFlag | None = None) -> ControllerRun:
    """The fixed-rate loop: params.steps slots on absolute deadlines after the first SENSOR."""
    stop = stop if stop is not None else StopFlag()
    node, run, io = _setup(transport, params, clock, RunMode.REALTIME, drive, events, frames)
    with internal_fault(lambda e: _internal(node, io, clock, e)):
        drive = node.drive
        loop = ControlLoop(controller, sink)
        dt = params.period_s
        period_ns = params.period_ns
        mod = drive.sample_modulus
        now_ns = clock.now_ns
        send, recv, poll = io.send, io.recv, io.poll
        start = now_ns()
        give_up = start + params.start_timeout_ns
        beat = HeartbeatSchedule(params.status_period_ns or drive.heartbeat_period_ns, start)
        drive.bring_up(io, give_up)
        sync_paced = _sync_paced(drive)
        # ---- start-up: what the socket buffered before now is old, however it is stamped
        run.flushed = flush(transport, node, now_ns(), now_ns)
        fresh_from = now_ns()

        # ---- phase lock: the SENSOR frames of up to PHASE_LOCK_PERIODS periods after the first
        # fresh one; the earliest arrival relative to the sample grid (sample index * period)
        # marks where the plant's samples arrive when nothing delays them (the minimum filters
        # out the frames that a busy machine delivered late: in the UML guest, arrival stamps of
        # some frames lag by several hundred microseconds). When a stream goes silent for longer
        # than the sensor timeout the lock starts again: the loop would stop on that silence.
        keep_fed = tuple(drive.hold())        # sent once a period until the loop starts
        next_hold = 0
        lock: list[tuple[int, int]] = []      # (sample, arrival)
        lock_until: int | None = None
        broken_ns = params.sensor_timeout_ns

        def relock(message: str) -> None:
            nonlocal lock_until
            run.relocks += 1
            node.event("PHASE_RELOCK", message)
            lock.clear()
            lock_until = None
            drive.resync()

        def answers_commands() -> bool:
            """Sample 0 and nothing since: a plant that waits for a command (a lockstep plant)
            rather than a stream (a streaming plant's index counts the periods it has run)."""
            return len(lock) == 1 and lock[0][0] == 0

        def locking() -> bool:
            if lock_until is None:
                return True
            now = now_ns()
            if answers_commands() and now >= lock[0][1] + 2 * period_ns:
                return False
            return len(lock) < PHASE_LOCK_SAMPLES and now < lock_until   # enough, or window over

        while not sync_paced and locking():   # a SYNC-paced drive needs no phase lock
            if stop:
                run.reason = f"stopped by {stop.reason} before the loop started"
                _finish(run, node, io, clock, 0, False)
                return run
            now = now_ns()
            if now >= give_up:
                run.reason = f"no valid SENSOR within {params.start_timeout_ns / 1e9:g} s of the start" \
                    if not run.relocks else (f"no steady SENSOR stream within {params.start_timeout_ns / 1e9:g}"
                                             f" s of the start (the phase lock restarted {run.relocks} times "
                                             f"on silences over the sensor timeout)")
                run.exit_code = 1
                _finish(run, node, io, clock, 0, False)
                return run
            if node.reason is not None:     # e.g. a second controller seen while locking
                run.reason = f"{node.reason}; before the loop started"
                run.exit_code = 1
                _finish(run, node, io, clock, 0, False)
                return run
            if lock and not answers_commands() and now > lock[-1][1] + broken_ns:   # a stream broke
                relock(f"no SENSOR for {(now - lock[-1][1]) / 1e6:.1f} ms after {len(lock)} while "
                       "locking: the lock starts again")
            if beat.due(now, False):
                send_all(send, node.status_frames(), now + period_ns)
            if keep_fed and now >= next_hold:      # an armed actuator's watchdog stays fed
                send_all(send, keep_fed, now + period_ns)
                next_hold = now + period_ns
            if lock_until is None:
                until = min(beat.next_ns, give_up)
            else:
                silent = 2 * period_ns if answers_commands() else broken_ns + 1
                until = min(beat.next_ns, lock_until, lock[-1][1] + silent)
            if keep_fed:
                until = min(until, next_hold)
            rx = recv(max(until - now, 0) * 1e-9)
            if rx is not None:
                implausible = drive.rejects[IMPLAUSIBLE]
                m = node.on_frame(rx)
                if drive.rejects[IMPLAUSIBLE] > implausible:
                    # a jump with no silence the loop could see (a plant held up while this
                    # process ran at its priority skips the samples it missed): every later
                    # sample would be judged against the one before the jump
                    relock("a SENSOR implausible after the last one while locking (the stream "
                           "jumped): the lock starts again")
                elif m is not None and m.stamp_ns >= fresh_from:
                    lock.append((m.sample, m.stamp_ns))
                    if lock_until is None:
                        lock_until = m.stamp_ns + PHASE_LOCK_PERIODS * period_ns

        if sync_paced:                 # the loop's own SYNC paces the drive
            start_ns = now_ns() + period_ns
        else:
            first = lock[0][0]
            grid = min(t - ((smp - first) % mod) * period_ns for smp, t in lock)
            start_ns = grid + (((lock[-1][0] - first) % mod) + 1) * period_ns \
                + round(params.phase * period_ns)
        now = now_ns()
        if start_ns <= now:
            start_ns += ((now - start_ns) // period_ns + 1) * period_ns
        sched = FixedRateSchedule(period_ns, start_ns)
        skips = None if params.skip_limit is None else \
            SkipLimit(params.skip_limit, max(1, round(SKIP_WINDOW_S * 1e9 / period_ns)))
        hold: _Hold | None = None
        last_used = -1                  # bus stamp of the measurement the last step used
        # a drive whose next cycle opens with frames sent after the set-point (hil.drives,
        # begin_cycle): its answer comes in the idle time, for the next wake-up
        sync_last = sync_paced and getattr(drive, "sync_ends_cycle", False)
        by_sample = sync_last and getattr(drive, "sample_is_slot", False)
        sync_tx: int | None = None      # when this slot's SYNC left (sync_last: the last cycle's end)

        def answered(since: int | None, sample: int | None) -> bool:
            """A measurement the loop has not used, stamped at ``since`` or later, for
            ``sample`` (when given: the SYNC it answers)."""
            m = node.sensor
            return node.fresh and m is not None and (since is None or node.sensor_ns >= since) \
                and (sample is None or m.sample == sample)

        def wait_fresh(until: int, now: int, since: int | None = None,
                       sample: int | None = None) -> None:
            """Frames until this slot's measurement is in (see answered), or until ``until``;
            ``now``: the wake-up, then each frame's own receive time (no clock read of its own:
            one is a system call in the guest; an early ``now`` only lengthens a wait that times
            out)."""
            while not answered(since, sample) and now < until:
                rx = recv((until - now) * 1e-9, now)
                if rx is None:       # the deadline passed (or the socket failed: counted)
                    return
                now = rx.rx_ns
                node.on_frame(rx)

        def next_sync(t: int) -> None:
            """sync_last: the SYNC of the next slot to run, after this cycle's set-point."""
            nonlocal sync_tx
            if sync_last:
                send_all(send, drive.begin_cycle(sched.slot), t + period_ns // 4)
                sync_tx = t

        while True:
            slot, due, woke = sched.wait(clock)
            node.cycle = slot
            if slot >= params.steps:
                run.reason = f"completed {params.steps} slots"
                node.safe_stop(Fault.NONE)   # a planned end is a commanded stop, not a fault
                break
            if stop:
                node.fail(Fault.OPERATOR_STOP, f"stopped by {stop.reason}")
                run.reason = f"stopped by {stop.reason}"
                break
            if skips is not None and hold is None and (over := skips.ran(slot)) is not None:
                node.fail(Fault.OVERRUN, f"the loop cannot hold its period: {over[0]} of the last "
                          f"{over[1]} slots skipped by overruns (--skip-limit {skips.fraction:g})")
            # the sample this slot's SYNC asks for (a drive whose answer carries it)
            want = slot % mod if by_sample else None
            if not sync_last or sync_tx is None:      # sync_last: the first slot only
                send_all(send, drive.begin_cycle(slot), due + period_ns // 4)
                sync_tx = woke
            if not sync_last:     # its answer is usually in: the wait below reads it first
                while True:
                    rx = poll(woke)
                    if rx is None:
                        break
                    node.on_frame(rx)
            if sync_paced:
                # the answer to this slot's SYNC (or query), sent after the wake-up (sync_last:
                # at the end of the last cycle): an answer to an earlier one, stamped before
                # it, is not it (where both processes share a CPU the last answer can come in
                # only after the last step), until 0.6 period after the due time
                wait_fresh(due + period_ns * 6 // 10, woke, sync_tx, want)
                if node.sensor is None:      # nothing yet: the first slots of the run
                    if beat.due(now_ns(), node.changed):
                        send_all(send, node.status_frames(), due + period_ns * 3 // 4)
                    run.stale += 1
                    t2 = now_ns()
                    sched.finish(t2)
                    next_sync(t2)
                    continue
            # woken before this period's SENSOR: take it the moment it arrives (bounded wait)
            elif params.sensor_wait_ns and not node.fresh:
                wait_fresh(due + params.sensor_wait_ns, woke)
            node.supervise(woke)
            if hold is None and node.reason is not None:
                hold = _stop_or_hold(run, node, params, rearm)
                if hold is None:
                    break
            m, fresh = node.take_sensor()
            assert m is not None
            budget = due + period_ns * 3 // 4   # a busy bus is retried until 3/4 of the period
            stepped = hold is None
            if hold is not None:
                trip = node.peer.check(woke, drive.peer_heartbeat_ns)
                if trip is not None:
                    run.reason, run.exit_code = f"{trip[1]} while waiting for a re-arm", 1
                    break
                send_all(send, hold.answer(m.sample), budget)
                run.held += 1
                if hold.released():
                    hold = None
                t2 = now_ns()
            else:
                # fresh = a measurement the loop has not used, that arrived within the last period
                # (SYNC-paced: that answers this slot's SYNC)
                oldest = sync_tx if sync_paced and sync_tx is not None else due - period_ns
                if not fresh or m.stamp_ns == last_used or m.stamp_ns < oldest or \
                        (want is not None and m.sample != want):
                    run.stale += 1
                last_used = m.stamp_ns
                t0 = now_ns()
                u, diag = loop.step(m.angle_rad, slot * dt)
                t1 = now_ns()
                if diag.status & NUMERICAL:
                    node.fail(Fault.NUMERICAL, _numerical(slot))
                send_all(send, node.command_frames(u, m.sample), budget)
                t2 = now_ns()
            if beat.due(t2, node.changed):
                send_all(send, node.status_frames(), budget)
            overran = sched.finish(t2)
            next_sync(t2)
            if stepped:
                timing = CycleTiming(due, woke, node.sensor_stamp_ns, t2, t1 - t0, overran)
                run._record(slot, m, u, timing)
                loop.record(slot, timing, diag, drive.truth())
        run.overruns, run.skipped = sched.overruns, sched.skipped
        run.numerical = loop.numerical
        last = node.sensor.sample if node.sensor is not None else 0
        _finish(run, node, io, clock, last, True)
        return run
