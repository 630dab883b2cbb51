"""Real-time campaign plumbing that runs without vcan: the process-fault plan, where bus_down is
allowed, the scenario file a real-time case hands to its processes, the preflight, and the
controller's start-up flush on a stream faster than its reader."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import pytest

from hil.cli import main
from hil.errors import ConfigError
from hil.faults import process
from hil.faults.process import CONT, DOWN, KILL, STOP, UP, Action, plan
from hil.faults.spec import KIND_PARAMS, FaultKind, parse_fault, parse_faults
from hil.studies.rtcase import fault_entry, toml_document

MS = 1_000_000


def test_plan_orders_the_actions_of_every_process_fault_by_time() -> None:
    faults = parse_faults([
        {"kind": "node_stop", "target": "controller", "start_s": 1.0, "duration_s": 0.3},
        {"kind": "drop", "target": "COMMAND", "start_s": 0.5},              # the emulator's
        {"kind": "bus_down", "start_s": 0.2, "duration_s": 0.1},
        {"kind": "node_kill", "target": "plant", "start_s": 1.1},
    ])
    assert plan(faults, "vcan0") == [
        Action(200 * MS, DOWN, "vcan0", 2), Action(300 * MS, UP, "vcan0", 2),
        Action(1000 * MS, STOP, "controller", 0), Action(1100 * MS, KILL, "plant", 3),
        Action(1300 * MS, CONT, "controller", 0)]


def test_bus_down_is_refused_outside_the_guest_or_a_private_namespace(monkeypatch: pytest.MonkeyPatch) -> None:
    import hil.transport

    monkeypatch.setenv("HIL_GUEST", "uml")            # the variable alone is not enough: the
    monkeypatch.setattr(hil.transport, "in_private_netns", lambda: False)   # kernel must be UML
    if not process.in_uml_guest():
        with pytest.raises(ConfigError, match=r"case\[0\].fault\[0\].kind bus_down sets the "
                                              r"interface eth0 down: it runs only inside"):
            process.check_bus_down_allowed("eth0", "case[0].fault[0]")
    monkeypatch.setattr(process, "in_uml_guest", lambda: True)
    monkeypatch.setattr(process, "is_vcan", lambda name: False)
    with pytest.raises(ConfigError, match="eth0 is not a vcan interface here"):
        process.check_bus_down_allowed("eth0", "case[0].fault[0]")


def test_signals_go_to_the_pids_given_and_undo_resumes_a_stopped_process() -> None:
    import subprocess
    import time

    child = subprocess.Popen(["sleep", "30"])
    try:
        pf = process.ProcessFaults({"plant": child.pid}, [Action(0, STOP, "plant", 0)])
        pf.run(time.monotonic_ns())     # applies the SIGSTOP, then undo() sends SIGCONT
        assert [a.what for a, _ in pf.done] == [STOP] and not pf.errors
        with open(f"/proc/{child.pid}/stat") as f:
            assert f.read().split(") ", 1)[1][0] != "T"    # not left stopped
        pf = process.ProcessFaults({"plant": child.pid}, [Action(0, KILL, "plant", 0)])
        pf.run(time.monotonic_ns())
        assert child.wait(10) == -9
        pf = process.ProcessFaults({"plant": child.pid}, [Action(0, KILL, "plant", 0)])
        pf.run(time.monotonic_ns())    # the PID is gone (reaped): said, not raised
        assert pf.errors and "already exited" in pf.errors[0]
    finally:
        child.kill()
        child.wait()


@pytest.mark.parametrize("kind", list(FaultKind))
def test_the_scenario_file_of_a_realtime_case_reads_back_every_fault_kind(kind: FaultKind) -> None:
    required, _ = KIND_PARAMS[kind]
    entry: dict[str, Any] = {"kind": kind.value, "start_s": 0.25, "duration_s": 0.5}
    entry.update({p: {"delay_ms": 2.0, "value": 0.3}[p] for p in required})
    if kind.value in ("drop", "delay", "duplicate", "reorder", "corrupt", "stale_counter",
                      "skip_counter", "spoof"):
        entry["target"] = "SENSOR"
    elif kind is FaultKind.PARAMETER_JUMP:
        entry["target"] = "m"
    elif kind in (FaultKind.NODE_STOP, FaultKind.NODE_KILL):
        entry["target"] = "plant"
    f = parse_fault(entry, "fault[0]")
    doc = {"name": "x", "period_s": 0.001, "plant": {"m": 0.1}, "cases": [{"x0": [0.5, 0.0]}],
           "fault": [fault_entry(f)]}
    back = tomllib.loads(toml_document(doc))
    assert back == doc
    assert parse_fault(back["fault"][0], "fault[0]") == f


def test_a_realtime_case_without_its_interface_stops_before_anything_runs(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "rt.toml"
    f.write_text('[[case]]\nname = "k"\nmode = "realtime"\nbus = "socketcan:vcanx9"\n'
                 'fault = [{ kind = "node_kill", target = "plant", start_s = 0.5 }]\n'
                 'expect = { plant_exit_code = -9 }\n')
    assert main(["campaign", str(f), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "case k: bus socketcan:vcanx9: no interface vcanx9 here" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


class _Stream:
    """A socket that always holds one more frame, stamped 1 ms apart (a stream the reader never
    catches up with)."""

    def __init__(self, start_ns: int) -> None:
        self.t = start_ns
        self.polled = 0

    def poll(self, rx_ns: int) -> Any:
        from hil.protocol import Sensor, encode_sensor
        from hil.transport import RxFrame

        self.polled += 1
        self.t += MS
        fr = encode_sensor(Sensor(0.1, self.polled & 0xFFFF, self.polled & 0xF))
        return RxFrame(fr.arbitration_id, fr.data, self.t, self.t)


def test_the_start_up_flush_ends_at_the_first_frame_that_arrived_after_it_began() -> None:
    from hil.nodes.controller import ControllerNode, flush

    now = 1_000 * MS
    stream = _Stream(now - 50 * MS)           # 50 frames buffered before now, more coming
    node = ControllerNode(200 * MS)
    assert flush(stream, node, now) == 50      # stamps now-49 .. now ms dropped
    assert stream.polled == 51                 # the one stamped after `now` went to the node
    assert node.sensor is not None and node.sensor.sample == 51


def test_the_faults_a_runner_applied_become_events_in_the_controllers_log(tmp_path: Path) -> None:
    """What a real-time case's runner saw (its SIGSTOP / SIGCONT of a real child, the emulator's
    scheduled fault, the plant's latch) lands in the controller's MCAP, placed by time."""
    import subprocess
    import time

    from hil.studies.rtcase import _annotate
    from logs.reader import read_events
    from logs.testing import synthetic_records, write_log

    log = tmp_path / "case.mcap"
    write_log(log, synthetic_records(400))                 # cycle k at 1e12 ns + k ms
    origin = 1_000_000_000_000 + 50 * MS
    faults = parse_faults([{"kind": "node_stop", "target": "plant", "start_s": 0.1, "duration_s": 0.05},
                           {"kind": "drop", "target": "COMMAND", "start_s": 0.02, "count": 3}])
    child = subprocess.Popen(["sleep", "30"])
    try:
        pf = process.ProcessFaults({"plant": child.pid}, plan(faults, "vcan0"))
        pf.run(time.monotonic_ns() - 10**9)                  # both actions are due: applied at once
    finally:
        child.kill()
        child.wait()
    assert [a.what for a, _ in pf.done] == [STOP, CONT]
    # the runner's clock is this machine's monotonic one; place the applied actions in the run
    pf.done[:] = [(a, origin + a.at_ns) for a, _ in pf.done]
    detail = _annotate(str(log), origin, MS, [faults[1]], pf, {"state": "SAFE_STOP", "fault": "WATCHDOG"},
                       origin + 250 * MS)
    assert detail == "4 fault events added to it (hil.annotations)"
    got = [(e.cycle, e.source, e.kind, e.message) for e in read_events(log)]
    assert got == [
        (70, "plant", "FAULT_START", f"emulator: {faults[1].describe()} (its scheduled start)"),
        (150, "campaign", "FAULT_START", "SIGSTOP plant (fault[0])"),
        (200, "campaign", "FAULT_END", "SIGCONT plant (fault[0])"),
        (300, "plant", "PLANT_FAULT", "plant latched SAFE_STOP WATCHDOG")]
