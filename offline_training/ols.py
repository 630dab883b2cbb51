"""Forward orthogonal least squares with the error reduction ratio (Chen, Cowan & Grant 1991).

For candidates p_j (columns of P) and target y, step k picks the candidate whose part
orthogonal to the already selected q_1..q_(k-1) explains most of y:

    w_j   = p_j - sum_i (q_i^T p_j) q_i                 (q_i orthonormal)
    ERR_j = (w_j^T y)^2 / (w_j^T w_j  y^T y) = (p_j^T r)^2 / (d_j y^T y)
    d_j   = ||p_j||^2 - sum_i (q_i^T p_j)^2,   r = y - sum_i (q_i^T y) q_i

so a step needs only P^T q_k (one Lattice.project), never an orthogonalised copy of P:
d_j -= (q_k^T p_j)^2 and p_j^T r -= (q_k^T r)(q_k^T p_j).  The winner's w is formed
explicitly and orthogonalised twice against Q (classical Gram-Schmidt twice is as stable as
modified Gram-Schmidt); if its exact ||w||^2 differs from the running d_j by more than 1e-6
(relative), d_j and p_j^T r are replaced by the exact values and the choice is made again,
so the running updates can never pick a term on rounding error.  A candidate whose
orthogonal part is below collinear_tol of its norm (d_j <= collinear_tol ||p_j||^2, default
1e-11: the running d_j is good to about k eps ||p_j||^2) can no longer be chosen.  The ERRs
of the chosen terms are (q_k^T y)^2 / y^T y, so they sum to at most 1.

Stopping (StopRule): after at most max_terms; when 1 - sum ERR <= err_tol; when the best
remaining ERR < min_err; or by an information criterion (aic, bic) on the residual
variance, stopping `patience` terms past its minimum and keeping the minimum.
Weights: least squares on the chosen columns (the same numbers as back-substitution).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from controller.errors import ConfigError


class Candidates(Protocol):
    @property
    def n_candidates(self) -> int: ...

    @property
    def n_samples(self) -> int: ...

    def project(self, V: np.ndarray) -> np.ndarray: ...

    def norms2(self) -> np.ndarray: ...

    def column(self, j: int) -> np.ndarray: ...

    def columns(self, idx: np.ndarray) -> np.ndarray: ...


CRITERIA = ("none", "aic", "bic")
VERIFY_TOL = 1e-6   # relative drift of the running d_j above which the winner is recomputed exactly


@dataclass(frozen=True)
class StopRule:
    max_terms: int = 60
    err_tol: float | None = None          # stop when 1 - sum(ERR) <= err_tol
    min_err: float | None = None          # stop when the best candidate's ERR < min_err
    criterion: str = "bic"                # "none", "aic" or "bic"
    patience: int = 5                     # terms past the criterion's minimum before stopping

    def __post_init__(self) -> None:
        if not (isinstance(self.max_terms, int) and self.max_terms >= 1):
            raise ConfigError(f"max_terms must be an integer >= 1, got {self.max_terms!r}")
        if self.err_tol is not None and not 0 <= self.err_tol < 1:
            raise ConfigError(f"err_tol must be in [0, 1), got {self.err_tol!r}")
        if self.min_err is not None and not 0 <= self.min_err < 1:
            raise ConfigError(f"min_err must be in [0, 1), got {self.min_err!r}")
        if self.criterion not in CRITERIA:
            raise ConfigError(f"criterion must be one of {', '.join(CRITERIA)}, got {self.criterion!r}")
        if self.patience < 1:
            raise ConfigError(f"patience must be >= 1, got {self.patience!r}")


@dataclass(frozen=True)
class OLSResult:
    selected: np.ndarray        # candidate indices, in order of selection
    err: np.ndarray             # ERR of each selected term
    weights: np.ndarray         # least-squares coefficients of the selected columns
    criterion: np.ndarray       # the information criterion after each term (nan if none)
    stopped_by: str
    steps: int                  # terms examined (>= len(selected) with an information criterion)
    excluded_collinear: int     # candidates retired as collinear with the selection

    @property
    def err_sum(self) -> float:
        return float(self.err.sum())


def information(criterion: str, n: int, k: int, rss: float) -> float:
    var = max(rss / n, 1e-300)
    if criterion == "aic":
        return n * math.log(var) + 2 * k
    if criterion == "bic":
        return n * math.log(var) + k * math.log(n)
    return float("nan")


def forward_ols(cands: Candidates, y: np.ndarray, stop: StopRule = StopRule(), collinear_tol: float = 1e-11,
                progress: Callable[[int, float], None] | None = None) -> OLSResult:
    """Select terms of y = P w by forward OLS with ERR; see the module docstring."""
    y = np.asarray(y, float)
    N = cands.n_samples
    m = cands.n_candidates
    yy = float(y @ y)
    if yy <= 0 or not math.isfinite(yy):
        raise ConfigError("forward OLS: the target is zero or not finite")
    norms2 = cands.norms2()
    alive = norms2 > 1e-24 * max(float(norms2.max(initial=0.0)), 1e-300)
    d = norms2.copy()
    g = cands.project(y)[0]                       # p_j^T r with r = y
    r = y.copy()
    kmax = min(stop.max_terms, m, N)
    Q = np.empty((N, kmax))
    selected: list[int] = []
    errs: list[float] = []
    crit: list[float] = []
    stopped_by = "max_terms"
    best_k, best_c = 0, math.inf
    retired = 0
    rss = yy
    tries = 0
    while len(selected) < kmax and tries < kmax + 1000:
        tries += 1
        k = len(selected)
        ok = alive & (d > collinear_tol * norms2)
        retired = int((alive & ~ok).sum())
        if not ok.any():
            stopped_by = "no candidates left (the rest are collinear with the selection)"
            break
        score = np.where(ok, g * g / np.where(ok, d, 1.0), -1.0)
        j = int(np.argmax(score))
        if stop.min_err is not None and score[j] / yy < stop.min_err:
            stopped_by = f"min_err {stop.min_err:g}"
            break
        w = cands.column(j).astype(float, copy=True)
        for _ in range(2):
            if k:
                w -= Q[:, :k] @ (Q[:, :k].T @ w)
        ww = float(w @ w)
        if abs(ww - d[j]) > VERIFY_TOL * ww:
            # the running d_j, g_j drifted (a nearly collinear winner): use the exact values, pick again
            d[j], g[j] = ww, float(w @ y)
            if ww <= collinear_tol * norms2[j]:
                alive[j] = False
            continue
        nw = math.sqrt(ww)
        q = w / nw
        Q[:, k] = q
        qy = float(q @ y)
        errs.append(qy * qy / yy)
        selected.append(j)
        alive[j] = False
        qr = float(q @ r)
        r -= qr * q
        rss = float(r @ r)
        c_q = cands.project(q)[0]                 # q^T p_j for every candidate
        d -= c_q * c_q
        g -= qr * c_q                             # p_j^T r for the new residual
        c = information(stop.criterion, N, len(selected), rss)
        crit.append(c)
        if progress is not None:
            progress(len(selected), 1.0 - rss / yy)
        if stop.criterion != "none":
            if c < best_c:
                best_c, best_k = c, len(selected)
            elif len(selected) - best_k >= stop.patience:
                stopped_by = f"{stop.criterion} minimum at {best_k} terms"
                break
        if stop.err_tol is not None and 1.0 - sum(errs) <= stop.err_tol:
            stopped_by = f"err_tol {stop.err_tol:g}"
            break
    steps = len(selected)
    if stop.criterion != "none" and stopped_by.startswith(stop.criterion):
        selected, errs = selected[:best_k], errs[:best_k]
    sel = np.array(selected, dtype=int)
    weights = np.linalg.lstsq(cands.columns(sel), y, rcond=None)[0] if len(sel) else np.empty(0)
    return OLSResult(sel, np.array(errs), weights, np.array(crit), stopped_by, steps, retired)
