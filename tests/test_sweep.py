"""hil sweep: spec parsing, points, status, resume, executors' bit-identity, report, CLI."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from hil.cli import main
from hil.config import load_scenario
from hil.errors import ConfigError, HilError
from hil.studies.executors import LocalPool, SerialExecutor, make_executor
from hil.studies.sweep import load_spec, make_points, parse_spec, run_point, run_sweep
from hil.studies.sweep_report import write_report

SHORT = ["duration_s=0.5"]       # half a second per point: the suite stays fast


def spec_doc(**axes):
    return {"name": "t", "scenario": "part-a", "set": list(SHORT), "cases": [0],
            "axes": axes or {"x0[0]": {"grid": [0.1, 0.3, 2]}}}


def no_wall(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


# ---------------------------------------------------------------- spec and points

@pytest.mark.parametrize("doc, words", [
    ({"scenario": "part-a", "axes": {"plant.m": {"values": [0.1]}}, "bogus": 1}, ["bogus"]),
    ({"scenario": "nope", "axes": {"plant.m": {"values": [0.1]}}}, ["nope"]),
    ({"scenario": "part-a", "axes": {"plant.m": {"grid": [0.1, 0.2]}}}, ['axes."plant.m".grid', "[0.1, 0.2]"]),
    ({"scenario": "part-a", "axes": {"plant.m": {"lhs": [0.2, 0.1]}}, "samples": 4}, ["low < high"]),
    ({"scenario": "part-a", "axes": {"plant.m": {"lhs": [0.1, 0.2]}}}, ["samples"]),
    ({"scenario": "part-a", "axes": {"plant.m": {"values": [0.1], "grid": [0, 1, 2]}}}, ["exactly one"]),
    ({"scenario": "part-a", "axes": {}}, ["at least one axis"]),
])
def test_bad_specs_name_the_key_and_value(doc, words):
    with pytest.raises(ConfigError) as e:
        make_points(parse_spec(doc))
    for w in words:
        assert w in str(e.value)


def test_a_bad_axis_value_stops_before_anything_runs():
    with pytest.raises(ConfigError, match=r'axes."plant.m" = -0.1: .*plant.m'):
        make_points(parse_spec(spec_doc(**{"plant.m": {"values": [0.1, -0.1]}})))
    with pytest.raises(ConfigError, match="plant.bogus"):
        make_points(parse_spec(spec_doc(**{"plant.bogus": {"values": [1.0]}})))


def test_grid_points_in_order_each_one_run_of_one_case():
    spec = parse_spec(spec_doc(**{"controller.kind": {"values": ["afwnc", "hafc"]},
                                  "x0[0]": {"grid": [0.1, 0.3, 3]}}))
    pts = make_points(spec)
    assert [(dict(p.settings)["controller.kind"], dict(p.settings)["x0[0]"]) for p in pts] == [
        (k, x) for k in ("afwnc", "hafc") for x in (0.1, 0.2, 0.3)]
    sc = load_scenario(pts[4].scenario, list(pts[4].sets))   # the point's own --set items rebuild it
    assert sc.controller.kind == "hafc" and sc.cases[0].x0 == (0.2, 0.0) and len(sc.cases) == 1
    assert sc.duration_s == 0.5


def test_latin_hypercube_is_seeded_and_stratified():
    axes = {"plant.m": {"lhs": [0.05, 0.15]}, "plant.l": {"lhs": [0.25, 0.75]}}
    doc = {**spec_doc(**axes), "samples": 8, "seed": 3}
    a, b = make_points(parse_spec(doc)), make_points(parse_spec(doc))
    assert [p.sets for p in a] == [p.sets for p in b]
    c = make_points(parse_spec({**doc, "seed": 4}))
    assert [p.sets for p in a] != [p.sets for p in c]
    for key, (lo, hi) in (("plant.m", (0.05, 0.15)), ("plant.l", (0.25, 0.75))):
        v = np.array([dict(p.settings)[key] for p in a])
        bins = np.floor((v - lo) / (hi - lo) * 8).astype(int)
        assert sorted(bins) == list(range(8))      # one sample in each of the 8 strata


def test_random_samples_within_bounds_and_shared_by_every_grid_point():
    doc = {**spec_doc(**{"controller.kind": {"values": ["afwnc", "hafc"]}, "plant.m": {"random": [0.05, 0.15]}}),
           "samples": 5}
    pts = make_points(parse_spec(doc))
    m = [dict(p.settings)["plant.m"] for p in pts]
    assert len(pts) == 10 and m[:5] == m[5:] and all(0.05 <= v <= 0.15 for v in m)


def test_x0_pairs_axis():
    pts = make_points(parse_spec(spec_doc(x0={"values": [[0.1, 0.5], [-0.2, 0.0]]})))
    assert [(dict(p.settings)["x0[0]"], dict(p.settings)["x0[1]"]) for p in pts] == [(0.1, 0.5), (-0.2, 0.0)]


# ---------------------------------------------------------------- status

def test_a_failing_point_is_its_row():
    # each value is valid alone; together 2 rho^2 = 0.08 <= r = 0.4, which the Riccati design refuses
    spec = parse_spec(spec_doc(**{"controller.afwnc.r": {"values": [0.05, 0.4]},
                                  "controller.afwnc.rho": {"values": [0.5, 0.2]}}))
    rows = [run_point(t) for t in make_points(spec)]
    assert [r["status"] for r in rows[:3]] == ["stable"] * 3
    assert rows[3]["status"] == "fault" and "rho" in rows[3]["status_detail"] and rows[3]["ise_10s"] is None
    assert rows[3]["wall_s"] >= 0


def test_rows_hold_the_metrics_of_hil_sim_json(capsys):
    t = make_points(parse_spec(spec_doc(**{"x0[0]": {"values": [0.25]}})))[0]
    row = run_point(t)
    assert main(["sim", t.scenario, "--no-log", "--json"] + [a for s in t.sets for a in ("--set", s)]) == 0
    case = json.loads(capsys.readouterr().out)["cases"][0]
    for k in ("ise_10s", "iae_10s", "ise_20s", "iae_20s", "max_abs_u", "settling_time_s", "status"):
        assert row[k] == case[k]
    assert row["status"] == "stable" and row["status_detail"] is None


# ---------------------------------------------------------------- sweeps, resume, executors

def small_spec():
    return parse_spec(spec_doc(**{"controller.kind": {"values": ["afwnc", "hafc"]},
                                  "x0[0]": {"grid": [0.2, 1.6, 3]}}))


def test_stopped_sweep_skips_what_it_ran(tmp_path):
    spec = small_spec()
    ref = run_sweep(spec, tmp_path / "ref", SerialExecutor(), show_progress=False)
    assert ref.ran == 6 and {r["status"] for r in ref.rows} >= {"stable"} and len({r["status"] for r in ref.rows}) > 1

    def stop_after_two(done, total):
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, tmp_path / "resumed", SerialExecutor(), progress=stop_after_two,
                  show_progress=False, flush_every_s=1e9)
    assert not (tmp_path / "resumed" / "results.parquet").exists()
    assert sum(pq.read_table(p).num_rows for p in (tmp_path / "resumed" / "parts").glob("*.parquet")) == 2
    # the maps of a stopped sweep: the rows so far, said to be partial
    partial = write_report(tmp_path / "resumed", tmp_path / "partial", metric="max_abs_u", worst=1)
    assert "**Partial**: 2 of 6 points so far" in partial.report.read_text()
    again = run_sweep(spec, tmp_path / "resumed", SerialExecutor(), show_progress=False)
    assert (again.ran, again.reused) == (4, 2)
    assert no_wall(again.rows) == no_wall(ref.rows)
    assert no_wall(pq.read_table(again.results_path).to_pylist()) == no_wall(ref.rows)
    done = run_sweep(spec, tmp_path / "resumed", SerialExecutor(), show_progress=False)
    assert (done.ran, done.reused) == (0, 6)
    summary = json.loads(again.summary_path.read_text())
    assert summary["points"] == 6 and sum(summary["status"].values()) == 6


def test_local_pool_rows_equal_serial_rows(tmp_path):
    spec = small_spec()
    serial = run_sweep(spec, tmp_path / "s", SerialExecutor(), show_progress=False)
    pool = LocalPool(2)
    try:
        local = run_sweep(spec, tmp_path / "l", pool, show_progress=False)
    finally:
        pool.close()
    assert no_wall(local.rows) == no_wall(serial.rows)


def test_bus_runs_give_the_rows_of_the_in_process_runs_on_every_actuator(tmp_path):
    """bus = "virtual": both CAN nodes of each actuator kind over python-can, one point each;
    lockstep over a bus is bit-identical to the in-process run, so the rows are too (the point
    ids differ: a grown sweep never mixes the two)."""
    axes = {"actuator.kind": {"values": ["bench", "cia402", "odrive", "moteus"]},
            "x0[0]": {"values": [0.3, 1.4]}}
    inproc = run_sweep(parse_spec(spec_doc(**axes)), tmp_path / "n", SerialExecutor(), show_progress=False)
    bus = run_sweep(parse_spec({**spec_doc(**axes), "bus": "virtual"}), tmp_path / "v", SerialExecutor(),
                    show_progress=False)
    assert len(bus.rows) == 8 and {r["status"] for r in bus.rows} >= {"stable"}

    def rows(r):
        return [{k: v for k, v in x.items() if k not in ("wall_s", "point_id")} for x in r.rows]
    assert rows(bus) == rows(inproc)
    assert not {r["point_id"] for r in bus.rows} & {r["point_id"] for r in inproc.rows}
    with pytest.raises(ConfigError, match="bus must be one of none, virtual, got 'vcan0'"):
        parse_spec({**spec_doc(), "bus": "vcan0"})


@pytest.mark.slow
def test_ray_local_rows_equal_local_pool_rows_bit_for_bit(tmp_path):
    pytest.importorskip("ray")
    spec = small_spec()
    pool = LocalPool(2)
    try:
        local = run_sweep(spec, tmp_path / "l", pool, show_progress=False)
    finally:
        pool.close()
    ray_ex = make_executor("ray", 2)
    try:
        assert ray_ex.name == "ray"
        on_ray = run_sweep(spec, tmp_path / "r", ray_ex, show_progress=False)
    finally:
        ray_ex.close()
    a = pq.read_table(local.results_path).drop(["wall_s"])
    b = pq.read_table(on_ray.results_path).drop(["wall_s"])
    assert a.equals(b) and a.num_rows == 6


def test_executor_ray_without_ray_says_how_to_get_it(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)       # import ray -> ImportError
    spec = tmp_path / "s.toml"
    spec.write_text('scenario = "part-a"\nset = ["duration_s=0.5"]\n[axes."plant.m"]\nvalues = [0.1]\n')
    assert main(["sweep", str(spec), "--executor", "ray", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "pip install 'hil[ray]'" in err and "Traceback" not in err


def test_cli_bad_spec_exit_2(tmp_path, capsys):
    spec = tmp_path / "s.toml"
    spec.write_text('scenario = "part-a"\n[axes."plant.m"]\nvalues = [0.1, -3.0]\n')
    assert main(["sweep", str(spec), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "plant.m" in err and "-3.0" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()
    assert main(["sweep", "report", str(tmp_path / "missing.parquet")]) == 2


# ---------------------------------------------------------------- report and the CLI end to end

def test_cli_sweep_then_report_maps_and_rerun_commands(tmp_path, capsys):
    spec = tmp_path / "region.toml"
    spec.write_text('name = "region"\nscenario = "part-a"\nset = ["duration_s=0.5"]\ncases = [0]\n'
                    '[axes."controller.kind"]\nvalues = ["afwnc", "hafc"]\n'
                    '[axes."x0[0]"]\ngrid = [-1.6, 1.6, 3]\n[axes."x0[1]"]\ngrid = [-1.0, 1.0, 2]\n')
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--jobs", "2", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["points"] == 12 and summary["executor"] == "local"
    assert main(["sweep", "report", str(out / "results.parquet"), "--metric", "iae_10s"]) == 0
    assert "No heatmap: --metric iae_10s: no stable run has a value" in (out / "report.md").read_text()  # 0.5 s runs
    capsys.readouterr()
    assert main(["sweep", "report", str(out / "results.parquet"), "--metric", "max_abs_u", "--worst", "3"]) == 0
    capsys.readouterr()
    for name in ("heatmap.png", "stable_region.png", "distributions.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "report.md").read_text()
    assert "![stable_region](stable_region.png)" in md and "## The 3 worst points" in md
    # the first worst point's command re-runs exactly that point and records its log
    cmd = md.split("```sh\n")[1].split("\n```")[0]
    import shlex
    argv = shlex.split(cmd)
    assert argv[:2] == ["hil", "sim"]
    rows = pq.read_table(out / "results.parquet").to_pylist()
    idx = int(md.split("Point ")[1].split(" ")[0])
    assert main(argv[1:] + ["--json"]) == (0 if rows[idx]["status"] == "stable" else 1)
    case = json.loads(capsys.readouterr().out)["cases"][0]
    assert (case["max_abs_u"], case["status"]) == (rows[idx]["max_abs_u"], rows[idx]["status"])
    assert Path(argv[-1]).is_file()


def test_shipped_sweeps_parse():
    for name in ("part-a-region", "mass-length"):
        pts = make_points(load_spec(name))
        kinds = {dict(p.settings)["controller.kind"] for p in pts}
        assert kinds == {"afwnc", "hafc", "afnc"} and len(pts) >= 100
    m = [dict(p.settings)["plant.m"] for p in make_points(load_spec("mass-length"))]
    assert math.isclose(min(m), 0.05) and math.isclose(max(m), 0.15)


def test_results_file_must_be_a_sweep(tmp_path):
    import pyarrow as pa
    p = tmp_path / "x.parquet"
    pq.write_table(pa.table({"a": [1]}), p)
    with pytest.raises(HilError, match="not a sweep results file"):
        write_report(p)


def test_results_of_another_sweep_are_not_overwritten(tmp_path):
    one = parse_spec({**spec_doc(**{"x0[0]": {"values": [0.1]}}), "name": "one"})
    run_sweep(one, tmp_path, SerialExecutor(), show_progress=False)
    other = parse_spec({**spec_doc(**{"x0[0]": {"values": [0.2]}}), "name": "other"})
    with pytest.raises(ConfigError, match="holds the results of sweep 'one'"):
        run_sweep(other, tmp_path, SerialExecutor(), show_progress=False)
    assert pq.read_table(tmp_path / "results.parquet").num_rows == 1
