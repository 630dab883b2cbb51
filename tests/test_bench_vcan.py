"""The bench over a real SocketCAN vcan0: emulator and controller as separate OS processes.

Marked ``vcan``: on a host without vcan0 these run inside the User-Mode-Linux guest
(tests/conftest.py). The processes are forked from the test process and run
``hil.cli.main(argv)`` — the same code as ``hil emulate`` / ``hil control`` — so each costs
no interpreter start-up (about 2.5 s in the guest); they share nothing but the bus. A third
socket on vcan0 (the monitor) sees every frame with its kernel timestamp.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.config import load_scenario, make_controller
from hil.lockstep import run_case
from hil.drives.bench import FOREIGN_SENDER, TxSeq
from hil.guest import realtime_period_s
from hil.protocol import (
    COMMAND_ID,
    PLANT_STATUS_ID,
    SENSOR_ID,
    Command,
    Fault,
    Mode,
    NodeState,
    Heartbeat,
    decode,
    encode_command,
)
from hil.transport import BusSpec, CanTransport, RxFrame, open_bus

pytestmark = [pytest.mark.vcan, pytest.mark.slow]   # two processes over vcan in the guest; whole Part A runs

SC = load_scenario("part-a")
# the real-time pairs run at the period they hold here: the scenario's 1 ms on a host with
# vcan, 5 ms inside the UML guest (hil.guest.GUEST_REALTIME_PERIOD_S)
PERIOD_S = realtime_period_s(SC.period_s)
PERIOD_MS = PERIOD_S * 1e3


def bits(a: Any) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


MONITOR_RT_PRIORITY = 40   # below both nodes (controller 50, plant 60)


@pytest.fixture(autouse=True)
def _ordinary_scheduling_after() -> Iterator[None]:
    yield
    with contextlib.suppress(OSError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def monitor() -> CanTransport:
    """A third socket on vcan0, the test's own. Called after the nodes are forked: it puts the
    test process at SCHED_FIFO 40 where allowed (put back after the test). When a 1 kHz pair
    saturates the guest's one vCPU, a starved SCHED_OTHER task (this monitor, at normal
    priority) makes the kernel's fair server take up to 50 ms a second from the real-time
    tasks: measured, the plant's worst tick lateness was then 50.0 ms and a 50 ms watchdog
    tripped in 1 of 3 runs."""
    with contextlib.suppress(OSError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(MONITOR_RT_PRIORITY))
    return open_bus(BusSpec("socketcan", "vcan0"), rcvbuf_bytes=32 << 20)


def drain(mon: CanTransport) -> list[RxFrame]:
    frames = []
    while (f := mon.poll(time.monotonic_ns())) is not None:
        frames.append(f)
    return frames


def wait_for(mon: CanTransport, pred: Any, timeout_s: float, seen: list[RxFrame],
             *children: Any) -> RxFrame:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        f = mon.recv(0.1)
        if f is not None:
            seen.append(f)
            if pred(f):
                return f
    ids = sorted({f.arbitration_id for f in seen})
    logs = "\n".join(f"--- {c.argv[0]} (rc {c.rc}) ---\n{c.output()}" for c in children)
    raise AssertionError(f"the expected frame never came; ids seen {ids}\n{logs}")


def report(path: Path) -> dict[str, Any]:
    return dict(json.loads(path.read_text()))


# where a test is about something else, a stall of the shared machine (hundreds of ms for the
# one-vCPU guest under load) must not end the run first: the longest timeouts allowed
STALL_TOLERANT_EMULATOR = ["--watchdog-ms", "100", "--peer-timeout-ms", "2000"]
STALL_TOLERANT_CONTROLLER = ["--sensor-timeout-ms", "2000", "--peer-timeout-ms", "2000",
                             "--on-actuator-fault", "wait"]


def period_args(period_s: float = PERIOD_S) -> list[str]:
    return [] if period_s == SC.period_s else ["--set", f"period_s={period_s!r}"]


def realtime_pair(spawn: Any, tmp: Path, *, steps_c: int, emulator: list[str] = (),
                  controller: list[str] = (), period_s: float = PERIOD_S) -> tuple[Any, Any]:
    emu = spawn("emulate", "part-a", *period_args(period_s), "--mode", "realtime", "--steps", "0",
                "--report", str(tmp / "e.json"), *emulator, name="emulator")
    # --skip-limit 0: these tests are about the timeouts and the frames; the skip limit has its
    # own tests on a simulated clock (tests/test_bench_runners.py)
    ctl = spawn("control", "part-a", *period_args(period_s), "--no-log", "--mode", "realtime",
                "--steps", str(steps_c), "--skip-limit", "0", "--report", str(tmp / "c.json"),
                *controller, name="controller")
    return emu, ctl


def test_vcan0_is_socketcan(vcan0: str) -> None:
    out = subprocess.run(["ip", "-details", "link", "show", vcan0], capture_output=True,
                         text=True, check=True).stdout
    assert " vcan " in out or "\n    vcan" in out


def test_a_coarse_wait_is_one_blocking_read_stamped_by_the_kernel(vcan0: str) -> None:
    """recv(coarse=True) on SocketCAN (the SYNC-driven emulator's wait): a frame sent while it
    waits comes back with its kernel stamp as its rx time (no clock read), a frame waiting is
    returned at once, and with nothing to read it gives None only after its timeout."""
    import threading

    from hil.transport import BusSpec, open_bus

    rx, tx = open_bus(BusSpec("socketcan", vcan0)), open_bus(BusSpec("socketcan", vcan0))
    try:
        t0 = time.monotonic_ns()
        assert rx.recv(0.05, coarse=True) is None
        assert time.monotonic_ns() - t0 >= 50_000_000     # never early; a kernel tick late at most
        timer = threading.Timer(0.2, lambda: tx.send(0x123, b"\x01\x02"))
        timer.start()
        try:
            got = rx.recv(5.0, coarse=True)
        finally:
            timer.join()
        after = time.monotonic_ns()
        assert got is not None and (got.arbitration_id, got.data) == (0x123, b"\x01\x02")
        assert got.rx_ns == got.stamp_ns and t0 + 200_000_000 <= got.stamp_ns <= after
        tx.send(0x124, b"\x03")
        time.sleep(0.01)
        t1 = time.monotonic_ns()
        again = rx.recv(5.0, coarse=True)
        assert again is not None and again.data == b"\x03" and time.monotonic_ns() - t1 < 1e9
        assert rx.stats.rx_frames == 2
    finally:
        rx.close()
        tx.close()


# ------------------------------------------------------------------------------- lockstep

def test_lockstep_over_vcan_is_bit_identical_to_the_simulation(vcan0: str, spawn: Any,
                                                               tmp_path: Path) -> None:
    """The whole Part A run: both cases, 20 s each = 20000 cycles each."""
    assert SC.steps == 20000
    for i, case in enumerate(SC.cases):
        e_npz, c_npz = tmp_path / f"e{i}.npz", tmp_path / f"c{i}.npz"
        # case 1 without PLANT_TRUTH (logging only: it must not change a command; it saves a
        # frame and a controller wake per cycle, the guest's dearest resource)
        truth = [] if i == 0 else ["--no-truth"]
        emu = spawn("emulate", "part-a", "--case", str(i), "--mode", "lockstep", *truth,
                    "--trace", str(e_npz), "--report", str(tmp_path / f"e{i}.json"), name="emulator")
        ctl = spawn("control", "part-a", "--no-log", "--mode", "lockstep", "--trace", str(c_npz),
                    "--report", str(tmp_path / f"c{i}.json"), name="controller")
        t0 = time.perf_counter()
        ref = run_case(SC, case, make_controller(SC))
        t1 = time.perf_counter()
        assert ctl.wait(300) == 0, ctl.output()
        assert emu.wait(30) == 0, emu.output()
        print(f"case {i}: simulation {t1 - t0:.1f} s, over vcan {time.perf_counter() - t0:.1f} s")
        e, c = np.load(e_npz), np.load(c_npz)
        assert len(e["u"]) == len(c["u"]) == SC.steps
        # what the plant applied (decoded from COMMAND frames) == the simulation, bit for bit
        assert np.array_equal(bits(e["u"]), bits(ref.u)), f"case {i}: commands differ"
        assert np.array_equal(bits(np.c_[e["x1"], e["x2"]]), bits(ref.x))
        # what the controller saw (decoded SENSOR) and computed == the simulation
        assert np.array_equal(bits(c["y"]), bits(ref.y))
        assert np.array_equal(bits(c["u"]), bits([d.u_n for d in ref.diagnostics]))
        er, cr = report(tmp_path / f"e{i}.json"), report(tmp_path / f"c{i}.json")
        assert er["rejected"] == {} and cr["rejected"] == {}
        assert cr["cycles"] == SC.steps
        assert er["commands"] == SC.steps + cr["commands_resent"]  # a re-sent SENSOR gets its answer again
        assert "timing summary:" in ctl.output() and "bus socketcan:vcan0" in ctl.output()


# ------------------------------------------------------------------------------- real time

def test_realtime_10000_cycles_lose_no_frame(vcan0: str, spawn: Any, tmp_path: Path) -> None:
    # at the scenario's 1 kHz even in the guest: the heaviest load on the bus, and where the
    # guest cannot hold that rate it overruns, which loses no frame either.
    # A stall of the machine longer than the watchdog trips it (a safe reaction, reported
    # below): the controller then holds (--on-actuator-fault wait) and keeps answering, so
    # every frame can still be counted; the heartbeat supervision gets the same 2 s
    emu, ctl = realtime_pair(
        spawn, tmp_path, steps_c=10000, period_s=SC.period_s,
        emulator=["--watchdog-ms", "100", "--rt-priority", "60", "--peer-timeout-ms", "2000"],
        controller=["--sensor-timeout-ms", "2000", "--rt-priority", "50", "--peer-timeout-ms", "2000",
                    "--on-actuator-fault", "wait"])
    assert ctl.wait(120) == 0, ctl.output()
    time.sleep(0.2)
    emu.signal(signal.SIGTERM)
    assert emu.wait(30) == 0, emu.output()
    c, e = report(tmp_path / "c.json"), report(tmp_path / "e.json")
    out = ctl.output()
    print(out)
    print(emu.output())
    assert c["reason"] == "completed 10000 slots"
    assert c["cycles"] + c["held_cycles"] + c["skipped_slots"] >= 10000   # overruns skip slots; all counted
    # no frame lost: every COMMAND sent arrived, no counter gap on either stream, nothing
    # dropped by a transport, and nothing rejected
    # + the held cycles' answers and the SAFE_STOP commands at the end
    commands_sent = c["cycles"] + c["held_cycles"] + 3
    assert e["commands"] == commands_sent
    assert c["rejected"] == {} and e["rejected"] == {}
    for r in (c, e):
        assert r["transport"]["tx_dropped"] == 0 and r["transport"]["rx_errors"] == {}
        assert r["transport"]["rx_dropped"] == {}
    # (a stall of the whole machine longer than the watchdog would trip it: a safe reaction
    # that loses no frame, so it is reported here, not asserted)
    print(f"watchdog trips {e['watchdog_trips']}, final plant state {e['state']}/{e['fault']}")
    # the timing summary is there
    for word in ("timing summary:", "wake lateness", "median", "p99 ", "p99.9", "max",
                 "overruns", "frames rejected"):
        assert word in out, word
    assert c["lateness_us"]["n"] == c["cycles"]


# The two bound tests below measure from the monitor's kernel timestamps (when the frames were
# on the bus), never from the test's own clock. The guest is pinned to one host CPU at
# nice -20 (tests/conftest.py), so ordinary load cannot starve it. The lower bound is the timeout itself;
# the upper bound is sized from the run's own measurements: the timeout, plus the node's
# period (it checks once per tick), plus the worst wake-up lateness that node recorded of its
# own ticks in this run (a tick that woke X ms late cannot react before then), plus two periods
# for the tick's own work and the frame's way to the monitor.
BOUND_MS = 50


def _is_status(f: RxFrame, fault: Fault) -> bool:
    if f.arbitration_id != PLANT_STATUS_ID:
        return False
    st = decode(f.arbitration_id, f.data)
    return isinstance(st, Heartbeat) and st.fault is fault


def _upper_ms(node_report: dict[str, Any]) -> float:
    lateness = node_report["lateness_us"]
    assert lateness is not None and lateness["n"] > 0, node_report
    return BOUND_MS + 3 * PERIOD_MS + lateness["max"] / 1e3


def test_sigkill_controller_watchdog_safe_state_within_bound(vcan0: str, spawn: Any,
                                                             tmp_path: Path) -> None:
    """SIGKILL the controller mid-run: the plant's status says SAFE_STOP/WATCHDOG_TIMEOUT within
    the bound after the last COMMAND on the bus; the fault stays latched until a REARM."""
    emu, ctl = realtime_pair(spawn, tmp_path, steps_c=100000,
                             emulator=["--watchdog-ms", str(BOUND_MS), "--rt-priority", "60"],
                             controller=["--sensor-timeout-ms", "1000", "--rt-priority", "50",
                                         "--on-actuator-fault", "wait"])   # an early trip: retried
    mon = monitor()
    seen: list[RxFrame] = []
    try:
        for _ in range(500):   # the loop runs: 500 commands seen
            wait_for(mon, lambda f: f.arbitration_id == COMMAND_ID, 30, seen, emu, ctl)
        early = [f for f in seen if _is_status(f, Fault.WATCHDOG_TIMEOUT)]
        assert not early, ("the watchdog tripped while the controller was running (a command was "
                           f"more than {BOUND_MS} ms late):\n{emu.output()}\n{ctl.output()}")
        ctl.signal(signal.SIGKILL)
        ctl.wait(10)
        trip = wait_for(mon, lambda f: _is_status(f, Fault.WATCHDOG_TIMEOUT), 5, seen, emu)
        last_cmd = max(f.stamp_ns for f in seen if f.arbitration_id == COMMAND_ID)
        delay_ms = (trip.stamp_ns - last_cmd) / 1e6
        st = decode(trip.arbitration_id, trip.data)
        assert isinstance(st, Heartbeat) and st.state is NodeState.SAFE_STOP

        # the fault stays latched: RUN commands from a new controller are ignored ...
        seq = TxSeq()

        def send(mode: Mode, force: float = 0.0) -> None:
            r = encode_command(Command(force, mode, 0, seq.take(COMMAND_ID)))
            assert mon.send(r.arbitration_id, r.data)

        for _ in range(30):
            send(Mode.RUN, 5.0)
            time.sleep(0.002)
        time.sleep(0.05)
        statuses = [decode(f.arbitration_id, f.data) for f in drain(mon)
                    if f.arbitration_id == PLANT_STATUS_ID]
        assert statuses and all(s.state is NodeState.SAFE_STOP and s.fault is Fault.WATCHDOG_TIMEOUT
                                for s in statuses)  # type: ignore[union-attr]
        # ... until an explicit REARM
        send(Mode.REARM)
        ready = wait_for(mon, lambda f: f.arbitration_id == PLANT_STATUS_ID and
                         decode(f.arbitration_id, f.data).state is NodeState.READY,  # type: ignore[union-attr]
                         2, [], emu)
        assert decode(ready.arbitration_id, ready.data).fault is Fault.NONE  # type: ignore[union-attr]
    finally:
        mon.close()
        emu.signal(signal.SIGTERM)
    assert emu.wait(30) == 0, emu.output()
    e = report(tmp_path / "e.json")
    upper = _upper_ms(e)
    print(f"last COMMAND -> PLANT_STATUS(SAFE_STOP, WATCHDOG_TIMEOUT): {delay_ms:.3f} ms "
          f"(watchdog {BOUND_MS} ms; bound {upper:.1f} ms from the emulator's own worst tick "
          f"lateness {e['lateness_us']['max'] / 1e3:.2f} ms)")
    assert BOUND_MS <= delay_ms <= upper, (delay_ms, upper)
    assert e["ignored_while_latched"] >= 1
    # REARM arms the watchdog again (READY): if the stop takes longer than 50 ms it trips
    # again; either way the last status on the clean stop says SAFE_STOP
    assert e["watchdog_trips"] in (1, 2) and e["state"] == "SAFE_STOP"


def test_controller_safe_stop_when_sensor_frames_stop(vcan0: str, spawn: Any,
                                                      tmp_path: Path) -> None:
    """SIGKILL the emulator mid-run: the controller sends SAFE_STOP within the bound after the
    last SENSOR it can have seen, and exits 1 with SENSOR_TIMEOUT."""
    emu, ctl = realtime_pair(spawn, tmp_path, steps_c=100000,
                             emulator=["--watchdog-ms", "100", "--rt-priority", "60"],
                             controller=["--sensor-timeout-ms", str(BOUND_MS), "--rt-priority", "50"])
    mon = monitor()
    seen: list[RxFrame] = []
    try:
        for _ in range(300):
            wait_for(mon, lambda f: f.arbitration_id == COMMAND_ID, 30, seen, emu, ctl)
        early = [f for f in seen if f.arbitration_id == COMMAND_ID
                 and decode(f.arbitration_id, f.data).mode is Mode.SAFE_STOP]  # type: ignore[union-attr]
        assert not early, ("the sensor timeout fired while the emulator was running (a SENSOR was "
                           f"more than {BOUND_MS} ms late):\n{emu.output()}\n{ctl.output()}")
        emu.signal(signal.SIGKILL)
        emu.wait(10)
        stop = wait_for(mon, lambda f: f.arbitration_id == COMMAND_ID and
                        decode(f.arbitration_id, f.data).mode is Mode.SAFE_STOP,  # type: ignore[union-attr]
                        5, seen, ctl)
    finally:
        mon.close()
    # a SENSOR that arrived after the controller drained its socket in the deciding cycle
    # cannot have been seen: take the last one at least one period before the decision
    last_sensor = max(f.stamp_ns for f in seen
                      if f.arbitration_id == SENSOR_ID and f.stamp_ns <= stop.stamp_ns - PERIOD_MS * 1e6)
    # the controller's last ordinary COMMAND: the slot after it decided. Its report's lateness
    # covers the slots it recorded, not the deciding one (the loop ends there), so that slot's
    # own delay is read from the bus: the gap from the last ordinary COMMAND to the SAFE_STOP.
    last_run = max(f.stamp_ns for f in seen if f.arbitration_id == COMMAND_ID
                   and f.stamp_ns < stop.stamp_ns
                   and decode(f.arbitration_id, f.data).mode is Mode.RUN)  # type: ignore[union-attr]
    delay_ms = (stop.stamp_ns - last_sensor) / 1e6
    ran_on_ms = (last_run - last_sensor) / 1e6
    decision_late_ms = max(0.0, (stop.stamp_ns - last_run) / 1e6 - PERIOD_MS)
    assert ctl.wait(10) == 1
    c = report(tmp_path / "c.json")
    assert c["fault"] == "SENSOR_TIMEOUT" and "sensor timeout" in c["reason"]
    upper = _upper_ms(c)
    print(f"last SENSOR -> COMMAND(SAFE_STOP): {delay_ms:.3f} ms (sensor timeout {BOUND_MS} ms); "
          f"last ordinary COMMAND {ran_on_ms:.3f} ms after it; the deciding slot woke "
          f"{decision_late_ms:.2f} ms late; bound {upper:.1f} ms + that, from the controller's own "
          f"worst recorded wake lateness {c['lateness_us']['max'] / 1e3:.2f} ms")
    # no ordinary command after the deadline, and the stop at the first slot past it
    assert ran_on_ms <= upper, (ran_on_ms, upper)
    # lower side: the bus monitor cannot know exactly which SENSOR the controller drained last
    # (frames waiting across an overrun), so allow two periods of ambiguity there
    assert BOUND_MS - 2 * PERIOD_MS <= delay_ms <= upper + decision_late_ms, (delay_ms, upper, decision_late_ms)


def test_corrupt_commands_are_rejected_and_counted(vcan0: str, spawn: Any, tmp_path: Path) -> None:
    """A few corrupted COMMANDs (under the bad-frame limit): both nodes count them, run on."""
    emu, ctl = realtime_pair(spawn, tmp_path, steps_c=3000, emulator=STALL_TOLERANT_EMULATOR,
                             controller=STALL_TOLERANT_CONTROLLER)
    mon = monitor()
    seen: list[RxFrame] = []
    try:
        wait_for(mon, lambda f: f.arbitration_id == COMMAND_ID, 30, seen, emu, ctl)
        time.sleep(0.3)
        for i in range(5):                                   # corrupted CRC, 20 ms apart
            good = wait_for(mon, lambda f: f.arbitration_id == COMMAND_ID, 5, seen)
            assert mon.send(COMMAND_ID, bytes([good.data[0] ^ 0xA5]) + good.data[1:])
            time.sleep(0.02)
    finally:
        mon.close()
    assert ctl.wait(60) == 0, ctl.output()
    time.sleep(0.1)
    emu.signal(signal.SIGTERM)
    assert emu.wait(30) == 0, emu.output()
    c, e = report(tmp_path / "c.json"), report(tmp_path / "e.json")
    print("emulator rejected:", e["rejected"], "controller rejected:", c["rejected"])
    assert e["rejected"].get("BAD_CRC") == 5 and c["rejected"].get("BAD_CRC") == 5
    assert c["reason"] == "completed 3000 slots" and e["supervision"] == []


def test_replayed_command_stops_the_controller_as_a_second_sender(vcan0: str, spawn: Any,
                                                                    tmp_path: Path) -> None:
    """A COMMAND the controller did not send (a replay: a second sender of its stream) stops
    it at once with the reason; the plant counts the replay and ends latched by the
    controller's SAFE_STOP."""
    emu, ctl = realtime_pair(spawn, tmp_path, steps_c=100000, emulator=STALL_TOLERANT_EMULATOR,
                             controller=STALL_TOLERANT_CONTROLLER)
    mon = monitor()
    seen: list[RxFrame] = []
    try:
        wait_for(mon, lambda f: f.arbitration_id == COMMAND_ID, 30, seen, emu, ctl)
        time.sleep(0.2)
        good = wait_for(mon, lambda f: f.arbitration_id == COMMAND_ID, 5, seen)
        assert mon.send(COMMAND_ID, good.data)
        assert ctl.wait(30) == 1, ctl.output()
    finally:
        mon.close()
    time.sleep(0.1)
    emu.signal(signal.SIGTERM)
    assert emu.wait(30) == 0, emu.output()
    c, e = report(tmp_path / "c.json"), report(tmp_path / "e.json")
    assert c["rejected"].get(FOREIGN_SENDER) == 1 and c["fault"] == "BAD_FRAME_LIMIT"
    assert "another sender" in c["reason"] and "Traceback" not in ctl.output()
    assert e["rejected"].get("STALE_COUNTER", 0) >= 1
    # latched by the controller's SAFE_STOP (fault NONE), or by its watchdog if a stall of the
    # machine delayed that stop past 100 ms
    assert e["state"] == "SAFE_STOP" and e["fault"] in ("NONE", "WATCHDOG_TIMEOUT")


def test_second_controller_on_the_bus_is_detected(vcan0: str, spawn: Any, tmp_path: Path) -> None:
    """Issue 16: two `hil control` on one vcan0 with one `hil emulate`: the first to see the
    other's COMMAND or CONTROLLER_STATUS stops with that reason; the other then stops too
    (it sees the second sender as well, or the plant that the first one's SAFE_STOP latched):
    both exit 1, none runs on."""
    emu = spawn("emulate", "part-a", *period_args(), "--mode", "realtime", "--steps", "0",
                "--watchdog-ms", "100", "--report", str(tmp_path / "e.json"), name="emulator")
    ctls = [spawn("control", "part-a", *period_args(), "--no-log", "--mode", "realtime", "--skip-limit", "0",
                  "--steps", "100000",
                  "--report", str(tmp_path / f"c{i}.json"), name=f"controller{i}") for i in range(2)]
    rcs = [c.wait(60) for c in ctls]
    emu.signal(signal.SIGTERM)
    assert emu.wait(30) == 0, emu.output()
    reasons = []
    for i, rc in enumerate(rcs):
        c = report(tmp_path / f"c{i}.json")
        print(f"controller {i}: rc {rc}, {c['reason']}, rejected {c['rejected']}")
        assert rc == 1 and "Traceback" not in ctls[i].output()
        reasons.append(c["reason"])
    # the other one may stop first for another reason (the latched plant; or, when a stall of
    # the machine outlasts its default 5-period sensor timeout, that)
    assert any("another sender" in r for r in reasons)
    e = report(tmp_path / "e.json")
    assert e["state"] == "SAFE_STOP"


def test_flood_of_random_frames_trips_the_bad_frame_limit_on_both_nodes(
        vcan0: str, spawn: Any, tmp_path: Path) -> None:
    """Issue 16: random 8-byte payloads on the COMMAND id at about 1 kHz (what `cangen vcan0
    -I 101 -L 8 -g 1` sends): both nodes latch BAD_FRAME_LIMIT; the controller stops, exit 1."""
    emu, ctl = realtime_pair(spawn, tmp_path, steps_c=100000, emulator=STALL_TOLERANT_EMULATOR,
                             controller=STALL_TOLERANT_CONTROLLER)
    mon = monitor()
    seen: list[RxFrame] = []
    rng = np.random.default_rng(16)
    try:
        wait_for(mon, lambda f: f.arbitration_id == COMMAND_ID, 30, seen, emu, ctl)
        time.sleep(0.2)
        for _ in range(300):
            mon.send(COMMAND_ID, rng.integers(0, 256, 8, dtype=np.uint8).tobytes())
            time.sleep(0.001)
        assert ctl.wait(30) == 1, ctl.output()
    finally:
        mon.close()
    time.sleep(0.1)
    emu.signal(signal.SIGTERM)
    assert emu.wait(30) == 0, emu.output()
    c, e = report(tmp_path / "c.json"), report(tmp_path / "e.json")
    print("controller:", c["reason"], "| emulator:", e["supervision"])
    assert c["fault"] == "BAD_FRAME_LIMIT" and "rejected frames within 100 ms" in c["reason"]
    assert any(t.startswith("BAD_FRAME_LIMIT") for t in e["supervision"])
    assert e["state"] == "SAFE_STOP"


@pytest.fixture
def tbf(vcan0: str) -> Any:
    cmd = ["tc", "qdisc", "add", "dev", vcan0, "root", "tbf", "rate", "100kbit", "burst",
           "1600", "limit", "3000"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        pytest.fail(f"{' '.join(cmd)}: {r.stderr.strip()} (sch_tbf must be loaded)")
    yield
    subprocess.run(["tc", "qdisc", "del", "dev", vcan0, "root"], check=False)


def test_enobufs_is_counted_and_both_processes_keep_running(tbf: Any, spawn: Any,
                                                             tmp_path: Path) -> None:
    # tbf queues up to 3000 bytes (~190 frames, ~240 ms at 100 kbit/s): frames arrive late,
    # so the timeouts are long here; the point is that nothing crashes or stops.
    # The plant's watchdog (at most 100 ms) trips on frames that late: the controller holds
    # (--on-actuator-fault wait) and keeps sending; the peer supervision is off (the frames
    # tbf drops make counter gaps, rejected frames, by the hundred).
    off = ["--peer-timeout-ms", "0", "--bad-frame-limit", "1000000"]
    emu, ctl = realtime_pair(spawn, tmp_path, steps_c=2000,
                             emulator=["--watchdog-ms", "100", *off],
                             controller=["--sensor-timeout-ms", "2000", "--start-timeout-s", "20",
                                         "--on-actuator-fault", "wait", *off])
    rc = ctl.wait(60)
    time.sleep(0.1)
    emu.signal(signal.SIGTERM)
    erc = emu.wait(30)
    c, e = report(tmp_path / "c.json"), report(tmp_path / "e.json")
    print("controller send errors:", c["transport"]["tx_errors"], "dropped",
          c["transport"]["tx_dropped"], "| emulator send errors:", e["transport"]["tx_errors"],
          "dropped", e["transport"]["tx_dropped"])
    print("controller:", c["reason"], "cycles", c["cycles"], "overruns", c["overruns"],
          "| emulator ticks", e["ticks"], "overruns", e["overruns"], "skipped", e["skipped_slots"])
    assert "Traceback" not in ctl.output() + emu.output()
    assert rc == 0 and c["reason"] == "completed 2000 slots"      # ran to its end
    assert erc == 0 and e["reason"] == "stopped by SIGTERM"
    assert e["transport"]["tx_errors"].get("ENOBUFS", 0) > 0
    assert c["transport"]["tx_errors"].get("ENOBUFS", 0) > 0
    assert e["ticks"] + e["skipped_slots"] >= 2000    # its loop kept going (overruns counted)


# ------------------------------------------------------------------------------- demo

def test_demo_over_vcan(vcan0: str, tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "hil", "demo", "--mode", "lockstep", "--set",
                        "duration_s=0.5", "--json", "--keep", str(tmp_path)], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(r.stdout)
    assert doc["ok"] and doc["bus"].startswith("socketcan:vcan0")
    assert [run["bit_identical"] for run in doc["runs"]] == [True, True]
    assert [p["ise"] for p in doc["paper_table_3"]] == [0.0084, 0.0149, 0.0198]
    assert doc["runs"][0]["controller"]["lateness_us"]["n"] == 500


# ------------------------------------------------------------------------------- recording

def test_lockstep_control_log_reads_back_and_replays_bit_identically(vcan0: str, spawn: Any,
                                                                    tmp_path: Path) -> None:
    """hil control records by default: 1 s of lockstep over vcan0 -> cycles, frames, replay."""
    from logs.reader import read_cycles, read_frames
    from logs.replay import replay

    sc = load_scenario("part-a", ["duration_s=1"])
    log, c_npz = tmp_path / "control.mcap", tmp_path / "c.npz"
    emu = spawn("emulate", "part-a", "--set", "duration_s=1", "--case", "0", "--mode", "lockstep",
                "--report", str(tmp_path / "e.json"), name="emulator")
    ctl = spawn("control", "part-a", "--set", "duration_s=1", "--mode", "lockstep", "--log",
                str(log), "--trace", str(c_npz), name="controller")
    assert ctl.wait(120) == 0, ctl.output()
    assert emu.wait(30) == 0, emu.output()
    assert f"log {log}" in ctl.output()
    cyc = read_cycles(log)
    c = np.load(c_npz)
    assert len(cyc["u_n"]) == sc.steps == len(c["u"])
    assert np.array_equal(bits(cyc["u_n"]), bits(c["u"]))
    fr = read_frames(log)
    ids = set(np.unique(fr["arbitration_id"]).tolist())
    assert SENSOR_ID in ids and COMMAND_ID in ids
    r = replay(log)
    assert r.identical and r.cycles_compared == sc.steps, r.first_difference
