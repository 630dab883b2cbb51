"""moteus over a real SocketCAN vcan0 at the CAN FD MTU: the emulated servo and the controller
as separate OS processes (``hil emulate/control --actuator moteus``), and the independent
client (tests/moteus_doc_client.py: python-can FD frames and struct, from moteus' docs)
against the emulator process. Marked ``vcan`` (run in the User-Mode-Linux guest when the host
has no vcan0)."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path
from typing import Any

import can
import pytest

from hil.config import load_scenario, make_controller
from hil.lockstep import run_case
from pair_checks import assert_bit_identical, lockstep_pair, report
from moteus_doc_client import DocClient
from test_moteus import doc_client_session

pytestmark = pytest.mark.vcan

# 5 s of Part A (5000 cycles a case) over vcan: the whole 20 s runs in process (tests/test_moteus.py)
# and the suite's guest session has a time budget
SC = load_scenario("part-a", ["actuator.kind='moteus'", "duration_s=5"])
MOT = ["--actuator", "moteus"]
SHORT = ["--set", "duration_s=5"]


def test_moteus_lockstep_over_vcan_fd_is_bit_identical_to_sim(vcan0: str, spawn: Any,
                                                              tmp_path: Path) -> None:
    """Part A, both cases (5 s: 5000 cycles each), against `hil sim --actuator moteus`."""
    assert SC.steps == 5000
    n = SC.steps
    for i, case in enumerate(SC.cases):
        e, c, er, cr, ref = lockstep_pair(spawn, tmp_path, ["part-a", *MOT, *SHORT], i,
                                          lambda: run_case(SC, case, make_controller(SC)),
                                          controller_wait_s=900, emulator_wait_s=30)
        assert_bit_identical(e, c, ref, n, i)
        assert cr["cycles"] == n and cr["exit_code"] == 0
        assert er["reason"] == f"completed {n} samples" and er["mode_name"] == "STOPPED"
        assert er["rejected"] == {} and er["watchdog_trips"] == 0, er
        # every frame crossed as CAN FD: nothing was dropped as classic-only or extended
        assert not er["transport"]["rx_dropped"] and not cr["transport"]["rx_dropped"]


def test_moteus_fault_stops_the_controller_over_vcan(vcan0: str, spawn: Any, tmp_path: Path) -> None:
    emu = spawn("emulate", "part-a", *MOT, "--mode", "lockstep", "--fault-at-sample", "300",
                "--report", str(tmp_path / "e.json"), name="emulator")
    ctl = spawn("control", "part-a", *MOT, "--no-log", "--mode", "lockstep", "--steps", "2000",
                "--report", str(tmp_path / "c.json"), name="controller")
    assert ctl.wait(120) == 1, ctl.output()
    assert emu.wait(30) == 0, emu.output()
    c, e = report(tmp_path / "c.json"), report(tmp_path / "e.json")
    assert c["cycles"] == 300 and "moteus fault 33 (motor driver fault)" in c["reason"], c
    assert e["mode_name"] == "STOPPED" and e["reason"].startswith("the controller stopped")


def test_independent_client_drives_the_emulator_process_over_vcan(vcan0: str, spawn: Any,
                                                                   tmp_path: Path) -> None:
    """Torque command, query, watchdog timeout (100 ms, the most the CLI allows in real time), the latch, stop: plain python-can FD
    frames from moteus' documentation against `hil emulate --actuator moteus --mode realtime`."""
    emu = spawn("emulate", "part-a", *MOT, "--mode", "realtime", "--watchdog-ms", "100",
                "--steps", "0", "--report", str(tmp_path / "e.json"), name="emulator")
    try:
        with can.Bus(interface="socketcan", channel=vcan0, fd=True) as bus:
            deadline = time.monotonic() + 20
            while True:          # the emulator process is up when it answers
                try:
                    DocClient(bus).query()
                    break
                except AssertionError:
                    if time.monotonic() > deadline:
                        raise
            doc_client_session(DocClient(bus), 0.1)
    finally:
        emu.signal(signal.SIGINT)
    assert emu.wait(30) == 0, emu.output()
    e = report(tmp_path / "e.json")
    assert e["watchdog_trips"] == 1 and e["ignored_latched"] >= 1 and e["rejected"] == {}, e


def test_hil_actuator_probe_moteus_over_vcan(vcan0: str, spawn: Any, tmp_path: Path,
                                             capfd: Any) -> None:
    from hil.cli import main
    emu = spawn("emulate", "part-a", *MOT, "--mode", "realtime", "--steps", "0", name="emulator")
    try:
        deadline = time.monotonic() + 20
        rc = 1
        while rc != 0 and time.monotonic() < deadline:   # until the emulator process is up
            rc = main(["actuator", "probe", "--actuator", "moteus", "--bus", f"socketcan:{vcan0}",
                       "--json", "--listen-s", "0.5"])
        out = capfd.readouterr().out.strip().splitlines()[-1]
    finally:
        emu.signal(signal.SIGINT)
    assert rc == 0, out
    nodes = json.loads(out)["nodes"]
    assert [n["servo_id"] for n in nodes] == [1] and nodes[0]["register_map"] == 5
    assert emu.wait(30) == 0, emu.output()


def test_moteus_frames_are_logged_as_extended_fd_frames(vcan0: str, spawn: Any, tmp_path: Path) -> None:
    from logs.reader import read_frames
    log = tmp_path / "m.mcap"
    emu = spawn("emulate", "part-a", *MOT, "--mode", "lockstep", "--steps", "200", name="emulator")
    ctl = spawn("control", "part-a", *MOT, "--mode", "lockstep", "--steps", "200", "--log", str(log),
                name="controller")
    assert ctl.wait(120) == 0, ctl.output()
    assert emu.wait(30) == 0, emu.output()
    f = read_frames(log)
    pairs = set(zip(f["arbitration_id"].tolist(), f["direction"].tolist(), f["dlc"].tolist()))
    # lockstep: the first query (12 bytes), then command + query in one frame (48), replies (48)
    assert {(0x8001, 2, 12), (0x8001, 2, 48), (0x0100, 1, 48)} <= pairs, sorted(pairs)
    assert f["is_extended_id"].all()
