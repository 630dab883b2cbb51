"""The HAFC and AFNC baselines: stabilise Part A, bounded adaptation, determinism, the shared observer."""

import math

import numpy as np
import pytest

from controller.afnc import AFNC, AFNCParams
from controller.afwnc import AFWNC, AFWNCParams
from controller.hafc import HAFC, HAFCParams
from controller.model_file import load_model
from controller.observer import design_for
from controller.protocol import Status
from controller.reference import Reference
from hil.config import load_scenario, make_controller
from hil.errors import ConfigError
from hil.lockstep import run_case

BASELINES = ["hafc", "afnc"]


def _norm(v):
    return math.sqrt(sum(x * x for x in v))


@pytest.mark.parametrize("kind", BASELINES)
def test_stabilises_part_a_from_both_initial_states(kind):
    sc = load_scenario("part-a", [f"controller.kind={kind}", "duration_s=3"])
    ctl = make_controller(sc)
    assert len(sc.cases) == 2
    for case in sc.cases:
        run = run_case(sc, case, ctl)
        e = run.error
        assert np.all(np.isfinite(run.x))
        assert np.max(np.abs(e[1000:])) < 1e-3             # regulated within 1 s
        assert run.metrics.settling_time_s is not None and run.metrics.settling_time_s < 0.3
        # the same designed error dynamics as the AFWNC: ISE over 3 s near 5 x0^2 / (4 * 50)
        ise = float(np.sum(e * e) * sc.period_s)
        assert ise == pytest.approx(5 * case.x0[0] ** 2 / 200, rel=0.05)


@pytest.mark.parametrize("kind", BASELINES)
def test_stabilises_part_a_with_the_force_limit(kind):
    sc = load_scenario("part-a", [f"controller.kind={kind}", "controller.force_limit_n=50", "duration_s=2"])
    run = run_case(sc, sc.cases[0], make_controller(sc))
    assert max(abs(u) for u in run.u) == 50.0
    assert abs(run.error[-1]) < 1e-3
    sat = [d for d in run.diagnostics if d.status & Status.SATURATED]
    assert sat and all(abs(d.u_n) == 50.0 for d in sat)
    for a, b in zip(run.diagnostics, run.diagnostics[1:]):
        if b.status & Status.SATURATED:   # adaptation frozen while saturated: theta as after the step before
            assert b.theta_f == a.theta_f and b.theta_g == a.theta_g


@pytest.mark.slow
@pytest.mark.parametrize("kind", BASELINES)
def test_adapted_parameters_stay_bounded_under_noise_and_varying_plant(kind):
    """Noisy sensor, time-varying m and l, a fast reference: theta stays finite, in its balls, g_hat >= eps."""
    sets = [f"controller.kind={kind}", "duration_s=6", "sensor.noise_std_rad=0.0005",
            "reference.terms=[{amplitude=0.3, frequency_rad_s=3.0}]"]
    sc = load_scenario("part-a-varying", sets)
    ctl = make_controller(sc)
    p = sc.controller.params
    run = run_case(sc, sc.cases[0], ctl)
    assert np.all(np.isfinite(run.x)) and np.all(np.isfinite(run.u))
    assert np.max(np.abs(run.error[2000:])) < 0.05
    for d in run.diagnostics:
        assert not d.status & Status.NUMERICAL
        assert _norm(d.theta_f) <= p.theta_f_bound * (1 + 1e-12)
        assert _norm(d.theta_g) <= p.theta_g_bound * (1 + 1e-12)
        assert d.g_hat >= p.epsilon_g
    final = run.diagnostics[-1]
    assert max(abs(v) for v in final.theta_f + final.theta_g) < 1e3
    # the adaptation really ran: the models moved from their priors
    first = run.diagnostics[0]
    assert final.theta_f != first.theta_f


def test_hafc_direct_vector_bounded():
    """theta_D is kept in its ball: a bound below the prior's norm is active from the first update."""
    prior = HAFC(load_model(), HAFCParams(), Reference()).theta0[2]
    bound = 0.9 * _norm(prior)
    sc = load_scenario("part-b", ["controller.kind=hafc", "duration_s=2", "controller.hafc.alpha=0.5",
                                  "controller.hafc.gamma_d=1e6", f"controller.hafc.theta_d_bound={bound}"])
    ctl = make_controller(sc)
    run = run_case(sc, sc.cases[0], ctl)
    assert np.all(np.isfinite(run.x)) and np.max(np.abs(run.error[1000:])) < 0.05
    assert run.diagnostics[0].status & Status.THETA_BOUNDED
    state = ctl.initial_state(float(run.y[0]))   # replay the measurements to reach the final state
    for k, y in enumerate(run.y):
        state, _, _ = ctl.step(state, float(y), k * sc.period_s)
        assert _norm(state.theta_d) <= bound * (1 + 1e-12)


@pytest.mark.parametrize("kind", BASELINES)
def test_two_runs_are_bit_identical(kind):
    sc = load_scenario("part-a-varying", [f"controller.kind={kind}", "duration_s=1.5"])
    a = run_case(sc, sc.cases[1], make_controller(sc))
    b = run_case(sc, sc.cases[1], make_controller(sc))
    assert np.array_equal(a.u, b.u) and np.array_equal(a.x, b.x)
    assert [d.theta_g for d in a.diagnostics] == [d.theta_g for d in b.diagnostics]


@pytest.mark.parametrize("cls,params", [(HAFC, HAFCParams()), (AFNC, AFNCParams())])
def test_step_is_pure(cls, params):
    ctl = cls(load_model(), params, Reference())
    s0 = ctl.initial_state(0.5)
    for k in range(400):    # past the AFNC's identification warm-up (320 steps), so RLS runs
        s0, _, _ = ctl.step(s0, 0.5 * math.cos(0.01 * k), k * 1e-3)
    before = repr(s0) if cls is HAFC else (s0.theta.a.copy(), s0.cov.a.copy())
    a = ctl.step(s0, 0.49, 0.4)
    b = ctl.step(s0, 0.49, 0.4)
    assert a == b and a[0] != s0
    if cls is HAFC:
        assert repr(s0) == before
    else:   # the arrays of the old state are untouched (and read-only)
        assert np.array_equal(s0.theta.a, before[0]) and np.array_equal(s0.cov.a, before[1])
        assert not s0.cov.a.flags.writeable and not a[0].cov.a.flags.writeable
        assert not np.array_equal(a[0].cov.a, s0.cov.a)   # RLS really ran


@pytest.mark.parametrize("cls,params", [(HAFC, HAFCParams()), (AFNC, AFNCParams())])
def test_numerical_trouble_is_a_status_and_a_safe_command(cls, params):
    ctl = cls(load_model(), params, Reference())
    s0 = ctl.initial_state(0.0)
    s1, u, d = ctl.step(s0, math.nan, 0.0)
    assert u == 0.0 and d.status & Status.NUMERICAL and s1 == s0


def test_same_observer_as_the_afwnc():
    """Fairness: the baselines' observer, gains and P are the AFWNC's, number for number."""
    model = load_model()
    afwnc = AFWNC(model, AFWNCParams(), Reference())
    for ctl in (HAFC(model, HAFCParams(), Reference()), AFNC(model, AFNCParams(), Reference())):
        obs = ctl.obs
        assert obs.k == afwnc.k and obs.bp == afwnc.bp
        assert obs.phi == afwnc.phi and obs.gamma_v == afwnc.gamma_v and obs.gamma_y == afwnc.gamma_y
        assert obs.filter_a == afwnc.filter_a
        assert np.array_equal(np.array(obs.P), afwnc.P)
    assert design_for(AFWNCParams()).phi == afwnc.phi


def test_priors_come_from_the_model_file():
    """Both baselines start from the AFWNC's model: a different model gives a different prior."""
    model = load_model()
    hafc = HAFC(model, HAFCParams(), Reference())
    s = hafc.initial_state(0.3)
    _, _, d = hafc.step(s, 0.3, 0.0)
    from controller.fwn import evaluate
    f_model = float(evaluate(model.f, np.array([[0.3, 0.0]]))[0])
    assert d.f_hat == pytest.approx(f_model, abs=0.2)
    afnc = AFNC(model, AFNCParams(), Reference())
    _, _, d2 = afnc.step(afnc.initial_state(0.3), 0.3, 0.0)
    assert d2.f_hat == pytest.approx(f_model, abs=0.1)


def test_afnc_grows_rules_online_with_the_two_criteria():
    sc = load_scenario("part-a", ["controller.kind=afnc", "duration_s=3", "controller.afnc.region_x2_rad_s=[-1, 1]",
                                  "controller.afnc.distance_threshold=0.15", "controller.afnc.max_rules=14"])
    ctl = make_controller(sc, load_model("paper-structure"))  # a prior whose errors make it grow
    assert isinstance(ctl, AFNC)
    r0 = len(ctl.widths0)
    run = run_case(sc, sc.cases[0], ctl)
    sizes = [len(d.theta_f) // 3 for d in run.diagnostics]
    assert sizes[0] == r0 and max(sizes) > r0 and max(sizes) <= 14
    assert all(len(d.theta_g) == len(d.theta_f) for d in run.diagnostics)
    assert abs(run.error[-1]) < 1e-3
    # no growth at all when switched off
    sc2 = load_scenario("part-a", ["controller.kind=afnc", "duration_s=3", "controller.afnc.region_x2_rad_s=[-1, 1]",
                                   "controller.afnc.distance_threshold=0.15", "controller.afnc.online_growth=false"])
    run2 = run_case(sc2, sc2.cases[0], make_controller(sc2))
    assert {len(d.theta_f) for d in run2.diagnostics} == {3 * r0}


@pytest.mark.parametrize("key,value,match", [
    ("hafc.alpha", "1.5", r"controller\.hafc\.alpha must be in \[0, 1\], got 1\.5"),
    ("hafc.gamma_d", "-1", r"controller\.hafc\.gamma_d must be a positive number, got -1\.0"),
    ("hafc.sets_per_input", "[1, 7]", r"controller\.hafc\.sets_per_input\[0\] must be in \[2, 25\], got 1"),
    ("hafc.direct_input", "'both'", r"controller\.hafc\.direct_input must be one of"),
    ("hafc.r", "1.0", r"controller\.hafc\.rho=0\.5 and controller\.hafc\.r=1\.0"),
    ("afnc.forgetting", "0.5", r"controller\.afnc\.forgetting must be in \[0\.9, 1\], got 0\.5"),
    ("afnc.max_rules", "0", r"controller\.afnc\.max_rules must be in \[1, 64\], got 0"),
    ("afnc.observer_poles", "[-250.0, 3.0]",
     r"controller\.afnc\.observer_poles\[1\] must be a negative real number, got 3\.0"),
    ("afnc.error_threshold", "0", r"controller\.afnc\.error_threshold must be a positive number, got 0"),
])
def test_bad_settings_name_the_field(key, value, match):
    with pytest.raises(ConfigError, match=match):
        load_scenario("part-a", [f"controller.{key}={value}"])


def test_kind_is_selectable_and_reports_its_size():
    m = load_model()
    for kind, adapted in (("afwnc", m.f.n_rules + m.g.n_rules), ("hafc", 3 * 49)):
        sc = load_scenario("part-a", [f"controller.kind={kind}"])
        assert make_controller(sc).adapted_parameters() == adapted
    sc = load_scenario("part-a", ["controller.kind=afnc"])
    ctl = make_controller(sc)
    assert ctl.adapted_parameters() == 6 * len(ctl.widths0) and 4 <= len(ctl.widths0) <= 16
