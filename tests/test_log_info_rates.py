"""hil log info says what each rate it prints is counted over."""

from __future__ import annotations

from hil.cli import main
from logs.testing import bench_frames, synthetic_records, write_log


def test_simulation_log_rates_are_per_second_of_run_time(tmp_path, capsys):
    p = tmp_path / "sim.mcap"
    write_log(p, synthetic_records(200, timing=False))
    assert main(["log", "info", str(p)]) == 0
    out = capsys.readouterr().out
    assert "0.200 s of run time (t = cycle x period): 1000.0 Hz of run time" in out
    assert "Hz = messages per second of log time" in out and "log time is run time" in out


def test_bus_log_says_its_channel_rates_are_per_second_of_wall_clock(tmp_path, capsys):
    p = tmp_path / "bus.mcap"
    recs = synthetic_records(200, timing=True)
    write_log(p, recs, frames=bench_frames(recs))
    assert main(["log", "info", str(p)]) == 0
    out = capsys.readouterr().out
    assert "Hz of run time" in out
    assert "log time is the wall clock" in out and "differ from the cycle rate" in out
    assert main(["log", "info", str(p), "--json"]) == 0
    import json
    d = json.loads(capsys.readouterr().out)
    assert set(d["rates"]) == {"cycles", "channels"} and "run time" in d["rates"]["cycles"]
