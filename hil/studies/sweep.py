"""Sweeps: one lockstep run per point of a parameter space, one row per run, in a Parquet file.

A sweep spec (TOML) names a scenario, fixed --set items and axes over any key that
`hil sim --set` accepts, plus the initial state:

    name = "mass-length"
    scenario = "part-a"                  # shipped name, or a TOML path (relative to the spec)
    set = ["duration_s=10"]              # fixed overrides, as --set KEY=VALUE
    cases = [0]                          # which of the scenario's cases (default: all)
    samples = 64                         # points drawn for the sampled axes ...
    seed = 0                             # ... with this seed
    [axes."controller.kind"]
    values = ["afwnc", "hafc", "afnc"]   # a list
    [axes."x0[0]"]
    grid = [-1.0, 1.0, 21]               # start, stop, count (both ends included)
    [axes."plant.m"]
    lhs = [0.05, 0.15]                   # Latin hypercube (or: random = [low, high], uniform)
    [axes.gains.levels]                  # named levels, each a list of --set items (a factor whose
    fast = ["controller.afwnc.controller_poles=[-50.0, -50.0]"]   # level changes several keys);
    slow = ["controller.afwnc.controller_poles=[-10.0, -10.0]"]   # the row holds the level's name

`x0` (a list of [x1, x2] pairs), `x0[0]` and `x0[1]` set the initial state; a component not
swept comes from the case.  Listed axes form a full grid (the first varies slowest); the
sampled axes (all `lhs` or all `random`) share `samples` points drawn jointly, the same
for every grid point.  Every point is one `hil sim` run of one case: its --set items are
stored in its row, so any row can be re-run by hand.  ``bus = "virtual"`` runs each point with
both CAN nodes of the scenario's actuator over python-can's virtual bus instead
(hil.virtual_pair; bench: the same rows, bit for bit, as in process).

run_point() is pure in what it returns (wall_s aside): the same point gives the same row
on any executor.  Rows land in DIR/parts/ as they finish (readable after a crash); a sweep
started again skips the points already done; at the end DIR/results.parquet holds every
row in point order and DIR/summary.json the counts.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
import tomllib
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.config import load_scenario, make_controller, scenario_names
from hil.errors import ConfigError, HilError
from hil.studies.executors import Executor

SPEC_KEYS = {"name", "description", "scenario", "set", "cases", "samples", "seed", "axes", "bus"}
BUSES = ("none", "virtual")   # none: in-process lockstep; virtual: both CAN nodes over python-can
AXIS_KINDS = ("values", "grid", "random", "lhs", "levels")
X0_KEYS = ("x0", "x0[0]", "x0[1]")
METRICS = ("ise_10s", "iae_10s", "ise_20s", "iae_20s", "max_abs_u", "settling_time_s", "overshoot_rad",
           "max_abs_x1_rad")
SCHEMA_KEY = b"hil.sweep"
ROW_VERSION = 1               # bump when what a row holds changes: rows on disk of another version are re-run
FAULT = "fault"               # the run raised (a bad combination of settings, or a bug): see the row's error
STATUSES = (FAULT, "numerical", "diverged", "saturated", "stable")   # worst first; the others: hil.metrics


# ---------------------------------------------------------------- the spec

@dataclass(frozen=True)
class Axis:
    key: str
    kind: str                         # values | grid | random | lhs
    values: tuple[Any, ...] = ()      # values/grid: the points; levels: the level names; random/lhs: ()
    low: float = 0.0
    high: float = 0.0
    levels: tuple[tuple[str, ...], ...] = ()   # levels: the --set items of each name in values

    def sets_of(self, value: Any) -> tuple[str, ...]:
        """The --set items of one point on this axis: a level's items, else KEY=VALUE."""
        if self.kind == "levels":
            return self.levels[self.values.index(value)]
        return (f"{self.key}={toml_literal(value)}",)

    @property
    def sampled(self) -> bool:
        return self.kind in ("random", "lhs")


@dataclass(frozen=True)
class SweepSpec:
    name: str
    description: str
    scenario: str
    sets: tuple[str, ...]
    cases: tuple[int, ...] | None     # None: all the scenario's cases
    axes: tuple[Axis, ...]
    samples: int
    seed: int
    doc: dict[str, Any] = field(default_factory=dict, compare=False)
    bus: str = "none"

    def __post_init__(self) -> None:
        if not self.axes:
            raise ConfigError("axes: a sweep needs at least one axis ([axes.\"KEY\"] tables)")
        sampled = {a.kind for a in self.axes if a.sampled}
        if len(sampled) > 1:
            raise ConfigError("axes: sampled axes must all be lhs or all random, got both")
        if sampled and self.samples < 1:
            raise ConfigError(f"samples must be >= 1 with random/lhs axes, got {self.samples}")
        if not sampled and self.samples:
            raise ConfigError(f"samples = {self.samples} but no axis is random or lhs")
        keys = [a.key for a in self.axes]
        if "x0" in keys and ("x0[0]" in keys or "x0[1]" in keys):
            raise ConfigError("axes: x0 and x0[0]/x0[1] cannot both be swept")

    @property
    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _number(v: Any, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{key} must be a finite number, got {v!r}")
    return float(v)


def _axis(key: str, table: Any) -> Axis:
    where = f'axes."{key}"'
    if not isinstance(table, dict):
        raise ConfigError(f"{where} must be a table with one of {', '.join(AXIS_KINDS)}, got {table!r}")
    kinds = [k for k in table if k in AXIS_KINDS]
    unknown = sorted(set(table) - set(AXIS_KINDS))
    if unknown:
        raise ConfigError(f"unknown key {where}.{unknown[0]} (known: {', '.join(AXIS_KINDS)})")
    if len(kinds) != 1:
        raise ConfigError(f"{where} needs exactly one of {', '.join(AXIS_KINDS)}, got {kinds or 'none'}")
    kind = kinds[0]
    v = table[kind]
    if kind == "levels":
        if key in X0_KEYS or not isinstance(v, dict) or not v:
            raise ConfigError(f"{where}.levels must be a non-empty table NAME = [\"KEY=VALUE\", ...], got {v!r}")
        for name, items in v.items():
            if not isinstance(items, list) or not all(isinstance(i, str) and "=" in i for i in items):
                raise ConfigError(f"{where}.levels.{name} must be a list of \"KEY=VALUE\" strings, got {items!r}")
        return Axis(key, kind, tuple(v), levels=tuple(tuple(items) for items in v.values()))
    if kind == "values":
        if not isinstance(v, list) or not v:
            raise ConfigError(f"{where}.values must be a non-empty list, got {v!r}")
        if key == "x0":
            for i, p in enumerate(v):
                if not isinstance(p, list) or len(p) != 2:
                    raise ConfigError(f"{where}.values[{i}] must be [x1_rad, x2_rad_s], got {p!r}")
                for c in p:
                    _number(c, f"{where}.values[{i}]")
        return Axis(key, kind, tuple(v))
    if key == "x0":
        raise ConfigError(f"{where}: x0 takes values = [[x1, x2], ...]; sweep x0[0] and x0[1] for grids")
    if not isinstance(v, list) or len(v) != (3 if kind == "grid" else 2):
        shape = "[start, stop, count]" if kind == "grid" else "[low, high]"
        raise ConfigError(f"{where}.{kind} must be {shape}, got {v!r}")
    if kind == "grid":
        start, stop = _number(v[0], f"{where}.grid[0]"), _number(v[1], f"{where}.grid[1]")
        count = v[2]
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ConfigError(f"{where}.grid[2] (count) must be an integer >= 1, got {count!r}")
        return Axis(key, kind, tuple(float(x) for x in np.linspace(start, stop, count)))
    low, high = _number(v[0], f"{where}.{kind}[0]"), _number(v[1], f"{where}.{kind}[1]")
    if not low < high:
        raise ConfigError(f"{where}.{kind} must be [low, high] with low < high, got {v!r}")
    return Axis(key, kind, (), low, high)


def parse_spec(doc: dict[str, Any], base_dir: Path | None = None) -> SweepSpec:
    """A SweepSpec from a spec document; every error names the key and the value."""
    unknown = sorted(set(doc) - SPEC_KEYS)
    if unknown:
        raise ConfigError(f"unknown key {unknown[0]} (known: {', '.join(sorted(SPEC_KEYS))})")
    scenario = doc.get("scenario")
    if not isinstance(scenario, str) or not scenario:
        raise ConfigError(f"scenario must be a shipped scenario ({', '.join(scenario_names())}) "
                          f"or a TOML path, got {scenario!r}")
    if scenario not in scenario_names() and base_dir is not None and not Path(scenario).is_absolute():
        if (base_dir / scenario).is_file():
            scenario = str((base_dir / scenario).resolve())
    sets = doc.get("set", [])
    if not isinstance(sets, list) or not all(isinstance(s, str) for s in sets):
        raise ConfigError(f"set must be a list of \"KEY=VALUE\" strings, got {sets!r}")
    cases = doc.get("cases")
    if cases is not None and (not isinstance(cases, list) or not cases
                              or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in cases)):
        raise ConfigError(f"cases must be a non-empty list of case indices (0, 1, ...), got {cases!r}")
    axes = doc.get("axes", {})
    if not isinstance(axes, dict):
        raise ConfigError(f"axes must be a table of [axes.\"KEY\"] tables, got {axes!r}")
    samples, seed = doc.get("samples", 0), doc.get("seed", 0)
    for k, v in (("samples", samples), ("seed", seed)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ConfigError(f"{k} must be an integer >= 0, got {v!r}")
    bus = doc.get("bus", "none")
    if bus not in BUSES:
        raise ConfigError(f"bus must be one of {', '.join(BUSES)}, got {bus!r}")
    name = doc.get("name", "sweep")
    if not isinstance(name, str) or not name or "/" in name:
        raise ConfigError(f"name must be a non-empty string without '/', got {name!r}")
    return SweepSpec(name=name, description=str(doc.get("description", "")), scenario=scenario,
                     sets=tuple(sets), cases=None if cases is None else tuple(cases),
                     axes=tuple(_axis(k, t) for k, t in axes.items()), samples=samples, seed=seed, doc=doc,
                     bus=bus)


def sweep_names() -> list[str]:
    from importlib import resources
    return sorted(p.name[:-5] for p in resources.files("hil").joinpath("sweeps").iterdir()
                  if p.name.endswith(".toml"))


def load_spec(name_or_path: str) -> SweepSpec:
    """A shipped sweep (hil/sweeps/NAME.toml) by name, or a spec file by path."""
    from importlib import resources
    shipped = resources.files("hil").joinpath("sweeps", f"{name_or_path}.toml")
    path = Path(str(shipped)) if shipped.is_file() else Path(name_or_path)
    try:
        text = path.read_text()
    except OSError:
        raise ConfigError(f"no sweep named {name_or_path!r} (shipped: {', '.join(sweep_names())}) "
                          "and no such file") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: malformed TOML: {e}") from None
    return parse_spec(doc, path.parent)


# ---------------------------------------------------------------- points

def toml_literal(v: Any) -> str:
    """v as a TOML value that hil.config.parse_value reads back exactly."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_literal(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_literal(x)}" for k, x in v.items()) + "}"
    raise ConfigError(f"cannot write {v!r} as a --set value")


@dataclass(frozen=True)
class PointTask:
    """One point: the scenario, every --set item of its run, and the settings for its row."""

    index: int
    point_id: str
    scenario: str
    sets: tuple[str, ...]
    settings: tuple[tuple[str, Any], ...]
    bus: str = "none"


def _samples(spec: SweepSpec) -> list[dict[str, float]]:
    sampled = [a for a in spec.axes if a.sampled]
    if not sampled:
        return [{}]
    d = len(sampled)
    if sampled[0].kind == "lhs":
        from scipy.stats import qmc
        unit = qmc.LatinHypercube(d=d, seed=np.random.default_rng(spec.seed)).random(spec.samples)
    else:
        unit = np.random.default_rng(spec.seed).random((spec.samples, d))
    return [{a.key: float(a.low + (a.high - a.low) * unit[i, j]) for j, a in enumerate(sampled)}
            for i in range(spec.samples)]


def _grid(axes: Sequence[Axis]) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = [{}]
    for a in axes:
        out = [{**p, a.key: v} for p in out for v in a.values]
    return out


def point_sets(base_sets: Sequence[str], settings: dict[str, Any], case_name: str,
               x0: tuple[float, float], axes: Sequence[Axis] = ()) -> tuple[str, ...]:
    """The --set items of one point's run: the fixed ones, the point's values (a levels axis: the
    level's items), its one case."""
    by_key = {a.key: a for a in axes}
    sets = list(base_sets)
    for k, v in settings.items():
        if k not in X0_KEYS and k != "case":
            sets += by_key[k].sets_of(v) if k in by_key else [f"{k}={toml_literal(v)}"]
    sets.append(f"cases={toml_literal([{'name': case_name, 'x0': [float(x0[0]), float(x0[1])]}])}")
    return tuple(sets)


def make_points(spec: SweepSpec) -> list[PointTask]:
    """Every point of the spec in order; the fixed settings and each axis value are checked first,
    so a bad key or value stops here, before anything runs."""
    base = load_scenario(spec.scenario, list(spec.sets))
    n_cases = len(base.cases)
    cases = spec.cases if spec.cases is not None else tuple(range(n_cases))
    for c in cases:
        if c >= n_cases:
            raise ConfigError(f"cases: index {c} out of range, scenario {base.name} has {n_cases} case(s)")
    for a in spec.axes:
        if a.key in X0_KEYS:
            continue
        probe = a.values or (a.low, a.high)
        for v in {toml_literal(x): x for x in probe}.values():
            try:
                make_controller(load_scenario(spec.scenario, list(spec.sets) + list(a.sets_of(v))))
            except HilError as e:
                raise ConfigError(f'axes."{a.key}" = {toml_literal(v)}: {e}') from None
    grid_axes = [a for a in spec.axes if not a.sampled]
    samples = _samples(spec)
    tasks: list[PointTask] = []
    for c in cases:
        case = base.cases[c]
        for g in _grid(grid_axes):
            for s in samples:
                settings: dict[str, Any] = {"case": case.name, **g, **s}
                x0 = [float(case.x0[0]), float(case.x0[1])]
                if "x0" in settings:
                    x0 = [float(v) for v in settings.pop("x0")]
                for i in (0, 1):
                    x0[i] = float(settings.get(f"x0[{i}]", x0[i]))
                settings["x0[0]"], settings["x0[1]"] = x0
                if x0 != [float(case.x0[0]), float(case.x0[1])]:
                    settings["case"] = f"x0=[{x0[0]:.6g}, {x0[1]:.6g}]"
                sets = point_sets(spec.sets, settings, settings["case"], (x0[0], x0[1]), spec.axes)
                key = [ROW_VERSION, spec.scenario, sets] + ([spec.bus] if spec.bus != "none" else [])
                pid = hashlib.sha256(json.dumps(key).encode()).hexdigest()[:16]
                tasks.append(PointTask(len(tasks), pid, spec.scenario, sets, tuple(settings.items()), spec.bus))
    ids = [t.point_id for t in tasks]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise ConfigError(f"the spec gives the same point twice (point {dup}); check the axes' values")
    return tasks


def run_point(task: PointTask) -> dict[str, Any]:
    """One point's row: its settings, the metrics and status of `hil sim --json`
    (hil.metrics.run_status) with its detail, the error of a fault, and the wall time.  Any failure of the
    run is recorded in the row (status fault), never raised."""
    from hil.metrics import run_status

    t0 = time.perf_counter()
    row: dict[str, Any] = {"index": task.index, "point_id": task.point_id, **dict(task.settings)}
    row.update({m: None for m in METRICS})
    try:
        sc = load_scenario(task.scenario, list(task.sets))
        m, x1, e, d = (_on_virtual_bus if task.bus == "virtual" else _in_process)(sc)
        verdict = run_status(e, np.fromiter((x.u_n for x in d), float, len(d)),
                             np.fromiter((x.status for x in d), np.int64, len(d)))
        row.update(ise_10s=m.ise_10s, iae_10s=m.iae_10s, ise_20s=m.ise_20s, iae_20s=m.iae_20s,
                   max_abs_u=m.max_abs_u, settling_time_s=m.settling_time_s, overshoot_rad=m.overshoot_rad,
                   max_abs_x1_rad=float(np.max(np.abs(x1))))
        row.update(status=verdict.status.value, status_detail=verdict.detail or None,
                   kind=sc.controller.kind)
    except Exception as exc:      # one point's failure is its row, never the sweep's end
        row.update(status=FAULT, status_detail=f"{type(exc).__name__}: {exc}", kind=None)
    row["sets"] = json.dumps(list(task.sets))
    row["wall_s"] = time.perf_counter() - t0
    return row


def _in_process(sc: Any) -> tuple[Any, np.ndarray, np.ndarray, list[Any]]:
    """(metrics, x1, tracking error, diagnostics) of the in-process lockstep run (hil sim)."""
    from hil.lockstep import run_case

    run = run_case(sc, sc.cases[0], make_controller(sc))
    return run.metrics, run.x[:, 0], run.error, run.diagnostics


def _on_virtual_bus(sc: Any) -> tuple[Any, np.ndarray, np.ndarray, list[Any]]:
    """The same from both CAN nodes of the scenario's actuator over the virtual bus
    (hil.virtual_pair): the plant's true x1 and applied force, the controller's cycles. A run
    the nodes stopped early is measured over the samples it has."""
    from hil.metrics import case_metrics
    from hil.virtual_pair import PairParams, run_virtual_pair

    diags: list[Any] = []
    _, plant = run_virtual_pair(sc, 0, make_controller(sc), PairParams(sc.steps),
                                sink=lambda r: diags.append(r.diag))
    n = min(plant.samples, len(diags))
    if n == 0:
        raise HilError(f"the nodes ran no sample: plant {plant.reason}")
    yd = np.array([x.yd[0] for x in diags[:n]])
    u = plant.u[:n]
    lim = sc.plant.force_limit_n
    applied = u if lim is None else np.clip(u, -lim, lim)
    e = plant.x1[:n] - yd
    return case_metrics(plant.t_s[:n], e, applied, sc.period_s), plant.x1[:n], e, diags[:n]


# ---------------------------------------------------------------- results on disk

def _column_type(values: Sequence[Any]) -> Any:
    import pyarrow as pa
    vals = [v for v in values if v is not None]
    if vals and all(isinstance(v, bool) for v in vals):
        return pa.bool_()
    if vals and all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        return pa.int64()
    if vals and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
        return pa.float64()
    if all(isinstance(v, str) for v in vals):
        return pa.string()
    return None      # stored as JSON text


def result_schema(spec: SweepSpec, tasks: Sequence[PointTask]) -> Any:
    """The Parquet schema: index, point_id, every setting, metrics, status, status_detail, kind, sets, wall_s;
    the spec and the re-run context in the schema's metadata."""
    import pyarrow as pa
    keys = list(dict.fromkeys(k for t in tasks for k, _ in t.settings))
    fields = [pa.field("index", pa.int64()), pa.field("point_id", pa.string())]
    for k in keys:
        tp = _column_type([dict(t.settings).get(k) for t in tasks])
        fields.append(pa.field(k, tp if tp is not None else pa.string(),
                               metadata={b"json": b"1"} if tp is None else None))
    fields += [pa.field(m, pa.float64()) for m in METRICS]
    fields += [pa.field(n, pa.string()) for n in ("status", "status_detail", "kind", "sets")]
    fields.append(pa.field("wall_s", pa.float64()))
    meta = {"name": spec.name, "description": spec.description, "scenario": spec.scenario,
            "digest": spec.digest, "spec": spec.doc,
            "axes": [{"key": a.key, "kind": a.kind} for a in spec.axes], "points": len(tasks)}
    return pa.schema(fields, metadata={SCHEMA_KEY: json.dumps(meta, default=str).encode()})


def _table(rows: Sequence[dict[str, Any]], schema: Any) -> Any:
    import pyarrow as pa
    jsoned = {f.name for f in schema if f.metadata and f.metadata.get(b"json")}
    fixed = [{k: (json.dumps(v) if k in jsoned and v is not None else v) for k, v in r.items()}
             for r in rows]
    return pa.Table.from_pylist(fixed, schema=schema)


def _write_atomic(table: Any, path: Path) -> None:
    import pyarrow.parquet as pq
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def read_rows(path: str | Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq
    return pq.read_table(path).to_pylist()


def read_results(path: str | Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """(rows, sweep metadata) of a results file, or of a sweep directory: its results.parquet,
    else the rows in its parts/ so far (a sweep still running or stopped; meta["partial"] is
    then True).  Anything else is a HilError."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    p = Path(path)
    if p.is_dir():
        if (p / "results.parquet").is_file():
            p = p / "results.parquet"
        else:
            parts = sorted((p / "parts").glob("part-*.parquet"))
            if not parts:
                raise HilError(f"{p}: no results.parquet and no rows in {p / 'parts'}")
            tables = [read_results(f) for f in parts]
            rows = sorted({r["point_id"]: r for t in tables for r in t[0]}.values(), key=lambda r: r["index"])
            return rows, {**tables[-1][1], "partial": True}
    if not p.is_file():
        raise HilError(f"no such results file: {p}")
    try:
        table = pq.read_table(p)
    except (pa.ArrowInvalid, OSError) as e:
        raise HilError(f"{p}: not a readable Parquet file: {e}") from None
    meta = (table.schema.metadata or {}).get(SCHEMA_KEY)
    if meta is None:
        raise HilError(f"{p}: not a sweep results file (no {SCHEMA_KEY.decode()} metadata)")
    return table.to_pylist(), {**json.loads(meta), "partial": False}


class ResultStore:
    """DIR/parts/*.parquet while running (one file per flush, written atomically), then
    DIR/results.parquet; rows already on disk are found again by their point_id."""

    def __init__(self, out_dir: Path, schema: Any) -> None:
        self.dir = out_dir
        self.parts = out_dir / "parts"
        self.results = out_dir / "results.parquet"
        self.schema = schema
        self.parts.mkdir(parents=True, exist_ok=True)
        self._buffer: list[dict[str, Any]] = []
        self._n = len(list(self.parts.glob("part-*.parquet")))

    def done(self) -> dict[str, dict[str, Any]]:
        """Rows on disk by point_id (results.parquet, then the parts: later wins)."""
        rows: dict[str, dict[str, Any]] = {}
        files = ([self.results] if self.results.is_file() else []) + sorted(self.parts.glob("part-*.parquet"))
        for f in files:
            try:
                for r in read_rows(f):
                    rows[r["point_id"]] = r
            except Exception as e:   # noqa: BLE001 - a torn file from a crash is skipped and re-run
                print(f"hil sweep: skipping unreadable {f}: {e}", file=sys.stderr, flush=True)
        return rows

    def add(self, row: dict[str, Any]) -> None:
        self._buffer.append(row)

    def flush(self) -> None:
        if self._buffer:
            _write_atomic(_table(self._buffer, self.schema), self.parts / f"part-{self._n:05d}.parquet")
            self._n += 1
            self._buffer = []

    def finish(self, rows: Sequence[dict[str, Any]]) -> None:
        """All rows, in point order, to results.parquet; then the parts go."""
        _write_atomic(_table(rows, self.schema), self.results)
        for f in self.parts.glob("part-*.parquet"):
            f.unlink()
        self.parts.rmdir()


@dataclass
class SweepResult:
    rows: list[dict[str, Any]]
    ran: int
    reused: int
    wall_s: float
    results_path: Path
    summary_path: Path
    summary: dict[str, Any]


def _stored(row: dict[str, Any], task: PointTask, schema: Any) -> dict[str, Any]:
    """A row read back from disk, in the current point order and with its JSON settings decoded."""
    jsoned = {f.name for f in schema if f.metadata and f.metadata.get(b"json")}
    out = {k: (json.loads(v) if k in jsoned and isinstance(v, str) else v) for k, v in row.items()}
    out["index"] = task.index
    return out


def run_sweep(spec: SweepSpec, out_dir: str | Path, executor: Executor,
              progress: Callable[[int, int], Any] | None = None, show_progress: bool = True,
              flush_every_s: float = 5.0) -> SweepResult:
    """Every point of spec not already in out_dir, on executor; returns the rows in point order."""
    from tqdm import tqdm

    tasks = make_points(spec)
    out = Path(out_dir)
    if (out / "results.parquet").is_file():
        other = read_results(out / "results.parquet")[1]["name"]
        if other != spec.name:
            raise ConfigError(f"{out} holds the results of sweep {other!r}, not {spec.name!r}: "
                              "choose another --out, or --fresh to replace them")
    schema = result_schema(spec, tasks)
    store = ResultStore(out, schema)
    on_disk = store.done()
    by_id = {t.point_id: t for t in tasks}
    rows: dict[str, dict[str, Any]] = {pid: _stored(r, by_id[pid], schema)
                                       for pid, r in on_disk.items() if pid in by_id}
    todo = [t for t in tasks if t.point_id not in rows]
    t0 = time.perf_counter()
    counts = Counter(r["status"] for r in rows.values())
    bar = tqdm(total=len(tasks), initial=len(rows), desc=f"sweep {spec.name}", unit="run",
               disable=not show_progress, dynamic_ncols=True, smoothing=0.1)
    last_flush = time.monotonic()
    try:
        for _, row in executor.imap(run_point, todo):
            rows[row["point_id"]] = row
            store.add(row)
            counts[row["status"]] += 1
            bar.update(1)
            bar.set_postfix_str(" ".join(f"{k} {v}" for k, v in sorted(counts.items())), refresh=False)
            if progress is not None:
                progress(len(rows), len(tasks))
            if time.monotonic() - last_flush >= flush_every_s:
                store.flush()
                last_flush = time.monotonic()
    finally:
        bar.close()
        store.flush()            # a stopped sweep keeps what it ran; the next start skips it
    wall = time.perf_counter() - t0
    ordered = [rows[t.point_id] for t in tasks]
    store.finish(ordered)
    summary = summarise(spec, ordered, ran=len(todo), reused=len(tasks) - len(todo), wall_s=wall,
                        executor=executor.name, workers=executor.workers)
    summary_path = out / "summary.json"
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    return SweepResult(ordered, len(todo), len(tasks) - len(todo), wall, store.results, summary_path, summary)


def summarise(spec: SweepSpec, rows: Sequence[dict[str, Any]], ran: int, reused: int, wall_s: float,
              executor: str, workers: int) -> dict[str, Any]:
    """Counts by status and per controller kind, the best and worst points, the throughput."""
    by_kind: dict[str, dict[str, Any]] = {}
    for kind in dict.fromkeys(r["kind"] or "?" for r in rows):  # kind None: a fault before the run
        rs = [r for r in rows if (r["kind"] or "?") == kind]
        ise = [r["ise_10s"] for r in rs if r["ise_10s"] is not None and r["status"] == "stable"]
        by_kind[kind] = {"points": len(rs), "stable": sum(r["status"] == "stable" for r in rs),
                         "stable_share": sum(r["status"] == "stable" for r in rs) / len(rs),
                         "ise_10s_median_stable": float(np.median(ise)) if ise else None,
                         "ise_10s_max_stable": max(ise) if ise else None}
    run_walls = [r["wall_s"] for r in rows if r["wall_s"] is not None]
    return {"name": spec.name, "scenario": spec.scenario, "bus": spec.bus, "digest": spec.digest,
            "axes": [{"key": a.key, "kind": a.kind, "count": len(a.values) or spec.samples} for a in spec.axes],
            "points": len(rows), "ran": ran, "reused": reused,
            "status": dict(sorted(Counter(r["status"] for r in rows).items())),
            "by_kind": by_kind, "executor": executor, "workers": workers, "wall_s": wall_s,
            "runs_per_s": ran / wall_s if ran and wall_s > 0 else None,
            "run_wall_s_median": float(np.median(run_walls)) if run_walls else None,
            "faults": [{"index": r["index"], "error": r["status_detail"]} for r in rows if r["status"] == FAULT][:20]}
