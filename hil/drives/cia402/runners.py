"""The emulated CiA 402 axis as a process: ``run_axis``, the loop of ``hil emulate --actuator
cia402`` (the controller's side is ``hil.drives.cia402.drive.Cia402Drive`` in the controller
node's runners, hil.nodes.controller).

The drive and encoder of ``devices.EmulatedAxis`` are on the bus. The loop is SYNC-driven in
both modes: every frame goes to the library and the devices, each new SYNC advances the
pendulum one period and sends the TPDOs. In lockstep that makes a run bit-identical to the
in-process one; in real time the controller's SYNC sets the plant's clock. When the drive is
in a quick-stop or fault reaction and no SYNC comes for two periods (the manager is gone),
the plant runs on by itself, one period per period of the clock, so the torque ramp goes on.
The heartbeat consumer judges when the socket is drained, on the monotonic clock. The loop waits
for a frame in one blocking read whose timeout is only a safety bound and may end a kernel tick
late (CanTransport.recv's ``coarse``: 10 ms in the guest, where a fine timeout is what a wait
costs), so the consumer trips up to a tick after its time; in a ramp without SYNCs the wait is
fine, one period per period. The loop ends when the
manager takes the nodes out of operational after a run (exit 0), on SIGINT/SIGTERM (0), when
no SYNC came within the start timeout (1), 2 consumer times after a heartbeat consumer
timeout ("manager lost", 1), or 2 s after ``steps`` samples (0).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from hil.clock import MONOTONIC, Clock
from hil.drives.cia402 import profile as P
from hil.drives.cia402.devices import EmulatedAxis
from hil.drives.cia402.scaling import Cia402Params
from hil.errors import ConfigError
from hil.signals import StopFlag
from hil.realtime import quiet
from hil.transport import FrameTransport
from plant_emulator.emulation import Emulation

S = P.DriveState
STEPS_GRACE_NS = 2_000_000_000     # after --steps samples, the manager's bring-down is answered
BENCH_STATES = {"OPERATION_ENABLED": "RUNNING", "QUICK_STOP_ACTIVE": "SAFE_STOP",
                "FAULT_REACTION_ACTIVE": "FAULT", "FAULT": "FAULT"}


# ---------------------------------------------------------------------------------- emulator

@dataclass(frozen=True, slots=True)
class AxisParams:
    period_ns: int
    start_timeout_ns: int | None = None    # no SYNC at all within this -> give up
    fault_at_sample: int | None = None     # inject a drive fault (0x2310) at this sample
    steps: int | None = None               # end this many samples (+ a grace) after the start
    lockstep: bool = False                 # only the next SYNC counter advances the plant
    keep_trace: bool = True                # the per-sample trace (off for a soak: flat memory)

    def __post_init__(self) -> None:
        if self.period_ns <= 0:
            raise ConfigError(f"period must be > 0, got {self.period_ns} ns")
        if self.fault_at_sample is not None and self.fault_at_sample < 0:
            raise ConfigError(f"--fault-at-sample must be >= 0, got {self.fault_at_sample}")


@dataclass
class AxisRun:
    bus: str
    reason: str = ""
    exit_code: int = 0
    axis: EmulatedAxis | None = None
    transport: dict[str, Any] = field(default_factory=dict)
    free_run_periods: int = 0
    last_heartbeat_ns: int | None = None
    quick_stop_ns: int | None = None       # when the heartbeat consumer tripped (clock)
    origin_ns: int | None = None           # clock time of plant t = 0 (the first SYNC)

    def bench_status(self) -> tuple[str, str, int]:
        """(state, fault, watchdog trips) in the bench's vocabulary: the drive's state machine
        (operation enabled RUNNING, quick stop SAFE_STOP, fault reaction / fault FAULT, else
        READY); the heartbeat consumer is the watchdog; any other error code ACTUATOR_FAULT."""
        dr = self.axis.drive if self.axis is not None else None
        if dr is None:
            return "INIT", "NONE", 0
        trips = dr.counters.heartbeat_timeouts
        fault = "WATCHDOG_TIMEOUT" if trips else "ACTUATOR_FAULT" if dr.error_code else "NONE"
        return BENCH_STATES.get(dr.state.name, "READY"), fault, trips

    def summary(self) -> dict[str, Any]:
        a = self.axis
        d: dict[str, Any] = {"node": "emulator", "actuator": "cia402", "bus": self.bus,
                             "reason": self.reason, "transport": self.transport,
                             "free_run_periods": self.free_run_periods}
        if a is not None:
            dr = a.drive
            consumer_ns = dr.consumer_time_ns()
            d.update({
                "samples": a.samples, "syncs": a.syncs, "sync_repeats": a.sync_repeats,
                "syncs_out_of_order": a.sync_out_of_order, "invalid_samples": a.invalid_samples,
                "drive_state": dr.state.name, "statusword": f"0x{dr.statusword:04X}",
                "error_code": f"0x{dr.error_code:04X}", "transitions": dr.transitions,
                "nmt": {"drive": dr.node.nmt.state, "encoder": a.encoder.node.nmt.state},
                "rpdos": dr.counters.rpdos, "bad_rpdos": dr.counters.bad_rpdos,
                "syncs_without_rpdo": dr.counters.syncs_without_rpdo,
                "emcy_sent": dr.counters.emcy_sent,
                "heartbeat_timeouts": dr.counters.heartbeat_timeouts,
                "consumer_time_ms": None if consumer_ns is None else consumer_ns / 1e6,
                "last_heartbeat_ns": self.last_heartbeat_ns,
                "heartbeat_timeout_ns": self.quick_stop_ns,
            })
            state, fault, trips = self.bench_status()     # what a campaign checks, as for the bench
            d.update({"state": state, "fault": fault, "watchdog_trips": trips,
                      "rejected": {"BAD_RPDO": dr.counters.bad_rpdos} if dr.counters.bad_rpdos else {},
                      "clamped": {}})
            if dr.fault_ns is not None:
                d["latched_at_s"] = dr.fault_ns / 1e9      # plant time of the fault reaction
            if self.quick_stop_ns is not None:   # the clock's (plant time stops with the SYNCs)
                d["latched_ns"] = self.quick_stop_ns
        if self.origin_ns is not None:
            d["origin_ns"] = self.origin_ns
        return d

    def summary_lines(self) -> list[str]:
        s = self.summary()
        lines = [f"emulator (cia402) on {s['bus']}: {s['reason']}"]
        if self.axis is not None:
            lines.append(f"  samples {s['samples']}, SYNCs {s['syncs']} (repeated "
                         f"{s['sync_repeats']}, out of order {s['syncs_out_of_order']}), RPDOs {s['rpdos']} (bad {s['bad_rpdos']}), "
                         f"SYNCs without a new RPDO {s['syncs_without_rpdo']}")
            lines.append(f"  drive {s['drive_state']} (statusword {s['statusword']}, error code "
                         f"{s['error_code']}), NMT drive {s['nmt']['drive']}, encoder "
                         f"{s['nmt']['encoder']}; EMCY sent {s['emcy_sent']}, heartbeat "
                         f"timeouts {s['heartbeat_timeouts']}")
        return lines

    def save_trace(self, path: str | Path) -> None:
        tr = self.axis.trace if self.axis is not None else None
        arr = (lambda v: np.asarray(v)) if tr is not None else None
        if tr is None or arr is None:
            np.savez(path, t_s=np.zeros(0), x1=np.zeros(0), x2=np.zeros(0), y=np.zeros(0),
                     u=np.zeros(0))
            return
        np.savez(path, t_s=arr(tr.t_s), x1=arr(tr.x1), x2=arr(tr.x2), y=arr(tr.y), u=arr(tr.u))


class _SendsThrough:
    """The bus as the canopen library's Network sees it: what the library sends itself (EMCY,
    SDO answers) goes through the transport like every other frame, so a send that fails (the
    interface down, a full queue) is counted there and never raises into the loop; periodic
    tasks and the rest stay the bus's own."""

    def __init__(self, bus: Any, send: Callable[[int, bytes], object]) -> None:
        self._bus, self._send = bus, send

    def send(self, msg: Any, timeout: float | None = None) -> None:
        self._send(msg.arbitration_id, bytes(msg.data))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)


@quiet
def run_axis(transport: FrameTransport, emulation: Emulation, x0: tuple[float, float],
             cia: Cia402Params, params: AxisParams, *, clock: Clock = MONOTONIC,
             stop: StopFlag | None = None, ready: Callable[[], None] | None = None) -> AxisRun:
    """The emulator loop; see the module docstring. ``ready`` is called after the boot-up."""
    stop = stop if stop is not None else StopFlag()
    run = AxisRun(transport.name)
    budget = 20_000_000
    now_ns = clock.now_ns
    latest = [now_ns()]     # the loop's newest clock read: sends add no read of their own

    def send(can_id: int, data: bytes) -> object:
        return transport.send(can_id, bytes(data), latest[0] + budget)

    import canopen
    net = canopen.Network(cast(Any, _SendsThrough(getattr(transport, "bus", None), send)))
    axis = EmulatedAxis(send, emulation, x0, cia, network=net)
    axis.keep_trace = params.keep_trace
    axis.strict_sync = params.lockstep
    run.axis = axis
    drive = axis.drive
    period = params.period_ns
    start = now_ns()
    axis.boot()
    if ready is not None:
        ready()
    was_operational = False
    last_sync_ns: int | None = None
    linger_until: int | None = None
    steps_done: int | None = None
    now = latest[0] = now_ns()   # then: the last frame's receive time, else a fresh read
    try:
        while True:
            if stop:
                run.reason = f"stopped by {stop.reason}"
                break
            if linger_until is not None and now >= linger_until:
                run.reason = ("manager lost: heartbeat consumer timeout "
                              f"({(drive.consumer_time_ns() or 0) / 1e6:g} ms); drive "
                              f"{drive.state.name}, error code 0x{drive.error_code:04X}")
                run.exit_code = 1
                break
            if last_sync_ns is None and params.start_timeout_ns is not None and \
                    now - start >= params.start_timeout_ns:
                run.reason = "no SYNC within the start timeout"
                run.exit_code = 1
                break
            ramping = drive.state in (S.QUICK_STOP_ACTIVE, S.FAULT_REACTION_ACTIVE)
            if ramping and last_sync_ns is not None and now - last_sync_ns >= 2 * period:
                axis.free_run()
                run.free_run_periods += 1
                last_sync_ns = now - period    # one period per period from here on
            operational = drive.operational and axis.encoder.operational
            if was_operational and not operational and axis.syncs:
                run.reason = (f"stopped by the manager (NMT {drive.node.nmt.state}); drive "
                              f"{drive.state.name}")
                break
            was_operational = was_operational or operational
            if params.steps is not None and axis.samples >= params.steps:
                if steps_done is None:   # still answer the manager's bring-down for a while
                    steps_done = now
                elif now - steps_done >= STEPS_GRACE_NS:
                    run.reason = f"completed {params.steps} samples"
                    break
            # a safety bound only (the SYNCs pace this loop), except in a ramp without SYNCs:
            # one blocking read, up to a kernel tick late (10 ms in the guest)
            wait = 0.01 if last_sync_ns is None else period * 2e-9
            rx = transport.recv(wait, now, coarse=not ramping)
            # the heartbeat consumer judges at the time of each frame, in the order they came
            # (heartbeats queued during a stall of this process count before it), and when the
            # socket is drained, on the monotonic clock: the nodes' own heartbeats (10 ms, from
            # the broadcast manager's socket) keep a coarse wait from ever timing out
            if rx is None:
                t = now = latest[0] = now_ns()
            else:
                t, now = rx.stamp_ns, rx.rx_ns
                latest[0] = now
                if rx.arbitration_id == P.SYNC_ID:
                    last_sync_ns = rx.rx_ns
                    if run.origin_ns is None:
                        run.origin_ns = rx.rx_ns
                    if params.fault_at_sample is not None and axis.k + 1 == params.fault_at_sample:
                        drive.fault(P.ERR_OVERCURRENT, axis.plant_ns)
                axis.feed(rx.arbitration_id, rx.data, rx.rx_ns)
            last_hb = drive.last_heartbeat_ns
            if last_hb is not None and axis.poll(t):
                run.last_heartbeat_ns = last_hb
                run.quick_stop_ns = t
                linger_until = t + 2 * (drive.consumer_time_ns() or 0)
    finally:
        axis.stop()
        run.transport = transport.stats.as_dict()
    return run
