"""The paper's comparison (Section 6): AFWNC, HAFC and AFNC on the same bench, one report.

make_tasks() lists every (controller, scenario, case, force limit); run_tasks() runs them
in lockstep in a process pool (run_task: hil.lockstep.run_case), or run_task_bus() runs one
over CAN (hil.bench.run_pair: emulator and controller processes).  Each controller step is
timed with perf_counter_ns in the runner, never in the controller.  summarise() builds the
results.json object; write_outputs() writes DIR/report.md (Table 3 extended, with the
paper's values beside it; Tables 1-2 of the structures actually used; settings),
DIR/results.json and the figures analogous to the paper's Figures 1-3 plus control effort.
Every number in report.md is printed with repr() of the value stored in results.json, so the
two agree exactly (the rows hold rounded values: 5 significant digits for ISE/IAE).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import multiprocessing
import os
import platform
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg

from controller.afnc import AFNC, AFNCState
from controller.afwnc import AFWNC
from controller.fwn import Layout
from controller.hafc import HAFC
from controller.model_file import Model, load_model
from controller.protocol import Controller, Diagnostics
from controller.riccati import chain, companion_gain
from hil.config import Scenario, load_scenario, make_controller
from hil.errors import ConfigError, HilError
from hil.lockstep import run_case
from hil.paper import LABELS, PAPER_ORDER, PAPER_TABLE_3
from offline_training.pipeline import REGION
from plant_emulator.pendulum import PendulumParams, f_g

KINDS = ("afwnc", "hafc", "afnc")
SCENARIOS = ("part-a", "part-a-varying", "part-b", "fig-3")
DEFAULT_FORCE_LIMIT_N = 50.0
COLOURS = {"afwnc": "tab:blue", "hafc": "tab:orange", "afnc": "tab:green"}
TUNING_NOTE = (
    "How the defaults were chosen (recorded when they were set, not re-run here): each baseline had "
    "the same budget, 16 settings in two stages, scored by J = mean over Part A, Part A with varying "
    "m and l and Part B (both x0), with no limit and 50 N, of (ISE/ISE_AFWNC + IAE/IAE_AFWNC)/2 over "
    "10 s. HAFC: J from 0.9953 (chosen) to 1.126 (alpha 0.5); AFNC: 0.9928 (chosen) to 0.9948. The "
    "same 16-setting budget spent on the AFWNC (gamma_f in 2..2000 x gamma_g in 0.2..200) gives J "
    "0.9949 at best (gamma_f 2, gamma_g 0.2; its default is 1 by definition), and gamma_g >= 20 "
    "diverges. Apart from alpha and that divergence, every sweep moves J by under 2 %. Details and "
    "the exact grids: docstrings of controller/hafc.py and controller/afnc.py.")
FULL_RES_S = 1.0          # traces keep every sample for the first second, then every DECIMATE-th
DECIMATE = 10


# ---------------------------------------------------------------- running

@dataclass(frozen=True)
class Task:
    kind: str
    scenario: str
    case_index: int
    force_limit_n: float | None
    overrides: tuple[str, ...] = ()
    model: str | None = None
    duration_s: float | None = None


@dataclass
class TaskResult:
    row: dict[str, Any]
    traces: dict[str, np.ndarray]   # t_s, x1, x2, yd, yd_dot, u (decimated after FULL_RES_S)


class TimedController:
    """Wraps a controller: times each step() with perf_counter_ns and keeps the last state."""

    def __init__(self, inner: Controller, steps: int) -> None:
        self.inner = inner
        self.name = inner.name
        self.period_s = inner.period_s
        self.step_ns = np.zeros(steps, dtype=np.int64)
        self.count = 0
        self.last_state: Any = None

    def initial_state(self, y0_rad: float) -> Any:
        return self.inner.initial_state(y0_rad)

    def adapted_parameters(self) -> int:
        return self.inner.adapted_parameters()

    def step(self, state: Any, y_rad: float, t_s: float) -> tuple[Any, float, Diagnostics]:
        clock = time.perf_counter_ns
        t0 = clock()
        out = self.inner.step(state, y_rad, t_s)
        self.step_ns[self.count] = clock() - t0
        self.count += 1
        self.last_state = out[0]
        return out


def _sets(task: Task) -> list[str]:
    """The user's --set items, then what the task fixes (kind, limit, duration)."""
    limit = "none" if task.force_limit_n is None else repr(task.force_limit_n)
    sets = list(task.overrides) + [f"controller.kind={task.kind}", f"controller.force_limit_n={limit}"]
    if task.duration_s is not None:
        sets.append(f"duration_s={task.duration_s!r}")
    return sets


def scenario_for(task: Task) -> Scenario:
    return load_scenario(task.scenario, _sets(task))


def structure(controller: Controller, state: Any = None) -> dict[str, int]:
    """Rules, neurons (hidden units) and adapted parameters; for the AFNC those of `state` if given."""
    if isinstance(controller, AFWNC):
        m = controller.model
        return {"rules": m.f.n_rules + m.g.n_rules, "neurons": m.f.n_wavelets + m.g.n_wavelets,
                "adapted_parameters": controller.adapted_parameters()}
    if isinstance(controller, HAFC):
        n = controller.grid.n_rules
        return {"rules": n, "neurons": n, "adapted_parameters": controller.adapted_parameters()}
    if isinstance(controller, AFNC):
        r = state.n_rules if isinstance(state, AFNCState) else len(controller.widths0)
        return {"rules": r, "neurons": r, "adapted_parameters": 6 * r}
    return {"rules": 0, "neurons": 0, "adapted_parameters": controller.adapted_parameters()}


def _sig(v: float | None, digits: int) -> float | None:
    return None if v is None else float(f"{v:.{digits}g}")


def _dec(v: float | None, places: int) -> float | None:
    return None if v is None else round(float(v), places)


def _row(task: Task, sc: Scenario, case: Any, m: Any, us: np.ndarray, st: dict[str, int]) -> dict[str, Any]:
    return {
        "controller": task.kind, "scenario": task.scenario, "case": case.name,
        "x0": [float(v) for v in case.x0], "force_limit_n": task.force_limit_n,
        "duration_s": sc.duration_s,
        "ise_10s": _sig(m.ise_10s, 5), "iae_10s": _sig(m.iae_10s, 5),
        "ise_20s": _sig(m.ise_20s, 5), "iae_20s": _sig(m.iae_20s, 5),
        "max_abs_u": _dec(m.max_abs_u, 1), "settling_time_s": _dec(m.settling_time_s, 3),
        "overshoot_rad": _sig(m.overshoot_rad, 4),
        "step_us_median": _dec(float(np.median(us)), 1), "step_us_p99": _dec(float(np.percentile(us, 99)), 1),
        **st,
    }


def run_task(task: Task) -> TaskResult:
    """One case, with step timing; the row holds rounded numbers (the report prints them as they are)."""
    sc = scenario_for(task)
    model = load_model(task.model) if task.model else None
    inner = make_controller(sc, model)
    case = sc.cases[task.case_index]
    ctl = TimedController(inner, sc.steps)
    run = run_case(sc, case, ctl)
    us = ctl.step_ns[:ctl.count] / 1e3
    m = run.metrics
    st = structure(inner, ctl.last_state)
    row = _row(task, sc, case, m, us, st)
    n = len(run.t_s)
    full = min(n, round(FULL_RES_S / sc.period_s))
    idx = np.concatenate([np.arange(full), np.arange(full, n, DECIMATE)])
    yd_dot = np.array([run.diagnostics[i].yd[1] for i in idx])
    traces = {"t_s": run.t_s[idx], "x1": run.x[idx, 0], "x2": run.x[idx, 1], "yd": run.yd[idx],
              "yd_dot": yd_dot, "u": run.u[idx]}
    return TaskResult(row, traces)


def scenario_argv(task: Task) -> list[str]:
    """The same scenario as scenario_for(task), as `hil emulate` / `hil control` arguments."""
    argv = [task.scenario]
    if task.model:
        argv += ["--model", str(Path(task.model).resolve())]
    for item in _sets(task):
        argv += ["--set", item]
    return argv


def run_task_bus(task: Task, bus: str, workdir: Path) -> TaskResult:
    """One case over CAN: `hil emulate` and `hil control` as two processes in lockstep (hil.bench).

    Metrics come from the emulator's trace (the true plant state), the step time from the
    controller process's own per-cycle compute time (perf_counter_ns around step there).
    The AFNC's rule count is the initial one (the controller process does not report its state).
    """
    from hil.bench import run_pair
    from hil.metrics import case_metrics

    sc = scenario_for(task)
    case = sc.cases[task.case_index]
    pair = run_pair(scenario_argv(task), task.case_index, "lockstep", bus, workdir)
    tr = pair.emulator_trace
    if not pair.ok or "t_s" not in tr or len(tr["t_s"]) != sc.steps:
        tail = "\n".join((pair.emulator_log + pair.controller_log).splitlines()[-12:])
        raise HilError(f"--bus {bus}: {task.kind} {task.scenario} {case.name} failed (emulator exit "
                       f"{pair.emulator_rc}, controller exit {pair.controller_rc}):\n{tail}")
    t = np.asarray(tr["t_s"], dtype=float)
    x1, x2 = np.asarray(tr["x1"], dtype=float), np.asarray(tr["x2"], dtype=float)
    u = np.asarray(tr["u"], dtype=float)
    if sc.plant.force_limit_n is not None:
        u = np.clip(u, -sc.plant.force_limit_n, sc.plant.force_limit_n)
    ref = [sc.reference.derivatives(float(ti), 1) for ti in t]
    yd = np.array([r[0] for r in ref])
    m = case_metrics(t, x1 - yd, u, sc.period_s)
    us = np.asarray(pair.controller_trace.get("compute_ns", np.zeros(1)), dtype=float) / 1e3
    st = structure(make_controller(sc, load_model(task.model) if task.model else None))
    row = _row(task, sc, case, m, us, st)
    n = len(t)
    full = min(n, round(FULL_RES_S / sc.period_s))
    idx = np.concatenate([np.arange(full), np.arange(full, n, DECIMATE)])
    traces = {"t_s": t[idx], "x1": x1[idx], "x2": x2[idx], "yd": yd[idx],
              "yd_dot": np.array([ref[i][1] for i in idx]), "u": u[idx]}
    return TaskResult(row, traces)


def make_tasks(kinds: Sequence[str] = KINDS, scenarios: Sequence[str] = SCENARIOS,
               limits: Sequence[float | None] = (None, DEFAULT_FORCE_LIMIT_N), overrides: Sequence[str] = (),
               model: str | None = None, duration_s: float | None = None) -> list[Task]:
    for k in kinds:
        if k not in KINDS:
            raise ConfigError(f"--controller must be one of {', '.join(KINDS)}, got {k!r}")
    tasks = []
    for limit in limits:
        for name in scenarios:
            n_cases = len(load_scenario(name, list(overrides)).cases)
            for kind in kinds:
                for i in range(n_cases):
                    tasks.append(Task(kind, name, i, limit, tuple(overrides), model, duration_s))
    return tasks


def run_tasks(tasks: Sequence[Task], jobs: int = 2,
              progress: Callable[[TaskResult], None] | None = None) -> list[TaskResult]:
    """All tasks, in a pool of `jobs` processes (1: in this process); results in task order."""
    if jobs <= 1 or len(tasks) <= 1:
        out = []
        for t in tasks:
            out.append(run_task(t))
            if progress:
                progress(out[-1])
        return out
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else None)
    # controllers interleaved, so that each one's step times see the same contention (the p99
    # includes preemption) and the two workers finish together
    by_kind: dict[str, list[int]] = {}
    for i, t in enumerate(tasks):
        by_kind.setdefault(t.kind, []).append(i)
    lanes = list(by_kind.values())
    order = [lane[j] for j in range(max(map(len, lanes))) for lane in lanes if j < len(lane)]
    results: list[TaskResult | None] = [None] * len(tasks)
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        futures = {pool.submit(run_task, tasks[i]): i for i in order}
        for fut in as_completed(futures):
            i = futures[fut]
            done = fut.result()
            results[i] = done
            if progress:
                progress(done)
    return [r for r in results if r is not None]


# ---------------------------------------------------------------- analysis

def designed_error_dynamics(poles: tuple[float, ...], x0: Sequence[float], period_s: float,
                            horizon_s: float) -> tuple[float, float]:
    """ISE, IAE of e1 for the designed linear error dynamics e' = (A - B k^T) e from e(0) = -x0.

    What every certainty-equivalence controller of the comparison reaches with an exact model
    and no observer error; the same rectangle rule as hil.metrics.
    """
    A, B, _ = chain(len(poles))
    k = companion_gain(poles)[::-1]
    lam = A - B @ k[None, :]
    n = round(horizon_s / period_s)
    E = scipy.linalg.expm(lam * period_s)
    e = np.array(x0, dtype=float)
    ise = iae = 0.0
    for _ in range(n):
        ise += e[0] * e[0]
        iae += abs(e[0])
        e = E @ e
    return ise * period_s, iae * period_s


def prior_model_error(controller: Controller, plant: PendulumParams = PendulumParams(),
                      points: int = 41) -> dict[str, float]:
    """RMS error of the controller's initial f_hat, g_hat against the true plant on the operating region."""
    axes = [np.linspace(lo, hi, points) for lo, hi in REGION]
    X = np.array(np.meshgrid(*axes, indexing="ij")).reshape(2, -1).T
    true = np.array([f_g(a, b, 0.0, plant) for a, b in X])
    if isinstance(controller, AFWNC):
        Z = Layout.of(controller.model.f, controller.model.g).basis_batch(X)
        nf = controller.nf
        fh = Z[:, :nf] @ controller.model.f.theta0()
        gh = Z[:, nf:] @ controller.model.g.theta0()
    elif isinstance(controller, HAFC):
        Xi = controller.grid.basis_batch(X)
        fh = Xi @ np.array(controller.theta0[0])
        gh = Xi @ np.array(controller.theta0[1])
    elif isinstance(controller, AFNC):
        s = controller.initial_state(0.0)
        fh_l, gh_l = [], []
        for x in X:
            _, _, d = controller.step(s._replace(x_hat=(float(x[0]), float(x[1]))), 0.0, 0.0)
            fh_l.append(d.f_hat)
            gh_l.append(d.g_hat)
        fh, gh = np.array(fh_l), np.array(gh_l)
    else:
        return {}
    return {"rms_f": float(np.sqrt(np.mean((fh - true[:, 0]) ** 2))),
            "rms_g": float(np.sqrt(np.mean((gh - true[:, 1]) ** 2))),
            "range_f": float(np.ptp(true[:, 0])), "range_g": float(np.ptp(true[:, 1]))}


def ordering(rows: list[dict[str, Any]], scenario: str, limit: float | None, metric: str) -> dict[str, list[str]]:
    """Per case: the controllers sorted by `metric` (lowest first)."""
    out: dict[str, list[str]] = {}
    for r in rows:
        if r["scenario"] == scenario and r["force_limit_n"] == limit and r[metric] is not None:
            out.setdefault(r["case"], []).append(r["controller"])
    for case, kinds in out.items():
        vals = {r["controller"]: r[metric] for r in rows
                if r["scenario"] == scenario and r["force_limit_n"] == limit and r["case"] == case}
        out[case] = sorted(kinds, key=lambda k: vals[k])
    return out


def _jsonable(v: Any) -> Any:
    if isinstance(v, enum.Enum):
        return v.value
    if isinstance(v, tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def settings_of(controller: Controller) -> dict[str, Any]:
    params = getattr(controller, "params", None)
    if params is None or not dataclasses.is_dataclass(params):
        return {}
    return {f.name: _jsonable(getattr(params, f.name)) for f in dataclasses.fields(params)}


def fwn_tables(model: Model) -> dict[str, Any]:
    """Tables 1-2 of the paper for the model actually used."""
    out = {}
    for name, net in (("f", model.f), ("g", model.g)):
        out[name] = {"rules": net.n_rules, "wavelets": net.n_wavelets,
                     "wavelets_per_rule": [len(r.weights) for r in net.rules],
                     "dilations": [r.dilation for r in net.rules],
                     "input_scale": list(net.scale)}
    return out


def summarise(results: list[TaskResult], kinds: Sequence[str], overrides: Sequence[str] = (),
              model: str | None = None, wall_s: float | None = None, jobs: int = 1,
              limit_n: float = DEFAULT_FORCE_LIMIT_N, bus: str | None = None) -> dict[str, Any]:
    """The results.json object: rows plus what the report needs besides them."""
    rows = [r.row for r in results]
    ctrls: dict[str, Any] = {}
    mdl = load_model(model) if model else None
    for kind in kinds:
        sc = scenario_for(Task(kind, "part-a", 0, None, tuple(overrides), model))
        c = make_controller(sc, mdl)
        err = prior_model_error(c)
        ctrls[kind] = {"settings": settings_of(c), "structure_initial": structure(c),
                       "prior_rms_f": _sig(err.get("rms_f"), 4), "prior_rms_g": _sig(err.get("rms_g"), 4)}
        if kind == "afnc" and isinstance(c, AFNC):
            ctrls[kind]["initial_rules"] = [{"centre_z": [_sig(v, 4) for v in cz], "width_z": _sig(w, 4)}
                                            for cz, w in zip(c.centres0, c.widths0)]
        if kind == "hafc" and isinstance(c, HAFC):
            ctrls[kind]["sets_x1_rad"] = [_sig(v, 4) for v in c.grid.centres[0]]
            ctrls[kind]["sets_x2_rad_s"] = [_sig(v, 4) for v in c.grid.centres[1]]
    sc0 = scenario_for(Task(kinds[0], "part-a", 0, None, tuple(overrides), model))
    afwnc_model = mdl or load_model(sc0.controller.model)
    poles = sc0.controller.params.controller_poles
    designed = []
    for case in sc0.cases:
        ise10, iae10 = designed_error_dynamics(poles, case.x0, sc0.period_s, 10.0)
        designed.append({"case": case.name, "x0": list(case.x0), "ise_10s": _sig(ise10, 5),
                         "iae_10s": _sig(iae10, 5)})
    orders = {}
    for limit in (None, limit_n):
        for metric in ("ise_10s", "iae_10s"):
            orders[f"{'none' if limit is None else f'{limit:g}N'}:{metric}"] = ordering(rows, "part-a", limit, metric)
    return {
        "rows": rows,
        "paper_table_3": {k: {"ise": v[0], "iae": v[1]} for k, v in PAPER_TABLE_3.items()},
        "paper_ordering": list(PAPER_ORDER),
        "ordering_part_a": orders,
        "designed_error_dynamics": {"controller_poles": list(poles), "cases": designed},
        "fwn_tables": fwn_tables(afwnc_model),
        "controllers": ctrls,
        "run": {"mode": "lockstep" if bus is None else "bus", "bus": bus, "jobs": jobs, "period_s": sc0.period_s, "wall_s": None if wall_s is None else round(wall_s, 2),
                "overrides": list(overrides), "model": model, "force_limit_n": limit_n,
                "python": platform.python_version(), "machine": platform.machine(),
                "cpus": os.cpu_count()},
    }


# ---------------------------------------------------------------- report

def cell(v: Any) -> str:
    """How report.md prints a stored number: repr of the same float, '-' for none."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _limit_name(limit: float | None) -> str:
    return "none" if limit is None else f"{limit:g} N"


def table(head: list[str], body: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return lines


ROW_COLUMNS = [("controller", "controller"), ("scenario", "scenario"), ("case", "case"),
               ("force_limit_n", "limit N"), ("ise_10s", "ISE 10 s"), ("iae_10s", "IAE 10 s"),
               ("ise_20s", "ISE 20 s"), ("iae_20s", "IAE 20 s"), ("max_abs_u", "max abs u N"),
               ("settling_time_s", "settling s"), ("overshoot_rad", "overshoot rad"),
               ("rules", "rules"), ("neurons", "neurons"), ("adapted_parameters", "adapted"),
               ("step_us_median", "step us median"), ("step_us_p99", "step us p99")]


def report_markdown(summary: dict[str, Any], figures: Sequence[str]) -> str:
    rows = summary["rows"]
    run = summary["run"]
    limit_n = run["force_limit_n"]
    L: list[str] = ["# hil compare: AFWNC vs HAFC vs AFNC (the paper's Section 6)", ""]
    where = ("lockstep simulation in-process (codec quantisation on the sensor and command), "
             f"{run['jobs']} worker process(es)" if run["mode"] == "lockstep" else
             f"lockstep over CAN ({run['bus']}): emulator and controller as two processes per run")
    L.append(f"Runs: {where}; {1e3 * run['period_s']:g} ms control period, plant RK4; {len(rows)} runs, "
             f"wall time {cell(run['wall_s'])} s, Python {run['python']} on {run['machine']} "
             f"({run['cpus']} CPUs).")
    if run["overrides"]:
        L.append(f"Overrides: `{' '.join(run['overrides'])}`.")
    L.append("Every controller uses the same observer (8), gains k (poles "
             f"{summary['designed_error_dynamics']['controller_poles']}), Riccati P (15), H-infinity term "
             "(12), limiter and anti-windup; only the function approximators and their learning differ. "
             "Runs with no force limit (as the paper) and with the actuator limit "
             f"{limit_n:g} N on the controller's command.")
    L.append("")

    # ---- Table 3 with the paper's values
    part_a_cases = list(dict.fromkeys(r["case"] for r in rows if r["scenario"] == "part-a"))
    case1 = part_a_cases[0] if part_a_cases else None
    L += [f"## Table 3: Part A, case 1 ({case1}) beside the paper", ""]
    body = []
    for kind in [k for k in PAPER_ORDER if any(r["controller"] == k for r in rows)]:
        p_ise, p_iae = PAPER_TABLE_3[kind]
        for limit in (None, limit_n):
            r = next((r for r in rows if r["controller"] == kind and r["scenario"] == "part-a"
                      and r["force_limit_n"] == limit and r["case"] == case1), None)
            if r is None:
                continue
            body.append([LABELS[kind], _limit_name(limit), cell(p_ise), cell(p_iae), cell(r["ise_10s"]),
                         cell(r["iae_10s"]), cell(r["ise_20s"]), cell(r["iae_20s"]), cell(r["max_abs_u"])])
    L += table(["method", "limit", "paper ISE", "paper IAE", "ISE 10 s", "IAE 10 s", "ISE 20 s",
                "IAE 20 s", "max abs u N"], body)
    L.append("")
    des = summary["designed_error_dynamics"]
    L.append("Reference: the designed linear error dynamics e'' + k2 e' + k1 e = 0 (poles "
             f"{des['controller_poles']}; exact model, exact state, same sampling and rectangle rule). "
             "All three controllers land within a few per cent of it: with the same gains, the "
             "certainty-equivalence part fixes the transient, the approximators only perturb it.")
    L.append("")
    L += table(["case", "ISE 10 s", "IAE 10 s"], [[d["case"], cell(d["ise_10s"]), cell(d["iae_10s"])]
                                                 for d in des["cases"]])
    L.append("")
    L.append("What the paper's Table 3 corresponds to, read as the same linear error dynamics with a "
             "double pole at -a from x0 = pi/6 (continuous time: ISE = 5 x0^2 / (4 a), IAE = 2 x0 / a):")
    L.append("")
    x0 = math.pi / 6
    L += table(["method", "paper ISE", "a from ISE (rad/s)", "paper IAE", "a from IAE (rad/s)"],
               [[LABELS[k], cell(v[0]), f"{5 * x0 * x0 / (4 * v[0]):.1f}", cell(v[1]), f"{2 * x0 / v[1]:.1f}"]
                for k, v in PAPER_TABLE_3.items()])
    L.append("")
    L.append("The paper's gaps are those of closed loops of different bandwidth (about 31-41, 21-23 and "
             "17-18 rad/s); here all three share k (double pole at -50 rad/s) by design, so such gaps "
             "cannot appear unless an approximator is poor.")
    L.append("")

    # ---- ordering
    L += ["## The paper's ordering (AFWNC < HAFC < AFNC on ISE and IAE, Part A)", ""]
    evaluated = 0
    reproduced = True
    for key, per_case in summary["ordering_part_a"].items():
        limit, metric = key.split(":")
        for case, order in per_case.items():
            ok = order == [k for k in PAPER_ORDER if k in order]
            reproduced &= ok
            evaluated += 1
            L.append(f"- limit {limit}, {metric}, {case}: {' < '.join(order)} "
                     f"({'as the paper' if ok else 'not the paper order'})")
    L.append("")
    if not evaluated:
        L.append("Not evaluated: the runs are shorter than 10 s (ISE/IAE over 10 s need 10 s).")
    else:
        L.append(f"Reproduced in every Part A case and metric: **{'yes' if reproduced else 'no'}**. "
                 "Spread of each metric across the controllers, relative to the best:")
        L.append("")
        spread_body = []
        for limit in (None, limit_n):
            for case in part_a_cases:
                same = [r for r in rows if r["scenario"] == "part-a" and r["force_limit_n"] == limit
                        and r["case"] == case]
                for metric in ("ise_10s", "iae_10s"):
                    vals = [r[metric] for r in same if r[metric] is not None]
                    if len(vals) > 1:
                        spread = 100.0 * (max(vals) - min(vals)) / min(vals)
                        spread_body.append([_limit_name(limit), case, metric, f"{spread:.2f} %"])
        L += table(["limit", "case", "metric", "max - min over min"], spread_body)
    L.append("")
    L.append("Initial model error of each controller against the true plant on x1 in [-1, 1] rad, "
             "x2 in [-10, 10] rad/s (RMS; the AFWNC's model file is the prior knowledge of all three; "
             "for scale, f spans about 25 rad/s^2 and g about 0.7 there):")
    L.append("")
    L += table(["controller", "RMS f_hat - f (rad/s^2)", "RMS g_hat - g"],
               [[LABELS[k], cell(v["prior_rms_f"]), cell(v["prior_rms_g"])]
                for k, v in summary["controllers"].items()])
    L.append("")
    L.append(TUNING_NOTE)
    L.append("")

    # ---- extended table
    L += ["## Table 3 extended: every scenario, case and limit", ""]
    L.append("ISE/IAE of y - y_d [rad^2 s, rad s]; settling: last exit from +-0.01 rad; step: one "
             "controller step, perf_counter_ns around step() in the runner (the p99 includes preemption: "
             "the worker processes share the CPUs with each other and with whatever else runs). "
             "Rules / neurons / adapted: AFWNC f+g rules, wavelets, theta entries; HAFC grid rules "
             "(shared by f_hat, g_hat, u_D), basis functions, theta_f+theta_g+theta_D entries; AFNC "
             "rules at the end of the run, EBF units, consequents (6 per rule).")
    L.append("")
    body = [[LABELS[r["controller"]] if k == "controller" else
             (_limit_name(r[k]) if k == "force_limit_n" else cell(r[k])) for k, _ in ROW_COLUMNS]
            for r in rows]
    L += table([h for _, h in ROW_COLUMNS], body)
    L.append("")

    # ---- Tables 1-2
    t12 = summary["fwn_tables"]
    L += ["## Tables 1-2: the FWN structures actually used (AFWNC model file)", ""]
    for name, title in (("f", "Table 1: FWN for f(x)"), ("g", "Table 2: FWN for g(x)")):
        t = t12[name]
        L.append(f"**{title}** - rules (sub-WNNs) {t['rules']}, wavelets {t['wavelets']}, "
                 f"input scale {t['input_scale']}")
        L.append("")
        L += table(["rule"] + [f"R{i + 1}" for i in range(t["rules"])],
                   [["wavelets (neurons)"] + [str(v) for v in t["wavelets_per_rule"]],
                    ["dilation M"] + [str(v) for v in t["dilations"]]])
        L.append("")
    L.append("Paper: f 5 rules / 8 wavelets, (1, 1, 2, 1, 3) wavelets, dilations (-1, -2, 1, 0, 2); "
             "g 5 rules / 5 wavelets, dilations (-1, -2, 0, -3, 1).")
    L.append("")

    # ---- baselines' structures and settings
    L += ["## Settings of each controller", ""]
    L.append("All three start from the same offline knowledge: the model file (fitted offline to "
             "sampled plant data). The HAFC fits its grid systems (and u_D to the regulation ideal "
             "control from that model) by least squares; the AFNC grows its rules offline on the same "
             "model with its own error and distance criteria. Each baseline was tuned with the same "
             "budget (see the docstrings of controller/hafc.py and controller/afnc.py).")
    L.append("")
    for kind, info in summary["controllers"].items():
        st = info["structure_initial"]
        L.append(f"**{LABELS[kind]}** - rules {st['rules']}, neurons {st['neurons']}, adapted parameters "
                 f"{st['adapted_parameters']} at the start")
        L.append("")
        L += table(["setting", "value"], [[k, f"`{json.dumps(v)}`"] for k, v in info["settings"].items()])
        L.append("")
        if "sets_x1_rad" in info:
            L.append(f"Gaussian set centres: x1 {info['sets_x1_rad']} rad, x2 {info['sets_x2_rad_s']} rad/s.")
            L.append("")
        if "initial_rules" in info:
            L.append("Rules grown offline (centre and width in z = x / input_scale): " + "; ".join(
                f"{r['centre_z']} w {r['width_z']}" for r in info["initial_rules"]) + ".")
            L.append("")

    # ---- figures
    L += ["## Figures", ""]
    for f in figures:
        L.append(f"![{f}]({f})")
        L.append("")
    return "\n".join(L) + "\n"


def _runs_for(results: list[TaskResult], scenario: str, limit: float | None) -> list[TaskResult]:
    return [r for r in results if r.row["scenario"] == scenario and r.row["force_limit_n"] == limit]


def _save(fig: Any, title: str, out: Path, name: str, made: list[str]) -> None:
    """Title, lay out, write out/name as PNG, close, and list it."""
    import matplotlib.pyplot as plt

    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    made.append(name)


def write_figures(results: list[TaskResult], out: Path, limit_n: float) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made: list[str] = []
    limits: list[float | None] = [None, limit_n]

    def cases_of(scenario: str) -> list[str]:
        seen: list[str] = []
        for r in results:
            if r.row["scenario"] == scenario and r.row["case"] not in seen:
                seen.append(r.row["case"])
        return seen

    def grid_plot(scenario: str, fname: str, title: str, ykey: str, t_max: float | None, ref: bool,
                  ylabel: str) -> None:
        cases = cases_of(scenario)
        if not cases:
            return
        fig, axes = plt.subplots(2, len(cases), figsize=(5.5 * len(cases), 6.5), squeeze=False, sharex=True)
        for i, limit in enumerate(limits):
            for j, case in enumerate(cases):
                ax = axes[i][j]
                drew_ref = False
                for r in _runs_for(results, scenario, limit):
                    if r.row["case"] != case:
                        continue
                    tr = r.traces
                    ax.plot(tr["t_s"], tr[ykey], color=COLOURS[r.row["controller"]],
                            label=LABELS[r.row["controller"]], lw=1.2)
                    if ref and not drew_ref:
                        ax.plot(tr["t_s"], tr["yd"], "k--", lw=0.9, label="y_d")
                        drew_ref = True
                if t_max is not None:
                    ax.set_xlim(0, t_max)
                ax.set_title(f"{case}, limit {_limit_name(limit)}", fontsize=9)
                ax.grid(True, alpha=0.3)
                ax.set_ylabel(ylabel)
                if i == 1:
                    ax.set_xlabel("t [s]")
                ax.legend(fontsize=7)
        _save(fig, title, out, fname, made)

    grid_plot("part-a", "fig1_part_a_output.png", "Figure 1: output response, Part A (nominal plant)",
              "x1", 1.0, False, "x1 [rad]")
    grid_plot("part-a-varying", "fig1b_part_a_varying_output.png",
              "Figure 1(b): output response, Part A with time-varying m and l", "x1", 1.0, False, "x1 [rad]")
    grid_plot("part-b", "fig2_part_b_tracking.png", "Figure 2: tracking y_d = 0.2 (cos t + cos 2t), Part B",
              "x1", None, True, "x1 [rad]")

    cases_b = cases_of("part-b")
    if cases_b:
        fig, axes = plt.subplots(2, len(cases_b), figsize=(5.5 * len(cases_b), 6.5), squeeze=False,
                                 sharex=True)
        for i, limit in enumerate(limits):
            for j, case in enumerate(cases_b):
                ax = axes[i][j]
                for r in _runs_for(results, "part-b", limit):
                    if r.row["case"] == case:
                        err = np.abs(r.traces["x1"] - r.traces["yd"])
                        ax.semilogy(r.traces["t_s"], np.maximum(err, 1e-9), color=COLOURS[r.row["controller"]],
                                    lw=0.9, label=LABELS[r.row["controller"]])
                ax.set_title(f"{case}, limit {_limit_name(limit)}", fontsize=9)
                ax.set_ylabel("|x1 - y_d| [rad]")
                ax.grid(True, alpha=0.3, which="both")
                ax.legend(fontsize=7)
                if i == 1:
                    ax.set_xlabel("t [s]")
        _save(fig, "Figure 2(b): tracking error, Part B", out, "fig2b_part_b_error.png", made)

    runs3 = [r for r in results if r.row["scenario"] == "fig-3"]
    if runs3:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), squeeze=False)
        for j, limit in enumerate(limits):
            ax = axes[0][j]
            drew = False
            for r in _runs_for(results, "fig-3", limit):
                tr = r.traces
                ax.plot(tr["x1"], tr["x2"], color=COLOURS[r.row["controller"]], lw=1.0,
                        label=LABELS[r.row["controller"]])
                if not drew:
                    ax.plot(tr["yd"], tr["yd_dot"], "k--", lw=0.8, label="(y_d, y_d')")
                    ax.plot(tr["x1"][0], tr["x2"][0], "ko", ms=4)
                    drew = True
            ax.set_xlabel("x1 [rad]")
            ax.set_ylabel("x2 [rad/s]")
            ax.set_title(f"{runs3[0].row['case']}, limit {_limit_name(limit)}", fontsize=9)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7)
        _save(fig, "Figure 3: closed-loop trajectory (x1, x2), y_d = 0.2 (sin t + sin 2t)", out, "fig3_phase_plane.png", made)

    effort = [(s, c) for s in ("part-a", "part-b") for c in cases_of(s)[:1]]
    if effort:
        fig, axes = plt.subplots(2, len(effort), figsize=(5.5 * len(effort), 6.5), squeeze=False)
        for i, limit in enumerate(limits):
            for j, (scen, case) in enumerate(effort):
                ax = axes[i][j]
                for r in _runs_for(results, scen, limit):
                    if r.row["case"] == case:
                        ax.plot(r.traces["t_s"], r.traces["u"], color=COLOURS[r.row["controller"]], lw=1.0,
                                label=LABELS[r.row["controller"]])
                ax.set_xlim(0, 0.5)
                ax.set_title(f"{scen} {case}, limit {_limit_name(limit)}", fontsize=9)
                ax.set_ylabel("u [N]")
                ax.grid(True, alpha=0.3)
                ax.legend(fontsize=7)
                if i == 1:
                    ax.set_xlabel("t [s]")
        _save(fig, "Control effort (first 0.5 s)", out, "fig4_control_effort.png", made)
    return made


def write_outputs(results: list[TaskResult], summary: dict[str, Any], out: Path) -> list[Path]:
    """report.md, results.json and the PNG figures in out (created)."""
    out.mkdir(parents=True, exist_ok=True)
    figures = write_figures(results, out, summary["run"]["force_limit_n"])
    (out / "results.json").write_text(json.dumps(summary, indent=1) + "\n")
    (out / "report.md").write_text(report_markdown(summary, figures))
    return [out / "report.md", out / "results.json"] + [out / f for f in figures]
