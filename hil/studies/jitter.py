"""Timing jitter, stage by stage, with the same period, priority and CPU in one run:

1. ``cyclictest``  the OS floor (Debian's rt-tests), its own histogram parsed;
2. ``bare``        the bench's fixed-rate loop with nothing in it (clock and schedule);
3. ``echo``        the controller loop (hil.nodes.controller.run_realtime, the real
                   controller) against a loop-back echo node: bus and codec, no plant;
4. ``closed``      the same loop against the plant emulator.

Each stage yields wake-lateness statistics (woke - due) and overruns; the two loop stages also
the sensor-to-command latency (the SENSOR's bus arrival stamp -> COMMAND sent) and its parts,
which add up to it cycle by cycle:

    receive wait  arrival stamp -> the loop wakes (the frame waits in the socket)
    receive       inside poll() (the receive system calls)
    decode        the rest of the drain: E2E checks and decoding, the node's bookkeeping
    step          controller.step
    encode        step returned -> COMMAND send started (encode, E2E)
    send          the send system call
and, apart, kernel transit: the echo/plant process's clock just before it sent the SENSOR
-> the bus's receive stamp here (SocketCAN's SO_TIMESTAMPNS; on a bus without receive
stamps the stamp is the poll time, and transit then includes the receive wait: reported so).
An overrun's cause is the largest part of its cycle from due to COMMAND sent.

Timing is taken from the loops' own clock reads; nothing here knows how fast a machine is.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from bisect import bisect_right
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from controller.protocol import Diagnostics
from hil.clock import MONOTONIC
from hil.cycle import CycleRecord
from hil.errors import ConfigError, HilError
from hil.realtime import FixedRateSchedule, quiet
from hil.studies.histogram import DEFAULT_RANGE_US, Histogram


class Stage(Enum):
    CYCLICTEST = "cyclictest"
    BARE = "bare"
    ECHO = "echo"
    CLOSED = "closed"


ALL_STAGES = tuple(Stage)
LOOP_STAGES = (Stage.ECHO, Stage.CLOSED)
PARTS = ("receive_wait", "receive", "decode", "step", "encode", "send")
CAUSES = {"wake": "late wake-up (OS)",
          "reply": "waiting for the measurement (the actuator's answer, or a late SENSOR)",
          "receive": "receive syscalls (kernel)",
          "decode": "decode and node (bench)", "step": "controller step (bench)",
          "encode": "encode (bench)", "send": "send syscall (kernel)",
          "unrecorded": "a slot with no cycle record (no measurement yet, or holding)"}
BENCH_CAUSES = ("decode", "step", "encode")
PEER_READY_S = 60.0


class ToolMissing(HilError):
    """An external tool the study needs is not installed (the message says how to get it)."""


# ------------------------------------------------------------------------------ settings

@dataclass(frozen=True, slots=True)
class JitterParams:
    period_ns: int
    seconds: float                      # per stage
    priority: int | None = None
    cpu: int | None = None
    mlock: bool = False
    stages: tuple[Stage, ...] = ALL_STAGES
    phase: float = 0.5                  # the controller loop's wake phase after the SENSOR
    sensor_wait: float = 0.0            # periods the loop may wait for a late SENSOR

    def __post_init__(self) -> None:
        if self.period_ns < 50_000:
            raise ConfigError(f"period_ns must be >= 50000 (20 kHz), got {self.period_ns}")
        if not (self.seconds > 0 and np.isfinite(self.seconds)):
            raise ConfigError(f"--seconds must be > 0, got {self.seconds!r}")
        if not self.stages:
            raise ConfigError("--stages must name at least one stage")
        if not 0.0 <= self.phase < 1.0:
            raise ConfigError(f"--phase must be in [0, 1), got {self.phase!r}")
        if not 0.0 <= self.sensor_wait < 1.0:
            raise ConfigError(f"--sensor-wait must be in [0, 1), got {self.sensor_wait!r}")

    @property
    def cycles(self) -> int:
        return max(1, round(self.seconds * 1e9 / self.period_ns))


BUDGET_KEYS = {"p99_us": "wake lateness p99 [µs]", "max_us": "wake lateness max [µs]",
               "incomplete": "runs ended early (sensor timeout)",
               "overruns": "overruns", "latency_p99_us": "sensor-to-command p99 [µs]",
               "lost": "lost frames (both directions)",
               "log_dropped": "cycles, frames and events the MCAP log dropped (its writer behind)"}


@dataclass(frozen=True, slots=True)
class Budget:
    """--budget p99_us=...,max_us=...,overruns=...: limits a run must stay within."""

    limits: tuple[tuple[str, float], ...]

    def __post_init__(self) -> None:
        for key, value in self.limits:
            if key not in BUDGET_KEYS:
                raise ConfigError(f"--budget: unknown key {key!r} (known: {', '.join(BUDGET_KEYS)})")
            if not (np.isfinite(value) and value >= 0):
                raise ConfigError(f"--budget {key} must be a number >= 0, got {value!r}")

    @classmethod
    def parse(cls, text: str) -> Budget:
        limits = []
        for item in (x.strip() for x in text.split(",")):
            if not item:
                continue
            key, sep, value = item.partition("=")
            if not sep:
                raise ConfigError(f"--budget items are KEY=VALUE, got {item!r}")
            try:
                v = float(value)
            except ValueError:
                raise ConfigError(f"--budget {key.strip()} must be a number, got {value!r}") from None
            limits.append((key.strip(), v))
        if not limits:
            raise ConfigError(f"--budget is empty: {text!r}")
        return cls(tuple(limits))

    def check(self, measured: dict[str, float | None]) -> list[dict[str, Any]]:
        """One row per limit: key, what, limit, measured, ok (a missing measurement fails)."""
        rows = []
        for key, limit in self.limits:
            m = measured.get(key)
            rows.append({"key": key, "what": BUDGET_KEYS[key], "limit": limit, "measured": m,
                         "ok": m is not None and m <= limit})
        return rows


# ------------------------------------------------------------------------------ results

@dataclass
class StageResult:
    stage: Stage
    lateness: Histogram
    cycles: int = 0
    overruns: int = 0
    skipped: int = 0
    parts: dict[str, Histogram] = field(default_factory=dict)
    sensor_to_command: Histogram | None = None
    transit: Histogram | None = None
    transit_note: str = ""
    causes: Counter[str] = field(default_factory=Counter)
    stale: int = 0                      # loop cycles without a new SENSOR
    completed: bool = True              # the loop ran all its slots
    streams: dict[str, Any] = field(default_factory=dict)   # frame accounting, both sides
    peer: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def histograms(self) -> dict[str, Histogram]:
        out = {"lateness": self.lateness}
        if self.sensor_to_command is not None:
            out["sensor_to_command"] = self.sensor_to_command
        out.update(self.parts)
        if self.transit is not None:
            out["transit"] = self.transit
        return out

    def lost(self) -> int | None:
        if not self.streams:
            return None
        return sum(int(s.get("lost", 0)) for s in self.streams.values())

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"stage": self.stage.value, "cycles": self.cycles,
                             "lateness_us": self.lateness.stats(), "overruns": self.overruns,
                             "skipped_slots": self.skipped}
        if self.sensor_to_command is not None:
            d["sensor_to_command_us"] = self.sensor_to_command.stats()
            d["breakdown_us"] = {k: h.stats() for k, h in self.parts.items()}
            d["transit_us"] = None if self.transit is None else self.transit.stats()
            d["transit_note"] = self.transit_note
            d["overrun_causes"] = {CAUSES[k]: v for k, v in self.causes.items()}
            d["overruns_by_bench_compute"] = sum(self.causes[k] for k in BENCH_CAUSES)
            d["stale_sensor_cycles"] = self.stale
            d["completed"] = self.completed
            d["watchdog_trips"] = self.peer.get("watchdog_trips")
            d["frames"] = self.streams
            d["peer"] = self.peer
        if self.notes:
            d["notes"] = self.notes
        return d


# ------------------------------------------------------------------------------ cyclictest

CYCLICTEST_HELP = ("cyclictest (Debian package rt-tests) is not installed: as root run "
                   "'apt-get install rt-tests' (make setup does it when it runs as root with "
                   "apt), or put cyclictest on PATH; or leave the stage out (--stages)")


def cyclictest_path() -> str:
    path = shutil.which("cyclictest")
    if path is None:
        raise ToolMissing(CYCLICTEST_HELP)
    return path


def cyclictest_argv(p: JitterParams, range_us: int = DEFAULT_RANGE_US) -> list[str]:
    """One thread, the loop's period, priority, CPU and mlock; a histogram on stdout."""
    if p.period_ns % 1000:
        raise ConfigError(f"cyclictest needs a whole number of µs as period, got {p.period_ns} ns")
    argv = [cyclictest_path(), "-q", "-t", "1", "-i", str(p.period_ns // 1000),
            "-l", str(p.cycles), "-h", str(range_us)]
    if p.priority is not None:
        argv += ["-p", str(p.priority)]
    if p.cpu is not None:
        argv += ["-a", str(p.cpu)]
    if p.mlock:
        argv.append("-m")
    return argv


_BIN = re.compile(r"^(\d+)\s+(\d+)\s*$")
_FIELD = re.compile(r"^#\s*(Total|Min Latencies|Max Latencies|Histogram Overflows):\s*(\d+)")


def parse_cyclictest(text: str, range_us: int = DEFAULT_RANGE_US) -> Histogram:
    """cyclictest -q -t 1 -h N output -> Histogram (µs bins, exact min and max, overflows).
    ValueError when the text is not such output or its counts do not add up."""
    bins: dict[int, int] = {}
    fields: dict[str, int] = {}
    for line in text.splitlines():
        m = _BIN.match(line)
        if m:
            c = int(m.group(2))
            if c:
                bins[int(m.group(1))] = c
            continue
        m = _FIELD.match(line)
        if m and m.group(1) not in fields:
            fields[m.group(1)] = int(m.group(2))
    missing = [k for k in ("Total", "Min Latencies", "Max Latencies") if k not in fields]
    if missing:
        raise ValueError(f"not cyclictest histogram output: no '# {missing[0]}:' line")
    overflow = fields.get("Histogram Overflows", 0)
    binned = sum(bins.values())
    if binned != fields["Total"]:      # Total counts the binned samples, not the overflows
        raise ValueError(f"cyclictest histogram holds {binned} samples but says Total {fields['Total']}")
    return Histogram.from_counts(bins, overflow=overflow, min_us=fields["Min Latencies"],
                                 max_us=fields["Max Latencies"], range_us=range_us)


def run_cyclictest(p: JitterParams) -> StageResult:
    argv = cyclictest_argv(p)
    proc = subprocess.run(argv, capture_output=True, text=True, check=False,
                          timeout=p.seconds * 3 + 60)
    if proc.returncode != 0:
        raise HilError(f"cyclictest failed (exit {proc.returncode}): "
                       f"{(proc.stderr or proc.stdout).strip()[-400:]}")
    try:
        h = parse_cyclictest(proc.stdout)
    except ValueError as e:
        raise HilError(f"cyclictest output not understood: {e}") from None
    r = StageResult(Stage.CYCLICTEST, h, cycles=h.n)
    r.notes.append(" ".join(Path(argv[0]).name if i == 0 else a for i, a in enumerate(argv)))
    return r


# ------------------------------------------------------------------------------ bare loop

@quiet
def run_bare(p: JitterParams) -> StageResult:
    """The fixed-rate loop with nothing in it: FixedRateSchedule on the monotonic clock."""
    clock = MONOTONIC
    now = clock.now_ns
    sched = FixedRateSchedule(p.period_ns, now() + p.period_ns)
    h = Histogram()
    n = p.cycles
    while True:
        slot, due, woke = sched.wait(clock)
        if slot >= n:
            break
        h.add(woke - due)
        sched.finish(now())
    # the last overrun may skip past the end: count only the skipped slots inside the run
    skipped = sched.skipped - (sched.slot - n)
    return StageResult(Stage.BARE, h, cycles=h.n, overruns=sched.overruns, skipped=skipped)


# ------------------------------------------------------------------------------ loop stages

class TimedController:
    """A controller that stamps the entry and exit of each step (for the breakdown)."""

    __slots__ = ("inner", "now_ns", "t_enter", "t_exit", "name", "period_s")

    def __init__(self, inner: Any, now_ns: Callable[[], int]) -> None:
        self.inner, self.now_ns = inner, now_ns
        self.name: str = getattr(inner, "name", type(inner).__name__)
        self.period_s: float = getattr(inner, "period_s", 0.0)
        self.t_enter = self.t_exit = 0

    def adapted_parameters(self) -> int:
        return int(self.inner.adapted_parameters())

    def initial_state(self, y0_rad: float) -> Any:
        return self.inner.initial_state(y0_rad)

    def step(self, state: Any, y_rad: float, t_s: float) -> tuple[Any, float, Diagnostics]:
        self.t_enter = self.now_ns()
        out = self.inner.step(state, y_rad, t_s)
        self.t_exit = self.now_ns()
        return out


class CycleProbe:
    """The loop's per-cycle sink: lateness, the latency breakdown, overrun causes. Cheap:
    a few integer operations and histogram increments per cycle, no I/O."""

    def __init__(self, tap: Any, ctl: TimedController, keep_samples: bool,
                 then: Callable[[CycleRecord], None] | None = None) -> None:
        self.tap, self.ctl, self.then = tap, ctl, then
        self.lateness = Histogram()
        self.s2c = Histogram()
        self.parts = {k: Histogram() for k in PARTS}
        self.causes: Counter[str] = Counter()
        self.cycles = self.overruns = self.stale = 0
        self.worst_lateness_ns = 0        # since the last take_worst() (soak progress)
        self.samples: list[tuple[int, int]] | None = [] if keep_samples else None

    def take_worst(self) -> int:
        w, self.worst_lateness_ns = self.worst_lateness_ns, 0
        return w

    def __call__(self, rec: CycleRecord) -> None:
        t = rec.timing
        poll_ns, stamp, seq, send_start = self.tap.take_cycle()
        ctl = self.ctl
        woke, t2 = t.woke_ns, t.command_tx_ns
        late = woke - t.scheduled_ns
        self.cycles += 1
        self.lateness.add(late)
        if late > self.worst_lateness_ns:
            self.worst_lateness_ns = late
        if send_start is None:
            send_start = t2
        step = ctl.t_exit - ctl.t_enter
        encode = send_start - ctl.t_exit
        send = t2 - send_start
        if stamp is None:
            self.stale += 1
        else:
            base = woke if woke > stamp else stamp
            wait = base - stamp
            drain = ctl.t_enter - base
            receive = poll_ns if poll_ns < drain else drain
            parts = self.parts
            parts["receive_wait"].add(wait)
            parts["receive"].add(receive)
            parts["decode"].add(drain - receive)
            parts["step"].add(step)
            parts["encode"].add(encode)
            parts["send"].add(send)
            self.s2c.add(t2 - stamp)
            if self.samples is not None and seq is not None:
                self.samples.append((seq, stamp))
        if t.overrun:
            self.overruns += 1
            # a measurement that came in after the wake-up: the wait for it is its own part
            # (a SYNC-paced drive's reply, a SENSOR after --sensor-wait's early wake-up)
            got = woke if stamp is None or stamp < woke else stamp
            drain = ctl.t_enter - got
            receive = min(poll_ns, drain)
            seg = {"wake": late, "reply": got - woke, "receive": receive,
                   "decode": drain - receive, "step": step, "encode": encode, "send": send}
            self.causes[max(seg, key=seg.__getitem__)] += 1
        if self.then is not None:
            self.then(rec)


def transit_histogram(sent: np.ndarray, received: Sequence[tuple[int, int]]) -> Histogram:
    """Kernel transit per SENSOR: its receive stamp here minus the latest send of the same
    16-bit sample number at or before that stamp (sent: rows of (sample, send ns))."""
    by_sample: dict[int, list[int]] = {}
    for s, t in sent.tolist():
        by_sample.setdefault(int(s), []).append(int(t))
    h = Histogram()
    for s, stamp in received:
        times = by_sample.get(s)
        if not times:
            continue
        i = bisect_right(times, stamp)
        if i:
            h.add(stamp - times[i - 1])
    return h


def other_cpu(cpu: int | None) -> int | None:
    """A CPU for the peer process other than the loop's, when there is one."""
    if cpu is None:
        return None
    rest = sorted(os.sched_getaffinity(0) - {cpu})
    return rest[0] if rest else cpu


@dataclass(frozen=True, slots=True)
class LoopSetup:
    """What a loop stage (or a soak) runs: the scenario, bus, recording and fault injection."""

    bus: str
    scenario: str = "part-a"
    overrides: tuple[str, ...] = ()
    model: str | None = None
    case: int = 0
    log_path: Path | None = None
    drop_command: int | None = None     # drop a COMMAND this many samples into the loop
    drop_sensor: int | None = None      # the peer drops a SENSOR this many samples in
    keep_samples: bool = True           # per-SENSOR stamps for the transit and the plant's
                                        # per-sample trace (short runs; a soak keeps neither)
    timeout_ms: float = 100.0           # sensor timeout of the loop = watchdog of the plant
    controller: Any = None              # built before the real-time settings (else built here)

    def __post_init__(self) -> None:
        if not 0 < self.timeout_ms <= 10_000:
            raise ConfigError(f"--timeout-ms must be in (0, 10000], got {self.timeout_ms!r}")


def _ordinary_scheduling() -> None:
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


class Peer:
    """The echo or plant process of a loop stage (python -m hil.studies.peer)."""

    def __init__(self, kind: str, setup: LoopSetup, period_ns: int, priority: int | None,
                 cpu: int | None, workdir: Path) -> None:
        self.report_path = workdir / f"{kind}-peer.json"
        self.sent_path = workdir / f"{kind}-sent.npy"
        self.log_path = workdir / f"{kind}-peer.log"
        ready = workdir / f"{kind}-peer.ready"
        for f in (self.report_path, self.sent_path, ready):
            f.unlink(missing_ok=True)
        argv = [sys.executable, "-m", "hil.studies.peer", kind, "--bus", setup.bus,
                "--period-ns", str(period_ns), "--scenario", setup.scenario,
                "--case", str(setup.case), "--report", str(self.report_path),
                "--ready", str(ready)]
        for o in setup.overrides:
            argv += ["--set", o]
        if priority is not None:      # the loop's own priority (hil.bench.run_pair says why)
            argv += ["--rt-priority", str(priority)]
        c = other_cpu(cpu)
        if c is not None:
            argv += ["--cpu", str(c)]
        if setup.keep_samples:
            argv += ["--sent", str(self.sent_path)]
        else:
            argv += ["--no-trace"]
        if setup.drop_sensor is not None:
            argv += ["--drop-sensor", str(setup.drop_sensor)]
        argv += ["--watchdog-ms", repr(setup.timeout_ms)]
        self._log = open(self.log_path, "wb")
        # started under SCHED_OTHER: its start-up (imports) must not run at this loop's
        # real-time priority; it takes its own priority once it is ready
        self.proc = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT,
                                     preexec_fn=_ordinary_scheduling)
        t_end = time.monotonic() + PEER_READY_S
        while not ready.exists():
            if self.proc.poll() is not None or time.monotonic() > t_end:
                self.stop()
                raise HilError(f"the {kind} peer process did not start: "
                               f"{self.log_path.read_text(errors='replace')[-600:]}")
            time.sleep(0.02)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stop(self) -> dict[str, Any]:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        try:
            return dict(json.loads(self.report_path.read_text()))
        except (OSError, ValueError):
            return {"error": f"no report (exit {self.proc.returncode}): "
                             f"{self.log_path.read_text(errors='replace')[-400:]}"}

    def sent(self) -> np.ndarray | None:
        return np.load(self.sent_path) if self.sent_path.exists() else None


def run_loop(stage: Stage, p: JitterParams, setup: LoopSetup, workdir: Path, *,
             on_start: Callable[[CycleProbe, Any, Peer, Any], None] | None = None) -> StageResult:
    """The controller loop (hil.nodes.controller.run_realtime) against an echo or plant
    process over setup.bus, p.cycles slots. ``on_start(probe, tap, peer, recorder)`` is
    called once the loop is about to start (the soak's progress reporter hooks in there)."""
    from controller.model_file import load_model
    from hil.config import load_scenario, make_controller
    from hil.drives import controller_drive, wire_frames
    from hil.nodes import controller as cn
    from hil.nodes.common import RunMode
    from hil.signals import StopFlag, stop_on_signals
    from hil.protocol import COMMAND_ID, SENSOR_ID
    from hil.studies.sequence import DropRule, Tap
    from hil.transport import open_bus, parse_bus

    scenario = load_scenario(setup.scenario, list(setup.overrides))
    model = load_model(setup.model) if setup.model else None
    # a controller is pure (its state lives in the loop), so one built before the process took
    # its real-time priority serves every stage: building one (SciPy's Riccati solver) under
    # SCHED_FIFO was seen to stall for minutes on a loaded machine
    inner = setup.controller if setup.controller is not None else make_controller(scenario, model)
    if round(scenario.period_s * 1e9) != p.period_ns:
        raise ConfigError(f"the scenario's period_s {scenario.period_s!r} differs from the "
                          f"study's period {p.period_ns} ns")
    params = cn.ControllerParams(RunMode.REALTIME, scenario.period_s, p.cycles,
                                 round(setup.timeout_ms * 1e6), phase=p.phase,
                                 sensor_wait_ns=round(p.sensor_wait * p.period_ns),
                                 keep_trace=False)   # the probe keeps histograms: flat memory
    drop = None if setup.drop_command is None else DropRule(COMMAND_ID, setup.drop_command)
    kind = "echo" if stage is Stage.ECHO else "plant"
    peer = Peer(kind, setup, p.period_ns, p.priority, p.cpu, workdir)
    rec = None
    try:
        fd = scenario.actuator.can_fd
        transport = open_bus(parse_bus(setup.bus), fd=fd, extended=fd)
        names = wire_frames(scenario.actuator, False).names
        tap = Tap(transport, MONOTONIC.now_ns, period_ns=p.period_ns, rx_ids=(SENSOR_ID,),
                  drop=drop, measurement_id=names["measurement"], setpoint_id=names["setpoint"])
        ctl = TimedController(inner, MONOTONIC.now_ns)
        then = None
        if setup.log_path is not None:
            rec = _recorder(setup, scenario, model, inner, kind)
            then = rec.cycle
        probe = CycleProbe(tap, ctl, setup.keep_samples, then)
        if on_start is not None:
            on_start(probe, tap, peer, rec)
        stop = StopFlag()
        try:
            with stop_on_signals(stop):
                run = cn.run_realtime(tap, ctl, params, stop=stop, sink=probe,
                                      frames=None if rec is None else rec.frame,
                                      drive=controller_drive(scenario.actuator, scenario.period_s,
                                                             params.max_gap_samples))
        finally:
            transport.close()
            if rec is not None:
                rec.close(run.reason if "run" in locals() else "error")
    finally:
        peer_doc = peer.stop()
    sent = peer.sent()
    unrecorded = run.overruns - sum(probe.causes.values())   # e.g. before the first TPDOs
    if unrecorded > 0:
        probe.causes["unrecorded"] += unrecorded
    r = StageResult(stage, probe.lateness, cycles=probe.cycles, overruns=run.overruns,
                    skipped=run.skipped, parts=probe.parts, sensor_to_command=probe.s2c,
                    causes=probe.causes, stale=probe.stale, peer=peer_doc)
    r.completed = not run.exit_code and not stop
    if run.exit_code:
        r.notes.append(f"the loop ended early: {run.reason}")
    if stop:
        r.notes.append(f"stopped by {stop.reason}")
    from hil.studies.sequence import on_the_bus
    sent_by_peer = peer_doc.get("sent", {}).get(f"{SENSOR_ID:#x}")
    r.streams = {"SENSOR (received by the controller)":
                 on_the_bus(tap.trackers[SENSOR_ID].window(), sent_by_peer)}
    peer_rx = peer_doc.get("streams", {}).get(f"{COMMAND_ID:#x}")
    if peer_rx is not None:
        r.streams[f"COMMAND (received by the {kind})"] = on_the_bus(
            peer_rx, tap.sent[COMMAND_ID].events())
    else:
        r.notes.append(f"the {kind} process reported no frame counts: {peer_doc.get('error', '')}")
    r.peer = {k: v for k, v in peer_doc.items() if k not in ("streams", "sent")}
    r.streams["dropped_on_purpose"] = {"COMMAND": tap.dropped_on_purpose,
                                       "SENSOR": int(peer_doc.get("dropped_on_purpose", 0))}
    if scenario.actuator.kind.value != "bench":   # no sample numbers: nothing to count by
        r.streams = {}
        r.notes.append(f"frames are counted by the bench protocol's sample numbers; the "
                       f"{scenario.actuator.kind.value} actuator's frames are not counted")
    if sent is not None and probe.samples:
        r.transit = transit_histogram(sent, probe.samples)
        iface = setup.bus.partition(":")[0]
        r.transit_note = (f"kernel receive stamps (SO_TIMESTAMPNS, python-can {iface})"
                          if tap.stamps_from_bus > len(probe.samples) // 2 else
                          "this bus gave no receive stamps: the stamp is the poll time, so "
                          "transit includes the wait in the socket")
    return r


def _recorder(setup: LoopSetup, scenario: Any, model: Any, controller: Any, kind: str) -> Any:
    from controller.model_file import load_model, model_to_dict
    from logs.recorder import Recorder, theta_widths

    case = scenario.cases[setup.case]
    n_f, n_g = theta_widths(controller, float(case.x0[0]))
    m = model if model is not None else load_model(scenario.controller.model)
    assert setup.log_path is not None
    return Recorder(setup.log_path, config_doc=scenario.raw, model_doc=model_to_dict(m),
                    controller_kind=scenario.controller.kind, n_theta_f=n_f, n_theta_g=n_g,
                    source=f"jitter-{kind}", case_index=setup.case, case_name=case.name,
                    x0=case.x0, period_s=scenario.period_s, on_full="drop",
                    extra_metadata={"mode": "realtime", "bus": setup.bus, "peer": kind})


# ------------------------------------------------------------------------------ the study

def ratios(results: dict[Stage, StageResult]) -> dict[str, float | None]:
    """Each loop's lateness p99 over cyclictest's."""
    ct = results.get(Stage.CYCLICTEST)
    base = None if ct is None else (ct.lateness.stats() or {}).get("p99")
    out: dict[str, float | None] = {}
    for st, r in results.items():
        if st is Stage.CYCLICTEST:
            continue
        s = r.lateness.stats()
        out[st.value] = None if not base or s is None else s["p99"] / base
    return out


def goals(results: dict[Stage, StageResult], period_ns: int, seconds: float) -> list[dict[str, Any]]:
    """Issue 11, item 3: the three ratios, for the closed loop (else the echo loop)."""
    loop = results.get(Stage.CLOSED) or results.get(Stage.ECHO)
    rows: list[dict[str, Any]] = []
    if loop is None:
        return rows
    ct = results.get(Stage.CYCLICTEST)
    lat = loop.lateness.stats()
    if ct is not None and lat is not None and ct.lateness.stats():
        base = ct.lateness.stats()["p99"]  # type: ignore[index]
        rows.append({"goal": "wake lateness p99 <= 1.5 x cyclictest p99",
                     "measured": f"{lat['p99']:.1f} us vs {base:.1f} us",
                     "ratio": lat["p99"] / base if base else None,
                     "met": bool(base) and lat["p99"] <= 1.5 * base})
    s2c = loop.sensor_to_command.stats() if loop.sensor_to_command else None
    step = loop.parts["step"].stats() if "step" in loop.parts else None
    tr = loop.transit.stats() if loop.transit is not None else None
    if s2c and step:
        transit = tr["median"] if tr else 0.0
        bound = 2 * step["median"] + transit
        rows.append({"goal": "sensor-to-command median <= 2 x step median + bus transit",
                     "measured": f"{s2c['median']:.1f} us vs 2 x {step['median']:.1f} + "
                                 f"{transit:.1f} us",
                     "ratio": s2c["median"] / bound if bound else None,
                     "met": s2c["median"] <= bound})
    bench = sum(loop.causes[k] for k in BENCH_CAUSES)
    long_enough = seconds >= 60 and period_ns <= 1_000_000
    rows.append({"goal": "no overrun caused by the bench's own compute (60 s at 1 kHz)",
                 "measured": f"{bench} of {loop.overruns} overruns in {seconds:g} s"
                             + ("" if long_enough else " (run shorter than the goal's 60 s)"),
                 "ratio": None, "met": bench == 0 and long_enough})
    return rows


def budget_measures(r: StageResult) -> dict[str, float | None]:
    lat = r.lateness.stats() or {}
    s2c = r.sensor_to_command.stats() if r.sensor_to_command is not None else None
    lost = r.lost()
    return {"p99_us": lat.get("p99"), "max_us": lat.get("max"), "overruns": float(r.overruns),
            "incomplete": 0.0 if r.completed else 1.0,
            "latency_p99_us": None if not s2c else s2c["p99"],
            "lost": None if lost is None else float(lost)}


def write_histograms_csv(path: Path, results: dict[Stage, StageResult]) -> None:
    """stage,metric,bin_us,count: every non-empty 1 µs bin, and each overflow as bin -1."""
    lines = ["stage,metric,bin_us,count"]
    for st, r in results.items():
        for name, h in r.histograms().items():
            lines += [f"{st.value},{name},{b},{c}" for b, c in h.nonzero()]
            if h.overflow:
                lines.append(f"{st.value},{name},-1,{h.overflow}")
    path.write_text("\n".join(lines) + "\n")


def plot_histograms(path: Path, results: dict[Stage, StageResult], title: str) -> None:
    """Wake lateness of every stage, and the loop stages' latency parts; log-scale counts."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    loops = [r for r in results.values() if r.sensor_to_command is not None]
    n = 1 + len(loops)
    fig, axes = plt.subplots(n, 1, figsize=(10, 3.2 * n), squeeze=False)
    ax = axes[0][0]
    for st, r in results.items():
        _step_hist(ax, r.lateness, f"{st.value}")
    ax.set_title(f"wake lateness (woke - due), {title}")
    for i, r in enumerate(loops, start=1):
        ax = axes[i][0]
        for name, h in [("sensor_to_command", r.sensor_to_command), *r.parts.items(),
                        ("transit", r.transit)]:
            if h is not None and h.n:
                _step_hist(ax, h, name)
        ax.set_title(f"{r.stage.value} loop: sensor-to-command latency and its parts")
    for row in axes:
        row[0].set_yscale("log")
        row[0].set_xscale("symlog", linthresh=10)
        row[0].set_xlabel("µs")
        row[0].set_ylabel("cycles")
        row[0].legend(fontsize=7, ncol=4)
        row[0].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _step_hist(ax: Any, h: Histogram, label: str) -> None:
    nz = h.nonzero()
    if h.overflow and h.max_ns is not None:
        nz.append((int(h.max_ns // 1000), h.overflow))
    if not nz:
        return
    x = np.array([b for b, _ in nz], dtype=float)
    y = np.array([c for _, c in nz], dtype=float)
    s = h.stats() or {}
    ax.step(x, y, where="post",
            label=f"{label} (p99 {s.get('p99', 0):.0f}, max {s.get('max', 0):.0f})")


def default_workdir() -> Path:
    return Path(tempfile.mkdtemp(prefix="hil-jitter-"))
