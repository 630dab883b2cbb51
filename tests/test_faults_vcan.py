"""Bus faults in real time on SocketCAN: `hil emulate` applies a scenario's [[fault]] entries to
its own traffic, positioned by time since the first COMMAND (tests marked vcan run in the
project's User-Mode-Linux guest when this kernel has no vcan0; see tests/conftest.py)."""

from __future__ import annotations

import json
import signal
import time
from importlib import resources
from pathlib import Path
from typing import Any

import pytest

from hil.protocol import COMMAND_ID, PLANT_STATUS_ID, SENSOR_ID, Fault, Heartbeat, NodeState, decode
from hil.transport import BusSpec, RxFrame, open_bus

pytestmark = [pytest.mark.vcan, pytest.mark.slow]   # fault injection over vcan in the guest

# The watchdog is 100 ms (the most hil emulate takes in real time), not the bench's 50 ms: a busy
# CI host stalls the whole guest for ~50 ms at times, which trips a 50 ms watchdog before the
# fault starts (a true trip, but not this test's). 250 Hz with gentler gains, as the shipped
# realtime campaign (hil/campaigns/realtime.toml says why): at 1 kHz both nodes at SCHED_FIFO in
# the one-vCPU guest of a loaded host left this test's own listener no CPU (the guest timed out).
WATCHDOG_MS, START_MS, DROP_MS, SLACK_MS, PERIOD_MS = 100, 1000, 500, 25, 4
LOOP = ["--set", f"period_s={PERIOD_MS / 1e3}", "--set", "controller.afwnc.controller_poles=[-15.0, -15.0]",
        "--set", "controller.afwnc.observer_poles=[-75.0, -75.0]"]


def _watchdog(f: RxFrame) -> bool:
    if f.arbitration_id != PLANT_STATUS_ID:
        return False
    st = decode(f.arbitration_id, f.data)
    return isinstance(st, Heartbeat) and st.fault is Fault.WATCHDOG_TIMEOUT


def test_realtime_command_loss_by_time_trips_the_watchdog_after_start_plus_watchdog(
        vcan0: str, spawn: Any, tmp_path: Path) -> None:
    scenario = tmp_path / "part-a-drop.toml"
    scenario.write_text(resources.files("hil").joinpath("scenarios", "part-a.toml").read_text()
                        + f'\n[[fault]]\nkind = "drop"\ntarget = "COMMAND"\nstart_s = {START_MS / 1e3}\n'
                          f'duration_s = {DROP_MS / 1e3}\n')
    mon = open_bus(BusSpec("socketcan", "vcan0"), rcvbuf_bytes=32 << 20)
    emu = spawn("emulate", str(scenario), *LOOP, "--no-truth", "--mode", "realtime", "--steps", "0",
                "--start-timeout-s", "120", "--watchdog-ms",
                str(WATCHDOG_MS), "--rt-priority", "60", "--report", str(tmp_path / "e.json"),
                name="emulator")
    ctl = spawn("control", "part-a", *LOOP, "--no-log", "--mode", "realtime", "--steps", "750",
                "--sensor-timeout-ms", "1000", "--rt-priority", "50", name="controller")
    seen: list[RxFrame] = []
    trip = None
    give_up = time.monotonic() + 120.0      # start-up in a loaded guest, then 1.5 s of run
    try:
        while trip is None:
            f = mon.recv(30.0)
            assert f is not None, f"no frame for 30 s\n{emu.output()}\n{ctl.output()}"
            assert time.monotonic() < give_up, (f"no WATCHDOG_TIMEOUT within 120 s\n{emu.output()}\n"
                                                f"{ctl.output()}")
            seen.append(f)
            if _watchdog(f):
                trip = f
        ctl.signal(signal.SIGTERM)
        ctl.wait(30)
    finally:
        mon.close()
        emu.signal(signal.SIGTERM)
    assert emu.wait(30) == 0, emu.output()
    first_cmd = min(f.stamp_ns for f in seen if f.arbitration_id == COMMAND_ID)
    sensors = sorted(f.stamp_ns for f in seen if f.arbitration_id == SENSOR_ID and f.stamp_ns >= first_cmd)
    stall_ms = max((b - a) / 1e6 for a, b in zip(sensors, sensors[1:]))   # the plant's own worst gap
    delay_ms = (trip.stamp_ns - first_cmd) / 1e6
    print(f"first COMMAND -> WATCHDOG_TIMEOUT: {delay_ms:.2f} ms (fault from {START_MS} ms, watchdog "
          f"{WATCHDOG_MS} ms, worst SENSOR gap {stall_ms:.2f} ms)")
    expected = START_MS + WATCHDOG_MS
    assert expected - 2 * PERIOD_MS <= delay_ms <= expected + max(SLACK_MS, stall_ms) + PERIOD_MS, delay_ms
    st = decode(trip.arbitration_id, trip.data)
    assert isinstance(st, Heartbeat) and st.state is NodeState.SAFE_STOP
    e = json.loads((tmp_path / "e.json").read_text())
    assert e["fault"] == "WATCHDOG_TIMEOUT" and e["watchdog_trips"] == 1
    drop = [x for x in e["faults"] if x.get("kind") == "drop"]
    # the drop acted on the commands until the trip; after it the controller stops commanding (it
    # safe-stops on the plant's SAFE_STOP), so the count is about
    # WATCHDOG_MS / PERIOD_MS, not DROP_MS / PERIOD_MS
    assert drop and 1 <= drop[0]["affected"] <= DROP_MS / PERIOD_MS, drop
