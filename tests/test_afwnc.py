"""The AFWNC: projection keeps g_hat >= epsilon, the limiter and anti-windup, purity."""

import math

import numpy as np
import pytest

from controller.afwnc import AFWNC, AFWNCParams, ErrorSignal
from controller.model_file import load_model
from controller.protocol import Status
from controller.reference import Reference
from hil.config import load_scenario, make_controller
from hil.errors import ConfigError
from hil.lockstep import run_case


@pytest.mark.slow
def test_projection_keeps_g_hat_above_epsilon_in_a_long_adaptive_run():
    """epsilon close to the true g and a fast, noisy g adaptation make the projection work hard."""
    sc = load_scenario("part-b", ["controller.afwnc.epsilon_g=1.2", "controller.afwnc.gamma_g=500",
                                  "plant.m=0.3", "sensor.noise_std_rad=0.001"])
    ctl = make_controller(sc)
    run = run_case(sc, sc.cases[0], ctl)
    status = np.array([d.status for d in run.diagnostics])
    assert np.count_nonzero(status & Status.G_PROJECTED) > 10  # the constraint was really active
    eps = sc.controller.params.epsilon_g
    for d in run.diagnostics:  # g_hat(x_hat_k | theta_g after the update) never below epsilon
        g = float(np.dot(d.theta_g, ctl.layout.basis(d.x_hat)[ctl.nf:]))
        assert g >= eps * (1 - 1e-12)
    assert all(d.g_hat >= eps for d in run.diagnostics)
    assert np.all(np.isfinite(run.x)) and np.max(np.abs(run.error[5000:])) < 0.05


def test_force_limit_and_frozen_adaptation():
    sc = load_scenario("part-a", ["controller.force_limit_n=50"])
    ctl = make_controller(sc)
    run = run_case(sc, sc.cases[0], ctl, steps=300)
    sat = [d for d in run.diagnostics if d.status & Status.SATURATED]
    assert sat and all(abs(d.u_n) == 50.0 for d in sat) and max(abs(u) for u in run.u) == 50.0
    d0 = run.diagnostics
    for a, b in zip(d0, d0[1:]):
        if a.status & Status.SATURATED:  # theta after a saturated step is the one before it
            assert b.theta_f == a.theta_f or not (b.status & Status.SATURATED)


def test_step_is_pure_and_deterministic():
    ctl = AFWNC(load_model(), AFWNCParams(), Reference())
    s0 = ctl.initial_state(0.5)
    a = ctl.step(s0, 0.49, 0.001)
    b = ctl.step(s0, 0.49, 0.001)
    assert a == b and s0 == ctl.initial_state(0.5)


def test_numerical_trouble_is_a_status_and_a_safe_command():
    ctl = AFWNC(load_model(), AFWNCParams(), Reference())
    s0 = ctl.initial_state(0.0)
    s1, u, d = ctl.step(s0, math.nan, 0.0)
    assert u == 0.0 and d.status & Status.NUMERICAL and s1 == s0


@pytest.mark.parametrize("kwargs,match", [
    ({"gamma_f": -1.0}, r"gamma_f must be a positive number, got -1.0"),
    ({"observer_poles": (-1.0, 2.0)}, r"observer_poles\[1\] must be a negative real number, got 2.0"),
    ({"q": (1.0,)}, r"must have the same length"),
    ({"force_limit_n": -5.0}, r"force_limit_n must be a positive number"),
])
def test_bad_params_named(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        AFWNCParams(**kwargs)


@pytest.mark.parametrize("signal", list(ErrorSignal))
def test_both_error_signals_regulate(signal):
    sc = load_scenario("part-a", [f"controller.afwnc.error_signal='{signal.value}'", "duration_s=5"])
    run = run_case(sc, sc.cases[0], make_controller(sc))
    assert abs(run.error[-1]) < 1e-3 and run.metrics.ise_10s is None
