"""Plant-side faults: what a broken sensor or actuator does to one sample, as pure functions.

A PlantFault is active on samples ``start <= k < end`` (end None: to the end of the run).
The emulation (plant_emulator/emulation.py) applies the sensor faults to each measured angle
and the actuator faults to each commanded force, in the order given, and switches the
physical parameters at a parameter jump; every runner goes through it, so the in-process
lockstep and the emulator node see the same faulty plant. Noise comes from a counter-based
generator keyed by (seed, k): the same sample gets the same draw whatever else was drawn.
Validation of the settings lives with the scenario parser (hil/faults/spec.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import Enum

from plant_emulator.pendulum import PendulumParams


class PlantFaultKind(Enum):
    SENSOR_STUCK = "sensor_stuck"                # y held at its last value before the fault
    SENSOR_OFFSET = "sensor_offset"              # y + value
    SENSOR_NOISE = "sensor_noise"                # y + value * N(0, 1)
    SENSOR_NAN = "sensor_nan"                    # y = NaN at the source
    ACTUATOR_SATURATION = "actuator_saturation"  # u clamped to +-value [N]
    DEAD_BAND = "dead_band"                      # |u| <= value -> 0, else u -+ value
    LOST_TORQUE = "lost_torque"                  # u * value (0: all force lost)
    SIGN_FLIP = "sign_flip"                      # -u
    PARAMETER_JUMP = "parameter_jump"            # plant.<param> = value


SENSOR_KINDS = frozenset({PlantFaultKind.SENSOR_STUCK, PlantFaultKind.SENSOR_OFFSET,
                          PlantFaultKind.SENSOR_NOISE, PlantFaultKind.SENSOR_NAN})
ACTUATOR_KINDS = frozenset({PlantFaultKind.ACTUATOR_SATURATION, PlantFaultKind.DEAD_BAND,
                            PlantFaultKind.LOST_TORQUE, PlantFaultKind.SIGN_FLIP})


@dataclass(frozen=True, slots=True)
class PlantFault:
    kind: PlantFaultKind
    start: int                   # first faulty sample
    end: int | None              # first sample after the fault (None: never ends)
    value: float = 0.0           # the kind's parameter (see PlantFaultKind), SI units
    param: str = ""              # PARAMETER_JUMP: "m" or "l"
    seed: int = 0                # SENSOR_NOISE

    def active(self, k: int) -> bool:
        return self.start <= k and (self.end is None or k < self.end)


_MASK = (1 << 64) - 1


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK
    return x ^ (x >> 31)


def uniform(*key: int) -> float:
    """A uniform draw in (0, 1) that depends only on the integers in key (counter-based)."""
    h = 0
    for v in key:
        h = _splitmix64(h ^ (v & _MASK))
    return ((h >> 11) + 0.5) / (1 << 53)


def gaussian(*key: int) -> float:
    """A standard normal draw keyed like uniform() (Box-Muller)."""
    u1, u2 = uniform(*key, 1), uniform(*key, 2)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


def sensor_fault(f: PlantFault, k: int, y_rad: float, held_rad: float) -> float:
    """The measured angle under sensor fault f at sample k (held_rad: last value before it)."""
    kind = f.kind
    if kind is PlantFaultKind.SENSOR_STUCK:
        return held_rad
    if kind is PlantFaultKind.SENSOR_OFFSET:
        return y_rad + f.value
    if kind is PlantFaultKind.SENSOR_NOISE:
        return y_rad + f.value * gaussian(f.seed, k)
    if kind is PlantFaultKind.SENSOR_NAN:
        return math.nan
    raise ValueError(f"{kind.value} is not a sensor fault")


def actuator_fault(f: PlantFault, u_n: float) -> float:
    """The force the actuator applies under fault f when u_n is commanded."""
    kind = f.kind
    if kind is PlantFaultKind.ACTUATOR_SATURATION:
        return max(-f.value, min(f.value, u_n))
    if kind is PlantFaultKind.DEAD_BAND:
        return 0.0 if abs(u_n) <= f.value else u_n - math.copysign(f.value, u_n)
    if kind is PlantFaultKind.LOST_TORQUE:
        return u_n * f.value
    if kind is PlantFaultKind.SIGN_FLIP:
        return -u_n
    raise ValueError(f"{kind.value} is not an actuator fault")


def jumped_params(p: PendulumParams, f: PlantFault) -> PendulumParams:
    """The plant parameters with a parameter jump applied."""
    if f.param == "m":
        return replace(p, m=f.value)
    if f.param == "l":
        return replace(p, l=f.value)
    raise ValueError(f"parameter_jump: unknown parameter {f.param!r} (m or l)")
