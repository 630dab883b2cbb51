"""The Python examples of README.md (its "Python API" section), docs/api.md and examples/ run as
written: each page's blocks in order, in one namespace, in a fresh directory."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def python_blocks(markdown: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", markdown, re.S | re.M)


def run_blocks(blocks: list[str], where: str) -> dict:
    ns: dict = {"__name__": "__docs__"}
    for i, code in enumerate(blocks):
        exec(compile(code, f"{where} block {i + 1}", "exec"), ns)
    return ns


def readme_api_section() -> str:
    text = (ROOT / "README.md").read_text()
    return text.split("\n## Python API\n", 1)[1].split("\n## ", 1)[0]


def test_readme_python_api_example_runs(tmp_path, monkeypatch, capsys):
    blocks = python_blocks(readme_api_section())
    assert blocks, "README's Python API section has no python example"
    monkeypatch.chdir(tmp_path)
    ns = run_blocks(blocks, "README.md")
    assert ns["run"].metrics.settling_time_s is not None
    assert "columns" in capsys.readouterr().out


def test_api_md_examples_run(tmp_path, monkeypatch, capsys):
    blocks = python_blocks((ROOT / "docs" / "api.md").read_text())
    assert len(blocks) >= 5
    monkeypatch.chdir(tmp_path)
    ns = run_blocks(blocks, "docs/api.md")
    out = capsys.readouterr().out
    assert "after 2 s: x1 =" in out and "samples; f rules" in out
    assert (tmp_path / "b-00.mcap").exists() and (tmp_path / "my-model.json").exists()
    assert ns["table"].num_rows == 2000


@pytest.mark.parametrize("example", sorted(p.name for p in (ROOT / "examples").glob("*.py")))
def test_example_runs(example, tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "examples" / example), "--quick", "--out", str(tmp_path)],
                       cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert any(tmp_path.glob("*.png")), "the example wrote no figure"
