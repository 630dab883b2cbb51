"""Lockstep simulation: controller and plant in one process, as fast as possible, bit-reproducible.

Per sample k (t_k = k * period): the plant is sampled, the angle crosses the link, the
controller steps, the force crosses the link, the plant integrates one period under it.
The default link is the scenario's actuator link (hil.drives: the bench codec's scaling),
so this run gives the same commands, bit for bit, as the same controller over a CAN bus in
lockstep. The per-cycle path is hil.cycle.ControlLoop, as in every runner. The scenario's
plant faults ([[fault]], plant_emulator/faults.py) act through the emulation; bus and
process faults need a bus (``hil campaign`` runs them) and are refused here.
"""

from __future__ import annotations

import gc
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from controller.protocol import Controller, Diagnostics
from hil.config import Case, Scenario
from hil.cycle import NO_TIMING, ControlLoop, CycleRecord
from hil.drives import Link, link_of
from hil.errors import ConfigError
from hil.faults.spec import PLANT_KINDS, FaultKind, plant_faults
from hil.metrics import CaseMetrics, case_metrics
from plant_emulator.emulation import Emulation


@dataclass(frozen=True)
class CaseRun:
    case: Case
    t_s: np.ndarray          # (N,)
    x: np.ndarray            # (N, 2) true state at each sample
    y: np.ndarray            # (N,) measurement as the controller saw it
    u: np.ndarray            # (N,) command as the plant applied it
    yd: np.ndarray           # (N,) reference
    diagnostics: list[Diagnostics]
    metrics: CaseMetrics

    @property
    def error(self) -> np.ndarray:
        return self.x[:, 0] - self.yd


BYTES_PER_STEP = 1024     # what run_case keeps per sample (arrays + Diagnostics): ~870 B measured for AFWNC


def check_memory(scenario: Scenario, steps: int | None = None) -> None:
    """ConfigError (before anything runs) when run_case's per-sample records would not fit in half
    of the memory this machine has available (a huge duration_s otherwise dies in MemoryError)."""
    n = scenario.steps if steps is None else steps
    try:
        with open("/proc/meminfo") as f:
            avail = next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration, ValueError, IndexError):
        avail = 8 << 30           # no /proc/meminfo: assume 8 GiB
    need = n * BYTES_PER_STEP
    if need > avail // 2:
        raise ConfigError(f"duration_s={scenario.duration_s:g} with period_s={scenario.period_s:g} is {n} steps; "
                          f"a lockstep run keeps ~{BYTES_PER_STEP} B per step ({need / 2**30:.3g} GiB), more than "
                          f"half the {avail / 2**30:.1f} GiB available: at most {avail // 2 // BYTES_PER_STEP} steps")


def run_case(scenario: Scenario, case: Case, controller: Controller, link: Link | None = None,
             steps: int | None = None,
             sink: Callable[[CycleRecord], None] | None = None,
             on_event: Callable[[str, str, int], None] | None = None, seed: int = 0) -> CaseRun:
    """One case of a scenario, steps samples long (default: the scenario's duration).

    link: what the wire does to values (default: the scenario's actuator link).
    sink, if given, receives a CycleRecord per cycle (the recorder's queue); on_event(kind,
    message, k) each plant fault's start and end.
    """
    for i, f in enumerate(scenario.faults):
        if f.kind not in PLANT_KINDS or f.kind is FaultKind.SENSOR_NAN:
            raise ConfigError(f"fault[{i}].kind {f.kind.value} needs a bus (the in-process "
                              "lockstep has none, and no sensor timeout): run it with hil campaign "
                              "on bus 'virtual' or a real one")
    link = link_of(scenario.actuator, scenario.sensor) if link is None else link
    n = scenario.steps if steps is None else steps
    dt = scenario.period_s
    plant = Emulation(scenario.plant, scenario.sensor, dt,
                      plant_faults(scenario.faults, dt, seed), on_event)
    ps = plant.initial((case.x0[0], case.x0[1]))
    t = np.arange(n) * dt
    x = np.empty((n, 2))
    y = np.empty(n)
    u = np.empty(n)
    diags: list[Diagnostics] = []
    loop = ControlLoop(controller, sink)
    step, record = loop.step, loop.record
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for k in range(n):
            ps, meas = plant.sample(ps)
            yk = link.sensor(meas)
            cmd, diag = step(yk, k * dt)
            uk = link.command(cmd)
            x[k] = ps.x
            y[k] = yk
            u[k] = uk
            diags.append(diag)
            record(k, NO_TIMING, diag, ps.x)
            ps = plant.advance(ps, uk)
            u[k] = plant.applied_n
    finally:
        if gc_was:
            gc.enable()
    yd = np.array([d.yd[0] for d in diags])
    applied = u if scenario.plant.force_limit_n is None else np.clip(
        u, -scenario.plant.force_limit_n, scenario.plant.force_limit_n)
    return CaseRun(case, t, x, y, applied, yd, diags, case_metrics(t, x[:, 0] - yd, applied, dt))
