"""Scenario files (TOML) and --set overrides, turned into validated frozen dataclasses.

A scenario holds: name, description, duration_s, period_s, and tables [plant], [sensor],
[reference], [controller] (with kind, force_limit_n, model and one sub-table per
controller kind), [[cases]] with name and x0, and optional [[fault]] entries
(hil/faults/spec.py).  Every key is checked against the
dataclass it fills: an unknown key, a wrong type or a bad value is a ConfigError that
names the key, raised before anything moves.
"""

from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from controller.afnc import AFNC, AFNCParams
from controller.afwnc import AFWNC, AFWNCParams
from controller.excitation import ExcitationController, ExciteParams
from controller.hafc import HAFC, HAFCParams
from controller.model_file import Model, load_model
from controller.observer import ObserverDesign
from controller.protocol import Controller
from controller.reference import Reference
from controller.tables import convert, build
from hil.drives import ActuatorConfig, check_available, link_of
from hil.errors import ConfigError
from hil.faults.spec import FaultSpec, check_faults_fit, parse_faults
from plant_emulator.pendulum import PendulumParams
from plant_emulator.sensor import SensorParams

# controller kind -> (parameter class, controller class); baselines register theirs here
CONTROLLERS: dict[str, tuple[type, Any]] = {
    "afwnc": (AFWNCParams, AFWNC),
    "hafc": (HAFCParams, HAFC),      # baseline: hybrid adaptive fuzzy control (paper's ref. [18])
    "afnc": (AFNCParams, AFNC),      # baseline: adaptive fuzzy neural control, GFNN (paper's ref. [27])
    "excite": (ExciteParams, ExcitationController),  # PD + excitation for `hil excite` (no model)
}


@dataclass(frozen=True, slots=True)
class Case:
    name: str
    x0: tuple[float, ...]


@dataclass(frozen=True)
class ControllerConfig:
    kind: str
    params: Any            # the kind's parameter dataclass, period and force limit filled in
    model: str | None      # model file path; None = shipped default


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    duration_s: float
    period_s: float
    plant: PendulumParams
    sensor: SensorParams
    reference: Reference
    controller: ControllerConfig
    cases: tuple[Case, ...]
    raw: dict[str, Any]    # the merged document, for logs and replay
    actuator: ActuatorConfig = ActuatorConfig()
    faults: tuple[FaultSpec, ...] = ()   # [[fault]] entries, validated

    @property
    def steps(self) -> int:
        return round(self.duration_s / self.period_s)


TOP_KEYS = {"name", "description", "duration_s", "period_s", "plant", "sensor", "reference",
            "controller", "cases", "actuator", "fault"}


def parse_value(text: str) -> Any:
    """A --set value: any TOML value (number, bool, list, quoted string), else the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(doc: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """--set a.b.c=VALUE on a copy of doc."""
    doc = copy.deepcopy(doc)
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--set needs KEY=VALUE, got {item!r}")
        parts = key.split(".")
        if parts[0] not in TOP_KEYS:
            raise ConfigError(f"unknown key {key} (top-level keys: {', '.join(sorted(TOP_KEYS))})")
        node = doc
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {key}: {p} is not a table")
            node = nxt
        node[parts[-1]] = parse_value(text.strip())
    return doc


def scenario_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("hil").joinpath("scenarios").iterdir()
                  if p.name.endswith(".toml"))


def read_document(name_or_path: str) -> dict[str, Any]:
    """A shipped scenario by name, or a TOML file by path."""
    shipped = resources.files("hil").joinpath("scenarios", f"{name_or_path}.toml")
    try:
        if shipped.is_file():
            text, where = shipped.read_text(), f"scenario {name_or_path}"
        else:
            text, where = Path(name_or_path).read_text(), name_or_path
    except IsADirectoryError:
        raise ConfigError(f"scenario {name_or_path}: is a directory, not a TOML file") from None
    except OSError:
        raise ConfigError(f"no scenario named {name_or_path!r} (shipped: {', '.join(scenario_names())}) "
                          "and no such file") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{name_or_path}: not a scenario file (not UTF-8 text: byte {e.object[e.start]:#04x} "
                          f"at offset {e.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{where}: malformed TOML: {e}") from None


def scenario_from_document(doc: dict[str, Any]) -> Scenario:
    unknown = sorted(set(doc) - TOP_KEYS)
    if unknown:
        raise ConfigError(f"unknown key {unknown[0]} (top-level keys: {', '.join(sorted(TOP_KEYS))})")
    period_s = convert(doc.get("period_s", 1e-3), float, "period_s")
    duration_s = convert(doc.get("duration_s", 20.0), float, "duration_s")
    if not period_s > 0:
        raise ConfigError(f"period_s must be > 0, got {period_s!r}")
    if not duration_s >= period_s:
        raise ConfigError(f"duration_s must be >= period_s, got {duration_s!r}")
    plant = build(PendulumParams, doc.get("plant", {}), "plant")
    sensor = build(SensorParams, doc.get("sensor", {}), "sensor")
    reference = build(Reference, doc.get("reference", {}), "reference")
    actuator = build(ActuatorConfig, doc.get("actuator", {}), "actuator")
    check_available(actuator)

    ctl = dict(doc.get("controller", {}))
    kind = ctl.pop("kind", "afwnc")
    if kind not in CONTROLLERS:
        raise ConfigError(f"controller.kind must be one of {', '.join(CONTROLLERS)}, got {kind!r}")
    force_limit = convert(ctl.pop("force_limit_n", None), float | None, "controller.force_limit_n")
    model = convert(ctl.pop("model", None), str | None, "controller.model")
    tables = {k: ctl.pop(k) for k in list(ctl) if k in CONTROLLERS}
    if ctl:
        raise ConfigError(f"unknown key controller.{sorted(ctl)[0]} "
                          f"(known: kind, force_limit_n, model, {', '.join(CONTROLLERS)})")
    for other, table in tables.items():  # validate every table given, not just the chosen one
        build(CONTROLLERS[other][0], table, f"controller.{other}", period_s=period_s,
              force_limit_n=force_limit)
    params = build(CONTROLLERS[kind][0], tables.get(kind, {}), f"controller.{kind}",
                   period_s=period_s, force_limit_n=force_limit)

    cases_doc = doc.get("cases", [])
    if not isinstance(cases_doc, list) or not cases_doc:
        raise ConfigError("cases must be a non-empty list of [[cases]] tables")
    cases = tuple(build(Case, c, f"cases[{i}]") for i, c in enumerate(cases_doc))
    for i, c in enumerate(cases):
        if len(c.x0) != 2:
            raise ConfigError(f"cases[{i}].x0 must be [x1_rad, x2_rad_s], got {list(c.x0)}")
    faults = parse_faults(doc.get("fault"), "fault")
    check_faults_fit(faults, actuator.kind)
    return Scenario(
        name=convert(doc.get("name", "unnamed"), str, "name"),
        description=convert(doc.get("description", ""), str, "description"),
        duration_s=duration_s, period_s=period_s, plant=plant, sensor=sensor, reference=reference,
        controller=ControllerConfig(kind, params, model), cases=cases, raw=doc, actuator=actuator,
        faults=faults)


def load_scenario(name_or_path: str, overrides: list[str] | None = None) -> Scenario:
    return scenario_from_document(apply_overrides(read_document(name_or_path), overrides or []))


def make_controller(scenario: Scenario, model: Model | None = None,
                    design: ObserverDesign | None = None) -> Controller:
    """The scenario's controller, with model (default: the scenario's model file, else the shipped one)
    and, for the observer-based kinds, a given observer design (a log's; used when made for the
    same settings, see controller.observer.design_for)."""
    cfg = scenario.controller
    if model is None:
        model = load_model(cfg.model)
    if cfg.kind == "excite":   # its logged u_n is the force the actuator's link delivers
        return ExcitationController(model, cfg.params, scenario.reference,
                                    link_of(scenario.actuator, scenario.sensor).command)
    cls = CONTROLLERS[cfg.kind][1]
    if design is None:
        return cls(model, cfg.params, scenario.reference)
    return cls(model, cfg.params, scenario.reference, design=design)
