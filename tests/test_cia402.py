"""CiA 402 over CANopen, in one process on python-can's virtual bus.

The emulated drive and encoder (hil.drives.cia402.runners.run_axis) run in a thread on their
own virtual bus object; the other side is either the project's manager (the cia402 Drive in
the controller node's runners) or an independent CANopen manager written with the `canopen`
library alone from CiA 301/402 (``test_independent_manager...``): it uses nothing of
hil.drives but the shipped EDS files' paths.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import canopen
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.config import load_scenario, make_controller
from hil.drives import cia402_params, controller_drive, link_of
from hil.drives.cia402 import profile as P
from hil.drives.cia402.pdo import PdoLayout
from hil.drives.cia402.runners import AxisParams, AxisRun, run_axis
from hil.drives.cia402.scaling import Cia402Params, angle_to_counts, counts_to_angle
from hil.errors import ConfigError
from hil.lockstep import run_case
from hil.nodes import controller as cn
from hil.nodes.common import RunMode
from hil.signals import StopFlag
from plant_emulator.emulation import Emulation

SC = load_scenario("part-a", ["actuator.kind='cia402'"])
DRIVE, ENC = 1, 2
S = P.DriveState


def cia_drive(**kw: Any) -> Any:
    """The controller-side cia402 drive of the scenario, for lockstep."""
    return controller_drive(SC.actuator, SC.period_s, 100, sensor=SC.sensor, lockstep=True, **kw)


def bits(a: Any) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


@contextmanager
def emulated_axis(open_bus: Callable[..., Any], *, case: int = 0, fault_at: int | None = None,
                  keep_trace: bool = True) -> Iterator[dict[str, Any]]:
    """The emulator's loop in a thread; yields {'run': AxisRun} (filled in when it ends)."""
    t = open_bus()
    stop = StopFlag()
    ready = threading.Event()
    out: dict[str, Any] = {}

    def body() -> None:
        out["run"] = run_axis(t, Emulation(SC.plant, SC.sensor, SC.period_s),
                              tuple(SC.cases[case].x0), cia402_params(SC.actuator),
                              AxisParams(round(SC.period_s * 1e9), fault_at_sample=fault_at, lockstep=True,
                                         keep_trace=keep_trace),
                              stop=stop, ready=ready.set)

    th = threading.Thread(target=body, daemon=True)
    th.start()
    assert ready.wait(10)
    try:
        yield out
    finally:
        th.join(5)
        stop.set("test end")
        th.join(10)
        t.close()


# ------------------------------------------------------------------------------ pure parts

def test_eds_files_load_with_the_canopen_library() -> None:
    od = canopen.import_od(str(P.DRIVE_EDS), DRIVE)
    for index in (0x1000, 0x1001, 0x1016, 0x1017, 0x1018, 0x1400, 0x1600, 0x1800, 0x1A00,
                  0x6040, 0x6041, 0x6060, 0x6064, 0x606C, 0x6071, 0x6072, 0x6076, 0x6087, 0x6502):
        assert index in od, hex(index)
    assert od[0x1000].default & 0xFFFF == 402
    assert od[0x6502].default & P.SUPPORTS_CST
    for index in (0x6040, 0x6041, 0x6064, 0x606C, 0x6071):
        assert od[index].pdo_mappable, hex(index)
    enc = canopen.import_od(str(P.ENCODER_EDS), ENC)
    assert enc[0x1000].default & 0xFFFF == 406
    assert enc[0x6004].pdo_mappable and enc[0x1800][1].default == 0x180 + ENC


def test_state_machine_table() -> None:
    """Every controlword transition of CiA 402's table, and the refusals around it."""
    T = P.transition
    assert T(S.SWITCH_ON_DISABLED, P.CW_SHUTDOWN, 0) == (S.READY_TO_SWITCH_ON, 2)
    assert T(S.READY_TO_SWITCH_ON, P.CW_SWITCH_ON, 0) == (S.SWITCHED_ON, 3)
    assert T(S.SWITCHED_ON, P.CW_ENABLE_OPERATION, 0) == (S.OPERATION_ENABLED, 4)
    assert T(S.OPERATION_ENABLED, P.CW_DISABLE_OPERATION, 0) == (S.SWITCHED_ON, 5)
    assert T(S.SWITCHED_ON, P.CW_SHUTDOWN, 0) == (S.READY_TO_SWITCH_ON, 6)
    assert T(S.READY_TO_SWITCH_ON, P.CW_QUICK_STOP, 0) == (S.SWITCH_ON_DISABLED, 7)
    assert T(S.READY_TO_SWITCH_ON, P.CW_DISABLE_VOLTAGE, 0) == (S.SWITCH_ON_DISABLED, 7)
    assert T(S.OPERATION_ENABLED, P.CW_SHUTDOWN, 0) == (S.READY_TO_SWITCH_ON, 8)
    assert T(S.OPERATION_ENABLED, P.CW_DISABLE_VOLTAGE, 0) == (S.SWITCH_ON_DISABLED, 9)
    assert T(S.SWITCHED_ON, P.CW_DISABLE_VOLTAGE, 0) == (S.SWITCH_ON_DISABLED, 10)
    assert T(S.SWITCHED_ON, P.CW_QUICK_STOP, 0) == (S.SWITCH_ON_DISABLED, 10)
    assert T(S.OPERATION_ENABLED, P.CW_QUICK_STOP, 0) == (S.QUICK_STOP_ACTIVE, 11)
    assert T(S.QUICK_STOP_ACTIVE, P.CW_DISABLE_VOLTAGE, 0) == (S.SWITCH_ON_DISABLED, 12)
    assert T(S.FAULT, P.CW_FAULT_RESET, 0) == (S.SWITCH_ON_DISABLED, 15)
    # no edge, no reset; enable is refused from Switch on disabled; 16 is not allowed (option 2)
    assert T(S.FAULT, P.CW_FAULT_RESET, P.CW_FAULT_RESET) == (S.FAULT, None)
    assert T(S.SWITCH_ON_DISABLED, P.CW_ENABLE_OPERATION, 0) == (S.SWITCH_ON_DISABLED, None)
    assert T(S.QUICK_STOP_ACTIVE, P.CW_ENABLE_OPERATION, 0) == (S.QUICK_STOP_ACTIVE, None)
    for state in S:   # the statusword of every state decodes back to it
        assert P.decode_statusword(P.statusword(state)) is state


@settings(max_examples=300, deadline=None)
@given(cw=st.integers(0, 0xFFFF), torque=st.integers(-0x8000, 0x7FFF),
       sw=st.integers(0, 0xFFFF), pos=st.integers(-2**31, 2**31 - 1),
       counter=st.integers(0, 255), counts=st.integers(0, 2**32 - 1))
def test_pdo_layouts_match_the_library_bit_for_bit(cw: int, torque: int, sw: int, pos: int,
                                                   counter: int, counts: int) -> None:
    """The compiled layout packs and unpacks exactly as the canopen PDO map does."""
    drive = canopen.RemoteNode(DRIVE, str(P.DRIVE_EDS))
    enc = canopen.RemoteNode(ENC, str(P.ENCODER_EDS))
    rpdo = drive.rpdo.map[1]
    rpdo.add_variable(P.CONTROLWORD)
    rpdo.add_variable(P.TARGET_TORQUE)
    tpdo = drive.tpdo.map[1]
    for index in (P.STATUSWORD, P.POSITION_ACTUAL, P.SAMPLE_COUNTER):
        tpdo.add_variable(index)
    epdo = enc.tpdo.map[1]
    epdo.add_variable(P.ENC_POSITION)
    for m, cob in ((rpdo, 0x201), (tpdo, 0x181), (epdo, 0x182)):
        m.cob_id = cob
    r = PdoLayout.of(rpdo)
    rpdo[0].raw, rpdo[1].raw = cw, torque
    assert r.pack(cw, torque) == bytes(rpdo.data)
    assert r.unpack(bytes(rpdo.data)) == (cw, torque)
    t = PdoLayout.of(tpdo)
    data = t.pack(sw, pos, counter)
    tpdo.data = bytearray(data)
    assert (tpdo[0].raw, tpdo[1].raw, tpdo[2].raw) == t.unpack(data) == (sw, pos, counter)
    e = PdoLayout.of(epdo)
    epdo[0].raw = counts
    assert e.pack(counts) == bytes(epdo.data)


def test_scaling_and_its_errors() -> None:
    assert counts_to_angle(angle_to_counts(-0.3, 131072), 131072) == pytest.approx(-0.3, abs=5e-5)
    assert counts_to_angle(131071, 131072) < 0   # the upper half of a turn is negative
    with pytest.raises(ConfigError, match="pulley_radius_m"):
        Cia402Params(pulley_radius_m=0.0)
    with pytest.raises(ConfigError, match="must differ"):
        Cia402Params(drive_node_id=3, encoder_node_id=3)
    with pytest.raises(ConfigError, match="counts_per_rev"):
        link_of(SC.actuator, load_scenario("part-a", ["sensor.counts_per_rev=0"]).sensor)
    p = Cia402Params()
    assert p.force_limit_n == pytest.approx(1200.0) and p.force_resolution_n == pytest.approx(0.4)


# ------------------------------------------------------------------------------ lockstep

def test_an_untraced_axis_counts_its_samples_and_keeps_no_per_sample_list(virtual_bus: Any) -> None:
    """keep_trace off (a soak's emulator: flat memory over an hour) keeps no trace; the run and
    its sample count are the same."""
    n = 300
    with emulated_axis(virtual_bus, keep_trace=False) as emu:
        t = virtual_bus()
        run = cn.run_lockstep(t, make_controller(SC), cn.ControllerParams(
            RunMode.LOCKSTEP, SC.period_s, n, 2_000_000_000), drive=cia_drive())
        t.close()
    ref = run_case(SC, SC.cases[0], make_controller(SC), steps=n)
    er: AxisRun = emu["run"]
    assert run.exit_code == 0 and er.axis is not None, run.reason
    assert np.array_equal(bits(run.u), bits([d.u_n for d in ref.diagnostics]))
    assert er.axis.samples == n and er.axis.trace.u == [] and er.axis.trace.x1 == []


def test_lockstep_over_the_virtual_bus_is_bit_identical_to_sim(virtual_bus: Any) -> None:
    """The manager in the controller node's lockstep runner against the emulated axis; the
    whole run over the vcan0 of the guest is tests/test_cia402_vcan.py."""
    n = 1500
    with emulated_axis(virtual_bus) as emu:
        t = virtual_bus()
        drive = cia_drive()
        run = cn.run_lockstep(t, make_controller(SC), cn.ControllerParams(
            RunMode.LOCKSTEP, SC.period_s, n, 2_000_000_000), drive=drive)
        t.close()
    ref = run_case(SC, SC.cases[0], make_controller(SC), steps=n)
    assert run.exit_code == 0, run.reason
    er: AxisRun = emu["run"]
    assert er.axis is not None and er.reason.startswith("stopped by the manager")
    assert np.array_equal(bits(run.y), bits(ref.y))
    assert np.array_equal(bits(run.u), bits([d.u_n for d in ref.diagnostics]))
    assert np.array_equal(bits(er.axis.trace.u), bits(ref.u))   # one period per set-point
    assert np.array_equal(bits(np.c_[er.axis.trace.x1[:n], er.axis.trace.x2[:n]]), bits(ref.x))
    # the clean end: quick stop to Switch on disabled, then NMT pre-operational
    assert er.axis.drive.state is S.SWITCH_ON_DISABLED
    assert er.axis.drive.node.nmt.state == "PRE-OPERATIONAL"


def test_drive_fault_stops_the_controller_with_the_reason(virtual_bus: Any) -> None:
    with emulated_axis(virtual_bus, fault_at=200) as emu:
        t = virtual_bus()
        drive = cia_drive()
        run = cn.run_lockstep(t, make_controller(SC), cn.ControllerParams(
            RunMode.LOCKSTEP, SC.period_s, 1000, 2_000_000_000), drive=drive)
        t.close()
    assert run.exit_code == 1
    assert "drive fault" in run.reason and "0x2310" in run.reason, run.reason
    assert len(run.u) == 200            # no step after the faulted sample
    er = emu["run"]
    assert er.axis.drive.state is S.FAULT and er.axis.drive.error_code == P.ERR_OVERCURRENT
    assert er.axis.drive.counters.emcy_sent == 1


def test_explicit_rearm_during_a_run_resets_the_fault_and_re_enables(virtual_bus: Any) -> None:
    """`hil control --on-actuator-fault wait` + SIGUSR1 with --actuator cia402: the drive faults
    at sample 200, the controller holds (quick stop in RPDO1, no step); 20 held samples later
    the operator re-arms: the controlword gets a rising edge of bit 7 (fault reset), then
    Shutdown and Enable operation, the drive reports Operation enabled and control resumes.
    The RPDOs are read off the bus by a monitor and decoded with struct (CiA 402: controlword
    u16 + target torque i16), not with the project's PDO layouts."""
    import struct
    n, fault_at, wait = 600, 200, 20
    rearm = StopFlag()
    events: list[tuple[str, str, int, int]] = []
    with emulated_axis(virtual_bus, fault_at=fault_at) as emu:
        mon = virtual_bus()
        t = virtual_bus()
        drive = cia_drive()
        safe_sent = [0]
        quick_stop = drive.safe_setpoint

        def counted(sample: int) -> Any:     # the operator's SIGUSR1, 20 held samples in
            safe_sent[0] += 1
            if safe_sent[0] == wait:
                rearm.set("SIGUSR1")
            return quick_stop(sample)

        drive.safe_setpoint = counted
        run = cn.run_lockstep(t, make_controller(SC), cn.ControllerParams(
            RunMode.LOCKSTEP, SC.period_s, n, 2_000_000_000,
            on_actuator_fault=cn.OnActuatorFault.WAIT),
            drive=drive, events=lambda *e: events.append(e), rearm=rearm)
        t.close()
        rpdo = [f.data for f in iter(lambda: mon.recv(0.0), None) if f.arbitration_id == 0x200 + DRIVE]
        mon.close()
    assert run.exit_code == 0, run.reason
    assert run.reason == f"completed {n} cycles"
    assert [e[0] for e in events] == ["ACTUATOR_FAULT", "HOLD", "REARM", "REARMED"], events
    assert safe_sent[0] >= wait and run.held > wait
    cycles = list(run.cycle)            # the cycles the controller stepped: none while held
    assert cycles[:fault_at] == list(range(fault_at)) and len(cycles) == n - run.held
    resumed = cycles[fault_at]
    assert resumed == fault_at + run.held and cycles[fault_at:] == list(range(resumed, n))
    cws = [struct.unpack("<Hh", d)[0] for d in rpdo]
    # fault reset: bit 7 rises once, from a controlword without it, while the drive is in Fault
    edges = [i for i in range(1, len(cws)) if cws[i] & 0x80 and not cws[i - 1] & 0x80]
    assert len(edges) == 1, [hex(c) for c in cws]
    i = edges[0]
    assert cws[i - 1] == P.CW_QUICK_STOP                 # held with quick stop until the re-arm
    after = cws[i + 1:]
    assert P.CW_SHUTDOWN in after                        # Switch on disabled -> Ready to switch on
    j = after.index(P.CW_SHUTDOWN)
    assert after[j + 1] == P.CW_ENABLE_OPERATION and set(after[j + 1:]) == {P.CW_ENABLE_OPERATION}
    dev = emu["run"].axis.drive
    tr = dev.transitions
    k = tr.index(13)                                     # the injected fault ...
    assert tr[k:k + 5] == [13, 14, 15, 2, 4], tr         # ... reaction done, reset, shutdown, enable
    assert dev.error_code == 0 and dev.state is S.SWITCH_ON_DISABLED   # the clean end
    # after the re-arm the drive applies torque again: the last set-points are not zero
    assert any(struct.unpack("<Hh", d)[1] != 0 for d in rpdo[-50:])


def test_bring_up_refuses_a_faulted_drive_without_rearm(virtual_bus: Any) -> None:
    from hil.drives.cia402.manager import DriveError
    with emulated_axis(virtual_bus) as emu:
        t = virtual_bus()
        # fault the drive by SDO (its test hook) with an independent client first
        net = canopen.Network(t.bus)
        node = net.add_node(DRIVE, str(P.DRIVE_EDS))
        net.connect()
        node.sdo[P.INJECT_FAULT].raw = P.ERR_OVERCURRENT
        net.notifier.stop(2.0)
        net.notifier = None
        node.remove_network()
        drive = cia_drive()
        with pytest.raises(DriveError, match="Fault, error code 0x2310.*re-arm"):
            drive.bring_up(t, 0)
        drive.mgr.close()
        rearmed = cia_drive(rearm=True)
        rearmed.bring_up(t, 0)
        assert rearmed.status().state.name == "RUNNING"
        rearmed.bring_down(t, time.monotonic_ns() + 2_000_000_000)
        t.close()
    assert 15 in emu["run"].axis.drive.transitions   # the fault reset


# ------------------------------------------------------------------------------ independent manager

def test_independent_manager_talks_to_the_emulated_drive_and_encoder(virtual_bus: Any) -> None:
    """A CANopen manager written with the `canopen` library alone (CiA 301 services, CiA 402
    state machine from the standard): nothing of hil.drives but the EDS paths."""
    with emulated_axis(virtual_bus) as emu:
        t = virtual_bus()
        net = canopen.Network(t.bus)
        drive = net.add_node(DRIVE, str(P.DRIVE_EDS))
        enc = net.add_node(ENC, str(P.ENCODER_EDS))
        emcys: list[Any] = []
        drive.emcy.add_callback(emcys.append)
        net.connect()
        try:
            _independent_session(net, drive, enc, emcys)
        finally:
            net.disconnect()
    assert emu["run"].axis.drive.counters.emcy_sent >= 2


def sync_and_wait(net: canopen.Network, counter: int, *maps: Any) -> None:
    """SYNC with a counter, then wait until every TPDO map in maps has received anew."""
    before = [m.timestamp for m in maps]
    net.sync.transmit(counter)
    deadline = time.monotonic() + 2
    while any(m.timestamp == b for m, b in zip(maps, before)):
        assert time.monotonic() < deadline, "no TPDO after SYNC"
        time.sleep(0.002)


def _independent_session(net: canopen.Network, drive: Any, enc: Any, emcys: list[Any]) -> None:
    # NMT: reset -> boot-up -> pre-operational (heartbeat carries 0x7F)
    drive.nmt.state = "RESET"
    drive.nmt.wait_for_bootup(5)
    enc.nmt.state = "RESET"
    enc.nmt.wait_for_bootup(5)
    drive.sdo[0x1017].raw = 10
    enc.sdo[0x1017].raw = 10
    assert drive.nmt.wait_for_heartbeat(2) == "PRE-OPERATIONAL"
    # SDO upload: identity and device type
    assert drive.sdo[0x1000].raw & 0xFFFF == 402 and enc.sdo[0x1000].raw & 0xFFFF == 406
    assert drive.sdo[0x1018][2].raw == 0x402 and enc.sdo[0x1018][2].raw == 0x406
    assert "servo drive" in drive.sdo[0x1008].raw
    assert enc.sdo[0x6001].raw == SC.sensor.counts_per_rev
    # PDO remapping by SDO: TPDO1 = statusword + velocity, RPDO1 = controlword + torque
    drive.tpdo.read()
    drive.rpdo.read()
    tp = drive.tpdo[1]
    tp.clear()
    tp.add_variable(0x6041)
    tp.add_variable(0x606C)
    tp.trans_type = 1
    tp.enabled = True
    drive.tpdo[2].enabled = False
    drive.tpdo.save()
    assert drive.sdo[0x1A00][0].raw == 2 and drive.sdo[0x1A00][2].raw == 0x606C0020
    rp = drive.rpdo[1]
    rp.clear()
    rp.add_variable(0x6040)
    rp.add_variable(0x6071)
    rp.trans_type = 1
    rp.enabled = True
    drive.rpdo.save()
    enc.tpdo.read()
    enc.tpdo[1].trans_type = 1
    enc.tpdo[1].enabled = True
    enc.tpdo.save()
    drive.sdo[0x6060].raw = 10
    with pytest.raises(canopen.SdoAbortedError):
        drive.sdo[0x6060].raw = 1        # profile position: not supported by this drive
    drive.nmt.state = "STOPPED"       # heartbeats go on and say so
    assert drive.nmt.wait_for_heartbeat(2) == "STOPPED"
    drive.nmt.state = "OPERATIONAL"
    enc.nmt.state = "OPERATIONAL"
    assert drive.nmt.wait_for_heartbeat(2) == "OPERATIONAL"

    def sw_state() -> int:
        return drive.sdo[0x6041].raw

    def go(cw: int, mask: int, value: int) -> None:
        drive.sdo[0x6040].raw = cw
        sw = sw_state()
        assert sw & mask == value, f"controlword 0x{cw:02X}: statusword 0x{sw:04X}"

    # every controlword transition of the table, with the statusword masks of CiA 402
    SOD, RTSO, SO, OE, QSA, FLT = (0x4F, 0x40), (0x6F, 0x21), (0x6F, 0x23), (0x6F, 0x27), \
        (0x6F, 0x07), (0x4F, 0x08)
    assert sw_state() & SOD[0] == SOD[1]
    go(0x06, *RTSO)      # 2
    go(0x07, *SO)        # 3
    go(0x0F, *OE)        # 4
    go(0x07, *SO)        # 5
    go(0x06, *RTSO)      # 6
    go(0x02, *SOD)       # 7 (quick stop)
    go(0x06, *RTSO)
    go(0x00, *SOD)       # 7 (disable voltage)
    go(0x06, *RTSO)
    go(0x0F, *OE)        # 3 + 4 at once
    go(0x06, *RTSO)      # 8
    go(0x0F, *OE)
    go(0x00, *SOD)       # 9
    go(0x06, *RTSO)
    go(0x07, *SO)
    go(0x00, *SOD)       # 10 (disable voltage)
    go(0x06, *RTSO)
    go(0x07, *SO)
    go(0x02, *SOD)       # 10 (quick stop)
    go(0x06, *RTSO)
    go(0x0F, *OE)
    # cyclic: SYNC -> TPDOs; the target torque in the RPDO acts on the next SYNC
    def torque_on(counter: int) -> None:
        rp["Target torque"].raw = 3000          # the quick-stop ramp then takes 50 ms
        rp["Controlword"].raw = 0x0F
        rp.transmit()
        sync_and_wait(net, counter, tp, enc.tpdo[1])

    torque_on(1)
    assert tp["Statusword"].raw & 0x6F == 0x27
    assert enc.tpdo[1]["Position value"].raw == round(SC.cases[0].x0[0] / (2 * np.pi / 131072))
    assert drive.sdo[0x6077].raw == 3000         # torque actual
    go(0x02, *QSA)       # 11: quick stop active while the torque ramps at 0x6087
    deadline = time.monotonic() + 2
    while sw_state() & SOD[0] != SOD[1]:         # 12 (automatic): the ramp is done
        assert time.monotonic() < deadline, "the quick stop never completed"
        time.sleep(0.005)
    go(0x06, *RTSO)
    go(0x0F, *OE)
    torque_on(2)
    go(0x02, *QSA)
    go(0x00, *SOD)       # 12 (disable voltage)
    # EMCY on an injected fault (13 -> 14), latched; fault reset on the rising edge (15)
    go(0x06, *RTSO)
    go(0x0F, *OE)
    drive.sdo[0x2001].raw = 0x2310
    deadline = time.monotonic() + 2
    while not emcys and time.monotonic() < deadline:
        time.sleep(0.01)
    assert emcys and emcys[0].code == 0x2310 and emcys[0].register & 0x03 == 0x03
    assert sw_state() & FLT[0] == FLT[1]
    assert drive.sdo[0x1001].raw & 0x02 and drive.sdo[0x603F].raw == 0x2310
    go(0x0F, *FLT)       # latched: enable does nothing
    go(0x80, *SOD)       # 15
    assert drive.sdo[0x603F].raw == 0 and drive.sdo[0x1001].raw == 0
    while len(emcys) < 2 and time.monotonic() < deadline + 1:
        time.sleep(0.01)
    assert emcys[-1].code == 0x0000     # the EMCY "error reset"
    # heartbeat consumer: our heartbeat (id 0x7F) every 10 ms, then silence -> EMCY 0x8130
    drive.sdo[0x1016][1].raw = 0x7F << 16 | 60
    go(0x06, *RTSO)
    go(0x0F, *OE)
    task = net.send_periodic(0x77F, b"\x05", 0.01)
    time.sleep(0.3)
    assert sw_state() & OE[0] == OE[1]
    task.stop()
    t_stop = time.monotonic()
    while len(emcys) < 3 and time.monotonic() < t_stop + 2:
        time.sleep(0.005)
    assert emcys[-1].code == 0x8130 and emcys[-1].register & 0x10
    assert sw_state() & FLT[0] == FLT[1]
    # the session ends as the bench's manager ends it: NMT pre-operational
    drive.nmt.state = "PRE-OPERATIONAL"
    enc.nmt.state = "PRE-OPERATIONAL"


@pytest.mark.slow
def test_probe_finds_the_emulated_nodes(virtual_bus: Any) -> None:
    from hil.drives.cia402.probe import format_table, probe
    with emulated_axis(virtual_bus):
        t = virtual_bus()
        infos = probe(t.bus, listen_s=0.3)
        only = probe(t.bus, [ENC], listen_s=0.1)
        t.close()
    assert [i.node_id for i in infos] == [DRIVE, ENC]
    d, e = infos
    assert d.profile == 402 and d.product_code == "0x00000402" and d.cia402_state is not None
    assert d.cia402_state.startswith("SWITCH_ON_DISABLED") and d.nmt_state == "PRE-OPERATIONAL"
    assert e.profile == 406 and e.cia402_state is None and e.error_register == "0x00"
    assert [i.node_id for i in only] == [ENC]
    assert "hil emulated servo drive" in "\n".join(format_table(infos))


def test_probe_cli_errors_exit_2(capsys: Any) -> None:
    from hil.cli import main
    assert main(["actuator", "probe", "--bus", "virtual:x", "--node-id", "200"]) == 2
    assert "--node-id must be in 1..127, got 200" in capsys.readouterr().err


def test_readme_protocol_table_is_generated_from_the_eds() -> None:
    from pathlib import Path

    from hil.drives.cia402.describe import describe_cia402
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert describe_cia402() in readme, "README: re-run python -m hil.drives.cia402.describe"


class _LateTpdos:
    """The emulator's transport with every TPDO sent ``delay_s`` after the drive sent it, in
    the order it sent them (one sender thread: timer threads could reorder them under load)."""

    def __init__(self, inner: Any, delay_s: float) -> None:
        self.inner, self.delay_s = inner, delay_s
        self.queue: queue.SimpleQueue[tuple[float, int, bytes] | None] = queue.SimpleQueue()
        self.thread = threading.Thread(target=self._sender, daemon=True)
        self.thread.start()

    def _sender(self) -> None:
        while (item := self.queue.get()) is not None:
            at, can_id, data = item
            time.sleep(max(at - time.monotonic(), 0.0))
            self.inner.send(can_id, data)

    def send(self, can_id: int, data: bytes, deadline_ns: int | None = None) -> bool:
        if can_id & 0x780 in (0x180, 0x280, 0x380, 0x480):
            self.queue.put((time.monotonic() + self.delay_s, can_id, bytes(data)))
            return True
        return bool(self.inner.send(can_id, data, deadline_ns))

    def close(self) -> None:
        self.queue.put(None)
        self.thread.join(10)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


@pytest.mark.parametrize("delay", [0.0, 0.8, 1.2])
def test_realtime_takes_only_the_answer_to_this_slots_sync_as_fresh(virtual_bus: Any, delay: float) -> None:
    """A SYNC-paced real-time slot takes as fresh only the answer to its own SYNC: TPDOs stamped
    after that SYNC left, carrying its counter. The CiA 402 drive's SYNC leaves at the end of
    the cycle before, after the set-point (it acts at that SYNC), so a drive that answers 0.8
    period late is on time (before 2026-12-26 the SYNC left at the wake-up and such a loop was
    stale every cycle); 1.2 periods late, every answer comes after the next SYNC has left, and
    only the counter (0x2002) says it answers the one before: every slot is stale (a rule by
    arrival time alone would count them fresh). 50 ms periods: the margins (0.2 period) hold on
    a loaded machine."""
    sc = load_scenario("part-a", ["actuator.kind='cia402'", "period_s=0.05"])
    period_ns = round(sc.period_s * 1e9)
    emu_t = virtual_bus()
    wrapped = _LateTpdos(emu_t, delay * sc.period_s) if delay else emu_t
    stop, ready, out = StopFlag(), threading.Event(), {}
    th = threading.Thread(target=lambda: out.setdefault("run", run_axis(
        wrapped, Emulation(sc.plant, sc.sensor, sc.period_s), tuple(sc.cases[0].x0),
        cia402_params(sc.actuator), AxisParams(period_ns), stop=stop, ready=ready.set)), daemon=True)
    th.start()
    assert ready.wait(10)
    ctl_t = virtual_bus()
    n = 30
    params = cn.ControllerParams(RunMode.REALTIME, sc.period_s, n, 2_000_000_000)
    try:
        drive = controller_drive(sc.actuator, sc.period_s, params.max_gap_samples, sensor=sc.sensor)
        run = cn.run_realtime(ctl_t, make_controller(sc), params, drive=drive)
    finally:
        stop.set("test end")
        th.join(10)
        if isinstance(wrapped, _LateTpdos):
            wrapped.close()
        ctl_t.close()
        emu_t.close()
    assert run.exit_code == 0, run.reason
    stepped = len(run.u)
    assert stepped >= n - 5, (stepped, run.reason)
    if delay > 1:
        assert run.stale >= stepped - 3, (run.stale, stepped)
    else:
        assert run.stale <= 2, (run.stale, stepped)


def test_the_consumer_time_covers_a_slow_loops_heartbeat_and_a_shorter_one_is_refused() -> None:
    """The manager's heartbeat goes out in a cycle: every 10 ms, or every cycle of a slower loop.
    The real-time default consumer time is 50 ms or 3 such intervals; under 2 is a config error
    (the drive would fault on heartbeats that come on time)."""
    sc = load_scenario("part-a", ["actuator.kind='cia402'"])
    fast = controller_drive(sc.actuator, 0.001, 100, sensor=sc.sensor)
    slow = controller_drive(sc.actuator, 0.05, 100, sensor=sc.sensor)
    assert (fast.consumer_time_ms, slow.consumer_time_ms) == (50, 150)   # type: ignore[attr-defined]
    assert controller_drive(sc.actuator, 0.05, 100, sensor=sc.sensor,
                            heartbeat_timeout_ms=100).consumer_time_ms == 100   # type: ignore[attr-defined]
    with pytest.raises(ConfigError, match=r"--heartbeat-consumer-ms 60 .*50 ms"):
        controller_drive(sc.actuator, 0.05, 100, sensor=sc.sensor, heartbeat_timeout_ms=60)
