"""`python -m logs.golden` is deterministic: the same code gives the same bytes (git shows no change)."""

from __future__ import annotations

import os

from logs import golden
from logs.reader import read_run_info


def test_golden_regeneration_is_byte_identical(tmp_path, capsys):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    assert golden.main([str(a)]) == 0
    assert golden.main([str(b)]) == 0
    capsys.readouterr()
    assert a.read_bytes() == b.read_bytes()
    info = read_run_info(a)
    assert info.metadata["wall_start_ns"] == str(golden.EPOCH_S * 10**9)
    assert info.git_revision == "reproducible" and info.metadata["pid"] == ""


def test_an_ordinary_log_keeps_its_provenance(tmp_path, capsys, monkeypatch):
    from hil.cli import main
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)
    p = tmp_path / "run.mcap"
    one = 'cases=[{name="one", x0=[0.3, 0.0]}]'
    assert main(["sim", "part-a", "--set", "duration_s=0.05", "--set", one, "--log", str(p)]) == 0
    info = read_run_info(p)
    assert info.metadata["pid"] == str(os.getpid()) and info.git_revision != "reproducible"
