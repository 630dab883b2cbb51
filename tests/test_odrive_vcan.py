"""ODrive CANSimple over a real SocketCAN vcan0: the emulated ODrive and the controller as
separate OS processes (``hil emulate/control --actuator odrive``). Marked ``vcan`` (run in
the User-Mode-Linux guest when the host has no vcan0)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.config import load_scenario, make_controller
from hil.lockstep import run_case

pytestmark = pytest.mark.vcan

# 5 s of Part A (5000 cycles a case) over vcan: the whole 20 s runs in process (tests/test_odrive.py)
# and the suite's guest session has a time budget
SC = load_scenario("part-a", ["actuator.kind='odrive'", "duration_s=5"])
ODRIVE = ["--actuator", "odrive"]
SHORT = ["--set", "duration_s=5"]


def bits(a: Any) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def test_odrive_lockstep_over_vcan_is_bit_identical_to_sim(vcan0: str, spawn: Any,
                                                           tmp_path: Path) -> None:
    """Part A, both cases (5 s: 5000 cycles each), against `hil sim --actuator
    odrive` (the same float32 torque and encoder-count quantisation in process)."""
    assert SC.steps == 5000
    for i, case in enumerate(SC.cases):
        e_npz, c_npz = tmp_path / f"e{i}.npz", tmp_path / f"c{i}.npz"
        emu = spawn("emulate", "part-a", *ODRIVE, *SHORT, "--case", str(i), "--mode", "lockstep",
                    "--trace", str(e_npz), "--report", str(tmp_path / f"e{i}.json"),
                    name="emulator")
        ctl = spawn("control", "part-a", *ODRIVE, *SHORT, "--no-log", "--mode", "lockstep",
                    "--trace", str(c_npz), "--report", str(tmp_path / f"c{i}.json"),
                    name="controller")
        t0 = time.perf_counter()
        ref = run_case(SC, case, make_controller(SC))
        assert ctl.wait(600) == 0, ctl.output() + "\n--- emulator ---\n" + emu.output()
        assert emu.wait(60) == 0, emu.output()
        print(f"case {i}: over vcan {time.perf_counter() - t0:.1f} s")
        e, c = np.load(e_npz), np.load(c_npz)
        n = SC.steps
        assert len(c["u"]) == len(e["u"]) == n
        assert np.array_equal(bits(c["y"]), bits(ref.y)), f"case {i}: measurements differ"
        assert np.array_equal(bits(c["u"]), bits([d.u_n for d in ref.diagnostics]))
        assert np.array_equal(bits(e["u"]), bits(ref.u)), f"case {i}: applied forces differ"
        assert np.array_equal(bits(np.c_[e["x1"], e["x2"]]), bits(ref.x))
        er = json.loads((tmp_path / f"e{i}.json").read_text())
        cr = json.loads((tmp_path / f"c{i}.json").read_text())
        assert cr["cycles"] == n and cr["exit_code"] == 0
        assert er["rejected"] == {} and cr["rejected"] == {} and er["watchdog_trips"] == 0, (er, cr)
