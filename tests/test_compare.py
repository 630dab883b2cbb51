"""hil compare: every table and figure from a short run, report.md numbers == results.json, --bus."""

import json
import math
import os
import subprocess
import sys

import pytest

from controller.model_file import load_model
from hil import compare

pytestmark = pytest.mark.slow   # every test runs comparison studies or hil compare processes

REQUIRED = {"controller", "scenario", "case", "x0", "force_limit_n", "ise_10s", "iae_10s", "ise_20s",
            "iae_20s", "max_abs_u", "settling_time_s", "step_us_median", "step_us_p99", "adapted_parameters"}
FIGURES = {"fig1_part_a_output.png", "fig1b_part_a_varying_output.png", "fig2_part_b_tracking.png",
           "fig2b_part_b_error.png", "fig3_phase_plane.png", "fig4_control_effort.png"}


def hil(*args):
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True)


def report_rows(text):
    """The extended Table 3 of report.md as dicts keyed like the JSON rows."""
    section = text.split("## Table 3 extended")[1].split("\n## ")[0]
    lines = [ln for ln in section.splitlines() if ln.startswith("| ")]
    head = [h.strip() for h in lines[0].strip("|").split("|")]
    assert head == [h for _, h in compare.ROW_COLUMNS]
    keys = [k for k, _ in compare.ROW_COLUMNS]
    return [dict(zip(keys, [c.strip() for c in ln.strip("|").split("|")])) for ln in lines[1:]]


def check_report_equals_json(out):
    summary = json.loads((out / "results.json").read_text())
    text = (out / "report.md").read_text()
    printed = report_rows(text)
    assert len(printed) == len(summary["rows"])
    for row, cells in zip(summary["rows"], printed):
        assert cells["controller"] == compare.LABELS[row["controller"]]
        assert cells["scenario"] == row["scenario"] and cells["case"] == row["case"]
        for key, _ in compare.ROW_COLUMNS[4:]:
            v = row[key]
            if v is None:
                assert cells[key] == "-"
            else:
                assert float(cells[key]) == v, (key, cells[key], v)   # the very same number
    return summary, text


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp")
    res = hil("compare", "--lockstep", "--duration", "0.4", "--out", str(out), "--json", "--jobs", "2")
    assert res.returncode == 0, res.stderr
    return out, res


def test_short_run_writes_every_table_and_figure(short_run):
    out, res = short_run
    summary = json.loads(res.stdout)
    assert summary == json.loads((out / "results.json").read_text())   # --json prints results.json
    rows = summary["rows"]
    # 3 controllers x (2 + 2 + 2 + 1 cases) x (no limit, 50 N)
    assert len(rows) == 42
    assert {r["controller"] for r in rows} == {"afwnc", "hafc", "afnc"}
    assert {r["scenario"] for r in rows} == {"part-a", "part-a-varying", "part-b", "fig-3"}
    assert {r["force_limit_n"] for r in rows} == {None, 50.0}
    for r in rows:
        assert REQUIRED <= set(r)
        assert r["ise_10s"] is None and r["max_abs_u"] > 0 and r["step_us_median"] > 0
        assert r["step_us_p99"] >= r["step_us_median"] and len(r["x0"]) == 2
    text = (out / "report.md").read_text()
    for heading in ("## Table 3: Part A", "## The paper's ordering", "## Table 3 extended",
                    "## Tables 1-2", "**Table 1: FWN for f(x)**", "**Table 2: FWN for g(x)**",
                    "## Settings of each controller", "## Figures"):
        assert heading in text
    assert "Not evaluated" in text   # a short run cannot order 10 s integrals
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
        assert f"]({name})" in text
    check_report_equals_json(out)


def test_ten_second_numbers_in_report_equal_results_json(tmp_path):
    res = hil("compare", "--controller", "afwnc", "--controller", "hafc", "--scenario", "part-a",
              "--duration", "10", "--out", str(tmp_path), "--jobs", "2")
    assert res.returncode == 0, res.stderr
    summary, text = check_report_equals_json(tmp_path)
    rows = summary["rows"]
    assert len(rows) == 8 and all(r["ise_10s"] is not None and r["ise_20s"] is None for r in rows)
    afwnc = next(r for r in rows if r["controller"] == "afwnc" and r["force_limit_n"] is None
                 and r["case"] == "x0=[pi/6, 0]")
    # the comparison reports what the lockstep runner computes for that controller and case
    from hil.config import load_scenario, make_controller
    from hil.lockstep import run_case
    sc = load_scenario("part-a", ["duration_s=10"])
    m = run_case(sc, sc.cases[0], make_controller(sc)).metrics
    assert (afwnc["ise_10s"], afwnc["iae_10s"]) == pytest.approx((m.ise_10s, m.iae_10s), rel=1e-4)
    # Table 3 beside the paper prints the same numbers as the rows
    t3 = text.split("## Table 3: Part A")[1].split("\n## ")[0]
    assert f"| {compare.LABELS['afwnc']} | none | 0.0084 | 0.034 | {afwnc['ise_10s']!r} | {afwnc['iae_10s']!r} |" in t3
    # the verdict follows from the orderings in results.json, whichever way they come out
    paper = summary["paper_ordering"]
    reproduced = all(order == [k for k in paper if k in order]
                     for per_case in summary["ordering_part_a"].values() for order in per_case.values())
    assert f"Reproduced in every Part A case and metric: **{'yes' if reproduced else 'no'}**" in text
    assert set(summary["ordering_part_a"]) == {"none:ise_10s", "none:iae_10s", "50N:ise_10s", "50N:iae_10s"}
    assert summary["rows"][0]["adapted_parameters"] == load_model().f.n_rules + load_model().g.n_rules
    assert {r["adapted_parameters"] for r in rows if r["controller"] == "hafc"} == {147}


@pytest.mark.skipif(os.path.exists("/sys/class/net/vcan0"), reason="this kernel has vcan0")
def test_bus_auto_without_vcan_is_a_clear_error(tmp_path):
    res = subprocess.run([sys.executable, "-m", "hil", "compare", "--bus", "auto", "--out", str(tmp_path)],
                         capture_output=True, text=True, env={k: v for k, v in os.environ.items() if k != "HIL_BUS"})
    assert res.returncode == 2
    assert "vcan0" in res.stderr and "--bus INTERFACE:CHANNEL" in res.stderr
    assert not (tmp_path / "report.md").exists()


@pytest.mark.vcan
def test_bus_runs_give_the_lockstep_numbers(tmp_path):
    """--bus socketcan:vcan0: emulator and controller processes per case, same numbers as in-process."""
    args = ["--controller", "hafc", "--controller", "afnc", "--scenario", "fig-3", "--duration", "0.3",
            "--json"]
    bus = hil("compare", "--bus", "socketcan:vcan0", "--out", str(tmp_path / "bus"), *args)
    assert bus.returncode == 0, bus.stderr
    local = hil("compare", "--lockstep", "--out", str(tmp_path / "local"), *args)
    assert local.returncode == 0, local.stderr
    a, b = json.loads(bus.stdout), json.loads(local.stdout)
    assert a["run"]["mode"] == "bus" and a["run"]["bus"] == "socketcan:vcan0"
    assert len(a["rows"]) == len(b["rows"]) == 4
    for ra, rb in zip(a["rows"], b["rows"]):
        for key in ("controller", "case", "force_limit_n", "max_abs_u", "settling_time_s", "overshoot_rad"):
            assert ra[key] == rb[key], key
    check_report_equals_json(tmp_path / "bus")


def test_bad_options_exit_2(tmp_path):
    assert hil("compare", "--controller", "pid", "--out", str(tmp_path)).returncode == 2
    res = hil("compare", "--duration", "-1", "--out", str(tmp_path))
    assert res.returncode == 2 and "--duration must be > 0" in res.stderr
    assert hil("compare", "--lockstep", "--bus", "x").returncode == 2


def test_designed_error_dynamics_matches_the_closed_form():
    x0 = math.pi / 6
    ise, iae = compare.designed_error_dynamics((-50.0, -50.0), (x0, 0.0), 1e-5, 2.0)
    assert ise == pytest.approx(5 * x0 * x0 / 200, rel=1e-3) and iae == pytest.approx(2 * x0 / 50, rel=1e-3)


def test_timed_controller_times_every_step():
    from hil.config import load_scenario, make_controller
    from hil.lockstep import run_case

    sc = load_scenario("part-a", ["duration_s=0.2", "controller.kind=hafc"])
    inner = make_controller(sc)
    ctl = compare.TimedController(inner, sc.steps)
    a = run_case(sc, sc.cases[0], ctl)
    b = run_case(sc, sc.cases[0], inner)
    assert ctl.count == sc.steps and (ctl.step_ns > 0).all()
    assert (a.u == b.u).all()   # timing does not touch the control
