"""Hybrid adaptive fuzzy controller (HAFC): the paper's Method 1, its ref. [18].

A hybrid of indirect and direct adaptive fuzzy control (L.-X. Wang, "Adaptive Fuzzy Systems
and Control: Design and Stability Analysis", Prentice Hall 1994; Wang, IEEE TFS 1(2) 1993),
behind the same observer as the AFWNC.  Our copy of the paper has no reference list; its
description of [18] (a direct adaptive fuzzy controller combined with adaptive fuzzy
identification, adapted by both tracking and modelling error) matches Hojati & Gazor,
"Hybrid adaptive fuzzy identification and control of nonlinear systems", IEEE TFS 10(2),
2002.  The structure below is the one the issue prescribes.  Per sample,
from the estimate x_hat (controller/observer.py) and the measured y:

    xi(x)   fuzzy basis functions of a grid of Gaussian sets, Wang's singleton/product/centre-
            average fuzzy system: xi_ij = mu_i(x1) mu_j(x2) / sum_kl mu_k(x1) mu_l(x2),
            mu_i(x1) = exp(-((x1 - c_i) / sigma_1)^2) (centres evenly spaced on the region)
    f_hat = theta_f^T xi(x_hat),  g_hat = theta_g^T xi(x_hat)   (floored at epsilon_g)  indirect models
    u_I   = (-f_hat + y_d^(n) + k^T e_d) / g_hat                                   indirect term (11)
    u_D   = theta_D^T xi(w),  w = x_hat (direct_input = state) or e_d (= tracking_error)   direct term
    u     = alpha u_I + (1 - alpha) u_D                                             the command
    u_a   = s / r,  s = B^T P e_x_hat                                               H-infinity term (12)

Adaptive laws (forward Euler), Lyapunov-based as in Wang's hybrid scheme, with the
identification ("modelling") error driving the indirect models and the tracking error
driving the direct controller (the paper: "uses both tracking error and modelling error"):

    theta_f' =  gamma_f xi s                 (13), the AFWNC's law on this basis
    theta_g' =  gamma_g xi s u, projected so g_hat(x_hat) >= epsilon_g          (14), (24)
    theta_D' =  gamma_d xi(w) B^T P_c e_d     P_c: Lambda^T P_c + P_c Lambda = -Q, Lambda = A - B k^T

(the last from V = e^T P_c e / 2 + (1 - alpha) g / (2 gamma_d) |theta_D - theta_D*|^2 with
e'' = -k^T e + ... + (1 - alpha) g (u* - u_D)).  Each vector is kept in a ball (norm bound).

The H-infinity term u_a acts exactly as in the AFWNC: inside the observer (8), which makes
the robust term of the issue's u = alpha u_I + (1 - alpha) u_D + u_r reach the plant through
x_hat.  The observer, k, P, r, rho, the limiter (on the command; the observer sees the force
sent) and the freeze of adaptation while saturated are the AFWNC's, shared through
controller/observer.py.

The direct fuzzy controller's input w is the state estimate (Wang's u_D(x | theta_D)) or the
estimated tracking error e_d.  u* = (-f + y_d'' + k^T e) / g depends on y_d, so with w = x_hat
the direct term cannot represent tracking and any alpha < 1 costs a lot in Part B; with
w = e_d it carries the dominant k^T e / g and only the f/g part must be learned.

Prior knowledge: the same as the AFWNC's.  theta_f, theta_g start at the least-squares fit
of the grid system to the offline model's f_hat, g_hat (the model file, itself fitted
offline to sampled plant data) on a grid of the operating region; theta_D starts at the
least-squares fit to the regulation ideal control u*(x) = (-f_hat(x) - k^T x) / g_hat(x)
computed from the same model (at x = -e for w = e_d).  No other plant knowledge enters.

Published form (form = "published", Wang 1994 ch. 11 / Wang 1993 combined scheme, derived from
V = e^T P_c e / 2 + alpha |phi_f|^2 / (2 gamma_f) + alpha |phi_g|^2 / (2 gamma_g) + (1 - alpha) g |phi_D|^2 / (2 gamma_d),
e = e_d = x_d - x_hat, with e'' = -k^T e + alpha [(f_hat - f) + (g_hat - g) u_I] + (1 - alpha) g (u* - u_D)):

    u_D      = theta_D^T xi(x_hat)                                   direct part on the state
    theta_f' = -gamma_f alpha xi(x_hat) B^T P_c e                     indirect laws: tracking error,
    theta_g' = -gamma_g alpha xi(x_hat) B^T P_c e u_I                 weighted by alpha
    theta_D' =  gamma_d (1 - alpha) xi(x_hat) B^T P_c e
    start:      theta_f = 0, theta_D = 0, theta_g = g0_rough (g_hat = g0_rough: the basis sums to 1),
                the "from zero" start; no model file enters.

Deviations that remain in the published form: no supervisory term u_s (Wang's bound-based
u_s = I* sgn(e^T P_c b) [...] needs f^U, g_L; the H-infinity term u_a above is the robust part),
and the state comes from the observer (8) shared with the AFWNC, not measured.  The bench form
(the default, kept so that golden and replay runs stay bit-identical) differs further: the direct
part takes e_d (direct_input), the indirect laws are driven by the observer error s and not
weighted by alpha, theta_D' has no (1 - alpha), and all three start from the AFWNC's model file.

Diagnostics: theta_f and theta_g hold the indirect models' vectors; theta_D is in the state.

Tuning (the defaults): the same budget as the AFNC, 16 settings, scored by
J = mean over Part A, Part A with varying m, l and Part B (both x0), with no limit and 50 N,
of (ISE_10s / ISE_10s(AFWNC) + IAE_10s / IAE_10s(AFWNC)) / 2 (AFWNC at its defaults; lower is
better).  Stage 1, alpha in {1, 0.9, 0.7, 0.5} x gamma_d in {2e3, 2e4}: J 0.9979 (alpha = 1),
0.9953 (0.9, 2e3), 1.0035 (0.9, 2e4), 1.033-1.126 (0.7, 0.5).  Stage 2 at alpha 0.9, gamma_d 2e3,
gamma_f in {2e2, 2e3, 2e4} x gamma_g in {0.5, 5, 50}: J 0.9953-1.0103, best the defaults (ties with
gamma_g 0.5).  With direct_input = state any alpha < 1 fails Part B (J 12.8 at alpha 0.9).
Each line re-runs with e.g. `hil compare --controller hafc --scenario part-a --scenario
part-a-varying --scenario part-b --duration 10 --set controller.hafc.alpha=0.7`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from math import exp
from typing import NamedTuple

import numpy as np

from controller.fwn import evaluate
from controller.model_file import Model
from controller.observer import (
    adapt_f_g,
    CommonParams,
    BaselineForm,
    bounded,
    check_common,
    check_positive,
    ObserverDesign,
    design_for,
    dot,
    initial_estimate,
    least_squares,
    tracking_lyapunov,
)
from controller.protocol import G_FLOOR, NUMERICAL, SATURATED, THETA_BOUNDED, Diagnostics
from controller.reference import Reference
from controller.errors import ConfigError


KIND = "hafc"


class DirectInput(Enum):
    STATE = "state"                     # u_D = theta_D^T xi(x_hat)
    TRACKING_ERROR = "tracking_error"   # u_D = theta_D^T xi(x_d - x_hat)


@dataclass(frozen=True, slots=True)
class HAFCParams(CommonParams):
    # the HAFC's own
    alpha: float = 0.9                                   # weight of the indirect term, in [0, 1]
    direct_input: DirectInput = DirectInput.TRACKING_ERROR
    sets_per_input: tuple[int, int] = (7, 7)             # Gaussian sets on x1, x2 (rules = product)
    width_factor: float = 1.0                            # sigma = width_factor * spacing of the centres
    region_x1_rad: tuple[float, float] = (-1.0, 1.0)     # where the centres lie
    region_x2_rad_s: tuple[float, float] = (-10.0, 10.0)
    prior_grid_points: int = 25                          # per axis, for the offline least-squares prior
    gamma_f: float = 2000.0
    gamma_g: float = 5.0
    gamma_d: float = 2000.0
    theta_f_bound: float = 1000.0
    theta_g_bound: float = 100.0
    theta_d_bound: float = 1.0e6
    form: BaselineForm = BaselineForm.BENCH              # PUBLISHED: Wang's laws and start (docstring)
    g0_rough: float = 1.0                                # PUBLISHED: the constant g_hat it starts from

    def __post_init__(self) -> None:
        check_common(self, KIND)
        check_positive(self, KIND, ("g0_rough", "width_factor", "gamma_f", "gamma_g", "gamma_d", "theta_f_bound",
                                    "theta_g_bound", "theta_d_bound"))
        if not (math.isfinite(self.alpha) and 0.0 <= self.alpha <= 1.0):
            raise ConfigError(f"controller.{KIND}.alpha must be in [0, 1], got {self.alpha!r}")
        if len(self.controller_poles) != 2:
            raise ConfigError(f"controller.{KIND}.controller_poles must have 2 entries (x1, x2), "
                              f"got {len(self.controller_poles)}")
        for i, n in enumerate(self.sets_per_input):
            if not 2 <= n <= 25:
                raise ConfigError(f"controller.{KIND}.sets_per_input[{i}] must be in [2, 25], got {n!r}")
        for name in ("region_x1_rad", "region_x2_rad_s"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ConfigError(f"controller.{KIND}.{name} must be [low, high] with low < high, "
                                  f"got {[lo, hi]!r}")
        if not self.prior_grid_points >= 2:
            raise ConfigError(f"controller.{KIND}.prior_grid_points must be >= 2, "
                              f"got {self.prior_grid_points!r}")


class HAFCState(NamedTuple):
    """Immutable per-step state (a NamedTuple, as the AFWNC's: cheap to build every sample)."""

    x_hat: tuple[float, ...]
    theta_f: tuple[float, ...]
    theta_g: tuple[float, ...]
    theta_d: tuple[float, ...]
    y_filter: float


@dataclass(frozen=True)
class FuzzyGrid:
    """Wang's fuzzy basis functions on a product grid of Gaussian sets (pure, plain floats)."""

    centres: tuple[tuple[float, ...], tuple[float, ...]]
    inv_width: tuple[float, float]

    @staticmethod
    def of(params: HAFCParams) -> "FuzzyGrid":
        axes = []
        inv = []
        for (lo, hi), n in zip((params.region_x1_rad, params.region_x2_rad_s), params.sets_per_input):
            c = np.linspace(lo, hi, n)
            axes.append(tuple(float(v) for v in c))
            inv.append(1.0 / (params.width_factor * (hi - lo) / (n - 1)))
        return FuzzyGrid((axes[0], axes[1]), (inv[0], inv[1]))

    @property
    def n_rules(self) -> int:
        return len(self.centres[0]) * len(self.centres[1])

    @staticmethod
    def _normalised(x: float, centres: tuple[float, ...], iw: float) -> list[float]:
        e = [((x - c) * iw) ** 2 for c in centres]
        m = min(e)   # shift the exponents: the largest set is exp(0) = 1, so nothing underflows
        mu = [exp(m - v) for v in e]
        total = sum(mu)
        return [v / total for v in mu]

    def basis(self, x: tuple[float, ...] | list[float]) -> list[float]:
        """xi(x): the product-normalised memberships, x1 sets outer, x2 sets inner."""
        a = self._normalised(x[0], self.centres[0], self.inv_width[0])
        b = self._normalised(x[1], self.centres[1], self.inv_width[1])
        return [u * v for u in a for v in b]

    def basis_batch(self, X: np.ndarray) -> np.ndarray:
        out = []
        for j in range(2):
            c = np.array(self.centres[j])
            e = ((X[:, j:j + 1] - c[None]) * self.inv_width[j]) ** 2
            mu = np.exp(e.min(axis=1, keepdims=True) - e)
            out.append(mu / mu.sum(axis=1, keepdims=True))
        return (out[0][:, :, None] * out[1][:, None, :]).reshape(len(X), -1)


def prior(model: Model, params: HAFCParams, grid: FuzzyGrid, k: tuple[float, ...]) -> tuple[np.ndarray, ...]:
    """theta_f, theta_g, theta_D: least squares on a grid of the region against the offline model."""
    axes = [np.linspace(lo, hi, params.prior_grid_points)
            for lo, hi in (params.region_x1_rad, params.region_x2_rad_s)]
    X = np.array(np.meshgrid(*axes, indexing="ij")).reshape(2, -1).T
    f = evaluate(model.f, X)
    g = np.maximum(evaluate(model.g, X), params.epsilon_g)
    u_star = (-f - X @ np.array(k)) / g
    Xi = grid.basis_batch(X)
    sol = least_squares(Xi, np.column_stack([f, g]))
    # u_D's input: x, or e = -x (regulation, y_d = 0)
    Xd = X if params.direct_input is DirectInput.STATE else -X
    th_d = least_squares(grid.basis_batch(Xd), u_star)
    return sol[:, 0], sol[:, 1], th_d


class HAFC:
    """Hybrid direct/indirect adaptive fuzzy control; construct once, then step() purely."""

    name = KIND

    def __init__(self, model: Model, params: HAFCParams, reference: Reference,
                 design: ObserverDesign | None = None) -> None:
        """design: a ready observer design for these settings (a log's, for replay); else solved here."""
        if model.f.n_inputs != 2:
            raise ConfigError(f"controller.{KIND} needs a model with 2 inputs, got {model.f.n_inputs}")
        self.model, self.params, self.reference = model, params, reference
        self.period_s = params.period_s
        self.n = 2
        self.obs = design_for(params, design)
        self.k = self.obs.k
        self.grid = FuzzyGrid.of(params)
        self.published = params.form is BaselineForm.PUBLISHED
        self.direct_on_state = self.published or params.direct_input is DirectInput.STATE
        Pc = tracking_lyapunov(params.controller_poles, params.q)
        self.bpc = tuple(float(v) for v in Pc[-1, :])   # B^T P_c
        if self.published:
            nr = self.grid.n_rules
            self.theta0 = ((0.0,) * nr, (float(params.g0_rough),) * nr, (0.0,) * nr)
        else:
            tf, tg, td = prior(model, params, self.grid, self.k)
            self.theta0 = (tuple(map(float, tf)), tuple(map(float, tg)), tuple(map(float, td)))

    def adapted_parameters(self) -> int:
        return 3 * self.grid.n_rules

    def initial_state(self, y0_rad: float) -> HAFCState:
        """x_hat starts at (y0, 0): the measured angle, at rest (as the AFWNC; observer_start ZERO: at 0)."""
        tf, tg, td = self.theta0
        return HAFCState(initial_estimate(self.params, y0_rad, 2), tf, tg, td, y0_rad)

    def step(self, state: HAFCState, y_rad: float, t_s: float) -> tuple[HAFCState, float, Diagnostics]:
        p = self.params
        obs = self.obs
        dt = p.period_s
        xh = state.x_hat
        xi = self.grid.basis(xh)
        f_hat = dot(state.theta_f, xi)
        g_hat = dot(state.theta_g, xi)
        status = 0
        if g_hat < p.epsilon_g:
            g_hat = p.epsilon_g
            status |= G_FLOOR
        yd = self.reference.derivatives(t_s, 2)
        u_i = (-f_hat + obs.v_c(yd, xh)) / g_hat
        e_d = (yd[0] - xh[0], yd[1] - xh[1])
        xi_d = xi if self.direct_on_state else self.grid.basis(e_d)
        u_d = dot(state.theta_d, xi_d)
        u_c = p.alpha * u_i + (1.0 - p.alpha) * u_d

        s, u_a, u, bits = obs.robust_command(u_c, xh, y_rad, state.y_filter, p.force_limit_n)
        status |= bits
        sat = bool(bits & SATURATED)
        if bits & NUMERICAL:
            diag = Diagnostics(t_s, y_rad, yd, xh, f_hat, g_hat, u_c, u_a, 0.0, s, status,
                               state.theta_f, state.theta_g)
            return state, 0.0, diag

        x_next = obs.next_estimate(xh, f_hat + g_hat * u + u_a, y_rad)

        tf, tg, td = state.theta_f, state.theta_g, state.theta_d
        if p.adapt_when_saturated or not sat:
            ebp = self.bpc[0] * e_d[0] + self.bpc[1] * e_d[1]             # B^T P_c e_d
            if self.published:   # Wang: -alpha B^T P_c e drives both indirect laws, theta_g's times u_I
                drive, times, cd = -p.alpha * ebp, u_i, dt * p.gamma_d * (1.0 - p.alpha) * ebp
            else:                # bench: the observer error s, times the force sent
                drive, times, cd = s, u, dt * p.gamma_d * ebp
            new_f, new_g, adapt_bits = adapt_f_g(tf, tg, xi, xi, drive, times, dt, p.gamma_f, p.gamma_g,
                                                 p.epsilon_g, p.theta_f_bound, p.theta_g_bound)
            status |= adapt_bits
            new_d, hit_d = bounded([a + cd * b for a, b in zip(td, xi_d)], p.theta_d_bound)
            if hit_d:
                status |= THETA_BOUNDED
            tf, tg, td = tuple(new_f), tuple(new_g), tuple(new_d)

        new = HAFCState(x_next, tf, tg, td, obs.next_filter(state.y_filter, y_rad))
        diag = Diagnostics(t_s, y_rad, yd, xh, f_hat, g_hat, u_c, u_a, u, s, status, tf, tg)
        return new, u, diag
