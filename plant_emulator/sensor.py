"""Angle sensor model: delay, additive seeded noise, then encoder quantisation (all pure).

The runner owns the np.random.Generator and passes each noise sample in, so this
module stays free of hidden state.  Resolution is a plant property: keep it coarser
than the CAN frame scaling (1e-7 rad) so the wire never adds information.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from controller.errors import ConfigError


@dataclass(frozen=True, slots=True)
class SensorParams:
    counts_per_rev: int = 131072  # 17-bit absolute encoder: 4.79e-5 rad per count
    noise_std_rad: float = 0.0
    delay_samples: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.counts_per_rev < 0:
            raise ConfigError(f"counts_per_rev must be >= 0 (0 = ideal), got {self.counts_per_rev!r}")
        if not (math.isfinite(self.noise_std_rad) and self.noise_std_rad >= 0):
            raise ConfigError(f"noise_std_rad must be >= 0, got {self.noise_std_rad!r}")
        if self.delay_samples < 0:
            raise ConfigError(f"delay_samples must be >= 0, got {self.delay_samples!r}")

    @property
    def resolution_rad(self) -> float:
        return 2.0 * math.pi / self.counts_per_rev if self.counts_per_rev else 0.0


def quantise(angle_rad: float, p: SensorParams) -> float:
    """Round to the nearest encoder count (no-op for an ideal sensor)."""
    q = p.resolution_rad
    return round(angle_rad / q) * q if q else angle_rad


@dataclass(frozen=True, slots=True)
class SensorState:
    pending: tuple[float, ...]  # angles waiting out the delay, oldest first


def sensor_init(x1_rad: float, p: SensorParams) -> SensorState:
    """A delay line pre-filled with the initial angle."""
    return SensorState((x1_rad,) * p.delay_samples)


def measure(state: SensorState, x1_rad: float, noise: float, p: SensorParams) -> tuple[SensorState, float]:
    """One sample: push the true angle, pop the delayed one, add noise*std, quantise."""
    line = state.pending + (x1_rad,)
    seen, rest = line[0], line[1:]
    return SensorState(rest), quantise(seen + noise * p.noise_std_rad, p)
