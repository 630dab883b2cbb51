"""hil.api: simulate is hil sim, columns(run) is read_cycles of its log, to_table keeps every scalar."""

from __future__ import annotations

import numpy as np
import pytest

import hil.api as hil
from hil.cli import main as hil_main

ONE = 'cases=[{name="one", x0=[0.4, 0.0]}]'


def test_columns_of_a_run_equal_read_cycles_of_its_log(tmp_path, capsys):
    log = tmp_path / "one.mcap"
    assert hil_main(["sim", "part-b", "--set", "duration_s=0.5", "--set", ONE, "--log", str(log)]) == 0
    capsys.readouterr()
    run = hil.simulate("part-b", overrides=["duration_s=0.5", ONE])
    mine, logged = hil.columns(run), hil.read_cycles(log)
    assert set(mine) == set(logged) - {"log_time_ns"}
    for k in ("t_s", "y_rad", "yd_rad", "x_hat1_rad", "u_n", "u_a", "s", "status", "theta_f", "theta_g",
              "x1_rad", "x2_rad_s"):
        assert np.array_equal(mine[k], logged[k]), k


def test_to_table_has_one_column_per_scalar():
    run = hil.simulate("part-a", overrides=["duration_s=0.05"])
    c = hil.columns(run)
    t = hil.to_table(c)
    n_f, n_g = c["theta_f"].shape[1], c["theta_g"].shape[1]
    assert t.num_rows == 50
    assert t.num_columns == len(c) - 2 + n_f + n_g
    assert np.array_equal(t.column(f"theta_g[{n_g - 1}]").to_numpy(), c["theta_g"][:, -1])


def test_simulate_names_a_bad_case_and_refuses_overrides_on_a_built_scenario():
    with pytest.raises(hil.ConfigError, match="case must be in 0..1"):
        hil.simulate("part-a", case=5)
    sc = hil.load_scenario("part-a")
    with pytest.raises(hil.ConfigError, match="overrides"):
        hil.simulate(sc, overrides=["duration_s=1"])
    with pytest.raises(hil.ConfigError, match="plant.m"):
        hil.simulate("part-a", overrides=["plant.m=-1"])
