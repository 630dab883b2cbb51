"""From logged cycles to regression samples (x, u, x2') of x2' = f(x) + g(x) u (the paper's eq. (25)).

Input: one dict of equal-length arrays per run, the shape `logs.reader.read_cycles` returns:
cycle, t_s, y_rad, u_n (the command the plant applied), and, when the emulator logged its
true state, x1_rad, x2_rad_s (NaN where unknown).  A run is cut into segments wherever the
cycle counter does not advance by one (a new case, a gap); derivatives never cross a cut.

Two ways to get the state and x2' (recorded per segment, in Dataset.methods):

  "truth"   the emulator's state: u_k is held over [t_k, t_k+1] (zero-order hold), so
            (x2[k+1] - x2[k]) / dt is the mean of f + g u_k over the interval; the sample is
            x = (x[k] + x[k+1]) / 2 (the midpoint), u = u_k.  Error O(dt^2).
  "savgol"  no true state: non-causal Savitzky-Golay filters (window savgol_window_s, order
            savgol_order) on y.  x1 = S(y), x2 = S'(y) (the SG first derivative), and
            x2' = S(D2 y) with D2 y[k] = (y[k+1] - 2 y[k] + y[k-1]) / dt^2.  Under zero-order
            hold D2 y[k] is exactly the triangle-weighted mean of f + g u over [t_k-1, t_k+1],
            whose u part is (u[k-1] + u[k]) / 2; that centred u goes through the same
            smoother S, so both sides of x2' = f + g u see the same filter (smoothing y''
            with SG's own second-derivative kernel instead biases the fit badly where the
            PRBS switches: 6.6 vs 0.2 rad/s^2 rms on noise-free data).  Half a window at each
            end of a segment is dropped.

Samples are then decimated (every `decimate`-th) and split into training and validation
by time blocks of block_s: every `validation_every`-th block (counted over all segments)
is validation, so both sets span the whole run and neighbouring samples do not leak.

Refused with DataError (exit 2 in `hil train`), naming the problem: a missing channel, NaN or
infinite samples in t_s, y_rad or u_n, too few samples, a state that does not move, and no
excitation -- a command that is (almost) a function of the state, so that f and g cannot be
separated: less than MIN_EXCITATION of var(u) left unexplained by a cubic polynomial of x.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import scipy.signal

from controller.errors import HilError, LogError

REQUIRED = ("t_s", "y_rad", "u_n")
TRUTH = ("x1_rad", "x2_rad_s")
MIN_SAMPLES = 200
# Share of var(u) that a cubic polynomial of the state must leave unexplained.  Measured on the
# excite scenario (4 cases x 3 s): PD alone 3.9% (the derivative filter's lag only), excitation
# at 2% of the shipped amplitudes 29%, shipped amplitudes 74%.
MIN_EXCITATION = 0.10


class DataError(HilError):
    """The data cannot train a model: missing channels, NaN, too few samples, no excitation."""


@dataclass(frozen=True)
class DatasetOptions:
    method: str = "auto"              # "auto" (truth where logged, else savgol), "truth", "savgol"
    savgol_window_s: float = 0.041
    savgol_order: int = 3
    decimate: int = 3
    block_s: float = 1.0
    validation_every: int = 5         # every 5th block -> validation (20 %)
    validation_offset: int = 2

    def __post_init__(self) -> None:
        if self.method not in ("auto", "truth", "savgol"):
            raise DataError(f"dataset method must be auto, truth or savgol, got {self.method!r}")
        if not self.savgol_window_s > 0:
            raise DataError(f"savgol_window_s must be > 0, got {self.savgol_window_s!r}")
        if not 2 <= self.savgol_order <= 6:
            raise DataError(f"savgol_order must be in 2..6, got {self.savgol_order!r}")
        if self.decimate < 1:
            raise DataError(f"decimate must be >= 1, got {self.decimate!r}")
        if not self.block_s > 0:
            raise DataError(f"block_s must be > 0, got {self.block_s!r}")
        if self.validation_every < 2:
            raise DataError(f"validation_every must be >= 2, got {self.validation_every!r}")


@dataclass(frozen=True)
class Dataset:
    """Regression samples; row i: state x[i] (N, 2), force u[i], target xdot2[i] at time t_s[i]."""

    x: np.ndarray
    u: np.ndarray
    xdot2: np.ndarray
    t_s: np.ndarray
    segment: np.ndarray               # (N,) index into methods/sources
    validation: np.ndarray            # (N,) bool
    methods: tuple[str, ...]          # per segment: "truth" or "savgol"
    sources: tuple[str, ...]          # per segment: where it came from
    plant: dict[str, Any] | None = None   # the plant table of the run(s), when known and shared
    info: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.u)

    @property
    def method(self) -> str:
        s = set(self.methods)
        return s.pop() if len(s) == 1 else "mixed"

    def subset(self, mask: np.ndarray) -> "Dataset":
        return replace(self, x=self.x[mask], u=self.u[mask], xdot2=self.xdot2[mask], t_s=self.t_s[mask],
                       segment=self.segment[mask], validation=self.validation[mask])

    @property
    def train(self) -> "Dataset":
        return self.subset(~self.validation)

    @property
    def valid(self) -> "Dataset":
        return self.subset(self.validation)

    def save_npz(self, path: str | Path) -> None:
        import json
        np.savez_compressed(path, x=self.x, u=self.u, xdot2=self.xdot2, t_s=self.t_s, segment=self.segment,
                            validation=self.validation, methods=np.array(self.methods),
                            sources=np.array(self.sources),
                            meta=np.array(json.dumps({"plant": self.plant, "info": self.info})))


def load_npz(path: str | Path) -> Dataset:
    """A dataset saved by Dataset.save_npz (the stop-gap format of `hil excite --npz`)."""
    import json
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise DataError(f"cannot read dataset {path}: {e}") from None
    missing = [k for k in ("x", "u", "xdot2", "t_s", "segment", "validation", "methods") if k not in z]
    if missing:
        raise DataError(f"{path}: not a dataset file, missing array(s) {', '.join(missing)}")
    meta = json.loads(str(z["meta"])) if "meta" in z else {}
    return Dataset(z["x"], z["u"], z["xdot2"], z["t_s"], z["segment"], z["validation"].astype(bool),
                   tuple(str(m) for m in z["methods"]),
                   tuple(str(s) for s in z["sources"]) if "sources" in z else (str(path),) * len(z["methods"]),
                   meta.get("plant"), meta.get("info", {}))


def cycles_from_run(run: Any) -> dict[str, np.ndarray]:
    """The read_cycles dict of a hil.lockstep CaseRun (truth from the emulator, u as applied)."""
    n = len(run.t_s)
    status = np.array([d.status for d in run.diagnostics], dtype=np.int64) if run.diagnostics else np.zeros(n)
    return {"cycle": np.arange(n, dtype=np.int64), "t_s": np.asarray(run.t_s, float),
            "y_rad": np.asarray(run.y, float), "u_n": np.asarray(run.u, float),
            "x1_rad": np.asarray(run.x[:, 0], float), "x2_rad_s": np.asarray(run.x[:, 1], float),
            "status": status}


def _segments(cycles: Mapping[str, np.ndarray], n: int) -> list[slice]:
    cyc = cycles.get("cycle")
    if cyc is None:
        return [slice(0, n)]
    cyc = np.asarray(cyc)
    cuts = np.flatnonzero(np.diff(cyc) != 1) + 1
    edges = [0, *cuts.tolist(), n]
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def _truth_samples(t: np.ndarray, x1: np.ndarray, x2: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, ...]:
    dt = np.diff(t)
    x = np.column_stack([(x1[:-1] + x1[1:]) / 2, (x2[:-1] + x2[1:]) / 2])
    return x, u[:-1], np.diff(x2) / dt, (t[:-1] + t[1:]) / 2


def _savgol_samples(t: np.ndarray, y: np.ndarray, u: np.ndarray, opt: DatasetOptions,
                    where: str) -> tuple[np.ndarray, ...]:
    dt = float(np.median(np.diff(t)))
    if not np.allclose(np.diff(t), dt, rtol=1e-6, atol=1e-12):
        raise DataError(f"{where}: samples are not evenly spaced in time; the Savitzky-Golay estimate needs "
                        "a fixed period")
    w = int(round(opt.savgol_window_s / dt)) | 1
    w = max(w, opt.savgol_order + 2 + (opt.savgol_order % 2 == 0))
    if len(y) < 2 * w:
        return (np.empty((0, 2)),) + (np.empty(0),) * 3
    sg = dict(window_length=w, polyorder=opt.savgol_order, delta=dt, mode="interp")
    x1 = scipy.signal.savgol_filter(y, deriv=0, **sg)
    x2 = scipy.signal.savgol_filter(y, deriv=1, **sg)
    d2 = np.empty_like(y)
    d2[1:-1] = (y[2:] - 2.0 * y[1:-1] + y[:-2]) / (dt * dt)
    d2[0], d2[-1] = d2[1], d2[-2]                          # dropped below with the edges
    a = scipy.signal.savgol_filter(d2, deriv=0, **sg)
    uc = np.concatenate([[u[0]], (u[:-1] + u[1:]) / 2])   # the held command, centred on each sample
    us = scipy.signal.savgol_filter(uc, deriv=0, **sg)
    keep = slice(w // 2 + 1, len(y) - w // 2 - 1)
    return np.column_stack([x1, x2])[keep], us[keep], a[keep], t[keep]


def samples_from_cycles(cycles: Mapping[str, np.ndarray], source: str = "run",
                        options: DatasetOptions = DatasetOptions()) -> list[tuple[str, tuple[np.ndarray, ...]]]:
    """Per segment of one run: (method, (x, u, xdot2, t)), before decimation and splitting."""
    missing = [k for k in REQUIRED if k not in cycles]
    if missing:
        raise DataError(f"{source}: the log has no channel {', '.join(missing)} "
                        f"(needs {', '.join(REQUIRED)}; found: {', '.join(sorted(cycles)) or 'none'})")
    t = np.asarray(cycles["t_s"], float)
    n = len(t)
    for k in REQUIRED:
        if len(cycles[k]) != n:
            raise DataError(f"{source}: channel {k} has {len(cycles[k])} samples, t_s has {n}")
    y = np.asarray(cycles["y_rad"], float)
    u = np.asarray(cycles["u_n"], float)
    for name, v in (("t_s", t), ("y_rad", y), ("u_n", u)):
        bad = ~np.isfinite(v)
        if bad.any():
            first = int(np.flatnonzero(bad)[0])
            raise DataError(f"{source}: {int(bad.sum())} of {n} samples of {name} are NaN or infinite "
                            f"(first at row {first}); remove or re-record them")
    has_truth = all(k in cycles for k in TRUTH)
    if options.method == "truth" and not has_truth:
        raise DataError(f"{source}: method 'truth' needs channels {', '.join(TRUTH)}, the log has none")
    out = []
    for sl in _segments(cycles, n):
        ts = t[sl]
        if len(ts) < 3:
            continue
        if np.any(np.diff(ts) <= 0):
            raise DataError(f"{source}: t_s does not increase within a run (rows {sl.start}..{sl.stop})")
        use_truth = False
        if has_truth and options.method != "savgol":
            x1 = np.asarray(cycles["x1_rad"], float)[sl]
            x2 = np.asarray(cycles["x2_rad_s"], float)[sl]
            use_truth = bool(np.all(np.isfinite(x1)) and np.all(np.isfinite(x2)))
            if options.method == "truth" and not use_truth:
                raise DataError(f"{source}: method 'truth' but the true state is NaN in rows "
                                f"{sl.start}..{sl.stop}")
        if use_truth:
            out.append(("truth", _truth_samples(ts, x1, x2, u[sl])))
        else:
            out.append(("savgol", _savgol_samples(ts, y[sl], u[sl], options, source)))
    return out


def build_dataset(runs: Sequence[tuple[str, Mapping[str, np.ndarray]]],
                  options: DatasetOptions = DatasetOptions(), plant: dict[str, Any] | None = None,
                  min_samples: int = MIN_SAMPLES, check: bool = True) -> Dataset:
    """Samples of every (source, cycles) run, decimated, split by time blocks (check: check_dataset)."""
    xs: list[np.ndarray] = []
    us: list[np.ndarray] = []
    ds: list[np.ndarray] = []
    ts: list[np.ndarray] = []
    segs: list[np.ndarray] = []
    vals: list[np.ndarray] = []
    methods: list[str] = []
    sources: list[str] = []
    block = 0
    for source, cycles in runs:
        for method, (x, u, d, t) in samples_from_cycles(cycles, source, options):
            if len(u) == 0:
                continue
            sel = slice(0, None, options.decimate)
            x, u, d, t = x[sel], u[sel], d[sel], t[sel]
            b = np.floor((t - t[0]) / options.block_s).astype(int) + block
            block = int(b[-1]) + 1
            vals.append(b % options.validation_every == options.validation_offset % options.validation_every)
            segs.append(np.full(len(u), len(methods)))
            methods.append(method)
            sources.append(source)
            xs.append(x)
            us.append(u)
            ds.append(d)
            ts.append(t)
    if not xs:
        raise DataError(f"too few samples: the log(s) hold no usable segment (need at least {min_samples})")
    data = Dataset(np.concatenate(xs), np.concatenate(us), np.concatenate(ds), np.concatenate(ts),
                   np.concatenate(segs), np.concatenate(vals), tuple(methods), tuple(sources), plant,
                   {"options": {k: getattr(options, k) for k in options.__dataclass_fields__}})
    if check:
        check_dataset(data, min_samples)
    return data


def check_dataset(data: Dataset, min_samples: int = MIN_SAMPLES) -> None:
    """Refuse data that cannot identify f and g, with the reason."""
    n = len(data)
    if n < min_samples:
        raise DataError(f"too few samples: {n} after decimation (need at least {min_samples}); "
                        "log a longer excitation run or lower --decimate")
    for name, v in (("x", data.x), ("u", data.u), ("xdot2", data.xdot2)):
        if not np.all(np.isfinite(v)):
            raise DataError(f"{int((~np.isfinite(v)).sum())} samples of {name} are NaN after differentiation")
    nv = int(data.validation.sum())
    if nv < 10 or n - nv < min_samples:
        raise DataError(f"too few samples for a train/validation split: {n - nv} train, {nv} validation "
                        f"(blocks of {data.info.get('options', {}).get('block_s', '?')} s); log a longer run")
    spread = np.ptp(data.x, axis=0)
    if np.any(spread <= 1e-9):
        raise DataError("no excitation: the state does not move (x1 and x2 span "
                        f"{spread.tolist()}); the regression is rank-deficient")
    ratio = excitation_ratio(data.x, data.u)
    if ratio < MIN_EXCITATION:
        raise DataError(
            f"no excitation: the command is (almost) a function of the state, only {100 * ratio:.1f}% of its "
            f"variance is not explained by x (need >= {100 * MIN_EXCITATION:g}%), so f and g cannot be "
            "separated (rank-deficient regression); record with `hil excite` and non-zero excitation amplitudes")


def excitation_ratio(x: np.ndarray, u: np.ndarray, degree: int = 3) -> float:
    """Fraction of var(u) not explained by a degree-3 polynomial of the state (0: u = u(x), no excitation)."""
    var = float(np.var(u))
    if var <= 1e-18:
        return 0.0
    z = (x - x.mean(axis=0)) / np.maximum(x.std(axis=0), 1e-12)
    cols = [np.ones(len(u))]
    for i in range(degree + 1):
        for j in range(degree + 1 - i):
            if i + j:
                cols.append(z[:, 0] ** i * z[:, 1] ** j)
    A = np.column_stack(cols)
    coef, *_ = np.linalg.lstsq(A, u, rcond=None)
    return float(np.var(u - A @ coef) / var)


def dataset_from_cycles(cycles: Iterable[Mapping[str, np.ndarray]], options: DatasetOptions = DatasetOptions(),
                        plant: dict[str, Any] | None = None, min_samples: int = MIN_SAMPLES) -> Dataset:
    """build_dataset over read_cycles-shaped dicts (tests and in-process runs)."""
    return build_dataset([(f"run {i}", c) for i, c in enumerate(cycles)], options, plant, min_samples)


def _plant_table(info: Any) -> dict[str, Any] | None:
    """The plant table of a log's run info, if it carries the config document."""
    if info is None:
        return None
    for key in ("config_doc", "config", "scenario"):
        doc = info.get(key) if isinstance(info, Mapping) else getattr(info, key, None)
        if isinstance(doc, str):
            import json
            try:
                doc = json.loads(doc)
            except ValueError:
                continue
        if isinstance(doc, Mapping):
            if isinstance(doc.get("plant"), Mapping):
                return dict(doc["plant"])
            raw = doc.get("raw")
            if isinstance(raw, Mapping) and isinstance(raw.get("plant"), Mapping):
                return dict(raw["plant"])
    return None


def load_log(path: str | Path, recover: bool = False) -> tuple[str, Any, dict[str, Any] | None]:
    """One log's part of a dataset: (source, cycles, plant table) of an MCAP log, or
    (source, Dataset, None) of an .npz dataset.  A module-level function, so an executor
    can run it in another process.  recover: read a log that was not finalised (or is
    damaged) up to what is intact."""
    path = Path(path)
    if path.suffix == ".npz":
        return str(path), load_npz(path), None
    try:
        from logs.reader import read_cycles, read_run_info
    except ImportError:
        raise DataError(f"{path}: reading MCAP logs needs logs.reader, which this build lacks; "
                        "use an .npz dataset from `hil excite --npz`") from None
    try:
        cycles = read_cycles(path, recover=recover)
    except LogError as e:
        raise DataError(str(e) if str(e).startswith(str(path)) else f"{path}: {e}") from None
    try:
        info = read_run_info(path, recover=recover)
    except LogError:  # the run info only adds the truth comparison
        info = None
    return str(path), cycles, _plant_table(info)


MapFn = Callable[[Callable[[Any], Any], Sequence[Any]], Iterable[Any]]


def dataset_from_logs(paths: Sequence[str | Path], options: DatasetOptions = DatasetOptions(),
                      min_samples: int = MIN_SAMPLES, recover: bool = False, map_fn: MapFn = map) -> Dataset:
    """The dataset of one or more MCAP logs (via logs.reader), or of .npz files from `hil excite --npz`.
    recover: read logs that were not finalised (or are damaged) up to what is intact.
    The same file given twice is refused (it would count its samples twice).
    map_fn(load_log, paths) reads the logs, results in path order: the builtin map by
    default, or an executor's ordered map (hil.studies.executors) to read them in parallel."""
    seen: dict[tuple[int, int], Path] = {}
    for p in paths:                     # bad paths stop here, before any log is read
        path = Path(p)
        if not path.exists():
            raise DataError(f"no such log file: {path}")
        if path.is_dir():
            raise DataError(f"{path} is a directory, not a log file")
        st = path.stat()
        if (st.st_dev, st.st_ino) in seen:
            raise DataError(f"{path} is given twice (also as {seen[st.st_dev, st.st_ino]}): its samples would "
                            "count twice")
        seen[st.st_dev, st.st_ino] = path
    loaded = list(map_fn(functools.partial(load_log, recover=recover), list(paths)))
    runs = [(src, c) for src, c, _ in loaded if not isinstance(c, Dataset)]
    plants = [pl for _, c, pl in loaded if not isinstance(c, Dataset)]
    npz = [c for _, c, _ in loaded if isinstance(c, Dataset)]
    if npz and runs:
        raise DataError("mix of .npz datasets and MCAP logs: train from one kind at a time")
    if npz:
        data = merge(npz)
        check_dataset(data, min_samples)
        return data
    plant = plants[0] if plants and all(pl == plants[0] for pl in plants) else None
    return build_dataset(runs, options, plant, min_samples)


def merge(parts: Sequence[Dataset]) -> Dataset:
    """Several datasets as one (segments renumbered)."""
    if len(parts) == 1:
        return parts[0]
    offs = np.cumsum([0] + [len(p.methods) for p in parts])
    plant = parts[0].plant if all(p.plant == parts[0].plant for p in parts) else None
    return Dataset(np.concatenate([p.x for p in parts]), np.concatenate([p.u for p in parts]),
                   np.concatenate([p.xdot2 for p in parts]), np.concatenate([p.t_s for p in parts]),
                   np.concatenate([p.segment + o for p, o in zip(parts, offs)]),
                   np.concatenate([p.validation for p in parts]),
                   sum((p.methods for p in parts), ()), sum((p.sources for p in parts), ()), plant,
                   parts[0].info)
