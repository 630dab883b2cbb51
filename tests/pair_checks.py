"""One lockstep pair as two processes (``hil emulate`` + ``hil control``) and the check that it
is bit-identical to ``hil sim``: shared by the vcan tests of every actuator kind."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def bits(a: Any) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def report(path: Path) -> dict[str, Any]:
    return dict(json.loads(path.read_text()))


def lockstep_pair(spawn: Callable[..., Any], tmp_path: Path, args: list[str], case: int,
                  reference: Callable[[], Any], *, controller_wait_s: float,
                  emulator_wait_s: float) -> tuple[Any, Any, dict[str, Any], dict[str, Any], Any]:
    """Case ``case`` of ``hil emulate/control ARGS`` in lockstep; ``reference()`` (the in-process
    run) is computed while they run. -> (emulator trace, controller trace, their reports, ref)."""
    e_npz, c_npz = tmp_path / f"e{case}.npz", tmp_path / f"c{case}.npz"
    e_json, c_json = tmp_path / f"e{case}.json", tmp_path / f"c{case}.json"
    emu = spawn("emulate", *args, "--case", str(case), "--mode", "lockstep", "--trace", str(e_npz),
                "--report", str(e_json), name="emulator")
    ctl = spawn("control", *args, "--no-log", "--mode", "lockstep", "--trace", str(c_npz),
                "--report", str(c_json), name="controller")
    t0 = time.perf_counter()
    ref = reference()
    assert ctl.wait(controller_wait_s) == 0, ctl.output() + "\n--- emulator ---\n" + emu.output()
    assert emu.wait(emulator_wait_s) == 0, emu.output()
    print(f"case {case}: over the bus {time.perf_counter() - t0:.1f} s")
    return np.load(e_npz), np.load(c_npz), report(e_json), report(c_json), ref


def assert_bit_identical(e: Any, c: Any, ref: Any, n: int, case: int) -> None:
    """Every measurement, command, applied force and plant state equal to the in-process run's."""
    assert len(c["u"]) == len(e["u"]) == n
    assert np.array_equal(bits(c["y"]), bits(ref.y)), f"case {case}: measurements differ"
    assert np.array_equal(bits(c["u"]), bits([d.u_n for d in ref.diagnostics])), f"case {case}: commands differ"
    assert np.array_equal(bits(e["u"]), bits(ref.u)), f"case {case}: applied forces differ"
    assert np.array_equal(bits(np.c_[e["x1"], e["x2"]]), bits(ref.x)), f"case {case}: plant states differ"
