"""The factorial study (issue 14): its small version runs end to end on the sweep engine, every
condition of the design produces rows, and the report's numbers are the rows'."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hil.studies.factorial import load_study, small, evaluation_specs, method_sets, rate_sets
from hil.studies.factorial_report import TRIO, pair_test, read_rows_csv, write_study_report
from hil.studies.sweep import make_points


def test_the_shipped_study_parses_and_every_point_is_valid():
    study = load_study()
    assert len(study.gains) == 3 and len(study.seeds) >= 5 and study.tuning_seed not in study.seeds
    specs = evaluation_specs(study, {})
    # every prior level appears at the full gain set, the fraction's four (observer, limit) pairs for the AFWNC
    names = {s.name for s in specs}
    for p in study.priors:
        assert f"factorial-paper-afwnc-{p}" in names and f"factorial-paper-bench-{p}" in names
    assert study.conditions == ["measured/off", "zero/on", "measured/on", "zero/off"]
    pts = make_points(next(s for s in specs if s.name == "factorial-paper-afwnc-exact"))
    assert len(pts) == 4 * len(study.seeds)
    # the equal tuning budget scales each method's own learning rates
    assert rate_sets("afwnc", 10.0) == ["controller.afwnc.gamma_f=200.0", "controller.afwnc.gamma_g=20.0"]
    assert 'controller.hafc.form="published"' in method_sets("hafc-published", 1.0)


def test_pair_test_is_the_exact_paired_wilcoxon():
    a = {s: 1.0 + s for s in range(5)}
    b = {s: 2.0 + s * 1.1 for s in range(5)}
    t = pair_test(a, b)
    assert t["n"] == 5 and t["less"] == 5 and t["p"] == pytest.approx(0.0625) == t["p_min"]


@pytest.mark.slow
def test_small_study_every_condition_has_rows_and_the_report_is_the_rows(tmp_path):
    from hil.cli import main

    out, docs = tmp_path / "study", tmp_path / "docs"
    assert main(["sweep", "study", "--small", "--executor", "serial", "--quiet", "--out", str(out)]) == 0
    report_path = write_study_report(out, docs, with_errors=False)
    rows = read_rows_csv(docs / "rows.csv")
    study = small(load_study())
    # every method x condition of the small design produced its row, stable
    got = {(r["method"], r["prior"], r["condition"]) for r in rows}
    want = {("afwnc", p, c) for p in study.priors for c in study.conditions}
    want |= {(m, p, "measured/off") for m in ("hafc", "afnc") for p in study.priors}
    want |= {(m, "n/a", "measured/on") for m in ("hafc-published", "afnc-published")}
    assert got == want and len(rows) == len(want)
    assert all(r["status"] == "stable" and r["ise_10s"] > 0 for r in rows)
    summary = json.loads((docs / "summary.json").read_text())["conditions"]
    keys = {(e["prior"], e["baseline"], e["condition"]) for e in summary}
    assert keys == {(p, "bench", "measured/off") for p in study.priors} | {
        (p, "published", "measured/on") for p in study.priors}
    text = report_path.read_text()
    for e in summary:   # the report's numbers are the rows'
        kind_of = {"afwnc": "afwnc", "hafc": "hafc" if e["baseline"] == "bench" else "hafc-published",
                   "afnc": "afnc" if e["baseline"] == "bench" else "afnc-published"}
        line = next(ln for ln in text.splitlines()
                    if ln.startswith(f"| {e['gains']} | {e['prior']} | {e['baseline']} | {e['condition']} |"))
        for kind in TRIO:
            prior = e["prior"] if kind_of[kind] in ("afwnc", "hafc", "afnc") else "n/a"
            v = [r["ise_10s"] for r in rows if r["method"] == kind_of[kind] and r["prior"] == prior
                 and r["condition"] == e["condition"]]
            assert e["methods"][kind]["ise_10s"]["mean"] == pytest.approx(float(np.mean(v)), rel=1e-12)
            assert f"{np.mean(v):.4g}" in line
