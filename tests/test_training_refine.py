"""Rules from the OLS selection, and their EKF (nonlinear) + RLS (weights) refinement (issue 5)."""

from __future__ import annotations

import numpy as np
import pytest

from controller.fwn import SHAPE_MAX, Layout
from offline_training.lattice import Lattice
from offline_training.ols import StopRule, forward_ols
from offline_training.refine import (
    SHAPE_MIN,
    RefineOptions,
    evaluate,
    from_ols,
    predict,
    refine,
    rls_pass,
    rms,
)

pytestmark = pytest.mark.slow   # EKF/RLS refinement on a trained lattice

SCALE = (1.0, 10.0)


def true_fg(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A known smooth plant-like pair (not in the model class): f ~ a pendulum, g > 0."""
    x1, x2 = x[:, 0], x[:, 1]
    f = 15.0 * np.sin(x1) - 0.03 * x2 ** 2 * np.sin(2 * x1) + 0.5 * np.tanh(x2 / 4)
    g = 1.4 * np.cos(x1) / (1.0 + 0.1 * np.cos(x1) ** 2) + 0.02 * np.sin(x2 / 3)
    return f, g


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(4)
    x = rng.uniform([-1.0, -10.0], [1.0, 10.0], size=(4000, 2))
    u = rng.normal(0.0, 60.0, size=4000)
    f, g = true_fg(x)
    y = f + g * u
    tr, va = slice(0, 3000), slice(3000, None)
    lat = Lattice.build(x[tr], u[tr], SCALE)
    ols = forward_ols(lat, y[tr], StopRule(max_terms=14, criterion="none"))
    pair = from_ols(lat, ols.selected, ols.weights, x[tr])
    return dict(x=x, u=u, y=y, tr=tr, va=va, lat=lat, ols=ols, pair=pair)


def test_rules_group_the_selected_wavelets_by_dilation(problem):
    lat, ols, pair = problem["lat"], problem["ols"], problem["pair"]
    for which, net in (("f", pair.f), ("g", pair.g)):
        picked = [lat.describe(int(j)) for j in ols.selected if lat.describe(int(j))[0] == which]
        assert sorted(net.dilations.tolist()) == sorted({M for _, M, _ in picked})
        assert sum(len(w) for w in net.weights) == len(picked)
        for M, T in zip(net.dilations, net.trans):
            assert sorted(map(tuple, T.astype(int).tolist())) == sorted(t for _, m, t in picked if m == M)


def test_the_initial_fwn_equals_the_ols_model(problem):
    x, u, tr = problem["x"], problem["u"], problem["tr"]
    lat, ols, pair = problem["lat"], problem["ols"], problem["pair"]
    y_ols = lat.columns(ols.selected) @ ols.weights
    assert np.allclose(predict(pair, x[tr], u[tr]), y_ols, rtol=1e-10, atol=1e-9)


def test_training_evaluation_equals_the_controllers_fwn(problem):
    pair, x = problem["pair"], problem["x"][:200]
    f, g = evaluate(pair, x)
    layout = Layout.of(pair.f.to_fwn(SCALE), pair.g.to_fwn(SCALE))
    Z = layout.basis_batch(x)
    nf = pair.f.n_rules
    assert np.allclose(Z[:, :nf].sum(axis=1), f, rtol=1e-12, atol=1e-12)
    assert np.allclose(Z[:, nf:].sum(axis=1), g, rtol=1e-12, atol=1e-12)
    z0 = layout.basis(x[0].tolist())
    assert np.allclose(sum(z0[:nf]), f[0]) and np.allclose(sum(z0[nf:]), g[0])


def test_jacobians_match_finite_differences(problem):
    pair = problem["pair"].copy()
    pair.f.shape[:] = 1.7      # away from the clip bounds, and not exactly 2
    pair.g.centre[0] += 0.1
    x, u = problem["x"][:60], problem["u"][:60]
    f0, g0, H, Hw = evaluate(pair, x, u, want_jac=True)
    p0 = pair.nonlinear()
    for k in range(len(p0)):
        trial = pair.copy()
        p = p0.copy()
        h = 1e-6 * max(1.0, abs(p[k]))
        p[k] += h
        trial.set_nonlinear(p)
        num = (predict(trial, x, u) - (f0 + g0 * u)) / h
        assert np.allclose(num, H[:, k], rtol=1e-3, atol=1e-5 * (1 + np.max(np.abs(H[:, k])))), k
    w0 = pair.linear()
    assert np.allclose(Hw @ w0, f0 + g0 * u, rtol=1e-10, atol=1e-9)  # linear in the weights


def test_rls_one_pass_is_least_squares():
    rng = np.random.default_rng(0)
    Phi = rng.normal(size=(2000, 12))
    y = Phi @ rng.normal(size=12) + 0.1 * rng.normal(size=2000)
    w = rls_pass(np.zeros(12), Phi, y, batch=97)
    assert np.allclose(w, np.linalg.lstsq(Phi, y, rcond=None)[0], rtol=1e-6, atol=1e-8)


def test_ekf_rls_reduce_the_validation_error_monotonically(problem):
    x, u, y, tr, va = (problem[k] for k in ("x", "u", "y", "tr", "va"))
    out = refine(problem["pair"], (x[tr], u[tr], y[tr]), (x[va], u[va], y[va]),
                 RefineOptions(max_epochs=6, batch=200, seed=1))
    kept = [e.valid_rms for e in out.history if e.accepted]
    assert len(kept) >= 3
    assert all(b < a for a, b in zip(kept, kept[1:]))              # strictly down, epoch by epoch
    assert kept[-1] < 0.6 * kept[0]                                 # and by a real margin
    assert rms(y[va] - predict(out.pair, x[va], u[va])) == pytest.approx(kept[-1])
    f, g = evaluate(out.pair, x[va])
    ft, gt = true_fg(x[va])
    f0, g0 = evaluate(problem["pair"], x[va])
    assert rms(f - ft) < rms(f0 - ft) and rms(g - gt) < rms(g0 - gt)
    for net in (out.pair.f, out.pair.g):
        assert np.all(net.shape >= SHAPE_MIN) and np.all(net.shape <= SHAPE_MAX)
    assert out.converged


def test_shapes_stay_in_bounds_under_large_steps(problem):
    x, u, y, tr, va = (problem[k] for k in ("x", "u", "y", "tr", "va"))
    start = problem["pair"].copy()
    start.f.shape[:] = 4.95
    start.g.shape[:] = 0.2
    out = refine(start, (x[tr], u[tr], y[tr]), (x[va], u[va], y[va]),
                 RefineOptions(max_epochs=3, batch=100, prior_std=(0.5, 0.5, 3.0, 0.5), patience=5))
    for e in out.history:
        assert np.isfinite(e.valid_rms)
    for net in (out.pair.f, out.pair.g):
        assert np.all((0 < net.shape) & (net.shape <= 5.0))
    out.pair.f.to_fwn(SCALE)    # the model file's own checks accept it
    out.pair.g.to_fwn(SCALE)
