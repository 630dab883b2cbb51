"""Live view: stream a running loop's cycles to Rerun, decimated and batched, off the control thread.

    from logs.live import LiveSink
    live = LiveSink("spawn", n_theta_f=5, n_theta_g=5, every=10, name="part-a case 0")
    ...  loop:  live.cycle(record)          # cheap: a counter, and every n-th record a deque append
    ...         live.event("SENSOR_TIMEOUT", "no SENSOR for 20 ms", cycle=k)
    live.close()                             # sends what is queued; leaves a spawned viewer open

target:
  "spawn"             start a native viewer (needs a display) and stream to it
  "serve"             start the web viewer on http://127.0.0.1:9090 (gRPC 127.0.0.1:9876) and stream
                      to it; ``url`` is what to open; ``close()`` stops it unless keep_serving
  "rerun+http://..."  connect to a viewer / server that is already running
  "FILE.rrd"          write the live stream to a file (tests, headless machines)
  a RecordingStream   use it as is

``cycle`` may be called from the control thread: it never blocks and never talks to Rerun.
A background thread wakes every ``flush_s`` (default 0.1 s), turns the queued records into
columns and sends each entity with one ``send_columns`` (logs.rerun_view, the same entities and
blueprint as ``hil review``).  The queue is bounded (``queue_size`` records); when the viewer
cannot keep up, records are dropped and counted in ``dropped``.  Fault markers are derived from
the decimated records only (use ``hil review`` on the MCAP log for every cycle).

Wiring for a runner (e.g. hil control / hil demo):

    sink = logs.recorder.fanout(recorder.cycle, live.cycle if live else None)
    ... sink(record) once per cycle, after the command is sent ...
"""

from __future__ import annotations

import threading
import time
import uuid
from collections import deque
from pathlib import Path
from typing import Any

from hil.cycle import CycleRecord
from logs.rerun_view import RunView, blueprint, records_to_columns


class LiveSink:
    def __init__(self, target: Any = "spawn", *, n_theta_f: int, n_theta_g: int, every: int = 10,
                 flush_s: float = 0.1, queue_size: int = 65536, name: str = "hil live",
                 application_id: str = "hil", has_timing: bool | None = None, keep_serving: bool = False,
                 web_port: int = 9090, grpc_port: int = 9876) -> None:
        import rerun as rr

        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.every = int(every)
        self.flush_s = float(flush_s)
        self.n_f, self.n_g = n_theta_f, n_theta_g
        self.url: str | None = None
        self._viewer: Any = None
        self._keep = keep_serving
        self._reframe = False           # a file holds one blueprint (a second one hides the recording)
        bp = blueprint(has_timing=True if has_timing is None else has_timing)
        if isinstance(target, rr.RecordingStream):
            self.rec = target
        else:
            self.rec = rr.RecordingStream(application_id, recording_id=str(uuid.uuid4()))
            self.rec.send_recording_name(name)
            t = str(target)
            if t == "spawn":
                from logs.review import Viewer, _wait_port, have_display
                from hil.errors import HilError
                if not have_display():
                    raise HilError("--rerun spawn needs a display (DISPLAY / WAYLAND_DISPLAY); use --rerun serve "
                                   "(web viewer on 127.0.0.1) or --rerun FILE.rrd")
                self._viewer = Viewer(["--bind", "127.0.0.1", "--port", str(grpc_port)], detach=True)
                _wait_port(grpc_port, self._viewer)
                self.rec.connect_grpc(f"rerun+http://127.0.0.1:{grpc_port}/proxy", default_blueprint=bp)
                self._reframe = True
            elif t == "serve":
                from logs.review import serve_web
                self._viewer, self.url = serve_web(None, web_port=web_port, grpc_port=grpc_port)
                self.rec.connect_grpc(f"rerun+http://127.0.0.1:{grpc_port}/proxy", default_blueprint=bp)
                self._reframe = True
            elif t.startswith(("rerun://", "rerun+http://", "rerun+https://")):
                self.rec.connect_grpc(t, default_blueprint=bp)
                self._reframe = True
            elif t.endswith(".rrd"):
                Path(t).parent.mkdir(parents=True, exist_ok=True)
                self.rec.save(t, default_blueprint=bp)
            else:
                raise ValueError(f"unknown live target {target!r}: spawn, serve, a rerun+http:// URL or FILE.rrd")
        self._view = RunView(self.rec, n_theta_f, n_theta_g, has_timing=has_timing)
        self._q: deque[Any] = deque()
        self._qmax = int(queue_size)
        self._events: deque[Any] = deque()
        self._n = 0
        self.dropped = 0
        self.sent = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="hil-live-rerun", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- control thread
    def cycle(self, record: CycleRecord) -> None:
        """Keep every ``every``-th record (the first one included); never blocks."""
        n = self._n
        self._n = n + 1
        if n % self.every:
            return
        if len(self._q) < self._qmax:
            self._q.append(record)
        else:
            self.dropped += 1

    def event(self, kind: str, message: str = "", *, cycle: int, t_s: float = 0.0) -> None:
        self._events.append((int(cycle), float(t_s), f"{kind}: {message}".strip(": "), "ERROR"))

    # ---------------------------------------------------------------- background thread
    def _drain(self) -> None:
        q = self._q
        recs = []
        while q:
            recs.append(q.popleft())
        if recs:
            self._view.send(records_to_columns(recs, self.n_f, self.n_g))
            self.sent += len(recs)
        if self._events:
            ev = []
            while self._events:
                ev.append(self._events.popleft())
            self._view.send_events(ev)

    def _run(self) -> None:
        while not self._stop.wait(self.flush_s):
            try:
                self._drain()
            except Exception as e:  # noqa: BLE001 - the live view must never take the loop down
                self.error = e
                self._q.clear()
        try:
            self._drain()
        except Exception as e:  # noqa: BLE001
            self.error = e

    def close(self) -> None:
        """Send what is queued and flush; stop a served web viewer unless keep_serving (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join()
        try:
            if self.sent and self._reframe:   # a viewer: re-frame it on what ran (transient, peaks)
                self.rec.send_blueprint(self._view.blueprint(), make_active=True, make_default=True)
            self.rec.flush()
        except Exception:  # noqa: BLE001
            pass
        if self._viewer is not None and self.url is not None and not self._keep:
            time.sleep(0.2)
            self._viewer.stop()

    def stop_viewer(self) -> None:
        if self._viewer is not None:
            self._viewer.stop()

    def __enter__(self) -> "LiveSink":
        return self

    def __exit__(self, *a: Any) -> None:
        self.close()
