"""Robustness maps of a sweep's results: what people look at instead of the table.

write_report(results.parquet, or a sweep's directory while it runs) writes, beside it or to DIR:
  heatmap.png        the metric (default ISE over 10 s, log colour scale) over two axes, one
                     panel per controller kind; a cell that is not stable is marked with its
                     status; several rows on one cell (other axes) show the worst of them
  stable_region.png  the status over the initial state (x0[0], x0[1]), one panel per kind
  distributions.png  the metric of the stable runs per controller kind, and the status counts
  report.md          the counts, the figures, and the worst points with the `hil sim` command
                     that re-runs each one and records its log
A figure whose axes the sweep does not vary is left out and report.md says why.
"""

from __future__ import annotations

import json
import shlex
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import ConfigError
from hil.studies.sweep import METRICS, STATUSES, read_results

STATUS_ORDER = list(STATUSES)                         # worst first
STATUS_COLOURS = {"stable": "#2ca02c", "saturated": "#ff7f0e", "diverged": "#d62728",
                  "numerical": "#9467bd", "fault": "#000000"}
STATUS_MARK = {"saturated": "S", "diverged": "D", "numerical": "N", "fault": "F"}


@dataclass(frozen=True)
class Report:
    report: Path
    figures: tuple[Path, ...]


def _numeric_axes(rows: list[dict[str, Any]], keys: list[str]) -> list[str]:
    out = []
    for k in keys:
        vals = {r.get(k) for r in rows}
        if len(vals) > 1 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            out.append(k)
    return out


def _kinds(rows: list[dict[str, Any]]) -> list[str]:
    return list(dict.fromkeys(r["kind"] or "?" for r in rows))


def _badness(r: dict[str, Any], metric: str) -> tuple[int, float]:
    """Sort key, worst first: status (fault first), then the metric, largest first."""
    v = r.get(metric)
    return (STATUS_ORDER.index(r["status"]), -(v if v is not None and np.isfinite(v) else np.inf))


def _panels(n: int) -> tuple[Any, Any]:
    import matplotlib.pyplot as plt
    fig, axs = plt.subplots(1, n, figsize=(4.6 * n + 0.8, 4.2), squeeze=False)
    fig.subplots_adjust(wspace=0.35)
    return fig, axs[0]


def _heatmap(rows: list[dict[str, Any]], x: str, y: str, metric: str, out: Path) -> Path:
    import matplotlib.colors as mcolors

    kinds = _kinds(rows)
    xs = sorted({r[x] for r in rows})
    ys = sorted({r[y] for r in rows})
    vals = [r[metric] for r in rows if r["status"] == "stable" and r[metric] is not None and r[metric] > 0]
    if not vals:
        raise ConfigError(f"--metric {metric}: no stable run has a value (runs shorter than its horizon?)")
    norm = mcolors.LogNorm(vmin=min(vals), vmax=max(vals)) if min(vals) < max(vals) else None
    fig, axs = _panels(len(kinds))
    gridded = len(xs) * len(ys) <= 4 * len(rows) / len(kinds)   # a grid, not scattered samples
    im = None
    for ax, kind in zip(axs, kinds):
        rs = [r for r in rows if (r["kind"] or "?") == kind]
        if gridded:
            Z = np.full((len(ys), len(xs)), np.nan)
            worst: dict[tuple[int, int], dict[str, Any]] = {}
            for r in rs:
                ij = (ys.index(r[y]), xs.index(r[x]))
                if ij not in worst or _badness(r, metric) < _badness(worst[ij], metric):
                    worst[ij] = r
            for (i, j), r in worst.items():
                if r["status"] == "stable" and r[metric] is not None and r[metric] > 0:
                    Z[i, j] = r[metric]
                else:
                    ax.text(j, i, STATUS_MARK.get(r["status"], "?"), ha="center", va="center",
                            color=STATUS_COLOURS[r["status"]], fontsize=8, fontweight="bold")
            im = ax.imshow(Z, origin="lower", aspect="auto", norm=norm, cmap="viridis")
            ax.set_xticks(range(len(xs)), [f"{v:.3g}" for v in xs], rotation=90, fontsize=7)
            ax.set_yticks(range(len(ys)), [f"{v:.3g}" for v in ys], fontsize=7)
        else:
            ok = [r for r in rs if r["status"] == "stable" and r[metric] is not None and r[metric] > 0]
            bad = [r for r in rs if r not in ok]
            im = ax.scatter([r[x] for r in ok], [r[y] for r in ok], c=[r[metric] for r in ok], norm=norm,
                            cmap="viridis", s=18)
            for st in dict.fromkeys(r["status"] for r in bad):
                b = [r for r in bad if r["status"] == st]
                ax.scatter([r[x] for r in b], [r[y] for r in b], marker="x", color=STATUS_COLOURS[st], s=22,
                           label=st)
            if bad:
                ax.legend(fontsize=7, loc="best")
        ax.set_xlabel(x)
        ax.set_ylabel(y)
        ax.set_title(kind)
    if im is not None:
        fig.colorbar(im, ax=list(axs), label=f"{metric} (stable runs)", shrink=0.9)
    made: list[str] = []
    fig.set_layout_engine("none")
    _save_plain(fig, f"{metric} over ({x}, {y}); letters: S saturated, D diverged, N numerical, F fault",
                out, "heatmap.png", made)
    return out / made[0]


def _save_plain(fig: Any, title: str, out: Path, name: str, made: list[str]) -> None:
    """Title, write out/name as PNG (tight bounding box: tight_layout fights a shared colour bar)."""
    import matplotlib.pyplot as plt
    fig.suptitle(title, fontsize=10)
    fig.savefig(out / name, dpi=110, bbox_inches="tight")
    plt.close(fig)
    made.append(name)


def _stable_region(rows: list[dict[str, Any]], out: Path) -> Path:
    from matplotlib.patches import Patch, Rectangle

    kinds = _kinds(rows)
    fig, axs = _panels(len(kinds))
    x1s = sorted({r["x0[0]"] for r in rows})
    x2s = sorted({r["x0[1]"] for r in rows})
    for ax, kind in zip(axs, kinds):
        rs = [r for r in rows if (r["kind"] or "?") == kind]
        # several rows on one initial state (other axes): the worst of them
        cell: dict[tuple[float, float], dict[str, Any]] = {}
        for r in rs:
            k = (r["x0[0]"], r["x0[1]"])
            if k not in cell or _badness(r, "ise_10s") < _badness(cell[k], "ise_10s"):
                cell[k] = r
        dx = (x1s[-1] - x1s[0]) / max(1, len(x1s) - 1)
        dy = (x2s[-1] - x2s[0]) / max(1, len(x2s) - 1)
        for (a, b), r in cell.items():
            ax.add_patch(Rectangle((a - dx / 2, b - dy / 2), dx, dy, color=STATUS_COLOURS[r["status"]], lw=0))
        ax.set_xlim(x1s[0] - dx / 2, x1s[-1] + dx / 2)
        ax.set_ylim(x2s[0] - dy / 2, x2s[-1] + dy / 2)
        n = Counter(r["status"] for r in cell.values())
        ax.set_title(f"{kind}: stable {n['stable']}/{len(cell)}")
        ax.set_xlabel("x1(0) [rad]")
        ax.set_ylabel("x2(0) [rad/s]")
    present = [s for s in STATUS_ORDER[::-1] if any(r["status"] == s for r in rows)]
    fig.legend(handles=[Patch(color=STATUS_COLOURS[s], label=s) for s in present], loc="lower center",
               ncol=len(present), fontsize=8)
    made: list[str] = []
    fig.subplots_adjust(bottom=0.22)
    _save_plain(fig, "status over the initial state", out, "stable_region.png", made)
    return out / made[0]


def _distributions(rows: list[dict[str, Any]], metric: str, out: Path) -> Path:
    import matplotlib.pyplot as plt

    kinds = _kinds(rows)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    data = [[r[metric] for r in rows if (r["kind"] or "?") == k and r["status"] == "stable"
             and r[metric] is not None and r[metric] > 0] for k in kinds]
    pos = [i for i, d in enumerate(data) if d]
    if pos:
        a1.boxplot([data[i] for i in pos], positions=pos, widths=0.6, showfliers=True)
        a1.set_yscale("log")
    a1.set_xticks(range(len(kinds)), kinds)
    a1.set_ylabel(f"{metric} (stable runs)")
    a1.set_title(f"{metric} per controller kind")
    bottom = np.zeros(len(kinds))
    for st in STATUS_ORDER[::-1]:
        n = np.array([sum(1 for r in rows if (r["kind"] or "?") == k and r["status"] == st) for k in kinds])
        if n.any():
            a2.bar(range(len(kinds)), n, bottom=bottom, color=STATUS_COLOURS[st], label=st)
            bottom += n
    a2.set_xticks(range(len(kinds)), kinds)
    a2.set_ylabel("points")
    a2.set_title("status per controller kind")
    a2.legend(fontsize=8)
    made: list[str] = []
    _save_plain(fig, "distributions", out, "distributions.png", made)
    return out / made[0]


def rerun_command(row: dict[str, Any], scenario: str, log: Path) -> str:
    """The `hil sim` command that re-runs one point and records it to log."""
    argv = ["hil", "sim", scenario]
    for item in json.loads(row["sets"]):
        argv += ["--set", item]
    return shlex.join(argv + ["--log", str(log)])


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_report(results: str | Path, out_dir: str | Path | None = None, x: str | None = None,
                 y: str | None = None, metric: str = "ise_10s", worst: int = 10) -> Report:
    import matplotlib
    matplotlib.use("Agg")

    rows, meta = read_results(results)
    if not rows:
        raise ConfigError(f"{results}: the results file holds no rows")
    if metric not in METRICS:
        raise ConfigError(f"--metric must be one of {', '.join(METRICS)}, got {metric!r}")
    out = Path(out_dir) if out_dir else (Path(results) if Path(results).is_dir() else Path(results).parent)
    out.mkdir(parents=True, exist_ok=True)
    axis_keys = [a["key"] for a in meta["axes"]]
    setting_keys = list(dict.fromkeys(axis_keys + ["x0[0]", "x0[1]"]))
    numeric = _numeric_axes(rows, [k for k in setting_keys if k != "x0"])
    for opt, k in (("--x", x), ("--y", y)):
        if k is not None and k not in numeric:
            raise ConfigError(f"{opt} {k}: not a numeric axis that varies in this sweep "
                              f"(varying: {', '.join(numeric) or 'none'})")
    hx = x or next((k for k in numeric if k != y), None)
    hy = y or next((k for k in numeric if k != hx), None)
    figures: list[Path] = []
    notes: list[str] = []
    if hx and hy:
        try:
            figures.append(_heatmap(rows, hx, hy, metric, out))
        except ConfigError as e:
            notes.append(f"No heatmap: {e}.")
    else:
        notes.append(f"No heatmap: the sweep varies fewer than two numeric axes ({', '.join(numeric) or 'none'}).")
    if len({r["x0[0]"] for r in rows}) > 1 and len({r["x0[1]"] for r in rows}) > 1:
        figures.append(_stable_region(rows, out))
    else:
        notes.append("No stable-region map: the sweep does not vary both x0[0] and x0[1].")
    figures.append(_distributions(rows, metric, out))

    scenario = meta["scenario"]
    counts = Counter(r["status"] for r in rows)
    L = [f"# Sweep {meta['name']}", "", meta.get("description") or "", "",
         (f"**Partial**: {len(rows)} of {meta.get('points', '?')} points so far (the sweep is running or was "
          "stopped; the same `hil sweep` command goes on).\n\n" if meta.get("partial") else "")
         + f"Scenario `{scenario}`, {len(rows)} points, axes: "
         + ", ".join(f"`{a['key']}` ({a['kind']})" for a in meta["axes"]) + ".", "",
         "Status: " + ", ".join(f"{s} {counts[s]}" for s in STATUS_ORDER[::-1] if counts[s]) + ".", "",
         "| controller | points | stable | saturated | diverged | numerical | fault | "
         f"median {metric} (stable) | max {metric} (stable) |", "|---|---|---|---|---|---|---|---|---|"]
    for kind in _kinds(rows):
        rs = [r for r in rows if (r["kind"] or "?") == kind]
        n = Counter(r["status"] for r in rs)
        v = [r[metric] for r in rs if r["status"] == "stable" and r[metric] is not None]
        L.append(f"| {kind} | {len(rs)} | " + " | ".join(str(n[s]) for s in STATUS_ORDER[::-1])
                 + f" | {_fmt(float(np.median(v)) if v else None)} | {_fmt(max(v) if v else None)} |")
    L += ["", "Status (`hil.metrics.run_status`, as `hil sim`): *numerical* a non-finite value or the "
          "controller's NUMERICAL flag; *diverged* |e| over the last 10 % of the run above twice "
          "max(|e(0)|, 0.1 rad); *saturated* a command clamped at the codec's force range; *stable* "
          "none of these; *fault* the run raised (its error is in the row).", ""]
    L += notes + ([""] if notes else [])
    for f in figures:
        L += [f"![{f.stem}]({f.name})", ""]
    if worst:
        ranked = sorted(rows, key=lambda r: _badness(r, metric))[:worst]
        shown = [k for k in setting_keys if k != "x0"]
        L += [f"## The {len(ranked)} worst points", "",
              "Unstable points first (fault, numerical, diverged, saturated), then the largest "
              f"{metric}. Each command re-runs the point with `hil sim` and records its MCAP log "
              "(`hil review LOG`, `hil replay LOG`).", "",
              "| # | " + " | ".join(f"`{k}`" for k in shown) + f" | status | {metric} | max \\|u\\| N |",
              "|---|" + "---|" * (len(shown) + 3)]
        logs = out / "worst"
        for r in ranked:
            L.append(f"| {r['index']} | " + " | ".join(_fmt(r.get(k)) for k in shown)
                     + f" | {r['status']} | {_fmt(r[metric])} | {_fmt(r['max_abs_u'])} |")
        L.append("")
        for r in ranked:
            L += [f"Point {r['index']} ({r['status']}" + (f": {r['status_detail']}" if r["status_detail"] else "") + "):", "",
                  "```sh", rerun_command(r, scenario, logs / f"point-{r['index']:05d}.mcap"), "```", ""]
    report = out / "report.md"
    report.write_text("\n".join(L) + "\n")
    return Report(report, tuple(figures))
