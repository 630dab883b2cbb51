"""mypy on the core packages: the pure math and the models the runners build on."""

from pathlib import Path

import pytest

pytestmark = pytest.mark.slow   # mypy over the core packages

ROOT = Path(__file__).resolve().parent.parent

CORE = ["controller", "plant_emulator", "hil/config.py", "hil/lockstep.py", "hil/metrics.py",
        "hil/cycle.py", "hil/errors.py", "hil/protocol", "hil/faults", "hil/studies", "hil/drives",
        "hil/nodes", "hil/signals.py"]


def test_core_packages_typecheck():
    api = pytest.importorskip("mypy.api")
    out, err, status = api.run(["--config-file", str(ROOT / "pyproject.toml"), *(str(ROOT / p) for p in CORE)])
    assert status == 0, out + err
