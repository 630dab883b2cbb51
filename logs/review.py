"""A log as a Rerun recording: streaming conversion, and starting a viewer on 127.0.0.1.

convert() first finds what the default view should show (the transient, every peak: one pass
over the cycles, default_blueprint), then reads the log in batches of cycles (``iter_cycle_batches``: bounded memory, one
chunk decode per MCAP chunk) and sends each batch with ``send_columns`` through
logs.rerun_view.RunView, into a RecordingStream saved to an .rrd with the default
blueprint.  ``every`` > 1 keeps every n-th cycle (status-flag and overrun markers are taken
from every cycle before the decimation, so no fault is lost).

The viewer is the ``rerun`` binary shipped in the rerun-sdk wheel, started directly (not
through its Python wrapper, which would leave the real viewer running when killed) and
always bound to 127.0.0.1.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import HilError, LogError
from logs.reader import DEFAULT_BATCH, LogFile, iter_cycle_batches, open_log, read_events, run_info
from logs.rerun_view import Extent, RunView, blueprint, groups


@dataclass(frozen=True)
class ConvertStats:
    cycles: int
    sent: int
    events: int
    seconds: float
    rrd_bytes: int


def viewer_binary() -> str:
    """The real viewer executable inside the rerun-sdk wheel (falls back to `rerun` on PATH)."""
    try:
        import rerun_cli
        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.is_file() and os.access(exe, os.X_OK):
            return str(exe)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if not found:
        raise HilError("no Rerun viewer found (install rerun-sdk)")
    return found


def _decimate(cols: dict[str, np.ndarray], every: int, phase: int) -> dict[str, np.ndarray]:
    n = len(cols["cycle"])
    keep = np.arange((-phase) % every, n, every)
    return {k: v[keep] for k, v in cols.items()}


def convert(path: str | Path, out: str | Path | None = None, *, recover: bool = False, every: int = 1,
            batch: int = DEFAULT_BATCH, recording: Any = None, application_id: str = "hil") -> ConvertStats:
    """Convert a log to Rerun: to the .rrd ``out``, or to an already-connected ``recording``."""
    import rerun as rr

    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    t0 = time.perf_counter()
    with open_log(path, recover=recover) as lf:
        info = run_info(lf)
        events = read_events(lf)
        meta = info.metadata
        rec = recording
        if rec is None:
            name = f"{Path(path).stem}"
            rec = rr.RecordingStream(application_id, recording_id=f"{meta.get('wall_start_ns', '')}-"
                                     f"{meta.get('pid', '')}-{info.case_index}")
            rec.send_recording_name(name)
        view: RunView | None = None
        cycles = sent = 0
        seen = 0
        pending_events = sorted(events, key=lambda e: e.log_time_ns)
        ei = 0
        for cols in iter_cycle_batches(lf, batch=batch):
            if view is None:
                has_timing = bool(np.any(cols["scheduled_ns"] != 0))
                if out is not None and recording is None:
                    Path(out).parent.mkdir(parents=True, exist_ok=True)
                    rec.save(str(out), default_blueprint=default_blueprint(lf, info, batch))
                view = RunView(rec, info.n_theta_f, info.n_theta_g, has_timing=has_timing)
            n = len(cols["cycle"])
            # fault markers from every cycle, the plotted series decimated
            if every > 1:
                view.send_faults(cols)
                dec = _decimate(cols, every, seen)
                view.send(dec, faults=False, extent=False)
                sent += len(dec["cycle"])
            else:
                view.send(cols, extent=False)
                sent += n
            # recorder events that fall in this batch (by log_time)
            lt = cols["log_time_ns"]
            batch_ev = []
            while ei < len(pending_events) and pending_events[ei].log_time_ns <= lt[-1]:
                e = pending_events[ei]
                j = e.cycle if e.cycle >= 0 else int(cols["cycle"][min(n - 1, int(np.searchsorted(lt, e.log_time_ns)))])
                k = int(np.clip(np.searchsorted(cols["cycle"], j), 0, n - 1))
                batch_ev.append((j, float(cols["t_s"][k]), f"{e.source} {e.kind}: {e.message}".strip(),
                                 "ERROR" if e.kind not in ("INFO", "OPERATOR_STOP") else "INFO"))
                ei += 1
            view.send_events(batch_ev)
            cycles += n
            seen += n
        if view is None:
            raise LogError(f"{path}: the log holds no cycles")
        rest = [(-1 if e.cycle < 0 else e.cycle, 0.0, f"{e.source} {e.kind}: {e.message}".strip(), "ERROR")
                for e in pending_events[ei:]]
        view.send_events([r for r in rest if r[0] >= 0])
    rec.flush(blocking=True) if _flush_takes_blocking(rec) else rec.flush()
    if recording is None:
        rec.disconnect()
    size = Path(out).stat().st_size if out is not None and Path(out).exists() else 0
    return ConvertStats(cycles, sent, len(events), time.perf_counter() - t0, size)


def default_blueprint(log: Any, info: Any = None, batch: int = DEFAULT_BATCH) -> Any:
    """The default blueprint of a log: one pass over its cycles finds the transient and every
    peak (logs.rerun_view.Extent), since a recording holds one blueprint, written first.
    log: a path or an open LogFile."""
    if not isinstance(log, LogFile):
        with open_log(log) as lf:
            return default_blueprint(lf, info, batch)
    info = info or run_info(log)
    extent = Extent(groups(info.n_theta_f, info.n_theta_g))
    has_timing = False
    for cols in iter_cycle_batches(log, batch=batch):
        has_timing = has_timing or bool(np.any(cols["scheduled_ns"] != 0))
        extent.update(cols, has_timing)
    return blueprint(has_timing=has_timing, extent=extent)


def _flush_takes_blocking(rec: Any) -> bool:
    import inspect
    try:
        return "blocking" in inspect.signature(rec.flush).parameters
    except (TypeError, ValueError):
        return False


class Viewer:
    """A rerun viewer process we started (ended by its PID, never by name)."""

    def __init__(self, args: list[str], *, detach: bool = False, env: dict[str, str] | None = None) -> None:
        self.args = [viewer_binary(), *args]
        self.proc = subprocess.Popen(self.args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                     stdin=subprocess.DEVNULL, start_new_session=detach, env=env)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stop(self, timeout: float = 5.0) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def serve_web(rrd: str | Path | None, *, web_port: int = 9090, grpc_port: int = 9876) -> tuple[Viewer, str]:
    """The web viewer on http://127.0.0.1:web_port (gRPC on 127.0.0.1:grpc_port), showing rrd
    (or waiting for an SDK to connect when rrd is None).  Returns (viewer, URL)."""
    args = [] if rrd is None else [str(rrd)]
    v = Viewer(args + ["--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
                       "--port", str(grpc_port)])
    url = f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"
    _wait_port(grpc_port, v)
    return v, url


def _wait_port(port: int, v: Viewer, timeout: float = 20.0) -> None:
    import socket
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if v.proc.poll() is not None:
            raise HilError(f"the rerun viewer exited with status {v.proc.returncode} (is port {port} taken?)")
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    v.stop()
    raise HilError(f"the rerun viewer did not open 127.0.0.1:{port} within {timeout:.0f} s")


def have_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def screenshot(rrd: str | Path, png: str | Path, *, size: str = "1400x880", timeout: float = 300.0,
               port: int = 0) -> Any:
    """A PNG of the default view of rrd, taken by the headless viewer (needs Vulkan: Debian's
    mesa-vulkan-drivers).  The viewer runs on 127.0.0.1; the picture is taken through its
    control API once the whole recording has loaded (a loaded machine loads slowly), with its log
    notifications off (RUST_LOG=error: no pop-ups over the plots).  Returns the viewer's state
    (rerun.experimental.ViewerState: the views shown and what each failed to draw, if anything)."""
    import socket

    from rerun.experimental import ViewerClient

    if port == 0:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
    rrd = Path(rrd).resolve()
    png = Path(png).resolve()
    end_ns = _time_end_ns(rrd)
    env = dict(os.environ, RUST_LOG="error", XDG_RUNTIME_DIR=os.environ.get("XDG_RUNTIME_DIR") or "/tmp")
    v = Viewer(["--headless", "--bind", "127.0.0.1", "--port", str(port), "--window-size", size], env=env)
    deadline = time.monotonic() + timeout
    try:
        _wait_port(port, v, timeout=min(60.0, timeout))
        client = ViewerClient(f"rerun+http://127.0.0.1:{port}/proxy")
        client.open(str(rrd))
        while True:                     # until every cycle of the recording is in the viewer
            state = client.get_state()
            ends = [t.end for r in state.recordings for t in r.timelines if t.name == "time" and t.end is not None]
            if not state.loading and ends and max(ends) >= end_ns and state.views:
                break
            if time.monotonic() > deadline:
                raise HilError(f"the headless viewer had not loaded {rrd.name} after {timeout:.0f} s")
            time.sleep(0.5)
        png.parent.mkdir(parents=True, exist_ok=True)
        # the viewer fetches chunks on demand and its notifications fade after a few seconds:
        # take pictures until two in a row are the same
        shots: list[bytes] = []
        errors = 0
        while len(shots) < 2 or shots[-1] != shots[-2]:
            if time.monotonic() > deadline:
                break
            try:
                shots.append(client.take_screenshot())
            except Exception as e:      # noqa: BLE001 - a render can miss the viewer's 15 s budget when busy
                errors += 1
                if errors >= 3:
                    raise HilError(f"headless screenshot failed ({e}); is mesa-vulkan-drivers installed?") from None
            time.sleep(2.0)
        if not shots:
            raise HilError(f"headless screenshot: no picture within {timeout:.0f} s")
        png.write_bytes(shots[-1])
        return client.get_state()
    except OSError as e:
        raise HilError(f"headless screenshot failed: {e}") from None
    finally:
        v.stop()


def _time_end_ns(rrd: Path) -> int:
    """The last `time` of the recording in rrd, in ns."""
    import pyarrow as pa
    import pyarrow.compute  # noqa: F401
    from rerun.chunk import RrdReader

    end = 0
    for ch in RrdReader(str(rrd)).stream():
        if "time" in ch.timeline_names:
            t = ch.to_record_batch().column("time")
            if len(t):
                end = max(end, int(pa.compute.max(pa.compute.cast(t, pa.int64())).as_py()))
    return end
