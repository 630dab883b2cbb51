"""Both nodes of one case in lockstep on a python-can virtual bus, two threads in this process,
for every actuator kind: the controller node (hil.nodes.controller.run_lockstep with the kind's
Drive) and the kind's emulator (bench and odrive: hil.nodes.plant.run_lockstep; cia402:
hil.drives.cia402.runners.run_axis, SYNC-paced; moteus: run_servo on CAN FD).

    ctl, plant = run_virtual_pair(sc, 0, controller, PairParams(steps=1000))

``PlantSide`` says what the emulator did in the bench's vocabulary whatever the kind (state
INIT / READY / RUNNING / SAFE_STOP / FAULT, a hil.protocol.Fault name, watchdog trips, rejected
frames by kind), so a campaign checks every actuator the same way. Bus faults act on the
emulator's side of the bus, on the frames of the kind's own protocol (hil.faults.bus with
hil.drives.wire_frames; a target the protocol does not carry is refused before anything runs,
hil.faults.spec.check_faults_fit); plant faults act through the emulation, for every kind.
"""

from __future__ import annotations

import threading
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.drives import ActuatorKind, SafetyParams, cia402_params, controller_drive, wire_frames
from hil.faults.spec import BUS_KINDS, FaultSpec, check_faults_fit, plant_faults
from hil.nodes import controller as cn
from hil.nodes import plant as pn
from hil.nodes.common import RunMode
from hil.signals import StopFlag
from hil.transport import BusSpec, open_bus
from plant_emulator.emulation import Emulation

EventHook = Callable[[str, str, int], None]
START_TIMEOUT_NS = 30_000_000_000            # bench / odrive: no first command within this -> give up


@dataclass(frozen=True)
class PairParams:
    steps: int
    watchdog_ns: int = 30_000_000_000        # lockstep: wall time; far above any stall
    sensor_timeout_ns: int = 30_000_000_000
    resend_ns: int = 50_000_000              # bench / odrive: the plant re-sends an unanswered sample
    seed: int = 0                            # of the faults' draws


@dataclass
class PlantSide:
    """The emulator's run in the bench's vocabulary."""

    reason: str
    t_s: np.ndarray
    x1: np.ndarray
    u: np.ndarray                            # the force applied after each sample
    state: str
    fault: str
    watchdog_trips: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    clamped: int = 0
    invalid_samples: int = 0
    latched_at_sample: int | None = None     # the first sample of the safe state (its ramp)
    affected: list[dict[str, Any]] = field(default_factory=list)   # per bus fault

    @property
    def samples(self) -> int:
        return len(self.t_s)


def run_virtual_pair(sc: Any, case: int, controller: Any, p: PairParams, *,
                     sink: Callable[[Any], None] | None = None,
                     frames: Callable[..., None] | None = None,
                     on_bus_event: EventHook | None = None,
                     on_plant_event: EventHook | None = None) -> tuple[cn.ControllerRun, PlantSide]:
    """Run case ``case`` of scenario ``sc`` (its faults included) with ``controller``; the
    controller's cycles go to ``sink`` and its frames to ``frames`` (a recorder)."""
    from hil.faults.bus import FaultyTransport

    kind = sc.actuator.kind
    check_faults_fit(sc.faults, kind, "fault")
    period_ns = round(sc.period_s * 1e9)
    x0 = (float(sc.cases[case].x0[0]), float(sc.cases[case].x0[1]))
    fd = kind is ActuatorKind.MOTEUS
    spec = BusSpec("virtual", f"pair-{uuid.uuid4().hex[:12]}")
    bus_faults: Sequence[FaultSpec] = [f for f in sc.faults if f.kind in BUS_KINDS]
    plant_bus: Any = open_bus(spec, rcvbuf_bytes=None, fd=fd, extended=fd)
    ctl_bus: Any = open_bus(spec, rcvbuf_bytes=None, fd=fd, extended=fd)
    plant_bus = FaultyTransport(plant_bus, bus_faults, lockstep=True, period_ns=period_ns,  # its side
                                seed=p.seed, on_event=on_bus_event, node="plant",
                                frames=wire_frames(sc.actuator, lockstep=True))
    emulation = Emulation(sc.plant, sc.sensor, sc.period_s, plant_faults(sc.faults, sc.period_s, p.seed),
                          on_plant_event)
    cparams = cn.ControllerParams(RunMode.LOCKSTEP, sc.period_s, p.steps, p.sensor_timeout_ns)
    drive = controller_drive(sc.actuator, sc.period_s, cparams.max_gap_samples, sensor=sc.sensor,
                             lockstep=True,   # CiA 402: the drive's heartbeat consumer = the watchdog
                             heartbeat_timeout_ms=min(0xFFFF, max(1, round(p.watchdog_ns / 1e6))))
    stop = StopFlag()
    ready = threading.Event()
    out: dict[str, Any] = {}
    emulator = _emulator(sc, kind, plant_bus, emulation, x0, p, period_ns, stop, ready.set)

    def body() -> None:
        try:
            out["e"] = emulator()
        except BaseException as exc:  # reported below, never lost in the thread
            out["error"] = exc
        finally:
            ready.set()

    th = threading.Thread(target=body, name="virtual-pair-emulator", daemon=True)
    th.start()
    try:
        ready.wait(30.0)
        crun = cn.run_lockstep(ctl_bus, controller, cparams, sink=sink, frames=frames, drive=drive)
        # a controller that completed leaves a plant that completes (or is brought down) at
        # once; one that stopped early leaves a plant waiting for commands: stop it
        th.join(30.0 if crun.reason.startswith("completed") else 0.5)
    finally:
        stop.set("the controller finished")
        th.join(10.0)
        ctl_bus.close()
        plant_bus.close()
    if "error" in out:
        raise out["error"]
    side = _plant_side(kind, out["e"], period_ns)
    side.affected = plant_bus.summary()
    return crun, side


def _emulator(sc: Any, kind: ActuatorKind, bus: Any, emulation: Emulation, x0: tuple[float, float],
              p: PairParams, period_ns: int, stop: StopFlag, ready: Callable[[], None]
              ) -> Callable[[], Any]:
    """The kind's emulator loop, ready to run in the thread."""
    if kind is ActuatorKind.CIA402:
        from hil.drives.cia402.runners import AxisParams, run_axis
        params = AxisParams(period_ns, steps=p.steps, lockstep=True)
        return lambda: run_axis(bus, emulation, x0, cia402_params(sc.actuator), params, stop=stop,
                                ready=ready)
    if kind is ActuatorKind.MOTEUS:
        from hil.drives.moteus.runners import ServoRunParams, run_servo
        from hil.drives.moteus.servo import ServoParams
        servo = ServoParams.of(sc.actuator, p.watchdog_ns)
        sparams = ServoRunParams(period_ns, True, steps=p.steps)
        return lambda: run_servo(bus, emulation, x0, sc.actuator, servo, sparams, stop=stop,
                                 ready=ready)
    eparams = pn.EmulatorParams(RunMode.LOCKSTEP, period_ns, p.steps, SafetyParams(p.watchdog_ns),
                                resend_ns=p.resend_ns, start_timeout_ns=START_TIMEOUT_NS,
                                actuator=sc.actuator)

    def plant_paced() -> Any:
        ready()
        return pn.run_lockstep(bus, emulation, x0, eparams, stop=stop)
    return plant_paced


def _plant_side(kind: ActuatorKind, run: Any, period_ns: int) -> PlantSide:
    """From the emulator's report (``summary()``, the bench's vocabulary for every kind, as
    ``hil emulate --report`` writes it) and its trace."""
    tr = run.axis.trace if kind is ActuatorKind.CIA402 else run.trace if kind is ActuatorKind.MOTEUS else run
    s = run.summary()
    latched = s.get("latched_at_s")
    return PlantSide(run.reason, np.asarray(tr.t_s), np.asarray(tr.x1), np.asarray(tr.u),
                     s.get("state", "INIT"), s.get("fault", "NONE"),
                     watchdog_trips=int(s.get("watchdog_trips", 0)), rejected=dict(s.get("rejected", {})),
                     clamped=sum(s.get("clamped", {}).values()), invalid_samples=int(s.get("invalid_samples", 0)),
                     latched_at_sample=None if latched is None else round(latched * 1e9) // period_ns)
