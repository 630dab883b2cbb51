"""The prior-knowledge levels of the factorial study (issue 14): one model file per level.

    exact     the shipped default model: `hil train` on excitation logs of the nominal plant with
              the emulator's true state and acceleration (RMS error f 0.03 rad/s^2, g 1e-4)
    logs      `hil train --method savgol` on excitation logs of the nominal plant, the state and
              x2' estimated from the measured angle only (sensor noise 1e-3 rad), as on a bench
    l0.3      `hil train` (true state) on excitation logs of an off-nominal plant: l = 0.3 m,
    l1.0      l = 1.0 m,
    m0.5      m = 0.5 kg; the study's plant is nominal, so these priors are wrong by design
    none      uninformative: f_hat = 0 (one flat rule, theta_f0 = 0, so theta_f adapts a constant)
              and a rough constant g_hat = 1.0 (the nominal g(0) is 1.46)

`python -m hil.studies.priors` writes them to controller/models/study/ (the study's runs name
them as `controller.model="study/LEVEL"`); the excitation logs go to runs/priors/ and are not kept.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from controller.fwn import FWN, Rule
from controller.model_file import Model, save_model

LEVELS = ("exact", "logs", "l0.3", "l1.0", "m0.5", "none")
OFF_NOMINAL = {"l0.3": ["plant.l=0.3"], "l1.0": ["plant.l=1.0"], "m0.5": ["plant.m=0.5"]}
LOGS_NOISE_RAD = 1e-3
FLAT_DILATION = -10          # 2^-10 x: psi is 1 within 2e-6 over the region, so the rule is a constant
G_ROUGH = 1.0


def model_name(level: str) -> str:
    """What `controller.model` takes for a level."""
    if level not in LEVELS:
        raise ValueError(f"prior level must be one of {', '.join(LEVELS)}, got {level!r}")
    return "default" if level == "exact" else f"study/{level}"


def uninformative(g_hat: float = G_ROUGH) -> Model:
    """f_hat = 0 and g_hat = g_hat everywhere: one flat rule each (Psi = 2^M psi(2^M x1) psi(2^M x2) ~ 2^M)."""
    def flat(value: float, theta0: float) -> FWN:
        rule = Rule(FLAT_DILATION, (0.0, 0.0), (1e3, 1e3), (2.0, 2.0), ((0.0, 0.0),),
                    (value * 2.0 ** -FLAT_DILATION,), theta0)
        return FWN((rule,), None)
    return Model(flat(1.0, 0.0), flat(g_hat, 1.0),
                 description=f"uninformative prior: f_hat = 0, g_hat = {g_hat} (issue 14)",
                 provenance={"made_by": "hil.studies.priors.uninformative", "g_hat": g_hat})


def build(level: str, out_dir: Path, work: Path) -> Path:
    """Write one level's model file (exact is shipped already); returns its path."""
    from hil.cli import main as hil

    out = out_dir / f"{level}.json"
    if level == "none":
        save_model(uninformative(), out)
        return out
    logs = work / level / "excite.mcap"
    logs.parent.mkdir(parents=True, exist_ok=True)
    sets = OFF_NOMINAL.get(level, [f"sensor.noise_std_rad={LOGS_NOISE_RAD}"])
    argv = ["excite", "--quiet", "--log", str(logs)]
    for s in sets:
        argv += ["--set", s]
    if hil(argv) != 0:
        raise RuntimeError(f"hil excite failed for prior {level}")
    method = "savgol" if level == "logs" else "truth"
    if hil(["train", *sorted(map(str, logs.parent.glob("excite-*.mcap"))), "-o", str(out), "--no-plot",
            "--method", method, "--no-progress", "--executor", "serial"]) != 0:
        raise RuntimeError(f"hil train failed for prior {level}")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.studies.priors", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("levels", nargs="*", default=[lv for lv in LEVELS if lv != "exact"])
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[2] / "controller" / "models" / "study")
    p.add_argument("--work", type=Path, default=Path("runs") / "priors")
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    for level in a.levels:
        model_name(level)
        print(f"prior {level}: {build(level, a.out, a.work)}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
