"""Run one case over CAN with the emulator and the controller as two OS processes.

``run_pair`` starts ``hil emulate`` and ``hil control`` (``python -m hil ...``) on the same
bus, waits for both, and returns their JSON reports and traces; it is what ``hil demo`` and
the tests use, and what any other runner (e.g. ``hil compare --bus``) can use. The two
processes share nothing but the bus.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import HilError

MULTICAST_BUS = "udp_multicast:239.74.163.2"   # only ever inside a private network namespace


@dataclass
class PairResult:
    case: int
    mode: str
    bus: str
    emulator: dict[str, Any]            # the emulator's --report (empty if it wrote none)
    controller: dict[str, Any]
    emulator_trace: dict[str, np.ndarray] = field(default_factory=dict)
    controller_trace: dict[str, np.ndarray] = field(default_factory=dict)
    emulator_rc: int | None = None
    controller_rc: int | None = None
    emulator_log: str = ""
    controller_log: str = ""
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.emulator_rc == 0 and self.controller_rc == 0


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        return {}
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _load_json(path: Path) -> dict[str, Any]:
    try:
        return dict(json.loads(path.read_text()))
    except (OSError, ValueError):
        return {}


def _stop(proc: subprocess.Popen[bytes], grace_s: float) -> int:
    """Wait up to grace_s, then SIGTERM (clean stop), then SIGKILL; -> return code."""
    try:
        return proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        pass
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def run_pair(scenario_argv: Sequence[str], case: int, mode: str, bus: str, workdir: Path, *,
             steps: int | None = None, rt_priority: int | None = None,
             emulator_args: Sequence[str] = (), controller_args: Sequence[str] = (),
             timeout_s: float = 900.0, env: dict[str, str] | None = None,
             on_progress: Callable[[str], None] | None = None,
             while_running: Callable[[subprocess.Popen[bytes], subprocess.Popen[bytes]], None]
             | None = None) -> PairResult:
    """Emulator + controller for one case; both processes are waited for (or stopped).
    rt_priority: SCHED_FIFO of both processes, the same for both: where they share a CPU (the
    guest's one), a frame then wakes the other without preempting the one running, so a cycle is
    not cut in two by the peer's work (the emulator 10 above the controller, as before 2026-12-25,
    overran 3-15x as often at 1 kHz in the guest; README "Real time in the guest").
    on_progress: called with the controller's latest progress line (hil.progress) while it runs.
    while_running: called with (emulator, controller) once both are started, before the pair is
    waited for (a campaign applies its process faults to them there, by PID).

    In real time the emulator runs until it is stopped (SIGTERM once the controller has
    exited): its samples are counted from the first command and its clock is its own, so an
    emulator that ran the same number of samples could end first and report its safe state
    into the controller's last slots. Its trace then runs past the controller's end (the
    plant in its safe state); ``steps`` of it are the controlled run."""
    workdir.mkdir(parents=True, exist_ok=True)
    tag = f"case{case}-{mode}"
    paths = {k: workdir / f"{tag}-{k}" for k in
             ("emulator.json", "emulator.npz", "controller.json", "controller.npz",
              "emulator.log", "controller.log")}
    for p in paths.values():
        if p.exists():
            p.unlink()
    common = ["--mode", mode, "--bus", bus]
    if steps is not None:
        common += ["--steps", str(steps)]
    emu_steps = ["--steps", "0"] if mode == "realtime" else []   # after common: it wins
    emu_rt: list[str] = []
    ctl_rt: list[str] = []
    if rt_priority is not None:
        ctl_rt = emu_rt = ["--rt-priority", str(rt_priority)]
    py = [sys.executable, "-m", "hil"]
    emu_cmd = [*py, "emulate", *scenario_argv, "--case", str(case), *common, *emu_steps, *emu_rt,
               "--start-timeout-s", "120", "--report", str(paths["emulator.json"]),
               "--trace", str(paths["emulator.npz"]), *emulator_args]
    ctl_cmd = [*py, "control", *scenario_argv, *common, *ctl_rt, "--start-timeout-s", "120",
               "--report", str(paths["controller.json"]), "--trace", str(paths["controller.npz"]),
               *controller_args]
    run_env = dict(os.environ if env is None else env)
    t0 = time.perf_counter()
    with open(paths["emulator.log"], "wb") as elog, open(paths["controller.log"], "wb") as clog:
        emu = subprocess.Popen(emu_cmd, stdout=elog, stderr=subprocess.STDOUT, env=run_env)
        try:
            ctl = subprocess.Popen(ctl_cmd, stdout=clog, stderr=subprocess.STDOUT, env=run_env)
        except BaseException:
            _stop(emu, 0)
            raise
        try:
            deadline = time.monotonic() + timeout_s
            if while_running is not None:
                while_running(emu, ctl)
            if on_progress is not None:
                _follow_progress(ctl, paths["controller.log"], deadline, on_progress)
            crc = _stop(ctl, max(0.0, deadline - time.monotonic()))
            erc = _stop(emu, 0.2 if mode == "realtime" else 10.0)
        except BaseException:
            _stop(ctl, 0)
            _stop(emu, 0)
            raise
    wall = time.perf_counter() - t0
    return PairResult(
        case, mode, bus, _load_json(paths["emulator.json"]), _load_json(paths["controller.json"]),
        _load_npz(paths["emulator.npz"]), _load_npz(paths["controller.npz"]), erc, crc,
        paths["emulator.log"].read_text(errors="replace"),
        paths["controller.log"].read_text(errors="replace"), wall)


def _follow_progress(proc: subprocess.Popen, log: Path, deadline: float, on_progress: Callable[[str], None]) -> None:
    """While proc runs: hand the newest complete progress line of its log to on_progress."""
    from hil.progress import PREFIX

    pos = 0
    while proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.5)
        try:
            with open(log, "rb") as f:
                f.seek(pos)
                chunk = f.read()
        except OSError:
            continue
        end = chunk.rfind(b"\n") + 1
        pos += end
        lines = [ln for ln in chunk[:end].decode(errors="replace").splitlines() if ln.startswith(PREFIX)]
        if lines:
            on_progress(lines[-1])


def bit_identical(a: np.ndarray, b: np.ndarray) -> tuple[bool, int, int | None]:
    """(equal bit for bit, number of leading equal samples, first differing index or None)."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    n = min(len(a), len(b))
    diff = np.flatnonzero(a[:n].view(np.uint64) != b[:n].view(np.uint64))
    first = int(diff[0]) if len(diff) else (None if len(a) == len(b) else n)
    return first is None, n if first is None else first, first


def require(cond: bool, message: str) -> None:
    if not cond:
        raise HilError(message)
