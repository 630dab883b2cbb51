"""hil replay: bit-identical on the golden log and on fresh logs; a changed gain or a changed
logged value fails at the right cycle and field; logs that cannot be replayed exit 2.

The golden log tests/golden/part-a-00-2s.mcap guards the controller against unintended change;
regenerate it with `python -m logs.golden` only when a change of the numbers is intended
(tests/golden/README.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main as hil_main
from logs.reader import read_cycles

GOLDEN = Path(__file__).resolve().parent / "golden" / "part-a-00-2s.mcap"
ONE = 'cases=[{name="one", x0=[0.4, 0.0]}]'


def test_golden_log_replays_bit_identically(capsys):
    assert GOLDEN.stat().st_size < 400_000
    rc = hil_main(["replay", str(GOLDEN)])
    out = capsys.readouterr()
    assert rc == 0, out.out + out.err
    assert "bit-identical: 2000 of 2000 cycles" in out.out
    assert "observer design: the log's" in out.out


@pytest.mark.slow
def test_golden_log_replays_bit_identically_with_other_blas_kernels():
    """The observer design (P of (15), expm) comes from OpenBLAS, whose kernels are chosen per CPU
    and differ in the last bits (Haswell and Prescott kernels differ in P here): replay runs the
    design the log carries, so another CPU's kernels still replay bit for bit."""
    import os
    import subprocess
    import sys

    for core in ("Prescott", "Haswell"):
        r = subprocess.run([sys.executable, "-m", "hil", "replay", "--json", str(GOLDEN)], capture_output=True,
                           text=True, env=dict(os.environ, OPENBLAS_CORETYPE=core))
        assert r.returncode == 0, r.stdout + r.stderr
        d = json.loads(r.stdout)
        assert d["identical"] and d["design_from_log"] and d["cycles_compared"] == 2000, d


def _record_with_design(path: Path, design) -> None:
    from controller.model_file import load_model, model_to_dict
    from controller.observer import design_to_dict
    from hil.config import load_scenario, make_controller
    from hil.lockstep import run_case
    from logs.recorder import Recorder, theta_widths

    sc = load_scenario("part-a", ["duration_s=0.5"])
    ctl = make_controller(sc, None, design)
    n_f, n_g = theta_widths(ctl, float(sc.cases[0].x0[0]))
    with Recorder(path, config_doc=sc.raw, model_doc=model_to_dict(load_model(None)), controller_kind="afwnc",
                  design_doc=design_to_dict(ctl.obs), n_theta_f=n_f, n_theta_g=n_g, on_full="block") as rec:
        run_case(sc, sc.cases[0], ctl, sink=rec.cycle)


def test_replay_runs_the_logged_design_and_reports_a_fresh_one_that_differs(tmp_path, capsys):
    """A run whose design came out 1 ulp different (as on another CPU) replays bit-identically
    with the design it carries, and the report says that a fresh design here differs."""
    import dataclasses

    from controller.observer import design_for
    from hil.config import load_scenario

    here = design_for(load_scenario("part-a").controller.params)
    other = dataclasses.replace(here, P=((np.nextafter(here.P[0][0], np.inf), here.P[0][1]), here.P[1]),
                                bp=(np.nextafter(here.bp[0], -np.inf), here.bp[1]))
    p = tmp_path / "other-cpu.mcap"
    _record_with_design(p, other)
    capsys.readouterr()
    assert hil_main(["replay", "--json", str(p)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["identical"] and d["design_from_log"] and d["fresh_design_differs"] == ["P", "bp"]
    assert hil_main(["replay", str(p)]) == 0
    assert "a fresh design on this machine differs in P, bp" in capsys.readouterr().out
    # the same cycles without the design (as in an old log): a fresh design here is used, and the
    # replay differs, first in s = B^T P e (where bp enters)
    from logs.reader import read_run_info
    from logs.recorder import Recorder
    from logs.testing import columns_to_records

    info = read_run_info(p)
    bare = tmp_path / "no-design.mcap"
    with Recorder(bare, config_doc=info.config_doc, model_doc=info.model_doc, controller_kind="afwnc",
                  n_theta_f=info.n_theta_f, n_theta_g=info.n_theta_g, on_full="block") as rec:
        for r in columns_to_records(read_cycles(p)):
            rec.cycle(r)
    capsys.readouterr()
    assert hil_main(["replay", "--json", str(bare)]) == 1
    d = json.loads(capsys.readouterr().out)
    assert not d["design_from_log"] and d["fresh_design_differs"] is None
    assert d["first_difference"]["field"] in ("u_a", "s", "u_n"), d["first_difference"]


@pytest.fixture(scope="module")
def fresh(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("replay") / "b.mcap"
    assert hil_main(["sim", "part-b", "--set", "duration_s=3", "--set", ONE, "--set",
                     "controller.force_limit_n=40", "--log", str(p)]) == 0
    return p


def test_fresh_log_replays_bit_identically(fresh, capsys):
    capsys.readouterr()
    assert hil_main(["replay", "--json", str(fresh)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["identical"] and d["cycles_compared"] == 3000 and d["first_difference"] is None


def test_changed_adaptation_gain_fails_where_theta_first_moves(fresh, capsys):
    """gamma_f only matters once theta_f is updated: the first cycle whose logged theta_f differs
    from the previous one (or from theta0) is where the replay must first differ."""
    cols = read_cycles(fresh)
    tf = cols["theta_f"]
    theta0 = np.ones(tf.shape[1])          # the default model's theta0
    moved = np.any(np.vstack([theta0, tf[:-1]]) != tf, axis=1)
    expected = int(np.argmax(moved))
    assert moved[expected]
    capsys.readouterr()
    assert hil_main(["replay", "--json", str(fresh), "--set", "controller.afwnc.gamma_f=20.5"]) == 1
    d = json.loads(capsys.readouterr().out)["first_difference"]
    assert d["cycle"] == expected and d["field"].startswith("theta_f[")
    # the command differs from the next cycle on
    assert hil_main(["replay", str(fresh), "--set", "controller.afwnc.gamma_f=20.5"]) == 1
    assert f"DIFFERENT at cycle {expected} " in capsys.readouterr().out


def test_changed_feedback_gain_fails_at_cycle_0_on_the_command(fresh, capsys):
    capsys.readouterr()
    assert hil_main(["replay", "--json", str(fresh), "--set", "controller.afwnc.controller_poles=[-40.0, -50.0]"]) == 1
    d = json.loads(capsys.readouterr().out)["first_difference"]
    assert d["cycle"] == 0 and d["field"] == "u_n" and "u_c_n" in d["also"]


def test_a_changed_logged_command_is_found(fresh, tmp_path, capsys):
    """Tamper with one logged command (cycle 1234): replay names exactly that cycle and field."""
    from logs.reader import read_run_info
    from logs.recorder import Recorder
    from logs.testing import columns_to_records

    cols = read_cycles(fresh)
    info = read_run_info(fresh)
    cols["u_n"] = cols["u_n"].copy()
    cols["u_n"][1234] = np.nextafter(cols["u_n"][1234], np.inf)      # one ulp
    p = tmp_path / "tampered.mcap"
    with Recorder(p, config_doc=info.config_doc, model_doc=info.model_doc, controller_kind=info.controller_kind,
                  n_theta_f=info.n_theta_f, n_theta_g=info.n_theta_g, on_full="block") as rec:
        for r in columns_to_records(cols):
            rec.cycle(r)
    capsys.readouterr()
    assert hil_main(["replay", "--json", str(p)]) == 1
    d = json.loads(capsys.readouterr().out)["first_difference"]
    assert d["cycle"] == 1234 and d["field"] == "u_n" and d["also"] == []
    assert d["logged"] == float(cols["u_n"][1234]) and d["replayed"] != d["logged"]


def test_a_gap_from_dropped_cycles_exits_2(fresh, tmp_path, capsys):
    from logs.reader import read_run_info
    from logs.recorder import Recorder
    from logs.testing import columns_to_records

    cols = read_cycles(fresh)
    info = read_run_info(fresh)
    p = tmp_path / "gap.mcap"
    with Recorder(p, config_doc=info.config_doc, model_doc=info.model_doc, controller_kind=info.controller_kind,
                  n_theta_f=info.n_theta_f, n_theta_g=info.n_theta_g, on_full="block") as rec:
        for r in columns_to_records(cols):
            if r.cycle != 500:
                rec.cycle(r)
    capsys.readouterr()
    assert hil_main(["replay", str(p)]) == 2
    err = capsys.readouterr().err
    assert "cycles 0..499 replay bit-identically" in err and "dropped" in err


def test_replay_with_a_model_file(fresh, tmp_path, capsys):
    """--model: the same model from a file replays identically; a changed one does not."""
    from logs.reader import read_run_info

    doc = read_run_info(fresh).model_doc
    same = tmp_path / "same.json"
    same.write_text(json.dumps(doc))
    assert hil_main(["replay", str(fresh), "--model", str(same)]) == 0
    doc["networks"]["f"]["rules"][0]["theta0"] = 1.01
    other = tmp_path / "other.json"
    other.write_text(json.dumps(doc))
    assert hil_main(["replay", str(fresh), "--model", str(other)]) == 1


@pytest.mark.slow
@pytest.mark.parametrize("block,cycle", [(100, 2500), (100, 1600), (7, 13)])
def test_replay_streams_in_batches(fresh, tmp_path, capsys, monkeypatch, block, cycle):
    """Replay reads the log in batches (bounded memory): differences and gaps are found at the
    same cycle wherever the batch boundaries fall."""
    import logs.replay
    from logs.reader import read_run_info
    from logs.recorder import Recorder
    from logs.testing import columns_to_records

    monkeypatch.setattr(logs.replay, "BLOCK", block)
    assert hil_main(["replay", str(fresh)]) == 0
    cols = read_cycles(fresh)
    info = read_run_info(fresh)
    cols["u_n"] = cols["u_n"].copy()
    cols["u_n"][cycle] = -cols["u_n"][cycle]
    opts = dict(config_doc=info.config_doc, model_doc=info.model_doc, controller_kind=info.controller_kind,
                n_theta_f=info.n_theta_f, n_theta_g=info.n_theta_g, on_full="block")
    p = tmp_path / "t.mcap"
    with Recorder(p, **opts) as rec:
        for r in columns_to_records(cols):
            rec.cycle(r)
    capsys.readouterr()
    assert hil_main(["replay", "--json", str(p)]) == 1
    d = json.loads(capsys.readouterr().out)
    assert d["first_difference"]["cycle"] == cycle and d["cycles_compared"] == cycle + 1
    g = tmp_path / "g.mcap"
    with Recorder(g, **opts) as rec:
        for r in columns_to_records(read_cycles(fresh)):
            if r.cycle != cycle:
                rec.cycle(r)
    assert hil_main(["replay", str(g)]) == 2
    assert f"cycles 0..{cycle - 1} replay bit-identically" in capsys.readouterr().err
