"""The pure packages import nothing from hil/ (issue 9 item 4): neither at module level nor
inside functions, and importing all of them does not load hil. (offline_training reads MCAP
logs through the logs package, a peer of hil.)"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PURE = ("controller", "plant_emulator", "offline_training")


def _imports(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append(node.module)
    return names


@pytest.mark.parametrize("package", PURE)
def test_pure_package_sources_never_import_hil(package: str) -> None:
    files = sorted((ROOT / package).rglob("*.py"))
    assert files
    bad = [(f.relative_to(ROOT).as_posix(), m) for f in files for m in _imports(f)
           if m == "hil" or m.startswith("hil.")]
    assert bad == []


def test_importing_the_pure_packages_loads_no_hil_module() -> None:
    mods = [f"{p}.{f.stem}" for p in PURE for f in sorted((ROOT / p).glob("*.py"))
            if f.stem != "__init__" and not f.stem.startswith("_")]
    code = ("import importlib, sys\n"
            f"for m in {mods!r}: importlib.import_module(m)\n"
            "print(sorted(m for m in sys.modules if m == 'hil' or m.startswith('hil.')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
