"""Fault-injection campaigns: cases (scenario, faults, mode, bus, actuator) with expected outcomes.

A campaign file (TOML) has ``name``, ``description``, ``seed``, a ``[defaults]`` table and
``[[case]]`` tables; every case key may be set in [defaults]:

    scenario   a shipped scenario or a TOML path        case       index of its [[cases]] (x0)
    mode       lockstep | realtime                      duration_s run length (default: 2 s)
    bus        none (in-process, plant faults only) | virtual (python-can, two threads);
               realtime: socketcan:CHANNEL (hil emulate + hil control, two processes)
    actuator   bench | cia402 | odrive | moteus         set        --set overrides (list)
               (default: the scenario's [actuator]; other than bench: lockstep, plant faults);
               a list runs the case once per kind, named NAME-KIND
    watchdog_ms, sensor_timeout_ms, resend_ms           the nodes' timeouts (lockstep: wall time;
                                                        default 30000, 30000, 50: a loaded machine
                                                        must not trip them, they do not change
                                                        the outcome of a lockstep run; realtime:
                                                        100, 200, -)
    peer_timeout_ms                                     realtime: both nodes' heartbeat timeout
                                                        (default twice the longer of the two above)
    fault      [[fault]] entries (hil/faults/spec.py)   expect     the expected outcome (EXPECT_KEYS)

Each case runs with its faults and, where an expectation compares with it (ISE ratios,
bit-identity), once per distinct (scenario, case, mode, bus, duration, settings) without
them: the fault-free reference. Cases and references run in a process pool; each case writes one MCAP log (cycles,
frames, and the faults as events). ``run_campaign`` returns the results; ``write_report``
writes report.md and results.json. Real-time cases (hil.studies.rtcase) run one at a time,
after the lockstep pool, as two processes on SocketCAN with their faults positioned by time
since the first COMMAND; process faults (node_stop, node_kill, bus_down) exist only there.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import time
import tomllib
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from hil.config import apply_overrides, read_document, scenario_from_document
from hil.drives import KINDS
from hil.errors import ConfigError
from hil.faults.spec import (BUS_KINDS, PROCESS_KINDS, FaultKind, FaultSpec, check_faults_fit,
                             parse_faults)

MODES = ("lockstep", "realtime")
LOCKSTEP_TIMEOUT_MS = 30000.0  # default watchdog and sensor timeout of lockstep cases (wall time)
NEEDS_REFERENCE = {"bit_identical", "ise_ratio_max", "ise_ratio_min"}   # compare with fault-free
ACTUATORS = KINDS           # hil.drives: bench, cia402, odrive, moteus
CASE_KEYS = {"name", "description", "scenario", "case", "mode", "bus", "actuator", "duration_s",
             "set", "watchdog_ms", "sensor_timeout_ms", "resend_ms", "peer_timeout_ms", "fault",
             "expect"}
STATE_NAMES = ("INIT", "READY", "RUNNING", "SAFE_STOP", "FAULT")
FAULT_NAMES = ("NONE", "WATCHDOG_TIMEOUT", "SENSOR_TIMEOUT", "HEARTBEAT_TIMEOUT", "BAD_FRAME_LIMIT",
               "NUMERICAL", "OUT_OF_RANGE", "ACTUATOR_FAULT", "OPERATOR_STOP", "INTERNAL", "OVERRUN")  # hil.protocol.Fault
# expect key -> what it checks (the README lists the same)
EXPECT_KEYS = {
    "completed": "the run reached its last sample (bool)",
    "plant_fault": "the fault the plant latched at the end (NONE, WATCHDOG_TIMEOUT, ...)",
    "controller_fault": "the fault the controller latched at the end (NONE, SENSOR_TIMEOUT, ...)",
    "plant_state": "the plant's state at the end (RUNNING, SAFE_STOP, FAULT, ...)",
    "controller_state": "the controller's state at the end (RUNNING, SAFE_STOP, ...)",
    "bit_identical": "every command equals the fault-free run's, bit for bit (bool)",
    "ise_ratio_max": "ISE of x1 - y_d over the run / the fault-free run's, at most",
    "ise_ratio_min": "the same ratio, at least (the fault must show)",
    "final_abs_angle_max_rad": "|x1| at the last sample, at most (recovered)",
    "max_abs_angle_min_rad": "max |x1| over the run, at least (the pendulum fell)",
    "rejected_plant": "frames the plant rejected, by kind: {KIND = n | 'affected'}",
    "rejected_controller": "frames the controller rejected, by kind: {KIND = n | 'affected'}",
    "watchdog_trips": "plant watchdog trips (int)",
    "force_zero_after_ms": "after the plant latched a fault, the applied force is 0 from this "
                           "much plant time on to the end",
    "values_clamped": "values clamped to the DBC range by either node, total (int; 0: every "
                      "value on the bus was finite and in range)",
    "invalid_samples": "samples the plant did not send because the sensor gave no finite value",
    # real time only (mode = "realtime"): times in ms after the case's first fault started
    "plant_fault_within_ms": "realtime: the plant latched its fault at most this long after the "
                             "first fault started (a number, or [min, max])",
    "controller_stop_within_ms": "realtime: the controller stopped controlling (safe stop) at most "
                                 "this long after the first fault started (a number, or [min, max])",
    "angle_at_fault_max_rad": "realtime: |x1| when the first fault started, at most (the loop was "
                              "regulated when the fault hit)",
    "plant_exit_code": "realtime: the emulator's exit status (-9: killed by SIGKILL)",
    "controller_exit_code": "realtime: the controller's exit status (0 done, 1 a fault, -9 killed)",
    "no_crash": "realtime: every process the campaign did not kill exited 0 or 1, no traceback",
    "log_readable": "realtime: the controller's MCAP log reads back (cycles and events)",
}
REALTIME_ONLY = {"angle_at_fault_max_rad", "plant_fault_within_ms", "controller_stop_within_ms", "plant_exit_code",
                 "controller_exit_code", "no_crash", "log_readable"}


@dataclass(frozen=True)
class CaseSpec:
    name: str
    description: str
    scenario: str
    case: int
    mode: str
    bus: str
    actuator: str
    duration_s: float
    overrides: tuple[str, ...]
    watchdog_ms: float | None
    sensor_timeout_ms: float | None
    resend_ms: float | None
    peer_timeout_ms: float | None
    faults: tuple[FaultSpec, ...]
    expect: dict[str, Any]
    seed: int

    def reference_key(self) -> tuple[Any, ...]:
        return (self.scenario, self.case, self.mode, self.bus, self.actuator, self.duration_s, self.overrides,
                self.watchdog_ms, self.sensor_timeout_ms, self.resend_ms, self.peer_timeout_ms)


@dataclass(frozen=True)
class Campaign:
    name: str
    description: str
    seed: int
    cases: tuple[CaseSpec, ...]
    path: str


def _positive(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or value <= 0:
        raise ConfigError(f"{key} must be a positive number, got {value!r}")
    return float(value)


def _per_actuator(raw_cases: list[Any], defaults: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """(key, case) pairs: a case whose ``actuator`` is a list runs once per kind in it, named
    NAME-KIND (key "case[i] (KIND)")."""
    out: list[tuple[str, dict[str, Any]]] = []
    for i, raw in enumerate(raw_cases):
        raw = raw if isinstance(raw, dict) else {"name": raw}
        kinds = raw.get("actuator", defaults.get("actuator"))
        if not isinstance(kinds, list):
            out.append((f"case[{i}]", raw))
            continue
        if not kinds or not all(isinstance(k, str) for k in kinds) or len(set(kinds)) < len(kinds):
            raise ConfigError(f"case[{i}].actuator must be a kind or a list of distinct kinds "
                              f"({', '.join(ACTUATORS)}), got {kinds!r}")
        out += [(f"case[{i}] ({k})", {**raw, "actuator": k, "name": f"{raw.get('name')}-{k}"})
                for k in kinds]
    return out


def _parse_case(raw: dict[str, Any], defaults: dict[str, Any], i: int, seed: int, key: str) -> CaseSpec:
    doc = {**defaults, **raw}
    unknown = sorted(set(doc) - CASE_KEYS)
    if unknown:
        raise ConfigError(f"unknown key {key}.{unknown[0]} (known: {', '.join(sorted(CASE_KEYS))})")
    name = doc.get("name")
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{key}.name must be a non-empty string, got {name!r}")
    mode = doc.get("mode", "lockstep")
    if mode not in MODES:
        raise ConfigError(f"{key}.mode must be one of {', '.join(MODES)}, got {mode!r}")
    bus = doc.get("bus", "none")
    if not isinstance(bus, str) or not bus:
        raise ConfigError(f"{key}.bus must be none, virtual or INTERFACE:CHANNEL, got {bus!r}")
    actuator = doc.get("actuator", "")          # "": the scenario's own [actuator]
    if actuator not in ("", *ACTUATORS):
        raise ConfigError(f"{key}.actuator must be one of {', '.join(ACTUATORS)}, got {actuator!r}")
    scen = doc.get("scenario", "part-a")
    if not isinstance(scen, str):
        raise ConfigError(f"{key}.scenario must be a string, got {scen!r}")
    case_index = doc.get("case", 0)
    if isinstance(case_index, bool) or not isinstance(case_index, int) or case_index < 0:
        raise ConfigError(f"{key}.case must be an integer >= 0, got {case_index!r}")
    overrides = doc.get("set", [])
    if not isinstance(overrides, list) or not all(isinstance(s, str) for s in overrides):
        raise ConfigError(f"{key}.set must be a list of 'KEY=VALUE' strings, got {overrides!r}")
    timeouts = {}
    for t in ("watchdog_ms", "sensor_timeout_ms", "resend_ms", "peer_timeout_ms"):
        timeouts[t] = None if doc.get(t) is None else _positive(doc[t], f"{key}.{t}")
    faults = parse_faults(doc.get("fault", []), f"{key}.fault")
    expect = doc.get("expect", {})
    if not isinstance(expect, dict) or not expect:
        raise ConfigError(f"{key}.expect must be a non-empty table of expected outcomes "
                          f"({', '.join(EXPECT_KEYS)})")
    for k, v in expect.items():
        if k not in EXPECT_KEYS:
            raise ConfigError(f"unknown key {key}.expect.{k} (known: {', '.join(EXPECT_KEYS)})")
        _check_expect_value(k, v, f"{key}.expect.{k}")
    spec = CaseSpec(name, str(doc.get("description", "")), scen, case_index, mode, bus, actuator,
                    _positive(doc.get("duration_s", 2.0), f"{key}.duration_s"), tuple(overrides),
                    timeouts["watchdog_ms"], timeouts["sensor_timeout_ms"], timeouts["resend_ms"],
                    timeouts["peer_timeout_ms"], faults, dict(expect), seed * 1_000_003 + i)
    _check_runnable(spec, key)
    return spec


def _check_expect_value(k: str, v: Any, key: str) -> None:
    if k in ("completed", "bit_identical", "no_crash", "log_readable"):
        if not isinstance(v, bool):
            raise ConfigError(f"{key} must be true or false, got {v!r}")
    elif k in ("plant_fault", "controller_fault"):
        if v not in FAULT_NAMES:
            raise ConfigError(f"{key} must be one of {', '.join(FAULT_NAMES)}, got {v!r}")
    elif k in ("plant_state", "controller_state"):
        if v not in STATE_NAMES:
            raise ConfigError(f"{key} must be one of {', '.join(STATE_NAMES)}, got {v!r}")
    elif k in ("rejected_plant", "rejected_controller"):
        if not isinstance(v, dict) or not v:
            raise ConfigError(f"{key} must be a table {{KIND = n or 'affected'}}, got {v!r}")
        for kind, n in v.items():
            if not (n == "affected" or (isinstance(n, int) and not isinstance(n, bool) and n >= 0)):
                raise ConfigError(f"{key}.{kind} must be a count >= 0 or 'affected', got {n!r}")
    elif k in ("watchdog_trips", "values_clamped", "invalid_samples"):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ConfigError(f"{key} must be an integer >= 0, got {v!r}")
    elif k in ("plant_exit_code", "controller_exit_code"):
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"{key} must be an integer (an exit status; -9 = SIGKILL), got {v!r}")
    elif k in ("plant_fault_within_ms", "controller_stop_within_ms"):
        _ms_range(v, key)
    else:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ConfigError(f"{key} must be a number >= 0, got {v!r}")


def _ms_range(v: Any, key: str) -> tuple[float, float]:
    """A time bound: a number (at most) or [min, max], ms."""
    bad = ConfigError(f"{key} must be a number of ms >= 0 or [min, max], got {v!r}")
    vals = v if isinstance(v, list) else [0.0, v]
    if len(vals) != 2 or any(isinstance(x, bool) or not isinstance(x, (int, float))
                             or not math.isfinite(x) or x < 0 for x in vals) or vals[0] > vals[1]:
        raise bad
    return float(vals[0]), float(vals[1])


def _check_realtime(c: CaseSpec, key: str) -> None:
    """A real-time case: two processes on SocketCAN, faults positioned by time."""
    if not c.bus.startswith("socketcan:") or not c.bus.partition(":")[2]:
        raise ConfigError(f"{key}.bus {c.bus!r}: real-time campaign cases run hil emulate and hil "
                          "control as two processes on SocketCAN: bus = 'socketcan:CHANNEL' "
                          "(e.g. socketcan:vcan0)")
    if c.watchdog_ms is not None and c.watchdog_ms > 100:
        raise ConfigError(f"{key}.watchdog_ms must be at most 100 in real time (the plant's cap), "
                          f"got {c.watchdog_ms:g}")
    for j, f in enumerate(c.faults):
        if f.kind in PROCESS_KINDS and (f.start_s is None or f.duration_samples is not None):
            raise ConfigError(f"{key}.fault[{j}]: kind {f.kind.value} is positioned by time: give "
                              "start_s (and duration_s), not samples")
    if "bit_identical" in c.expect:
        raise ConfigError(f"{key}.expect.bit_identical: a real-time run is not reproducible bit for "
                          "bit; compare in lockstep")


def _check_runnable(c: CaseSpec, key: str) -> None:
    """Refuse, before anything runs, what this build cannot run."""
    if c.mode == "realtime":
        _check_realtime(c, key)
        return
    for k in sorted(REALTIME_ONLY & set(c.expect)):
        raise ConfigError(f"{key}.expect.{k} needs mode = 'realtime' (two processes on SocketCAN)")
    if c.bus not in ("none", "virtual"):
        raise ConfigError(f"{key}.bus {c.bus!r}: lockstep campaign cases run on bus 'none' "
                          "(in-process) or 'virtual' (python-can, two threads)")
    for j, f in enumerate(c.faults):
        where = f"{key}.fault[{j}]"
        if f.kind in PROCESS_KINDS:
            raise ConfigError(f"{where}.kind {f.kind.value} acts on a process or the interface: "
                              f"it needs {key}.mode = 'realtime' on SocketCAN")
        if c.bus == "none" and (f.kind in BUS_KINDS or f.kind is FaultKind.SENSOR_NAN):
            raise ConfigError(f"{where}.kind {f.kind.value} needs a bus: set {key}.bus = 'virtual'")
        f.window(1, True)   # lockstep positions by sample: a time-positioned fault is refused here
    for k in ("watchdog_trips", "force_zero_after_ms", "rejected_plant", "rejected_controller",
              "invalid_samples", "plant_fault", "controller_fault", "plant_state",
              "controller_state"):
        if c.bus == "none" and k in c.expect:
            raise ConfigError(f"{key}.expect.{k} needs the CAN nodes: set {key}.bus = 'virtual'")


def load_campaign(name_or_path: str) -> Campaign:
    """A shipped campaign by name (hil/campaigns/NAME.toml) or a TOML file; ConfigError on any
    bad key or value, naming it."""
    shipped = resources.files("hil").joinpath("campaigns", f"{name_or_path}.toml")
    try:
        if shipped.is_file():
            text, where = shipped.read_text(), f"hil/campaigns/{name_or_path}.toml"
        else:
            text, where = Path(name_or_path).read_text(), name_or_path
    except OSError:
        raise ConfigError(f"no campaign named {name_or_path!r} and no such file") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{where}: malformed TOML: {e}") from None
    unknown = sorted(set(doc) - {"name", "description", "seed", "defaults", "case"})
    if unknown:
        raise ConfigError(f"unknown key {unknown[0]} (top-level keys: case, defaults, description, "
                          "name, seed)")
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ConfigError(f"seed must be an integer, got {seed!r}")
    defaults = doc.get("defaults", {})
    if not isinstance(defaults, dict):
        raise ConfigError(f"defaults must be a table, got {defaults!r}")
    raw_cases = doc.get("case", [])
    if not isinstance(raw_cases, list) or not raw_cases:
        raise ConfigError("case must be a non-empty list of [[case]] tables")
    pairs = _per_actuator(raw_cases, defaults)
    cases = tuple(_parse_case(c, defaults, i, seed, key) for i, (key, c) in enumerate(pairs))
    names = [c.name for c in cases]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"case names must be unique, {dup[0]!r} repeats")
    # every scenario loads and every case index exists, before anything runs; a case without
    # an actuator runs the scenario's own
    cases = tuple(replace(c, actuator=scenario_of(c).actuator.kind.value) for c in cases)
    for (key, _), c in zip(pairs, cases):
        check_faults_fit(c.faults, c.actuator, f"{key}.fault")
    return Campaign(str(doc.get("name", Path(where).stem)), str(doc.get("description", "")), seed,
                    cases, where)


def scenario_of(c: CaseSpec, with_faults: bool = True) -> Any:
    doc = apply_overrides(read_document(c.scenario), list(c.overrides))
    doc["duration_s"] = c.duration_s
    if c.actuator:
        doc["actuator"] = {**doc.get("actuator", {}), "kind": c.actuator}
    doc.pop("fault", None)
    sc = scenario_from_document(doc)
    if c.case >= len(sc.cases):
        raise ConfigError(f"case {c.name}: scenario {c.scenario} has {len(sc.cases)} cases, "
                          f"got case = {c.case}")
    if with_faults:
        sc = replace(sc, faults=c.faults, raw={**sc.raw, "fault": [_fault_doc(f) for f in c.faults]})
    return sc


def _fault_doc(f: FaultSpec) -> dict[str, Any]:
    return {k: (v.value if k == "kind" else v) for k, v in asdict(f).items() if v is not None}


# ------------------------------------------------------------------------------- running

@dataclass
class Observed:
    """What one run did: the evidence the checks read."""

    name: str
    reference: bool
    wall_s: float
    completed: bool
    reason: str
    samples: int
    x1: np.ndarray
    e: np.ndarray                 # x1 - y_d at each sample
    u_cmd: np.ndarray             # the controller's commands, one per cycle
    u_applied: np.ndarray         # the force the plant applied, one per sample
    period_s: float
    plant_state: str = ""
    plant_fault: str = "NONE"
    controller_state: str = ""
    controller_fault: str = "NONE"
    watchdog_trips: int = 0
    latched_at_sample: int | None = None
    rejected_plant: dict[str, int] = field(default_factory=dict)
    rejected_controller: dict[str, int] = field(default_factory=dict)
    clamped: int = 0
    invalid_samples: int = 0
    affected: list[dict[str, Any]] = field(default_factory=list)   # per fault
    log: str = ""
    realtime: Any = None          # real-time cases: hil.studies.rtcase.RtEvidence

    @property
    def ise(self) -> float:
        return float(np.sum(self.e * self.e) * self.period_s)


def run_one(c: CaseSpec, out_dir: str | None, reference: bool) -> Observed:
    """One case (or its fault-free reference), in this process."""
    sc = scenario_of(c, with_faults=not reference)
    log = None
    if out_dir is not None and not reference:
        log = str(Path(out_dir) / f"{c.name}.mcap")
    t0 = time.perf_counter()
    if c.mode == "realtime":
        from hil.studies.rtcase import run_realtime_case
        assert out_dir is not None
        work = Path(out_dir) / (c.name + ("-fault-free" if reference else ""))
        obs = run_realtime_case(c, sc, work, log, Observed)
    elif c.bus == "none":
        obs = _run_inprocess(c, sc, log)
    else:
        obs = _run_virtual(c, sc, log)
    obs.reference = reference
    obs.wall_s = time.perf_counter() - t0
    return obs


def _recorder(sc: Any, c: CaseSpec, controller: Any, model: Any, log: str | None, source: str) -> Any:
    from controller.model_file import model_to_dict
    from logs.recorder import Recorder, theta_widths

    if log is None:
        return None
    n_f, n_g = theta_widths(controller, float(sc.cases[c.case].x0[0]))
    return Recorder(log, config_doc=sc.raw, model_doc=model_to_dict(model),
                    controller_kind=sc.controller.kind, n_theta_f=n_f, n_theta_g=n_g, source=source,
                    case_index=c.case, case_name=f"{c.name}", x0=sc.cases[c.case].x0,
                    period_s=sc.period_s, on_full="block")


def _events(rec: Any, source: str) -> Callable[[str, str, int], None] | None:
    if rec is None:
        return None

    def on_event(kind: str, message: str, k: int) -> None:
        rec.event(kind, message, cycle=k, source=source, timestamp_ns=time.monotonic_ns())

    return on_event


def _run_inprocess(c: CaseSpec, sc: Any, log: str | None) -> Observed:
    from controller.model_file import load_model
    from hil.config import make_controller
    from hil.lockstep import run_case

    model = load_model(sc.controller.model)
    controller = make_controller(sc, model)
    rec = _recorder(sc, c, controller, model, log, "campaign")
    try:
        r = run_case(sc, sc.cases[c.case], controller, sink=None if rec is None else rec.cycle,
                     on_event=_events(rec, "plant"), seed=c.seed)
    finally:
        if rec is not None:
            rec.close()
    affected: list[dict[str, Any]] = []
    return Observed(c.name, False, 0.0, True, f"completed {len(r.t_s)} samples", len(r.t_s),
                    r.x[:, 0].copy(), r.error, np.array([d.u_n for d in r.diagnostics]), r.u,
                    sc.period_s, affected=affected, log=log or "")


def _run_virtual(c: CaseSpec, sc: Any, log: str | None) -> Observed:
    """Lockstep over python-can's virtual bus, any actuator kind (hil.virtual_pair): the
    emulator node in a thread, the controller node here, the bus faults on the plant's side."""
    from controller.model_file import load_model
    from hil.config import make_controller
    from hil.virtual_pair import PairParams, run_virtual_pair

    model = load_model(sc.controller.model)
    controller = make_controller(sc, model)
    n = sc.steps
    rec = _recorder(sc, c, controller, model, log, "campaign")
    ms = 1_000_000
    params = PairParams(n, round((c.watchdog_ms or LOCKSTEP_TIMEOUT_MS) * ms),
                        round((c.sensor_timeout_ms or LOCKSTEP_TIMEOUT_MS) * ms),
                        round((c.resend_ms or 50) * ms), c.seed)
    try:
        crun, plant = run_virtual_pair(sc, c.case, controller, params,
                                       sink=None if rec is None else rec.cycle,
                                       frames=None if rec is None else rec.frame,
                                       on_bus_event=_events(rec, "bus"), on_plant_event=_events(rec, "plant"))
    finally:
        if rec is not None:
            rec.close()
    cnode = crun.node
    assert cnode is not None
    t = plant.t_s
    yd = np.array([sc.reference.derivatives(float(tk), 0)[0] for tk in t]) if len(t) else np.zeros(0)
    return Observed(
        c.name, False, 0.0, plant.samples >= n and len(crun.u) >= n, f"plant: {plant.reason}; "
        f"controller: {crun.reason}", plant.samples, plant.x1, plant.x1 - yd,
        np.asarray(crun.u, dtype=float), plant.u, sc.period_s,
        plant_state=plant.state, plant_fault=plant.fault,
        controller_state=cnode.state.name, controller_fault=cnode.fault.name,
        watchdog_trips=plant.watchdog_trips, latched_at_sample=plant.latched_at_sample,
        rejected_plant=plant.rejected, rejected_controller=dict(cnode.rejects),
        clamped=plant.clamped + sum(cnode.clamped.values()),
        invalid_samples=plant.invalid_samples, affected=plant.affected, log=log or "")


# ------------------------------------------------------------------------------- checks

@dataclass(frozen=True)
class Check:
    name: str
    expected: str
    observed: str
    passed: bool


def _affected_total(obs: Observed) -> int:
    return sum(int(a["affected"]) for a in obs.affected)


def evaluate(c: CaseSpec, obs: Observed, ref: Observed | None) -> list[Check]:
    """Every expectation of case c against what was observed (and the fault-free reference)."""
    out: list[Check] = []
    ex = c.expect
    bits = lambda a: np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)  # noqa: E731
    for k, v in ex.items():
        if k == "completed":
            out.append(Check(k, str(v), f"{obs.completed} ({obs.reason})", obs.completed == v))
        elif k in ("plant_fault", "controller_fault", "plant_state", "controller_state"):
            got = getattr(obs, k)
            out.append(Check(k, v, got, got == v))
        elif k == "bit_identical":
            assert ref is not None
            n = min(len(obs.u_cmd), len(ref.u_cmd))
            same = len(obs.u_cmd) == len(ref.u_cmd) and bool(np.array_equal(bits(obs.u_cmd), bits(ref.u_cmd)))
            diff = np.nonzero(bits(obs.u_cmd[:n]) != bits(ref.u_cmd[:n]))[0]
            first = f", first difference at cycle {int(diff[0])}" if len(diff) else ""
            out.append(Check(k, str(v), f"{same} ({len(obs.u_cmd)} vs {len(ref.u_cmd)} commands{first})",
                             same == v))
        elif k in ("ise_ratio_max", "ise_ratio_min"):
            assert ref is not None
            ratio = obs.ise / ref.ise if ref.ise > 0 else math.inf
            ok = ratio <= v if k == "ise_ratio_max" else ratio >= v
            sign = "<=" if k == "ise_ratio_max" else ">="
            out.append(Check(k, f"{sign} {v:g}", f"{ratio:.4g} (ISE {obs.ise:.4g} vs fault-free "
                             f"{ref.ise:.4g})", ok))
        elif k == "final_abs_angle_max_rad":
            got = abs(float(obs.x1[-1])) if len(obs.x1) else math.nan
            out.append(Check(k, f"<= {v:g} rad", f"{got:.3g} rad", got <= v))
        elif k == "max_abs_angle_min_rad":
            got = float(np.max(np.abs(obs.x1))) if len(obs.x1) else math.nan
            out.append(Check(k, f">= {v:g} rad", f"{got:.3g} rad", got >= v))
        elif k in ("rejected_plant", "rejected_controller"):
            got_all = getattr(obs, k)
            for kind, n in v.items():
                want = _affected_total(obs) if n == "affected" else int(n)
                got = int(got_all.get(kind, 0))
                label = f"{want} (= frames affected)" if n == "affected" else str(want)
                out.append(Check(f"{k}.{kind}", label, f"{got} (all: {got_all or 'none'})", got == want))
        elif k == "watchdog_trips":
            out.append(Check(k, str(v), str(obs.watchdog_trips), obs.watchdog_trips == v))
        elif k == "force_zero_after_ms":
            if obs.latched_at_sample is None:
                out.append(Check(k, f"0 N from {v:g} ms after the latch", "no fault latched", False))
            else:
                first = obs.latched_at_sample + math.ceil(v * 1e-3 / obs.period_s)
                tail = obs.u_applied[first:]
                nz = np.nonzero(tail != 0.0)[0]
                ok = len(tail) > 0 and not len(nz)
                seen = (f"0 N over samples {first}..{len(obs.u_applied) - 1}" if ok else
                        f"{abs(float(tail[nz[0]])):.3g} N at sample {first + int(nz[0])}" if len(nz)
                        else "run ended before")
                out.append(Check(k, f"0 N from sample {first} (latched at {obs.latched_at_sample} "
                                 f"+ {v:g} ms)", seen, ok))
        elif k == "values_clamped":
            out.append(Check(k, str(v), str(obs.clamped), obs.clamped == v))
        elif k == "invalid_samples":
            out.append(Check(k, str(v), str(obs.invalid_samples), obs.invalid_samples == v))
        elif k in REALTIME_ONLY:
            out.append(_realtime_check(k, v, obs.realtime))
    return out


def _realtime_check(k: str, v: Any, rt: Any) -> Check:
    """One real-time expectation against the case's RtEvidence."""
    if k in ("plant_fault_within_ms", "controller_stop_within_ms"):
        lo, hi = _ms_range(v, k)
        got = rt.plant_fault_ms if k == "plant_fault_within_ms" else rt.controller_stop_ms
        want = f"{lo:g}..{hi:g} ms after the fault (at {rt.fault_start_ms} ms)"
        if rt.fault_start_ms is None:
            return Check(k, want, "no fault started (no COMMAND seen, or nothing applied)", False)
        if got is None:
            return Check(k, want, "never", False)
        return Check(k, want, f"{got:.1f} ms", lo <= got <= hi)
    if k == "angle_at_fault_max_rad":
        got = rt.angle_at_fault_rad
        return Check(k, f"<= {v:g} rad", "no sample before the fault" if got is None else f"{got:.3g} rad",
                     got is not None and got <= v)
    if k in ("plant_exit_code", "controller_exit_code"):
        got = rt.exit_codes.get("plant" if k == "plant_exit_code" else "controller")
        return Check(k, str(v), str(got), got == v)
    if k == "no_crash":
        return Check(k, str(v), "; ".join(rt.crashes) or "no crash", (not rt.crashes) == v)
    return Check(k, str(v), f"{rt.log_readable} ({rt.log_detail})", rt.log_readable == v)


@dataclass
class CaseResult:
    spec: CaseSpec
    observed: Observed
    reference: Observed | None
    checks: list[Check]
    error: str = ""

    @property
    def passed(self) -> bool:
        return not self.error and all(ch.passed for ch in self.checks)

    @property
    def inconclusive(self) -> bool:
        """A real-time case that failed while the campaign's stall probe measured a stall of the
        machine at least as long as the case's shortest timeout: such a stall trips the supervision by itself, so the
        run shows nothing about the fault (not a pass either; the campaign exits 1)."""
        rt = self.observed.realtime
        return (not self.passed and rt is not None and rt.stall_ms is not None
                and rt.stall_ms >= rt.stall_limit_ms)

    @property
    def status(self) -> str:
        return "PASS" if self.passed else "INCONCLUSIVE" if self.inconclusive else "FAIL"


def _work(task: tuple[CaseSpec, str | None, bool]) -> Observed:
    return run_one(*task)


def preflight(campaign: Campaign) -> None:
    """What a real-time case needs of this machine, checked before anything runs: its CAN
    interface exists, and a bus_down fault may set it down (hil.faults.process)."""
    from hil.faults.process import check_bus_down_allowed

    for i, c in enumerate(campaign.cases):
        if c.mode != "realtime":
            continue
        channel = c.bus.partition(":")[2]
        if not os.path.exists(f"/sys/class/net/{channel}"):
            raise ConfigError(f"case {c.name}: bus {c.bus}: no interface {channel} here; real-time "
                              "cases run where it exists (e.g. inside hil/guest/vcan-guest)")
        for j, f in enumerate(c.faults):
            if f.kind is FaultKind.BUS_DOWN:
                check_bus_down_allowed(channel, f"case[{i}].fault[{j}]")


def run_campaign(campaign: Campaign, out_dir: str | Path, *, jobs: int = 2,
                 progress: Callable[[str], None] | None = None) -> tuple[list[CaseResult], float]:
    """Run every case and the fault-free references (a pool of ``jobs`` processes);
    -> (results in file order, wall seconds)."""
    preflight(campaign)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    refs: dict[tuple[Any, ...], CaseSpec] = {}
    for c in campaign.cases:          # a fault-free run only where an expectation compares with it
        if NEEDS_REFERENCE & set(c.expect):
            refs.setdefault(c.reference_key(), c)
    tasks: list[tuple[CaseSpec, str | None, bool]] = [(c, str(out), False) for c in campaign.cases]
    tasks += [(c, str(out), True) for c in refs.values()]
    # real-time cases one at a time, in this process, after the pool: they share the bus and
    # the CPUs, and their timing is what they test
    serial = [t for t in tasks if t[0].mode == "realtime"]
    tasks = [t for t in tasks if t[0].mode != "realtime"]
    t0 = time.perf_counter()
    done: dict[tuple[str, bool], Observed | BaseException] = {}
    if jobs <= 1:
        serial = tasks + serial
    elif tasks:
        methods = multiprocessing.get_all_start_methods()
        ctx = multiprocessing.get_context("fork" if "fork" in methods else None)
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            futures = {pool.submit(_work, t): t for t in tasks}
            for fut in as_completed(futures):
                t = futures[fut]
                try:
                    done[(t[0].name, t[2])] = fut.result()
                except Exception as exc:
                    done[(t[0].name, t[2])] = exc
                if progress:
                    progress(t[0].name + (" (fault-free)" if t[2] else ""))
    for t in serial:
        try:
            done[(t[0].name, t[2])] = _work(t)
        except Exception as exc:   # one broken case is a failed case, not a lost campaign
            done[(t[0].name, t[2])] = exc
        if progress:
            progress(t[0].name + (" (fault-free)" if t[2] else ""))
    wall = time.perf_counter() - t0
    results = []
    for c in campaign.cases:
        obs = done[(c.name, False)]
        key = c.reference_key()
        ref = done[(refs[key].name, True)] if key in refs else None
        if isinstance(obs, BaseException) or isinstance(ref, BaseException):
            bad = obs if isinstance(obs, BaseException) else ref
            dummy = Observed(c.name, False, 0.0, False, "error", 0, np.zeros(0), np.zeros(0),
                             np.zeros(0), np.zeros(0), 1e-3)
            results.append(CaseResult(c, dummy, None, [], f"{type(bad).__name__}: {bad}"))
            continue
        results.append(CaseResult(c, obs, ref, evaluate(c, obs, ref)))
    return results, wall


# ------------------------------------------------------------------------------- report

def results_doc(campaign: Campaign, results: list[CaseResult], wall_s: float) -> dict[str, Any]:
    cases = []
    for r in results:
        o = r.observed
        cases.append({
            "name": r.spec.name, "description": r.spec.description, "passed": r.passed,
            "status": r.status,
            "error": r.error, "scenario": r.spec.scenario, "case": r.spec.case,
            "mode": r.spec.mode, "bus": r.spec.bus, "actuator": r.spec.actuator,
            "duration_s": r.spec.duration_s, "faults": [f.describe() for f in r.spec.faults],
            "checks": [asdict(ch) for ch in r.checks],
            "evidence": {
                "reason": o.reason, "samples": o.samples, "ise": o.ise if o.samples else None,
                "ise_fault_free": r.reference.ise if r.reference is not None else None,
                "max_abs_angle_rad": float(np.max(np.abs(o.x1))) if len(o.x1) else None,
                "max_abs_u_n": float(np.max(np.abs(o.u_applied))) if len(o.u_applied) else None,
                "plant": {"state": o.plant_state, "fault": o.plant_fault,
                          "watchdog_trips": o.watchdog_trips, "latched_at_sample": o.latched_at_sample,
                          "rejected": o.rejected_plant},
                "controller": {"state": o.controller_state, "fault": o.controller_fault,
                               "rejected": o.rejected_controller},
                "values_clamped": o.clamped, "invalid_samples": o.invalid_samples,
                "frames_affected": o.affected, "wall_s": round(o.wall_s, 3),
                "realtime": None if o.realtime is None else asdict(o.realtime),
                "fault_free_wall_s": round(r.reference.wall_s, 3) if r.reference is not None else None,
                "log": o.log,
            },
        })
    return {"campaign": campaign.name, "description": campaign.description, "file": campaign.path,
            "seed": campaign.seed, "wall_s": round(wall_s, 3),
            "passed": sum(r.passed for r in results), "failed": sum(not r.passed for r in results),
            "inconclusive": sum(r.inconclusive for r in results),
            "cases": cases}


def report_md(doc: dict[str, Any]) -> str:
    lines = [f"# Fault campaign `{doc['campaign']}`", "", doc["description"], "",
             f"{doc['passed']} passed, {doc['failed']} failed"
             + (f" ({doc['inconclusive']} inconclusive: a stall of the machine)" if doc.get("inconclusive") else "")
             + f", {len(doc['cases'])} cases in "
             f"{doc['wall_s']:.1f} s (seed {doc['seed']}; file `{doc['file']}`).", "",
             "| case | mode / bus / actuator | faults | result | evidence |", "| --- | --- | --- | --- | --- |"]
    for c in doc["cases"]:
        ev = c["evidence"]
        res = {"PASS": "PASS", "FAIL": "**FAIL**"}.get(c.get("status", ""), f"**{c.get('status')}**")
        ise = ("-" if ev["ise"] is None or not ev["ise_fault_free"] else
               f"ISE ratio {ev['ise'] / ev['ise_fault_free']:.3g}")
        evid = (f"{ise}; plant {ev['plant']['fault']}, controller {ev['controller']['fault']}; "
                f"max \\|x1\\| {ev['max_abs_angle_rad'] or 0:.3g} rad")
        lines.append(f"| {c['name']} | {c['mode']} / {c['bus']} / {c['actuator']} | {'; '.join(c['faults'])} | "
                     f"{res} | {evid} |")
    lines.append("")
    for c in doc["cases"]:
        lines += [f"## {c['name']}: {c.get('status') or ('PASS' if c['passed'] else 'FAIL')}", ""]
        if c["description"]:
            lines += [c["description"], ""]
        if c["error"]:
            lines += [f"Error: `{c['error']}`", ""]
        lines += ["| check | expected | observed | |", "| --- | --- | --- | --- |"]
        for ch in c["checks"]:
            obs = str(ch["observed"]).replace("|", "\\|")
            lines.append(f"| {ch['name']} | {ch['expected']} | {obs} | {'ok' if ch['passed'] else 'VIOLATED'} |")
        ev = c["evidence"]
        lines += ["", f"- run: {ev['reason']}; {ev['samples']} samples, wall {ev['wall_s']} s "
                  f"(fault-free {ev['fault_free_wall_s']} s)",
                  f"- plant: {ev['plant']}", f"- controller: {ev['controller']}",
                  f"- frames affected: {ev['frames_affected'] or 'none'}; values clamped "
                  f"{ev['values_clamped']}; invalid samples {ev['invalid_samples']}",
                  f"- log: `{ev['log']}`"]
        rt = ev.get("realtime")
        if rt:
            lines += [f"- the machine's worst stall (the campaign's probe): {rt['stall_ms']} ms (the "
                      f"case's shortest timeout: {rt['stall_limit_ms']:g} ms); each node's worst wake "
                      f"lateness: {rt['node_lateness_ms']} ms",
                      f"- processes: exit {rt['exit_codes']}, killed {rt['killed'] or 'none'}, "
                      f"crashes {rt['crashes'] or 'none'}; log readable {rt['log_readable']} "
                      f"({rt['log_detail']})",
                      f"- bus monitor: {rt['monitor']}", "- timeline (ms after the first COMMAND):"]
            lines += [f"  - {t}: {what}" for t, what in rt["timeline"]]
        lines.append("")
    return "\n".join(lines)


def write_report(out_dir: str | Path, doc: dict[str, Any]) -> tuple[Path, Path]:
    import json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / "report.md", out / "results.json"
    md.write_text(report_md(doc))
    js.write_text(json.dumps(doc, indent=2, default=str) + "\n")
    return md, js
