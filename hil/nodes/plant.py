"""The plant emulator as a CAN node: the emulated actuator (a hil.drives.DriveEmulator, the
bench's by default: its watchdog and latched safe state are described in hil/drives/bench.py)
driving the pendulum model of plant_emulator, and its two runners. Every state change is
published at once in the emulator's status frame, besides its heartbeat period. Besides its
watchdog the node supervises the controller (Supervised): no CONTROLLER_STATUS for
supervision.peer_timeout_ns (HEARTBEAT_TIMEOUT), too many rejected frames or a frame with the
plant's own id from another sender (BAD_FRAME_LIMIT) latch the safe state as the watchdog
does. A bug in a loop publishes FAULT / INTERNAL before the error propagates. On a clean end
(steps done, SIGINT/SIGTERM, no controller) the last status says SAFE_STOP.

Runners (the only code here that touches the bus or the clock):

* ``run_lockstep``: exactly the sequence of ``hil.lockstep.run_case`` — sample, send
  PLANT_TRUTH then SENSOR, wait for the valid COMMAND whose ``cycle`` is this sample, advance
  one period with its decoded force — so a run is bit-reproducible and independent of
  timing. While waiting it re-sends the same SENSOR frame every ``resend_ns`` (a controller
  that starts late, or a lost frame). Its watchdog runs on the wall clock, default 1 s: a
  5 ms bound would let a scheduler hiccup change the outcome of a lockstep run; and a stall
  of the process (hil.nodes.common.StallProbe) does not count toward it.
* ``run_realtime``: integrates the pendulum against the monotonic clock: each valid
  command takes effect when it arrives (zero-order hold, the RK4 interval is split there),
  SENSOR frames go out at a fixed rate on absolute deadlines (overruns skip ticks and are
  counted). The plant is held at x0 until the first RUN command, so a controller that
  starts later finds the initial condition of the scenario.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.clock import MONOTONIC, Clock
from hil.drives import LATCHED, ActuatorConfig, DriveEmulator, SafetyParams, Setpoint, emulator_drive, link_of
from hil.errors import ConfigError
from hil.metrics import CaseMetrics, case_metrics
from hil.nodes.common import (
    SEND_BUDGET_NS,
    StallProbe,
    HeartbeatSchedule,
    PeerSupervisor,
    RunMode,
    Supervision,
    bus_line,
    float_trace,
    format_counts,
    int_trace,
    internal_fault,
    send_all,
)
from hil.protocol import Fault, NodeState
from hil.signals import StopFlag
from hil.realtime import FixedRateSchedule, format_stats, quiet, stats_us
from hil.transport import FrameTransport
from plant_emulator.emulation import Emulation, PlantState
from plant_emulator.pendulum import rk4_advance

EmulatorMode = RunMode


# ---------------------------------------------------------------------------------- runners

class Supervised:
    """The emulator node's supervision of its controller (issue 16), over the drive emulator:
    HEARTBEAT_TIMEOUT (armed by the first valid set-point, restarted by a re-arm) and
    BAD_FRAME_LIMIT latch the actuator's safe state as the watchdog does."""

    __slots__ = ("node", "peer", "trips")

    def __init__(self, node: DriveEmulator, sup: Supervision) -> None:
        self.node = node
        self.peer = PeerSupervisor(sup)
        self.trips: list[str] = []       # what tripped, in order (the summary's "supervision")

    def on_frame(self, arbitration_id: int, data: bytes, now_ns: int, plant_ns: int) -> Setpoint | None:
        node = self.node
        before, latched = node.rejected, node.state in LATCHED
        sp = node.on_frame(arbitration_id, data, now_ns, plant_ns)
        if node.rejected != before:
            trip = self.peer.rejected(now_ns, node.rejects)
            if trip is not None:
                self._trip(trip, plant_ns)
        if sp is not None:
            if latched and node.state not in LATCHED:    # re-armed: supervise afresh
                self.peer.armed_ns = now_ns
            self.peer.arm(now_ns)
        return sp

    def check(self, now_ns: int, plant_ns: int) -> bool:
        """The peer heartbeat check -> True when it tripped now."""
        if self.node.state in LATCHED:
            return False
        trip = self.peer.check(now_ns, self.node.peer_heartbeat_ns)
        if trip is None:
            return False
        self._trip(trip, plant_ns)
        return True

    def _trip(self, trip: tuple[Fault, str], plant_ns: int) -> None:
        if self.node.state not in LATCHED:
            self.trips.append(f"{trip[0].name}: {trip[1]}")
            self.node.enter_safe(trip[0], plant_ns)

    def stopped(self, operator: bool, plant_ns: int) -> None:
        """A clean end: the last status says the actuator stopped (SAFE_STOP)."""
        if self.node.state not in LATCHED:
            self.node.enter_safe(Fault.OPERATOR_STOP if operator else Fault.NONE, plant_ns)


@dataclass(frozen=True, slots=True)
class EmulatorParams:
    mode: EmulatorMode
    period_ns: int
    steps: int | None                 # samples to run after the start (None: until stopped)
    safety: SafetyParams
    resend_ns: int = 50_000_000       # lockstep: re-send SENSOR when no command came
    start_timeout_ns: int | None = None  # give up when no command at all came in this time
    send_truth: bool = True
    status_period_ns: int | None = None  # heartbeat period (default: the drive's)
    actuator: ActuatorConfig = ActuatorConfig()
    supervision: Supervision = Supervision()
    keep_trace: bool = True           # real time: the per-sample trace and timing lists; off for
                                      # an unbounded run (a soak: about 56 B a sample, 200 MB/h)

    def __post_init__(self) -> None:
        if self.period_ns <= 0:
            raise ConfigError(f"period must be > 0, got {self.period_ns} ns")
        if self.steps is not None and self.steps <= 0:
            raise ConfigError(f"--steps must be > 0, got {self.steps}")
        if self.resend_ns <= 0:
            raise ConfigError(f"--resend-ms must be > 0, got {self.resend_ns / 1e6:g}")
        if self.start_timeout_ns is not None and self.start_timeout_ns <= 0:
            raise ConfigError(f"--start-timeout-s must be > 0, got {self.start_timeout_ns / 1e9:g}")


@dataclass
class EmulatorRun:
    """What one emulator run did: the trace of plant samples and the counters."""

    mode: EmulatorMode
    bus: str
    period_s: float
    reason: str = ""
    t_s: array = field(default_factory=float_trace)      # plant time of each sample
    x1: array = field(default_factory=float_trace)
    x2: array = field(default_factory=float_trace)
    y: array = field(default_factory=float_trace)        # the angle as SENSOR carried it
    u: array = field(default_factory=float_trace)        # force applied after the sample (lockstep)
    latency_ns: array = field(default_factory=int_trace)  # SENSOR sent -> its COMMAND received
    lateness_ns: array = field(default_factory=int_trace)  # realtime: tick wake - tick due
    ticks: int = 0
    overruns: int = 0
    skipped: int = 0
    resends: int = 0
    invalid_samples: int = 0         # samples not sent: the sensor gave no finite value
    out_of_sequence: int = 0         # valid commands answering another sample (lockstep)
    node: Any = None                 # the DriveEmulator
    supervision: list[str] = field(default_factory=list)   # supervision trips, in order
    transport: dict[str, Any] = field(default_factory=dict)
    origin_ns: int | None = None     # realtime: clock time of plant t = 0 (the first RUN command)
    untraced: int = 0                # realtime samples counted but not kept (keep_trace off)

    @property
    def samples(self) -> int:
        return len(self.t_s) + self.untraced

    def metrics(self, yd: np.ndarray, force_limit_n: float | None = None) -> CaseMetrics:
        """ISE/IAE etc. of x1 - yd (yd sampled at the same times), as run_case computes them."""
        t = np.asarray(self.t_s)
        x1 = np.asarray(self.x1)
        u = np.asarray(self.u)
        if force_limit_n is not None:
            u = np.clip(u, -force_limit_n, force_limit_n)
        return case_metrics(t, x1 - yd, u, self.period_s)

    def summary(self) -> dict[str, Any]:
        node = self.node
        d: dict[str, Any] = {
            "node": "emulator", "mode": self.mode.value, "bus": self.bus, "reason": self.reason,
            "samples": self.samples, "ticks": self.ticks, "overruns": self.overruns,
            "skipped_slots": self.skipped, "sensor_resends": self.resends,
            "out_of_sequence": self.out_of_sequence, "invalid_samples": self.invalid_samples,
            "round_trip_us": stats_us(self.latency_ns), "lateness_us": stats_us(self.lateness_ns),
            "transport": self.transport,
        }
        if node is not None:
            d.update({"state": node.state.name, "fault": node.fault.name,
                      "commands": node.commands, "ignored_while_latched": node.ignored_latched,
                      "watchdog_trips": node.watchdog_trips, "supervision": list(self.supervision),
                      "rejected": dict(node.rejects),
                      "clamped": dict(node.clamped)})
            if node.state in (NodeState.SAFE_STOP, NodeState.FAULT) and \
                    getattr(node, "ramp_start_ns", None) is not None:
                d["latched_at_s"] = node.ramp_start_ns / 1e9   # plant time the safe-state ramp began
        if self.origin_ns is not None:
            d["origin_ns"] = self.origin_ns      # monotonic clock (a campaign relates it to its own)
        return d

    def summary_lines(self) -> list[str]:
        s = self.summary()
        tr = s["transport"]
        lines = [f"emulator ({s['mode']}) on {s['bus']}: {s['reason']}",
                 f"  samples {s['samples']}, commands accepted {s.get('commands', 0)}, "
                 f"final state {s.get('state')} fault {s.get('fault')}, "
                 f"watchdog trips {s.get('watchdog_trips', 0)}"]
        for trip in s.get("supervision", []):
            lines.append(f"  supervision: {trip}")
        if self.mode is EmulatorMode.REALTIME:
            lines.append(format_stats("tick lateness", s["lateness_us"]))
            lines.append(f"  overruns {s['overruns']} (ticks skipped {s['skipped_slots']})")
        else:
            lines.append(f"  sensor re-sends {s['sensor_resends']}, out-of-sequence commands "
                         f"{s['out_of_sequence']}")
        lines.append(format_stats("SENSOR -> COMMAND round trip", s["round_trip_us"]))
        lines.append(f"  frames rejected: {format_counts(s.get('rejected', {}))}; "
                     f"ignored while latched {s.get('ignored_while_latched', 0)}; "
                     f"values clamped: {format_counts(s.get('clamped', {}))}")
        if tr:
            lines.append(bus_line(tr))
        return lines

    def save_trace(self, path: str | Path) -> None:
        np.savez(path, t_s=np.asarray(self.t_s), x1=np.asarray(self.x1), x2=np.asarray(self.x2),
                 y=np.asarray(self.y), u=np.asarray(self.u),
                 latency_ns=np.asarray(self.latency_ns, dtype=np.int64),
                 lateness_ns=np.asarray(self.lateness_ns, dtype=np.int64))


def _internal(node: DriveEmulator, transport: FrameTransport, clock: Clock, e: Exception) -> None:
    node.enter_safe(Fault.INTERNAL, 0, NodeState.FAULT)
    transport.send(*node.status_frame(), clock.now_ns() + SEND_BUDGET_NS)


def _finite(x: tuple[float, float]) -> bool:
    return math.isfinite(x[0]) and math.isfinite(x[1])


@quiet
def run_lockstep(transport: FrameTransport, emulation: Emulation, x0: tuple[float, float],
                 params: EmulatorParams, *, clock: Clock = MONOTONIC,
                 stop: StopFlag | None = None) -> EmulatorRun:
    """Lockstep: one period of plant per valid COMMAND answering the current sample."""
    stop = stop if stop is not None else StopFlag()
    node = emulator_drive(params.actuator, params.safety, emulation)
    sup = Supervised(node, params.supervision)
    run = EmulatorRun(EmulatorMode.LOCKSTEP, transport.name, params.period_ns / 1e9, node=node,
                      supervision=sup.trips)
    # a stall of this process is not a lost COMMAND (StallProbe)
    with internal_fault(lambda e: _internal(node, transport, clock, e)), StallProbe(clock is MONOTONIC) as stalls:
        period_ns = params.period_ns
        n = params.steps
        send = transport.send
        recv = transport.recv
        now_ns = clock.now_ns
        wire = link_of(params.actuator, emulation.sensor).sensor
        sent_ns = [0] * 65536
        budget = SEND_BUDGET_NS
        y_wire = 0.0
        resent = False

        def publish(ps: PlantState, y: float, k: int) -> None:
            nonlocal y_wire, resent
            resent = False
            now = now_ns()
            if params.send_truth:
                send_all(send, node.truth_frames(ps.x), now + budget)
            if not math.isfinite(y):     # the sensor gave no value: nothing goes on the bus
                run.invalid_samples += 1
                return
            y_wire = wire(y)
            frames = node.measurement_frames(y, k)
            sent_ns[k & 0xFFFF] = now_ns()   # before the send: the answer can come back first
            send_all(send, frames, now + budget)

        ps = emulation.initial(x0)
        k = 0
        start = now_ns()
        beat = HeartbeatSchedule(params.status_period_ns or node.heartbeat_period_ns, start)
        give_up = None if params.start_timeout_ns is None else start + params.start_timeout_ns
        ps, y = emulation.sample(ps)
        publish(ps, y, k)
        next_resend = now_ns() + params.resend_ns
        wd_seen: int | None = None
        wd_mark = 0
        while n is None or k < n:
            if stop:
                run.reason = f"stopped by {stop.reason}"
                break
            now = now_ns()
            plant_ns = k * period_ns
            wd = node.watchdog_deadline_ns()
            if wd != wd_seen:               # a valid COMMAND re-armed it: stalls count from here
                wd_seen, wd_mark = wd, stalls.total
            stalled = stalls.since(wd_mark, now)
            tripped = node.check_watchdog(now - stalled, plant_ns) or sup.check(now, plant_ns)
            if beat.due(now, tripped or node.changed):
                send(*node.status_frame(), now + budget)
            if now >= next_resend and math.isfinite(y):
                send_all(send, node.measurement_frames(y, k), now + budget)
                run.resends += 1
                resent = True
                next_resend = now + params.resend_ns
            if give_up is not None and node.commands == 0 and now >= give_up:
                run.reason = "no command within the start timeout"
                break
            deadline = min(beat.next_ns, next_resend)
            wd = node.watchdog_deadline_ns()
            if wd is not None and wd + stalled < deadline:
                deadline = wd + stalled
            if give_up is not None and node.commands == 0 and give_up < deadline:
                deadline = give_up
            rx = recv(max(deadline - now, 0) * 1e-9)
            if rx is None:
                continue
            cmd = sup.on_frame(rx.arbitration_id, rx.data, rx.rx_ns, plant_ns)
            if cmd is None:
                continue
            if cmd.sample != (k & 0xFFFF):
                run.out_of_sequence += 1
                continue
            u = node.applied_force(plant_ns)
            if not resent:  # with several copies out, which one was answered is unknown
                run.latency_ns.append(rx.stamp_ns - sent_ns[k & 0xFFFF])
            run.t_s.append(ps.t_s)
            run.x1.append(ps.x[0])
            run.x2.append(ps.x[1])
            run.y.append(y_wire)
            run.u.append(u)
            ps = emulation.advance(ps, u)
            k += 1
            if n is not None and k >= n:
                run.reason = f"completed {k} samples"
                break
            if not _finite(ps.x):
                node.enter_safe(Fault.OUT_OF_RANGE, k * period_ns, NodeState.FAULT)
                run.reason = "plant state not finite"
                break
            ps, y = emulation.sample(ps)
            publish(ps, y, k)
            next_resend = now_ns() + params.resend_ns
        else:
            run.reason = f"completed {k} samples"
        sup.stopped(bool(stop), k * period_ns)
        send(*node.status_frame(), now_ns() + budget)
        run.transport = transport.stats.as_dict()
        return run


@quiet
def run_realtime(transport: FrameTransport, emulation: Emulation, x0: tuple[float, float],
                 params: EmulatorParams, *, clock: Clock = MONOTONIC,
                 stop: StopFlag | None = None) -> EmulatorRun:
    """Real time: integrate against the clock, publish SENSOR every period, apply each valid
    command from the moment it arrived.

    The loop wakes once per period (and at the watchdog deadline when that comes first):
    it drains the socket, applies each command at its bus arrival time (the RK4 interval is
    split there), checks the watchdog, integrates to the tick and publishes the sample.
    """
    stop = stop if stop is not None else StopFlag()
    node = emulator_drive(params.actuator, params.safety, emulation)
    sup = Supervised(node, params.supervision)
    run = EmulatorRun(EmulatorMode.REALTIME, transport.name, params.period_ns / 1e9, node=node,
                      supervision=sup.trips)
    with internal_fault(lambda e: _internal(node, transport, clock, e)):
        period_ns = params.period_ns
        plant_p = emulation.plant
        send, poll, now_ns = transport.send, transport.poll, clock.now_ns
        wire = link_of(params.actuator, emulation.sensor).sensor
        sent_ns = [0] * 65536

        ps = emulation.initial(x0)
        x = ps.x
        origin: int | None = None        # clock time of plant t = 0 (the first RUN command)
        plant_at = 0                     # plant time integrated so far [ns]
        n = params.steps

        def integrate_to(t_clock: int) -> None:
            """Advance the plant to clock time t_clock under the force applied now (through the
            emulation's actuator faults and parameter jumps of the current period)."""
            nonlocal x, plant_at
            if origin is None:
                return
            target = t_clock - origin
            if target <= plant_at:
                return
            u = node.applied_force(plant_at)
            p = plant_p
            if emulation.faults:
                k = plant_at // period_ns
                u, p = emulation.actuate(k, u), emulation.params_at(k)
            x = rk4_advance(plant_at * 1e-9, x, u, (target - plant_at) * 1e-9, p)
            plant_at = target

        def watchdog(t: int) -> None:
            """Trip the watchdog at its deadline if that is not after t."""
            wd = node.watchdog_deadline_ns()
            if wd is not None and wd <= t:
                integrate_to(wd)
                node.check_watchdog(wd, plant_at)

        start = now_ns()
        sched = FixedRateSchedule(period_ns, start)
        beat = HeartbeatSchedule(params.status_period_ns or node.heartbeat_period_ns, start)
        give_up = None if params.start_timeout_ns is None else start + params.start_timeout_ns
        keep = params.keep_trace
        while True:
            if stop:
                run.reason = f"stopped by {stop.reason}"
                break
            due = sched.due_ns(sched.slot)
            wake = due
            wd = node.watchdog_deadline_ns()
            if wd is not None and wd < wake:
                wake = wd
            woke = clock.sleep_until(wake)
            # ---- what arrived since the last wake, in order, each at its arrival time
            while True:
                rx = poll(woke)
                if rx is None:
                    break
                t_rx = rx.stamp_ns
                watchdog(t_rx - 1)
                integrate_to(t_rx)
                cmd = sup.on_frame(rx.arbitration_id, rx.data, t_rx, plant_at)
                if cmd is None:
                    continue
                if origin is None and node.state is NodeState.RUNNING:
                    origin = t_rx
                    plant_at = 0
                if keep:
                    run.latency_ns.append(t_rx - sent_ns[cmd.sample & 0xFFFF])
            watchdog(woke)
            sup.check(woke, plant_at)
            if woke < due:   # woken for the watchdog: say so at once
                if node.changed and beat.due(woke, True):
                    send(*node.status_frame(), due)
                continue
            # ---- the tick
            slot = sched.slot
            run.ticks += 1
            if keep:
                run.lateness_ns.append(woke - due)
            integrate_to(due)
            if not _finite(x):
                node.enter_safe(Fault.OUT_OF_RANGE, plant_at, NodeState.FAULT)
                run.reason = "plant state not finite"
                break
            ps, y = emulation.sample(PlantState(slot, plant_at * 1e-9, x, ps.sensor))
            # Send budgets inside the period: SENSOR and a status may retry a busy bus for half a
            # period; PLANT_TRUTH (logging only) gets one attempt, so a full bus cannot stall ticks.
            budget = due + period_ns // 2
            if params.send_truth:
                send_all(send, node.truth_frames(x), 0)
            t_sent = now_ns()     # one clock read per tick: the round trip starts before the send
            if math.isfinite(y):  # a sensor that gave no value sends nothing
                sent_ns[slot & 0xFFFF] = t_sent
                send_all(send, node.measurement_frames(y, slot), budget)
            else:
                run.invalid_samples += 1
            if beat.due(t_sent, node.changed):
                send(*node.status_frame(), budget)
            if origin is not None:
                if keep:
                    run.t_s.append(plant_at * 1e-9)
                    run.x1.append(x[0])
                    run.x2.append(x[1])
                    run.y.append(wire(y) if math.isfinite(y) else math.nan)
                    run.u.append(node.applied_force(plant_at))
                else:
                    run.untraced += 1
                if n is not None and run.samples >= n:
                    run.reason = f"completed {run.samples} samples"
                    break
            elif give_up is not None and t_sent >= give_up:
                run.reason = "no command within the start timeout"
                break
            sched.finish(t_sent)
        run.overruns, run.skipped = sched.overruns, sched.skipped
        run.origin_ns = origin
        sup.stopped(bool(stop), plant_at)
        send(*node.status_frame(), now_ns() + SEND_BUDGET_NS)
        run.transport = transport.stats.as_dict()
        return run
