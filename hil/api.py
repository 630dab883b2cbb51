"""The bench as a Python library: everything a notebook needs, from one module.

    import hil.api as hil

    run = hil.simulate("part-a", case=0)            # lockstep, bit-identical to `hil sim`
    run.t_s, run.x, run.y, run.u, run.yd, run.metrics
    cols = hil.columns(run)                         # the same arrays a log gives: hil.read_cycles(path)
    table = hil.to_table(cols)                      # a pyarrow.Table (table.to_pandas() with pandas)

This module only gathers the library's own functions (it adds `simulate`, `columns` and
`to_table`); docs/api.md shows each in use, and the test suite runs those examples.

Stepping a controller by hand: a controller is pure, ``state, u, diag = ctl.step(state, y, t)``,
starting from ``ctl.initial_state(y0_rad)`` (the observer starts at the first measured angle).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from controller.afnc import AFNC, AFNCParams
from controller.afwnc import AFWNC, AFWNCParams
from controller.hafc import HAFC, HAFCParams
from controller.model_file import Model, load_model, save_model, shipped_models
from controller.protocol import Controller, Diagnostics, Status
from controller.reference import Reference, Term
from hil.config import Case, Scenario, load_scenario, make_controller, scenario_names
from hil.cycle import NO_TIMING, CycleRecord
from hil.errors import ConfigError, HilError
from hil.lockstep import CaseRun, run_case
from hil.metrics import CaseMetrics, case_metrics
from logs.reader import read_cycles, read_events, read_frames, read_run_info
from offline_training.dataset import Dataset, DatasetOptions, dataset_from_cycles, dataset_from_logs
from offline_training.pipeline import TrainConfig, TrainResult, train
from offline_training.refine import RefineOptions
from plant_emulator.emulation import Emulation
from plant_emulator.pendulum import PendulumParams, dynamics, rk4_advance
from plant_emulator.sensor import SensorParams

__all__ = [
    # controllers
    "AFWNC", "AFWNCParams", "HAFC", "HAFCParams", "AFNC", "AFNCParams", "Controller", "Diagnostics", "Status",
    "Reference", "Term", "Model", "load_model", "save_model", "shipped_models",
    # the plant
    "PendulumParams", "SensorParams", "dynamics", "rk4_advance", "Emulation",
    # scenarios and lockstep runs
    "Scenario", "Case", "load_scenario", "scenario_names", "make_controller", "run_case", "CaseRun",
    "CaseMetrics", "case_metrics", "simulate",
    # logs and arrays
    "read_cycles", "read_frames", "read_events", "read_run_info", "columns", "to_table",
    # training
    "Dataset", "DatasetOptions", "dataset_from_cycles", "dataset_from_logs", "TrainConfig", "RefineOptions",
    "TrainResult", "train",
    # errors
    "HilError", "ConfigError",
]


def simulate(scenario: str | Scenario = "part-a", *, case: int = 0, overrides: Sequence[str] = (),
             model: str | Model | None = None, steps: int | None = None) -> CaseRun:
    """One case of a scenario in lockstep simulation, as `hil sim` runs it (same codec scaling,
    so the commands are bit-identical to `hil sim` and to lockstep over CAN).

    scenario: a shipped name (`scenario_names()`), a TOML path, or a Scenario; overrides: the
    `--set` items of the CLI ("plant.m=0.2", "duration_s=5"); model: a model file, a shipped
    model name ("paper-structure") or a Model (default: the scenario's); steps: cut the run.
    """
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario, list(overrides))
    if isinstance(scenario, Scenario) and overrides:
        raise ConfigError("overrides apply to a scenario name or file; a Scenario is already built")
    if not 0 <= case < len(sc.cases):
        raise ConfigError(f"case must be in 0..{len(sc.cases) - 1} for scenario {sc.name}, got {case}")
    m = load_model(model) if isinstance(model, str) else model
    return run_case(sc, sc.cases[case], make_controller(sc, m), steps=steps)


def columns(run: CaseRun) -> dict[str, np.ndarray]:
    """A lockstep run as the dict of arrays that `read_cycles` gives for a log of it (keys in
    logs/SCHEMA.md; no timing: a simulation has no clock)."""
    from logs.rerun_view import records_to_columns

    d = run.diagnostics
    n_f = max((len(x.theta_f) for x in d), default=0)
    n_g = max((len(x.theta_g) for x in d), default=0)
    recs = [CycleRecord(k, NO_TIMING, x, (float(run.x[k, 0]), float(run.x[k, 1]))) for k, x in enumerate(d)]
    return records_to_columns(recs, n_f, n_g)


def to_table(cols: dict[str, np.ndarray]) -> Any:
    """The arrays of `read_cycles` / `columns` as a pyarrow.Table, one column per scalar
    (theta_f (N, n_f) becomes theta_f[0] ... theta_f[n_f-1]); `.to_pandas()` needs pandas."""
    import pyarrow as pa

    out: dict[str, np.ndarray] = {}
    for k, v in cols.items():
        v = np.asarray(v)
        if v.ndim == 2:
            out.update({f"{k}[{i}]": v[:, i] for i in range(v.shape[1])})
        else:
            out[k] = v
    return pa.table(out)
