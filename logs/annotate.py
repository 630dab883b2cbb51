"""Events added to a finished log by whoever watched the run from outside: a campaign runner's
SIGSTOP / SIGKILL of a node, a link it set down, the start of a fault the emulator applied.

    add_events("runs/case3.mcap", [Annotation(t_ns, "FAULT_START", "SIGSTOP controller")], by="campaign")

The controller's own recorder cannot write these: it was stopped or killed when they happened.
The log is rewritten whole (a temporary file beside it, then ``os.replace``: the original stays
as it was until the new one is complete): every schema, channel, attachment, metadata record and
message copied as it was, chunk for chunk, then one chunk of the added events on /hil/event,
then a ``hil.annotations`` metadata record saying who added how many, and whether the original
was finalised. Times are the bench's monotonic clock, as for the recorder's own events (MCAP
log_time = that + the log's ``monotonic_to_epoch_ns``); each event is given the last cycle
logged at or before it (the first cycle for one before the run), so a review places it there.

A log that was not finalised (its writer was killed) is read as ``--recover`` would: its complete
chunks are copied and the annotations record says "not finalised"; the rewritten file is a
finalised MCAP, but it has no ``hil.log_end`` record, as the original had none.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil import __version__ as HIL_VERSION
from hil.errors import LogError
from logs import schema
from logs.mcapwriter import McapWriter
from logs.reader import LogFile

_HEAD = struct.Struct("<BQHIQQ")      # opcode, length, channel, sequence, log_time, publish_time


@dataclass(frozen=True)
class Annotation:
    monotonic_ns: int       # when it happened, on the bench's monotonic clock
    kind: str               # FAULT_START, FAULT_END, ... (the recorder's event kinds)
    message: str
    source: str = "campaign"
    code: int = 0


def add_events(path: str | Path, events: Sequence[Annotation], *, by: str) -> int:
    """Rewrite the log at path with ``events`` on its event channel; -> how many were added."""
    path = Path(path)
    with LogFile(path) as probe:
        finalised = probe.finalised
    with LogFile(path, recover=not finalised) as lf:
        meta = lf.hil_metadata()
        try:
            offset = int(meta["monotonic_to_epoch_ns"])
        except (KeyError, ValueError):
            raise LogError(f"{path}: its hil.log metadata has no monotonic_to_epoch_ns: events "
                           "cannot be placed in time") from None
        ev_ch = lf.channel_id("event", required=True)
        cyc_ch = lf.channel_id("cycle", required=True)
        assert ev_ch is not None and cyc_ch is not None       # required=True raises instead
        tmp = path.with_name(path.name + ".annotating")
        try:
            with open(tmp, "wb") as f:
                w = McapWriter(f, library=f"{lf.library} + hil/{HIL_VERSION} logs.annotate")
                for sid in sorted(lf.schemas):
                    name, enc, data = lf.schemas[sid]
                    if w.register_schema(name, enc, data) != sid:
                        raise LogError(f"{path}: its schema ids are not 1..n; cannot be rewritten")
                for cid in sorted(lf.channel_defs):
                    sid, topic, enc = lf.channel_defs[cid]
                    if w.register_channel(topic, enc, sid, lf.channel_meta.get(cid, {})) != cid:
                        raise LogError(f"{path}: its channel ids are not 1..n; cannot be rewritten")
                for name, (media, data) in lf.attachments.items():
                    lt, ct = lf.attachment_times[name]
                    w.add_attachment(name, media, data, log_time=lt, create_time=ct)
                for name, m in lf.metadata.items():
                    if name != "hil.log_end":
                        w.add_metadata(name, m)
                cycles: list[tuple[int, int]] = []   # (log_time, cycle) of every cycle copied
                n_before = 0              # events the log holds already (the sequence goes on)
                for data, index in lf.message_offsets():
                    for off in np.sort(np.concatenate(list(index.values()))) if index else ():
                        _, ln, ch, seq, lt, _pub = _HEAD.unpack_from(data, int(off))
                        w.add_message(ch, lt, data[int(off) + _HEAD.size:int(off) + 9 + ln], seq)
                        if ch == cyc_ch:
                            cycles.append((lt, seq))
                    n_before += len(index.get(ev_ch, ()))
                    w.flush_chunk()
                lts = np.array([c[0] for c in cycles], np.int64)
                ks = np.array([c[1] for c in cycles], np.int64)
                order = np.argsort(lts, kind="stable")
                lts, ks = lts[order], ks[order]
                cls = schema.message_classes(lf.schemas[lf.channel_defs[ev_ch][0]][2])[schema.EVENT_MESSAGE]
                for i, e in enumerate(sorted(events, key=lambda e: e.monotonic_ns)):
                    lt = offset + int(e.monotonic_ns)
                    j = int(np.searchsorted(lts, lt, side="right")) - 1
                    k = -1 if not len(ks) else int(ks[max(j, 0)])
                    m = cls(timestamp_ns=int(e.monotonic_ns), cycle=k, source=e.source, kind=e.kind,
                            code=int(e.code), message=e.message)
                    w.add_message(ev_ch, lt, m.SerializeToString(), (n_before + i) & 0xFFFFFFFF)
                w.flush_chunk()
                if "hil.log_end" in lf.metadata:
                    w.add_metadata("hil.log_end", lf.metadata["hil.log_end"])
                w.add_metadata("hil.annotations", {
                    "by": by, "events": str(len(events)),
                    "original": "finalised" if finalised else
                    f"not finalised (its writer was killed, or the file was cut at byte {lf.truncated_at}); "
                    f"its {len(lf.chunks)} complete chunks copied"})
                w.finish()
                f.flush()
                os.fsync(f.fileno())
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    os.replace(tmp, path)
    return len(events)
