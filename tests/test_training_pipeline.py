"""Dataset, end to end training -> model -> closed loop, `hil train`, and bad input (issue 5)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from controller.model_file import load_model
from hil.cli import main
from hil.config import load_scenario, make_controller
from hil.lockstep import run_case
from offline_training.dataset import (
    DataError,
    Dataset,
    DatasetOptions,
    build_dataset,
    cycles_from_run,
    dataset_from_cycles,
    dataset_from_logs,
    load_npz,
)
from offline_training.pipeline import TrainConfig, nice_ceil, plot, report, train, true_fg, truth_params
from offline_training.refine import RefineOptions

pytestmark = pytest.mark.slow   # end-to-end training from logs

SHORT = ["duration_s=3"]


@pytest.fixture(scope="module")
def excite_runs():
    sc = load_scenario("excite", SHORT)
    ctl = make_controller(sc)
    return sc, [run_case(sc, c, ctl) for c in sc.cases[:6]]


@pytest.fixture(scope="module")
def data(excite_runs):
    sc, runs = excite_runs
    return dataset_from_cycles([cycles_from_run(r) for r in runs], plant=dict(sc.raw["plant"]))


@pytest.fixture(scope="module")
def trained(data):
    return train(data, TrainConfig(refine=RefineOptions(max_epochs=4)), progress=False)


def recorder():
    return pytest.importorskip("logs.recorder").Recorder


def write_mcap(path, sc, run_or_case, ctl=None, edit=None):
    """Log one case of scenario sc (run in lockstep) to path; edit(record) may change records."""
    Recorder = recorder()
    ctl = ctl or make_controller(sc)
    with Recorder(path, config_doc=sc.raw, model_doc={}, controller_kind=sc.controller.kind, n_theta_f=0,
                  n_theta_g=0, source="test", case_name=run_or_case.name, on_full="block") as rec:
        run_case(sc, run_or_case, ctl, sink=(rec.cycle if edit is None else (lambda r: rec.cycle(edit(r)))))
    return path


# ---------------------------------------------------------------- dataset

def test_truth_dataset_is_exact_and_split_by_time_blocks(excite_runs, data):
    sc, runs = excite_runs
    assert data.method == "truth" and data.methods == ("truth",) * 6
    assert len(data) == 6 * math.ceil(2999 / 3)
    params = truth_params(data.plant)
    fg = true_fg(params, data.x, data.t_s)
    resid = data.xdot2 - fg[:, 0] - fg[:, 1] * data.u
    assert np.sqrt(np.mean(resid ** 2)) < 0.05      # midpoint rule: O(dt^2)
    # validation = every 5th one-second block, counted over all segments
    assert 0.1 < data.validation.mean() < 0.3
    for seg in range(6):
        m = data.segment == seg
        blocks = np.floor((data.t_s[m] - data.t_s[m][0]) / 1.0).astype(int)
        for b in np.unique(blocks):
            assert len(set(data.validation[m][blocks == b])) == 1   # a block is all train or all validation


def test_savgol_estimate_without_the_true_state(excite_runs):
    sc, runs = excite_runs
    cyc = cycles_from_run(runs[1])
    blind = {k: v for k, v in cyc.items() if k not in ("x1_rad", "x2_rad_s")}
    ds = dataset_from_cycles([blind], plant=dict(sc.raw["plant"]), min_samples=100)
    assert ds.method == "savgol"
    nan_truth = dict(cyc, x1_rad=np.full(len(cyc["t_s"]), np.nan), x2_rad_s=np.full(len(cyc["t_s"]), np.nan))
    assert dataset_from_cycles([nan_truth], min_samples=100).method == "savgol"
    params = truth_params(ds.plant)
    fg = true_fg(params, ds.x)
    resid = ds.xdot2 - fg[:, 0] - fg[:, 1] * ds.u
    assert np.sqrt(np.mean(resid ** 2)) < 3.0            # encoder quantisation noise, smoothed
    k = np.round(ds.t_s / 1e-3).astype(int)
    assert np.sqrt(np.mean((ds.x[:, 1] - runs[1].x[k, 1]) ** 2)) < 0.1


def test_mcap_logs_give_the_same_dataset(tmp_path, excite_runs, data):
    sc, runs = excite_runs
    ctl = make_controller(sc)
    paths = [write_mcap(tmp_path / f"e{i}.mcap", sc, c, ctl) for i, c in enumerate(sc.cases[:6])]
    from_logs = dataset_from_logs(paths)
    assert from_logs.method == "truth" and from_logs.plant == data.plant
    for name in ("x", "u", "xdot2", "t_s", "validation"):
        assert np.array_equal(getattr(from_logs, name), getattr(data, name)), name
    # the same logs read on the sweep's local pool, one task per log: the same dataset
    from hil.studies.executors import LocalPool, map_ordered
    pool = LocalPool(2)
    try:
        pooled = dataset_from_logs(paths, map_fn=lambda fn, items: map_ordered(pool, fn, items))
    finally:
        pool.close()
    assert pooled.sources == from_logs.sources and pooled.plant == from_logs.plant
    for name in ("x", "u", "xdot2", "t_s", "validation", "segment"):
        assert np.array_equal(getattr(pooled, name), getattr(from_logs, name)), name


def test_npz_round_trip(tmp_path, data):
    data.save_npz(tmp_path / "d.npz")
    again = load_npz(tmp_path / "d.npz")
    assert np.array_equal(again.x, data.x) and again.methods == data.methods and again.plant == data.plant


# ---------------------------------------------------------------- training, end to end

def test_training_meets_the_accuracy_goals_and_reports_the_structure(trained):
    m = trained.metrics
    assert m["truth_known"] and m["g_hat_positive"]
    assert m["f_rms_valid"] <= 0.02 * m["f_range_region"]
    assert m["g_rms_valid"] <= 0.02 * m["g_range_region"]
    assert m["valid_rms_xdot2_final"] <= m["valid_rms_xdot2_ols"]
    assert trained.ols.err_sum <= 1.0 + 1e-12
    text = report(trained)
    assert "Structure of the FWN for f(x)" in text and "paper's Table 2" in text and "dilation M_i" in text
    s = trained.structure("f")
    assert len(s) == trained.model.f.n_rules and sum(t for _, t in s) == trained.model.f.n_wavelets
    assert len({d for d, _ in s}) == len(s)                     # one rule per dilation


def test_trained_model_regulates_in_closed_loop(tmp_path, trained):
    from controller.model_file import save_model
    save_model(trained.model, tmp_path / "m.json")
    model = load_model(tmp_path / "m.json")
    assert model.provenance["dataset"]["method"] == "truth"
    assert all(r.theta0 == 1.0 for r in model.f.rules + model.g.rules)
    sc = load_scenario("part-a", ["duration_s=4"])
    run = run_case(sc, sc.cases[0], make_controller(sc, model))
    e = run.error
    assert np.all(np.isfinite(run.x)) and abs(e[-1]) < 1e-3
    assert float(np.sum(e * e) * sc.period_s) <= 0.0084 and float(np.sum(np.abs(e)) * sc.period_s) <= 0.034


def test_plot_is_written(tmp_path, trained, data):
    assert plot(trained, data, str(tmp_path / "fit.png"))
    assert (tmp_path / "fit.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    unknown = Dataset(data.x, data.u, data.xdot2, data.t_s, data.segment, data.validation, data.methods,
                      data.sources, None)
    assert not plot(trained, unknown, str(tmp_path / "none.png"))


def test_hil_train_cli(tmp_path, data, capsys):
    data.save_npz(tmp_path / "d.npz")
    out = tmp_path / "model.json"
    assert main(["train", str(tmp_path / "d.npz"), "-o", str(out), "--epochs", "1", "--no-progress",
                 "--json"]) == 0
    text = capsys.readouterr().out
    assert "number of fuzzy rules" in text and "f_hat vs f: rms" in text and f"wrote {out}" in text
    summary = json.loads(text.strip().splitlines()[-1])
    assert summary["metrics"]["g_hat_positive"] and (tmp_path / "model.png").exists()
    model = load_model(out)
    assert model.provenance["made_by"] == "hil train" and model.f.input_scale is not None
    assert main(["sim", "part-a", "--model", str(out), "--set", "duration_s=1", "--json"]) == 0


def test_nice_ceil():
    assert [nice_ceil(v) for v in (1.187, 15.89, 0.0123, 123.4, 1.2)] == [1.2, 16.0, 0.013, 130.0, 1.2]


# ---------------------------------------------------------------- bad input: clear errors, exit 2

def quiet_excite(sc_overrides=()):
    zero = ["controller.excite.chirp_amplitude_n=0", "controller.excite.multisine_amplitude_n=0",
            "controller.excite.prbs_amplitude_n=0"]
    return load_scenario("excite", SHORT + zero + list(sc_overrides))


def test_no_excitation_is_refused(tmp_path, capsys):
    sc = quiet_excite()
    ctl = make_controller(sc)
    runs = [run_case(sc, c, ctl) for c in sc.cases[:4]]
    with pytest.raises(DataError, match="no excitation.*rank-deficient"):
        dataset_from_cycles([cycles_from_run(r) for r in runs])
    paths = [write_mcap(tmp_path / f"q{i}.mcap", sc, c, ctl) for i, c in enumerate(sc.cases[:4])]
    assert main(["train", *map(str, paths), "-o", str(tmp_path / "m.json"), "--no-progress"]) == 2
    assert "no excitation" in capsys.readouterr().err and not (tmp_path / "m.json").exists()


def test_a_state_that_does_not_move_is_refused():
    n = 3000
    still = {"cycle": np.arange(n), "t_s": np.arange(n) * 1e-3, "y_rad": np.zeros(n),
             "u_n": np.random.default_rng(0).normal(size=n), "x1_rad": np.zeros(n), "x2_rad_s": np.zeros(n)}
    with pytest.raises(DataError, match="state does not move"):
        dataset_from_cycles([still])


def test_nan_samples_are_named(tmp_path, capsys, excite_runs):
    sc, runs = excite_runs
    cyc = cycles_from_run(runs[0])
    cyc["u_n"] = cyc["u_n"].copy()
    cyc["u_n"][[10, 500]] = np.nan
    with pytest.raises(DataError, match=r"2 of 3000 samples of u_n are NaN .*first at row 10"):
        dataset_from_cycles([cyc])

    def poison(rec):
        return rec._replace(diag=rec.diag._replace(y_rad=float("nan"))) if rec.cycle == 123 else rec
    path = write_mcap(tmp_path / "nan.mcap", sc, sc.cases[0], edit=poison)
    assert main(["train", str(path), "-o", str(tmp_path / "m.json"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "y_rad are NaN" in err and "first at row 123" in err


def test_too_few_samples(tmp_path, capsys):
    sc = load_scenario("excite", ["duration_s=0.3"])
    path = write_mcap(tmp_path / "short.mcap", sc, sc.cases[0])
    assert main(["train", str(path), "-o", str(tmp_path / "m.json"), "--no-progress"]) == 2
    assert "too few samples" in capsys.readouterr().err


def test_missing_channels_are_named(tmp_path, capsys, excite_runs):
    cyc = cycles_from_run(excite_runs[1][0])
    del cyc["u_n"]
    with pytest.raises(DataError, match=r"no channel u_n .*needs t_s, y_rad, u_n"):
        dataset_from_cycles([cyc])
    np.savez(tmp_path / "bad.npz", x=np.zeros((5, 2)))
    assert main(["train", str(tmp_path / "bad.npz"), "-o", str(tmp_path / "m.json")]) == 2
    assert "missing array(s) u, xdot2" in capsys.readouterr().err
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    assert main(["train", str(tmp_path / "junk.mcap"), "-o", str(tmp_path / "m.json")]) == 2
    assert "junk.mcap" in capsys.readouterr().err
    assert main(["train", str(tmp_path / "absent.mcap"), "-o", str(tmp_path / "m.json")]) == 2
    assert "no such log file" in capsys.readouterr().err


def test_bad_training_options_exit_2(tmp_path, data, capsys):
    data.save_npz(tmp_path / "d.npz")
    for extra, message in ((["--region", "1,0,-10,10"], "region[0]"), (["--dilations", "a..b"], "--dilations"),
                           (["--max-terms", "0"], "max_terms"), (["--input-scale", "1"], "--input-scale")):
        assert main(["train", str(tmp_path / "d.npz"), "-o", str(tmp_path / "m.json"), *extra]) == 2
        assert message in capsys.readouterr().err


def test_bad_dataset_options():
    with pytest.raises(DataError, match="method"):
        DatasetOptions(method="magic")
    with pytest.raises(DataError, match="decimate"):
        build_dataset([], DatasetOptions(decimate=0))
