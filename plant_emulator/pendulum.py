"""The inverted pendulum on a cart (the paper's eq. (25)), as a pure model.

The paper prints f(x) with two typos (m_c for m in both places and cos x2 for cos x1).
This module implements the standard benchmark (Wang 1993, the classic cart-pole):

    f(x) = (g sin x1 - m l x2^2 cos x1 sin x1 / (mc + m)) / (l (4/3 - m cos^2 x1 / (mc + m)))
    g(x) = (cos x1 / (mc + m)) / (l (4/3 - m cos^2 x1 / (mc + m)))

    x1' = x2,   x2' = f(x) + g(x) u + d(t)

x1 is the pole angle from the upright [rad], x2 its rate [rad/s], u the force on the
cart [N], d a disturbance acceleration [rad/s^2].  m(t), l(t) and d(t) are
parameters (sinusoids), not globals; everything here is a pure function.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from controller.errors import ConfigError


@dataclass(frozen=True, slots=True)
class Sinusoid:
    """offset + amplitude * sin(frequency_rad_s * t + phase_rad); zero by default."""

    amplitude: float = 0.0
    frequency_rad_s: float = 1.0
    phase_rad: float = 0.0
    offset: float = 0.0

    def __call__(self, t_s: float) -> float:
        if self.amplitude == 0.0:
            return self.offset
        return self.offset + self.amplitude * math.sin(self.frequency_rad_s * t_s + self.phase_rad)


@dataclass(frozen=True, slots=True)
class PendulumParams:
    """Physical parameters in SI units; m_variation/l_variation are added to m and l."""

    g: float = 9.81
    l: float = 0.5
    mc: float = 1.0
    m: float = 0.1
    m_variation: Sinusoid = field(default_factory=Sinusoid)
    l_variation: Sinusoid = field(default_factory=Sinusoid)
    disturbance: Sinusoid = field(default_factory=Sinusoid)
    force_limit_n: float | None = None  # the actuator's own saturation, None = ideal
    rk4_step_s: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("g", "l", "mc", "rk4_step_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive number, got {value!r}")
        if not (math.isfinite(self.m) and self.m >= 0):
            raise ConfigError(f"m must be >= 0, got {self.m!r}")
        if abs(self.m_variation.amplitude) >= self.m + 1e-12 and self.m_variation.amplitude != 0:
            raise ConfigError(
                f"m_variation.amplitude must be smaller than m={self.m}, "
                f"got {self.m_variation.amplitude!r}"
            )
        if abs(self.l_variation.amplitude) >= self.l:
            raise ConfigError(
                f"l_variation.amplitude must be smaller than l={self.l}, "
                f"got {self.l_variation.amplitude!r}"
            )
        if self.force_limit_n is not None and not self.force_limit_n > 0:
            raise ConfigError(f"force_limit_n must be > 0 or absent, got {self.force_limit_n!r}")


def f_g(x1: float, x2: float, t_s: float, p: PendulumParams) -> tuple[float, float]:
    """The true f(x) [rad/s^2] and g(x) [rad/(s^2 N)] at time t (eq. (25), typos fixed)."""
    m = p.m + p.m_variation(t_s)
    l = p.l + p.l_variation(t_s)
    c = math.cos(x1)
    s = math.sin(x1)
    mt = p.mc + m
    den = l * (4.0 / 3.0 - m * c * c / mt)
    return (p.g * s - m * l * x2 * x2 * c * s / mt) / den, (c / mt) / den


def dynamics(t_s: float, x: tuple[float, float], u_n: float, p: PendulumParams) -> tuple[float, float]:
    """dx/dt for state x = (x1, x2) under force u_n; the actuator limit is applied here."""
    if p.force_limit_n is not None:
        u_n = max(-p.force_limit_n, min(p.force_limit_n, u_n))
    f, g = f_g(x[0], x[1], t_s, p)
    return x[1], f + g * u_n + p.disturbance(t_s)


def cart_acceleration(t_s: float, x: tuple[float, float], u_n: float, p: PendulumParams) -> float:
    """The cart's acceleration [m/s^2] of the classic cart-pole under force u_n (the actuator
    limit applied): (u + m l (x2^2 sin x1 - x2' cos x1)) / (mc + m). The pendulum model has no
    cart state; drive emulators use this for the motor position they report."""
    if p.force_limit_n is not None:
        u_n = max(-p.force_limit_n, min(p.force_limit_n, u_n))
    x1, x2 = x
    _, x2dot = dynamics(t_s, x, u_n, p)
    return (u_n + p.m * p.l * (x2 * x2 * math.sin(x1) - x2dot * math.cos(x1))) / (p.mc + p.m)


def rk4_advance(t_s: float, x: tuple[float, float], u_n: float, duration_s: float,
                p: PendulumParams) -> tuple[float, float]:
    """Integrate over duration_s with u held (zero-order hold), classic RK4 steps of at most rk4_step_s."""
    n = max(1, math.ceil(duration_s / p.rk4_step_s - 1e-9))
    h = duration_s / n
    x1, x2 = x
    for i in range(n):
        t = t_s + i * h
        a1, b1 = dynamics(t, (x1, x2), u_n, p)
        a2, b2 = dynamics(t + h / 2, (x1 + h / 2 * a1, x2 + h / 2 * b1), u_n, p)
        a3, b3 = dynamics(t + h / 2, (x1 + h / 2 * a2, x2 + h / 2 * b2), u_n, p)
        a4, b4 = dynamics(t + h, (x1 + h * a3, x2 + h * b3), u_n, p)
        x1 = x1 + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        x2 = x2 + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
    return x1, x2
