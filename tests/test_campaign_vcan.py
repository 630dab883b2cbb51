"""The shipped real-time campaign on SocketCAN vcan0 (in the project's User-Mode-Linux guest when
this kernel has none; tests/conftest.py): `hil emulate` + `hil control` as two processes per
case, process faults (node_stop, node_kill, bus_down) applied by the campaign runner by PID,
a bus fault positioned by time since the first COMMAND."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.cli import main
from hil.faults.spec import PROCESS_KINDS, FaultKind
from hil.studies.campaign import load_campaign
from logs.reader import read_events

pytestmark = [pytest.mark.vcan, pytest.mark.slow]

# checks that hold whatever the machine's timing: no crash, who was killed, the log reads back
TIMING_FREE = ("no_crash", "plant_exit_code", "controller_exit_code", "log_readable")


def _run(out: Path, cases: list[str]) -> dict:
    argv = ["campaign", "realtime", "--out", str(out), "--quiet"]
    for name in cases:
        argv += ["--case", name]
    rc = main(argv)
    doc = json.loads((out / "results.json").read_text())
    assert rc == (0 if doc["failed"] == 0 else 1)
    return doc


def test_realtime_campaign_process_and_bus_faults_on_vcan(vcan0: str, tmp_path: Path) -> None:
    camp = load_campaign("realtime")
    kinds = {f.kind for c in camp.cases for f in c.faults}
    assert PROCESS_KINDS <= kinds and FaultKind.DROP in kinds
    doc = _run(tmp_path / "rt", [])
    by_name = {c["name"]: c for c in doc["cases"]}
    # a case that failed on a measured stall of the machine (>= its shortest timeout) runs once more
    again = [n for n, c in by_name.items() if c["status"] == "INCONCLUSIVE"]
    if again:
        by_name.update({c["name"]: c for c in _run(tmp_path / "rt-again", again)["cases"]})
    for c in by_name.values():
        rt = c["evidence"]["realtime"]
        print(f"{c['status']:12s} {c['name']}: plant latched {rt['plant_fault_ms']} ms, controller "
              f"stopped {rt['controller_stop_ms']} ms after the fault; machine stall {rt['stall_ms']} ms")
        bad = [ch for ch in c["checks"] if not ch["passed"]]
        assert c["status"] != "FAIL", (c["name"], c["error"], bad, rt["timeline"])
        # even a run spoiled by a stall crashes nothing and kills only what the case kills
        assert not [ch for ch in bad if ch["name"] in TIMING_FREE], (c["name"], bad)
        applied = [t for t, what in rt["timeline"] if what.startswith("applied")]
        if c["evidence"]["log"]:      # each fault applied is an event in the case's MCAP
            logged = {e.message for e in read_events(c["evidence"]["log"])}
            missing = [w for _, w in rt["timeline"] if w.startswith("applied")
                       and w.removeprefix("applied: ") not in logged]
            assert not missing, (c["name"], missing, rt["log_detail"])
        for t in applied[:1]:      # the first process fault fires at its start_s (1 s) after the
            assert 1000 <= t <= 1000 + 100 + rt["stall_ms"], (c["name"], rt["timeline"])  # first COMMAND
    passed = [n for n, c in by_name.items() if c["status"] == "PASS"]
    assert len(passed) >= len(by_name) - 1, f"only {passed} passed"   # one stalled run at most
    report = (tmp_path / "rt" / "report.md").read_text()
    assert "timeline (ms after the first COMMAND)" in report
