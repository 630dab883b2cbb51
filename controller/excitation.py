"""Excitation controller: a stabilising PD baseline plus chirp, multisine and PRBS (for `hil excite`).

The off-line phase of the paper (section 3.2) needs input-output data from the plant that
cover the operating region, with a command u that is *not* a function of the state alone
(otherwise x2' = f(x) + g(x) u cannot separate f from g).  The pendulum is open-loop
unstable, so the excitation rides on a baseline that needs no model:

    y_f'  = w_f (y - z),  z' = w_f (y - z)          filtered derivative of y (exact ZOH)
    u_b   = -kp (y - y_d) - kd (y_f' - y_d')       PD on the measured angle        [N]
    e(t)  = a_c chirp(t) + a_m multisine(t) + a_p prbs(t)                           [N]
    u     = u_b + fade(y) e(t),   clipped to force_limit_n when one is set, then rounded to
            the COMMAND frame's resolution (1e-4 N), so the logged u_n is exactly the force
            the plant applies (keep plant.force_limit_n unset or >= force_limit_n)

chirp: a logarithmic sweep over band_hz lasting chirp_period_s, repeated; multisine: K
components log-spaced over band_hz with random phases, each of amplitude a_m / sqrt(K)
(so its power equals that of one sine of amplitude a_m); prbs: a random binary sequence of
+-a_p held for prbs_hold_s, each level drawn by a counter-based hash of (seed, interval index),
so it is a pure function of t.  fade(y) = clip((fade_angle_rad - |y|) / (0.25 fade_angle_rad), 0, 1)
switches the excitation off as the pole nears fade_angle_rad, so the run stays in the region.

Every signal is computed purely from t and a seed; nothing here draws from a global RNG.
With per_case_seed the seed is mixed with the initial measured angle (counted in steps of
1e-7 rad, the SENSOR frame's resolution), so cases that start from different states get
independent excitation while any runner (lockstep or over the bus) reproduces them exactly
(checked: `hil demo excite --mode lockstep` gives commands bit-identical to `hil sim excite`).

Diagnostics: x_hat = (y, y_f'), u_c_n = u_b (baseline), u_a = fade(y) e(t) (excitation),
u_n = the command sent; f_hat = g_hat = s = 0 and no adapted parameters.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from controller.model_file import Model
from controller.protocol import Diagnostics, Status
from controller.reference import Reference
from controller.errors import ConfigError

_MASK64 = (1 << 64) - 1


def _splitmix64(v: int) -> int:
    """One round of splitmix64: a counter-based hash, the pure source of the PRBS levels."""
    v = (v + 0x9E3779B97F4A7C15) & _MASK64
    v = ((v ^ (v >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    v = ((v ^ (v >> 27)) * 0x94D049BB133111EB) & _MASK64
    return v ^ (v >> 31)


@dataclass(frozen=True, slots=True)
class ExciteParams:
    """[controller.excite] settings; forces in N, angles in rad, frequencies in Hz."""

    period_s: float = 1e-3
    force_limit_n: float | None = None
    kp_n_rad: float = 150.0                 # PD gains of the baseline (stabilise the upright)
    kd_n_s_rad: float = 20.0
    derivative_filter_rad_s: float = 100.0
    seed: int = 0
    per_case_seed: bool = True
    chirp_amplitude_n: float = 100.0
    multisine_amplitude_n: float = 150.0
    prbs_amplitude_n: float = 80.0
    band_hz: tuple[float, float] = (0.2, 5.0)
    chirp_period_s: float = 10.0
    multisine_components: int = 16
    prbs_hold_s: float = 0.05
    fade_angle_rad: float | None = 1.0

    def __post_init__(self) -> None:
        def number(name: str, value: float, lo: float = 0.0, strict: bool = True) -> None:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            if not ok or (value <= lo if strict else value < lo):
                rel = ">" if strict else ">="
                raise ConfigError(f"controller.excite.{name} must be a number {rel} {lo:g}, got {value!r}")

        for name in ("period_s", "derivative_filter_rad_s", "chirp_period_s", "prbs_hold_s"):
            number(name, getattr(self, name))
        for name in ("kp_n_rad", "kd_n_s_rad", "chirp_amplitude_n", "multisine_amplitude_n",
                     "prbs_amplitude_n"):
            number(name, getattr(self, name), strict=False)
        if self.force_limit_n is not None:
            number("force_limit_n", self.force_limit_n)
        if self.fade_angle_rad is not None:
            number("fade_angle_rad", self.fade_angle_rad)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"controller.excite.seed must be an integer >= 0, got {self.seed!r}")
        if (isinstance(self.multisine_components, bool) or not isinstance(self.multisine_components, int)
                or self.multisine_components < 1):
            raise ConfigError(f"controller.excite.multisine_components must be an integer >= 1, "
                              f"got {self.multisine_components!r}")
        lo, hi = self.band_hz
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
            raise ConfigError(f"controller.excite.band_hz must be [low, high] with 0 < low < high, "
                              f"got {list(self.band_hz)}")
        if hi > 0.5 / self.period_s:
            raise ConfigError(f"controller.excite.band_hz upper edge {hi:g} Hz is above the Nyquist "
                              f"frequency {0.5 / self.period_s:g} Hz of period_s={self.period_s:g}")


@dataclass(frozen=True, slots=True)
class ExciteState:
    y_filter: float                       # low-passed y (state of the derivative filter)
    seed: int                             # this case's seed
    phases: tuple[float, ...]             # multisine phases [rad]
    chirp_phase: float                    # chirp phase offset [rad]


def signal_seed(base: int, y0_rad: float, per_case: bool) -> int:
    """The case's seed: base, or base mixed with the initial angle in 1e-7 rad steps."""
    if not per_case:
        return base
    return _splitmix64((base << 1) ^ (round(y0_rad * 1e7) & _MASK64)) & 0x7FFF_FFFF_FFFF_FFFF


class ExcitationSignal:
    """e(t) for one seed: pure, O(K) per call."""

    def __init__(self, p: ExciteParams, seed: int) -> None:
        rng = np.random.default_rng(seed)
        k = p.multisine_components
        lo, hi = p.band_hz
        self.p = p
        self.seed = seed
        self.freqs_rad_s = tuple(2 * math.pi * f for f in np.geomspace(lo, hi, k)) if k > 1 else (
            2 * math.pi * math.sqrt(lo * hi),)
        self.phases = tuple(float(v) for v in rng.uniform(0.0, 2 * math.pi, k))
        self.chirp_phase = float(rng.uniform(0.0, 2 * math.pi))
        self.comp_amp = p.multisine_amplitude_n / math.sqrt(k)
        self._log_ratio = math.log(hi / lo)

    def chirp(self, t_s: float) -> float:
        """Log sweep lo -> hi over chirp_period_s, then again: sin(2 pi lo T (r^(tau/T) - 1) / ln r)."""
        p = self.p
        lo, hi = p.band_hz
        period = p.chirp_period_s
        tau = math.fmod(t_s, period)
        phase = 2 * math.pi * lo * period * (math.exp(self._log_ratio * tau / period) - 1.0) / self._log_ratio
        return math.sin(phase + self.chirp_phase)

    def multisine(self, t_s: float) -> float:
        return sum([math.sin(w * t_s + ph) for w, ph in zip(self.freqs_rad_s, self.phases)])

    def prbs(self, t_s: float) -> float:
        index = math.floor(t_s / self.p.prbs_hold_s + 1e-9)
        return 1.0 if _splitmix64((self.seed * 0x100000001B3 + index) & _MASK64) & 1 else -1.0

    def __call__(self, t_s: float) -> float:
        p = self.p
        e = 0.0
        if p.chirp_amplitude_n:
            e += p.chirp_amplitude_n * self.chirp(t_s)
        if p.multisine_amplitude_n:
            e += self.comp_amp * self.multisine(t_s)
        if p.prbs_amplitude_n:
            e += p.prbs_amplitude_n * self.prbs(t_s)
        return e


def fade(y_rad: float, fade_angle_rad: float | None) -> float:
    """1 well inside the region, falling linearly to 0 over the last quarter up to fade_angle_rad."""
    if fade_angle_rad is None:
        return 1.0
    return min(1.0, max(0.0, (fade_angle_rad - abs(y_rad)) / (0.25 * fade_angle_rad)))


def random_initial_states(seed: int, n: int, x1_rad: tuple[float, float] = (-0.8, 0.8),
                          x2_rad_s: tuple[float, float] = (-8.0, 8.0)) -> list[tuple[float, float]]:
    """n initial states drawn uniformly over the box, from an explicit seed (for excite cases)."""
    if n < 1:
        raise ConfigError(f"the number of random initial states must be >= 1, got {n!r}")
    rng = np.random.default_rng(seed)
    lo = np.array([x1_rad[0], x2_rad_s[0]])
    hi = np.array([x1_rad[1], x2_rad_s[1]])
    return [(float(a), float(b)) for a, b in rng.uniform(lo, hi, size=(n, 2))]


class ExcitationController:
    """Kind "excite": PD baseline + excitation; needs no model (the one passed in is ignored)."""

    name = "excite"

    def __init__(self, model: Model | None, params: ExciteParams, reference: Reference,
                 wire_force: Callable[[float], float] = float) -> None:
        """wire_force: what the actuator's link does to a force (the runner passes the drive's
        quantiser), so the logged u_n is the force the plant applies."""
        self.params = params
        self.wire_force = wire_force
        self.period_s = params.period_s
        self.reference = reference
        self.filter_a = math.exp(-params.derivative_filter_rad_s * params.period_s)
        self._signals: dict[int, ExcitationSignal] = {}

    def adapted_parameters(self) -> int:
        return 0

    def signal(self, seed: int) -> ExcitationSignal:
        sig = self._signals.get(seed)
        if sig is None:  # a cache of a pure function of seed
            sig = self._signals[seed] = ExcitationSignal(self.params, seed)
        return sig

    def initial_state(self, y0_rad: float) -> ExciteState:
        seed = signal_seed(self.params.seed, y0_rad, self.params.per_case_seed)
        sig = self.signal(seed)
        return ExciteState(y0_rad, seed, sig.phases, sig.chirp_phase)

    def excitation(self, state: ExciteState, y_rad: float, t_s: float) -> float:
        return fade(y_rad, self.params.fade_angle_rad) * self.signal(state.seed)(t_s)

    def step(self, state: ExciteState, y_rad: float, t_s: float) -> tuple[ExciteState, float, Diagnostics]:
        p = self.params
        yd = self.reference.derivatives(t_s, 2)
        y_dot = p.derivative_filter_rad_s * (y_rad - state.y_filter)
        u_b = -p.kp_n_rad * (y_rad - yd[0]) - p.kd_n_s_rad * (y_dot - yd[1])
        u_e = self.excitation(state, y_rad, t_s)
        u = u_b + u_e
        status = Status.OK
        lim = p.force_limit_n
        if lim is not None and not -lim <= u <= lim:
            u = lim if u > 0 else -lim
            status |= Status.SATURATED
        if not math.isfinite(u):
            status |= Status.NUMERICAL
            u = 0.0
        u = self.wire_force(u)   # what the set-point frame carries: the logged u_n is the applied force
        y_filter = y_rad + (state.y_filter - y_rad) * self.filter_a
        new = ExciteState(y_filter, state.seed, state.phases, state.chirp_phase)
        diag = Diagnostics(t_s, y_rad, yd, (y_rad, y_dot), 0.0, 0.0, u_b, u_e, u, 0.0, int(status), (), ())
        return new, u, diag


def excitation_series(params: ExciteParams, seed: int, t_s: Sequence[float]) -> np.ndarray:
    """e(t) (before fade) at many times: for plots and tests."""
    sig = ExcitationSignal(params, seed)
    return np.array([sig(t) for t in t_s])
