"""Fit the shipped model 'paper-structure': the paper's Table 1-2 structure, parameters from plant data.

The structure (dilations and wavelets per rule) is fixed to the paper's Tables 1-2; every
number (membership centres, widths, shapes, translations, weights) is fitted by nonlinear
least squares to f and g sampled from the nominal pendulum over the operating region.
The off-line pipeline (lattice + OLS + EKF/RLS, offline_training.pipeline) chooses the
structure too and needs no f and g, only excitation logs; the shipped model is meant to come
from it:

    hil excite --log runs/excite.mcap
    hil train runs/excite-*.mcap -o controller/models/default.json --plot runs/default.png

This module is the earlier stand-in, kept for comparison (the paper's fixed structure):

    python -m offline_training.default_model [-o controller/models/paper-structure.json]
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import scipy.optimize

from controller.fwn import FWN, SHAPE_MAX, Layout, Rule
from controller.model_file import Model, save_model
from offline_training.pipeline import REGION
from plant_emulator.pendulum import PendulumParams, f_g

TABLE_1_F = ((-1, 1), (-2, 1), (1, 2), (0, 1), (2, 3))   # (dilation, wavelets) per rule
TABLE_2_G = ((-1, 1), (-2, 1), (0, 1), (-3, 1), (1, 1))
SEED = 20260101
INPUT_SCALE = tuple(max(abs(lo), abs(hi)) for lo, hi in REGION)  # region -> [-1, 1]^2


def sample(params: PendulumParams, n_per_axis: int = 25) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A grid over REGION and the true f, g there."""
    axes = [np.linspace(lo, hi, n_per_axis) for lo, hi in REGION]
    X = np.array(np.meshgrid(*axes, indexing="ij")).reshape(2, -1).T
    fg = np.array([f_g(x1, x2, 0.0, params) for x1, x2 in X])
    return X, fg[:, 0], fg[:, 1]


def _unpack(v: np.ndarray, structure: tuple[tuple[int, int], ...]) -> FWN:
    rules, i = [], 0
    for dilation, count in structure:
        center, width, shape = v[i:i + 2], np.exp(v[i + 2:i + 4]), v[i + 4:i + 6]
        i += 6
        trans = v[i:i + 2 * count].reshape(count, 2)
        i += 2 * count
        weights = v[i:i + count]
        i += count
        rules.append(Rule(dilation, tuple(center), tuple(width), tuple(shape),
                          tuple(map(tuple, trans)), tuple(weights), 1.0))
    return FWN(tuple(rules), INPUT_SCALE)


def _start(X: np.ndarray, y: np.ndarray, structure: tuple[tuple[int, int], ...],
           rng: np.random.Generator, jitter: float) -> tuple[list[float], list[float], list[float]]:
    """Rules spread along x1 (their local models hold the local level of y), then jittered."""
    span = np.array([2.0, 2.0])  # the region in normalised units
    X = X / np.array(INPUT_SCALE)
    centres = np.linspace(-1.0, 1.0, len(structure) + 2)[1:-1]
    order = np.argsort([d for d, _ in structure])  # coarse rules in the middle, fine ones outside
    v0: list[float] = []
    lo: list[float] = []
    hi: list[float] = []
    for slot, (dilation, count) in zip(np.argsort(order), structure):
        c = np.array([centres[slot], 0.0]) + jitter * rng.normal(0, 0.1, 2) * span
        width = np.array([span[0] / len(structure), span[1]]) * np.exp(jitter * rng.normal(0, 0.3, 2))
        near = np.argmin(np.sum(((X - c) / span) ** 2, axis=1))
        v0 += list(c) + list(np.log(width)) + [2.0, 2.0]
        lo += [-np.inf, -np.inf] + list(np.log(span * 1e-2)) + [0.5, 0.5]
        hi += [np.inf, np.inf] + list(np.log(span * 10)) + [SHAPE_MAX, SHAPE_MAX]
        s = 2.0 ** dilation
        offsets = np.linspace(-0.5, 0.5, count) if count > 1 else np.zeros(1)
        for o in offsets:
            v0 += [s * c[0] + o + jitter * rng.normal(0, 0.2), s * c[1] + jitter * rng.normal(0, 0.2)]
        v0 += [float(y[near]) / (count * s)] * count
        lo += [-np.inf] * 3 * count
        hi += [np.inf] * 3 * count
    return v0, lo, hi


def fit(X: np.ndarray, y: np.ndarray, structure: tuple[tuple[int, int], ...],
        rng: np.random.Generator, starts: int = 2, bar: Any = None, name: str = "",
        max_nfev: int = 1000) -> tuple[FWN, float]:
    """Best of several starts (the first unjittered) of bounded least squares; the net and its RMS.
    bar: a tqdm bar advanced once per start, its status the evaluations and RMS so far."""
    best: tuple[float, np.ndarray] | None = None
    for i in range(starts):
        v0, lo, hi = _start(X, y, structure, rng, jitter=0.0 if i == 0 else 1.0)
        calls = [0]

        def residual(v: np.ndarray) -> np.ndarray:
            r = Layout.of(_unpack(v, structure)).basis_batch(X).sum(axis=1) - y
            calls[0] += 1
            if bar is not None and (calls[0] == 1 or not calls[0] % 25):
                bar.set_postfix_str(f"{name} start {i + 1}/{starts}: {calls[0]} evaluations, "
                                    f"rms {float(np.sqrt(np.mean(r ** 2))):.3g}")
            return r

        res = scipy.optimize.least_squares(residual, np.array(v0), bounds=(lo, hi), max_nfev=max_nfev,
                                           x_scale="jac")
        rms = float(np.sqrt(np.mean(res.fun ** 2)))
        if best is None or rms < best[0]:
            best = (rms, res.x)
        if bar is not None:
            bar.update(1)
    assert best is not None
    return _unpack(best[1], structure), best[0]


def build(params: PendulumParams = PendulumParams(), progress: bool | None = None) -> Model:
    """The model; progress: a tqdm bar on stderr (None: when stderr is a terminal)."""
    from tqdm import tqdm

    rng = np.random.default_rng(SEED)
    X, f, g = sample(params)
    with tqdm(total=4, desc="least-squares fits", unit="fit", disable=None if progress is None else not progress,
              dynamic_ncols=True) as bar:
        net_f, rms_f = fit(X, f, TABLE_1_F, rng, bar=bar, name="f")
        net_g, rms_g = fit(X, g, TABLE_2_G, rng, bar=bar, name="g")
    return Model(
        net_f, net_g,
        description="Default model for the nominal pendulum, structure of the paper's Tables 1-2.",
        provenance={
            "made_by": "python -m offline_training.default_model", "seed": SEED,
            "plant": {"g": params.g, "l": params.l, "mc": params.mc, "m": params.m},
            "region": {"x1_rad": list(REGION[0]), "x2_rad_s": list(REGION[1])},
            "grid_points": int(len(X)),
            "rms_f": rms_f, "range_f": float(np.ptp(f)), "rms_g": rms_g, "range_g": float(np.ptp(g)),
        })


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-o", "--output", type=Path,
                    default=Path(__file__).resolve().parent.parent / "controller" / "models" / "paper-structure.json")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    model = build(progress=False if args.quiet else True)
    save_model(model, args.output)
    pv = model.provenance
    print(f"wrote {args.output}: rms f {pv['rms_f']:.4g} (range {pv['range_f']:.4g}), "
          f"rms g {pv['rms_g']:.4g} (range {pv['range_g']:.4g})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
