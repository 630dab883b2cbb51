"""Replay: rebuild the logged controller from the log alone, feed it the logged measurements,
and compare what it computes with what was logged, bit for bit (openpilot's process replay).

The controller comes from the embedded config document (``config.json``: the merged scenario,
with any ``--set`` overrides the run had) and the embedded model (``model.json``), through the
same ``scenario_from_document`` / ``make_controller`` as every runner.  Cycle k is stepped with
the logged ``y_rad[k]`` and ``t_s[k]`` through hil.cycle.ControlLoop, the per-cycle path every
runner takes (the state starts from ``initial_state(y_rad[0])``). Diagnostics are read by name.  Compared per cycle, as IEEE-754 bit patterns: the command
``u_n`` first, then every other output of the step (u_c_n, u_a, x_hat, f_hat, g_hat, s,
status, theta_f, theta_g, the reference y_d and its derivatives).

The observer design (the gains, P of the Riccati-like equation (15), the discretised observer)
comes from LAPACK/BLAS at start-up, and their last bits depend on the CPU (OpenBLAS picks its
kernels per CPU).  So the controller is rebuilt with the design embedded in the log
(``design.json``) whenever it was made for the same settings, and the replay reports separately
whether a fresh design on this machine agrees with it bit for bit.

``overrides`` (KEY=VALUE, as ``--set``) and ``model_path`` change the rebuilt controller, to
ask "would this change have altered the run, and from which cycle?".
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path
from typing import Any

import numpy as np

from hil.cycle import ControlLoop
from hil.errors import ConfigError, LogError
from logs.reader import RunInfo, iter_cycle_batches, open_log, run_info

# compared fields, in report priority: the command first
SCALAR_FIELDS = ("u_n", "u_c_n", "u_a", "x_hat1_rad", "x_hat2_rad_s", "f_hat", "g_hat", "s",
                 "yd_rad", "yd_dot", "yd_ddot")
BLOCK = 2048


@dataclass
class Difference:
    cycle: int
    t_s: float
    field: str
    logged: float
    replayed: float
    also: list[str] = dc_field(default_factory=list)     # the other fields that differ in that cycle


@dataclass
class ReplayResult:
    path: str
    controller_kind: str
    cycles_logged: int
    cycles_compared: int
    first_difference: Difference | None
    info: RunInfo
    design_from_log: bool = False                 # the controller ran with the log's observer design
    fresh_design_differs: list[str] | None = None  # fields a fresh design here differs in (None: no design logged)
    slots_skipped: int = 0     # real-time slots skipped by overruns: the run did not step there either

    @property
    def identical(self) -> bool:
        return self.first_difference is None and self.cycles_compared == self.cycles_logged


def build_controller(info: RunInfo, overrides: list[str] | None = None, model_path: str | None = None) -> Any:
    """The logged controller (with the log's observer design when it was made for its settings)."""
    from controller.model_file import load_model, model_from_dict
    from controller.observer import design_from_dict
    from hil.config import apply_overrides, make_controller, scenario_from_document

    try:
        doc = apply_overrides(info.config_doc, overrides or [])
        scenario = scenario_from_document(doc)
    except ConfigError as e:
        if overrides:
            raise
        raise LogError(f"{info.path}: its embedded config no longer loads ({e})") from None
    try:
        model = load_model(model_path) if model_path else model_from_dict(info.model_doc)
    except ConfigError as e:
        if model_path:
            raise
        raise LogError(f"{info.path}: its embedded model no longer loads ({e})") from None
    design = None
    if info.design_doc is not None:
        try:
            design = design_from_dict(info.design_doc)
        except ConfigError as e:
            raise LogError(f"{info.path}: its embedded observer design does not load ({e})") from None
    return make_controller(scenario, model, design)


def check_design(info: RunInfo, controller: Any) -> tuple[bool, list[str] | None]:
    """(whether the controller runs the log's design, the fields in which a design solved afresh
    on this machine differs from the log's; None when the log holds none)."""
    from controller.observer import design_differences, design_for, design_from_dict

    obs = getattr(controller, "obs", None)
    if info.design_doc is None or obs is None:
        return False, None
    logged = design_from_dict(info.design_doc)
    return obs is logged or design_differences(obs, logged) == [], design_differences(design_for(controller.params), logged)


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def replay(path: str | Path, *, overrides: list[str] | None = None, model_path: str | None = None,
           recover: bool = False, progress: Callable[[int, int], None] | None = None) -> ReplayResult:
    """Replay a log batch by batch (bounded memory); stops at the first differing cycle."""
    with open_log(path, recover=recover) as lf:
        info = run_info(lf)
        total = lf.count_complete("cycle")
        controller = build_controller(info, overrides, model_path)
        from_log, fresh_differs = check_design(info, controller)
        loop = ControlLoop(controller)
        step = loop.step
        started = False
        first: Difference | None = None
        compared = 0
        skipped = 0
        # a jump in the cycle index right after an overrun is the real-time loop skipping slots
        # (it did not step there, so neither does replay), unless the recorder says it dropped cycles
        dropped = int((info.end or {}).get("dropped_cycles", "0") or 0)
        prev_cycle, prev_overrun = -1, False
        for cols in iter_cycle_batches(lf, batch=16 * BLOCK):
            cyc = cols["cycle"]
            if not started and len(cyc):
                if cyc[0] != 0:
                    raise LogError(f"{path}: the log starts at cycle {cyc[0]}; replay needs the run from cycle 0")
                started = True
            prev = np.concatenate(([prev_cycle], cyc[:-1]))
            prev_ovr = np.concatenate(([prev_overrun], cols["overrun"][:-1]))
            ok = (cyc == prev + 1) | ((cyc > prev + 1) & prev_ovr & (dropped == 0))
            jumps = np.flatnonzero(~ok)
            n_ok = len(cyc) if len(jumps) == 0 else int(jumps[0])
            skipped += int(np.sum(cyc[:n_ok] - prev[:n_ok] - 1))
            y = cols["y_rad"].tolist()
            t = cols["t_s"].tolist()
            for start in range(0, n_ok, BLOCK):
                stop = min(n_ok, start + BLOCK)
                diags = []
                cmds = []
                for k in range(start, stop):
                    cmd, d = step(y[k], t[k])
                    diags.append(d)
                    cmds.append(cmd)
                first = _compare(cols, cols["theta_f"], cols["theta_g"], start, stop, diags, cmds)
                if first is not None:
                    compared += first.cycle - int(cyc[start]) + 1
                    break
                compared += stop - start
                if progress is not None:
                    progress(compared, total)
            if first is not None:
                break
            if n_ok < len(cyc):
                last = int(cyc[n_ok - 1]) if n_ok else prev_cycle
                raise LogError(f"{path}: cycles 0..{last} replay bit-identically, then the log jumps from cycle "
                               f"{last} to {int(cyc[n_ok])} ({_gap_cause(lf, dropped, bool(prev_ovr[n_ok]))}); "
                               "cannot replay past the gap")
            prev_cycle, prev_overrun = int(cyc[-1]), bool(cols["overrun"][-1])
        if not started:
            raise LogError(f"{path}: the log holds no cycles")
    return ReplayResult(str(path), info.controller_kind, max(total, compared), compared, first, info,
                        from_log, fresh_differs, skipped)


def _gap_cause(lf: Any, dropped: int, after_overrun: bool) -> str:
    """Why cycles are missing from a log, as far as the log can tell."""
    causes = []
    if dropped:
        causes.append(f"the recorder dropped {dropped} cycles, its end record says")
    if lf.damage:
        causes.append(f"--recover skipped damaged parts of the file: {'; '.join(lf.damage)}")
    if after_overrun and dropped:
        causes.append("the cycle before the gap overran, so some of it may be slots skipped by the overrun")
    if not causes:
        causes.append("the recorder dropped none and no overrun precedes it: cause unknown" if lf.finalised
                      else "the log was not finalised, so the recorder's drop count is unknown")
    return "; ".join(causes)


def _compare(cols: dict[str, np.ndarray], tf_log: np.ndarray, tg_log: np.ndarray, start: int, stop: int,
             diags: list[Any], cmds: list[float]) -> Difference | None:
    m = stop - start
    got: dict[str, np.ndarray] = {
        "u_n": np.fromiter((d.u_n for d in diags), np.float64, m),
        "u_c_n": np.fromiter((d.u_c_n for d in diags), np.float64, m),
        "u_a": np.fromiter((d.u_a for d in diags), np.float64, m),
        "x_hat1_rad": np.fromiter((d.x_hat[0] for d in diags), np.float64, m),
        "x_hat2_rad_s": np.fromiter((d.x_hat[1] for d in diags), np.float64, m),
        "f_hat": np.fromiter((d.f_hat for d in diags), np.float64, m),
        "g_hat": np.fromiter((d.g_hat for d in diags), np.float64, m),
        "s": np.fromiter((d.s for d in diags), np.float64, m),
        "yd_rad": np.fromiter((d.yd[0] for d in diags), np.float64, m),
        "yd_dot": np.fromiter((d.yd[1] for d in diags), np.float64, m),
        "yd_ddot": np.fromiter((d.yd[2] for d in diags), np.float64, m),
    }
    bad = np.zeros(m, dtype=bool)
    per: dict[str, np.ndarray] = {}
    # the value step() returned must be the u_n it reported
    cmd = np.fromiter(cmds, np.float64, m)
    for name in SCALAR_FIELDS:
        diff = _bits(got[name]) != _bits(cols[name][start:stop])
        if name == "u_n":
            diff |= _bits(cmd) != _bits(cols[name][start:stop])
        per[name] = diff
        bad |= diff
    st = np.fromiter((int(d.status) for d in diags), np.int64, m)
    per["status"] = st != cols["status"][start:stop]
    bad |= per["status"]
    for key, logged in (("theta_f", tf_log), ("theta_g", tg_log)):
        # compared as the recorder stored them: NaN-padded or cut to the logged width
        k = logged.shape[1]
        if k:
            arr = np.full((m, k), np.nan)
            for j, d in enumerate(diags):
                v = getattr(d, key)[:k]
                arr[j, :len(v)] = v
            d2 = _bits(arr) != _bits(logged[start:stop])
            for i in range(k):
                per[f"{key}[{i}]"] = d2[:, i]
            bad |= d2.any(axis=1)
    if not bad.any():
        return None
    j = int(np.argmax(bad))
    names = [name for name, d in per.items() if d[j]]
    name = names[0]
    k = start + j
    if name == "u_n" and _bits(cmd[j:j + 1])[0] != _bits(got["u_n"][j:j + 1])[0]:
        replayed = float(cmd[j])
    elif name in got:
        replayed = float(got[name][j])
    elif name == "status":
        replayed = float(st[j])
    elif "[" in name:
        which, pos = name[:-1].split("[")
        v = getattr(diags[j], which)
        replayed = float(v[int(pos)]) if int(pos) < len(v) else float("nan")
    else:
        replayed = float("nan")
    logged_v = _logged_value(cols, tf_log, tg_log, name, k)
    return Difference(int(cols["cycle"][k]), float(cols["t_s"][k]), name, logged_v, replayed, names[1:])


def _logged_value(cols: dict[str, np.ndarray], tf: np.ndarray, tg: np.ndarray, name: str, k: int) -> float:
    if name in cols:
        return float(cols[name][k])
    if "[" in name:
        key, i = name[:-1].split("[")
        return float((tf if key == "theta_f" else tg)[k, int(i)])
    return float("nan")
