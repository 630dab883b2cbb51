"""Performance indices of a run (ISE, IAE over a horizon, settling time, overshoot, max |u|) and its
status (stable, numerical, diverged, saturated: run_status)."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

SETTLING_BAND_RAD = 0.01


@dataclass(frozen=True, slots=True)
class CaseMetrics:
    ise_10s: float | None      # None when the run is shorter than the horizon
    iae_10s: float | None
    ise_20s: float | None
    iae_20s: float | None
    max_abs_u: float
    settling_time_s: float | None   # None: never settles inside the band
    overshoot_rad: float


def integral(e: np.ndarray, dt: float, horizon_s: float, square: bool) -> float | None:
    """Rectangle rule over the first horizon_s of samples taken every dt (None if too short)."""
    n = round(horizon_s / dt)
    if len(e) < n:
        return None
    seg = e[:n]
    return float(np.sum(seg * seg if square else np.abs(seg)) * dt)


def settling_time(t: np.ndarray, e: np.ndarray, band: float = SETTLING_BAND_RAD) -> float | None:
    """First time after which |e| stays within band to the end of the run."""
    outside = np.flatnonzero(np.abs(e) > band)
    if len(outside) == 0:
        return 0.0
    last = outside[-1]
    return None if last + 1 >= len(t) else float(t[last + 1])


def overshoot(e: np.ndarray) -> float:
    """Largest excursion past zero, against the sign of the initial error (rad)."""
    if e[0] == 0:
        return float(np.max(np.abs(e)))
    return float(max(0.0, np.max(-np.sign(e[0]) * e)))


def case_metrics(t: np.ndarray, e: np.ndarray, u: np.ndarray, dt: float) -> CaseMetrics:
    return CaseMetrics(
        ise_10s=integral(e, dt, 10.0, True), iae_10s=integral(e, dt, 10.0, False),
        ise_20s=integral(e, dt, 20.0, True), iae_20s=integral(e, dt, 20.0, False),
        max_abs_u=float(np.max(np.abs(u))), settling_time_s=settling_time(t, e),
        overshoot_rad=overshoot(e))


class RunStatus(enum.Enum):
    """How a run ended, most severe first in ``run_status``'s order of checks."""

    STABLE = "stable"            # finite, bounded, never clamped at the codec's range
    NUMERICAL = "numerical"      # a non-finite value, or the controller flagged numerical trouble
    DIVERGED = "diverged"        # the error at the end is far larger than at the start
    SATURATED = "saturated"      # a command beyond the range the link carries was clamped there

    @property
    def ok(self) -> bool:
        return self is RunStatus.STABLE


# diverged: max |e| over the last DIVERGED_TAIL of the run > DIVERGED_FACTOR * max(|e(0)|, DIVERGED_FLOOR_RAD)
DIVERGED_TAIL = 0.1
DIVERGED_FACTOR = 2.0
DIVERGED_FLOOR_RAD = 0.1
_NUMERICAL_BIT = 16            # controller.protocol.Status.NUMERICAL (hil.metrics stays numpy-only)


@dataclass(frozen=True, slots=True)
class RunVerdict:
    status: RunStatus
    detail: str                  # one line: why (empty when stable)


def run_status(e: np.ndarray, u_n: np.ndarray, status: np.ndarray | None = None,
               u_range_n: tuple[float, float] | None = None) -> RunVerdict:
    """The status of one run from its arrays: tracking error e = x1 - y_d [rad], the command the
    controller computed u_n [N] (before the link), the per-cycle Status words (or None), and
    the force range the link carries (default: the COMMAND frame's, hil.protocol.codec.FORCE_RANGE_N;
    a runner passes the narrower actuator limit).
    Checks in order: numerical, diverged, saturated; the first that holds is the status."""
    e = np.asarray(e, dtype=float)
    u_n = np.asarray(u_n, dtype=float)
    if len(e) == 0:
        raise ValueError("run_status: the run has no samples")
    if u_range_n is None:
        from hil.protocol.codec import FORCE_RANGE_N
        u_range_n = FORCE_RANGE_N
    bad = ~np.isfinite(e) | ~np.isfinite(u_n)
    if bad.any():
        k = int(np.argmax(bad))
        return RunVerdict(RunStatus.NUMERICAL, f"non-finite error or command at sample {k}")
    if status is not None:
        flagged = (np.asarray(status, dtype=np.int64) & _NUMERICAL_BIT) != 0
        if flagged.any():
            return RunVerdict(RunStatus.NUMERICAL, f"the controller flagged numerical trouble in "
                              f"{int(flagged.sum())} cycles, first at sample {int(np.argmax(flagged))}")
    tail = np.abs(e[-max(1, round(DIVERGED_TAIL * len(e))):])
    bound = DIVERGED_FACTOR * max(abs(float(e[0])), DIVERGED_FLOOR_RAD)
    if tail.max() > bound:
        return RunVerdict(RunStatus.DIVERGED, f"|e| reaches {tail.max():.4g} rad in the last "
                          f"{DIVERGED_TAIL:.0%} of the run (bound {bound:.4g} rad)")
    clamped = (u_n < u_range_n[0]) | (u_n > u_range_n[1])
    if clamped.any():
        return RunVerdict(RunStatus.SATURATED, f"{int(clamped.sum())} commands clamped at the link's range "
                          f"[{u_range_n[0]:g}, {u_range_n[1]:g}] N, first at sample {int(np.argmax(clamped))}")
    return RunVerdict(RunStatus.STABLE, "")
