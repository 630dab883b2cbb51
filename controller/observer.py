"""The observer-based certainty-equivalence skeleton shared by the AFWNC, HAFC and AFNC.

Every controller of the comparison estimates x from y alone with the same observer and
the same gains, so that a difference in the tables comes from the learning part only:

    x_hat' = A x_hat + B [f_hat + g_hat u + u_a] + L (y - x1_hat)                     (8)
    u_c    = (-f_hat + y_d^(n) + k^T e_d) / g_hat,   e_d = x_d - x_hat               (11)
    s      = B^T P e_x_hat,   u_a = s / r                                            (12)
    P      from the Riccati-like equation (15) on (A - LC)

with e_x_hat the measurable stand-in for e_x = x - x_hat chosen by ErrorSignal:
  OUTPUT             e_x_hat = [y - x1_hat, 0, ..., 0]
  OUTPUT_DERIVATIVE  e_x_hat = [y - x1_hat, y_f' - x2_hat, 0, ...], y_f' the derivative of y
                     through the first-order filter w_f / (s + w_f)   (default)

The linear part (A - LC) is discretised exactly (zero-order hold on y and on the bracket
of (8)).  Everything here is pure: an ObserverDesign is computed once from the settings,
then the step functions take and return plain floats and tuples.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from enum import Enum
from operator import mul

import numpy as np

from controller.protocol import G_PROJECTED, NUMERICAL, SATURATED, THETA_BOUNDED
from controller.riccati import chain, companion_gain, solve_riccati
from controller.errors import ConfigError


class ErrorSignal(Enum):
    OUTPUT = "output"
    OUTPUT_DERIVATIVE = "output_derivative"


class ObserverStart(Enum):
    """x_hat(0): the measured angle at rest, (y0, 0, ...) = x(0) for a start at rest, or zero."""

    MEASURED = "measured"
    ZERO = "zero"


@dataclass(frozen=True, slots=True)
class ObserverDesign:
    """Precomputed matrices of (8), (11), (12), (15) for one set of settings."""

    n: int
    period_s: float
    k: tuple[float, ...]                  # k^T e = k_1 e_1 + ... + k_n e_n (e_1 the output error)
    L: tuple[float, ...]                  # observer gain, eig(A - LC) = observer poles
    P: tuple[tuple[float, ...], ...]      # solution of (15)
    bp: tuple[float, ...]                 # B^T P
    phi: tuple[tuple[float, ...], ...]    # exp((A - LC) dt)
    gamma_v: tuple[float, ...]            # ZOH input vector of the bracket v = f_hat + g_hat u + u_a
    gamma_y: tuple[float, ...]            # ZOH input vector of y
    r: float
    error_signal: ErrorSignal
    derivative_filter_rad_s: float
    filter_a: float                       # exp(-w_f dt), the derivative filter's pole
    controller_poles: tuple[float, ...]   # the settings it was designed from (with n, period_s, r, ...)
    observer_poles: tuple[float, ...]
    q: tuple[float, ...]
    rho: float

    def next_estimate(self, x_hat: tuple[float, ...], v: float, y: float) -> tuple[float, ...]:
        """x_hat at the next sample from (8), exact for the linear part, v = f_hat + g_hat u + u_a."""
        gv, gy = self.gamma_v, self.gamma_y
        return tuple(sum([a * b for a, b in zip(row, x_hat)]) + gv[i] * v + gy[i] * y
                     for i, row in enumerate(self.phi))

    def error_signal_s(self, x_hat: tuple[float, ...], y: float, y_filter: float) -> float:
        """s = B^T P e_x_hat (12), with e_x_hat from the ErrorSignal choice."""
        s = self.bp[0] * (y - x_hat[0])
        if self.error_signal is ErrorSignal.OUTPUT_DERIVATIVE and self.n > 1:
            s += self.bp[1] * (self.derivative_filter_rad_s * (y - y_filter) - x_hat[1])
        return s

    def robust_command(self, u_c: float, x_hat: tuple[float, ...], y: float, y_filter: float,
                       limit_n: float | None) -> tuple[float, float, float, int]:
        """(s, u_a, u, status bits): s = B^T P e_x_hat, u_a = s / r (12), u = u_c clipped to the
        limit (SATURATED); NUMERICAL when u or s is not finite (the caller then sends 0)."""
        s = self.error_signal_s(x_hat, y, y_filter)
        u, clipped = saturate(u_c, limit_n)
        bits = SATURATED if clipped else 0
        if not (math.isfinite(u) and math.isfinite(s)):
            bits |= NUMERICAL
        return s, s / self.r, u, bits

    def next_filter(self, y_filter: float, y: float) -> float:
        """State of the derivative filter w_f/(s + w_f) after this sample (a low-passed y)."""
        return y + (y_filter - y) * self.filter_a

    def certainty_equivalence(self, yd: tuple[float, ...], x_hat: tuple[float, ...],
                              f_hat: float, g_hat: float) -> float:
        """u_c of (11) [N]."""
        n = self.n
        return (-f_hat + yd[n] + sum([k * (yd[i] - x_hat[i]) for i, k in enumerate(self.k)])) / g_hat

    def v_c(self, yd: tuple[float, ...], x_hat: tuple[float, ...]) -> float:
        """y_d^(n) + k^T e_d [rad/s^n], the numerator of (11) without -f_hat."""
        return yd[self.n] + sum([k * (yd[i] - x_hat[i]) for i, k in enumerate(self.k)])


def design_observer(controller_poles: tuple[float, ...], observer_poles: tuple[float, ...],
                    q: tuple[float, ...], r: float, rho: float, period_s: float,
                    derivative_filter_rad_s: float, error_signal: ErrorSignal) -> ObserverDesign:
    """Solve (15) and discretise (8); ConfigError names the setting that makes it invalid."""
    n = len(controller_poles)
    A, B, C = chain(n)
    k = tuple(float(v) for v in companion_gain(controller_poles)[::-1])
    L = companion_gain(observer_poles)[:, None]
    A_LC = A - L @ C
    P = solve_riccati(A_LC, B, np.diag(q), r, rho)
    dt = period_s
    M = np.zeros((n + 2, n + 2))
    M[:n, :n] = A_LC
    M[:n, n] = B[:, 0]
    M[:n, n + 1] = L[:, 0]
    import scipy.linalg    # design time only: a process that never designs (the emulator) skips it
    E = scipy.linalg.expm(M * dt)
    return ObserverDesign(
        n=n, period_s=dt, k=k, L=tuple(float(v) for v in L[:, 0]),
        P=tuple(tuple(float(v) for v in row) for row in P), bp=tuple(float(v) for v in P[-1, :]),
        phi=tuple(tuple(float(v) for v in row) for row in E[:n, :n]),
        gamma_v=tuple(float(v) for v in E[:n, n]), gamma_y=tuple(float(v) for v in E[:n, n + 1]),
        r=r, error_signal=error_signal, derivative_filter_rad_s=derivative_filter_rad_s,
        filter_a=math.exp(-derivative_filter_rad_s * dt),
        controller_poles=tuple(map(float, controller_poles)), observer_poles=tuple(map(float, observer_poles)),
        q=tuple(map(float, q)), rho=rho)


# The settings a design is made from: a given design serves a controller whose settings equal these.
DESIGN_SETTINGS = ("controller_poles", "observer_poles", "q", "r", "rho", "period_s",
                   "derivative_filter_rad_s", "error_signal")


def _design_fields() -> tuple[str, ...]:
    return tuple(f.name for f in fields(ObserverDesign))


def design_to_dict(d: ObserverDesign) -> dict[str, object]:
    """The design as a JSON-ready dict; floats survive JSON exactly (repr round-trips)."""
    out: dict[str, object] = {}
    for name in _design_fields():
        v = getattr(d, name)
        out[name] = v.value if isinstance(v, ErrorSignal) else v
    return out


def design_from_dict(doc: dict[str, object]) -> ObserverDesign:
    """Inverse of design_to_dict; ConfigError names the field that is missing or malformed."""
    def floats(v: object, name: str, depth: int) -> object:
        if depth == 0:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"observer design: {name} must be a number, got {v!r}")
            return float(v)
        if not isinstance(v, (list, tuple)):
            raise ConfigError(f"observer design: {name} must be a list, got {v!r}")
        return tuple(floats(x, f"{name}[{i}]", depth - 1) for i, x in enumerate(v))

    depth = {"P": 2, "phi": 2, "k": 1, "L": 1, "bp": 1, "gamma_v": 1, "gamma_y": 1,
             "controller_poles": 1, "observer_poles": 1, "q": 1}
    kw: dict[str, object] = {}
    for name in _design_fields():
        if name not in doc:
            raise ConfigError(f"observer design: field {name!r} is missing")
        v = doc[name]
        if name == "n":
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"observer design: n must be a positive integer, got {v!r}")
            kw[name] = v
        elif name == "error_signal":
            try:
                kw[name] = ErrorSignal(v)
            except ValueError:
                raise ConfigError(f"observer design: error_signal must be one of "
                                  f"{[e.value for e in ErrorSignal]}, got {v!r}") from None
        else:
            kw[name] = floats(v, name, depth.get(name, 0))
    return ObserverDesign(**kw)  # type: ignore[arg-type]


def design_doc_of(controller: object) -> dict[str, object] | None:
    """design_to_dict of a controller's observer design (``.obs``), None for a kind without one."""
    obs = getattr(controller, "obs", None)
    return design_to_dict(obs) if isinstance(obs, ObserverDesign) else None


def design_differences(a: ObserverDesign, b: ObserverDesign) -> list[str]:
    """Names of the fields in which two designs differ (bit for bit)."""
    return [name for name in _design_fields() if getattr(a, name) != getattr(b, name)]


def tracking_lyapunov(controller_poles: tuple[float, ...], q: tuple[float, ...]) -> np.ndarray:
    """P_c > 0 with Lambda^T P_c + P_c Lambda = -Q, Lambda = A - B k^T the tracking-error dynamics.

    The direct adaptive law of the HAFC uses B^T P_c e_d (e_d = x_d - x_hat), Wang 1994, ch. 9.
    """
    n = len(controller_poles)
    A, B, _ = chain(n)
    k = companion_gain(controller_poles)[::-1]
    lam = A - B @ k[None, :]
    import scipy.linalg
    Pc = scipy.linalg.solve_continuous_lyapunov(lam.T, -np.diag(q))
    Pc = (Pc + Pc.T) / 2
    if not np.all(np.linalg.eigvalsh(Pc) > 0):  # pragma: no cover - Lambda is Hurwitz by construction
        raise ConfigError("tracking-error Lyapunov matrix P_c is not positive definite")
    return Pc


def least_squares(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """argmin |A x - B| by the normal equations with a tiny ridge (1e-12 of the mean diagonal).

    For the offline priors (hundreds of rows, tens of columns): a small solve, where LAPACK's
    SVD-based lstsq is ~100 times slower on this machine once BLAS threads compete.
    """
    G = A.T @ A
    ridge = 1e-12 * float(np.trace(G)) / max(1, G.shape[0])
    return np.linalg.solve(G + ridge * np.eye(G.shape[0]), A.T @ B)


# ---- small pure helpers shared by the controllers (plain floats: the hot path) ----

def dot(a: list[float] | tuple[float, ...], b: list[float] | tuple[float, ...]) -> float:
    """a^T b, summed left to right from 0 (the same rounding as sum of a list comprehension)."""
    return sum(map(mul, a, b))


def saturate(u: float, limit_n: float | None) -> tuple[float, bool]:
    """u clipped to +-limit_n (None: no limit) and whether it was clipped."""
    if limit_n is not None and not -limit_n <= u <= limit_n:
        return (limit_n if u > 0 else -limit_n), True
    return u, False


def bounded(theta: list[float], bound: float) -> tuple[list[float], bool]:
    """theta scaled back onto ||theta|| <= bound (projection on a ball), and whether it was."""
    norm = math.hypot(*theta)
    if norm <= bound:
        return theta, False
    return [v * bound / norm for v in theta], True


def project_floor(theta: list[float], zeta: list[float] | tuple[float, ...],
                  floor: float) -> tuple[list[float], bool]:
    """theta moved along zeta until theta^T zeta >= floor (eq. (24) at the estimate), and whether it was."""
    value = dot(theta, zeta)
    if value >= floor:
        return theta, False
    zz = dot(zeta, zeta)
    if zz > 0:
        c = (floor - value) / zz
        theta = [a + c * b for a, b in zip(theta, zeta)]
    return theta, True


def adapt_f_g(theta_f: Sequence[float], theta_g: Sequence[float], zeta_f: Sequence[float],
              zeta_g: list[float] | tuple[float, ...], s: float, u: float, dt: float, gamma_f: float, gamma_g: float,
              epsilon_g: float, bound_f: float, bound_g: float) -> tuple[list[float], list[float], int]:
    """One Euler step of (13)-(14): theta_f += dt gamma_f zeta_f s, theta_g += dt gamma_g zeta_g s u,
    then theta_g projected onto g_hat >= epsilon (24) and both onto their norm balls; status bits."""
    cf = dt * gamma_f * s
    tf, hit_f = bounded([a + cf * b for a, b in zip(theta_f, zeta_f)], bound_f)
    cg = dt * gamma_g * s * u
    tg, projected = project_floor([a + cg * b for a, b in zip(theta_g, zeta_g)], zeta_g, epsilon_g)
    tg, hit_g = bounded(tg, bound_g)
    bits = (G_PROJECTED if projected else 0) | (THETA_BOUNDED if hit_f or hit_g else 0)
    return tf, tg, bits


# ---- validation of the settings every controller shares ----

@dataclass(frozen=True, slots=True)
class CommonParams:
    """The settings every controller of the comparison has (same names, same defaults).

    Each controller's parameter class extends this and calls check_common in __post_init__.
    """

    period_s: float = 1e-3
    controller_poles: tuple[float, ...] = (-50.0, -50.0)   # roots of s^n + k_n s^(n-1) + ... + k_1
    observer_poles: tuple[float, ...] = (-250.0, -250.0)   # eigenvalues of A - LC
    q: tuple[float, ...] = (100.0, 1.0)                    # diagonal of Q in (15)
    r: float = 0.05
    rho: float = 0.5
    epsilon_g: float = 0.05
    error_signal: ErrorSignal = ErrorSignal.OUTPUT_DERIVATIVE
    derivative_filter_rad_s: float = 200.0
    force_limit_n: float | None = None
    adapt_when_saturated: bool = False
    observer_start: ObserverStart = ObserverStart.MEASURED


class BaselineForm(Enum):
    """How a baseline (HAFC, AFNC) is built: BENCH, this bench's original form, started from the AFWNC's
    model file; PUBLISHED, its published form and start (the module docstrings say what differs)."""

    BENCH = "bench"
    PUBLISHED = "published"


def initial_estimate(params: CommonParams, y0_rad: float, n: int) -> tuple[float, ...]:
    """x_hat(0) of every controller: (y0, 0, ...) (MEASURED) or (0, ..., 0) (ZERO)."""
    first = y0_rad if params.observer_start is ObserverStart.MEASURED else 0.0
    return (first,) + (0.0,) * (n - 1)


COMMON_POSITIVE = ("period_s", "r", "rho", "epsilon_g", "derivative_filter_rad_s")


def check_positive(params: object, kind: str, names: tuple[str, ...]) -> None:
    for name in names:
        v = getattr(params, name)
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ConfigError(f"controller.{kind}.{name} must be a positive number, got {v!r}")


def check_common(params: CommonParams, kind: str) -> None:
    """The observer/limiter settings every controller of the comparison has, named controller.KIND.x."""
    check_positive(params, kind, COMMON_POSITIVE)
    if params.force_limit_n is not None:
        check_positive(params, kind, ("force_limit_n",))
    cp, op, q = params.controller_poles, params.observer_poles, params.q
    if len(op) != len(cp) or len(q) != len(cp):
        raise ConfigError(
            f"controller.{kind}.controller_poles, observer_poles and q must have the same length, "
            f"got {len(cp)}, {len(op)}, {len(q)}")
    for i, v in enumerate(q):
        if not v > 0:
            raise ConfigError(f"controller.{kind}.q[{i}] must be > 0, got {v!r}")
    for name, poles in (("controller_poles", cp), ("observer_poles", op)):
        for i, p in enumerate(poles):
            if not (math.isfinite(p) and p < 0):
                raise ConfigError(f"controller.{kind}.{name}[{i}] must be a negative real number, got {p!r}")
    if not 2.0 * params.rho ** 2 > params.r:
        raise ConfigError(
            f"controller.{kind}.rho={params.rho!r} and controller.{kind}.r={params.r!r} give "
            f"2*rho^2={2 * params.rho ** 2:g} <= r: the Riccati-like equation (15) needs 2*rho^2 > r")


def design_for(p: CommonParams, given: ObserverDesign | None = None) -> ObserverDesign:
    """The ObserverDesign of a parameter dataclass that carries the common fields.

    ``given`` (e.g. the design a log was recorded with) is used instead of solving again when it
    was made from the same settings: the Riccati solution and the matrix exponential come from
    LAPACK/BLAS, whose last bits depend on the CPU, so a replay on another machine needs the
    design the run had to be bit-identical.  A design for other settings is ignored.
    """
    if given is not None and all(getattr(given, name) == getattr(p, name) for name in DESIGN_SETTINGS):
        return given
    return design_observer(p.controller_poles, p.observer_poles, p.q, p.r, p.rho,
                           p.period_s, p.derivative_filter_rad_s, p.error_signal)
