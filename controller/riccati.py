"""The Riccati-like equation (15) of the paper, solved and checked.

    (A - LC)^T P + P (A - LC) + Q - (2/r - 1/rho^2) P B B^T P = 0          (15)

is a standard CARE with R = 1 / (2/r - 1/rho^2), which needs 2 rho^2 > r.  SciPy can
return an indefinite P with a huge residual and no error when the setting is bad, so
every solution is checked: residual, symmetry, positive eigenvalues.
"""

from __future__ import annotations

import numpy as np

from controller.errors import ConfigError

RESIDUAL_TOL = 1e-8  # relative to max(1, ||Q||)


def companion_gain(poles: tuple[float, ...], name: str = "poles") -> np.ndarray:
    """Coefficients c with s^n + c_1 s^(n-1) + ... + c_n = prod (s - p_i); poles must be real and < 0."""
    for i, p in enumerate(poles):
        if not (np.isfinite(p) and p < 0):
            raise ConfigError(f"{name}[{i}] must be a negative real number, got {p!r}")
    return np.real(np.poly(poles))[1:]


def chain(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A, B, C of eq. (2): a chain of n integrators, input at the last, output the first."""
    A = np.eye(n, k=1)
    B = np.zeros((n, 1))
    B[-1, 0] = 1.0
    C = np.zeros((1, n))
    C[0, 0] = 1.0
    return A, B, C


def solve_riccati(A_LC: np.ndarray, B: np.ndarray, Q: np.ndarray, r: float, rho: float) -> np.ndarray:
    """P of eq. (15), or ConfigError naming the setting that makes it invalid."""
    if not r > 0:
        raise ConfigError(f"r must be > 0, got {r!r}")
    if not rho > 0:
        raise ConfigError(f"rho must be > 0, got {rho!r}")
    if not 2.0 * rho**2 > r:
        raise ConfigError(
            f"rho={rho!r} and r={r!r} give 2*rho^2={2 * rho**2:g} <= r: "
            "the Riccati-like equation (15) needs 2*rho^2 > r"
        )
    eig = np.linalg.eigvals(A_LC)
    if not np.all(eig.real < 0):
        raise ConfigError(f"A - LC must be Hurwitz, its eigenvalues are {eig.tolist()}")
    q_eig = np.linalg.eigvalsh((Q + Q.T) / 2)
    if not np.all(q_eig > 0):
        raise ConfigError(f"q must give a positive definite Q, eigenvalues {q_eig.tolist()}")
    weight = 2.0 / r - 1.0 / rho**2
    import scipy.linalg    # design time only (SciPy takes ~1 s to import in the guest)
    P = scipy.linalg.solve_continuous_are(A_LC, B, Q, np.array([[1.0 / weight]]))
    residual = A_LC.T @ P + P @ A_LC + Q - weight * P @ B @ B.T @ P
    rel = float(np.max(np.abs(residual)) / max(1.0, float(np.max(np.abs(Q)))))
    if not np.isfinite(rel) or rel > RESIDUAL_TOL:
        raise ConfigError(f"Riccati solution rejected: relative residual {rel:.3g} > {RESIDUAL_TOL:g}")
    if np.max(np.abs(P - P.T)) > 1e-9 * max(1.0, float(np.max(np.abs(P)))):
        raise ConfigError("Riccati solution rejected: P is not symmetric")
    p_eig = np.linalg.eigvalsh((P + P.T) / 2)
    if not np.all(p_eig > 0):
        raise ConfigError(f"Riccati solution rejected: P is not positive definite, eigenvalues {p_eig.tolist()}")
    return (P + P.T) / 2


def riccati_residual(A_LC: np.ndarray, B: np.ndarray, Q: np.ndarray, r: float, rho: float,
                     P: np.ndarray) -> float:
    """max |LHS of (15)| for a given P, for tests and reports."""
    weight = 2.0 / r - 1.0 / rho**2
    return float(np.max(np.abs(A_LC.T @ P + P @ A_LC + Q - weight * P @ B @ B.T @ P)))
