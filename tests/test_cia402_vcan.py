"""CiA 402 over a real SocketCAN vcan0: the emulated drive + encoder and the controller as
separate OS processes (``hil emulate/control --actuator cia402``), a monitor socket on the bus.
Marked ``vcan`` (run in the User-Mode-Linux guest when the host has no vcan0)."""

from __future__ import annotations

import json
import signal
import struct
import time
from pathlib import Path
from typing import Any

import pytest

from hil.config import load_scenario, make_controller
from hil.lockstep import run_case
from pair_checks import assert_bit_identical, lockstep_pair, report
from hil.transport import BusSpec, CanTransport, RxFrame, open_bus

pytestmark = pytest.mark.vcan

SC = load_scenario("part-a", ["actuator.kind='cia402'"])
CIA = ["--actuator", "cia402"]
MANAGER_HEARTBEAT, DRIVE_EMCY = 0x700 + 0x7F, 0x081
# consumer time, and the allowance above it: 3 heartbeat periods of the manager (one can be
# in flight, the emulator's loop judges every 2 periods) plus guest stalls, as the bench's tests
BOUND_MS, SLACK_MS = 500, 100   # consumer time long enough that a loaded guest's stall does not trip it


def monitor() -> CanTransport:
    return open_bus(BusSpec("socketcan", "vcan0"), rcvbuf_bytes=32 << 20)


def test_cia402_lockstep_over_vcan_is_bit_identical_to_sim(vcan0: str, spawn: Any,
                                                           tmp_path: Path) -> None:
    """The whole Part A run, both cases (20000 cycles each), against `hil sim --actuator
    cia402` (the same PDO scaling and encoder quantisation in process)."""
    assert SC.steps == 20000
    n = SC.steps
    for i, case in enumerate(SC.cases):
        e, c, er, cr, ref = lockstep_pair(spawn, tmp_path, ["part-a", *CIA], i,
                                          lambda: run_case(SC, case, make_controller(SC)),
                                          controller_wait_s=600, emulator_wait_s=30)
        assert_bit_identical(e, c, ref, n, i)
        assert cr["cycles"] == n and cr["exit_code"] == 0
        # the clean end: quick stop to Switch on disabled, NMT pre-operational
        assert er["drive_state"] == "SWITCH_ON_DISABLED" and er["nmt"]["drive"] == "PRE-OPERATIONAL"
        assert er["bad_rpdos"] == 0 and er["heartbeat_timeouts"] == 0, er
        print(f"case {i}: SYNC repeats {er['sync_repeats']}, out of order {er['syncs_out_of_order']}")


def test_cia402_drive_fault_stops_the_controller(vcan0: str, spawn: Any, tmp_path: Path) -> None:
    emu = spawn("emulate", "part-a", *CIA, "--mode", "lockstep", "--fault-at-sample", "300",
                "--report", str(tmp_path / "e.json"), name="emulator")
    ctl = spawn("control", "part-a", *CIA, "--no-log", "--mode", "lockstep", "--steps", "2000",
                "--report", str(tmp_path / "c.json"), name="controller")
    assert ctl.wait(120) == 1, ctl.output()
    assert emu.wait(30) == 0, emu.output()
    c, e = report(tmp_path / "c.json"), report(tmp_path / "e.json")
    assert c["cycles"] == 300 and "drive fault" in c["reason"] and "0x2310" in c["reason"]
    assert "drive fault" in ctl.output()
    assert e["drive_state"] == "FAULT" and e["error_code"] == "0x2310" and e["emcy_sent"] == 1


def _fault_after_kill(spawn: Any, tmp: Path) -> tuple[float | None, Any]:
    """SIGKILL the controller mid-run -> ms from its last heartbeat to the drive's EMCY 0x8130
    (None when a machine stall tripped the consumer before the kill)."""
    emu = spawn("emulate", "part-a", *CIA, "--mode", "realtime", "--rt-priority", "60",
                "--report", str(tmp / "e.json"), name="emulator")
    ctl = spawn("control", "part-a", *CIA, "--no-log", "--mode", "realtime", "--steps", "100000",
                "--heartbeat-consumer-ms", str(BOUND_MS), "--sensor-timeout-ms", "1000",
                "--peer-timeout-ms", "1000", "--rt-priority", "50",
                "--skip-limit", "0",   # the drive's consumer is the point, not the 1 kHz rate
                "--report", str(tmp / "c.json"), name="controller")
    mon = monitor()
    seen: list[RxFrame] = []

    def wait_for(pred: Any, timeout_s: float) -> RxFrame:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            f = mon.recv(0.1)
            if f is not None:
                seen.append(f)
                if pred(f):
                    return f
        raise AssertionError(f"the expected frame never came; ids "
                             f"{sorted({f.arbitration_id for f in seen})}\n{emu.output()}\n"
                             f"{ctl.output()}")

    def running(child: Any) -> bool:
        try:
            child.wait(0)
        except TimeoutError:
            return True
        return False

    try:
        beats = 0
        while beats < 50:      # the loop runs: 50 heartbeats of the manager (0.5 s)
            f = wait_for(lambda f: f.arbitration_id in (MANAGER_HEARTBEAT, DRIVE_EMCY), 60)
            if f.arbitration_id == DRIVE_EMCY or not running(ctl):
                break          # a machine stall tripped a timeout before the kill
            beats += 1
        if beats < 50:
            ctl.kill()
            return None, emu
        ctl.signal(signal.SIGKILL)
        ctl.wait(10)
        emcy = wait_for(lambda f: f.arbitration_id == DRIVE_EMCY, 5)
    finally:
        mon.close()
    code, register = struct.unpack_from("<HB", emcy.data)
    assert code == 0x8130 and register & 0x10, (hex(code), register)
    last_hb = max(f.stamp_ns for f in seen if f.arbitration_id == MANAGER_HEARTBEAT)
    return (emcy.stamp_ns - last_hb) / 1e6, emu


def test_controller_killed_drive_faults_within_the_consumer_time(vcan0: str, spawn: Any,
                                                                 tmp_path: Path) -> None:
    tmp = tmp_path
    delay_ms, emu = _fault_after_kill(spawn, tmp)
    if delay_ms is None:
        emu.kill()
    assert delay_ms is not None, f"the drive faulted before the kill (a stall over {BOUND_MS} ms)"
    print(f"last manager heartbeat -> EMCY 0x8130: {delay_ms:.3f} ms (consumer {BOUND_MS} ms)")
    assert BOUND_MS <= delay_ms <= BOUND_MS + SLACK_MS, delay_ms
    # the drive ramps the torque to zero and stays in Fault; it ends 2 consumer times later
    assert emu.wait(30) == 1, emu.output()
    e = report(tmp / "e.json")
    assert e["drive_state"] == "FAULT" and e["error_code"] == "0x8130"
    assert "manager lost" in e["reason"] and e["heartbeat_timeouts"] == 1


def test_probe_finds_the_emulated_nodes_over_vcan(vcan0: str, spawn: Any, tmp_path: Path) -> None:
    emu = spawn("emulate", "part-a", *CIA, "--mode", "lockstep", name="emulator")
    time.sleep(1.0)
    probe = spawn("actuator", "probe", "--bus", "socketcan:vcan0", "--json", name="probe")
    try:
        assert probe.wait(60) == 0, probe.output()
        doc = json.loads(probe.output().strip().splitlines()[-1])
        nodes = {n["node_id"]: n for n in doc["nodes"]}
        assert set(nodes) == {1, 2}
        assert nodes[1]["profile"] == 402 and nodes[1]["product_code"] == "0x00000402"
        assert nodes[1]["cia402_state"].startswith("SWITCH_ON_DISABLED")
        assert nodes[2]["profile"] == 406 and nodes[1]["nmt_state"] == "PRE-OPERATIONAL"
        one = spawn("actuator", "probe", "--bus", "socketcan:vcan0", "--node-id", "2", name="one")
        assert one.wait(60) == 0, one.output()
        assert "1 node(s) answered" in one.output() and "hil emulated angle encoder" in one.output()
    finally:
        emu.signal(signal.SIGTERM)
    assert emu.wait(30) == 0, emu.output()


def test_demo_with_cia402_over_vcan(vcan0: str, tmp_path: Path) -> None:
    """`hil demo --actuator cia402` (issue 9): both cases in lockstep over vcan0, bit-identical
    to the in-process run with the same PDO scaling and encoder counts."""
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "hil", "demo", *CIA, "--mode", "lockstep", "--set",
                        "duration_s=0.5", "--json", "--no-log", "--keep", str(tmp_path)],
                       cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(r.stdout)
    assert doc["ok"] and doc["bus"].startswith("socketcan:vcan0")
    assert [run["bit_identical"] for run in doc["runs"]] == [True, True]
    assert [run["controller"]["lateness_us"]["n"] for run in doc["runs"]] == [500, 500]
    emu = json.loads((tmp_path / "case0-lockstep-emulator.json").read_text())
    assert emu["actuator"] == "cia402" and emu["drive_state"] == "SWITCH_ON_DISABLED"


def test_compare_over_vcan_with_cia402_gives_the_lockstep_numbers(vcan0: str, tmp_path: Path
                                                                  ) -> None:
    """`hil compare --bus socketcan:vcan0 --actuator cia402` (issue 9): an emulator and a
    controller process per case, the same numbers as `--lockstep --actuator cia402`."""
    import subprocess
    import sys
    args = [*CIA, "--controller", "afwnc", "--scenario", "fig-3", "--duration", "0.3", "--json"]

    def compare(*extra: str) -> dict[str, Any]:
        r = subprocess.run([sys.executable, "-m", "hil", "compare", *extra, *args], cwd=tmp_path,
                           capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
        return dict(json.loads(r.stdout))

    bus = compare("--bus", "socketcan:vcan0", "--out", str(tmp_path / "bus"))
    local = compare("--lockstep", "--out", str(tmp_path / "local"))
    assert bus["run"]["mode"] == "bus" and bus["run"]["bus"] == "socketcan:vcan0"
    assert len(bus["rows"]) == len(local["rows"]) == 2          # no limit, 50 N
    for ra, rb in zip(bus["rows"], local["rows"]):
        for key in ("controller", "case", "force_limit_n", "max_abs_u", "ise_10s", "iae_10s",
                    "settling_time_s", "overshoot_rad"):
            assert ra[key] == rb[key], (key, ra[key], rb[key])
