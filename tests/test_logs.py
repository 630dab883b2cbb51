"""MCAP logs: round trips through three readers, frames and the DBC, export, info, recorder
behaviour (never blocking, counted drops, chunking, monotonic log_time), SIGKILL / SIGTERM,
bad input."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.cli import main as hil_main
from hil.cycle import CycleRecord
from hil.errors import LogError
from logs import schema
from logs.reader import read_cycles, read_events, read_frames, read_run_info
from logs.testing import bench_frames, synthetic_records, write_log

ROOT = Path(__file__).resolve().parent.parent
N_F, N_G = 5, 4


def bits(x: float) -> int:
    return int(np.array(x, dtype=np.float64).view(np.uint64))


def expected_fields(r: CycleRecord, n_f: int = N_F, n_g: int = N_G) -> dict[str, object]:
    """What the log must hold for record r, by schema field name."""
    d, tm = r.diag, r.timing
    x1, x2 = (math.nan, math.nan) if r.truth is None else r.truth
    out = {"cycle": r.cycle, "t_s": d.t_s, "scheduled_ns": tm.scheduled_ns, "woke_ns": tm.woke_ns,
           "sensor_rx_ns": tm.sensor_rx_ns, "command_tx_ns": tm.command_tx_ns, "compute_ns": tm.compute_ns,
           "overrun": tm.overrun, "y_rad": d.y_rad, "yd_rad": d.yd[0], "yd_dot": d.yd[1], "yd_ddot": d.yd[2],
           "x_hat1_rad": d.x_hat[0], "x_hat2_rad_s": d.x_hat[1], "x1_rad": x1, "x2_rad_s": x2, "f_hat": d.f_hat,
           "g_hat": d.g_hat, "u_c_n": d.u_c_n, "u_a": d.u_a, "u_n": d.u_n, "s": d.s, "status": d.status,
           "obs_err_rad": d.y_rad - d.x_hat[0]}
    for i in range(n_f):
        out[f"theta_f_{i}"] = d.theta_f[i]
    for i in range(n_g):
        out[f"theta_g_{i}"] = d.theta_g[i]
    return out


def same_value(a: object, b: object) -> bool:
    """Equal numerically (NaN == NaN; -0.0 == 0.0): for readers that drop the sign of zero."""
    if isinstance(b, float) or isinstance(a, float):
        return (math.isnan(a) and math.isnan(b)) or a == b  # type: ignore[arg-type]
    return bool(a == b)


def same(a: object, b: object) -> bool:
    """Equal as logged: floats bit for bit (NaN == NaN, -0.0 != 0.0), ints/bools by value."""
    if isinstance(b, float) or isinstance(a, float):
        return bits(float(a)) == bits(float(b))  # type: ignore[arg-type]
    return bool(a == b) and type(a) is not float


@pytest.fixture(scope="module")
def records() -> list[CycleRecord]:
    return synthetic_records(3000, N_F, N_G, seed=7)


@pytest.fixture(scope="module")
def frames(records):
    return bench_frames(records)


@pytest.fixture(scope="module")
def log(tmp_path_factory, records, frames) -> Path:
    p = tmp_path_factory.mktemp("logs") / "synthetic.mcap"
    write_log(p, records, frames=frames, n_f=N_F, n_g=N_G, chunk_bytes=64 * 1024,
              events=[dict(kind="SENSOR_TIMEOUT", message="no SENSOR for 20 ms", code=2, cycle=2950,
                           timestamp_ns=records[2950].timing.scheduled_ns)])
    return p


# ------------------------------------------------------------------------------ schema


def test_fixed_layout_is_plain_protobuf(records):
    """The hand-packed Cycle decodes with the protobuf runtime to the same values, and the
    runtime's own encoding of those values decodes back through the fixed-layout dtype."""
    layout = schema.cycle_layout(N_F, N_G)
    cls = schema.message_classes(schema.descriptor_set_bytes(N_F, N_G))[schema.CYCLE_MESSAGE]
    for r in records[:200]:
        data = layout.encode(r)
        assert len(data) == layout.size
        m = cls.FromString(data)
        for name, want in expected_fields(r).items():
            assert same(getattr(m, name), want), name
        row = np.frombuffer(data, dtype=layout.dtype)[0]
        assert same(float(row["u_n"]), r.diag.u_n)


def test_schema_doc_matches_descriptor():
    """logs/SCHEMA.md shows the generated .proto (for 5 + 5 theta), so the doc cannot drift."""
    doc = (ROOT / "logs" / "SCHEMA.md").read_text()
    assert schema.proto_text(5, 5) in doc
    assert f"schema_version` = {schema.SCHEMA_VERSION}" in doc


# ------------------------------------------------------------------------------ round trips


def test_round_trip_fast_reader(log, records):
    cols = read_cycles(log)
    assert len(cols["cycle"]) == len(records)
    assert cols["theta_f"].shape == (len(records), N_F) and cols["theta_g"].shape == (len(records), N_G)
    for i, r in enumerate(records):
        for name, want in expected_fields(r).items():
            if name.startswith("theta_f_"):
                got = cols["theta_f"][i, int(name.rsplit("_", 1)[1])]
            elif name.startswith("theta_g_"):
                got = cols["theta_g"][i, int(name.rsplit("_", 1)[1])]
            else:
                got = cols[name][i]
            got = got.item() if hasattr(got, "item") else got
            assert same(got, want), (i, name, got, want)


def test_round_trip_python_mcap_reader(log, records):
    """The reference reader (python `mcap`, with indexes) and the protobuf runtime agree field by field."""
    from mcap.reader import make_reader

    with open(log, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes, "indexes must be on"
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        assert counts == {"/hil/cycle": len(records), "/hil/can": len(bench_frames(records)), "/hil/event": 1}
        classes: dict[int, object] = {}
        got = []
        last_lt: dict[str, int] = {}
        for sch, ch, msg in reader.iter_messages(log_time_order=False):
            assert sch.encoding == "protobuf" and ch.message_encoding == "protobuf"
            assert msg.log_time >= last_lt.get(ch.topic, 0), "log_time must be monotonic per channel"
            last_lt[ch.topic] = msg.log_time
            if ch.topic == "/hil/cycle":
                cls = classes.setdefault(sch.id, schema.message_classes(sch.data)[sch.name])
                got.append(cls.FromString(msg.data))  # type: ignore[attr-defined]
        names = {a.name for a in reader.iter_attachments()}
        assert names == {"config.json", "model.json", "bench.dbc"}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert meta["hil.log"]["schema_version"] == str(schema.SCHEMA_VERSION)
    assert meta["hil.log_end"]["dropped_cycles"] == "0"
    assert len(got) == len(records)
    for m, r in zip(got, records):
        for name, want in expected_fields(r).items():
            assert same(getattr(m, name), want), (r.cycle, name)


def test_round_trip_rerun_mcap_reader(log, records):
    """Independent reader no. 2: Rerun's Rust MCAP + protobuf decoder (what `rerun mcap convert` uses)."""
    from rerun.chunk import McapReader

    rows = []
    for ch in McapReader(str(log), decoders=["protobuf"]).stream():
        if ch.entity_path != "/hil/cycle" or ch.num_rows == 0:
            continue
        rb = ch.to_record_batch()
        if "hil.logs.v1.Cycle:message" not in rb.schema.names:
            continue
        for v in rb.column("hil.logs.v1.Cycle:message").to_pylist():
            rows.extend(v)
    rows.sort(key=lambda m: m["cycle"])
    assert len(rows) == len(records)
    for m, r in zip(rows, records):
        for name, want in expected_fields(r).items():
            # Rerun's decoder turns -0.0 into 0.0 (the file holds -0.0: see the other readers)
            assert same_value(m[name], want), (r.cycle, name)


def test_run_info(log):
    info = read_run_info(log)
    assert info.controller_kind == "afwnc" and info.schema_version == schema.SCHEMA_VERSION
    assert info.config_doc["name"] == "part-a" and info.model_doc["format"] == "hil-fwn-model"
    assert "BO_ 256 SENSOR" in info.dbc_text
    assert info.case_index == 0 and info.x0 == [0.1, 0.0] and info.finalised
    assert info.hil_version and info.git_revision
    assert info["config_doc"] is info.config_doc and "model_doc" in info     # also a Mapping


def test_frames_redecode_with_embedded_dbc(log, frames):
    """Every frame, sent and received, is there with id, data, direction and timestamp, and decodes
    with the DBC embedded in the log to the values the codec encoded."""
    import cantools

    got = read_frames(log)
    assert len(got["timestamp_ns"]) == len(frames)
    assert got["timestamp_ns"].tolist() == [f[0] for f in frames]
    assert got["arbitration_id"].tolist() == [f[1] for f in frames]
    assert [bytes(row[:n]) for row, n in zip(got["data"], got["dlc"])] == [f[2] for f in frames]
    assert [schema.DIRECTION_NAMES[d] for d in got["direction"].tolist()] == [f[3] for f in frames]
    db = cantools.database.load_string(read_run_info(log).dbc_text, database_format="dbc")
    from hil.protocol import decode
    for f in frames[:400]:
        ours = decode(f[1], f[2])
        theirs = db.decode_message(f[1], f[2], decode_choices=False)
        for k, v in theirs.items():
            if hasattr(ours, k):
                assert getattr(ours, k) == pytest.approx(v, abs=1e-6), k


def test_events(log):
    ev = read_events(log)
    assert len(ev) == 1 and ev[0].kind == "SENSOR_TIMEOUT" and ev[0].cycle == 2950 and ev[0].code == 2


@pytest.mark.slow
def test_read_cycles_of_a_20_s_run(tmp_path):
    """20 000 cycles read back exactly, within the size goal, in small chunks (its speed is
    measured in bench/bench_logs.py, not asserted here)."""
    from hil.config import load_scenario, make_controller
    from hil.lockstep import run_case
    from controller.model_file import load_model, model_to_dict
    from logs.recorder import Recorder

    sc = load_scenario("part-a", ["duration_s=20"])
    p = tmp_path / "a.mcap"
    with Recorder(p, config_doc=sc.raw, model_doc=model_to_dict(load_model(None)), controller_kind="afwnc",
                  n_theta_f=5, n_theta_g=5, on_full="block") as rec:
        run = run_case(sc, sc.cases[0], make_controller(sc), sink=rec.cycle)
    cols = read_cycles(p)
    assert len(cols["cycle"]) == 20000
    assert np.array_equal(cols["u_n"], [d.u_n for d in run.diagnostics])
    assert np.array_equal(cols["x1_rad"], run.x[:, 0])
    per_cycle = p.stat().st_size / 20000
    assert per_cycle <= 150, per_cycle          # the goal, with zstd
    from logs.reader import LogFile
    with LogFile(p) as lf:
        assert len(lf.chunks) >= 10             # small chunks: a killed run loses little


# ------------------------------------------------------------------------------ recorder


def test_recorder_never_blocks_and_counts_drops(tmp_path, monkeypatch, records):
    """A stalled writer (a chunk flush, a slow disk) must not stall the control thread: cycle()
    stays a queue put; a full queue drops and counts; the drop count lands in the file."""
    from logs import recorder as recmod

    from controller.model_file import load_model, model_to_dict
    from logs.mcapwriter import McapWriter as Writer

    import threading

    real_add = Writer.add_message
    release = threading.Event()

    def stalled_add(self, *a, **k):
        release.wait()                       # the writer is stuck until the control side is done
        return real_add(self, *a, **k)

    monkeypatch.setattr(Writer, "add_message", stalled_add)
    p = tmp_path / "slow.mcap"
    rec = recmod.Recorder(p, config_doc={"name": "t"}, model_doc=model_to_dict(load_model(None)),
                          controller_kind="afwnc", n_theta_f=N_F, n_theta_g=N_G, queue_size=100)
    control = threading.Thread(target=lambda: [rec.cycle(r) for r in records[:1000]])
    control.start()
    control.join(60)                         # a deadlock detector, not a timing bound
    stuck = control.is_alive()
    release.set()
    control.join()
    assert not stuck, "Recorder.cycle() blocked while the writer was stalled"
    st = rec.close()
    # the queue holds 100: with the writer stuck, at least 1000 - 100 - 1 (in the writer's hands) dropped
    assert st.dropped_cycles >= 899 and st.cycles_written + st.dropped_cycles == 1000
    info = read_run_info(p)
    assert info.end is not None and int(info.end["dropped_cycles"]) == st.dropped_cycles
    cols = read_cycles(p)
    assert len(cols["cycle"]) == st.cycles_written
    rec.close()                            # idempotent
    rec.cycle(records[0])                  # after close: counted, never raises


def test_log_time_monotonic_per_channel(tmp_path, records):
    """Frame stamps that go back (two clocks, reordering) are clamped in log_time; the payload keeps them."""
    from mcap.reader import make_reader

    fr = [(2_000, 0x100, bytes(8), "rx"), (1_000, 0x101, bytes(8), "tx"), (3_000, 0x100, bytes(8), "rx")]
    p = tmp_path / "m.mcap"
    write_log(p, records[:10], frames=fr, n_f=N_F, n_g=N_G, monotonic_to_epoch_ns=0)
    with open(p, "rb") as f:
        lts = [m.log_time for _, ch, m in make_reader(f).iter_messages(log_time_order=False) if ch.topic == "/hil/can"]
    assert lts == sorted(lts) and lts[0] == 2_000
    assert read_frames(p)["timestamp_ns"].tolist() == [2_000, 1_000, 3_000]


def test_growing_theta_is_padded(tmp_path, records):
    """A controller whose parameter vector is shorter than declared (AFNC before growing) logs NaN."""
    from controller.protocol import Diagnostics
    short = [CycleRecord(r.cycle, r.timing, Diagnostics(*r.diag[:11], r.diag.theta_f[:2], r.diag.theta_g), r.truth)
             for r in records[:50]]
    p = tmp_path / "g.mcap"
    write_log(p, short, n_f=N_F, n_g=N_G)
    tf = read_cycles(p)["theta_f"]
    assert np.all(np.isnan(tf[:, 2:])) and np.array_equal(tf[:, :2], [r.diag.theta_f[:2] for r in short])


# ------------------------------------------------------------------------------ CLI: info, export


def test_log_info(log, capsys):
    assert hil_main(["log", "info", str(log)]) == 0
    out = capsys.readouterr().out
    for s in ("/hil/cycle", "3000", "/hil/can", "SENSOR", "COMMAND", "lateness", "compute", "overruns",
              "SENSOR_TIMEOUT", "finalised", "B/cycle", "dropped 0 cycles"):
        assert s in out, s
    assert hil_main(["log", "info", "--json", str(log)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["cycles"]["count"] == 3000 and d["timing"]["present"]
    assert d["faults"]["can_status_faults"][0]["fault"] == "SENSOR_TIMEOUT"
    assert d["faults"]["overruns"] == int(sum(r.timing.overrun for r in synthetic_records(3000, N_F, N_G, seed=7)))


@pytest.mark.parametrize("fmt", ["blf", "asc", "csv"])
def test_export_through_python_can(log, frames, tmp_path, fmt, capsys):
    import can

    out = tmp_path / f"x.{fmt}"
    assert hil_main(["log", "export", str(log), "--format", fmt, "-o", str(out)]) == 0
    assert f"wrote {len(frames)} frames" in capsys.readouterr().out
    reader = {"blf": can.BLFReader, "asc": can.ASCReader, "csv": can.CSVReader}[fmt](str(out))
    msgs = list(reader)
    assert len(msgs) == len(frames)
    assert [m.arbitration_id for m in msgs] == [f[1] for f in frames]
    assert [bytes(m.data) for m in msgs] == [f[2] for f in frames]
    if fmt != "csv":                                   # python-can's CSV has no direction column
        assert [m.is_rx for m in msgs] == [f[3] == "rx" for f in frames]
    lt = read_frames(log)["log_time_ns"] / 1e9
    ts = np.array([m.timestamp for m in msgs])
    if fmt == "asc":                                   # ASC stores times relative to its start
        ts, lt = ts - ts[0], lt - lt[0]
    assert np.allclose(ts, lt, rtol=0, atol=2e-6)


def test_export_of_a_sim_log_says_no_frames(tmp_path, capsys):
    p = tmp_path / "sim.mcap"
    write_log(p, synthetic_records(20, timing=False))
    assert hil_main(["log", "export", str(p), "--format", "blf"]) == 2
    assert "no CAN frames" in capsys.readouterr().err


# ------------------------------------------------------------------------------ hil sim --log


def test_sim_logs_by_default_one_file_per_case(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hil", "sim", "part-a", "--set", "duration_s=0.2"],
                       cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    files = sorted((tmp_path / "runs").glob("*.mcap"))
    assert [f.name[-14:] for f in files] == ["part-a-00.mcap", "part-a-01.mcap"]
    assert all(f"log runs/{f.name}" in r.stdout for f in files)
    for i, f in enumerate(files):
        info = read_run_info(f)
        assert info.case_index == i and info.source == "sim"
        assert info.x0 == list(info.config_doc["cases"][i]["x0"])
        assert len(read_cycles(f)["cycle"]) == 200


def test_sim_log_names_and_no_log(tmp_path, capsys):
    assert hil_main(["sim", "part-a", "--set", "duration_s=0.05", "--log", str(tmp_path / "run.mcap")]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run-00.mcap", "run-01.mcap"]
    assert hil_main(["sim", "part-a", "--set", "duration_s=0.05", "--log", str(tmp_path / "c{case}.mcap")]) == 0
    assert {"c00.mcap", "c01.mcap"} <= {p.name for p in tmp_path.iterdir()}
    one = 'cases=[{name="one", x0=[0.3, 0.0]}]'
    assert hil_main(["sim", "part-a", "--set", "duration_s=0.05", "--set", one, "--log", str(tmp_path / "o.mcap")]) == 0
    assert (tmp_path / "o.mcap").exists()
    capsys.readouterr()
    before = set(Path.cwd().glob("runs/*"))
    assert hil_main(["sim", "part-a", "--set", "duration_s=0.05", "--no-log", "--json"]) == 0
    json.loads(capsys.readouterr().out)         # output format unchanged
    assert set(Path.cwd().glob("runs/*")) == before


def test_sim_rerun_live_to_file(tmp_path, capsys):
    """--rerun FILE.rrd: the live sink's stream, decimated, readable with RrdReader."""
    from rerun.chunk import RrdReader

    out = tmp_path / "live.rrd"
    one = 'cases=[{name="one", x0=[0.3, 0.0]}]'
    assert hil_main(["sim", "part-a", "--set", "duration_s=0.5", "--set", one, "--no-log", "--rerun", str(out),
                     "--rerun-every", "5"]) == 0
    ents: dict[str, int] = {}
    for ch in RrdReader(str(out)).stream():
        if "cycle" in ch.timeline_names:
            ents[ch.entity_path] = ents.get(ch.entity_path, 0) + ch.num_rows
    assert ents["/angle"] == 100 and ents["/theta/f"] == 100 and ents["/force"] == 100


# ------------------------------------------------------------------------------ kill / stop


def _start_long_sim(path: Path) -> subprocess.Popen:
    # SIGINT at its default in the child: a suite started in the background by a
    # non-interactive shell inherits SIGINT ignored, and Python keeps an ignored SIGINT ignored
    # (the run then went on to its end and exited 0)
    return subprocess.Popen([sys.executable, "-m", "hil", "sim", "part-a", "--set", "duration_s=600",
                             "--set", 'cases=[{name="long", x0=[0.5, 0.0]}]', "--log", str(path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _wait_for_chunks(path: Path, proc: subprocess.Popen, n_bytes: int = 600_000, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and path.stat().st_size > n_bytes:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("the run wrote no chunks in time")


@pytest.mark.slow
def test_sigkill_leaves_a_log_readable_to_its_last_chunk(tmp_path, capsys):
    p = tmp_path / "killed.mcap"
    proc = _start_long_sim(p)
    _wait_for_chunks(p, proc)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # strict by default: a clear error, exit 2, with the way out
    assert hil_main(["log", "info", str(p)]) == 2
    err = capsys.readouterr().err
    assert "not finalised" in err and "--recover" in err and "Traceback" not in err
    with pytest.raises(LogError, match="not finalised"):
        read_cycles(p)
    # --recover: everything up to the last complete chunk
    assert hil_main(["log", "info", "--recover", str(p)]) == 0
    out = capsys.readouterr().out
    assert "NOT FINALISED" in out
    cols = read_cycles(p, recover=True)
    n = len(cols["cycle"])
    assert n >= 2000 and np.array_equal(cols["cycle"], np.arange(n))
    assert hil_main(["replay", "--recover", str(p)]) == 0
    assert f"bit-identical: {n} of {n} cycles" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_sigint_finalise_the_log(tmp_path, capsys, sig):
    p = tmp_path / "stopped.mcap"
    proc = _start_long_sim(p)
    _wait_for_chunks(p, proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    info = read_run_info(p)                   # strict read: finalised
    assert info.finalised and info.end is not None and info.end["reason"] == "interrupted"
    n = len(read_cycles(p)["cycle"])
    assert int(info.end["cycles"]) == n and n > 2000
    assert hil_main(["replay", str(p)]) == 0


# ------------------------------------------------------------------------------ bad input


@pytest.fixture
def small_log(tmp_path):
    p = tmp_path / "small.mcap"
    write_log(p, synthetic_records(500, timing=False), chunk_bytes=16 * 1024)
    return p


def _commands(p: Path, tmp_path: Path) -> list[list[str]]:
    return [["log", "info", str(p)], ["replay", str(p)], ["review", str(p), "--save", str(tmp_path / "o.rrd")],
            ["log", "export", str(p), "--format", "csv", "-o", str(tmp_path / "o.csv")]]


@pytest.mark.parametrize("case,message", [
    ("cut_half", "not finalised"),
    ("cut_header", "nothing is recoverable"),
    ("not_mcap", "not an MCAP file"),
    ("empty", "not an MCAP file (the file is empty)"),
    ("missing", "no such file"),
    ("newer", "newer than this hil"),
    ("foreign", "not a hil log"),
])
def test_bad_input_exits_2_with_a_clear_message(small_log, tmp_path, capsys, case, message):
    p = tmp_path / f"{case}.mcap"
    data = small_log.read_bytes()
    if case == "cut_half":
        p.write_bytes(data[: len(data) // 2])
    elif case == "cut_header":
        p.write_bytes(data[:40])
    elif case == "not_mcap":
        p.write_text("name = 'part-a'\nthis is a TOML file, not a log\n")
    elif case == "empty":
        p.write_bytes(b"")
    elif case == "newer":
        from logs import schema as sch
        orig = sch.SCHEMA_VERSION
        try:
            sch.SCHEMA_VERSION = orig + 1
            write_log(p, synthetic_records(20, timing=False))
        finally:
            sch.SCHEMA_VERSION = orig
    elif case == "foreign":
        from mcap.writer import Writer
        with open(p, "wb") as f:
            w = Writer(f)
            w.start()
            ch = w.register_channel("/x", "json", w.register_schema("x", "jsonschema", b"{}"))
            w.add_message(ch, 1, b"{}", 1)
            w.finish()
    for cmd in _commands(p, tmp_path):
        assert hil_main(cmd) == 2, cmd
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (cmd, err)
    with pytest.raises(LogError, match=message.split(" (")[0]):
        read_cycles(p)


def test_truncated_half_is_recoverable_with_recover(small_log, tmp_path):
    p = tmp_path / "half.mcap"
    data = small_log.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    cols = read_cycles(p, recover=True)
    assert 0 < len(cols["cycle"]) < 500 and np.array_equal(cols["cycle"], np.arange(len(cols["cycle"])))


def test_writer_failure_never_reaches_the_control_thread(tmp_path, monkeypatch, records):
    """A write error (disk full) on the writer thread: cycle() keeps returning, later items are
    counted as drops, close() finalises what it can and raises LogError."""
    from controller.model_file import load_model, model_to_dict
    from logs.mcapwriter import McapWriter
    from logs.recorder import Recorder

    real_add = McapWriter.add_message
    calls = {"n": 0}

    def failing_add(self, *a, **k):
        calls["n"] += 1
        if calls["n"] > 100:
            raise OSError(28, "No space left on device")
        return real_add(self, *a, **k)

    monkeypatch.setattr(McapWriter, "add_message", failing_add)
    p = tmp_path / "full.mcap"
    rec = Recorder(p, config_doc={"name": "t"}, model_doc=model_to_dict(load_model(None)), controller_kind="afwnc",
                   n_theta_f=N_F, n_theta_g=N_G, on_full="block")
    for r in records[:500]:
        rec.cycle(r)
    with pytest.raises(LogError, match="logging stopped after 100 cycles"):
        rec.close()
    st = rec.stats()
    assert st.cycles_written == 100 and st.dropped_cycles == 400 and "No space" in (st.error or "")
    assert len(read_cycles(p)["cycle"]) == 100
    assert read_run_info(p).end["writer_error"]


def test_the_mcap_writer_reuses_its_chunk_buffer_and_the_python_reader_reads_every_message(tmp_path):
    """The chunk buffer is allocated once (a chunk touches no new memory) and grows only for a
    message beyond it; chunks compressed a slice at a time (a callback between slices) are valid
    zstd frames whose CRC and indexes the ``mcap`` library checks; every message comes back as sent."""
    import zstandard
    from mcap.reader import make_reader

    from logs.mcapwriter import _SLICE, McapWriter

    rng = np.random.default_rng(3)
    calls = []
    p = tmp_path / "w.mcap"
    sent = []
    with open(p, "wb") as f:
        w = McapWriter(f, library="test", chunk_capacity=4 * _SLICE)
        sid = w.register_schema("raw", "", b"")
        ch = [w.register_channel(f"/t{k}", "application/octet-stream", sid) for k in range(2)]
        buf = w._buf
        t = 0
        for chunk in range(6):
            while w.chunk_bytes < 3 * _SLICE + 100:           # several slices, under the capacity
                t += 1
                data = rng.integers(0, 16, int(rng.integers(1, 400)), dtype=np.uint8).tobytes()
                w.add_message(ch[t % 2], t, data, t)
                sent.append((ch[t % 2], t, data))
            w.flush_chunk(lambda: calls.append(1))
            assert w._buf is buf, "a new chunk buffer was allocated"
        big = bytes(range(256)) * (5 * _SLICE // 256)            # beyond the capacity: the buffer grows
        t += 1
        w.add_message(ch[0], t, big, t)
        sent.append((ch[0], t, big))
        assert len(w._buf) >= 5 * _SLICE + 31
        w.finish()
    assert len(calls) >= 6 * 3                                     # each chunk: one call per slice
    with open(p, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        got = [(c.id, m.log_time, m.data) for _, c, m in reader.iter_messages(log_time_order=False)]
        summary = reader.get_summary()
    assert got == sent
    assert len(summary.chunk_indexes) == 7 and summary.statistics.message_count == len(sent)
    with open(p, "rb") as f:                                      # each chunk is one zstd frame with its size
        data = f.read()
    for ci in summary.chunk_indexes:
        comp = data[ci.chunk_start_offset + ci.chunk_length - ci.compressed_size:
                    ci.chunk_start_offset + ci.chunk_length]
        assert zstandard.frame_content_size(comp) == ci.uncompressed_size


def _paced_recorder(tmp_path: Path, record: CycleRecord, period_ns: int) -> tuple[Any, Any]:
    """A real-time Recorder of period_ns, and at(t): the record as a cycle scheduled at t."""
    from controller.model_file import load_model, model_to_dict
    from hil.cycle import CycleTiming
    from logs.recorder import Recorder

    rec = Recorder(tmp_path / "rt.mcap", config_doc={"name": "t"}, model_doc=model_to_dict(load_model(None)),
                   controller_kind="afwnc", n_theta_f=N_F, n_theta_g=N_G, period_s=period_ns / 1e9)

    def at(scheduled_ns: int) -> CycleRecord:
        return record._replace(timing=CycleTiming(scheduled_ns, scheduled_ns, scheduled_ns, scheduled_ns, 0, False))
    return rec, at


def test_the_writer_waits_out_the_loops_busy_part_between_slices_of_a_chunk(tmp_path, records):
    """Between two slices of a chunk's compression the writer, in the real-time loop's busy part,
    waits until the loop records its next cycle (a thread that wakes then takes the GIL from the
    loop); in the idle window or with the loop far behind it goes on. A 10 s period keeps the
    clock reads far from the edges."""
    import threading

    period = 10_000_000_000
    rec, at = _paced_recorder(tmp_path, records[0], period)

    def pause_in_thread() -> threading.Thread:
        th = threading.Thread(target=rec._pause, kwargs={"park": True})
        th.start()
        return th

    try:
        now = time.monotonic_ns()
        rec.cycle(at(now))                           # in the window: no wait
        th = pause_in_thread()
        th.join(30)
        assert not th.is_alive()
        rec.cycle(at(now - 5 * period))              # far behind: no wait either
        th = pause_in_thread()
        th.join(30)
        assert not th.is_alive()
        rec.cycle(at(now - period + 100_000))        # the next slot is 100 us away: the busy part
        th = pause_in_thread()
        deadline = time.monotonic() + 30
        while not (rec._mid_chunk and rec._parked) and time.monotonic() < deadline:
            time.sleep(0.001)
        assert rec._mid_chunk and rec._parked and th.is_alive(), "the writer went on in the busy part"
        rec.cycle(at(time.monotonic_ns()))           # the loop's next cycle wakes it
        th.join(30)
        assert not th.is_alive() and not rec._mid_chunk
    finally:
        rec.close()


def test_a_writer_parked_with_items_left_is_woken_by_the_next_cycle(tmp_path, records):
    """The writer parks when the loop's busy part starts; with items still queued (fewer than a
    wake's worth) the next recorded cycle wakes it, so every idle window is used (before, it waited
    for 32 items: with short windows it used one in several and fell behind). A 10 s period keeps
    the clock reads far from the edges."""
    from logs.recorder import _WAKE_ITEMS

    period = 10_000_000_000
    rec, at = _paced_recorder(tmp_path, records[0], period)
    try:
        rec.cycle(at(time.monotonic_ns() - period + 100_000))    # the busy part: the writer parks
        deadline = time.monotonic() + 30
        while not (rec._parked and rec._backlog) and time.monotonic() < deadline:
            time.sleep(0.001)
        assert rec._parked and rec._backlog and len(rec._q) == 1 < _WAKE_ITEMS
        rec.cycle(at(time.monotonic_ns()))                        # the next cycle: an idle window
        assert not rec._parked, "a writer with items left was not woken"
        while rec.stats().cycles_written < 2 and time.monotonic() < deadline:
            time.sleep(0.001)
        assert rec.stats().cycles_written == 2
    finally:
        rec.close()


def test_writer_keeps_out_of_the_real_time_loops_busy_part(tmp_path, records):
    """In real time the writer thread works from a recorded cycle until shortly before the next
    slot, not while the loop runs its cycle (it would hold the GIL the loop needs on its wake);
    a loop that records no cycle for two periods (holding, far behind) no longer keeps it
    out, and closing drains everything. A 1 s period keeps the clock reads far from the edges."""
    rec, at = _paced_recorder(tmp_path, records[0], 1_000_000_000)
    try:
        assert rec._may_write()                       # nothing recorded yet: not paced
        now = time.monotonic_ns()
        rec.cycle(at(now))                            # a cycle just ran: idle until ~now + 1 s
        assert rec._may_write()
        rec.cycle(at(now - 1_000_000_000 + 100_000))  # the next slot is 100 us away
        assert not rec._may_write()
        rec.cycle(at(now - 5_000_000_000))            # nothing recorded for 4 s: not paced now
        assert rec._may_write()
        rec.cycle(at(now - 1_000_000_000 + 100_000))
    finally:
        st = rec.close()                              # closing writes what waits, window or not
    assert st.cycles_written == 4 and st.dropped_cycles == 0
