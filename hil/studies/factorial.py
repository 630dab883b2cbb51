"""The factorial study of issue 14 on the sweep engine: AFWNC vs HAFC vs AFNC over gains, prior
quality, baseline form, observer start, force limit and noise seeds, with an equal tuning budget.

The study file (hil/studies/factorial.toml) names the factors; this module turns it into sweep
specs (hil.studies.sweep, one lockstep run per point, rows in Parquet, resumable) in two stages:

  1. tuning: every method gets the same budget per gain set, len(rate_scales) settings of its
     learning rates (AFWNC gamma_f, gamma_g; HAFC gamma_f, gamma_g, gamma_d; AFNC the RLS initial
     covariances p0_f, p0_g, its gain), each scored on the tuning conditions (tuning_priors,
     observer start measured, no limit) with the held-out tuning seed; the setting with the lowest
     mean ISE over 10 s (a run not stable scores infinity) is kept;
  2. evaluation: each method at its kept setting over gains x prior x fraction x seeds.
     The AFWNC has no baseline factor: it runs every (observer start, limit) pair of the fraction;
     a published baseline does not read the model file, so it has no prior factor (prior "n/a").

Every stage's rows land in OUT/STAGE/ (a sweep directory); `run_study` skips what is on disk.
"""

from __future__ import annotations

import json
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.studies.executors import Executor
from hil.studies.priors import LEVELS, model_name
from hil.studies.sweep import SweepSpec, parse_spec, read_results, run_sweep, toml_literal

STUDY_FILE = Path(__file__).with_name("factorial.toml")
KINDS = ("afwnc", "hafc", "afnc")
# method -> (controller kind, baseline form or None for the AFWNC)
METHODS: dict[str, tuple[str, str | None]] = {
    "afwnc": ("afwnc", None), "hafc": ("hafc", "bench"), "afnc": ("afnc", "bench"),
    "hafc-published": ("hafc", "published"), "afnc-published": ("afnc", "published")}
# the learning rates the tuning budget scales, per kind, with their defaults
RATES: dict[str, dict[str, float]] = {
    "afwnc": {"gamma_f": 20.0, "gamma_g": 2.0},
    "hafc": {"gamma_f": 2000.0, "gamma_g": 5.0, "gamma_d": 2000.0},
    "afnc": {"p0_f": 1.0, "p0_g": 1e-3}}
LIMIT_N = 50.0
NO_PRIOR = "n/a"
STUDY_KEYS = {"name", "scenario", "set", "cases", "seeds", "tuning_seed", "rate_scales", "tuning_priors",
              "priors", "full_prior_gains", "screen_priors", "gains", "fraction"}


@dataclass(frozen=True)
class Study:
    name: str
    scenario: str
    sets: tuple[str, ...]
    cases: tuple[int, ...]
    seeds: tuple[int, ...]
    tuning_seed: int
    rate_scales: tuple[float, ...]
    tuning_priors: tuple[str, ...]
    priors: tuple[str, ...]
    full_prior_gains: tuple[str, ...]        # gain sets that run every prior level ...
    screen_priors: tuple[str, ...]           # ... the others only these
    gains: dict[str, tuple[float, ...]]
    fraction: tuple[dict[str, str], ...]     # baseline, observer_start, limit

    def priors_at(self, gains: str) -> tuple[str, ...]:
        return self.priors if gains in self.full_prior_gains else self.screen_priors

    @property
    def conditions(self) -> list[str]:
        """The (observer start, limit) pairs of the fraction, as condition names: 'measured/off'."""
        return list(dict.fromkeys(f"{f['observer_start']}/{f['limit']}" for f in self.fraction))


def _list(doc: dict[str, Any], key: str, tp: type) -> tuple[Any, ...]:
    v = doc.get(key)
    if not isinstance(v, list) or not v or not all(isinstance(x, tp) and not isinstance(x, bool) for x in v):
        raise ConfigError(f"study {key} must be a non-empty list of {tp.__name__}, got {v!r}")
    return tuple(v)


def parse_study(doc: dict[str, Any]) -> Study:
    """A Study from its TOML document; every error names the key and the value."""
    unknown = sorted(set(doc) - STUDY_KEYS)
    if unknown:
        raise ConfigError(f"unknown study key {unknown[0]} (known: {', '.join(sorted(STUDY_KEYS))})")
    priors = _list(doc, "priors", str) + _list(doc, "tuning_priors", str) + _list(doc, "screen_priors", str)
    for p in priors:
        if p not in LEVELS:
            raise ConfigError(f"study priors: {p!r} is not a prior level ({', '.join(LEVELS)})")
    gains = doc.get("gains")
    if not isinstance(gains, dict) or not gains:
        raise ConfigError(f"study gains must be a table NAME = [pole, pole], got {gains!r}")
    for k, v in gains.items():
        if not isinstance(v, list) or len(v) != 2 or not all(isinstance(x, (int, float)) and x < 0 for x in v):
            raise ConfigError(f"study gains.{k} must be two negative poles, got {v!r}")
    fraction = doc.get("fraction")
    if not isinstance(fraction, list) or not fraction:
        raise ConfigError(f"study fraction must be a list of [[fraction]] tables, got {fraction!r}")
    allowed = {"baseline": ("bench", "published"), "observer_start": ("measured", "zero"), "limit": ("off", "on")}
    for i, f in enumerate(fraction):
        if not isinstance(f, dict) or set(f) != set(allowed):
            raise ConfigError(f"study fraction[{i}] must set exactly {', '.join(allowed)}, got {f!r}")
        for k, ok in allowed.items():
            if f[k] not in ok:
                raise ConfigError(f"study fraction[{i}].{k} must be one of {', '.join(ok)}, got {f[k]!r}")
    scales = _list(doc, "rate_scales", (int, float))   # type: ignore[arg-type]
    if not all(s > 0 for s in scales):
        raise ConfigError(f"study rate_scales must be positive, got {list(scales)}")
    ts = doc.get("tuning_seed", 0)
    seeds = _list(doc, "seeds", int)
    if isinstance(ts, bool) or not isinstance(ts, int) or ts in seeds:
        raise ConfigError(f"study tuning_seed must be an integer not among the seeds, got {ts!r}")
    return Study(name=str(doc.get("name", "factorial")), scenario=str(doc.get("scenario", "part-a")),
                 sets=tuple(doc.get("set", [])), cases=tuple(doc.get("cases", [0])), seeds=seeds,
                 tuning_seed=ts, rate_scales=tuple(float(s) for s in scales),
                 tuning_priors=_list(doc, "tuning_priors", str), priors=_list(doc, "priors", str),
                 full_prior_gains=tuple(doc.get("full_prior_gains", list(gains))),
                 screen_priors=_list(doc, "screen_priors", str),
                 gains={k: tuple(float(x) for x in v) for k, v in gains.items()}, fraction=tuple(fraction))


def load_study(path: str | Path = STUDY_FILE) -> Study:
    try:
        return parse_study(tomllib.loads(Path(path).read_text()))
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"study file {path}: {e}") from None


def small(study: Study) -> Study:
    """The suite's version: the first gain set, two priors, one seed, no tuning, one fraction
    entry per baseline form (every method and condition kind still appears)."""
    first = {b: next(f for f in study.fraction if f["baseline"] == b) for b in ("bench", "published")}
    return Study(study.name + "-small", study.scenario, study.sets, study.cases, study.seeds[:1],
                 study.tuning_seed, (1.0,), study.tuning_priors[:1], ("exact", "none"), (), ("exact", "none"),
                 dict(list(study.gains.items())[:1]), tuple(first.values()))


# ---------------------------------------------------------------- the --set items of each level

def gain_sets(poles: tuple[float, ...]) -> list[str]:
    return [f"controller.{k}.controller_poles={toml_literal(list(poles))}" for k in KINDS]


def rate_sets(method: str, scale: float) -> list[str]:
    kind = METHODS[method][0]
    return [f"controller.{kind}.{name}={toml_literal(v * scale)}" for name, v in RATES[kind].items()]


def method_sets(method: str, scale: float) -> list[str]:
    kind, form = METHODS[method]
    sets = [f'controller.kind="{kind}"']
    if form is not None:
        sets.append(f'controller.{kind}.form="{form}"')
    return sets + rate_sets(method, scale)


def condition_sets(condition: str) -> list[str]:
    start, limit = condition.split("/")
    sets = [f'controller.{k}.observer_start="{start}"' for k in KINDS]
    return sets + ([f"controller.force_limit_n={LIMIT_N!r}"] if limit == "on" else [])


def prior_sets(prior: str) -> list[str]:
    return [] if prior == NO_PRIOR else [f'controller.model="{model_name(prior)}"']


# ---------------------------------------------------------------- the stages as sweep specs

def _spec(study: Study, name: str, axes: dict[str, dict[str, list[str]]], seeds: tuple[int, ...]) -> SweepSpec:
    doc: dict[str, Any] = {"name": name, "scenario": study.scenario, "set": list(study.sets),
                           "cases": list(study.cases),
                           "axes": {k: {"levels": v} for k, v in axes.items()}}
    doc["axes"]["sensor.seed"] = {"values": list(seeds)}
    return parse_spec(doc)


def tuning_specs(study: Study) -> list[SweepSpec]:
    """Stage 1: per method family, every gain set x rate scale x tuning condition, tuning seed."""
    gains = {g: gain_sets(p) for g, p in study.gains.items()}
    cond = {"measured/off": condition_sets("measured/off")}
    out = []
    for fam, methods, priors in (("bench", ("afwnc", "hafc", "afnc"), study.tuning_priors),
                                 ("published", ("hafc-published", "afnc-published"), (NO_PRIOR,))):
        if fam == "published" and not any(f["baseline"] == "published" for f in study.fraction):
            continue
        # the method axis carries the scale: one level per (method, scale)
        levels = {f"{m}@{s:g}": method_sets(m, s) for m in methods for s in study.rate_scales}
        out.append(_spec(study, f"{study.name}-tune-{fam}",
                         {"gains": gains, "method": levels, "prior": {p: prior_sets(p) for p in priors},
                          "condition": cond}, (study.tuning_seed,)))
    return out


def choose_scales(study: Study, rows: list[dict[str, Any]]) -> dict[tuple[str, str], dict[str, Any]]:
    """(method, gains) -> {scale, score, scores}: the tuning budget spent, the best kept."""
    out: dict[tuple[str, str], dict[str, Any]] = {}
    for m in METHODS:
        for g in study.gains:
            scores = {}
            for s in study.rate_scales:
                rs = [r for r in rows if r["method"] == f"{m}@{s:g}" and r["gains"] == g]
                if not rs:
                    continue
                bad = any(r["status"] != "stable" or r["ise_10s"] is None for r in rs)
                scores[s] = float("inf") if bad else sum(r["ise_10s"] for r in rs) / len(rs)
            if scores:
                best = min(scores, key=lambda s: (scores[s], abs(s - 1.0)))
                out[(m, g)] = {"scale": best, "score": scores[best], "scores": scores, "settings": len(scores)}
    return out


def evaluation_specs(study: Study, chosen: dict[tuple[str, str], dict[str, Any]]) -> list[SweepSpec]:
    """Stage 2: per gain set, the AFWNC, the bench baselines and the published baselines."""
    out = []
    for g, poles in study.gains.items():
        gains = {g: gain_sets(poles)}
        def scale(m: str) -> float:
            return chosen[(m, g)]["scale"] if (m, g) in chosen else 1.0
        bench = [f"{f['observer_start']}/{f['limit']}" for f in study.fraction if f["baseline"] == "bench"]
        published = [f"{f['observer_start']}/{f['limit']}" for f in study.fraction if f["baseline"] == "published"]
        # ordered so that a study stopped early holds whole conditions: the published baselines (no
        # prior) first, then per prior level the AFWNC and the bench baselines
        blocks: list[tuple[str, tuple[str, ...], str, list[str]]] = (
            [("published", ("hafc-published", "afnc-published"), NO_PRIOR, published)] if published else [])
        for p in study.priors_at(g):
            blocks.append((f"afwnc-{p}", ("afwnc",), p, study.conditions))
            if bench:
                blocks.append((f"bench-{p}", ("hafc", "afnc"), p, bench))
        for block, methods, prior, conds in blocks:
            out.append(_spec(study, f"{study.name}-{g}-{block}",
                             {"gains": gains, "method": {m: method_sets(m, scale(m)) for m in methods},
                              "prior": {prior: prior_sets(prior)},
                              "condition": {c: condition_sets(c) for c in conds}}, study.seeds))
    return out


def run_study(study: Study, out_dir: str | Path, executor: Executor, show_progress: bool = True) -> dict[str, Any]:
    """Both stages, each sweep into OUT/NAME/; returns the index written to OUT/study.json."""
    out = Path(out_dir)
    tuning_rows: list[dict[str, Any]] = []
    tune = tuning_specs(study) if len(study.rate_scales) > 1 else []
    evals_n = sum(_points(s) for s in evaluation_specs(study, {}))
    print(f"study {study.name}: tuning {sum(_points(s) for s in tune)} runs, evaluation {evals_n} runs "
          f"-> {out}", file=sys.stderr, flush=True)
    for i, spec in enumerate(tune):
        print(f"study: stage 1 (tuning) sweep {i + 1}/{len(tune)}: {spec.name}", file=sys.stderr, flush=True)
        tuning_rows += run_sweep(spec, out / spec.name, executor, show_progress=show_progress).rows
    chosen = choose_scales(study, tuning_rows)
    index = {"study": study.name, "tuning": [s.name for s in tune],
             "chosen": [{"method": m, "gains": g, **v, "scores": {f"{k:g}": s for k, s in v["scores"].items()}}
                        for (m, g), v in chosen.items()],
             "budget": f"{len(study.rate_scales)} learning-rate settings per method and gain set "
                       f"(scales {', '.join(f'{s:g}' for s in study.rate_scales)} of the defaults), each scored "
                       f"on {len(study.tuning_priors)} tuning condition(s) with seed {study.tuning_seed}"
                       if tune else "1 setting per method (its default learning rates; stage 1 not run)"}
    (out).mkdir(parents=True, exist_ok=True)
    (out / "study.json").write_text(json.dumps({**index, "evaluation": []}, indent=1) + "\n")
    evals = evaluation_specs(study, chosen)
    for i, spec in enumerate(evals):
        print(f"study: stage 2 (evaluation) sweep {i + 1}/{len(evals)}: {spec.name}", file=sys.stderr, flush=True)
        _wait_for_priors(spec)
        run_sweep(spec, out / spec.name, executor, show_progress=show_progress)
        index["evaluation"] = [s.name for s in evals[:i + 1]]
        (out / "study.json").write_text(json.dumps(index, indent=1) + "\n")
    return index


def _wait_for_priors(spec: SweepSpec, timeout_s: float = 1800.0) -> None:
    """Wait (a while) for prior model files that `python -m hil.studies.priors` is still writing."""
    import time
    from controller.model_file import load_model
    from controller.errors import ModelFileError

    t0 = time.monotonic()
    for a in spec.axes:
        if a.key != "prior":
            continue
        for p in a.values:
            while True:
                try:
                    load_model(model_name(p)) if p != NO_PRIOR else None
                    break
                except ModelFileError:
                    if time.monotonic() - t0 > timeout_s:
                        raise
                    print(f"study: waiting for the prior model {model_name(p)}", file=sys.stderr, flush=True)
                    time.sleep(15)


def _points(spec: SweepSpec) -> int:
    n = len(spec.cases or (0,))
    for a in spec.axes:
        n *= len(a.values)
    return n


def study_rows(out_dir: str | Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Every evaluation row of a study directory so far (a running study: the rows on disk), and its index."""
    out = Path(out_dir)
    index = json.loads((out / "study.json").read_text())
    rows: list[dict[str, Any]] = []
    for name in index["evaluation"] + [n for n in _pending(out, index)]:
        try:
            rows += read_results(out / name)[0]
        except Exception:   # noqa: BLE001 - a sweep not started yet has nothing on disk
            continue
    return rows, index


def _pending(out: Path, index: dict[str, Any]) -> list[str]:
    """Sweep directories of the study that the index does not list yet (the one running)."""
    known = set(index["evaluation"]) | set(index["tuning"])
    return sorted(p.name for p in out.iterdir() if p.is_dir() and p.name not in known and "-tune-" not in p.name)
