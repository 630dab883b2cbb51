"""Desired trajectory y_d(t) = offset + sum_i a_i sin(w_i t + phi_i) and its derivatives (pure)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from controller.errors import ConfigError


@dataclass(frozen=True, slots=True)
class Term:
    amplitude: float
    frequency_rad_s: float
    phase_rad: float = 0.0


@dataclass(frozen=True, slots=True)
class Reference:
    """Sum of sinusoids; the paper's y_d = 0.2(cos t + cos 2t) is two terms with phase pi/2."""

    offset_rad: float = 0.0
    terms: tuple[Term, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        for i, t in enumerate(self.terms):
            if not all(math.isfinite(v) for v in (t.amplitude, t.frequency_rad_s, t.phase_rad)):
                raise ConfigError(f"reference.terms[{i}] must be finite numbers, got {t!r}")

    def derivatives(self, t_s: float, order: int) -> tuple[float, ...]:
        """(y_d, y_d', ..., y_d^(order)) at t_s."""
        out = [self.offset_rad] + [0.0] * order
        for term in self.terms:
            w = term.frequency_rad_s
            arg = w * t_s + term.phase_rad
            s, c = math.sin(arg), math.cos(arg)
            # d^k/dt^k sin(arg) cycles through sin, cos, -sin, -cos, times w^k
            cycle = (s, c, -s, -c)
            wk = term.amplitude
            for k in range(order + 1):
                out[k] += wk * cycle[k % 4]
                wk *= w
        return tuple(out)
