"""Every hil process runs numpy with one BLAS thread (hil/__init__.py): OpenBLAS's idle
threads would otherwise spin on the other core after each call, slowing the run itself, a
pool's other workers and a real-time loop's partner process."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

# threads of a process that has imported numpy and made one large (threadable) product
PROBE = ("import os, sys\n"
         "if sys.argv[1] == 'hil': import hil\n"
         "import numpy as np\n"
         "a = np.ones((400, 400)); a @ a\n"
         "print(len(os.listdir('/proc/self/task')))\n")


def threads(first: str, **env: str) -> int:
    e = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    e.update(env)
    out = subprocess.run([sys.executable, "-c", PROBE, first], env=e, capture_output=True, text=True,
                         check=True, timeout=60)
    return int(out.stdout)


def test_importing_hil_first_leaves_numpy_one_thread() -> None:
    assert threads("hil") == 1


@pytest.mark.usefixtures("whole_machine")      # after the vcan guest: every CPU (conftest.py)
def test_without_hil_or_with_an_override_blas_starts_threads() -> None:
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("OpenBLAS starts no thread on one CPU")
    assert threads("numpy") > 1                        # the default this module guards against
    assert threads("hil", OPENBLAS_NUM_THREADS="2") > 1  # the user's setting wins

