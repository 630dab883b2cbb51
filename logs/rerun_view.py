"""How a hil run looks in Rerun: entities, styles, the default blueprint, batched sending.

Shared by ``hil review`` (a log converted offline) and the live sink (logs/live.py).  Every
batch of cycles becomes one ``send_columns`` call per entity (a few per batch, never one
``rr.log`` per scalar), on two timelines: ``cycle`` (sequence, the sample index k) and ``time``
(duration, t_k = k * period).

Entities (each a multi-series Scalars entity; the series names are set statically):

    /angle            x1 (true), x_hat1, y_d, y (measured)            [rad]
    /velocity         x2 (true), x_hat2, y_d'                         [rad/s]
    /force            u, u_a, u_c                                   [N]
    /theta/f          θ_f[0..n_f)
    /theta/g          θ_g[0..n_g)
    /observer_error   y - x_hat1, x1 - x_hat1 (true), x2 - x_hat2 (true)
    /observer_error/s s = B^T P e (the adaptation signal)
    /timing           loop lateness, compute time, sensor to command [µs]   (real-time runs only)
    /faults/status    the Status word of every cycle (a line)
    /faults/<NAME>    markers: a Status flag rising (SATURATED, G_FLOOR, ...; at the flag's bit value),
                      an overrun (OVERRUN), a recorder event (EVENT)
    /events           text log of the same, and of the recorder's fault events
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.protocol import Status

Cols = dict[str, np.ndarray]


@dataclass(frozen=True)
class Group:
    entity: str
    title: str
    names: tuple[str, ...]
    colors: tuple[tuple[int, int, int], ...]
    values: Callable[[Cols], np.ndarray]     # (N, len(names)) float64
    timing_only: bool = False
    hidden: tuple[str, ...] = ()             # series shown only when ticked in the legend


_BLUE, _ORANGE, _GREEN, _GREY, _RED, _PURPLE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (150, 150, 150),
                                                 (214, 39, 40), (148, 103, 189))
_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
            (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


def _stack(*arrays: np.ndarray) -> np.ndarray:
    return np.column_stack(arrays).astype(np.float64, copy=False)


def groups(n_f: int, n_g: int) -> list[Group]:
    pal = _PALETTE
    return [
        Group("/angle", "x1, x_hat1 and y_d [rad]", ("x1 (true)", "x_hat1", "y_d", "y (measured)"),
              (_BLUE, _ORANGE, _GREEN, _GREY),
              lambda c: _stack(c["x1_rad"], c["x_hat1_rad"], c["yd_rad"], c["y_rad"]), hidden=("y (measured)",)),
        Group("/velocity", "x2 and x_hat2 [rad/s]", ("x2 (true)", "x_hat2", "y_d'"), (_BLUE, _ORANGE, _GREEN),
              lambda c: _stack(c["x2_rad_s"], c["x_hat2_rad_s"], c["yd_dot"])),
        Group("/force", "u and u_a", ("u [N]", "u_a", "u_c [N]"), (_BLUE, _RED, _GREY),
              lambda c: _stack(c["u_n"], c["u_a"], c["u_c_n"]), hidden=("u_c [N]",)),
        Group("/theta/f", "θ_f", tuple(f"θ_f[{i}]" for i in range(n_f)),
              tuple(pal[i % len(pal)] for i in range(n_f)), lambda c: c["theta_f"]),
        Group("/theta/g", "θ_g", tuple(f"θ_g[{i}]" for i in range(n_g)),
              tuple(pal[(i + 5) % len(pal)] for i in range(n_g)), lambda c: c["theta_g"]),
        Group("/observer_error", "observer error", ("y - x_hat1", "x1 - x_hat1 (true)", "x2 - x_hat2 (true)"),
              (_BLUE, _ORANGE, _GREEN),
              lambda c: _stack(c["obs_err_rad"], c["x1_rad"] - c["x_hat1_rad"], c["x2_rad_s"] - c["x_hat2_rad_s"])),
        Group("/observer_error/s", "s", ("s = B^T P e",), (_PURPLE,), lambda c: _stack(c["s"])),
        Group("/timing", "loop lateness and compute time [µs]", ("lateness", "compute", "sensor to command"),
              (_RED, _BLUE, _GREEN),
              lambda c: _stack((c["woke_ns"] - c["scheduled_ns"]) / 1e3, c["compute_ns"] / 1e3,
                               (c["command_tx_ns"] - c["sensor_rx_ns"]) / 1e3),
              timing_only=True),
    ]


FLAGS: tuple[tuple[str, int], ...] = tuple((f.name or str(f.value), int(f.value)) for f in Status if f.value)
MARKERS: tuple[Any, ...] = ("cross", "circle", "diamond", "square", "up", "down", "asterisk", "plus")
MAX_TEXT_EVENTS = 20000      # text entries per recording (markers are unlimited)
# marker heights: a Status flag's marker sits at its bit value, on the status-word line
OVERRUN_HEIGHT = float(2 * max(bit for _, bit in FLAGS))
EVENT_HEIGHT = 2 * OVERRUN_HEIGHT


# the plots of the default view: (origin, title, entities whose visible series set its y range)
PLOTS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("/angle", "x1, x_hat1 and y_d [rad]", ("/angle",)),
    ("/velocity", "x2 and x_hat2 [rad/s]", ("/velocity",)),
    ("/force", "u [N] and u_a", ("/force",)),
    ("/theta", "θ_f and θ_g", ("/theta/f", "/theta/g")),
    ("/observer_error", "observer error", ("/observer_error", "/observer_error/s")),
    ("/timing", "loop lateness and compute time [µs]", ("/timing",)),
    ("/faults", "faults (markers)", ()),
)
DEFAULT_TRANSIENT_S = 1.0      # the transient tab's span before the data say otherwise (live view)
TRANSIENT_KEEP_S = 60.0        # the transient is looked for in the run's first minute


class Extent:
    """What the default view should show, learnt from the data as they are sent: the transient
    (from the start until the tracking error |y - y_d| has fallen below 5 % of its peak, or
    0.01 rad, for good; shown twice as long, at least 0.5 s) and, per plot, the y range of its
    visible series over the transient and over the whole run, peaks included."""

    def __init__(self, groups: Sequence[Group]) -> None:
        self._groups = groups
        self.t0_s: float | None = None
        self.t1_s: float | None = None
        self._whole: dict[str, tuple[float, float]] = {}
        self._early: list[tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]] = []   # (t, |e|, entity -> values)

    def update(self, cols: Cols, has_timing: bool) -> None:
        t = np.asarray(cols["t_s"], dtype=np.float64)
        if not len(t):
            return
        self.t0_s = float(t[0]) if self.t0_s is None else min(self.t0_s, float(t[0]))
        self.t1_s = float(t[-1]) if self.t1_s is None else max(self.t1_s, float(t[-1]))
        vals: dict[str, np.ndarray] = {}
        for g in self._groups:
            if (g.timing_only and not has_timing) or not g.names:
                continue
            shown = [i for i, n in enumerate(g.names) if n not in g.hidden]
            v = np.asarray(g.values(cols), dtype=np.float64)[:, shown]
            vals[g.entity] = v
            lo, hi = _finite_range(v)
            if lo is not None:
                old = self._whole.get(g.entity)
                self._whole[g.entity] = (lo, hi) if old is None else (min(old[0], lo), max(old[1], hi))
        early = t < self.t0_s + TRANSIENT_KEEP_S
        if early.any():
            err = np.abs(np.asarray(cols["y_rad"], dtype=np.float64) - np.asarray(cols["yd_rad"], dtype=np.float64))
            self._early.append((t[early], err[early], {k: v[early] for k, v in vals.items()}))

    def transient(self) -> tuple[float, float]:
        """(start, end) of the transient tab, in the `time` timeline's seconds."""
        if self.t0_s is None:
            return 0.0, DEFAULT_TRANSIENT_S
        t = np.concatenate([e[0] for e in self._early])
        err = np.concatenate([e[1] for e in self._early])
        ok = np.isfinite(err)
        if not ok.any():
            return self.t0_s, min(self.t1_s, self.t0_s + DEFAULT_TRANSIENT_S)
        band = max(0.05 * float(err[ok].max()), 0.01)
        large = np.flatnonzero(ok & (err > band))
        settled = float(t[large[-1]]) if len(large) else self.t0_s
        end = self.t0_s + max(0.5, 2.0 * (settled - self.t0_s))
        return self.t0_s, min(self.t1_s, end)

    def ranges(self, start: float | None = None, end: float | None = None) -> dict[str, tuple[float, float]]:
        """origin -> padded (low, high) of its plot over [start, end] (default: the whole run)."""
        if start is None:
            per = self._whole
        else:
            per = {}
            for t, _, vals in self._early:
                sel = (t >= start) & (t <= end)
                for k, v in vals.items():
                    lo, hi = _finite_range(v[sel])
                    if lo is not None:
                        old = per.get(k)
                        per[k] = (lo, hi) if old is None else (min(old[0], lo), max(old[1], hi))
        out = {}
        for origin, _, entities in PLOTS:
            rs = [per[e] for e in entities if e in per]
            if rs:
                lo, hi = min(r[0] for r in rs), max(r[1] for r in rs)
                pad = 0.05 * (hi - lo) if hi > lo else max(abs(hi), 1.0) * 0.05
                out[origin] = (lo - pad, hi + pad)
        return out


def _finite_range(v: np.ndarray) -> tuple[float | None, float | None]:
    f = v[np.isfinite(v)]
    return (float(f.min()), float(f.max())) if f.size else (None, None)


def blueprint(*, has_timing: bool = True, extent: Extent | None = None) -> Any:
    """Two tabs: the transient (the first seconds, where the error is large) and the whole run;
    y ranges that hold every peak of the visible series when extent knows the data.  The time
    cursor follows the data (at the end of a recording: a paused cursor at 0 plots nothing)."""
    import rerun.blueprint as rrb

    start, end = (0.0, DEFAULT_TRANSIENT_S) if extent is None else extent.transient()
    whole = None if extent is None or extent.t1_s is None else (extent.t0_s, extent.t1_s)

    def tab(span: tuple[float, float] | None, ranges: dict[str, tuple[float, float]], label: str) -> Any:
        views = []
        for origin, title, _ in PLOTS:
            if origin == "/timing" and not has_timing:
                continue
            axis_x = rrb.archetypes.TimeAxis(link="Independent") if span is None else rrb.archetypes.TimeAxis(
                link="Independent", view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.absolute(seconds=span[0]),
                                                             end=rrb.TimeRangeBoundary.absolute(seconds=span[1])))
            r = ranges.get(origin)
            views.append(rrb.TimeSeriesView(
                origin=origin, name=title, axis_x=axis_x,
                axis_y=None if r is None else rrb.archetypes.ScalarAxis(range=r),
                plot_legend=rrb.archetypes.PlotLegend("RightTop")))
        return rrb.Grid(*views, grid_columns=2, name=label)

    tabs = rrb.Tabs(
        tab((start, end), {} if extent is None else extent.ranges(start, end),
            f"transient ({start:g}–{end:.3g} s)"),
        tab(whole, {} if extent is None else extent.ranges(), "whole run"),
        active_tab=0)
    return rrb.Blueprint(
        rrb.Vertical(tabs, rrb.TextLogView(origin="/events", name="events"), row_shares=[5, 1]),
        rrb.TimePanel(timeline="time", state="collapsed", play_state="following"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


class RunView:
    """Sends batches of cycle columns to one RecordingStream; keeps the state that spans batches."""

    def __init__(self, rec: Any, n_f: int, n_g: int, *, has_timing: bool | None = None) -> None:
        self.rec = rec
        self.n_f, self.n_g = n_f, n_g
        self.groups = groups(n_f, n_g)
        self.has_timing = has_timing
        self._prev_status = 0
        self._texts = 0
        self._static_sent = False
        self.extent = Extent(self.groups)

    def _send_static(self) -> None:
        import rerun as rr
        for g in self.groups:
            if g.timing_only and not self.has_timing:
                continue
            if not g.names:
                continue
            # min/max per pixel column: a zoomed-out plot keeps its peaks (the default averages them away)
            rr.log(g.entity, rr.SeriesLines(names=list(g.names), colors=list(g.colors),
                                            visible_series=[n not in g.hidden for n in g.names],
                                            aggregation_policy="MinMax"),
                   static=True, recording=self.rec)
        rr.log("/faults/status", rr.SeriesLines(names=["status word"], colors=[_GREY], widths=[1.0]), static=True,
               recording=self.rec)
        for i, (name, _) in enumerate(FLAGS + (("OVERRUN", 0), ("EVENT", 0))):
            rr.log(f"/faults/{name}", rr.SeriesPoints(names=[name], markers=[MARKERS[i % len(MARKERS)]],
                                                      colors=[_PALETTE[i % len(_PALETTE)]], marker_sizes=[6.0]),
                   static=True, recording=self.rec)
        self._static_sent = True

    def _indexes(self, cycle: np.ndarray, t_s: np.ndarray) -> list[Any]:
        import rerun as rr
        return [rr.TimeColumn("cycle", sequence=cycle), rr.TimeColumn("time", duration=t_s)]

    def send(self, cols: Cols, *, faults: bool = True, extent: bool = True) -> None:
        """One batch: every series entity once; fault markers unless faults=False; the extent of
        the default view learns from it unless extent=False (the caller fed it the full batch)."""
        import rerun as rr
        n = len(cols["cycle"])
        if n == 0:
            return
        if self.has_timing is None:
            self.has_timing = bool(np.any(cols["scheduled_ns"] != 0))
        if not self._static_sent:
            self._send_static()
        if extent:
            self.extent.update(cols, bool(self.has_timing))
        idx = self._indexes(cols["cycle"], cols["t_s"])
        for g in self.groups:
            if (g.timing_only and not self.has_timing) or not g.names:
                continue
            v = np.ascontiguousarray(g.values(cols), dtype=np.float64)
            k = v.shape[1]
            col = rr.Scalars.columns(scalars=v.reshape(-1))
            rr.send_columns(g.entity, indexes=idx, columns=col.partition(np.full(n, k)), recording=self.rec)
        if faults:
            self.send_faults(cols)

    def blueprint(self) -> Any:
        """The default blueprint for what was sent so far (the transient and the peaks known)."""
        return blueprint(has_timing=bool(self.has_timing), extent=self.extent)

    def send_faults(self, cols: Cols) -> None:
        """Markers where a Status flag rises and at every overrun, with text entries."""
        if len(cols["cycle"]) == 0:
            return
        if not self._static_sent:
            self._send_static()
        st = cols["status"].astype(np.int64)
        prev = np.concatenate(([self._prev_status], st[:-1]))
        self._prev_status = int(st[-1])
        texts: list[tuple[int, float, str, str]] = []
        import rerun as rr
        rr.send_columns("/faults/status", indexes=self._indexes(cols["cycle"], cols["t_s"]),
                        columns=rr.Scalars.columns(scalars=st.astype(np.float64)), recording=self.rec)
        for name, bit in FLAGS:
            rise = np.flatnonzero(((st & bit) != 0) & ((prev & bit) == 0))
            if len(rise):
                self._markers(name, cols, rise, float(bit))
                for i in rise[: max(0, MAX_TEXT_EVENTS - self._texts - len(texts))].tolist():
                    texts.append((int(cols["cycle"][i]), float(cols["t_s"][i]), f"{name} set",
                                  "ERROR" if name == "NUMERICAL" else "WARN"))
        ov = np.flatnonzero(cols["overrun"])
        if len(ov):
            self._markers("OVERRUN", cols, ov, OVERRUN_HEIGHT)
            for i in ov[: max(0, MAX_TEXT_EVENTS - self._texts - len(texts))].tolist():
                texts.append((int(cols["cycle"][i]), float(cols["t_s"][i]), "overrun", "WARN"))
        self._send_texts(texts)

    def _markers(self, name: str, cols: Cols, where: np.ndarray, height: float) -> None:
        import rerun as rr
        rr.send_columns(f"/faults/{name}", indexes=self._indexes(cols["cycle"][where], cols["t_s"][where]),
                        columns=rr.Scalars.columns(scalars=np.full(len(where), height)), recording=self.rec)

    def _send_texts(self, texts: Sequence[tuple[int, float, str, str]]) -> None:
        import rerun as rr
        if not texts:
            return
        texts = sorted(texts)
        self._texts += len(texts)
        rr.send_columns("/events", indexes=self._indexes(np.array([t[0] for t in texts]),
                                                         np.array([t[1] for t in texts])),
                        columns=rr.TextLog.columns(text=[f"cycle {t[0]}: {t[2]}" for t in texts],
                                                   level=[t[3] for t in texts]), recording=self.rec)

    def send_events(self, events: Sequence[tuple[int, float, str, str]]) -> None:
        """Recorder events: (cycle, t_s, text, level); shown as EVENT markers and text."""
        import rerun as rr
        if not events:
            return
        if not self._static_sent:
            self._send_static()
        c = np.array([e[0] for e in events])
        t = np.array([e[1] for e in events])
        rr.send_columns("/faults/EVENT", indexes=self._indexes(c, t),
                        columns=rr.Scalars.columns(scalars=np.full(len(c), EVENT_HEIGHT)),
                        recording=self.rec)
        self._send_texts(events)


def records_to_columns(records: Sequence[Any], n_f: int, n_g: int) -> Cols:
    """CycleRecords (hil.cycle) as the columns read_cycles returns (for the live view)."""
    n = len(records)
    nan = float("nan")
    cyc = np.fromiter((r[0] for r in records), np.int64, n)
    tm = np.array([r[1] for r in records], dtype=np.int64).reshape(n, 6)
    d = [r[2] for r in records]
    tr = np.array([(nan, nan) if r[3] is None else r[3] for r in records], dtype=np.float64).reshape(n, 2)

    def f(i: int) -> np.ndarray:
        return np.fromiter((x[i] for x in d), np.float64, n)

    yd = np.array([x[2][:3] for x in d], dtype=np.float64).reshape(n, 3)
    xh = np.array([x[3][:2] for x in d], dtype=np.float64).reshape(n, 2)

    def theta(i: int, k: int) -> np.ndarray:
        out = np.full((n, k), nan)
        for j, x in enumerate(d):
            v = x[i][:k]
            out[j, :len(v)] = v
        return out

    y = f(1)
    return {"cycle": cyc, "t_s": f(0), "scheduled_ns": tm[:, 0], "woke_ns": tm[:, 1], "sensor_rx_ns": tm[:, 2],
            "command_tx_ns": tm[:, 3], "compute_ns": tm[:, 4], "overrun": tm[:, 5].astype(bool), "y_rad": y,
            "yd_rad": yd[:, 0], "yd_dot": yd[:, 1], "yd_ddot": yd[:, 2], "x_hat1_rad": xh[:, 0],
            "x_hat2_rad_s": xh[:, 1], "x1_rad": tr[:, 0], "x2_rad_s": tr[:, 1], "f_hat": f(4), "g_hat": f(5),
            "u_c_n": f(6), "u_a": f(7), "u_n": f(8), "s": f(9),
            "status": np.fromiter((x[10] for x in d), np.int64, n), "obs_err_rad": y - xh[:, 0],
            "theta_f": theta(11, n_f), "theta_g": theta(12, n_g)}
