"""The soak: the closed loop (controller loop + plant emulator process) for a long time.

It is the jitter study's closed-loop stage (hil.studies.jitter.run_loop) run for the whole
duration, with a reporter thread that samples, every ``progress_s``: cycles, overruns, SENSOR frames lost and late
(by sample number, as the controller receives them), the worst wake lateness
since the previous sample, the resident memory of both processes and the log's size. The
samples are the soak's time series (soak.csv); one line per sample is its progress report.
The reporter only reads counters; the loop never waits for it. The plant's side (COMMAND
frames by their cycle numbers: lost, duplicated, out of order, late) is counted in the plant
process and reported when it stops, in the final row and table.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.realtime import leave_realtime
from hil.studies.jitter import JitterParams, LoopSetup, Stage, StageResult, run_loop
from hil.studies.peer import rss_bytes

SERIES = ("t_s", "cycles", "overruns", "lost_sensor", "lost_command", "late_sensor",
          "late_command", "worst_lateness_us", "rss_controller_mb", "rss_plant_mb", "log_mb")


def parse_duration(text: str) -> float:
    """'3600', '90s', '10m', '1h', '1.5h' -> seconds (ConfigError naming the value)."""
    t = str(text).strip().lower()
    scale = {"s": 1.0, "m": 60.0, "h": 3600.0}.get(t[-1:], None)
    num = t[:-1] if scale is not None else t
    try:
        v = float(num) * (scale or 1.0)
    except ValueError:
        raise ConfigError(f"--duration must be seconds or N[s|m|h], got {text!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise ConfigError(f"--duration must be > 0, got {text!r}")
    return v


@dataclass
class SoakResult:
    loop: StageResult
    series: list[dict[str, float]] = field(default_factory=list)
    wall_s: float = 0.0


def run_soak(p: JitterParams, setup: LoopSetup, workdir: Path, progress_s: float,
             say: Callable[[str], None]) -> SoakResult:
    """Run the closed loop for p.seconds; ``say`` gets one progress line every progress_s."""
    if not progress_s > 0:
        raise ConfigError(f"--progress-s must be > 0, got {progress_s!r}")
    series: list[dict[str, float]] = []
    done = threading.Event()
    threads: list[threading.Thread] = []
    t_start = time.monotonic()
    total = p.cycles

    def sample(probe: Any, tap: Any, peer: Any, rec: Any) -> dict[str, float]:
        from hil.protocol import SENSOR_ID
        sensor = tap.trackers[SENSOR_ID]
        log_b = 0
        if rec is not None:
            try:
                log_b = os.stat(rec.path).st_size
            except OSError:
                log_b = 0
        return {"t_s": round(time.monotonic() - t_start, 3), "cycles": probe.cycles,
                "overruns": probe.overruns, "lost_sensor": sensor.lost,
                "late_sensor": sensor.late,
                "worst_lateness_us": probe.take_worst() / 1e3,
                "rss_controller_mb": rss_bytes() / 2**20, "rss_plant_mb": rss_bytes(peer.pid) / 2**20,
                "log_mb": log_b / 2**20}

    def on_start(probe: Any, tap: Any, peer: Any, rec: Any) -> None:
        def report() -> None:
            leave_realtime()
            while not done.wait(progress_s):
                s = sample(probe, tap, peer, rec)
                series.append(s)
                say(progress_line(s, total, p.period_ns))
        th = threading.Thread(target=report, name="hil-soak-progress", daemon=True)
        th.start()
        threads.append(th)

    try:
        loop = run_loop(Stage.CLOSED, p, setup, workdir, on_start=on_start)
    finally:
        done.set()
        for th in threads:
            th.join(timeout=5)
    wall = time.monotonic() - t_start
    last = {"t_s": round(wall, 3), "cycles": loop.cycles, "overruns": loop.overruns,
            "lost_sensor": _stream(loop, "SENSOR").get("lost", -1),
            "lost_command": _stream(loop, "COMMAND").get("lost", -1),
            "late_sensor": _stream(loop, "SENSOR").get("late", -1),
            "late_command": _stream(loop, "COMMAND").get("late", -1),
            "worst_lateness_us": (loop.lateness.max_ns or 0) / 1e3,
            "rss_controller_mb": rss_bytes() / 2**20,
            "rss_plant_mb": float(loop.peer.get("rss_bytes", 0)) / 2**20,
            "log_mb": (os.stat(setup.log_path).st_size / 2**20
                       if setup.log_path is not None and setup.log_path.exists() else 0.0)}
    series.append(last)
    return SoakResult(loop, series, wall)


def _stream(loop: StageResult, prefix: str) -> dict[str, Any]:
    for k, v in loop.streams.items():
        if k.startswith(prefix):
            return dict(v)
    return {}


def progress_line(s: dict[str, float], total_cycles: int, period_ns: int) -> str:
    """Time is the soak's own (a cycle count would lag it by the slots that overruns skipped)."""
    all_s = total_cycles * period_ns / 1e9
    return (f"soak {_hms(min(s['t_s'], all_s))} / {_hms(all_s)}: cycles {int(s['cycles'])}, overruns "
            f"{int(s['overruns'])}, SENSOR gaps {int(s['lost_sensor'])} (lost or not sent) late "
            f"{int(s['late_sensor'])}, worst lateness {s['worst_lateness_us']:.0f} us, RSS "
            f"{s['rss_controller_mb']:.0f} / {s['rss_plant_mb']:.0f} MB (controller / plant), "
            f"log {s['log_mb']:.1f} MB")


def _hms(s: float) -> str:
    s = int(s)
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"


def write_series_csv(path: Path, series: list[dict[str, float]]) -> None:
    lines = [",".join(SERIES)] + [",".join(f"{row.get(k, '')}" for k in SERIES) for row in series]
    path.write_text("\n".join(lines) + "\n")


def plot_series(path: Path, series: list[dict[str, float]], title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [r["t_s"] / 60 for r in series]
    fig, (a, b) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    a.plot(t, [r["rss_controller_mb"] for r in series], label="controller RSS")
    a.plot(t, [r["rss_plant_mb"] for r in series], label="plant RSS")
    a.plot(t, [r["log_mb"] for r in series], label="MCAP log size")
    a.set_ylabel("MB")
    a.legend()
    a.grid(alpha=0.3)
    a.set_title(title)
    b.plot(t, [r["worst_lateness_us"] for r in series], ".-", label="worst wake lateness per sample")
    b.set_yscale("log")
    b.set_ylabel("µs")
    b.set_xlabel("minutes")
    b.legend()
    b.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def log_dropped(path: Path) -> tuple[float | None, str]:
    """(items the log dropped, one line on the log) from a soak log's end record; None (which
    fails the check) when the log was not finalised."""
    from logs.reader import read_run_info

    try:
        end = read_run_info(path).end
    except Exception as e:  # noqa: BLE001 - unreadable: said, and the check fails
        return None, f"log {path}: unreadable ({e})"
    if end is None:
        return None, f"log {path}: not finalised"
    n = sum(int(end.get(k) or 0) for k in ("dropped_cycles", "dropped_frames", "dropped_events"))
    return float(n), (f"log: {end.get('cycles')} cycles, {end.get('frames')} frames written; dropped "
                      f"{end.get('dropped_cycles')} cycles, {end.get('dropped_frames')} frames, "
                      f"{end.get('dropped_events')} events (writer queue high water "
                      f"{end.get('queue_high_water') or '-'})")
