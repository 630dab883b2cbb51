"""logs.annotate: events added to a finished (or a killed writer's) log, everything else kept;
checked with the python `mcap` reader as well as our own."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.errors import LogError
from logs import annotate
from logs.annotate import Annotation, add_events
from logs.reader import LogFile, read_cycles, read_events
from logs.testing import bench_frames, synthetic_records, write_log

T0 = 1_000_000_000_000          # synthetic_records: cycle k is scheduled at T0 + k ms


def _everything(path: Path) -> tuple[list, dict, dict]:
    """(messages as (topic, log_time, sequence, data), attachments, metadata) by the mcap reader."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        r = make_reader(f)
        msgs = [(ch.topic, m.log_time, m.sequence, m.data) for _, ch, m in r.iter_messages(log_time_order=False)]
        att = {a.name: (a.media_type, a.data, a.log_time) for a in r.iter_attachments()}
        meta = {m.name: m.metadata for m in r.iter_metadata()}
    return msgs, att, meta


@pytest.fixture
def log(tmp_path: Path) -> Path:
    recs = synthetic_records(300)
    p = tmp_path / "run.mcap"
    write_log(p, recs, frames=bench_frames(recs), chunk_bytes=16 * 1024,
              events=[dict(kind="SENSOR_TIMEOUT", message="no SENSOR", cycle=250)])
    return p


def test_events_are_added_and_everything_else_is_kept(log: Path) -> None:
    msgs0, att0, meta0 = _everything(log)
    cols0 = read_cycles(log)
    added = [Annotation(T0 + 100 * 1_000_000 + 500_000, "FAULT_START", "SIGSTOP controller"),
             Annotation(T0 - 5_000_000, "FAULT_START", "before the first cycle", source="plant"),
             Annotation(T0 + 10**9, "FAULT_START", "SIGKILL controller (after its last cycle)")]
    assert add_events(log, added, by="campaign") == 3
    msgs, att, meta = _everything(log)
    new = [m for m in msgs if m not in msgs0]
    assert [m for m in msgs if m in msgs0] == msgs0          # every message, in order, byte for byte
    assert len(new) == 3 and {m[0] for m in new} == {"/hil/event"}
    assert att == att0
    assert {k: v for k, v in meta.items() if k != "hil.annotations"} == meta0
    assert meta["hil.annotations"] == {"by": "campaign", "events": "3", "original": "finalised"}
    cols = read_cycles(log)
    assert cols.keys() == cols0.keys()
    for k in cols0:                                            # NaN (no truth) equals NaN here
        np.testing.assert_array_equal(cols[k], cols0[k], err_msg=k)
    ev = {e.message: e for e in read_events(log)}
    assert ev["no SENSOR"].cycle == 250
    assert ev["SIGSTOP controller"].cycle == 100                 # the last cycle logged before it
    assert ev["before the first cycle"].cycle == 0 and ev["before the first cycle"].source == "plant"
    assert ev["SIGKILL controller (after its last cycle)"].cycle == 299
    off = int(meta["hil.log"]["monotonic_to_epoch_ns"])
    assert ev["SIGSTOP controller"].log_time_ns == off + added[0].monotonic_ns
    assert ev["SIGSTOP controller"].timestamp_ns == added[0].monotonic_ns


def test_a_killed_writers_log_keeps_its_complete_chunks_and_says_so(log: Path) -> None:
    data = log.read_bytes()
    with LogFile(log) as lf:
        cut = lf.chunks[3].offset + 20                           # inside the fourth chunk
    log.write_bytes(data[:cut])
    with LogFile(log, recover=True) as lf:
        n = lf.count_complete("cycle")
    assert 0 < n < 300
    with pytest.raises(LogError, match="not finalised"):
        read_cycles(log)
    add_events(log, [Annotation(T0 + 10**9, "FAULT_START", "SIGKILL controller")], by="campaign")
    cols = read_cycles(log)                                      # now finalised: no --recover needed
    assert len(cols["cycle"]) == n
    _, _, meta = _everything(log)
    assert meta["hil.annotations"]["original"].startswith("not finalised")
    assert "hil.log_end" not in meta                             # the original had none
    assert [e.cycle for e in read_events(log)] == [n - 1]


def test_a_failed_rewrite_leaves_the_original_untouched(log: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    before = log.read_bytes()

    def full_disk(self: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(annotate.McapWriter, "finish", full_disk)
    with pytest.raises(OSError, match="No space"):
        add_events(log, [Annotation(T0, "FAULT_START", "x")], by="campaign")
    assert log.read_bytes() == before
    assert sorted(p.name for p in log.parent.iterdir()) == ["run.mcap"]


def test_not_a_hil_log_is_a_clear_error(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(b"not mcap at all")
    with pytest.raises(LogError, match="not an MCAP file"):
        add_events(p, [], by="campaign")
