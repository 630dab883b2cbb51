"""Lockstep simulation: determinism, the Part A numbers, and the CLI's answers to bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from hil.config import load_scenario, make_controller, scenario_names
from hil.drives import IDEAL_LINK
from hil.lockstep import run_case


def hil(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True, cwd=cwd)


def test_two_runs_are_bit_identical():
    sc = load_scenario("part-a-varying", ["duration_s=3"])
    a = run_case(sc, sc.cases[0], make_controller(sc))
    b = run_case(sc, sc.cases[0], make_controller(sc))
    assert np.array_equal(a.u, b.u) and np.array_equal(a.x, b.x)
    assert [d.theta_f for d in a.diagnostics] == [d.theta_f for d in b.diagnostics]


def test_codec_link_quantises_but_changes_little():
    sc = load_scenario("part-a", ["duration_s=2"])
    a = run_case(sc, sc.cases[0], make_controller(sc))
    b = run_case(sc, sc.cases[0], make_controller(sc), link=IDEAL_LINK)
    assert not np.array_equal(a.u, b.u)
    assert np.max(np.abs(a.x[:, 0] - b.x[:, 0])) < 1e-4   # rad; near rest the encoder count dithers
    # a 2 s run has no 10 s or 20 s indices; the ones it has barely move with the quantisation
    assert (a.metrics.ise_10s, a.metrics.iae_10s, a.metrics.ise_20s, a.metrics.iae_20s) == (None,) * 4
    assert a.metrics.max_abs_u == pytest.approx(b.metrics.max_abs_u, rel=1e-3)
    assert a.metrics.settling_time_s == pytest.approx(b.metrics.settling_time_s, abs=0.005)


# Regression on Part A from [pi/6, 0].  The run is deterministic, so on one platform the
# numbers repeat exactly; rel=1e-6 allows for libm differences (exp/sin rounding) across
# machines while still catching any change to the controller, the plant or the model.
PART_A = {
    None: (0.0067109113300004904, 0.02135964840510053, 1058.0249),
    50.0: (0.020250669939409428, 0.05068771767077664, 50.0),
}


@pytest.mark.slow
@pytest.mark.parametrize("limit", [None, 50.0])
def test_part_a_numbers(limit):
    sets = [] if limit is None else [f"controller.force_limit_n={limit}"]
    sc = load_scenario("part-a", sets + ["duration_s=10"])
    m = run_case(sc, sc.cases[0], make_controller(sc)).metrics
    ise, iae, umax = PART_A[limit]
    assert (m.ise_10s, m.iae_10s, m.max_abs_u) == pytest.approx((ise, iae, umax), rel=1e-6)
    goal = (0.0084, 0.0340) if limit is None else (0.022, 0.055)   # the goals
    assert m.ise_10s <= goal[0] and m.iae_10s <= goal[1]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["part-a-varying", "part-b", "fig-3"])
def test_other_scenarios_bounded_and_converging(name):
    sc = load_scenario(name, ["duration_s=10"])
    ctl = make_controller(sc)
    for case in sc.cases:
        run = run_case(sc, case, ctl)
        assert np.all(np.isfinite(run.x)) and np.max(np.abs(run.x[:, 0])) < 1.0
        assert np.max(np.abs(run.error[-2000:])) < 0.01          # tracking converged
        theta = np.array([d.theta_f + d.theta_g for d in run.diagnostics])
        assert np.max(np.abs(theta)) < 100                       # adapted parameters bounded


def test_every_shipped_scenario_loads():
    assert {"part-a", "part-a-varying", "part-b", "fig-3"} <= set(scenario_names())
    for name in scenario_names():
        load_scenario(name)


def test_sim_json_output_shape():
    r = hil("sim", "part-a", "--no-log", "--set", "duration_s=0.5", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    case = doc["cases"][0]
    assert set(case) == {"name", "x0", "ise_10s", "iae_10s", "ise_20s", "iae_20s", "max_abs_u",
                         "settling_time_s", "status", "status_detail"}
    assert case["status"] == "stable" and doc["ok"] is True
    assert case["x0"] == [pytest.approx(np.pi / 6), 0.0] and case["ise_10s"] is None


@pytest.mark.parametrize("args,message", [
    (["--set", "plant.foo=1"], "unknown key plant.foo"),
    (["--set", "bogus=1"], "unknown key bogus"),
    (["--set", "plant.m=abc"], "plant.m must be a finite number, got 'abc'"),
    (["--set", "controller.afwnc.gamma_f=-3"], "controller.afwnc.gamma_f must be a positive number, got -3"),
    (["--set", "controller.afwnc.r=2"], "2*rho^2=0.5 <= r"),
    (["--set", "controller.kind=pid"], "controller.kind must be one of"),
    (["--set", "controller.afwnc.error_signal=magic"], "controller.afwnc.error_signal must be one of"),
    (["--set", "controller.afwnc.force_limit_n=5"], "unknown key controller.afwnc.force_limit_n"),
    (["--set", "nokey"], "--set needs KEY=VALUE"),
])
def test_bad_settings_exit_2_with_the_key_named(args, message):
    r = hil("sim", "part-a", "--no-log", *args)
    assert r.returncode == 2
    assert message in r.stderr and "Traceback" not in r.stderr


def test_malformed_toml_and_missing_scenario(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\n[plant\nm = 1\n")
    r = hil("sim", str(bad))
    assert r.returncode == 2 and "malformed TOML" in r.stderr and "Traceback" not in r.stderr
    r = hil("sim", "no-such-scenario")
    assert r.returncode == 2 and "no scenario named 'no-such-scenario'" in r.stderr


@pytest.mark.parametrize("content,message", [
    ("{not json", "not valid JSON"),
    ('{"format": "hil-fwn-model", "version": 99}', "version 99 is not supported"),
    ("SHAPE", "shape[1] (p3) must be in (0, 5], got 7.5"),
])
def test_broken_model_file_exit_2(tmp_path, content, message):
    if content == "SHAPE":
        from controller.model_file import load_model, model_to_dict
        doc = model_to_dict(load_model())
        doc["networks"]["g"]["rules"][0]["shape"][1] = 7.5
        content = json.dumps(doc)
    path = tmp_path / "m.json"
    path.write_text(content)
    r = hil("sim", "part-a", "--no-log", "--model", str(path))
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr


def test_help_is_complete():
    r = hil("--help")
    assert r.returncode == 0 and "sim" in r.stdout
    r = hil("sim", "--help")
    assert r.returncode == 0 and "--set" in r.stdout and "--json" in r.stdout and "--model" in r.stdout
