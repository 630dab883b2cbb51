"""The bench's first hour, as a notebook: run the paper's Part A, look at it, compare
controllers, read the log back, retrain the model from excitation data.

Run it as a script (`.venv/bin/python examples/first_hour.py --out runs/first-hour`) or cell by
cell (the `# %%` markers are cells in VS Code, Jupyter's jupytext and Spyder). It writes its
figures and logs to --out. The test suite runs it (tests/test_docs.py), with --quick.
"""

# %% Setup
import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")                    # files only; drop this line in a notebook
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import hil.api as hil  # noqa: E402
from hil.cli import main as hil_cli  # noqa: E402

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--out", default="runs/first-hour", help="where figures and logs go (default %(default)s)")
ap.add_argument("--quick", action="store_true", help="shorter runs and training (for the test suite)")
args = ap.parse_args()
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)
duration = "duration_s=2" if args.quick else "duration_s=10"

# %% 1. Part A in lockstep: the paper's regulation from [pi/6, 0], no force limit and 50 N
free = hil.simulate("part-a", overrides=[duration])
limited = hil.simulate("part-a", overrides=[duration, "controller.force_limit_n=50"])
for name, r in (("no limit", free), ("50 N", limited)):
    m = r.metrics
    print(f"part-a {name:>8}: settles in {m.settling_time_s} s, max |u| {m.max_abs_u:7.1f} N, "
          f"ISE 10 s {m.ise_10s}")

# %% 2. Look at the transient: the action is in the first 0.3 s
fig, ax = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
for name, r in (("no limit", free), ("50 N", limited)):
    ax[0].plot(r.t_s, r.x[:, 0], label=f"x1, {name}")
    ax[1].plot(r.t_s, r.u, label=f"u, {name}")
ax[0].plot(free.t_s, free.yd, "k--", lw=0.8, label="y_d")
ax[0].set_ylabel("angle [rad]")
ax[1].set_ylabel("force [N]")
ax[1].set_xlabel("t [s]")
ax[1].set_xlim(0, 0.5)
for a in ax:
    a.legend()
    a.grid(alpha=0.3)
fig.tight_layout()
fig.savefig(out / "part-a-transient.png", dpi=100)
print(f"wrote {out / 'part-a-transient.png'}")

# %% 3. The three controllers of the comparison on the same scenario
for kind in ("afwnc", "hafc", "afnc"):
    r = hil.simulate("part-a", overrides=[duration, f"controller.kind='{kind}'", "controller.force_limit_n=50"])
    print(f"{kind:>5}: IAE over the run {np.sum(np.abs(r.error)) * 1e-3:.4f} rad s, max |u| {r.metrics.max_abs_u:.0f} N")

# %% 4. What the controller saw and did, from its MCAP log
log_path = out / "part-a.mcap"
one_case = 'cases=[{name="pi/6", x0=[0.5235987755982988, 0.0]}]'
hil_cli(["sim", "part-a", "--set", duration, "--set", one_case, "--log", str(log_path)])
cols = hil.read_cycles(log_path)
table = hil.to_table(cols)
print(f"{log_path}: {table.num_rows} cycles, {table.num_columns} columns")
same = np.array_equal(cols["u_n"], hil.columns(hil.simulate("part-a", overrides=[duration]))["u_n"])
print(f"the log's commands equal a fresh simulation's: {same}")
fig, ax = plt.subplots(figsize=(8, 3))
ax.plot(cols["t_s"], cols["theta_f"], lw=0.8)
ax.set_xlabel("t [s]")
ax.set_ylabel("theta_f")
ax.set_title("adapted parameters of f_hat")
fig.tight_layout()
fig.savefig(out / "theta-f.png", dpi=100)

# %% 5. Retrain f_hat and g_hat from excitation data (the paper's off-line phase)
excite = hil.load_scenario("excite", ["duration_s=3"])
pd = hil.make_controller(excite)
n_cases = 6 if args.quick else len(excite.cases)
runs = [hil.columns(hil.run_case(excite, c, pd)) for c in excite.cases[:n_cases]]
data = hil.dataset_from_cycles(runs)
cfg = hil.TrainConfig(refine=hil.RefineOptions(max_epochs=4 if args.quick else 30))
result = hil.train(data, cfg, progress=None)
print(f"trained on {len(data)} samples: f {result.structure('f')}, g {result.structure('g')}, "
      f"validation RMS of x2' {result.metrics['valid_rms_xdot2']:.3g}")
hil.save_model(result.model, out / "model.json")
mine = hil.simulate("part-a", overrides=[duration], model=str(out / "model.json"))
print(f"part-a with the new model: settles in {mine.metrics.settling_time_s} s "
      f"(shipped model: {free.metrics.settling_time_s} s)")
assert mine.metrics.settling_time_s is not None and math.isfinite(mine.metrics.max_abs_u)
