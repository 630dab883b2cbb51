"""Lockstep timeouts do not count a stall of the process (hil.nodes.common.StallProbe): the whole
process stopped for longer than both nodes' timeouts, then resumed, and the run completes; a
frame really lost still trips them (the campaign's sensor-loss and command-loss cases)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

CHILD = r"""
import sys
from hil.config import load_scenario, make_controller
from hil.virtual_pair import PairParams, run_virtual_pair
import hil.nodes.common as common
stalls = []
class Probe(common.StallProbe):                 # the runners' probes, kept for the report
    def __init__(self, enabled=True):
        super().__init__(enabled)
        stalls.append(self)
import hil.nodes.controller, hil.nodes.plant
hil.nodes.controller.StallProbe = hil.nodes.plant.StallProbe = Probe
sc = load_scenario("part-a", ["duration_s=8"])
ms = 1_000_000
print("go", flush=True)
ctl, plant = run_virtual_pair(sc, 0, make_controller(sc), PairParams(sc.steps, 300 * ms, 300 * ms))
print(f"controller: {ctl.reason}; plant: {plant.reason}; stalls (ms): "
      f"{[round(p.total / 1e6) for p in stalls]}", flush=True)
sys.exit(0 if ctl.exit_code == 0 and plant.samples == sc.steps else 1)
"""


@pytest.mark.slow
def test_a_stopped_and_resumed_lockstep_pair_completes_without_a_timeout() -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, cwd=ROOT, env=env)
    try:
        assert p.stdout is not None
        assert p.stdout.readline().strip() == "go"
        time.sleep(0.5)                      # the loop is running (8000 cycles take seconds)
        p.send_signal(signal.SIGSTOP)        # both nodes and their probes: 1 s > the 300 ms timeouts
        time.sleep(1.0)
        p.send_signal(signal.SIGCONT)
        out, _ = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, out
    assert "controller: completed 8000 cycles; plant: completed 8000 samples" in out, out
    stalls = [int(x) for x in out.rsplit("[", 1)[1].split("]")[0].split(",")]
    assert len(stalls) == 2 and min(stalls) >= 900, out     # each probe saw the 1 s stop
