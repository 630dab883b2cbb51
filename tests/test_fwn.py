"""The fuzzy wavelet network against a loop-by-loop evaluation of eqs. (4)-(6)."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from controller.fwn import FWN, Layout, Rule, evaluate
from controller.model_file import load_model, model_from_dict, model_to_dict
from hil.errors import ModelFileError


def direct(net: FWN, x, theta):
    """Eq. (6) written out literally, one rule and one wavelet at a time."""
    n = len(x)
    xs = [x[j] / net.scale[j] for j in range(n)]
    num = den = 0.0
    for i, r in enumerate(net.rules):
        mu = 1.0
        for j in range(n):
            mu *= math.exp(-((((xs[j] - r.center[j]) / r.width[j]) ** 2) ** (r.shape[j] / 2)))  # (4)
        fw = 0.0
        for t, w in zip(r.translations, r.weights):
            psi = 1.0
            for j in range(n):
                z = 2.0 ** r.dilation * xs[j] - t[j]
                psi *= 2.0 ** (r.dilation / 2) * (1 - z * z) * math.exp(-z * z / 2)  # (5)
            fw += w * psi
        num += theta[i] * mu * fw
        den += mu
    assume(den > 1e-250)  # all rules underflow: eq. (6) is 0/0 there (the network floors the sum)
    return num / den


floats = st.floats(-3, 3, allow_nan=False)


@st.composite
def networks(draw, n=2):
    rules = []
    for _ in range(draw(st.integers(1, 4))):
        k = draw(st.integers(1, 3))
        rules.append(Rule(
            dilation=draw(st.integers(-3, 3)),
            center=tuple(draw(floats) for _ in range(n)),
            width=tuple(draw(st.floats(0.2, 3)) for _ in range(n)),
            shape=tuple(draw(st.floats(0.1, 5)) for _ in range(n)),
            translations=tuple(tuple(draw(floats) for _ in range(n)) for _ in range(k)),
            weights=tuple(draw(floats) for _ in range(k)),
            theta0=draw(st.floats(-2, 2))))
    scale = tuple(draw(st.floats(0.5, 10)) for _ in range(n))
    return FWN(tuple(rules), scale)


@settings(max_examples=200, deadline=None)
@given(networks(), st.tuples(floats, floats))
def test_output_equals_direct_evaluation(net, x):
    theta = net.theta0()
    want = direct(net, x, theta)
    zeta = Layout.of(net).basis(list(x))
    assert float(np.dot(theta, zeta)) == pytest.approx(want, rel=1e-9, abs=1e-12)
    assert evaluate(net, np.array([x]))[0] == pytest.approx(want, rel=1e-9, abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(networks(n=3), st.tuples(floats, floats, floats))
def test_generic_n_path_matches_batch(net, x):
    scalar = Layout.of(net).basis(list(x))
    batch = Layout.of(net).basis_batch(np.array([x]))[0]
    np.testing.assert_allclose(scalar, batch, rtol=1e-10, atol=1e-14)


@settings(max_examples=100, deadline=None)
@given(networks(), st.tuples(floats, floats))
def test_normalised_strengths_sum_to_one(net, x):
    """With every f_wi = 1 the basis is mu_hat itself: in [0, 1] and summing to 1."""
    flat = FWN(tuple(Rule(0, r.center, r.width, r.shape, ((50.0, 50.0),), (1.0,)) for r in net.rules),
               net.input_scale)
    # a wavelet translated far away is ~0, so replace it by the membership alone:
    mus = []
    xs = [x[j] / net.scale[j] for j in range(2)]
    for r in flat.rules:
        mus.append(math.prod(math.exp(-abs((xs[j] - r.center[j]) / r.width[j]) ** r.shape[j]) for j in range(2)))
    total = sum(mus)
    if total < 1e-280:
        return
    mu_hat = [m / total for m in mus]
    assert all(0.0 <= m <= 1.0 for m in mu_hat)
    assert sum(mu_hat) == pytest.approx(1.0, rel=1e-12)
    # zeta_i / f_wi recovers mu_hat_i wherever f_wi is not tiny
    zeta = Layout.of(net).basis(list(x))
    for i, r in enumerate(net.rules):
        fw = sum(w * math.prod(2.0 ** (r.dilation / 2) * (1 - (2.0 ** r.dilation * xs[j] - t[j]) ** 2)
                               * math.exp(-((2.0 ** r.dilation * xs[j] - t[j]) ** 2) / 2) for j in range(2))
                 for t, w in zip(r.translations, r.weights))
        if abs(fw) > 1e-6:
            assert zeta[i] / fw == pytest.approx(mu_hat[i], rel=1e-8, abs=1e-12)


def test_far_from_every_centre_stays_finite():
    net = FWN((Rule(0, (0.0, 0.0), (0.01, 0.01), (5.0, 5.0), ((0.0, 0.0),), (1.0,)),))
    z = Layout.of(net).basis([1e3, -1e3])
    assert all(math.isfinite(v) for v in z)


@pytest.mark.parametrize("field,value,message", [
    ("shape", [6.0, 2.0], "shape[0] (p3) must be in (0, 5]"),
    ("shape", [0.0, 2.0], "shape[0] (p3) must be in (0, 5]"),
    ("width", [-1.0, 1.0], "width[0] must be > 0"),
    ("center", [0.0], "center has 1 entries"),
])
def test_bad_rule_parameters_are_named(field, value, message):
    doc = model_to_dict(load_model())
    doc["networks"]["f"]["rules"][2][field] = value
    with pytest.raises(ModelFileError, match=r"networks\.f: rule 2: " + message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[").replace("]", r"\]")):
        model_from_dict(doc)


def test_model_file_round_trip():
    m = load_model()
    again = model_from_dict(model_to_dict(m))
    assert again.f == m.f and again.g == m.g


def test_paper_structure_model_has_the_papers_structure_and_fits():
    m = load_model("paper-structure")
    assert [r.dilation for r in m.f.rules] == [-1, -2, 1, 0, 2]
    assert [len(r.weights) for r in m.f.rules] == [1, 1, 2, 1, 3]
    assert [r.dilation for r in m.g.rules] == [-1, -2, 0, -3, 1]
    assert [len(r.weights) for r in m.g.rules] == [1, 1, 1, 1, 1]
    pv = m.provenance
    assert pv["rms_f"] < 0.02 * pv["range_f"] and pv["rms_g"] < 0.02 * pv["range_g"]


def test_shipped_default_model_approximates_f_and_g_over_the_region():
    """Re-evaluate the shipped model against the true f, g of the nominal pendulum on a grid over
    the operating region (independently of the numbers the file states about itself), and check
    that what it states is what it does."""
    from offline_training.pipeline import REGION
    from plant_emulator.pendulum import PendulumParams, f_g

    m = load_model()
    axes = [np.linspace(lo, hi, 61) for lo, hi in REGION]
    X = np.array(np.meshgrid(*axes, indexing="ij")).reshape(2, -1).T
    truth = np.array([f_g(x1, x2, 0.0, PendulumParams()) for x1, x2 in X])
    f_hat, g_hat = evaluate(m.f, X), evaluate(m.g, X)
    f_range, g_range = np.ptp(truth[:, 0]), np.ptp(truth[:, 1])
    f_rms = float(np.sqrt(np.mean((f_hat - truth[:, 0]) ** 2)))
    g_rms = float(np.sqrt(np.mean((g_hat - truth[:, 1]) ** 2)))
    assert f_rms <= 0.005 * f_range and g_rms <= 0.005 * g_range, (f_rms, g_rms)
    assert g_hat.min() >= 0.5                                # g > 0.6 everywhere there; g_hat too
    pv = m.provenance
    mt = pv["metrics"]
    assert pv["made_by"].startswith("hil train") and mt["truth_known"]
    assert mt["f_range_region"] == pytest.approx(f_range, rel=1e-9)
    assert mt["g_hat_min_region"] == pytest.approx(float(g_hat.min()), rel=1e-9)
    assert mt["f_rms_region_all"] == pytest.approx(f_rms, rel=1e-9)
    assert mt["g_rms_region_all"] == pytest.approx(g_rms, rel=1e-9)
