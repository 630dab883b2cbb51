"""Independent reader: the TypeScript @mcap/core (the MCAP library Foxglove uses) with protobufjs.

tests/mcap_ts holds package.json + package-lock.json; node_modules is installed here with
`npm ci` when missing.  Skipped (with the reason) only when node / npm are not installed.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from logs.reader import read_cycles
from logs.testing import bench_frames, synthetic_records, write_log

pytestmark = pytest.mark.slow   # the TypeScript MCAP reader under node

TS = Path(__file__).resolve().parent / "mcap_ts"
N_F, N_G = 5, 4


@pytest.fixture(scope="module")
def node() -> str:
    exe, npm = shutil.which("node"), shutil.which("npm")
    if not exe or not npm:
        pytest.skip("node and npm are not installed: the TypeScript @mcap/core reader cannot run")
    if not (TS / "node_modules" / "@mcap" / "core").is_dir():
        r = subprocess.run([npm, "ci", "--no-audit", "--no-fund"], cwd=TS, capture_output=True, text=True,
                           timeout=600)
        assert r.returncode == 0, f"npm ci failed:\n{r.stdout}\n{r.stderr}"
    return exe


def ts_read(node: str, mode: str, path: Path) -> dict:
    r = subprocess.run([node, str(TS / "read.mjs"), mode, str(path)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def num(v: object) -> float:
    return float(v)  # "NaN", "-0.0", "Infinity" arrive as strings


def bits(x: float) -> int:
    return int(np.array(x, dtype=np.float64).view(np.uint64))


def check_cycles(msgs: list[dict], records) -> None:
    assert len(msgs) == len(records)
    for m, r in zip(msgs, records):
        d, tm = r.diag, r.timing
        x1, x2 = (math.nan, math.nan) if r.truth is None else r.truth
        ints = {"cycle": r.cycle, "scheduled_ns": tm.scheduled_ns, "woke_ns": tm.woke_ns,
                "sensor_rx_ns": tm.sensor_rx_ns, "command_tx_ns": tm.command_tx_ns, "compute_ns": tm.compute_ns,
                "status": d.status}
        for k, v in ints.items():
            assert int(m[k]) == v, (r.cycle, k)
        assert m["overrun"] is tm.overrun
        floats = {"t_s": d.t_s, "y_rad": d.y_rad, "yd_rad": d.yd[0], "yd_dot": d.yd[1], "yd_ddot": d.yd[2],
                  "x_hat1_rad": d.x_hat[0], "x_hat2_rad_s": d.x_hat[1], "x1_rad": x1, "x2_rad_s": x2,
                  "f_hat": d.f_hat, "g_hat": d.g_hat, "u_c_n": d.u_c_n, "u_a": d.u_a, "u_n": d.u_n, "s": d.s,
                  "obs_err_rad": d.y_rad - d.x_hat[0]}
        floats.update({f"theta_f_{i}": v for i, v in enumerate(d.theta_f)})
        floats.update({f"theta_g_{i}": v for i, v in enumerate(d.theta_g)})
        for k, v in floats.items():
            assert bits(num(m[k])) == bits(v), (r.cycle, k, m[k], v)


def test_typescript_indexed_reader_round_trip(node, tmp_path):
    records = synthetic_records(1500, N_F, N_G, seed=3)
    frames = bench_frames(records)
    p = tmp_path / "ts.mcap"
    write_log(p, records, frames=frames, n_f=N_F, n_g=N_G, chunk_bytes=32 * 1024,
              events=[dict(kind="SENSOR_TIMEOUT", message="x", code=2, cycle=10)])
    d = ts_read(node, "indexed", p)
    assert d["chunkIndexes"] > 5
    assert d["statistics"]["messageCount"] == str(len(records) + len(frames) + 1)
    assert {c["topic"] for c in d["channels"].values()} == {"/hil/cycle", "/hil/can", "/hil/event"}
    assert {s["name"] for s in d["schemas"].values()} == {"hil.logs.v1.Cycle", "hil.logs.v1.CanFrame",
                                                          "hil.logs.v1.Event"}
    assert set(d["attachments"]) == {"config.json", "model.json", "bench.dbc"}
    assert json.loads(d["attachments"]["config.json"]["text"])["name"] == "part-a"
    assert d["metadata"]["hil.log"]["controller_kind"] == "afwnc"
    check_cycles(d["messages"]["/hil/cycle"], records)
    can = d["messages"]["/hil/can"]
    assert [int(f["timestamp_ns"]) for f in can] == [f[0] for f in frames]
    assert [f["arbitration_id"] for f in can] == [f[1] for f in frames]
    assert [bytes(f["data"]) for f in can] == [f[2] for f in frames]
    assert [f["direction"] for f in can] == [f[3].upper() for f in frames]
    assert d["messages"]["/hil/event"][0]["kind"] == "SENSOR_TIMEOUT"
    for topic, lts in d["logTimes"].items():
        v = [int(x) for x in lts]
        assert v == sorted(v), topic


def test_typescript_stream_reader_on_an_unfinalised_log(node, tmp_path):
    """A snapshot of a log taken while it is being written (what SIGKILL leaves): Foxglove's
    stream reader reads it up to the last complete record, and sees what our --recover sees."""
    from controller.model_file import load_model, model_to_dict
    from hil.config import load_scenario
    from logs.recorder import Recorder

    records = synthetic_records(4000, N_F, N_G, seed=5, timing=False)
    p = tmp_path / "live.mcap"
    snap = tmp_path / "snapshot.mcap"
    with Recorder(p, config_doc=load_scenario("part-a").raw, model_doc=model_to_dict(load_model(None)),
                  controller_kind="afwnc", n_theta_f=N_F, n_theta_g=N_G, chunk_bytes=64 * 1024,
                  on_full="block") as rec:
        for r in records[:3000]:
            rec.cycle(r)
        deadline = time.monotonic() + 10
        while rec.stats().cycles_written < 3000 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.05)
        snap.write_bytes(p.read_bytes())
        for r in records[3000:]:
            rec.cycle(r)
    ours = read_cycles(snap, recover=True)
    n = len(ours["cycle"])
    assert 1000 < n <= 3000
    d = ts_read(node, "stream", snap)
    assert not d["done"]
    msgs = d["messages"]["/hil/cycle"]
    assert len(msgs) == n
    check_cycles(msgs, records[:n])
