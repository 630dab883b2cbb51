"""The off-line phase (section 3.2) end to end: dataset -> lattice -> OLS -> rules -> EKF/RLS -> model file.

    data = dataset_from_logs(["excite-00.mcap", ...])
    result = train(data, TrainConfig())
    print(report(result)); save_model(result.model, "model.json"); plot(result, data, "fit.png")

Nothing here knows f or g.  When the logs carry the plant's parameters (the emulator's
config document), f_hat and g_hat are also compared with the true f and g, on the validation
samples and on a grid over the operating region; that is reporting only.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from controller.model_file import Model
from offline_training._blas import blas_threads
from offline_training.dataset import DataError, Dataset
from offline_training.lattice import DEFAULT_CORE, DEFAULT_DILATIONS, DEFAULT_MIN_SAMPLES, DEFAULT_SUPPORT, Lattice
from offline_training.ols import OLSResult, StopRule, forward_ols
from offline_training.refine import Epoch, Pair, RefineOptions, RefineResult, evaluate, from_ols, refine, rms

REGION = ((-1.0, 1.0), (-10.0, 10.0))       # x1 [rad], x2 [rad/s]: where the AFWNC runs from pi/6
PAPER_TABLES = {"f": ((-1, 1), (-2, 1), (1, 2), (0, 1), (2, 3)),     # (dilation, wavelets) per rule
                "g": ((-1, 1), (-2, 1), (0, 1), (-3, 1), (1, 1))}


@dataclass(frozen=True)
class TrainConfig:
    dilations: tuple[int, ...] = DEFAULT_DILATIONS
    support: float = DEFAULT_SUPPORT
    core: float | None = DEFAULT_CORE
    min_samples: float = DEFAULT_MIN_SAMPLES
    input_scale: tuple[float, ...] | None = None      # None: from the data (max |x_j|, 2 digits up)
    stop: StopRule = StopRule(max_terms=40, err_tol=1e-5, criterion="bic", patience=5)
    collinear_tol: float = 1e-9
    refine: RefineOptions = RefineOptions()
    region: tuple[tuple[float, float], ...] = REGION
    epsilon_g: float = 0.05

    def __post_init__(self) -> None:
        if not self.dilations or len(set(self.dilations)) != len(self.dilations):
            raise DataError(f"dilations must be distinct integers, got {list(self.dilations)}")
        if not self.support > 0:
            raise DataError(f"support must be > 0, got {self.support!r}")
        if self.core is not None and not 0 < self.core <= self.support:
            raise DataError(f"core must be in (0, support], got {self.core!r}")
        if not self.min_samples >= 0:
            raise DataError(f"min_samples must be >= 0, got {self.min_samples!r}")
        if self.input_scale is not None and not all(s > 0 for s in self.input_scale):
            raise DataError(f"input_scale must hold positive numbers, got {list(self.input_scale)}")
        for i, (lo, hi) in enumerate(self.region):
            if not lo < hi:
                raise DataError(f"region[{i}] must be [low, high] with low < high, got {[lo, hi]}")


@dataclass
class TrainResult:
    model: Model
    pair: Pair
    lattice: dict[str, Any]
    ols: OLSResult
    ols_terms: list[tuple[str, int, tuple[int, ...], float]]    # (net, dilation, translation, ERR)
    refined: RefineResult
    metrics: dict[str, Any]
    timings_s: dict[str, float]
    config: TrainConfig
    dataset: dict[str, Any] = field(default_factory=dict)

    def structure(self, which: str) -> list[tuple[int, int]]:
        net = self.pair.f if which == "f" else self.pair.g
        return [(int(M), len(w)) for M, w in zip(net.dilations, net.weights)]


def nice_ceil(v: float) -> float:
    """v rounded up to two significant digits (1.187 -> 1.2, 15.89 -> 16)."""
    if v <= 0:
        return 1.0
    e = math.floor(math.log10(v)) - 1
    k = math.ceil(v / 10.0 ** e - 1e-9)
    return k * 10.0 ** e if e >= 0 else k / 10.0 ** -e


def truth_params(plant: dict[str, Any] | None) -> Any:
    """PendulumParams of a plant table, or None (unknown or unreadable)."""
    if not plant:
        return None
    from controller.tables import build
    from controller.errors import ConfigError
    from plant_emulator.pendulum import PendulumParams
    try:
        return build(PendulumParams, plant, "plant")
    except ConfigError:
        return None


def true_fg(params: Any, x: np.ndarray, t_s: np.ndarray | None = None) -> np.ndarray:
    from plant_emulator.pendulum import f_g
    t = np.zeros(len(x)) if t_s is None else t_s
    return np.array([f_g(float(a), float(b), float(tt), params) for (a, b), tt in zip(x, t)]).reshape(-1, 2)


def region_grid(region: tuple[tuple[float, float], ...], n: int = 61) -> tuple[list[np.ndarray], np.ndarray]:
    axes = [np.linspace(lo, hi, n) for lo, hi in region]
    X = np.array(np.meshgrid(*axes, indexing="ij")).reshape(len(region), -1).T
    return axes, X


def coverage(X: np.ndarray, samples: np.ndarray, region: tuple[tuple[float, float], ...],
             cells: int = 20) -> np.ndarray:
    """Grid points X that lie in a cell (cells x cells over the region) holding at least one sample."""
    edges = [np.linspace(lo, hi, cells + 1) for lo, hi in region]
    H, _ = np.histogramdd(samples, bins=edges)
    idx = [np.clip(np.searchsorted(e, X[:, j], side="right") - 1, 0, cells - 1) for j, e in enumerate(edges)]
    return H[tuple(idx)] > 0


def _progress_bar(enabled: bool | None, total: int, desc: str) -> Any:
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, disable=enabled is False if enabled is not None else None,
                leave=False, dynamic_ncols=True)


def train(data: Dataset, cfg: TrainConfig = TrainConfig(), progress: bool | None = None,
          description: str = "", provenance: dict[str, Any] | None = None) -> TrainResult:
    """Train f_hat and g_hat from data; progress: tqdm bars (None = when stderr is a terminal)."""
    with blas_threads(1):
        return _train(data, cfg, progress, description, provenance)


def _train(data: Dataset, cfg: TrainConfig, progress: bool | None, description: str,
           provenance: dict[str, Any] | None) -> TrainResult:
    times: dict[str, float] = {}
    tr, va = data.train, data.valid
    if data.x.shape[1] != len(cfg.region):
        raise DataError(f"the data have {data.x.shape[1]} state inputs, the region {len(cfg.region)}")
    scale = cfg.input_scale or tuple(nice_ceil(float(v)) for v in np.max(np.abs(data.x), axis=0))
    if len(scale) != data.x.shape[1]:
        raise DataError(f"input_scale needs {data.x.shape[1]} entries, got {list(scale)}")

    t0 = time.perf_counter()
    lat = Lattice.build(tr.x, tr.u, scale, cfg.dilations, cfg.support, cfg.core, cfg.min_samples)
    times["lattice"] = time.perf_counter() - t0
    bar = _progress_bar(progress, cfg.stop.max_terms, "OLS terms")

    def ols_tick(k: int, explained: float) -> None:
        bar.update(1)
        bar.set_postfix_str(f"1-sum ERR {1 - explained:.2e}")

    t0 = time.perf_counter()
    try:
        ols = forward_ols(lat, tr.xdot2, cfg.stop, cfg.collinear_tol, ols_tick)
    finally:
        bar.close()
    times["ols"] = time.perf_counter() - t0
    terms = [(*lat.describe(int(j)), float(e)) for j, e in zip(ols.selected, ols.err)]
    nets = {t[0] for t in terms}
    if "f" not in nets or "g" not in nets:
        missing = "g (no term multiplies u)" if "g" not in nets else "f"
        raise DataError(f"rank-deficient regression: OLS selected no term for {missing}; the data do not "
                        "excite the plant enough to separate f and g")

    pair0 = from_ols(lat, ols.selected, ols.weights, tr.x)
    ebar = _progress_bar(progress, cfg.refine.max_epochs, "EKF/RLS epochs")

    def epoch_tick(e: Epoch) -> None:
        if e.epoch:
            ebar.update(1)
        ebar.set_postfix_str(f"valid rms {e.valid_rms:.4g}")

    t0 = time.perf_counter()
    try:
        refined = refine(pair0, (tr.x, tr.u, tr.xdot2), (va.x, va.u, va.xdot2), cfg.refine, epoch_tick)
    finally:
        ebar.close()
    times["refine"] = time.perf_counter() - t0
    pair = refined.pair

    metrics = evaluate_fit(pair, pair0, data, cfg)
    lattice_info = {"dilations": list(cfg.dilations), "support": cfg.support, "core": cfg.core,
                    "min_samples": cfg.min_samples, "input_scale": list(scale),
                    "candidates": lat.n_candidates, "per_dilation": {str(k): v for k, v in lat.per_dilation().items()},
                    "samples": lat.n_samples}
    dataset_info = {"samples": len(data), "train": len(tr), "validation": len(va), "method": data.method,
                    "segments": len(data.methods), "sources": sorted(set(data.sources)),
                    "options": data.info.get("options", {})}
    model = Model(pair.f.to_fwn(scale), pair.g.to_fwn(scale), description or
                  "FWN model trained off-line by hil train (lattice + OLS + EKF/RLS) from excitation data",
                  {**(provenance or {}),
                   "pipeline": "offline_training: Mexican-hat lattice (Zhang 1997), forward OLS with ERR "
                               "(Chen, Cowan & Grant 1991), rules by dilation, EKF (nonlinear) + RLS (weights)",
                   "theta0": "1 per rule; the wavelet weights carry the fit",
                   "dataset": dataset_info, "lattice": lattice_info,
                   "ols": {"terms": len(ols.selected), "err_sum": ols.err_sum, "stopped_by": ols.stopped_by,
                           "stop": asdict(cfg.stop)},
                   "refine": {"epochs": len(refined.history) - 1, "converged": refined.converged,
                              "history": [asdict(e) for e in refined.history]},
                   "structure": {"f": [list(s) for s in _structure(pair.f)], "g": [list(s) for s in _structure(pair.g)]},
                   "metrics": metrics})
    return TrainResult(model, pair, lattice_info, ols, terms, refined, metrics, times, cfg, dataset_info)


def _structure(net: Any) -> list[tuple[int, int]]:
    return [(int(M), len(w)) for M, w in zip(net.dilations, net.weights)]


def evaluate_fit(pair: Pair, pair0: Pair, data: Dataset, cfg: TrainConfig) -> dict[str, Any]:
    """Validation numbers: residual of x2' always; errors against the true f, g when the plant is known."""
    va = data.valid
    m: dict[str, Any] = {}
    for tag, pr in (("ols", pair0), ("final", pair)):
        f, g = evaluate(pr, va.x)
        m[f"valid_rms_xdot2_{tag}"] = rms(va.xdot2 - f - g * va.u)
    m["valid_rms_xdot2"] = m["valid_rms_xdot2_final"]
    axes, X = region_grid(cfg.region)
    covered = coverage(X, data.x, cfg.region)
    fr, gr = evaluate(pair, X)
    m["region"] = [list(r) for r in cfg.region]
    m["region_covered_fraction"] = float(covered.mean())
    m["g_hat_min_region"] = float(gr.min())
    m["g_hat_min_covered"] = float(gr[covered].min()) if covered.any() else float("nan")
    m["g_hat_positive"] = bool(gr.min() >= cfg.epsilon_g)
    params = truth_params(data.plant)
    m["truth_known"] = params is not None
    if params is None:
        return m
    fg_grid = true_fg(params, X)
    m["f_range_region"] = float(np.ptp(fg_grid[:, 0]))
    m["g_range_region"] = float(np.ptp(fg_grid[:, 1]))
    fgv = true_fg(params, va.x, va.t_s)
    for tag, pr in (("ols", pair0), ("final", pair)):
        f, g = evaluate(pr, va.x)
        m[f"f_rms_valid_{tag}"] = rms(f - fgv[:, 0])
        m[f"g_rms_valid_{tag}"] = rms(g - fgv[:, 1])
    m["f_rms_valid"] = m["f_rms_valid_final"]
    m["g_rms_valid"] = m["g_rms_valid_final"]
    m["f_rms_valid_pct"] = 100 * m["f_rms_valid"] / m["f_range_region"]
    m["g_rms_valid_pct"] = 100 * m["g_rms_valid"] / m["g_range_region"]
    m["f_rms_region_covered"] = rms((fr - fg_grid[:, 0])[covered]) if covered.any() else float("nan")
    m["g_rms_region_covered"] = rms((gr - fg_grid[:, 1])[covered]) if covered.any() else float("nan")
    m["f_rms_region_all"] = rms(fr - fg_grid[:, 0])
    m["g_rms_region_all"] = rms(gr - fg_grid[:, 1])
    return m


def structure_table(result: TrainResult) -> str:
    """The paper's Tables 1-2 layout, for the trained f and g, beside the paper's."""
    lines = []
    for which, table in (("f", 1), ("g", 2)):
        s = result.structure(which)
        paper = PAPER_TABLES[which]
        lines.append(f"Structure of the FWN for {which}(x)  (paper's Table {table}: {len(paper)} rules, "
                     f"{sum(t for _, t in paper)} wavelets; dilations {[d for d, _ in paper]}, "
                     f"wavelets {[t for _, t in paper]})")
        lines.append(f"  number of fuzzy rules / sub-WNNs    {len(s)}")
        lines.append(f"  total efficient wavelets by OLS     {sum(t for _, t in s)}")
        w = max(4, *(len(str(d)) + 1 for d, _ in s))
        lines.append("  rule                        " + "".join(f"{'R' + str(i + 1):>{w}}" for i in range(len(s))))
        lines.append("  dilation M_i                " + "".join(f"{d:>{w}}" for d, _ in s))
        lines.append("  wavelets (neurons) T_i      " + "".join(f"{t:>{w}}" for _, t in s))
    return "\n".join(lines)


def report(result: TrainResult) -> str:
    m = result.metrics
    ols = result.ols
    lat = result.lattice
    ds = result.dataset
    out = [f"dataset: {ds['samples']} samples ({ds['train']} train, {ds['validation']} validation, time blocks) "
           f"from {len(ds['sources'])} log(s), {ds['segments']} segment(s); state and x2' from: {ds['method']}",
           f"lattice: dilations {lat['dilations'][0]}..{lat['dilations'][-1]}, support {lat['support']:g}, "
           f"core {lat['core']}, min_samples {lat['min_samples']:g}, "
           f"input_scale {lat['input_scale']}: {lat['candidates']} candidates (f and g) after pruning, "
           f"per dilation {lat['per_dilation']}",
           f"OLS: {len(ols.selected)} terms, sum ERR {ols.err_sum:.8f} (1 - sum {1 - ols.err_sum:.2e}), "
           f"stopped by {ols.stopped_by}; {result.timings_s['ols']:.2f} s",
           "", structure_table(result), "",
           "EKF (centres, widths, shapes, translations) + RLS (weights), validation-guarded:",
           f"  {'epoch':>5} {'train rms':>11} {'valid rms':>11} {'step':>9}  kept"]
    for e in result.refined.history:
        out.append(f"  {e.epoch:>5} {e.train_rms:>11.5g} {e.valid_rms:>11.5g} {e.step_norm:>9.3g}  "
                   f"{'yes' if e.accepted else 'no (undone)'}")
    out.append(f"  converged: {result.refined.converged}; {result.timings_s['refine']:.2f} s")
    out.append("")
    out.append(f"validation: rms of the x2' residual {m['valid_rms_xdot2']:.5g} rad/s^2 "
               f"(after OLS {m['valid_rms_xdot2_ols']:.5g})")
    if m.get("truth_known"):
        out.append(f"  f_hat vs f: rms {m['f_rms_valid']:.4g} = {m['f_rms_valid_pct']:.2f}% of f's range "
                   f"{m['f_range_region']:.4g} over the region (after OLS {m['f_rms_valid_ols']:.4g})")
        out.append(f"  g_hat vs g: rms {m['g_rms_valid']:.4g} = {m['g_rms_valid_pct']:.2f}% of g's range "
                   f"{m['g_range_region']:.4g} over the region (after OLS {m['g_rms_valid_ols']:.4g})")
        out.append(f"  on a grid over the region {m['region']}, where data are "
                   f"({100 * m['region_covered_fraction']:.0f}% of it): f rms {m['f_rms_region_covered']:.4g}, "
                   f"g rms {m['g_rms_region_covered']:.4g}; whole region: f {m['f_rms_region_all']:.4g}, "
                   f"g {m['g_rms_region_all']:.4g}")
    else:
        out.append("  (the true f and g are unknown for these logs: no truth comparison)")
    flag = "ok" if m["g_hat_positive"] else f"BELOW epsilon_g={result.config.epsilon_g:g}: the controller floors it"
    out.append(f"  min g_hat over the region {m['g_hat_min_region']:.4g} ({flag}); where data are "
               f"{m['g_hat_min_covered']:.4g}")
    return "\n".join(out)


def plot(result: TrainResult, data: Dataset, path: str, n: int = 81) -> bool:
    """PNG of f_hat vs f and g_hat vs g over the region (needs the true plant); False if unknown."""
    params = truth_params(data.plant)
    if params is None:
        return False
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes, X = region_grid(result.config.region, n)
    fh, gh = evaluate(result.pair, X)
    fg = true_fg(params, X)
    shape = (len(axes[0]), len(axes[1]))
    fig, ax = plt.subplots(2, 3, figsize=(14, 8), constrained_layout=True)
    sub = data.x[:: max(1, len(data) // 3000)]
    for row, (name, est, tru) in enumerate((("f", fh, fg[:, 0]), ("g", gh, fg[:, 1]))):
        lo, hi = float(min(est.min(), tru.min())), float(max(est.max(), tru.max()))
        lim = float(np.max(np.abs(est - tru))) or 1.0
        panels: tuple[tuple[str, np.ndarray, str, float, float], ...] = (
            (f"{name}(x) true", tru, "viridis", lo, hi), (f"{name}_hat(x) trained", est, "viridis", lo, hi),
            (f"{name}_hat - {name}", est - tru, "RdBu_r", -lim, lim))
        for col, (title, v, cmap, vmin, vmax) in enumerate(panels):
            a = ax[row, col]
            im = a.pcolormesh(axes[1], axes[0], v.reshape(shape), shading="auto", cmap=cmap, vmin=vmin, vmax=vmax)
            fig.colorbar(im, ax=a)
            if col == 2:
                a.scatter(sub[:, 1], sub[:, 0], s=0.5, c="k", alpha=0.15, linewidths=0)
            a.set_xlim(*result.config.region[1])
            a.set_ylim(*result.config.region[0])
            a.set_title(title)
            a.set_xlabel("x2 [rad/s]")
            a.set_ylabel("x1 [rad]")
    m = result.metrics
    fig.suptitle(f"trained FWN vs true pendulum: validation rms f {m['f_rms_valid']:.3g} "
                 f"({m['f_rms_valid_pct']:.2f}% of range), g {m['g_rms_valid']:.3g} ({m['g_rms_valid_pct']:.2f}%); "
                 "dots: training data")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


