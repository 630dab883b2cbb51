"""One real-time campaign case on SocketCAN: ``hil emulate`` and ``hil control`` as two processes
(hil.bench.run_pair), the case's faults positioned by time since the first set-point frame (the
bench's COMMAND, or the actuator protocol's: hil.drives.wire_frames).

Bus and plant faults go to the emulator in the scenario file written for the case (it applies
them to its own traffic, hil.faults.bus); process and interface faults are applied here, by
PID, to the processes run_pair started (hil.faults.process). A monitor on the same bus (an
independent listener in this process) stamps the first set-point (t = 0 of every fault) and, on
the bench protocol, the first status frame in which each node reports its fault. Evidence: both --report JSON files,
both traces, the controller's MCAP log, the process outputs and exit codes, and a timeline
(ms since the first COMMAND). Times are all on the one monotonic clock of this machine (or
guest): bus stamps, the emulator's plant origin, the controller's end, the faults applied.
"""

from __future__ import annotations

import json
import math
import os
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import ConfigError
from hil.faults.process import ProcessFaults, plan
from hil.faults.spec import COMMON, KIND_PARAMS, PROCESS_KINDS, FaultSpec
from hil.nodes.common import STALL_NS, StallProbe

RT_WATCHDOG_MS = 100.0        # defaults of real-time cases: the plant's cap (hil.nodes.common) ...
RT_SENSOR_TIMEOUT_MS = 200.0  # ... and twice that for the controller; both far above the ~50 ms
                              # stalls seen in a loaded CI guest
SETTLE_MS = 500.0             # the emulator runs this long after the last timeout could expire
START_WAIT_S = 120.0          # both processes start and lock within this (a loaded guest is slow)
RT_PRIORITY = 50              # SCHED_FIFO of the controller and the plant when we are root
RUNNER_PRIORITY = 70          # the monitor and the fault timer, above both nodes (they must see
                              # the first COMMAND and apply a fault on time on one loaded vCPU)


# --------------------------------------------------------------------------- scenario file

def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ConfigError(f"cannot write {v!r} to a scenario file")


def toml_document(doc: dict[str, Any]) -> str:
    """A TOML document (every value inline) that tomllib reads back as ``doc``."""
    return "".join(f"{_toml_key(k)} = {_toml_value(v)}\n" for k, v in doc.items())


def fault_entry(f: FaultSpec) -> dict[str, Any]:
    """A [[fault]] table that parse_fault reads back as ``f`` (only the keys its kind takes)."""
    required, optional = KIND_PARAMS[f.kind]
    out: dict[str, Any] = {"kind": f.kind.value}
    for k in (*COMMON[1:], *required, *optional):
        v = getattr(f, k)
        if v is not None and not (k == "target" and not v):
            out[k] = v
    return out


# --------------------------------------------------------------------------- the monitor

@dataclass
class Monitor:
    """Listens on the case's bus: the first set-point frame (t = 0), and on the bench protocol the
    first fault each node reports, the last status of each and frames per id (stamps on the
    monotonic clock). Other protocols: t = 0 only (hil.drives.wire_frames); the nodes' own
    reports are the evidence of their states (a killed node's last state is not read off the bus)."""

    bus: str
    actuator: Any = None             # ActuatorConfig of the case (None: the bench's)
    first_command_ns: int | None = None
    plant_fault: tuple[int, str, str] | None = None        # (stamp, state, fault), first seen
    controller_stop: tuple[int, str, str] | None = None
    last_plant: tuple[str, str] | None = None
    last_controller: tuple[str, str] | None = None
    frames: dict[str, int] = field(default_factory=dict)
    rx_errors: int = 0
    probe: Any = None                # a StallProbe above both nodes: how long the machine stalled
    _stop: threading.Event = field(default_factory=threading.Event)
    _ready: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None
    error: str = ""

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="campaign-monitor", daemon=True)
        self._thread.start()
        self.probe = StallProbe(on_start=_runner_priority)
        self._ready.wait(10.0)
        if self.error:
            raise ConfigError(f"bus {self.bus}: {self.error}")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10.0)
            self.probe.close()

    def _run(self) -> None:
        import socket
        import struct

        from hil.drives import ActuatorConfig, ActuatorKind, wire_frames
        from hil.protocol import CONTROLLER_STATUS_ID, PLANT_STATUS_ID, Heartbeat, decode
        from hil.transport import CAN_EFF_FLAG, open_bus, parse_bus

        cfg = self.actuator or ActuatorConfig()
        bench = cfg.kind is ActuatorKind.BENCH
        fd = cfg.kind is ActuatorKind.MOTEUS
        start_id = wire_frames(cfg, lockstep=False).origin_id
        names = {start_id: "COMMAND" if bench else "setpoint"}
        if bench:
            names.update({PLANT_STATUS_ID: "PLANT_STATUS", CONTROLLER_STATUS_ID: "CONTROLLER_STATUS"})
        try:
            mon = open_bus(parse_bus(self.bus), rcvbuf_bytes=32 << 20, fd=fd, extended=fd)
            sock = getattr(mon, "_sock", None)

            def only(ids: Any) -> None:   # the kernel filters the rest (a one-vCPU guest is slow)
                if sock is not None:      # (no id at all: nothing more is read)
                    sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, b"".join(
                        struct.pack("=II", i, (0x1FFFFFFF if i & CAN_EFF_FLAG else 0x7FF) | CAN_EFF_FLAG)
                        for i in ids))
            only(names)
        except Exception as exc:   # reported by start()
            self.error = str(exc)
            self._ready.set()
            return
        _runner_priority()
        self._ready.set()
        try:
            while True:
                stopping = self._stop.is_set()
                f = mon.recv(0.0 if stopping else 0.1)
                if f is None:
                    if stopping:     # drained what the socket still held
                        break
                    continue
                i = f.arbitration_id
                name = names.get(i, hex(i))
                self.frames[name] = self.frames.get(name, 0) + 1
                if i == start_id and self.first_command_ns is None:
                    self.first_command_ns = f.stamp_ns
                    only((PLANT_STATUS_ID, CONTROLLER_STATUS_ID) if bench else ())  # the statuses from now on
                if i not in (PLANT_STATUS_ID, CONTROLLER_STATUS_ID) or not bench:
                    continue
                try:
                    st = decode(i, f.data)
                except Exception:    # a corrupted status (a fault of the case): counted, skipped
                    self.frames["undecodable"] = self.frames.get("undecodable", 0) + 1
                    continue
                if not isinstance(st, Heartbeat):
                    continue
                now = (st.state.name, st.fault.name)
                if i == PLANT_STATUS_ID:
                    self.last_plant = now
                    if self.plant_fault is None and st.fault.name != "NONE":
                        self.plant_fault = (f.stamp_ns, *now)
                else:
                    self.last_controller = now
                    if self.controller_stop is None and st.state.name in ("SAFE_STOP", "FAULT"):
                        self.controller_stop = (f.stamp_ns, *now)
        finally:
            self.rx_errors = sum(mon.stats.rx_errors.values())
            mon.close()


def _runner_priority() -> None:
    """This thread at RUNNER_PRIORITY (SCHED_FIFO) when we are root; else as it is."""
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        from hil.realtime import RealtimeSetupError, RtOptions, apply_rt
        try:
            apply_rt(RtOptions(RUNNER_PRIORITY))
        except RealtimeSetupError:
            pass            # the bounds hold less well; the evidence shows the stalls measured


# --------------------------------------------------------------------------- the case

@dataclass
class RtEvidence:
    """What a real-time case adds to the lockstep evidence (campaign.Observed.realtime)."""

    fault_start_ms: float | None = None          # the first fault, ms after the first COMMAND
    plant_fault_ms: float | None = None          # the plant latched, ms after the fault started
    controller_stop_ms: float | None = None      # the controller stopped controlling, the same
    angle_at_fault_rad: float | None = None      # |x1| at the plant's last sample before the fault
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    killed: list[str] = field(default_factory=list)
    crashes: list[str] = field(default_factory=list)
    log_readable: bool = False
    log_detail: str = ""
    timeline: list[tuple[float | None, str]] = field(default_factory=list)   # (ms after 1st COMMAND, what)
    applied: list[str] = field(default_factory=list)
    monitor: dict[str, Any] = field(default_factory=dict)
    stall_ms: float | None = None        # the worst stall of the machine the probe measured
    node_lateness_ms: dict[str, float | None] = field(default_factory=dict)   # each node's worst
    stall_limit_ms: float = math.inf     # the case's shortest timeout: a stall this long trips it
    outputs: dict[str, str] = field(default_factory=dict)   # files of the two processes' output


def rt_timeouts(c: Any) -> tuple[float, float, float]:
    """(watchdog, sensor timeout, peer heartbeat timeout) of a real-time case, ms. The heartbeat
    timeout defaults to twice the longer of the two, so what a case tests trips first."""
    wd = c.watchdog_ms or RT_WATCHDOG_MS
    st = c.sensor_timeout_ms or RT_SENSOR_TIMEOUT_MS
    return wd, st, c.peer_timeout_ms or 2 * max(wd, st)


def run_realtime_case(c: Any, sc: Any, work: Path, log: str | None,
                      make_observed: Callable[..., Any]) -> Any:
    """Run case c (scenario sc, its faults) as two processes, their files in ``work``;
    -> make_observed(**fields)."""
    from hil.bench import run_pair

    work.mkdir(parents=True, exist_ok=True)
    process_faults = [f for f in sc.faults if f.kind in PROCESS_KINDS]
    node_faults = [f for f in sc.faults if f.kind not in PROCESS_KINDS]
    doc = {k: v for k, v in sc.raw.items() if k != "fault"}
    if node_faults:
        doc["fault"] = [fault_entry(f) for f in node_faults]
    scen = work / "scenario.toml"
    scen.write_text(toml_document(doc))
    channel = c.bus.partition(":")[2]
    actions = plan(process_faults, channel)
    wd, st, peer = rt_timeouts(c)
    ramp_ms = 50.0
    period_ms = sc.period_s * 1e3
    rt = RT_PRIORITY if hasattr(os, "geteuid") and os.geteuid() == 0 else None
    if log is not None and Path(log).exists():
        Path(log).unlink()
    # no PLANT_TRUTH frames (the emulator's trace has the true state): a third less to read for
    # the controller on a slow guest
    emu_args = ["--no-truth", "--watchdog-ms", f"{wd:g}", "--ramp-ms", f"{ramp_ms:g}", "--peer-timeout-ms", f"{peer:g}"]
    ctl_args = ["--sensor-timeout-ms", f"{st:g}", "--peer-timeout-ms", f"{peer:g}", "--quiet",
                "--case", str(c.case), *(["--log", log] if log else ["--no-log"])]
    mon = Monitor(c.bus, sc.actuator)
    mon.start()
    faults: ProcessFaults | None = None
    settle_ns = round((max(wd, st, peer) + ramp_ms + SETTLE_MS) * 1e6)

    def while_running(emu: Any, ctl: Any) -> None:
        from hil.realtime import leave_realtime
        _runner_priority()
        try:
            wait_and_apply(emu, ctl)
        finally:
            leave_realtime()

    def wait_and_apply(emu: Any, ctl: Any) -> None:
        nonlocal faults
        faults = ProcessFaults({"plant": emu.pid, "controller": ctl.pid}, actions)
        give_up = time.monotonic() + START_WAIT_S
        while mon.first_command_ns is None:
            if emu.poll() is not None or ctl.poll() is not None or time.monotonic() > give_up:
                return
            time.sleep(0.01)
        origin = mon.first_command_ns
        faults.run(origin, alive=lambda: ctl.poll() is None or emu.poll() is None)
        # keep the plant running past the controller's end until its timeouts have had their say
        end_by = time.monotonic() + c.duration_s + 60.0
        while ctl.poll() is None and time.monotonic() < end_by:
            time.sleep(0.02)
        quiet_from = time.monotonic_ns()
        while emu.poll() is None and time.monotonic_ns() - quiet_from < settle_ns:
            time.sleep(0.02)

    try:
        pair = run_pair([str(scen)], c.case, "realtime", c.bus, work, steps=sc.steps,
                        rt_priority=rt, emulator_args=emu_args, controller_args=ctl_args,
                        timeout_s=c.duration_s + START_WAIT_S + 120.0, while_running=while_running)
    finally:
        mon.stop()
    return make_observed(**_observe(c, sc, pair, mon, faults, node_faults, log, work))


def _annotate(log: str, origin: int | None, period_ns: int, node_faults: list[FaultSpec],
              faults: ProcessFaults | None, emu: dict[str, Any], plant_ns: int | None) -> str:
    """Put what this runner saw into the controller's log as events (logs.annotate): each fault
    the emulator applies (at its scheduled start), each process or interface fault applied here,
    the plant's latch; the controller could not record them (stopped, killed, another process)."""
    from hil.errors import LogError
    from hil.faults.process import CONT, UP
    from logs.annotate import Annotation, add_events

    events = []
    if origin is not None:
        events += [Annotation(origin + f.window(period_ns, False)[0], "FAULT_START",
                              f"emulator: {f.describe()} (its scheduled start)", source="plant")
                   for f in node_faults]
    for a, at in (faults.done if faults is not None else ()):
        events.append(Annotation(at, "FAULT_END" if a.what in (CONT, UP) else "FAULT_START",
                                 f"{a.what} {a.target} (fault[{a.fault}])"))
    if plant_ns is not None:
        events.append(Annotation(plant_ns, "PLANT_FAULT", f"plant latched {emu.get('state', '?')} "
                                 f"{emu.get('fault', '?')}", source="plant"))
    if not events:
        return "no fault events to add"
    try:
        add_events(log, events, by="campaign")
    except (LogError, OSError) as exc:
        return f"the {len(events)} fault events could not be added to it: {exc}"
    return f"{len(events)} fault events added to it (hil.annotations)"


def _observe(c: Any, sc: Any, pair: Any, mon: Monitor, faults: ProcessFaults | None,
             node_faults: list[FaultSpec], log: str | None, work: Path) -> dict[str, Any]:
    emu, ctl = pair.emulator, pair.controller
    et, ct = pair.emulator_trace, pair.controller_trace
    period_ns = round(sc.period_s * 1e9)
    origin = mon.first_command_ns
    ev = RtEvidence(exit_codes={"plant": pair.emulator_rc, "controller": pair.controller_rc})
    def ms(at: int | None) -> float | None:
        return None if at is None or origin is None else round((at - origin) / 1e6, 3)
    # ---- when the faults started (the first one is t = 0 of the timing checks)
    starts: list[int] = []
    if origin is not None:
        for f in node_faults:
            start, _ = f.window(period_ns, False)
            starts.append(origin + start)
            ev.timeline.append((ms(origin + start), f"fault starts (emulator): {f.describe()}"))
    if faults is not None:
        for a, at in faults.done:
            ev.applied.append(f"{a.what} {a.target} at {ms(at)} ms")
            ev.timeline.append((ms(at), f"applied: {a.what} {a.target} (fault[{a.fault}])"))
            starts.append(at)
            if a.what == "SIGKILL":
                ev.killed.append(a.target)
        ev.applied += [f"not applied: {e}" for e in faults.errors]
    fault_ns = min(starts) if starts else None
    ev.fault_start_ms = ms(fault_ns)
    # ---- when each node reported its fault: its own record, else what the bus showed
    plant_ns = None
    if emu.get("latched_ns") is not None:   # the clock's time of the latch (CiA 402, moteus)
        plant_ns = int(emu["latched_ns"])
    elif "latched_at_s" in emu and emu.get("origin_ns") is not None and \
            (emu.get("fault") != "NONE" or emu.get("watchdog_trips")):   # moteus: a stop clears it
        plant_ns = emu["origin_ns"] + round(emu["latched_at_s"] * 1e9)
    if plant_ns is not None:
        ev.timeline.append((ms(plant_ns), f"plant latched {emu.get('state')} {emu.get('fault')} "
                                          "(its report)"))
    if mon.plant_fault is not None and (plant_ns is not None or not emu):
        ev.timeline.append((ms(mon.plant_fault[0]), f"PLANT_STATUS {mon.plant_fault[1]} "
                                                     f"{mon.plant_fault[2]} on the bus"))
        plant_ns = plant_ns if plant_ns is not None else mon.plant_fault[0]
    ctl_ns = None
    if ctl and not str(ctl.get("reason", "")).startswith("completed") and ctl.get("end_ns"):
        ctl_ns = int(ctl["end_ns"])
        ev.timeline.append((ms(ctl_ns), f"controller stopped: {ctl.get('reason')} (its report)"))
    if mon.controller_stop is not None:
        ev.timeline.append((ms(mon.controller_stop[0]), f"CONTROLLER_STATUS {mon.controller_stop[1]} "
                                                         f"{mon.controller_stop[2]} on the bus"))
        if ctl_ns is None and not ctl:
            ctl_ns = mon.controller_stop[0]
    if fault_ns is not None:
        ev.plant_fault_ms = None if plant_ns is None else round((plant_ns - fault_ns) / 1e6, 3)
        ev.controller_stop_ms = None if ctl_ns is None else round((ctl_ns - fault_ns) / 1e6, 3)
    ev.timeline.sort(key=lambda x: (x[0] is None, x[0] or 0.0))
    # ---- no crash: every process the campaign did not kill exited 0 or 1 without a traceback
    for who, rc, out in (("plant", pair.emulator_rc, pair.emulator_log),
                         ("controller", pair.controller_rc, pair.controller_log)):
        ev.outputs[who] = str(work / f"case{c.case}-realtime-{'emulator' if who == 'plant' else who}.log")
        if who in ev.killed:
            continue
        if rc not in (0, 1):
            ev.crashes.append(f"{who} exited {rc}")
        if "Traceback (most recent call last)" in out:
            ev.crashes.append(f"{who} printed a traceback")
    # ---- the controller's log reads back
    if log and "controller" not in ev.killed:
        try:
            from logs.reader import read_cycles, read_events
            cols = read_cycles(log)
            n = len(next(iter(cols.values()))) if cols else 0
            kinds = sorted({e.kind for e in read_events(log)})
            ev.log_readable, ev.log_detail = True, f"{n} cycles, events {', '.join(kinds) or 'none'}"
        except Exception as exc:
            ev.log_detail = f"{type(exc).__name__}: {exc}"
    elif log:
        ev.log_detail = "the controller was killed: its log has no footer"
    if log and Path(log).exists():
        ev.log_detail += "; " + _annotate(log, origin, period_ns, node_faults, faults, emu, plant_ns)
    worst, worst_at = (mon.probe.worst_ns, mon.probe.worst_at_ns) if mon.probe else (0, None)
    ev.stall_ms = round(worst / 1e6, 3)
    if worst_at is not None and worst >= STALL_NS:
        ev.timeline.append((ms(worst_at), f"the machine stalled {worst / 1e6:.1f} ms "
                                                 "(the stall probe woke that late)"))
        ev.timeline.sort(key=lambda x: (x[0] is None, x[0] or 0.0))
    for who, tr, key in (("plant", et, "lateness_ns"), ("controller", ct, None)):
        late = (np.asarray(tr.get(key, np.zeros(0)), dtype=np.int64) if key else
                np.asarray(tr.get("woke_ns", np.zeros(0)), dtype=np.int64)
                - np.asarray(tr.get("scheduled_ns", np.zeros(0)), dtype=np.int64))
        ev.node_lateness_ms[who] = round(int(late.max()) / 1e6, 3) if len(late) else None
    wd, st, _ = rt_timeouts(c)
    ev.stall_limit_ms = min(wd, st)
    ev.monitor = {"frames": dict(mon.frames), "rx_errors": mon.rx_errors,
                  "last_plant_status": mon.last_plant, "last_controller_status": mon.last_controller}
    # ---- the arrays and counters (lockstep's Observed fields)
    # the controlled run: the first sc.steps samples (the emulator ran on in its safe state until
    # it was stopped; its applied force stays whole for force_zero_after_ms)
    ts = np.asarray(et.get("t_s", np.zeros(0)), dtype=float)
    x1 = np.asarray(et.get("x1", np.zeros(0)), dtype=float)[:sc.steps]
    yd = np.array([sc.reference.derivatives(float(tk), 0)[0] for tk in ts[:len(x1)]])
    if ev.fault_start_ms is not None and len(x1):      # the plant's true angle
        k = int(np.searchsorted(ts[:len(x1)], ev.fault_start_ms / 1e3))
        ev.angle_at_fault_rad = abs(float(x1[k - 1])) if k else None
    elif fault_ns is not None and len(ct.get("y", ())):  # no plant trace (killed): the measured one
        k = int(np.searchsorted(np.asarray(ct["sensor_rx_ns"]), fault_ns))
        ev.angle_at_fault_rad = abs(float(ct["y"][k - 1])) if k else None
    plant_state, plant_fault = emu.get("state", ""), emu.get("fault", "NONE")
    ctl_state, ctl_fault = ctl.get("state", ""), ctl.get("fault", "NONE")
    notes = []
    if not emu and mon.last_plant:
        plant_state, plant_fault = mon.last_plant
        notes.append("plant: no report, its last PLANT_STATUS on the bus")
    if not ctl and mon.last_controller:
        ctl_state, ctl_fault = mon.last_controller
        notes.append("controller: no report, its last CONTROLLER_STATUS on the bus")
    # the trace index of the first sample at or after the latch (ticks may have been skipped)
    latched = None if "latched_at_s" not in emu else int(np.searchsorted(ts, emu["latched_at_s"]))
    completed = pair.controller_rc == 0 and str(ctl.get("reason", "")).startswith("completed")
    reason = (f"plant: {emu.get('reason', 'no report')} (exit {pair.emulator_rc}); controller: "
              f"{ctl.get('reason', 'no report')} (exit {pair.controller_rc})"
              + (f"; {'; '.join(notes)}" if notes else ""))
    affected = [x for x in emu.get("faults", []) if "affected" in x]
    return dict(
        name=c.name, reference=False, wall_s=0.0, completed=completed, reason=reason,
        samples=len(x1), x1=x1, e=x1 - yd, u_cmd=np.asarray(ct.get("u", np.zeros(0)), dtype=float),
        u_applied=np.asarray(et.get("u", np.zeros(0)), dtype=float), period_s=sc.period_s,
        plant_state=plant_state, plant_fault=plant_fault, controller_state=ctl_state,
        controller_fault=ctl_fault, watchdog_trips=int(emu.get("watchdog_trips", 0)),
        latched_at_sample=latched, rejected_plant=dict(emu.get("rejected", {})),
        rejected_controller=dict(ctl.get("rejected", {})),
        clamped=sum(emu.get("clamped", {}).values()) + sum(ctl.get("clamped", {}).values()),
        invalid_samples=int(emu.get("invalid_samples", 0)), affected=affected, log=log or "",
        realtime=ev)
