"""The default view of a recording shows the action: a transient tab (the first seconds, where
the error is large) beside the whole run, y ranges that hold every peak, min/max aggregation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.cli import main as hil_main
from logs.reader import read_cycles
from logs.rerun_view import Extent, groups
from logs.testing import synthetic_records

PI6 = 'cases=[{name="pi/6", x0=[0.5235987755982988, 0.0]}]'


def blueprint_of(rrd: Path) -> dict:
    """What the file's blueprint says: tab names, the active tab, time spans and y ranges of its plots."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(rrd))
    stores = reader.blueprints()
    assert len(stores) == 1, "a recording file holds one blueprint (a second one hides the recording)"
    out: dict = {"tabs": {}, "active": None, "spans": [], "ranges": []}
    for ch in reader.stream(store=stores[0]):
        rb = ch.to_record_batch()
        cols = set(rb.schema.names)
        if "ContainerBlueprint:display_name" in cols:
            out["tabs"][ch.entity_path] = rb.column("ContainerBlueprint:display_name").to_pylist()[-1][0]
        if "ContainerBlueprint:active_tab" in cols:
            out["active"] = "/" + rb.column("ContainerBlueprint:active_tab").to_pylist()[-1][0]
        if "TimeAxis:view_range" in cols:
            r = rb.column("TimeAxis:view_range").to_pylist()[-1][0]
            out["spans"].append((r["start"] / 1e9, r["end"] / 1e9))
        if "ScalarAxis:range" in cols:
            out["ranges"].append(tuple(rb.column("ScalarAxis:range").to_pylist()[-1][0]))
    return out


@pytest.fixture(scope="module")
def part_a(tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("view")
    assert hil_main(["sim", "part-a", "--set", "duration_s=4", "--set", PI6, "--log", str(d / "a.mcap")]) == 0
    assert hil_main(["review", str(d / "a.mcap"), "--save", str(d / "a.rrd")]) == 0
    return d / "a.mcap", d / "a.rrd"


def test_default_view_opens_on_the_transient_with_a_whole_run_tab(part_a):
    log, rrd = part_a
    bp = blueprint_of(rrd)
    names = sorted(bp["tabs"].values())
    assert names[0].startswith("transient (0–") and names[1] == "whole run"
    assert bp["tabs"][bp["active"]].startswith("transient")
    c = read_cycles(log)
    err = np.abs(c["y_rad"] - c["yd_rad"])
    large = c["t_s"][err > 0.05 * err.max()]
    spans = set(bp["spans"])
    transient = min(spans, key=lambda s: s[1])
    assert transient[0] == 0 and large.max() < transient[1] < 1.0      # the whole transient, not the run
    assert (0.0, c["t_s"][-1]) in spans                                  # the whole run


def test_ranges_hold_every_peak(part_a):
    log, rrd = part_a
    c = read_cycles(log)
    bp = blueprint_of(rrd)
    u_lo, u_hi = float(np.min(np.r_[c["u_n"], c["u_a"]])), float(np.max(np.r_[c["u_n"], c["u_a"]]))
    assert u_lo < -1000                                                  # the -1058 N peak of Part A
    force = [r for r in bp["ranges"] if r[0] < -1000]
    assert len(force) == 2                                               # the force plot in both tabs
    assert all(lo <= u_lo and hi >= u_hi for lo, hi in force)
    x1 = c["x1_rad"]
    assert any(lo <= x1.min() and hi >= x1.max() and hi < 1 for lo, hi in bp["ranges"])   # the angle, no wider


def test_series_aggregate_min_max_so_zoomed_out_plots_keep_peaks(part_a):
    from rerun.chunk import RrdReader

    _, rrd = part_a
    policies = []
    for ch in RrdReader(str(rrd)).stream():
        rb = ch.to_record_batch()
        if "SeriesLines:aggregation_policy" in rb.schema.names:
            policies += rb.column("SeriesLines:aggregation_policy").to_pylist()
    import rerun as rr
    minmax = rr.components.AggregationPolicy.MinMax.value
    assert policies and all(p == [minmax] for p in policies)


def test_extent_finds_the_transient_from_the_error():
    from logs.rerun_view import records_to_columns

    recs = synthetic_records(3000, 2, 2, timing=False)
    c = records_to_columns(recs, 2, 2)
    t = c["t_s"]
    c["yd_rad"] = np.zeros_like(t)
    c["y_rad"] = 0.5 * np.exp(-t / 0.2)              # |e| < 5 % of its peak from t = 0.2 ln 20 = 0.6 s
    ex = Extent(groups(2, 2))
    for part in range(3):
        ex.update({k: v[part * 1000:(part + 1) * 1000] for k, v in c.items()}, False)
    start, end = ex.transient()
    assert start == 0 and end == pytest.approx(2 * 0.2 * np.log(20), abs=2e-3)
    lo, hi = ex.ranges(start, end)["/angle"]
    assert lo <= 0 and hi >= 0.5
