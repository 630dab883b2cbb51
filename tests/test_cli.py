"""The `hil` command line starts without the heavy libraries; every command still has its options."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from hil.cli import COMMANDS, main

HEAVY = ("numpy", "scipy", "can", "cantools", "rerun", "matplotlib", "mcap", "google.protobuf")

PROBE = """
import contextlib, io, json, sys
from hil.cli import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    try:
        main(sys.argv[1:])
    except SystemExit as e:
        code = e.code
print(json.dumps({"code": code, "out": out.getvalue(),
                  "loaded": sorted(m for m in sys.modules if m.split('.')[0] in %r or m == "google.protobuf")}))
""" % (tuple(h.split(".")[0] for h in HEAVY),)


def probe(*argv: str) -> dict:
    r = subprocess.run([sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, check=True)
    return json.loads(r.stdout.splitlines()[-1])


@pytest.mark.parametrize("flag", ["--help", "--version"])
def test_help_and_version_import_no_heavy_library(flag: str) -> None:
    d = probe(flag)
    assert d["code"] == 0
    assert d["loaded"] == [], f"hil {flag} imported {d['loaded']}"
    if flag == "--help":
        assert all(name in d["out"] for name in COMMANDS)   # every command listed with its help line
    else:
        assert d["out"].startswith("hil ")


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_help_lists_its_options(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: hil {command}")
    assert "options:" in out and "--help" in out
    assert out.count("\n  --") >= 1 or out.splitlines()[0].endswith(" ...")   # its options, or subcommands


def test_options_of_other_commands_are_not_accepted() -> None:
    # building only the chosen command's options must not let another's slip through
    with pytest.raises(SystemExit) as e:
        main(["sim", "part-a", "--bus", "socketcan:vcan0"])
    assert e.value.code == 2


def test_a_sigterm_while_the_report_is_written_does_not_cut_it_short(tmp_path) -> None:
    """hil.commands._bench.write_outputs (hil emulate's / hil control's --report and --trace)
    only notes a SIGTERM that comes while it writes: the runner's SIGTERM can meet an emulator
    that ended by itself, and the default action would leave half a report."""
    import numpy as np
    script = f"""
import os, signal, argparse, numpy as np
from hil.commands._bench import write_outputs
class Run:
    def save_trace(self, path):
        os.kill(os.getpid(), signal.SIGTERM)          # the runner's, in the middle of the writes
        np.save(path, np.arange(10))
args = argparse.Namespace(report={str(tmp_path / 'r.json')!r}, trace={str(tmp_path / 't.npy')!r})
write_outputs(args, {{"reason": "stopped by the manager"}}, Run())
print("alive")
"""
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stdout.strip() == "alive", (res.returncode, res.stderr)
    assert json.loads((tmp_path / "r.json").read_text())["reason"] == "stopped by the manager"
    assert np.load(tmp_path / "t.npy").tolist() == list(range(10))
