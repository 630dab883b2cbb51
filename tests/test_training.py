"""Candidate lattice and forward OLS with ERR (offline_training, issue 5)."""

from __future__ import annotations

import numpy as np
import pytest

from hil.errors import ConfigError
from offline_training.lattice import DenseCandidates, Lattice, psi
from offline_training.ols import StopRule, forward_ols


def wavelet(x: np.ndarray, scale: tuple[float, ...], M: int, t: tuple[int, ...]) -> np.ndarray:
    xn = x / np.asarray(scale)
    return 2.0 ** (x.shape[1] * M / 2) * np.prod(psi(2.0 ** M * xn - np.asarray(t)), axis=1)


@pytest.fixture(scope="module")
def samples():
    rng = np.random.default_rng(11)
    x = rng.uniform([-1.0, -10.0], [1.0, 10.0], size=(3000, 2))
    u = rng.normal(0.0, 50.0, size=3000)
    return x, u


# ---------------------------------------------------------------- lattice

@pytest.mark.parametrize("kw", [dict(core=None, min_samples=0.0), {}])
def test_structured_products_equal_the_dense_matrix(samples, kw):
    x, u = samples
    x, u = x[:400], u[:400]
    lat = Lattice.build(x, u, (1.0, 10.0), dilations=(-2, 0, 1, 3), **kw)
    P = lat.matrix()
    assert P.shape == (400, lat.n_candidates)
    V = np.random.default_rng(1).normal(size=(400, 3))
    assert np.allclose(lat.project(V), (P.T @ V).T, rtol=1e-12, atol=1e-9)
    assert np.allclose(lat.norms2(), (P * P).sum(axis=0), rtol=1e-12)
    for j in (0, 7, lat.n_candidates // 2, lat.n_candidates - 1):
        assert np.array_equal(lat.column(j), P[:, j])
        net, M, t = lat.describe(j)
        expect = wavelet(x, (1.0, 10.0), M, t) * (u if net == "g" else 1.0)
        assert np.allclose(lat.column(j), expect, rtol=1e-12, atol=1e-140)
    assert lat.describe(0)[0] == "f" and lat.describe(lat.n_candidates - 1)[0] == "g"


def test_pruning_keeps_exactly_the_wavelets_whose_support_holds_data():
    rng = np.random.default_rng(2)
    x = np.column_stack([rng.uniform(-0.3, 0.9, 300), rng.uniform(-2.0, 6.0, 300)])
    scale = (1.0, 10.0)
    xn = x / np.asarray(scale)
    lat = Lattice.build(x, np.ones(300), scale, dilations=(-1, 2, 4), support=5.0, core=None, min_samples=0.0)
    for b in lat.blocks:
        a = 2.0 ** b.dilation
        kept = {b.translation(i) for i in range(b.size)}
        for t1 in range(int(b.trans[0][0]) - 3, int(b.trans[0][-1]) + 4):
            for t2 in range(int(b.trans[1][0]) - 3, int(b.trans[1][-1]) + 4):
                holds = bool(np.any(np.max(np.abs(a * xn - [t1, t2]), axis=1) <= 5.0))
                assert ((t1, t2) in kept) == holds, (b.dilation, t1, t2)


def test_core_and_sample_rules_only_remove(samples):
    x, u = samples
    full = Lattice.build(x, u, (1.0, 10.0), core=None, min_samples=0.0)
    core = Lattice.build(x, u, (1.0, 10.0), core=2.0, min_samples=0.0)
    both = Lattice.build(x, u, (1.0, 10.0))
    assert both.n_candidates <= core.n_candidates < full.n_candidates
    names = {full.describe(j) for j in range(full.n_candidates)}
    assert {both.describe(j) for j in range(both.n_candidates)} <= names


@pytest.mark.parametrize("n", [1, 3])
def test_lattice_works_for_other_input_counts(n):
    rng = np.random.default_rng(n)
    x = rng.uniform(-1, 1, size=(200, n))
    u = rng.normal(size=200)
    lat = Lattice.build(x, u, (1.0,) * n, dilations=(-1, 0, 1), core=None, min_samples=0.0)
    P = lat.matrix()
    v = rng.normal(size=200)
    assert np.allclose(lat.project(v)[0], P.T @ v)
    net, M, t = lat.describe(lat.n_candidates - 1)
    assert net == "g" and len(t) == n
    assert np.allclose(lat.column(lat.n_candidates - 1), wavelet(x, (1.0,) * n, M, t) * u)


# ---------------------------------------------------------------- OLS

def test_ols_recovers_exactly_the_known_terms_of_a_dense_problem():
    rng = np.random.default_rng(5)
    P = rng.normal(size=(500, 60))
    truth = {3: 2.0, 17: -1.0, 29: 0.5, 44: 0.25}
    y = sum(w * P[:, j] for j, w in truth.items())
    res = forward_ols(DenseCandidates(P), y, StopRule(max_terms=20, err_tol=1e-12, criterion="none"))
    assert set(res.selected.tolist()) == set(truth)
    assert res.stopped_by.startswith("err_tol")
    assert dict(zip(res.selected.tolist(), res.weights)) == pytest.approx(truth, rel=1e-9)
    assert res.err_sum == pytest.approx(1.0, abs=1e-12)


@pytest.mark.slow
def test_ols_recovers_exactly_the_known_wavelets_of_f_and_g(samples):
    x, u = samples
    scale = (1.0, 10.0)
    terms = {("f", 2, (-2, -1)): 3.0, ("f", 1, (1, -1)): -2.0, ("f", 2, (0, 2)): 1.5,
             ("g", 0, (0, 0)): 0.8, ("g", 2, (-2, 1)): -0.3}
    y = sum(w * wavelet(x, scale, M, t) * (u if net == "g" else 1.0) for (net, M, t), w in terms.items())
    lat = Lattice.build(x, u, scale)
    res = forward_ols(lat, y, StopRule(max_terms=30, err_tol=1e-12, criterion="none"))
    found = {lat.describe(int(j)): w for j, w in zip(res.selected, res.weights)}
    assert set(found) == set(terms)
    assert found == pytest.approx(terms, rel=1e-8)


def test_err_values_lie_in_0_1_and_sum_to_the_explained_fraction():
    rng = np.random.default_rng(7)
    P = rng.normal(size=(300, 40))
    y = P[:, :5] @ rng.normal(size=5) + rng.normal(size=300)
    res = forward_ols(DenseCandidates(P), y, StopRule(max_terms=40, criterion="none"))
    assert len(res.selected) == 40
    assert np.all(res.err >= 0) and np.all(res.err <= 1)
    assert res.err_sum <= 1.0 + 1e-12
    r = y - P @ np.linalg.lstsq(P, y, rcond=None)[0]
    assert res.err_sum == pytest.approx(1.0 - (r @ r) / (y @ y), abs=1e-10)
    assert np.all(np.diff(res.err[:5]) <= 1e-12)  # greedy: the strongest terms come first


def test_orthogonalisation_is_stable_on_near_collinear_candidates():
    rng = np.random.default_rng(9)
    base = rng.normal(size=(400, 10))
    twins = [base[:, 0] * (1 + 1e-13), base[:, 0] + 1e-9 * rng.normal(size=400), base[:, 1] - 1e-10 * base[:, 2],
             np.zeros(400), base[:, 3].copy()]
    P = np.column_stack([base, *twins])
    y = base[:, 0] + 0.5 * base[:, 1] + 1e-3 * rng.normal(size=400)
    res = forward_ols(DenseCandidates(P), y, StopRule(max_terms=15, criterion="none"))
    assert np.all(np.isfinite(res.err)) and np.all(np.isfinite(res.weights))
    assert res.err_sum <= 1.0 + 1e-12
    chosen = set(res.selected.tolist())
    assert len(chosen & {0, 10, 11}) == 1 and len(chosen & {1, 12}) == 1 and 13 not in chosen
    assert res.excluded_collinear >= 2
    # the reported ERR sum agrees with an independent least-squares fit on the chosen columns
    Ps = P[:, res.selected]
    r = y - Ps @ np.linalg.lstsq(Ps, y, rcond=None)[0]
    assert res.err_sum == pytest.approx(1.0 - (r @ r) / (y @ y), abs=1e-9)
    Q, _ = np.linalg.qr(Ps)
    assert np.allclose(Q.T @ Q, np.eye(len(res.selected)), atol=1e-10)


def test_stop_rules():
    rng = np.random.default_rng(3)
    P = rng.normal(size=(400, 50))
    y = P[:, :8] @ (2.0 ** -np.arange(8)) + 0.01 * rng.normal(size=400)
    cands = DenseCandidates(P)
    assert len(forward_ols(cands, y, StopRule(max_terms=3, criterion="none")).selected) == 3
    tol = forward_ols(cands, y, StopRule(max_terms=50, err_tol=1e-3, criterion="none"))
    assert tol.stopped_by.startswith("err_tol") and 1 - tol.err_sum <= 1e-3
    bic = forward_ols(cands, y, StopRule(max_terms=50, criterion="bic", patience=5))
    assert bic.stopped_by.startswith("bic") and 7 <= len(bic.selected) <= 12
    assert set(range(7)) <= set(bic.selected.tolist())
    low = forward_ols(cands, y, StopRule(max_terms=50, min_err=1e-3, criterion="none"))
    assert low.stopped_by.startswith("min_err") and np.all(low.err >= 1e-3)


@pytest.mark.parametrize("kw, message", [
    (dict(max_terms=0), "max_terms"), (dict(err_tol=1.5), "err_tol"),
    (dict(criterion="hqc"), "criterion"), (dict(patience=0), "patience")])
def test_bad_stop_rules_are_named(kw, message):
    with pytest.raises(ConfigError, match=message):
        StopRule(**kw)


def test_zero_target_is_refused():
    with pytest.raises(ConfigError, match="target is zero"):
        forward_ols(DenseCandidates(np.ones((10, 2))), np.zeros(10))
