"""ODrive CANSimple over a real SocketCAN vcan0: the emulated ODrive and the controller as
separate OS processes (``hil emulate/control --actuator odrive``). Marked ``vcan`` (run in
the User-Mode-Linux guest when the host has no vcan0)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from hil.config import load_scenario, make_controller
from hil.lockstep import run_case
from pair_checks import assert_bit_identical, lockstep_pair

pytestmark = pytest.mark.vcan

# 5 s of Part A (5000 cycles a case) over vcan: the whole 20 s runs in process (tests/test_odrive.py)
# and the suite's guest session has a time budget
SC = load_scenario("part-a", ["actuator.kind='odrive'", "duration_s=5"])
ODRIVE = ["--actuator", "odrive"]
SHORT = ["--set", "duration_s=5"]


def test_odrive_lockstep_over_vcan_is_bit_identical_to_sim(vcan0: str, spawn: Any,
                                                           tmp_path: Path) -> None:
    """Part A, both cases (5 s: 5000 cycles each), against `hil sim --actuator
    odrive` (the same float32 torque and encoder-count quantisation in process)."""
    assert SC.steps == 5000
    n = SC.steps
    for i, case in enumerate(SC.cases):
        e, c, er, cr, ref = lockstep_pair(spawn, tmp_path, ["part-a", *ODRIVE, *SHORT], i,
                                          lambda: run_case(SC, case, make_controller(SC)),
                                          controller_wait_s=600, emulator_wait_s=60)
        assert_bit_identical(e, c, ref, n, i)
        assert cr["cycles"] == n and cr["exit_code"] == 0
        assert er["rejected"] == {} and cr["rejected"] == {} and er["watchdog_trips"] == 0, (er, cr)
