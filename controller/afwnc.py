"""Observer-based adaptive fuzzy wavelet network controller with H-infinity tracking (eqs. (8)-(15)).

Per sample t_k (period dt), from the estimate x_hat and the measured y:

    e_d  = x_d - x_hat                                                     tracking error
    u_c  = (-f_hat(x_hat) + y_d^(n) + k^T e_d) / g_hat(x_hat)                 (11)
    s    = B^T P e_x_hat          e_x_hat: the measurable stand-in for x - x_hat (below)
    u_a  = s / r                                                            (12)
    x_hat' = A x_hat + B [f_hat + g_hat u + u_a] + L (y - x1_hat)                (8)
    theta_f' = gamma_f zeta_f(x_hat) s                                      (13)
    theta_g' = gamma_g zeta_g(x_hat) s u, projected so g_hat(x_hat) >= epsilon (14), (24)
    P from the Riccati-like equation (15).

Signs: the paper writes (12)-(14) with e = x_hat - x in places and e_x = x - x_hat in
others; with theta~ = theta - theta* the Lyapunov derivative (18) cancels only with the
signs above, where s > 0 means the plant is ahead of the model.  u_a enters the observer
(as in (8)); the plant sees it through x_hat and the next u_c.

Only y = x1 is measured, so e_x = x - x_hat is not available.  ErrorSignal chooses:
  OUTPUT             e_x_hat = [y - x1_hat, 0, ..., 0]
  OUTPUT_DERIVATIVE  e_x_hat = [y - x1_hat, y_f' - x2_hat, 0, ...], y_f' = derivative of y
                     through the first-order filter w_f / (s + w_f)   (default)

The observer's linear part (A - LC) is discretised exactly (zero-order hold on y and on
the bracket of (8)); adaptation uses forward Euler.  The limiter acts on u_c; the
observer and the adaptation see the force actually sent (anti-windup), and adaptation
freezes while saturated unless adapt_when_saturated.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from controller.fwn import Layout
from controller.model_file import Model
from controller.observer import (
    CommonParams,
    adapt_f_g,
    ErrorSignal,
    check_common,
    check_positive,
    ObserverDesign,
    design_for,
    dot,
    initial_estimate,
)
from controller.protocol import G_FLOOR, NUMERICAL, SATURATED, Diagnostics
from controller.reference import Reference
from controller.errors import ConfigError

__all__ = ["AFWNC", "AFWNCParams", "AFWNCState", "ErrorSignal"]


@dataclass(frozen=True, slots=True)
class AFWNCParams(CommonParams):
    gamma_f: float = 20.0
    gamma_g: float = 2.0
    theta_f_bound: float = 100.0       # Euclidean norm bound of theta_f (projection)
    theta_g_bound: float = 100.0

    def __post_init__(self) -> None:
        check_common(self, "afwnc")
        check_positive(self, "afwnc", ("gamma_f", "gamma_g", "theta_f_bound", "theta_g_bound"))


class AFWNCState(NamedTuple):
    """Immutable per-step state (a NamedTuple: built 1000 times a second, cheaper than a dataclass)."""

    x_hat: tuple[float, ...]
    theta_f: tuple[float, ...]
    theta_g: tuple[float, ...]
    y_filter: float          # state of the derivative filter (a low-passed y)


class AFWNC:
    """The paper's controller; construct once (solves (15)), then step() purely."""

    name = "afwnc"

    def __init__(self, model: Model, params: AFWNCParams, reference: Reference,
                 design: ObserverDesign | None = None) -> None:
        """design: a ready observer design for these settings (a log's, for replay); else solved here."""
        n = model.f.n_inputs
        if len(params.controller_poles) != n:
            raise ConfigError(f"controller_poles must have {n} entries for this model, "
                              f"got {len(params.controller_poles)}")
        self.model, self.params, self.reference = model, params, reference
        self.period_s = params.period_s
        self.n = n
        self.layout = Layout.of(model.f, model.g)
        self.nf = model.f.n_rules
        # the observer, gains and P shared with the baselines (controller/observer.py): (8), (11), (15)
        self.obs = obs = design_for(params, design)
        self.k = obs.k                      # k^T e = k_1 e_1 + ... + k_n e_n
        self.L = np.array(obs.L)[:, None]
        self.P = np.array(obs.P)
        self.bp = obs.bp                    # B^T P
        self.phi, self.gamma_v, self.gamma_y = obs.phi, obs.gamma_v, obs.gamma_y
        self.filter_a = obs.filter_a

    def adapted_parameters(self) -> int:
        return self.model.f.n_rules + self.model.g.n_rules

    def initial_state(self, y0_rad: float) -> AFWNCState:
        """x_hat starts at (y0, 0, ...): the measured angle, at rest (observer_start ZERO: at 0)."""
        return AFWNCState(
            x_hat=initial_estimate(self.params, y0_rad, self.n),
            theta_f=tuple(map(float, self.model.f.theta0())), theta_g=tuple(map(float, self.model.g.theta0())),
            y_filter=y0_rad)

    def step(self, state: AFWNCState, y_rad: float, t_s: float) -> tuple[AFWNCState, float, Diagnostics]:
        p = self.params
        obs = self.obs
        dt = p.period_s
        xh = state.x_hat
        zeta = self.layout.basis(xh)
        zf, zg = zeta[:self.nf], zeta[self.nf:]
        f_hat = dot(state.theta_f, zf)
        g_hat = dot(state.theta_g, zg)
        status = 0
        if g_hat < p.epsilon_g:
            g_hat = p.epsilon_g
            status |= G_FLOOR
        yd = self.reference.derivatives(t_s, self.n)
        u_c = obs.certainty_equivalence(yd, xh, f_hat, g_hat)            # (11)
        s, u_a, u, bits = obs.robust_command(u_c, xh, y_rad, state.y_filter, p.force_limit_n)  # (12)
        status |= bits
        if bits & NUMERICAL:
            diag = Diagnostics(t_s, y_rad, yd, xh, f_hat, g_hat, u_c, u_a, 0.0, s, status,
                               state.theta_f, state.theta_g)
            return state, 0.0, diag

        x_next = obs.next_estimate(xh, f_hat + g_hat * u + u_a, y_rad)   # (8)

        # adaptation (13)-(14) with the projection (24) and norm bounds
        theta_f, theta_g = state.theta_f, state.theta_g
        if p.adapt_when_saturated or not bits & SATURATED:
            tf, tg, adapt_bits = adapt_f_g(theta_f, theta_g, zf, zg, s, u, dt, p.gamma_f, p.gamma_g,
                                           p.epsilon_g, p.theta_f_bound, p.theta_g_bound)
            status |= adapt_bits
            theta_f, theta_g = tuple(tf), tuple(tg)

        new = AFWNCState(x_next, theta_f, theta_g, obs.next_filter(state.y_filter, y_rad))
        diag = Diagnostics(t_s, y_rad, yd, xh, f_hat, g_hat, u_c, u_a, u, s, status, theta_f, theta_g)
        return new, u, diag
