"""Excite the plant for off-line training: PD baseline + chirp, multisine and PRBS on the command.

Runs a scenario (default: the shipped `excite`) with the "excite" controller kind (see
controller/excitation.py) in lockstep simulation, one run per case (its random initial
state), and records it:

  --log FILE.mcap   MCAP like any run (logs.recorder), one file per case: FILE.mcap for a
                    single case, FILE-00.mcap, FILE-01.mcap, ... for several
  --npz FILE.npz    the training dataset arrays directly (x, u, x2', split; offline_training.dataset)

Both hold what `hil train` needs; the command logged is exactly the force applied (u_n,
rounded to the COMMAND frame's resolution).  Amplitude, band and duration are settings:
  --set controller.excite.multisine_amplitude_n=200 --set controller.excite.band_hz=[0.1,8]
  --set duration_s=10
Over the CAN bus the same controller kind runs under any bus runner (controller.kind=excite).

Example:  hil excite --log runs/excite.mcap && hil train runs/excite-*.mcap -o model.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

HELP = "excite the plant (PD + chirp/multisine/PRBS) and log it for `hil train`"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from hil.config import scenario_names

    p.add_argument("scenario", metavar="SCENARIO", nargs="?", default="excite",
                   help=f"scenario to run with the excite controller (default: excite; shipped: "
                        f"{', '.join(scenario_names())}) or a TOML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set plant.m=0.2 --set duration_s=10 "
                        "--set controller.excite.prbs_amplitude_n=100 (repeatable)")
    p.add_argument("--log", metavar="FILE.mcap", type=Path,
                   help="record MCAP (one file per case: FILE-00.mcap, ... when there are several)")
    p.add_argument("--npz", metavar="FILE.npz", type=Path,
                   help="save the training dataset arrays directly (what hil train reads from the logs)")
    p.add_argument("--cases", type=int, metavar="N",
                   help="replace the scenario's cases by N random initial states (x1 in [-0.8, 0.8] rad, "
                        "x2 in [-8, 8] rad/s)")
    p.add_argument("--case-seed", type=int, default=0, metavar="S", help="seed of --cases (default 0)")
    p.add_argument("--quiet", action="store_true", help="print only the files written")


def case_log_path(path: Path, index: int, n_cases: int) -> Path:
    return path if n_cases == 1 else path.with_name(f"{path.stem}-{index:02d}{path.suffix or '.mcap'}")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from controller.excitation import random_initial_states
    from hil.config import apply_overrides, read_document, scenario_from_document
    from hil.errors import ConfigError
    from hil.lockstep import run_case
    from offline_training.dataset import (
        DataError,
        DatasetOptions,
        build_dataset,
        check_dataset,
        cycles_from_run,
        excitation_ratio,
    )

    if args.log is None and args.npz is None:
        raise ConfigError("say where to record: --log FILE.mcap and/or --npz FILE.npz")
    doc = apply_overrides(read_document(args.scenario), ["controller.kind='excite'", *args.overrides])
    if args.cases is not None:
        doc["cases"] = [{"name": f"r{i:02d}", "x0": list(x)}
                        for i, x in enumerate(random_initial_states(args.case_seed, args.cases))]
    scenario = scenario_from_document(doc)
    if scenario.controller.kind != "excite":
        raise ConfigError(f"hil excite runs controller.kind = 'excite', not {scenario.controller.kind!r}")
    plant_lim = scenario.plant.force_limit_n
    ctl_lim = scenario.controller.params.force_limit_n
    if plant_lim is not None and (ctl_lim is None or ctl_lim > plant_lim):
        raise ConfigError(f"plant.force_limit_n={plant_lim:g} would clip the command, so the log would not hold "
                          f"the applied force; set controller.force_limit_n <= {plant_lim:g}")
    from hil.config import make_controller
    from hil.lockstep import check_memory
    check_memory(scenario, scenario.steps * len(scenario.cases))   # excite keeps every case's run
    controller = make_controller(scenario)
    n = len(scenario.cases)
    runs = []
    written: list[Path] = []
    for i, case in enumerate(scenario.cases):
        t0 = time.perf_counter()
        if args.log is not None:
            from logs.recorder import Recorder
            path = case_log_path(args.log, i, n)
            with Recorder(path, config_doc=scenario.raw, model_doc={}, controller_kind="excite",
                          n_theta_f=0, n_theta_g=0, source="excite", case_index=i, case_name=case.name,
                          x0=case.x0, period_s=scenario.period_s, on_full="block") as rec:
                r = run_case(scenario, case, controller, sink=rec.cycle)
            written.append(path)
        else:
            r = run_case(scenario, case, controller)
        runs.append(r)
        if not args.quiet:
            print(f"  {case.name}: x0 [{case.x0[0]:+.3f}, {case.x0[1]:+.3f}], {scenario.steps} steps in "
                  f"{time.perf_counter() - t0:.2f} s; x1 [{r.x[:, 0].min():+.2f}, {r.x[:, 0].max():+.2f}] rad, "
                  f"x2 [{r.x[:, 1].min():+.1f}, {r.x[:, 1].max():+.1f}] rad/s, |u| <= {np.abs(r.u).max():.0f} N",
                  flush=True)
    X = np.concatenate([r.x for r in runs])
    U = np.concatenate([r.u for r in runs])
    if not args.quiet:
        from offline_training.pipeline import REGION
        edges = [np.linspace(lo, hi, 21) for lo, hi in REGION]
        H, _ = np.histogramdd(X, bins=edges)
        print(f"\n{n} case(s), {len(U)} samples; operating region {[list(r) for r in REGION]} covered "
              f"{100 * float((H > 0).mean()):.0f}% (20x20 cells); command not explained by the state: "
              f"{100 * excitation_ratio(X[::10], U[::10]):.0f}% of its variance")
    if args.npz is not None:
        data = build_dataset([(f"{scenario.name}:{r.case.name}", cycles_from_run(r)) for r in runs],
                             DatasetOptions(), plant=dict(scenario.raw.get("plant", {})), check=False)
        try:
            check_dataset(data)
        except DataError as e:
            print(f"warning: hil train will refuse this dataset: {e}")
        args.npz.parent.mkdir(parents=True, exist_ok=True)
        data.save_npz(args.npz)
        written.append(args.npz)
    for p in written:
        print(f"wrote {p}")
    return 0
