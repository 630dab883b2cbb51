"""The factorial study's report: per condition mean and spread of ISE, IAE and max |u| per method,
paired tests over the noise seeds, the two figures, and the conclusion's numbers.

write_study_report(study dir, docs dir) writes to docs dir:
  rows.csv           every evaluation row used (method, gains, prior, condition, seed, metrics, status)
  summary.json       the per-condition statistics the report prints (recomputable from rows.csv)
  ordering.png       ISE of each method relative to the AFWNC, per condition
  ise_vs_prior.png   mean ISE against the RMS error of each method's initial f_hat
  report.md          the tables and the conclusion (only what the rows show)
Statistics: mean and sample standard deviation over seeds; the paired test is scipy.stats.wilcoxon
(two-sided, exact) on the ISE differences of two methods paired by seed.  With n seeds the
smallest p it can give is 2 / 2^n (0.0625 for 5): a pair is called ordered in a condition when
every seed agrees in sign (p at that minimum), else not separated.
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from hil.studies.factorial import METHODS, NO_PRIOR, STUDY_FILE, load_study, study_rows

METRIC_KEYS = ("ise_10s", "iae_10s", "max_abs_u")
COLUMNS = ("method", "gains", "prior", "condition", "sensor.seed", "ise_10s", "iae_10s", "max_abs_u", "status")
TRIO = ("afwnc", "hafc", "afnc")
LABEL = {"afwnc": "AFWNC", "hafc": "HAFC", "afnc": "AFNC"}
PAPER = ("afwnc", "hafc", "afnc")


def _baseline(method: str) -> tuple[str, str]:
    """(kind, baseline form) of a method; the AFWNC's form is 'n/a'."""
    kind, form = METHODS[method]
    return kind, form or NO_PRIOR


def conditions(rows: list[dict[str, Any]]) -> dict[tuple[str, str, str, str], dict[str, list[dict[str, Any]]]]:
    """(gains, prior, baseline, condition) -> {kind: rows by seed}, for every condition that has all three.

    The AFWNC has no baseline factor: its rows serve both baseline forms; a published baseline
    reads no model file: its rows (prior n/a) serve every prior level of the AFWNC.
    """
    afwnc = defaultdict(list)
    base: dict[tuple[str, str, str, str], dict[str, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        kind, form = _baseline(r["method"])
        if kind == "afwnc":
            afwnc[(r["gains"], r["prior"], r["condition"])].append(r)
        else:
            base[(r["gains"], r["prior"], form, r["condition"])][kind].append(r)
    out = {}
    for (g, p, c), a_rows in afwnc.items():
        for form in ("bench", "published"):
            b = base.get((g, p if form == "bench" else NO_PRIOR, form, c))
            if b and "hafc" in b and "afnc" in b:
                out[(g, p, form, c)] = {"afwnc": a_rows, "hafc": b["hafc"], "afnc": b["afnc"]}
    return dict(sorted(out.items()))


def _by_seed(rs: list[dict[str, Any]], key: str) -> dict[int, float]:
    return {int(r["sensor.seed"]): (float(r[key]) if r[key] is not None and r["status"] != "fault" else math.nan)
            for r in rs}


def pair_test(a: dict[int, float], b: dict[int, float]) -> dict[str, Any]:
    """Paired two-sided exact Wilcoxon on a - b over the common seeds; the sign agreement."""
    from scipy.stats import wilcoxon

    seeds = sorted(set(a) & set(b))
    d = np.array([a[s] - b[s] for s in seeds])
    d = d[np.isfinite(d)]
    n = len(d)
    out: dict[str, Any] = {"n": n, "p": None, "p_min": 2.0 / 2 ** n if n else None,
                           "less": int((d < 0).sum()), "greater": int((d > 0).sum())}
    if n and np.any(d != 0):
        out["p"] = float(wilcoxon(d, alternative="two-sided", method="exact").pvalue) if n >= 1 else None
    return out


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One entry per condition: per kind mean/sd/n of each metric and statuses; per pair the test; the ordering."""
    out = []
    for (g, p, form, c), by_kind in conditions(rows).items():
        entry: dict[str, Any] = {"gains": g, "prior": p, "baseline": form, "condition": c, "methods": {}, "pairs": {}}
        for kind in TRIO:
            rs = by_kind[kind]
            m: dict[str, Any] = {"n": len(rs), "not_stable": sum(r["status"] != "stable" for r in rs)}
            for key in METRIC_KEYS:
                v = np.array([r[key] for r in rs if r[key] is not None], float)
                m[key] = {"mean": float(v.mean()) if len(v) else None,
                          "sd": float(v.std(ddof=1)) if len(v) > 1 else None}
            entry["methods"][kind] = m
        for i, a in enumerate(TRIO):
            for b in TRIO[i + 1:]:
                t = pair_test(_by_seed(by_kind[a], "ise_10s"), _by_seed(by_kind[b], "ise_10s"))
                ma, mb = entry["methods"][a]["ise_10s"]["mean"], entry["methods"][b]["ise_10s"]["mean"]
                t["rel_diff"] = (ma - mb) / mb if ma is not None and mb else None
                t["verdict"] = ("<" if t["less"] == t["n"] else ">" if t["greater"] == t["n"] else "~") if t["n"] else "?"
                entry["pairs"][f"{a}-{b}"] = t
        means = {k: entry["methods"][k]["ise_10s"]["mean"] for k in TRIO}
        entry["ordering"] = sorted(TRIO, key=lambda k: means[k] if means[k] is not None else math.inf)
        entry["paper_order_shown"] = (entry["pairs"]["afwnc-hafc"]["verdict"] == "<"
                                      and entry["pairs"]["hafc-afnc"]["verdict"] == "<")
        out.append(entry)
    return out


def prior_errors(study_file: Path = STUDY_FILE) -> dict[tuple[str, str], dict[str, float]]:
    """(kind, prior) -> RMS error of the initial f_hat, g_hat against the nominal plant (hil.compare)."""
    from hil.compare import prior_model_error
    from hil.config import load_scenario, make_controller
    from hil.studies.factorial import method_sets, prior_sets

    study = load_study(study_file)
    out = {}
    for method in METHODS:
        kind, form = METHODS[method]
        for p in (study.priors if form != "published" else (NO_PRIOR,)):
            sc = load_scenario(study.scenario, list(study.sets) + method_sets(method, 1.0) + prior_sets(p))
            out[(method, p)] = prior_model_error(make_controller(sc))
    return out


def _fmt(m: dict[str, Any], digits: int = 4) -> str:
    if m["mean"] is None:
        return "-"
    sd = f" ± {m['sd']:.2g}" if m["sd"] is not None else ""
    return f"{m['mean']:.{digits}g}{sd}"


def _figures(summary: list[dict[str, Any]], errors: dict[tuple[str, str], dict[str, float]], out: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    fig, ax = plt.subplots(figsize=(8, max(3.0, 0.22 * len(summary) + 1)))
    labels = []
    for i, e in enumerate(summary):
        a = e["methods"]["afwnc"]["ise_10s"]["mean"]
        for kind, colour in (("hafc", "tab:orange"), ("afnc", "tab:green")):
            v = e["methods"][kind]["ise_10s"]["mean"]
            if a and v:
                ax.plot(v / a, i, "o", color=colour, label=LABEL[kind] if i == 0 else None, ms=4)
        labels.append(f"{e['gains']} {e['prior']} {e['baseline']} {e['condition']}")
    ax.axvline(1.0, color="tab:blue", lw=1, label="AFWNC")
    ax.set_xscale("log")
    ax.set_yticks(range(len(labels)), labels, fontsize=6)
    ax.set_xlabel("mean ISE 10 s relative to the AFWNC's (> 1: the AFWNC is better)")
    ax.set_title("Ordering per condition (gains, prior, baseline form, observer start/limit)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "ordering.png", dpi=110)
    plt.close(fig)
    made.append("ordering.png")

    fig, ax = plt.subplots(figsize=(7, 4.5))
    markers = {"paper": "o", "current": "s", "slow": "^"}
    for e in summary:
        if e["condition"] != "measured/off" and e["condition"] != "measured/on":
            continue
        for kind, colour in (("afwnc", "tab:blue"), ("hafc", "tab:orange"), ("afnc", "tab:green")):
            method = kind if kind == "afwnc" or e["baseline"] == "bench" else f"{kind}-published"
            err = errors.get((method, e["prior"] if method in TRIO else NO_PRIOR), {}).get("rms_f")
            v = e["methods"][kind]["ise_10s"]["mean"]
            if err is not None and v:
                ax.plot(err, v, markers.get(e["gains"], "x"), color=colour, ms=5, alpha=0.7,
                        mfc="none" if e["condition"].endswith("on") else colour)
    for kind, colour in (("afwnc", "tab:blue"), ("hafc", "tab:orange"), ("afnc", "tab:green")):
        ax.plot([], [], "o", color=colour, label=LABEL[kind])
    for g, mk in markers.items():
        ax.plot([], [], mk, color="grey", label=f"gains {g}")
    ax.set_xscale("symlog", linthresh=0.01)
    ax.set_yscale("log")
    ax.set_xlabel("RMS error of the method's initial f_hat against the plant (rad/s^2)")
    ax.set_ylabel("mean ISE 10 s")
    ax.set_title("ISE vs prior error (observer start x(0); filled: no limit, open: 50 N)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "ise_vs_prior.png", dpi=110)
    plt.close(fig)
    made.append("ise_vs_prior.png")
    return made


def write_rows_csv(rows: list[dict[str, Any]], path: Path) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for r in sorted(rows, key=lambda r: (r["gains"], r["prior"], r["method"], r["condition"], r["sensor.seed"])):
            w.writerow([repr(r[c]) if isinstance(r[c], float) else r[c] for c in COLUMNS])


def read_rows_csv(path: Path) -> list[dict[str, Any]]:
    out = []
    with path.open() as fh:
        for r in csv.DictReader(fh):
            row: dict[str, Any] = dict(r)
            for k in METRIC_KEYS:
                row[k] = float(r[k]) if r[k] not in ("", "None") else None
            row["sensor.seed"] = int(r["sensor.seed"])
            out.append(row)
    return out


def write_study_report(study_dir: str | Path, docs: str | Path, with_errors: bool = True) -> Path:
    rows, index = study_rows(study_dir)
    out = Path(docs)
    out.mkdir(parents=True, exist_ok=True)
    write_rows_csv(rows, out / "rows.csv")
    rows = read_rows_csv(out / "rows.csv")         # the report is computed from the file it ships
    summary = summarise(rows)
    errors = prior_errors() if with_errors else {}
    (out / "summary.json").write_text(json.dumps({"index": index, "conditions": summary}, indent=1) + "\n")
    figures = _figures(summary, errors, out) if summary else []
    (out / "report.md").write_text(report_markdown(rows, summary, index, errors, figures))
    return out / "report.md"


def _pooled(summary: list[dict[str, Any]], rows: list[dict[str, Any]], key: str) -> list[str]:
    """Per level of one factor: how many conditions show each pair ordered, and the median ratio."""
    L = []
    for level in dict.fromkeys(e[key] for e in summary):
        es = [e for e in summary if e[key] == level]
        cells = []
        for pair in ("afwnc-hafc", "afwnc-afnc", "hafc-afnc"):
            v = [e["pairs"][pair]["verdict"] for e in es]
            rel = [e["pairs"][pair]["rel_diff"] for e in es if e["pairs"][pair]["rel_diff"] is not None]
            cells.append(f"{v.count('<')} / {v.count('>')} / {v.count('~')} (median {100 * float(np.median(rel)):+.1f} %)"
                         if rel else "-")
        L.append(f"| {level} | {len(es)} | " + " | ".join(cells) + " |")
    return L


def report_markdown(rows: list[dict[str, Any]], summary: list[dict[str, Any]], index: dict[str, Any],
                    errors: dict[tuple[str, str], dict[str, float]], figures: list[str]) -> str:
    study = load_study()
    n_seeds = len(study.seeds)
    L = ["# The factorial study: AFWNC vs HAFC vs AFNC (issue 14)", ""]
    L += [f"Part A from x0 = [pi/6, 0], nominal plant, 10 s lockstep runs, 1 mrad sensor noise; {len(rows)} "
          f"evaluation runs in {len(summary)} complete conditions (a condition: gain set, prior, baseline "
          "form, observer start / force limit; every method there on the same seeds). Re-run: "
          "`python -m hil.studies.priors` (the prior model files, shipped), "
          "`nice -n 19 hil sweep study --executor serial` (rows to runs/study/factorial, resumable), "
          "`hil sweep study-report runs/study/factorial` (this page). Design: hil/studies/factorial.toml.", ""]
    from hil.studies.factorial import _points, evaluation_specs
    planned = sum(_points(sp) for sp in evaluation_specs(study, {}))
    if len(rows) < planned:
        L += [f"**Partial: {len(rows)} of the {planned} planned evaluation runs are done** (the machine was "
              "shared and loaded; runs took 1-17 s each). Conditions not listed below were not run; nothing is "
              "inferred about them. The same `hil sweep study` command goes on from here.", ""]
    L += ["## Design", "",
          f"- gains (controller poles; observer poles -250): {', '.join(f'{k} {list(v)}' for k, v in study.gains.items())}",
          f"- prior quality (hil/studies/priors.py): {', '.join(study.priors)}; every level at the gain set(s) "
          f"{', '.join(study.full_prior_gains)}, only {', '.join(study.screen_priors)} at the others (two-stage "
          "in the prior factor, for the machine's budget)",
          "- baseline form: bench (this bench's HAFC/AFNC, started from the AFWNC's model file) or published "
          "(HAFC: Wang's alpha-weighted tracking-error laws, direct part on the state, from zero; AFNC: grown "
          "from no rules); the AFWNC has no such factor, its rows serve both; a published baseline reads no "
          "model file, its rows serve every prior level",
          "- observer start x_hat(0) = x(0) (`measured`) or 0 (`zero`); force limit off or 50 N (`on`)",
          "- half fraction of (baseline form, observer start, limit), I = ABC: "
          + ", ".join(f"{f['baseline']} {f['observer_start']}/{f['limit']}" for f in study.fraction),
          f"- seeds {list(study.seeds)} of the sensor noise (tuning seed {study.tuning_seed} held out)",
          f"- tuning budget, equal for every method: {index.get('budget', 'none')}; kept:", ""]
    L += ["| method | gains | scales tried | mean ISE per scale (tuning) | kept |", "|---|---|---|---|---|"]
    for c in index.get("chosen", []):
        sc = ", ".join(f"{k}: {v:.4g}" for k, v in c["scores"].items())
        L.append(f"| {c['method']} | {c['gains']} | {c['settings']} | {sc} | {c['scale']:g} |")
    L += ["", "## Results per condition", "",
          f"Mean ± sample SD over {n_seeds} seeds. Pair verdicts on ISE: `<` every seed has the first "
          f"method lower (exact two-sided paired Wilcoxon p = {2 / 2 ** n_seeds:.4g}, the smallest "
          f"{n_seeds} seeds can give), `>` every seed the other way, `~` seeds disagree (not separated); "
          "the relative difference of the means in brackets. Non-stable runs are counted in `!`.", ""]
    L += ["| gains | prior | baseline | obs/limit | ISE AFWNC | ISE HAFC | ISE AFNC | IAE AFWNC | IAE HAFC | "
          "IAE AFNC | max abs u A/H/N (N) | A vs H | A vs N | H vs N | order | ! |",
          "|" + "---|" * 16]
    for e in summary:
        ms = e["methods"]
        pr = e["pairs"]
        def pv(k: str) -> str:
            t = pr[k]
            return f"{t['verdict']} ({100 * t['rel_diff']:+.1f} %)" if t["rel_diff"] is not None else t["verdict"]
        umax = "/".join(f"{ms[k]['max_abs_u']['mean']:.0f}" if ms[k]["max_abs_u"]["mean"] is not None else "-"
                        for k in TRIO)
        bad = sum(ms[k]["not_stable"] for k in TRIO)
        L.append(f"| {e['gains']} | {e['prior']} | {e['baseline']} | {e['condition']} | "
                 + " | ".join(_fmt(ms[k]["ise_10s"]) for k in TRIO) + " | "
                 + " | ".join(_fmt(ms[k]["iae_10s"]) for k in TRIO)
                 + f" | {umax} | {pv('afwnc-hafc')} | {pv('afwnc-afnc')} | {pv('hafc-afnc')} | "
                 + " < ".join(LABEL[k] for k in e["ordering"]) + f" | {bad} |")
    shown = [e for e in summary if e["paper_order_shown"]]
    L += ["", f"The paper's ordering AFWNC < HAFC < AFNC on ISE with every seed agreeing: {len(shown)} of "
          f"{len(summary)} conditions" + (": " + "; ".join(f"{e['gains']} {e['prior']} {e['baseline']} "
                                                             f"{e['condition']}" for e in shown) if shown else "."), ""]
    L += ["## Pooled by factor level", "",
          "Counts of conditions with the pair ordered `<` / `>` / not separated, and the median relative "
          "difference of the means (negative: the first method lower).", ""]
    for key, title in (("prior", "prior"), ("gains", "gains"), ("baseline", "baseline form"),
                       ("condition", "observer start / limit")):
        L += [f"| {title} | conditions | AFWNC vs HAFC | AFWNC vs AFNC | HAFC vs AFNC |", "|---|---|---|---|---|"]
        L += _pooled(summary, rows, key) + [""]
    if errors:
        L += ["## Prior error", "", "RMS of each method's initial f_hat - f and g_hat - g against the nominal "
              "plant on x1 in [-1, 1] rad, x2 in [-10, 10] rad/s (hil.compare.prior_model_error):", "",
              "| method | prior | RMS f (rad/s^2) | RMS g |", "|---|---|---|---|"]
        for (m, p), v in errors.items():
            if v:
                L.append(f"| {m} | {p} | {v['rms_f']:.4g} | {v['rms_g']:.4g} |")
        L.append("")
    L += ["## Figures", ""] + [f"![{f}]({f})" for f in figures] + [""]
    L += ["## Conclusion (generated from the rows above)", ""] + conclusion(summary, study) + [""]
    return "\n".join(L)


def conclusion(summary: list[dict[str, Any]], study: Any) -> list[str]:
    """Plain words, only counts and ratios of the summary: wins, losses, ties, and the prior's part."""
    if not summary:
        return ["No complete condition yet: nothing can be concluded."]
    L = []
    win = [e for e in summary if e["pairs"]["afwnc-hafc"]["verdict"] == "<" and e["pairs"]["afwnc-afnc"]["verdict"] == "<"]
    lose = [e for e in summary if e["pairs"]["afwnc-hafc"]["verdict"] == ">" and e["pairs"]["afwnc-afnc"]["verdict"] == ">"]
    small = [e for e in summary if all(abs(e["pairs"][k]["rel_diff"] or 0) < 0.01 for k in ("afwnc-hafc", "afwnc-afnc"))]
    def names(es: list[dict[str, Any]]) -> str:
        return "; ".join(f"{e['gains']} {e['prior']} {e['baseline']} {e['condition']}" for e in es) or "none"
    L.append(f"- Of {len(summary)} complete conditions, the AFWNC has the lowest ISE against both baselines on "
             f"every seed in {len(win)} ({names(win)}), the highest against both in {len(lose)} ({names(lose)}); "
             f"the rest are mixed. In {len(small)} of them all three are within 1 % of each other (a practical tie "
             "even where every seed agrees).")
    L.append(f"- The paper's full ordering AFWNC < HAFC < AFNC, every seed agreeing: "
             f"{sum(e['paper_order_shown'] for e in summary)} of {len(summary)} conditions.")
    # the prior's part: the AFWNC's ISE with the uninformative prior relative to the exact one, same condition
    by = {(e["gains"], e["prior"], e["baseline"], e["condition"]): e for e in summary}
    ratios: dict[str, list[float]] = defaultdict(list)
    for (g, p, b, c), e in by.items():
        if p != "none" or (g, "exact", b, c) not in by:
            continue
        ex = by[(g, "exact", b, c)]
        for k in TRIO:
            if b == "published" and k != "afwnc":
                continue      # a published baseline reads no prior
            a, z = ex["methods"][k]["ise_10s"]["mean"], e["methods"][k]["ise_10s"]["mean"]
            if a and z:
                ratios[k].append(z / a)
    if ratios:
        parts = ", ".join(f"{LABEL[k]} x{float(np.median(v)):.3g} (median of {len(v)})" for k, v in ratios.items())
        L.append(f"- The offline phase's part: mean ISE with the uninformative prior over the exact one, same "
                 f"condition: {parts}. A ratio near 1 says the prior (the offline phase) does not matter there; "
                 "the AFWNC's online approximator adapts only its rule weights theta, so a ratio well above the "
                 "baselines' says its advantage comes from the offline phase, not from the approximator.")
    zero = [e for e in summary if e["condition"].startswith("zero")]
    if zero:
        worst = sum(e["ordering"][-1] == "afwnc" for e in zero)
        L.append(f"- Observer start x_hat(0) = 0: the AFWNC is the worst of the three in {worst} of {len(zero)} "
                 "conditions; its laws (and the bench baselines') are driven by the observer error, which is large "
                 "until the observer converges, where the published HAFC's laws use the tracking error.")
    return L
