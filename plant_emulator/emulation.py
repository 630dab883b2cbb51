"""One emulated plant sample after another: the sequence shared by lockstep and the CAN node.

Per period: sample() gives the measured angle of the current state, advance() integrates
one period under the commanded force (zero-order hold).  Noise comes from an explicit
Generator seeded by the sensor parameters, drawn once per sample.

Plant faults (plant_emulator/faults.py) are applied here, positioned by sample index k:
sensor faults to the measured angle in sample(), actuator faults to the force and parameter
jumps to the physics in advance(). A runner that integrates on its own (the real-time node)
takes the same through actuate(k, u) and params_at(k). ``on_event(kind, message, k)`` hears
each fault start and end (the recorder's event channel).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from plant_emulator.faults import (
    ACTUATOR_KINDS,
    SENSOR_KINDS,
    PlantFault,
    PlantFaultKind,
    actuator_fault,
    jumped_params,
    sensor_fault,
)
from plant_emulator.pendulum import PendulumParams, rk4_advance
from plant_emulator.sensor import SensorParams, SensorState, measure, sensor_init

EventHook = Callable[[str, str, int], None]


@dataclass(frozen=True, slots=True)
class PlantState:
    k: int                      # samples taken so far
    t_s: float
    x: tuple[float, float]
    sensor: SensorState


class Emulation:
    def __init__(self, plant: PendulumParams, sensor: SensorParams, period_s: float,
                 faults: Sequence[PlantFault] = (), on_event: EventHook | None = None) -> None:
        self.plant, self.sensor, self.period_s = plant, sensor, period_s
        self.faults = tuple(faults)
        self.on_event = on_event
        self._sensor_faults = tuple(f for f in self.faults if f.kind in SENSOR_KINDS)
        self._actuator_faults = tuple(f for f in self.faults if f.kind in ACTUATOR_KINDS)
        self._jumps = tuple(f for f in self.faults if f.kind is PlantFaultKind.PARAMETER_JUMP)
        self._marks: dict[int, list[str]] = {}
        for f in self.faults:
            what = f"{f.kind.value}" + (f" {f.param}={f.value:g}" if f.param else
                                        f" value={f.value:g}" if f.value else "")
            self._marks.setdefault(f.start, []).append(f"FAULT_START {what}")
            if f.end is not None:
                self._marks.setdefault(f.end, []).append(f"FAULT_END {what}")
        self._rng = np.random.default_rng(sensor.seed)
        self._held = 0.0
        self.affected = [0] * len(self.faults)   # samples (sensor) or periods (actuator) touched
        self.applied_n = 0.0                     # the force of the last advance() (after faults)

    def initial(self, x0: tuple[float, float]) -> PlantState:
        self._rng = np.random.default_rng(self.sensor.seed)
        self._held = float(x0[0])
        self.affected = [0] * len(self.faults)
        return PlantState(0, 0.0, (float(x0[0]), float(x0[1])), sensor_init(float(x0[0]), self.sensor))

    def sample(self, s: PlantState) -> tuple[PlantState, float]:
        noise = float(self._rng.standard_normal()) if self.sensor.noise_std_rad else 0.0
        sensor, y = measure(s.sensor, s.x[0], noise, self.sensor)
        if self._marks and s.k in self._marks and self.on_event is not None:
            for text in self._marks[s.k]:
                self.on_event(text.split(" ", 1)[0], text, s.k)
        if self._sensor_faults:
            y = self._faulty_sensor(s.k, y)
        return PlantState(s.k, s.t_s, s.x, sensor), y

    def _faulty_sensor(self, k: int, y: float) -> float:
        held, stuck = self._held, False
        for i, f in enumerate(self.faults):
            if f.kind in SENSOR_KINDS and f.active(k):
                self.affected[i] += 1
                stuck = stuck or f.kind is PlantFaultKind.SENSOR_STUCK
                y = sensor_fault(f, k, y, held)
        if not stuck:
            self._held = y
        return y

    def actuate(self, k: int, u_n: float) -> float:
        """The force the actuator applies in period k when u_n is commanded."""
        for i, f in enumerate(self.faults):
            if f.kind in ACTUATOR_KINDS and f.active(k):
                self.affected[i] += 1
                u_n = actuator_fault(f, u_n)
        return u_n

    def params_at(self, k: int) -> PendulumParams:
        """The physical parameters in period k (parameter jumps applied)."""
        p = self.plant
        for f in self._jumps:
            if f.active(k):
                p = jumped_params(p, f)
        return p

    def advance(self, s: PlantState, u_n: float) -> PlantState:
        p = self.plant
        if self._actuator_faults:
            u_n = self.actuate(s.k, u_n)
        if self._jumps:
            p = self.params_at(s.k)
        self.applied_n = u_n
        x = rk4_advance(s.t_s, s.x, u_n, self.period_s, p)
        return PlantState(s.k + 1, (s.k + 1) * self.period_s, x, s.sensor)
