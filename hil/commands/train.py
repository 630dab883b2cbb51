"""Train the controller's model off-line from excitation logs (the paper's section 3.2).

From one or more logs of `hil excite` (MCAP, or .npz datasets from `hil excite --npz`):
samples (x, u, x2') -- the emulator's true state when logged, else a Savitzky-Golay
estimate from y -- split by time blocks; the Mexican-hat wavelet lattice pruned to the data;
forward OLS with the error reduction ratio over candidates Psi(x) (for f) and Psi(x) u (for g)
in one regression of x2' = f(x) + g(x) u; one fuzzy rule per selected dilation; EKF on the
nonlinear parameters and RLS on the weights.  Prints the structure (the paper's Tables 1-2
from data), the convergence and the validation RMS of f_hat and g_hat; writes the model file
that `hil sim --model`, `hil control --model` and `hil demo --model` load, and a PNG of
f_hat vs f and g_hat vs g over the region when the logs say what the plant was.

Example:  hil excite --log runs/excite.mcap && hil train runs/excite-*.mcap -o model.json
Bad data (no excitation, NaN, too few samples, missing channels) exit with status 2.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "train f_hat, g_hat from excitation logs (lattice, OLS, EKF/RLS) and write a model file"


def _floats(text: str, n: int | None, what: str) -> tuple[float, ...]:
    from hil.errors import ConfigError
    try:
        vals = tuple(float(v) for v in text.replace(";", ",").split(","))
    except ValueError:
        raise ConfigError(f"{what} must be comma-separated numbers, got {text!r}") from None
    if n is not None and len(vals) != n:
        raise ConfigError(f"{what} needs {n} numbers, got {len(vals)} ({text!r})")
    return vals


def _dilations(text: str) -> tuple[int, ...]:
    from hil.errors import ConfigError
    try:
        if ".." in text:
            lo, hi = (int(v) for v in text.split(".."))
            return tuple(range(lo, hi + 1))
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"--dilations must be LO..HI or a comma list of integers, got {text!r}") from None


def _check_outputs(args: argparse.Namespace) -> None:
    """Refuse, before the training, a model or plot path that cannot be written."""
    from hil.commands._paths import output_file
    output_file(args.output, "-o")
    if not args.no_plot:
        output_file(args.plot or args.output.with_suffix(".png"), "--plot")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", metavar="LOG", nargs="+", help="MCAP logs of `hil excite` (or .npz datasets)")
    p.add_argument("-o", "--output", metavar="MODEL.json", type=Path, required=True, help="model file to write")
    p.add_argument("--plot", metavar="FILE.png", type=Path,
                   help="f_hat vs f, g_hat vs g over the region (default: MODEL.png; needs the true plant)")
    p.add_argument("--no-plot", action="store_true", help="do not write the plot")
    d = p.add_argument_group("dataset")
    d.add_argument("--recover", action="store_true",
                   help="read logs that were not finalised (killed run) or are damaged, up to what is intact")
    d.add_argument("--method", choices=("auto", "truth", "savgol"), default="auto",
                   help="state and x2' from the emulator's truth, or Savitzky-Golay from y (default auto: "
                        "truth where the log has it)")
    d.add_argument("--decimate", type=int, default=3, metavar="K", help="keep every K-th sample (default 3)")
    d.add_argument("--savgol-window-s", type=float, default=0.041, metavar="S",
                   help="Savitzky-Golay window (default 0.041 s)")
    d.add_argument("--block-s", type=float, default=1.0, metavar="S", help="time block of the split (default 1 s)")
    d.add_argument("--validation-every", type=int, default=5, metavar="K",
                   help="every K-th block is validation (default 5: 20%%)")
    s = p.add_argument_group("lattice and OLS")
    s.add_argument("--dilations", default="-5..4", help="dilations M, LO..HI or a list (default -5..4, the paper's)")
    s.add_argument("--support", type=float, default=5.0,
                   help="prune: keep wavelets whose support |2^M x - t| <= S holds data (default 5, Zhang 1997)")
    s.add_argument("--core", type=float, default=2.0,
                   help="prune: ... and whose core |2^M x - t| <= C holds data (default 2; 0 = off)")
    s.add_argument("--min-samples", type=float, default=30.0,
                   help="prune: ... and that rest on >= this many effective samples (default 30; 0 = off)")
    s.add_argument("--input-scale", metavar="S1,S2", help="normalisation of x1, x2 (default: from the data)")
    s.add_argument("--max-terms", type=int, default=40, help="OLS: at most this many terms (default 40)")
    s.add_argument("--err-tol", type=float, default=1e-5,
                   help="OLS: stop when 1 - sum ERR <= this (default 1e-5; 0 = off)")
    s.add_argument("--min-err", type=float, default=None, help="OLS: stop when the best ERR is below this")
    s.add_argument("--criterion", choices=("none", "aic", "bic"), default="bic",
                   help="OLS: information criterion that also stops it (default bic)")
    r = p.add_argument_group("refinement")
    r.add_argument("--epochs", type=int, default=30, help="EKF/RLS epochs at most (default 30; 0 = OLS only)")
    r.add_argument("--seed", type=int, default=0, help="seed of the EKF's sample order")
    from hil.commands import add_executor_arguments
    add_executor_arguments(p.add_argument_group("reading the logs"), "the logs are read (one task per log)")
    o = p.add_argument_group("report")
    o.add_argument("--region", metavar="X1LO,X1HI,X2LO,X2HI", default="-1,1,-10,10",
                   help="operating region for the report and the g_hat > 0 check (default -1,1,-10,10)")
    o.add_argument("--json", action="store_true", help="print the metrics as one JSON object at the end")
    o.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from controller.model_file import save_model
    from hil.errors import ConfigError
    from offline_training.dataset import DatasetOptions, dataset_from_logs
    from offline_training.ols import StopRule
    from offline_training.pipeline import TrainConfig, plot, report, train
    from offline_training.refine import RefineOptions

    reg = _floats(args.region, 4, "--region")
    try:
        cfg = TrainConfig(
            dilations=_dilations(args.dilations), support=args.support, core=args.core or None,
            min_samples=args.min_samples,
            input_scale=_floats(args.input_scale, 2, "--input-scale") if args.input_scale else None,
            stop=StopRule(max_terms=args.max_terms, err_tol=args.err_tol or None, min_err=args.min_err,
                          criterion=args.criterion),
            refine=RefineOptions(max_epochs=args.epochs, seed=args.seed),
            region=((reg[0], reg[1]), (reg[2], reg[3])))
        opts = DatasetOptions(method=args.method, decimate=args.decimate, savgol_window_s=args.savgol_window_s,
                              block_s=args.block_s, validation_every=args.validation_every)
    except (ValueError, TypeError) as e:
        raise ConfigError(str(e)) from None
    _check_outputs(args)
    from hil.commands import executor_from_args
    from hil.studies.executors import map_ordered
    executor = executor_from_args(args, len(args.logs))
    try:
        data = dataset_from_logs(args.logs, opts, recover=args.recover,
                                 map_fn=lambda fn, items: map_ordered(executor, fn, items))
    finally:
        executor.close()
    if not args.json:
        print(f"read {len(args.logs)} log(s) ({executor.name}, {executor.workers} worker(s)): "
              f"{len(data)} samples", flush=True)
    progress = False if args.no_progress else None
    result = train(data, cfg, progress=progress,
                   provenance={"made_by": "hil train", "logs": [str(p) for p in args.logs],
                               "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
                                           if not k.startswith("_") and k not in ("logs", "json")}})
    args.output.parent.mkdir(parents=True, exist_ok=True)
    save_model(result.model, args.output)
    print(report(result))
    print(f"\nwrote {args.output}")
    if not args.no_plot:
        png = args.plot or args.output.with_suffix(".png")
        if plot(result, data, str(png)):
            print(f"wrote {png}")
        elif args.plot:
            print(f"no plot: the logs do not say what the plant was (no truth to compare with)")
    if args.json:
        print(json.dumps({"model": str(args.output), "metrics": result.metrics,
                          "structure": {k: result.structure(k) for k in ("f", "g")},
                          "ols_terms": len(result.ols.selected), "timings_s": result.timings_s}))
    return 0
