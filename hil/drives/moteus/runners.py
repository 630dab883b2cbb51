"""The emulated moteus as a process: ``run_servo``, the loop of ``hil emulate --actuator
moteus`` (the controller's side is ``hil.drives.moteus.drive.MoteusDrive`` in the controller
node's runners, hil.nodes.controller).

Every frame goes to the servo (hil.drives.moteus.servo); its replies are sent at once.

* lockstep: each valid command (position or stop) advances the pendulum one period under the
  force it leaves applied, then the next sample is taken (and a query in the command's
  frame is answered with it): the run is bit-identical to ``hil sim --actuator moteus``
  whatever the timing. Queries alone never advance it.
* realtime: the pendulum is held at x0 until the first position command, then advances one
  period per period of the monotonic clock under the latest torque (zero-order hold). The
  ticks are not waited for: before each frame is handled, the plant is advanced through every
  tick due by the frame's arrival (its kernel stamp), in order, the watchdog judged at each
  tick's time; a wait for frames is then one blocking read with a bound only (a fine timer is
  what a wait costs in the guest). More than 20 ticks due at once (a stall of this process):
  the older ones are skipped and counted (``skipped_ticks``: the plant falls behind the clock
  rather than hold a reply up while it catches up).

The watchdog is also judged on the monotonic clock whenever the socket is drained. The loop ends
on SIGINT/SIGTERM (exit 0), when no frame for this servo came within the start timeout (1),
when the plant state goes non-finite (1), 2 s after the controller's last frame when that
left the servo stopped (the controller's bring-down; 0), or, with ``steps``, at the first
stop command after ``steps`` samples (or 2 s after them) (0).
"""

from __future__ import annotations

import math

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.clock import MONOTONIC, Clock
from hil.drives import ActuatorConfig
from hil.drives.moteus.registers import Mode, fault_text
from hil.drives.moteus.servo import MoteusServo, ServoParams
from hil.errors import ConfigError
from hil.realtime import quiet
from hil.signals import StopFlag
from hil.transport import FrameTransport
from plant_emulator.emulation import Emulation

STEPS_GRACE_NS = 2_000_000_000
FAULT_DRIVER = 33                   # moteus fault code injected by --fault-at-sample
CATCH_UP_TICKS = 20                 # realtime: plant periods integrated at once, at most


@dataclass(frozen=True, slots=True)
class ServoRunParams:
    period_ns: int
    lockstep: bool
    steps: int | None = None                 # end after this many samples (see the docstring)
    start_timeout_ns: int | None = None
    fault_at_sample: int | None = None       # the servo faults (33, motor driver) at this sample
    keep_trace: bool = True                  # the per-sample trace (off for a soak: flat memory)

    def __post_init__(self) -> None:
        if self.period_ns <= 0:
            raise ConfigError(f"period must be > 0, got {self.period_ns} ns")
        if self.fault_at_sample is not None and self.fault_at_sample < 0:
            raise ConfigError(f"--fault-at-sample must be >= 0, got {self.fault_at_sample}")


@dataclass
class Trace:
    t_s: list[float] = field(default_factory=list)
    x1: list[float] = field(default_factory=list)
    x2: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    u: list[float] = field(default_factory=list)


@dataclass
class ServoRun:
    bus: str
    reason: str = ""
    exit_code: int = 0
    servo: MoteusServo | None = None
    trace: Trace = field(default_factory=Trace)
    samples: int = 0
    transport: dict[str, Any] = field(default_factory=dict)
    skipped_ticks: int = 0          # realtime: plant periods skipped after an overrun
    invalid_samples: int = 0        # samples the sensor gave no value for (replied as NaN, as
                                    # moteus reports a register it has no value for)
    origin_ns: int | None = None    # realtime: clock time of plant t = 0 (the first command)

    def summary(self) -> dict[str, Any]:
        d: dict[str, Any] = {"node": "emulator", "actuator": "moteus", "bus": self.bus,
                             "reason": self.reason, "samples": self.samples,
                             "skipped_ticks": self.skipped_ticks, "invalid_samples": self.invalid_samples,
                             "transport": self.transport}
        s = self.servo
        if s is not None:
            d.update({"state": s.state.name, "fault": s.fault.name,   # the bench's vocabulary
                      "servo_id": s.params.servo_id, "mode": int(s.mode), "mode_name": s.mode.name,
                      "fault_code": s.fault_code, "commands": s.commands, "replies": s.replies,
                      "rejected": dict(s.rejects), "clamped": {"max_torque": s.clamped} if s.clamped else {},
                      "ignored_latched": s.ignored_latched, "watchdog_trips": s.watchdog_trips,
                      "watchdog_ms": s.params.watchdog_ns / 1e6})
            if s.tripped_ns is not None:
                d["latched_at_s"] = s.tripped_ns / 1e9   # plant time the watchdog first tripped
                d["latched_ns"] = s.tripped_clock_ns     # the clock's (plant time skips overruns)
        if self.origin_ns is not None:
            d["origin_ns"] = self.origin_ns
        return d

    def summary_lines(self) -> list[str]:
        s = self.summary()
        lines = [f"emulator (moteus) on {s['bus']}: {s['reason']}"]
        if self.servo is not None:
            fault = f", fault {fault_text(s['fault_code'])}" if s["fault_code"] else ""
            lines.append(f"  servo {s['servo_id']}: mode {s['mode']} ({s['mode_name']}){fault}; "
                         f"samples {s['samples']}, commands {s['commands']}, replies "
                         f"{s['replies']}, rejected {s['rejected'] or 0}, watchdog trips "
                         f"{s['watchdog_trips']}")
        return lines

    def save_trace(self, path: str | Path) -> None:
        tr = self.trace
        np.savez(path, t_s=np.asarray(tr.t_s), x1=np.asarray(tr.x1), x2=np.asarray(tr.x2),
                 y=np.asarray(tr.y), u=np.asarray(tr.u))


@quiet
def run_servo(transport: FrameTransport, emulation: Emulation, x0: tuple[float, float],
              config: ActuatorConfig, servo_params: ServoParams, params: ServoRunParams, *,
              clock: Clock = MONOTONIC, stop: StopFlag | None = None,
              ready: Callable[[], None] | None = None) -> ServoRun:
    """The emulator loop; see the module docstring."""
    stop = stop if stop is not None else StopFlag()
    run = ServoRun(transport.name)
    servo = MoteusServo(servo_params)
    run.servo = servo
    tr = run.trace
    keep = params.keep_trace
    now_ns = clock.now_ns
    period = params.period_ns
    dt = period * 1e-9
    budget = 20_000_000
    ps = emulation.initial(x0)
    ps, meas = emulation.sample(ps)
    k = 0
    servo.angle_rad = meas
    start = now_ns()
    started = False                 # a frame for this servo came (lockstep) / first command (realtime)
    next_tick: int | None = None    # realtime: when the plant advances next
    steps_at: int | None = None
    last_rx_ns = start              # the last frame for this servo

    def advance() -> bool:
        """One period under the applied force; False when the plant state went non-finite."""
        nonlocal ps, meas, k
        u = config.force_n(servo.applied_torque(k * period))
        x = ps.x
        ps = emulation.advance(ps, u)
        if keep:
            tr.t_s.append(k * dt)
            tr.x1.append(float(x[0]))
            tr.x2.append(float(x[1]))
            tr.y.append(meas)
            tr.u.append(emulation.applied_n)
        k += 1
        run.samples = k
        ps, meas = emulation.sample(ps)
        servo.angle_rad = meas
        if not math.isfinite(meas):
            run.invalid_samples += 1
        if k == params.fault_at_sample and servo.mode is Mode.POSITION:
            servo.trip_fault(FAULT_DRIVER)      # sample k already reports it
        return bool(np.isfinite(ps.x).all())

    if ready is not None:
        ready()
    now = now_ns()
    try:
        while True:
            if stop:
                run.reason = f"stopped by {stop.reason}"
                break
            # now: the last frame's receive time, else a fresh read (a system call in the guest)
            if not started and params.start_timeout_ns is not None and \
                    now - start >= params.start_timeout_ns:
                run.reason, run.exit_code = "no command within the start timeout", 1
                break
            if params.steps is not None and k >= params.steps:
                steps_at = now if steps_at is None else steps_at
                if now - steps_at >= STEPS_GRACE_NS:
                    run.reason = f"completed {params.steps} samples"
                    break
            if started and servo.mode is Mode.STOPPED and servo.commands and \
                    now - last_rx_ns >= STEPS_GRACE_NS:
                run.reason = "the controller stopped the servo and went quiet"
                break
            # realtime: the ticks are caught up when a frame comes (to its arrival) or the wait
            # ends, so the loop needs no fine timer: its wait is a bound only
            wait = 0.05 if next_tick is None else 2 * period * 1e-9
            due = servo.watchdog_deadline_ns()
            if due is not None:
                wait = min(wait, max(due - now, 0) * 1e-9)
            rx = transport.recv(wait, now, coarse=True)
            t = now_ns() if rx is None else rx.stamp_ns
            if next_tick is not None and t >= next_tick:      # the plant's clock
                due_ticks = (t - next_tick) // period + 1
                if due_ticks > CATCH_UP_TICKS:     # a stall: skip, never hold replies up long
                    run.skipped_ticks += due_ticks - CATCH_UP_TICKS
                    next_tick += (due_ticks - CATCH_UP_TICKS) * period
                    due_ticks = CATCH_UP_TICKS
                finite = True
                for _ in range(due_ticks):
                    servo.check_watchdog(next_tick, k * period)
                    finite = advance()
                    next_tick += period
                    if not finite:
                        break
                if not finite:
                    run.reason, run.exit_code = "plant state not finite", 1
                    break
            if rx is None:
                now = t
                servo.check_watchdog(now, k * period)
                continue
            now = rx.rx_ns
            out = servo.handle(rx.arbitration_id, rx.data, rx.rx_ns, k * period,
                               defer=params.lockstep)
            if out.reply is not None or out.command:
                last_rx_ns = rx.rx_ns
            if out.reply is not None:
                transport.send(*out.reply, rx.rx_ns + budget)   # no clock read of its own
            if not out.command:
                started = started or servo.replies > 0
                continue
            started = True
            if params.lockstep:
                if steps_at is not None and servo.mode is Mode.STOPPED:
                    run.reason = f"completed {params.steps} samples"
                    break
                if not advance():
                    run.reason, run.exit_code = "plant state not finite", 1
                    break
                if out.pending is not None:    # a command's query: the state after the advance
                    transport.send(*servo.answer(out.pending, k * period), rx.rx_ns + budget)
            elif next_tick is None and servo.mode is Mode.POSITION:
                next_tick = rx.stamp_ns + period
                run.origin_ns = rx.stamp_ns
    finally:
        run.transport = transport.stats.as_dict()
    return run
