"""`hil log info` and `hil log export`: what a log holds, and its raw frames for CAN tools."""

from __future__ import annotations

import datetime as _dt
import os
from pathlib import Path
from typing import Any

import numpy as np

from controller.protocol import Status
from hil.errors import LogError
from logs import schema
from logs.reader import DEFAULT_BATCH, LogFile, batches_from_parts, cycle_layout, iter_parts, open_log, read_frames, run_info


def _stats_us(ns: np.ndarray) -> dict[str, float] | None:
    if len(ns) == 0:
        return None
    us = ns.astype(np.float64) / 1e3
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max()), "mean_us": float(us.mean())}


def _dbc(text: str) -> Any:
    if not text:
        return None
    try:
        import cantools
        return cantools.database.load_string(text, database_format="dbc", strict=False)
    except Exception:  # noqa: BLE001 - an unreadable DBC only loses the names
        return None


class _CycleStats:
    """Running summary of the cycles, batch by batch (bounded memory on hour-long logs)."""

    def __init__(self) -> None:
        self.n = 0
        self.first_cycle: int | None = None
        self.last_cycle: int | None = None
        self.t0 = self.t1 = 0.0
        self.lt0 = self.lt1 = 0
        self.gaps = 0
        self.overruns = 0
        self.late: list[np.ndarray] = []
        self.compute: list[np.ndarray] = []
        self.latency: list[np.ndarray] = []
        self.flags: dict[str, dict[str, int]] = {}

    def add(self, c: dict[str, np.ndarray]) -> None:
        n = len(c["cycle"])
        if not n:
            return
        cyc = c["cycle"]
        if self.last_cycle is not None and cyc[0] != self.last_cycle + 1:
            self.gaps += 1
        self.gaps += int(np.count_nonzero(np.diff(cyc) != 1))
        if self.first_cycle is None:
            self.first_cycle, self.t0, self.lt0 = int(cyc[0]), float(c["t_s"][0]), int(c["log_time_ns"][0])
        self.last_cycle, self.t1, self.lt1 = int(cyc[-1]), float(c["t_s"][-1]), int(c["log_time_ns"][-1])
        self.overruns += int(np.count_nonzero(c["overrun"]))
        real = c["scheduled_ns"] != 0
        if real.any():
            both = real & (c["sensor_rx_ns"] != 0) & (c["command_tx_ns"] != 0)
            self.late.append((c["woke_ns"] - c["scheduled_ns"])[real])
            self.compute.append(c["compute_ns"][real])
            self.latency.append((c["command_tx_ns"] - c["sensor_rx_ns"])[both])
        st = c["status"]
        for f in Status:
            if not f.value:
                continue
            on = (st & int(f.value)) != 0
            k = int(np.count_nonzero(on))
            if k:
                d = self.flags.setdefault(f.name or str(f.value), {"cycles": 0, "first_cycle": int(cyc[np.argmax(on)])})
                d["cycles"] += k
        self.n += n


class _FrameStats:
    """Running per-id counts, and the faults that *_STATUS frames report (decoded with the DBC)."""

    def __init__(self, db: Any) -> None:
        self.n = 0
        self.ids: dict[int, list[int]] = {}          # id -> [count, rx, tx]
        self.status_msgs: dict[int, Any] = {}
        if db is not None:
            for name in ("PLANT_STATUS", "CONTROLLER_STATUS"):
                try:
                    m = db.get_message_by_name(name)
                    self.status_msgs[m.frame_id] = m
                except KeyError:
                    pass
        self.decoded: dict[bytes, tuple[int, int] | None] = {}   # distinct payload -> (state, fault)
        self.faults: dict[tuple[str, int], dict[str, Any]] = {}

    def add(self, fr: dict[str, np.ndarray]) -> None:
        from hil.protocol import Fault

        self.n += len(fr["arbitration_id"])
        ids, inv = np.unique(fr["arbitration_id"], return_inverse=True)
        for i, aid in enumerate(ids.tolist()):
            sel = inv == i
            d = fr["direction"][sel]
            e = self.ids.setdefault(aid, [0, 0, 0])
            e[0] += int(sel.sum())
            e[1] += int(np.count_nonzero(d == 1))
            e[2] += int(np.count_nonzero(d == 2))
        for aid, msg in self.status_msgs.items():
            for i in np.flatnonzero(fr["arbitration_id"] == aid).tolist():
                data = bytes(fr["data"][i, :fr["dlc"][i]])
                if data not in self.decoded:         # counters and CRCs repeat: decode each payload once
                    try:
                        sig = msg.decode(data, decode_choices=False, scaling=False)
                        self.decoded[data] = (int(sig.get("state", -1)), int(sig.get("fault", 0)))
                    except Exception:  # noqa: BLE001 - a malformed frame is not a fault report
                        self.decoded[data] = None
                got = self.decoded[data]
                if got is None or not got[1] or (msg.name, got[1]) in self.faults:
                    continue
                try:
                    fname = Fault(got[1]).name
                except ValueError:
                    fname = str(got[1])
                self.faults[(msg.name, got[1])] = {"sender": msg.name, "fault": fname, "code": got[1],
                                                    "first_log_time_ns": int(fr["log_time_ns"][i]), "state": got[0]}


def summarize(path: str | Path, *, recover: bool = False) -> dict[str, Any]:
    """Everything `hil log info` prints, as a JSON-able dict (one streaming pass over the chunks)."""
    with open_log(path, recover=recover) as lf:
        info = run_info(lf)
        chans = lf.channels()
        layout = cycle_layout(lf)
        db = _dbc(info.dbc_text)
        cs, fs = _CycleStats(), _FrameStats(db)
        events: list[Any] = []

        def parts() -> Any:
            for p in iter_parts(lf, cycles=True, frames=True, events=True):
                if p.frames is not None:
                    fs.add(p.frames)
                events.extend(p.events)
                yield p

        for batch in batches_from_parts(parts(), layout, DEFAULT_BATCH):
            cs.add(batch)
        n_chunks = len(lf.chunks)
        comp = sorted({c.compression or "none" for c in lf.chunks})
        usize = sum(c.uncompressed_size for c in lf.chunks)
        csize = sum(c.data_len for c in lf.chunks)
        truncated_at = lf.truncated_at
        library = lf.library
        attachments = {k: len(v[1]) for k, v in lf.attachments.items()}
        damage = list(lf.damage)
    size = os.path.getsize(path)
    n = cs.n
    out: dict[str, Any] = {
        "file": str(path), "bytes": size, "finalised": info.finalised,
        "truncated_at": None if info.finalised else truncated_at,
        "damage": damage,            # what --recover skipped or rescanned (empty for an intact file)
        "schema": {"version": info.schema_version, "package": info.metadata.get("schema_package", ""),
                   "library": library},
        "run": {"source": info.source, "scenario": info.config_doc.get("name", ""),
                "case_index": info.case_index, "case_name": info.case_name, "x0": info.x0,
                "controller": info.controller_kind, "period_s": info.period_s,
                "n_theta_f": info.n_theta_f, "n_theta_g": info.n_theta_g,
                "hil_version": info.hil_version, "git_revision": info.git_revision, "git_dirty": info.git_dirty,
                "created_utc": info.metadata.get("created_utc", "")},
        "chunks": {"count": n_chunks, "compression": comp, "uncompressed_bytes": usize, "compressed_bytes": csize},
        "recorder": {k: info.end.get(k) for k in ("dropped_cycles", "dropped_frames", "dropped_events",
                                                  "queue_high_water", "reason", "writer_error")} if info.end else None,
        "attachments": attachments,
        "rates": {"cycles": "cycles per second of run time (t = cycle * period)",
                  "channels": "messages per second of MCAP log time: the wall clock over CAN, run time in a "
                              "simulation"},
    }
    counts = {schema.CYCLE_TOPIC: n, schema.FRAME_TOPIC: fs.n, schema.EVENT_TOPIC: len(events)}
    span: float | None = None
    if n:
        duration = (cs.t1 - cs.t0) + info.period_s
        span = (cs.lt1 - cs.lt0) / 1e9 + info.period_s
        out["cycles"] = {"count": n, "first": cs.first_cycle, "last": cs.last_cycle, "gaps": cs.gaps,
                         "duration_s": duration, "rate_hz": n / duration if duration > 0 else None,
                         "log_time_span_s": span, "bytes_per_cycle": size / n}
    else:
        out["cycles"] = {"count": 0}
    out["channels"] = [{"topic": ch.topic, "schema": ch.schema_name, "encoding": ch.message_encoding,
                        "messages": counts.get(ch.topic, 0),
                        "rate_hz": (counts.get(ch.topic, 0) / span) if span else None}
                       for ch in sorted(chans.values(), key=lambda c: c.id)]
    timing: dict[str, Any] = {"present": False}
    if cs.late:
        timing = {"present": True, "lateness": _stats_us(np.concatenate(cs.late)),
                  "compute": _stats_us(np.concatenate(cs.compute)),
                  "sensor_to_command": _stats_us(np.concatenate(cs.latency)), "overruns": cs.overruns}
    out["timing"] = timing
    out["faults"] = {"status_flags": cs.flags, "overruns": cs.overruns,
                     "events": [{"cycle": e.cycle, "source": e.source, "kind": e.kind, "code": e.code,
                                 "message": e.message, "log_time_ns": e.log_time_ns} for e in events[:50]],
                     "events_total": len(events),
                     "can_status_faults": sorted(fs.faults.values(), key=lambda d: d["first_log_time_ns"])}
    per_id = []
    for aid in sorted(fs.ids):
        cnt, rx, tx = fs.ids[aid]
        name = ""
        if db is not None:
            try:
                name = db.get_message_by_frame_id(aid).name
            except KeyError:
                name = "?"
        per_id.append({"id": aid, "name": name, "count": cnt, "rx": rx, "tx": tx,
                       "rate_hz": float(cnt / span) if span else None})
    out["frames_by_id"] = per_id
    return out


def _fmt_stats(s: dict[str, float] | None) -> str:
    if not s:
        return "-"
    return f"median {s['median_us']:.1f} µs, p99 {s['p99_us']:.1f} µs, max {s['max_us']:.1f} µs"


def format_info(d: dict[str, Any]) -> str:
    r = d["run"]
    lines = []
    state = "finalised" if d["finalised"] else f"NOT FINALISED (cut at byte {d['truncated_at']}; read with --recover)"
    lines.append(f"file        {d['file']}  ({d['bytes'] / 1e6:.2f} MB, {state})")
    for what in d["damage"]:
        lines.append(f"DAMAGED     {what}")
    lines.append(f"schema      {d['schema']['package']} (log schema version {d['schema']['version']}), "
                 f"written by {d['schema']['library']}")
    dirty = {True: ", dirty", False: "", None: ""}[r["git_dirty"]]
    lines.append(f"recorded    hil {r['hil_version']}, git {r['git_revision'][:12]}{dirty}, {r['created_utc']}")
    case = "-" if r["case_index"] is None else f"{r['case_index']} {r['case_name']!r}, x0 {r['x0']}"
    lines.append(f"run         {r['source']}: scenario {r['scenario']!r}, case {case}")
    lines.append(f"controller  {r['controller']}, period {r['period_s'] * 1e3:g} ms, "
                 f"theta_f {r['n_theta_f']}, theta_g {r['n_theta_g']}")
    c = d["cycles"]
    t = d["timing"]
    if c["count"]:
        lines.append(f"cycles      {c['count']} (cycle {c['first']}..{c['last']}, "
                     f"{'no gaps' if not c['gaps'] else str(c['gaps']) + ' GAPS'}), {c['duration_s']:.3f} s of run time "
                     f"(t = cycle x period): {c['rate_hz']:.1f} Hz of run time")
        lines.append(f"size        {c['bytes_per_cycle']:.1f} B/cycle; {d['chunks']['count']} chunks "
                     f"({', '.join(d['chunks']['compression'])}, {d['chunks']['uncompressed_bytes'] / max(1, d['chunks']['compressed_bytes']):.1f}x)")
    else:
        lines.append("cycles      0")
    if c["count"] and t["present"]:
        clock = (f"log time is the wall clock, {c['log_time_span_s']:.3f} s for this run: a lockstep run "
                 f"goes as fast as the bus allows, so its rates differ from the cycle rate")
    elif c["count"]:
        clock = "a simulation has no clock: log time is run time"
    else:
        clock = ""
    lines.append("channels    message counts; Hz = messages per second of log time")
    if clock:
        lines.append(f"            ({clock})")
    for ch in d["channels"]:
        rate = "" if ch["rate_hz"] is None or not ch["messages"] else f"{ch['rate_hz']:10.1f} Hz"
        lines.append(f"  {ch['topic']:<12} {ch['schema']:<22} {ch['messages']:>9}  {rate}")
    for f in d["frames_by_id"]:
        rate = "" if f["rate_hz"] is None else f"{f['rate_hz']:10.1f} Hz"
        lines.append(f"    0x{f['id']:03X} {f['name']:<18} {f['count']:>9}  rx {f['rx']}, tx {f['tx']} {rate}")
    if t["present"]:
        lines.append("timing")
        lines.append(f"  lateness          {_fmt_stats(t['lateness'])}")
        lines.append(f"  compute           {_fmt_stats(t['compute'])}")
        lines.append(f"  sensor->command   {_fmt_stats(t['sensor_to_command'])}")
        lines.append(f"  overruns          {t['overruns']}")
    else:
        lines.append("timing      none (simulation: no clock)")
    fa = d["faults"]
    lines.append("faults")
    if fa["status_flags"]:
        lines.append("  status flags    " + "; ".join(f"{k} in {v['cycles']} cycles (first at {v['first_cycle']})"
                                                   for k, v in fa["status_flags"].items()))
    else:
        lines.append("  status flags    none")
    lines.append(f"  overruns        {fa['overruns']}")
    if fa["can_status_faults"]:
        for s in fa["can_status_faults"]:
            lines.append(f"  CAN status      {s['sender']} reported {s['fault']} (code {s['code']}) "
                         f"at {utc(s['first_log_time_ns'])}")
    lines.append(f"  events          {fa['events_total']}")
    for e in fa["events"][:10]:
        at = f"cycle {e['cycle']}" if e["cycle"] >= 0 else "-"
        lines.append(f"    {at}: {e['source']} {e['kind']} {e['message']}".rstrip())
    rec = d["recorder"]
    if rec:
        lines.append(f"recorder    dropped {rec['dropped_cycles']} cycles, {rec['dropped_frames']} frames, "
                     f"{rec['dropped_events']} events; queue high water {rec['queue_high_water'] or '-'}; "
                     f"stop: {rec['reason']}{'; WRITER ERROR ' + rec['writer_error'] if rec['writer_error'] else ''}")
    else:
        lines.append("recorder    no end record (not finalised)")
    lines.append("attachments " + ", ".join(f"{k} ({v} B)" for k, v in d["attachments"].items()))
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# export

FORMATS = ("blf", "asc", "csv")


def export_frames(path: str | Path, out: str | Path, fmt: str, *, recover: bool = False,
                  clock: str = "log") -> int:
    """Write the raw CAN frames with python-can's writer for fmt; returns the frame count.

    clock: 'log' = MCAP log_time (Unix epoch, so tools show dates), 'monotonic' = the bench clock.
    """
    import can

    if fmt not in FORMATS:
        raise LogError(f"unknown export format {fmt!r} (choose from {', '.join(FORMATS)})")
    frames = read_frames(path, recover=recover)
    n = len(frames["timestamp_ns"])
    if n == 0:
        raise LogError(f"{path}: no CAN frames in this log (a simulation run records none)")
    writer_cls = {"blf": can.BLFWriter, "asc": can.ASCWriter, "csv": can.CSVWriter}[fmt]
    ts = (frames["log_time_ns"] if clock == "log" else frames["timestamp_ns"]).astype(np.float64) / 1e9
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    with writer_cls(str(out)) as w:
        data, dlc, aid = frames["data"], frames["dlc"].tolist(), frames["arbitration_id"].tolist()
        ext, dirs = frames["is_extended_id"].tolist(), frames["direction"].tolist()
        for i in range(n):
            w.on_message_received(can.Message(timestamp=float(ts[i]), arbitration_id=aid[i], is_extended_id=ext[i],
                                              dlc=dlc[i], data=data[i, :dlc[i]].tobytes(), is_rx=dirs[i] != 2,
                                              is_fd=dlc[i] > 8))
    return n


def utc(ns: int) -> str:
    return _dt.datetime.fromtimestamp(ns / 1e9, _dt.timezone.utc).isoformat()


__all__ = ["FORMATS", "LogFile", "export_frames", "format_info", "summarize"]
