"""The excitation controller kind and `hil excite` (issue 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.excitation import (
    ExcitationController,
    ExcitationSignal,
    ExciteParams,
    excitation_series,
    fade,
    random_initial_states,
    signal_seed,
)
from controller.reference import Reference
from hil.cli import main
from hil.config import CONTROLLERS, load_scenario, make_controller
from hil.errors import ConfigError
from hil.lockstep import run_case
from hil.protocol import quantise_force


def test_registered_as_a_controller_kind():
    assert CONTROLLERS["excite"] == (ExciteParams, ExcitationController)
    sc = load_scenario("excite")
    assert sc.controller.kind == "excite" and len(sc.cases) == 12
    assert isinstance(make_controller(sc), ExcitationController)


@pytest.mark.parametrize("key, value, message", [
    ("band_hz", "[5.0, 1.0]", "controller.excite.band_hz must be"),
    ("band_hz", "[1.0, 900.0]", "above the Nyquist"),
    ("prbs_amplitude_n", "-1.0", "controller.excite.prbs_amplitude_n must be a number >= 0"),
    ("kp_n_rad", "-5.0", "controller.excite.kp_n_rad"),
    ("multisine_components", "0", "controller.excite.multisine_components must be an integer >= 1"),
    ("seed", "-3", "controller.excite.seed must be an integer >= 0"),
    ("chirp_period_s", "0.0", "controller.excite.chirp_period_s must be a number > 0"),
    ("fade_angle_rad", "0.0", "controller.excite.fade_angle_rad"),
    ("wobble", "1.0", "unknown key controller.excite.wobble"),
])
def test_bad_settings_name_the_field(key, value, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[")):
        load_scenario("excite", [f"controller.excite.{key}={value}"])


def test_signals_are_pure_functions_of_time_and_seed():
    p = ExciteParams()
    t = np.arange(0.0, 3.0, 0.001)
    a, b = excitation_series(p, 7, t), excitation_series(p, 7, t)
    assert np.array_equal(a, b)
    assert not np.allclose(a, excitation_series(p, 8, t))
    # in reverse order, one value at a time: no hidden state
    sig = ExcitationSignal(p, 7)
    assert np.array_equal(np.array([sig(v) for v in t[::-1]])[::-1], a)
    bound = p.chirp_amplitude_n + p.prbs_amplitude_n + p.multisine_amplitude_n * math.sqrt(p.multisine_components)
    assert np.max(np.abs(a)) <= bound


def test_prbs_holds_and_multisine_lies_in_the_band():
    p = ExciteParams(prbs_hold_s=0.05)
    sig = ExcitationSignal(p, 3)
    t = np.arange(0.0, 2.0, 0.001)
    levels = np.array([sig.prbs(v) for v in t])
    assert set(levels) == {-1.0, 1.0}
    blocks = levels.reshape(-1, 50)                    # 50 samples = one hold interval
    assert np.all(blocks == blocks[:, :1])
    assert 0.3 < np.mean(levels > 0) < 0.7
    lo, hi = p.band_hz
    f = np.array(sig.freqs_rad_s) / (2 * math.pi)
    assert f.min() >= lo - 1e-12 and f.max() <= hi + 1e-12 and len(f) == p.multisine_components


def test_per_case_seed_mixes_the_initial_angle():
    assert signal_seed(5, 0.1, True) != signal_seed(5, 0.2, True)
    assert signal_seed(5, 0.1, True) == signal_seed(5, 0.1, True)
    assert signal_seed(5, 0.1, False) == signal_seed(5, 0.2, False) == 5


def test_fade_switches_the_excitation_off_near_the_limit():
    assert fade(0.0, 1.0) == 1.0 and fade(0.7, 1.0) == 1.0
    assert fade(1.0, 1.0) == 0.0 and fade(-1.2, 1.0) == 0.0
    assert 0.0 < fade(0.9, 1.0) < 1.0 and fade(5.0, None) == 1.0


@pytest.mark.slow
def test_excite_run_is_stable_covers_the_region_and_logs_the_applied_force():
    sc = load_scenario("excite", ["duration_s=3"])
    ctl = make_controller(sc)
    xs = []
    for case in sc.cases[:4]:
        run = run_case(sc, case, ctl)
        xs.append(run.x)
        assert np.all(np.isfinite(run.x)) and np.max(np.abs(run.x[:, 0])) < 1.3
        sent = np.array([d.u_n for d in run.diagnostics])
        assert np.array_equal(sent, run.u)                      # logged command == applied force
        assert np.array_equal(sent, [quantise_force(v) for v in sent])
        parts = np.array([(d.u_c_n, d.u_a) for d in run.diagnostics])
        assert np.allclose(parts.sum(axis=1), sent, atol=1e-4)  # baseline + excitation
    X = np.concatenate(xs)
    assert np.ptp(X[:, 0]) > 1.2 and np.ptp(X[:, 1]) > 15.0
    again = run_case(sc, sc.cases[0], make_controller(sc))
    assert np.array_equal(again.u, run_case(sc, sc.cases[0], ctl).u)


def test_pd_alone_without_excitation_regulates():
    sc = load_scenario("excite", ["duration_s=3", "controller.excite.chirp_amplitude_n=0",
                                  "controller.excite.multisine_amplitude_n=0",
                                  "controller.excite.prbs_amplitude_n=0"])
    run = run_case(sc, sc.cases[5], make_controller(sc))
    assert abs(run.x[-1, 0]) < 1e-3 and abs(run.x[-1, 1]) < 1e-2


def test_force_limit_saturates():
    quiet = ExciteParams(force_limit_n=20.0, chirp_amplitude_n=0.0, multisine_amplitude_n=0.0, prbs_amplitude_n=0.0)
    ctl = ExcitationController(None, quiet, Reference())
    s = ctl.initial_state(0.5)
    _, u, diag = ctl.step(s, 0.5, 0.0)
    assert u == -20.0 and diag.status & 1


def test_random_initial_states_are_seeded():
    a, b = random_initial_states(1, 5), random_initial_states(1, 5)
    assert a == b and a != random_initial_states(2, 5)
    assert all(-0.8 <= x1 <= 0.8 and -8 <= x2 <= 8 for x1, x2 in a)
    with pytest.raises(ConfigError):
        random_initial_states(1, 0)


def test_hil_excite_writes_a_dataset(tmp_path, capsys):
    out = tmp_path / "ex.npz"
    assert main(["excite", "--cases", "2", "--case-seed", "4", "--set", "duration_s=1.5", "--npz", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2 case(s), 3000 samples" in text and f"wrote {out}" in text
    from offline_training.dataset import load_npz
    data = load_npz(out)
    assert data.method == "truth" and len(data) > 900 and data.plant["m"] == 0.1


def test_hil_excite_writes_mcap_per_case(tmp_path, capsys):
    pytest.importorskip("logs.recorder")
    out = tmp_path / "ex.mcap"
    assert main(["excite", "--cases", "2", "--set", "duration_s=0.5", "--log", str(out), "--quiet"]) == 0
    assert (tmp_path / "ex-00.mcap").exists() and (tmp_path / "ex-01.mcap").exists()
    from logs.reader import read_cycles, read_run_info
    cols = read_cycles(tmp_path / "ex-01.mcap")
    assert len(cols["u_n"]) == 500 and np.all(np.isfinite(cols["x2_rad_s"]))
    info = read_run_info(tmp_path / "ex-01.mcap")
    assert info.controller_kind == "excite" and info.case_name == "r01"


def test_hil_excite_needs_a_destination(capsys):
    assert main(["excite"]) == 2
    assert "--log FILE.mcap" in capsys.readouterr().err


def test_hil_excite_refuses_a_clipping_plant(tmp_path, capsys):
    assert main(["excite", "--set", "plant.force_limit_n=50", "--npz", str(tmp_path / "x.npz")]) == 2
    assert "controller.force_limit_n <= 50" in capsys.readouterr().err
