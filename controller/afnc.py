"""Adaptive fuzzy neural controller (AFNC) on a generalised fuzzy neural network: Method 2, ref. [27].

(Our copy of the paper has no reference list; its description of [27] - a GFNN whose
premises and consequents adapt online, modelling the inverse dynamics - matches Er & Gao,
"Robust adaptive control of robot manipulators using generalized fuzzy neural networks",
IEEE TIE 50(3), 2003, and Gao & Er, IEEE TFS 11(4), 2003.)

The network is a TSK fuzzy neural network with ellipsoidal (here: radial) Gaussian units
in the style of Wu & Er's dynamic / generalised fuzzy neural networks (D-FNN, GFNN; Wu & Er
2000, Er & Wu 2002, Gao & Er 2003).  It models the plant's affine dynamics
x2' = f(x) + g(x) u; both f and g share the rules (premises) and have their own linear
consequents:

    z          = x / input_scale                                             normalised input
    phi_j(z)   = exp(-|z - c_j|^2 / sigma_j^2)                               rule j (EBF unit)
    f_hat(x)   = sum_j phi_j(z) (a_j0 + a_j1 z_1 + a_j2 z_2)                  TSK, linear consequents
    g_hat(x)   = sum_j phi_j(z) (b_j0 + b_j1 z_1 + b_j2 z_2)   (floored at epsilon_g)

Control, observer and robust term are the AFWNC's (controller/observer.py), so the
comparison differs only in the learning part:

    u   = (-f_hat(x_hat) + y_d^(n) + k^T e_d) / g_hat(x_hat)                  (11)
    u_a = s / r inside the observer (8), s = B^T P e_x_hat                    (12)

Learning (online, per sample):
  * Consequents by recursive least squares with exponential forgetting lambda on the
    linear-in-parameters model y'' = theta^T psi(x, u), psi_j = phi_j [1, z1, z2, u, z1 u, z2 u].
    The acceleration is not measured, so both sides pass through the same state-variable
    filter H(s) = w^2 / (s + w)^2 (Young's method, also the filtered-regressor form of
    composite adaptive control): target  H[y''] = w^2 (y - 2 y_1 + y_2)  with y_1, y_2 the
    two first-order stages, regressor  H[psi]  (regressors taken at x_hat).
        eps   = H[y''] - theta^T H[psi]
        K     = P H[psi] / (lambda + H[psi]^T P H[psi]);  theta += K eps
        P     = (P - K H[psi]^T P) / lambda_eff,  lambda_eff = 1 once trace P reaches trace P0
              (no covariance wind-up while the loop is at rest and nothing is excited)
    then theta_g is projected so that g_hat(x_hat) >= epsilon_g (24) and both halves are kept
    in norm balls.  RLS is off for the filter's warm-up (8 / w) and while saturated
    (unless adapt_when_saturated), as the AFWNC freezes its laws.
  * Structure: a rule is added at z(x_hat) when both the error criterion |eps| > k_e and the
    distance criterion min_j |z - c_j| > k_d hold and fewer than max_rules exist; its width
    is sigma = overlap * min_j |z - c_j|, its consequents start at 0 with covariance P0.

Prior knowledge (the same kind as the AFWNC's): before the first sample the network is
grown offline with the same two criteria on a grid of the operating region, with the
offline model file's f_hat, g_hat as targets (the model the AFWNC starts from, fitted
offline to sampled plant data): repeatedly the grid point with the largest f error that is
farther than k_d from every centre gets a rule (width overlap * distance, the first
first_width), consequents by least squares, until no point has error > k_e or is far enough.

Published start (form = "published"): the GFNN of [27] starts with no rules and the first
observation creates the first rule; here that rule sits at z(x_hat(0)) with width first_width,
its f consequents 0 and its g consequents (g0_rough, 0, 0) (the certainty-equivalence law needs
g_hat > 0 from the first sample), and the network grows online from there; no model file enters.

Differences from ref. [27] in both forms: [27] learns the inverse dynamics (the network gives
the control directly); here it models the forward dynamics f + g u and the control is the
certainty-equivalence law (11).  Also, on purpose: premises are fixed once created (no premise
back-propagation) and there is no pruning; the issue asks for RLS consequents and the
certainty-equivalence structure so that all three controllers share one observer and law.

Diagnostics: theta_f holds the f consequents (a_j0, a_j1, a_j2 per rule), theta_g the g
consequents; their length is 3 x (number of rules) and grows when a rule is added.

Tuning (the defaults): the same budget and score J as the HAFC (see controller/hafc.py), 16
settings.  Stage 1, forgetting in {0.995, 0.999} x identification filter w in {25, 50} rad/s x
(p0_f, p0_g) in {(0.1, 1e-4), (1, 1e-3)}: J 0.9928-0.9948, best w = 25, p0 = (1, 1e-3) (the two
forgetting factors tie; 0.999 kept).  Stage 2, (k_e, k_d) in {(0.05, 0.4), (0.02, 0.3), (0.1, 0.5)}
x max_rules in {10, 16, 24}: J 0.9928-0.9933, best the defaults (ties with 24 rules).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import exp
from typing import Any, NamedTuple

import numpy as np

from controller.fwn import evaluate
from controller.model_file import Model
from controller.observer import (
    BaselineForm,
    CommonParams,
    bounded,
    check_common,
    check_positive,
    ObserverDesign,
    design_for,
    dot,
    initial_estimate,
    least_squares,
    project_floor,
)
from controller.protocol import G_FLOOR, G_PROJECTED, NUMERICAL, SATURATED, THETA_BOUNDED, Diagnostics
from controller.reference import Reference
from controller.errors import ConfigError


KIND = "afnc"
PER_RULE = 6          # a_j0, a_j1, a_j2 (f) and b_j0, b_j1, b_j2 (g)
WARMUP_TIME_CONSTANTS = 8.0


@dataclass(frozen=True, slots=True)
class AFNCParams(CommonParams):
    # the AFNC's own
    input_scale: tuple[float, float] = (1.0, 10.0)       # z = x / input_scale (rad, rad/s)
    error_threshold: float = 0.05                        # k_e [rad/s^2]
    distance_threshold: float = 0.4                      # k_d, in z units
    overlap: float = 1.6                                 # new width = overlap * distance to nearest centre
    first_width: float = 1.0                             # width of the first rule, z units
    max_rules: int = 16
    forgetting: float = 0.999                            # lambda
    p0_f: float = 1.0                                    # initial covariance, f consequents [(rad/s^2)^2]
    p0_g: float = 1e-3                                   # initial covariance, g consequents
    identification_filter_rad_s: float = 25.0            # w of the state-variable filter
    online_growth: bool = True
    region_x1_rad: tuple[float, float] = (-1.0, 1.0)     # where the offline prior is grown
    region_x2_rad_s: tuple[float, float] = (-10.0, 10.0)
    prior_grid_points: int = 25
    theta_f_bound: float = 1000.0
    theta_g_bound: float = 100.0
    form: BaselineForm = BaselineForm.BENCH              # PUBLISHED: grown from no rules (docstring)
    g0_rough: float = 1.0                                # PUBLISHED: g consequent of the first rule

    def __post_init__(self) -> None:
        check_common(self, KIND)
        check_positive(self, KIND, ("g0_rough", "error_threshold", "distance_threshold", "overlap", "first_width",
                                    "p0_f", "p0_g", "identification_filter_rad_s", "theta_f_bound",
                                    "theta_g_bound"))
        if len(self.controller_poles) != 2:
            raise ConfigError(f"controller.{KIND}.controller_poles must have 2 entries (x1, x2), "
                              f"got {len(self.controller_poles)}")
        for i, v in enumerate(self.input_scale):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"controller.{KIND}.input_scale[{i}] must be > 0, got {v!r}")
        if not (isinstance(self.max_rules, int) and 1 <= self.max_rules <= 64):
            raise ConfigError(f"controller.{KIND}.max_rules must be in [1, 64], got {self.max_rules!r}")
        if not (math.isfinite(self.forgetting) and 0.9 <= self.forgetting <= 1.0):
            raise ConfigError(f"controller.{KIND}.forgetting must be in [0.9, 1], got {self.forgetting!r}")
        for name in ("region_x1_rad", "region_x2_rad_s"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ConfigError(f"controller.{KIND}.{name} must be [low, high] with low < high, "
                                  f"got {[lo, hi]!r}")
        if not self.prior_grid_points >= 2:
            raise ConfigError(f"controller.{KIND}.prior_grid_points must be >= 2, "
                              f"got {self.prior_grid_points!r}")


class Frozen:
    """A read-only float array that compares by value (so states compare with ==)."""

    __slots__ = ("a",)

    def __init__(self, a: np.ndarray, copy: bool = True) -> None:
        arr = np.array(a, dtype=float) if copy else a   # copy=False: the caller hands a fresh array over
        arr.flags.writeable = False
        self.a = arr

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Frozen) and self.a.shape == other.a.shape and bool(np.array_equal(self.a, other.a))

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"Frozen(shape={self.a.shape})"


class AFNCState(NamedTuple):
    """Immutable per-step state (a NamedTuple, as the AFWNC's); arrays are read-only Frozen."""

    x_hat: tuple[float, ...]
    y_filter: float                        # the observer's derivative filter (ErrorSignal)
    centres: tuple[tuple[float, float], ...]
    widths: tuple[float, ...]
    theta: Frozen                          # (6 R,): f consequents (a_j0, a_j1, a_j2 per rule), then g's
    cov: Frozen                            # (6 R, 6 R) RLS covariance, same order
    y_1: float                             # state-variable filter stages on y
    y_2: float
    psi_1: Frozen                          # the same two stages on the regressor
    psi_2: Frozen
    psi_prev: tuple[float, ...]            # regressor of the previous sample (with the force sent)
    steps: int                             # samples seen, for the filter's warm-up

    @property
    def n_rules(self) -> int:
        return len(self.widths)


def _phi(z: tuple[float, float] | list[float], centres: tuple[tuple[float, float], ...],
         widths: tuple[float, ...]) -> list[float]:
    out = []
    for (c1, c2), w in zip(centres, widths):
        d1, d2 = z[0] - c1, z[1] - c2
        out.append(exp(-(d1 * d1 + d2 * d2) / (w * w)))
    return out


def _zeta(phi: list[float], z: tuple[float, float] | list[float]) -> list[float]:
    """phi_j [1, z1, z2] for every rule: the basis of f_hat and of g_hat (3 R)."""
    z1, z2 = z
    out: list[float] = []
    for p in phi:
        out.extend((p, p * z1, p * z2))
    return out


BLAS_MAX = 72   # up to 12 rules: BLAS gemv/ger, single-threaded at this size (OpenBLAS threads
                # gemv/ger from about 96 x 96 up, and a threaded call stalls for 0.2-1 ms when the
                # other CPU is busy); above it numpy's own loops, which never start threads


_DGER: Any = None     # scipy.linalg.blas.dger, imported at the first update (a process that only
                      # loads scenarios, e.g. the plant emulator, never pays SciPy's import)


def _dger() -> Any:
    global _DGER
    if _DGER is None:
        from scipy.linalg.blas import dger
        _DGER = dger
    return _DGER


def _rls_gain_and_covariance(P: np.ndarray, psi: np.ndarray, forgetting: float,
                             lam: float) -> tuple[np.ndarray, np.ndarray]:
    """K = P psi / (forgetting + psi^T P psi) and P' = (P - K (P psi)^T) / lam, P' a fresh array."""
    n = len(psi)
    Pp = P @ psi if n <= BLAS_MAX else np.einsum("ij,j->i", P, psi)
    K = Pp / (forgetting + float(psi @ Pp))
    if n <= BLAS_MAX:   # one rank-1 update on a fresh Fortran-order copy
        if lam == 1.0:
            return K, (_DGER or _dger())(-1.0, K, Pp, a=P)
        return K, (_DGER or _dger())(-1.0 / lam, K, Pp, a=P * (1.0 / lam), overwrite_a=True)
    new_P = P - np.multiply.outer(K, Pp)
    if lam != 1.0:
        new_P *= 1.0 / lam
    return K, new_P


def _design(Z: np.ndarray, C: np.ndarray, S: np.ndarray) -> np.ndarray:
    """(N, 3R): phi_j [1, z1, z2] at the points Z."""
    phi = np.exp(-((Z[:, None, :] - C[None]) ** 2).sum(axis=2) / S[None] ** 2)
    lin = np.column_stack([np.ones(len(Z)), Z])
    return (phi[:, :, None] * lin[:, None, :]).reshape(len(Z), -1)


def grow_prior(model: Model, params: AFNCParams) -> tuple[tuple[tuple[float, float], ...], tuple[float, ...],
                                                          np.ndarray]:
    """Offline growth with the error and distance criteria on the model's f, g; centres, widths, theta."""
    axes = [np.linspace(lo, hi, params.prior_grid_points)
            for lo, hi in (params.region_x1_rad, params.region_x2_rad_s)]
    X = np.array(np.meshgrid(*axes, indexing="ij")).reshape(2, -1).T
    F = evaluate(model.f, X)
    G = evaluate(model.g, X)
    Z = X / np.array(params.input_scale)
    C = np.zeros((0, 2))
    S = np.zeros(0)
    resid = F.copy()
    th_f = np.zeros(0)
    while len(S) < params.max_rules:
        if len(S):
            dist = np.sqrt(((Z[:, None, :] - C[None]) ** 2).sum(axis=2)).min(axis=1)
        else:
            dist = np.full(len(Z), np.inf)
        score = np.where((dist > params.distance_threshold) & (np.abs(resid) > params.error_threshold),
                         np.abs(resid), -1.0)
        i = int(np.argmax(score))
        if score[i] < 0:
            break
        width = params.first_width if not np.isfinite(dist[i]) else params.overlap * float(dist[i])
        C = np.vstack([C, Z[i]])
        S = np.append(S, width)
        Psi = _design(Z, C, S)
        th_f = least_squares(Psi, F)
        resid = F - Psi @ th_f
    if not len(S):  # f already within k_e everywhere: one broad rule for g
        C, S = np.zeros((1, 2)), np.array([params.first_width])
        th_f = least_squares(_design(Z, C, S), F)
    th_g = least_squares(_design(Z, C, S), G)
    theta = np.concatenate([th_f, th_g])
    centres = tuple((float(a), float(b)) for a, b in C)
    return centres, tuple(float(v) for v in S), theta


class AFNC:
    """Adaptive fuzzy neural control on a growing TSK network; construct once, then step() purely."""

    name = KIND

    def __init__(self, model: Model, params: AFNCParams, reference: Reference,
                 design: ObserverDesign | None = None) -> None:
        """design: a ready observer design for these settings (a log's, for replay); else solved here."""
        if model.f.n_inputs != 2:
            raise ConfigError(f"controller.{KIND} needs a model with 2 inputs, got {model.f.n_inputs}")
        self.model, self.params, self.reference = model, params, reference
        self.period_s = params.period_s
        self.n = 2
        self.obs = design_for(params, design)
        self.k = self.obs.k
        self.inv_scale = (1.0 / params.input_scale[0], 1.0 / params.input_scale[1])
        self.published = params.form is BaselineForm.PUBLISHED
        self.centres0: tuple[tuple[float, float], ...]
        self.widths0: tuple[float, ...]
        if self.published:   # the first rule is made at the first estimate (initial_state)
            self.centres0, self.widths0 = (), (params.first_width,)
            self.theta0 = np.array([0.0, 0.0, 0.0, params.g0_rough, 0.0, 0.0])
        else:
            self.centres0, self.widths0, self.theta0 = grow_prior(model, params)
        self.filter_a = math.exp(-params.identification_filter_rad_s * params.period_s)
        self.warmup_steps = math.ceil(WARMUP_TIME_CONSTANTS / (params.identification_filter_rad_s
                                                               * params.period_s))

    def adapted_parameters(self) -> int:
        """Consequents of the offline-grown network; rules grown online add 6 each (see rules_of)."""
        return PER_RULE * len(self.widths0)

    @staticmethod
    def rules_of(state: AFNCState) -> int:
        return state.n_rules

    def _z(self, x: tuple[float, ...]) -> tuple[float, float]:
        return (x[0] * self.inv_scale[0], x[1] * self.inv_scale[1])

    def initial_state(self, y0_rad: float) -> AFNCState:
        """x_hat = (y0, 0) as the AFWNC (observer_start ZERO: 0); filters at rest at y0 with the regressor
        at u = 0; the published start's first rule at z(x_hat)."""
        xh = initial_estimate(self.params, y0_rad, 2)
        R = len(self.widths0)
        centres = (self._z(xh),) if self.published else self.centres0
        zeta = _zeta(_phi(self._z(xh), centres, self.widths0), self._z(xh))
        psi = zeta + [0.0] * len(zeta)
        cov = np.asfortranarray(np.diag([self.params.p0_f] * (3 * R) + [self.params.p0_g] * (3 * R)))
        return AFNCState(xh, y0_rad, centres, self.widths0, Frozen(self.theta0), Frozen(cov),
                         y0_rad, y0_rad, Frozen(np.array(psi)), Frozen(np.array(psi)), tuple(psi), 0)

    def step(self, state: AFNCState, y_rad: float, t_s: float) -> tuple[AFNCState, float, Diagnostics]:
        p = self.params
        obs = self.obs
        xh = state.x_hat
        z = self._z(xh)
        centres, widths = state.centres, state.widths
        phi = _phi(z, centres, widths)
        zeta = _zeta(phi, z)
        m = len(zeta)
        th = state.theta.a
        thl = th.tolist()
        tf, tg = thl[:m], thl[m:]
        f_hat = dot(tf, zeta)
        g_raw = dot(tg, zeta)
        status = 0
        g_hat = g_raw
        if g_raw < p.epsilon_g:
            g_hat = p.epsilon_g
            status |= G_FLOOR
        yd = self.reference.derivatives(t_s, 2)
        u_c = obs.certainty_equivalence(yd, xh, f_hat, g_hat)
        s, u_a, u, bits = obs.robust_command(u_c, xh, y_rad, state.y_filter, p.force_limit_n)
        status |= bits
        sat = bool(bits & SATURATED)
        if bits & NUMERICAL:
            diag = Diagnostics(t_s, y_rad, yd, xh, f_hat, g_hat, u_c, u_a, 0.0, s, status,
                               tuple(tf), tuple(tg))
            return state, 0.0, diag

        x_next = obs.next_estimate(xh, f_hat + g_hat * u + u_a, y_rad)

        # state-variable filter H = w^2/(s+w)^2 on y and on the previous regressor
        a = self.filter_a
        b = 1.0 - a
        y_1 = a * state.y_1 + b * y_rad
        y_2 = a * state.y_2 + b * y_1
        psi_1 = a * state.psi_1.a + b * np.array(state.psi_prev)
        psi_2 = a * state.psi_2.a + b * psi_1
        w = p.identification_filter_rad_s
        target = w * w * (y_rad - 2.0 * y_1 + y_2)

        theta, cov = state.theta, state.cov
        eps = 0.0
        learn = state.steps >= self.warmup_steps and (p.adapt_when_saturated or not sat)
        if learn:
            eps = float(target - th @ psi_2)
            P = cov.a
            lam = p.forgetting if float(np.trace(P)) < self._trace0(len(widths)) else 1.0
            K, new_P = _rls_gain_and_covariance(P, psi_2, p.forgetting, lam)
            thl = (th + K * eps).tolist()
            tf, tg = thl[:m], thl[m:]
            # projection g_hat(x_hat) >= epsilon_g, then the norm balls
            tg, proj = project_floor(tg, zeta, p.epsilon_g)
            if proj:
                status |= G_PROJECTED
            tf, hit_f = bounded(tf, p.theta_f_bound)
            tg, hit_g = bounded(tg, p.theta_g_bound)
            if hit_f or hit_g:
                status |= THETA_BOUNDED
            theta, cov = Frozen(np.array(tf + tg), copy=False), Frozen(new_P, copy=False)

        # structure: error and distance criteria
        if learn and p.online_growth and len(widths) < p.max_rules and abs(eps) > p.error_threshold:
            d = math.sqrt(min((z[0] - c1) ** 2 + (z[1] - c2) ** 2 for c1, c2 in centres))
            if d > p.distance_threshold:
                centres = centres + ((z[0], z[1]),)
                widths = widths + (p.overlap * d,)
                # insert the new rule's 3 f and 3 g consequents (zero) and covariance (P0)
                at = [m, m, m, 2 * m, 2 * m, 2 * m]
                theta = Frozen(np.insert(theta.a, at, 0.0), copy=False)
                big = np.insert(np.insert(cov.a, at, 0.0, axis=0), at, 0.0, axis=1)
                new_idx = [m, m + 1, m + 2, 2 * m + 3, 2 * m + 4, 2 * m + 5]
                big[new_idx, new_idx] = [p.p0_f] * 3 + [p.p0_g] * 3
                cov = Frozen(np.asfortranarray(big), copy=False)
                psi_1 = np.insert(psi_1, at, 0.0)
                psi_2 = np.insert(psi_2, at, 0.0)
                phi = _phi(z, centres, widths)
                zeta = _zeta(phi, z)
                thl = theta.a.tolist()
                tf, tg = thl[:m + 3], thl[m + 3:]

        psi_now = zeta + [v * u for v in zeta]
        new = AFNCState(x_next, obs.next_filter(state.y_filter, y_rad), centres, widths, theta, cov,
                        y_1, y_2, Frozen(psi_1, copy=False), Frozen(psi_2, copy=False), tuple(psi_now),
                        state.steps + 1)
        diag = Diagnostics(t_s, y_rad, yd, xh, f_hat, g_hat, u_c, u_a, u, s, status, tuple(tf), tuple(tg))
        return new, u, diag

    def _trace0(self, rules: int) -> float:
        return rules * 3 * (self.params.p0_f + self.params.p0_g)
