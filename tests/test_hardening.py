"""Issue 16: diverged runs, damaged logs, full disks, bad paths and extreme input, each as its
reproduce command says; and no input file makes any `hil` command print a traceback.

Commands run in-process through ``hil.cli.main`` (an exception escaping it is what prints a
traceback), except where a separate process is the point (SIGKILL)."""

from __future__ import annotations

import json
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
from hil.cycle import CycleRecord, CycleTiming
from hil.errors import LogError
from hil.metrics import RunStatus, run_status
from hil.protocol.codec import FORCE_RANGE_N
from logs.reader import LogFile, read_cycles

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MODEL = ROOT / "controller" / "models" / "default.json"


def run_hil(capsys: Any, *argv: str) -> tuple[int, str, str]:
    rc = hil_main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory: Any) -> Path:
    """A real 10 s `hil sim` log of one case: 7 chunks of cycles."""
    d = tmp_path_factory.mktemp("simlog")
    p = d / "run.mcap"
    assert hil_main(["sim", "part-a", "--set", "duration_s=10", "--set", 'cases=[{name="a", x0=[0.5, 0.0]}]',
                     "--log", str(p)]) == 0
    return p


def model_doc(**change: Any) -> dict[str, Any]:
    doc = json.loads(DEFAULT_MODEL.read_text())
    doc.update(change)
    return doc


# ------------------------------------------------------------------------------ item 4: status


def test_run_status_names_each_kind_of_trouble() -> None:
    t = np.arange(1000) * 1e-3
    settling = 0.5 * np.exp(-10 * t)
    u = -50 * settling
    assert run_status(settling, u).status is RunStatus.STABLE
    growing = 0.5 * np.exp(3 * t)
    v = run_status(growing, u)
    assert v.status is RunStatus.DIVERGED and "rad" in v.detail
    nan = settling.copy()
    nan[700] = np.nan
    assert run_status(nan, u).status is RunStatus.NUMERICAL
    flagged = np.zeros(1000, np.int64)
    flagged[3] = 16                                  # Status.NUMERICAL
    assert run_status(settling, u, flagged).status is RunStatus.NUMERICAL
    clamped = u.copy()
    clamped[10] = FORCE_RANGE_N[1] + 1.0
    v = run_status(settling, clamped)
    assert v.status is RunStatus.SATURATED and "sample 10" in v.detail
    assert run_status(settling, clamped, u_range_n=(-1e9, 1e9)).status is RunStatus.STABLE


def test_sim_with_a_too_long_period_is_diverged_and_exits_1(capsys: Any) -> None:
    """hil sim part-a --no-log --set period_s=0.01 used to exit 0 with max|u| = the codec's clamp."""
    rc, out, err = run_hil(capsys, "sim", "part-a", "--no-log", "--set", "period_s=0.01", "--json")
    assert rc == 1
    doc = json.loads(out)
    assert doc["ok"] is False and [c["status"] for c in doc["cases"]] == ["diverged", "diverged"]
    assert "DIVERGED" in err
    rc, out, _ = run_hil(capsys, "sim", "part-a", "--no-log", "--set", "period_s=0.01", "--set", "duration_s=2")
    assert rc == 1 and "diverged" in out.splitlines()[-1]


def test_sim_with_a_model_whose_g_is_zero_is_not_a_success(capsys: Any, tmp_path: Path) -> None:
    doc = model_doc()
    for r in doc["networks"]["g"]["rules"]:
        for w in r["wavelets"]:
            w["weight"] = 0.0
    m = tmp_path / "g0.json"
    m.write_text(json.dumps(doc))
    rc, out, _ = run_hil(capsys, "sim", "part-a", "--no-log", "--model", str(m), "--set", "duration_s=3",
                         "--json")
    assert rc == 1
    from hil.drives import ActuatorConfig
    limit = ActuatorConfig().max_force_n          # ĝ floored: commands beyond the actuator, clamped there
    cases = json.loads(out)["cases"]
    assert all(c["status"] == "saturated" and c["max_abs_u"] == limit for c in cases), cases


def test_sim_of_a_good_run_is_stable(capsys: Any) -> None:
    rc, out, _ = run_hil(capsys, "sim", "part-a", "--no-log", "--set", "duration_s=2", "--json")
    assert rc == 0 and [c["status"] for c in json.loads(out)["cases"]] == ["stable", "stable"]


# ------------------------------------------------------------------------------ item 5: damaged logs


def damaged(src: Path, dst: Path, what: str) -> tuple[Path, LogFile]:
    lf = LogFile(src)
    b = bytearray(src.read_bytes())
    c = lf.chunks[2]
    if what == "chunk":              # one byte inside the compressed records of chunk 2
        b[c.data_pos + c.data_len // 2] ^= 0xFF
    elif what == "index":            # one bit of a message offset in chunk 3's index
        c = lf.chunks[3]
        b[c.data_pos + c.data_len + 9 + 2 + 4 + 8 * 21 + 2] ^= 0x10
    elif what == "length":           # one bit of chunk 2's record length
        b[c.offset + 6] ^= 0x01
    dst.write_bytes(bytes(b))
    return dst, lf


def _cycles_per_chunk(lf: LogFile) -> list[int]:
    ch = lf.channel_id("cycle")
    return [len(c.index[ch]) for c in lf.chunks]


@pytest.mark.parametrize("what", ["chunk", "length"])
def test_recover_skips_a_bad_chunk_and_keeps_the_rest(sim_log: Path, tmp_path: Path, capsys: Any,
                                                      what: str) -> None:
    p, lf = damaged(sim_log, tmp_path / f"{what}.mcap", what)
    per = _cycles_per_chunk(lf)
    for cmd in (["log", "info", str(p)], ["replay", str(p)],
                ["review", str(p), "--save", str(tmp_path / "o.rrd")]):
        rc, _, err = run_hil(capsys, *cmd)
        assert rc == 2 and "--recover" in err and "byte" in err, (cmd, err)
    rc, out, err = run_hil(capsys, "log", "info", str(p), "--recover", "--json")
    assert rc == 0 and "damaged log" in err
    assert len(json.loads(out)["damage"]) == 1 and "byte" in json.loads(out)["damage"][0]
    cols = read_cycles(p, recover=True)
    lost = np.arange(sum(per[:2]), sum(per[:3]))   # exactly chunk 2's cycles are gone
    assert np.array_equal(cols["cycle"], np.setdiff1d(np.arange(sum(per)), lost))
    # replay: identical up to the hole, then names its cause
    rc, _, err = run_hil(capsys, "replay", str(p), "--recover")
    assert rc == 2 and f"replay bit-identically, then the log jumps from cycle {lost[0] - 1}" in err
    assert "damaged" in err and "recorder dropped" not in err


def test_recover_scans_a_chunk_whose_message_index_is_bad(sim_log: Path, tmp_path: Path, capsys: Any) -> None:
    """One bit flipped in a message index crashed log info, review and replay with IndexError."""
    p, lf = damaged(sim_log, tmp_path / "index.mcap", "index")
    for cmd in (["log", "info", str(p)], ["replay", str(p)],
                ["review", str(p), "--save", str(tmp_path / "o.rrd")]):
        rc, _, err = run_hil(capsys, *cmd)
        assert rc == 2 and "message index" in err and "--recover" in err, (cmd, err)
    n = sum(_cycles_per_chunk(lf))
    assert np.array_equal(read_cycles(p, recover=True)["cycle"], np.arange(n))
    rc, out, err = run_hil(capsys, "replay", str(p), "--recover")
    assert rc == 0 and f"bit-identical: {n} of {n} cycles" in out and "linear scan" in err
    rc, out, _ = run_hil(capsys, "review", str(p), "--recover", "--save", str(tmp_path / "o.rrd"))
    assert rc == 0 and f"converted {n} cycles" in out


def test_a_log_cut_between_a_chunk_and_its_index_counts_that_chunk(sim_log: Path, tmp_path: Path,
                                                                   capsys: Any) -> None:
    """A writer stopped by a full disk right after a chunk: the error must not say nothing is
    recoverable when --recover reads that chunk."""
    lf = LogFile(sim_log)
    c = lf.chunks[0]
    p = tmp_path / "cut.mcap"
    p.write_bytes(sim_log.read_bytes()[:c.data_pos + c.data_len])
    n = len(read_cycles(p, recover=True)["cycle"])
    assert n == _cycles_per_chunk(lf)[0]
    rc, _, err = run_hil(capsys, "log", "info", str(p))
    assert rc == 2 and f"{n} cycles in 1 complete chunks are readable with --recover" in err


def test_train_accepts_recover_and_refuses_the_same_log_twice(tmp_path: Path, capsys: Any) -> None:
    log = tmp_path / "ex.mcap"
    assert hil_main(["excite", "--log", str(log), "--set", "duration_s=4", "--cases", "2", "--quiet"]) == 0
    logs = sorted(tmp_path.glob("ex-*.mcap"))
    rc, _, err = run_hil(capsys, "train", str(logs[0]), str(tmp_path / "." / logs[0].name), "-o",
                         str(tmp_path / "m.json"))
    assert rc == 2 and "given twice" in err and not (tmp_path / "m.json").exists()
    # a killed excitation run: train advises --recover, and --recover works
    cut = tmp_path / "cut.mcap"
    data = logs[1].read_bytes()
    cut.write_bytes(data[: len(data) * 3 // 4])
    rc, _, err = run_hil(capsys, "train", str(logs[0]), str(cut), "-o", str(tmp_path / "m.json"), "--no-plot")
    assert rc == 2 and "--recover" in err
    rc, out, err = run_hil(capsys, "train", str(logs[0]), str(cut), "-o", str(tmp_path / "m.json"), "--no-plot",
                           "--recover", "--epochs", "0", "--no-progress")
    assert rc == 0, err
    assert (tmp_path / "m.json").exists()


_CHILD = r"""
import sys
from controller.model_file import load_model, model_to_dict
from hil.config import load_scenario, make_controller
from hil.lockstep import run_case
from logs.recorder import Recorder, theta_widths
sc = load_scenario("part-a", ["duration_s=600", 'cases=[{name="long", x0=[0.5, 0.0]}]'])
ctl = make_controller(sc)
n_f, n_g = theta_widths(ctl, 0.5)
# exactly what hil sim does (on_full="block"), with a line per 500 cycles queued
with Recorder(sys.argv[1], config_doc=sc.raw, model_doc=model_to_dict(load_model(None)), controller_kind="afwnc",
              n_theta_f=n_f, n_theta_g=n_g, source="sim", case_index=0, on_full="block") as rec:
    def sink(r):
        rec.cycle(r)
        if r.cycle % 500 == 0:
            print(r.cycle, flush=True)
    run_case(sc, sc.cases[0], ctl, sink=sink)
"""


@pytest.mark.slow
def test_sigkill_of_a_logged_sim_loses_at_most_the_stated_bound(tmp_path: Path) -> None:
    """SIGKILL of hil sim --log lost the writer's whole backlog (17.5k of 44.2k cycles reached the
    file).  The bound (logs/recorder.py): the open chunk plus the queue (1024 items when blocking)."""
    from logs import recorder, schema

    p = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(p)], stdout=subprocess.PIPE, text=True,
                            cwd=ROOT)
    t0 = time.monotonic()
    queued = -1
    assert proc.stdout is not None
    for line in proc.stdout:
        queued = int(line)
        if time.monotonic() - t0 > 4 and queued >= 10_000:
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert queued >= 10_000, "the child ended early"
    cols = read_cycles(p, recover=True)
    n = len(cols["cycle"])
    assert np.array_equal(cols["cycle"], np.arange(n))
    lf = LogFile(p, recover=True)
    meta = lf.hil_metadata()
    record_bytes = schema.cycle_layout(int(meta["n_theta_f"]), int(meta["n_theta_g"])).size + 31
    chunk_cycles = recorder.DEFAULT_CHUNK_BYTES // record_bytes + 1
    bound = recorder.BLOCK_QUEUE_SIZE + chunk_cycles
    print(f"queued >= {queued + 1}, in the file {n}, lost <= {queued + 1 - n} (bound {bound})")
    assert queued + 1 - n <= bound


# ------------------------------------------------------------------------------ item 6: paths and full disks


@pytest.mark.parametrize("cmd", [
    ["log", "info", "{dir}"],
    ["log", "export", "{log}", "--format", "csv", "-o", "{dir}"],
    ["train", "{log}", "-o", "{dir}"],
    ["review", "{log}", "--save", "{dir}"],
    ["sim", "part-a", "--set", "duration_s=0.1", "--set", 'cases=[{name="a", x0=[0.5, 0.0]}]', "--log", "{dir}"],
    ["replay", "{dir}"],
])
def test_a_directory_given_as_a_file_is_a_clear_error(cmd: list[str], sim_log: Path, tmp_path: Path,
                                                      capsys: Any) -> None:
    d = tmp_path / "adir.mcap"
    d.mkdir()
    rc, _, err = run_hil(capsys, *[a.replace("{dir}", str(d)).replace("{log}", str(sim_log)) for a in cmd])
    assert rc == 2 and str(d) in err and "director" in err, err


def test_compare_out_existing_file_is_refused_before_any_run(tmp_path: Path, capsys: Any,
                                                              monkeypatch: Any) -> None:
    from hil import compare

    def no_runs(*a: Any, **k: Any) -> Any:
        raise AssertionError("compare ran before checking --out")

    monkeypatch.setattr(compare, "run_tasks", no_runs)
    f = tmp_path / "existing"
    f.write_text("keep me")
    rc, _, err = run_hil(capsys, "compare", "--out", str(f), "--duration", "0.1")
    assert rc == 2 and "--out" in err and "not a directory" in err and f.read_text() == "keep me"


def test_a_disk_full_before_the_header_fits_is_a_clear_error(capsys: Any) -> None:
    """/dev/full: every write fails with ENOSPC (the recorder's first flush used to traceback)."""
    rc, _, err = run_hil(capsys, "sim", "part-a", "--set", "duration_s=0.1", "--set",
                         'cases=[{name="a", x0=[0.5, 0.0]}]', "--log", "/dev/full")
    assert rc == 2 and "No space left on device" in err and "nothing was recorded" in err


# ------------------------------------------------------------------------------ item 7: extreme input


@pytest.mark.parametrize("argv,message", [
    (["sim", "{bad_toml}", "--no-log"], "not UTF-8 text: byte 0xff at offset 0"),
    (["sim", "part-a", "--no-log", "--model", "{bad_json}"], "not UTF-8 text: byte 0xff"),
    (["sim", "part-a", "--no-log", "--set", "duration_s=1e12"], "duration_s=1e+12"),
    (["excite", "--log", "{tmp}/e.mcap", "--set", "duration_s=1e12"], "duration_s=1e+12"),
    (["compare", "--out", "{tmp}/c", "--duration", "1e12"], "duration_s=1e+12"),
    (["sim", "part-a", "--no-log", "--model", "{dilation}"], "networks.f.rules[0].dilation must be an integer "
                                                             "in [-30, 30], got 2000"),
    (["replay", "{log}", "--model", "{dilation}"], "dilation must be an integer in [-30, 30], got 2000"),
    (["sim", "part-a", "--no-log", "--model", "{inputs}"], "inputs must be a list of input names, got 5"),
    (["sim", "part-a", "--no-log", "--model", "{provenance}"], "provenance must be an object, got [1, 2]"),
])
def test_extreme_and_malformed_input_exits_2_naming_field_and_value(argv: list[str], message: str, sim_log: Path,
                                                                    tmp_path: Path, capsys: Any) -> None:
    (tmp_path / "x.toml").write_bytes(b"\xff")
    (tmp_path / "x.json").write_bytes(b"\xff\xfe{}")
    files = {"bad_toml": tmp_path / "x.toml", "bad_json": tmp_path / "x.json", "tmp": tmp_path, "log": sim_log}
    for name, change in (("inputs", {"inputs": 5}), ("provenance", {"provenance": [1, 2]})):
        files[name] = tmp_path / f"{name}.json"
        files[name].write_text(json.dumps(model_doc(**change)))
    doc = model_doc()
    doc["networks"]["f"]["rules"][0]["dilation"] = 2000
    files["dilation"] = tmp_path / "dilation.json"
    files["dilation"].write_text(json.dumps(doc))
    rc, _, err = run_hil(capsys, *[a.format(**files) for a in argv])
    assert rc == 2 and message in err, err


# ------------------------------------------------------------------------------ item 8: replay's gaps


def _realtime_like_log(path: Path, n: int, skip_after: set[int], drop: set[int] = frozenset()) -> int:
    """A log as the real-time loop writes it: cycle = slot, t = slot * period; after a cycle that
    overran the next slot is skipped (no step there).  Cycles in drop are not recorded (as a full
    recorder queue drops them) and counted in the end record.  Returns the slots skipped."""
    from controller.model_file import load_model, model_to_dict
    from hil.config import load_scenario, make_controller
    from logs.recorder import Recorder, theta_widths
    from plant_emulator.emulation import Emulation
    from hil.protocol import quantise_angle, quantise_force

    sc = load_scenario("part-a")
    ctl = make_controller(sc)
    n_f, n_g = theta_widths(ctl, 0.5)
    emu = Emulation(sc.plant, sc.sensor, sc.period_s)
    ps = emu.initial((0.5, 0.0))
    state = None
    slot, skipped = 0, 0
    period_ns = 1_000_000
    with Recorder(path, config_doc=sc.raw, model_doc=model_to_dict(load_model(None)), controller_kind="afwnc",
                  n_theta_f=n_f, n_theta_g=n_g, source="control", case_index=0, on_full="block",
                  extra_metadata={"mode": "realtime"}) as rec:
        for k in range(n):
            ps, y = emu.sample(ps)
            y = quantise_angle(y)
            state = ctl.initial_state(y) if state is None else state
            state, u, d = ctl.step(state, y, slot * sc.period_s)
            over = k in skip_after
            due = 10**9 + slot * period_ns
            if k in drop:
                rec.dropped_cycles += 1
            else:
                rec.cycle(CycleRecord(slot, CycleTiming(due, due + 1000, due - 500_000, due + 60_000, 50_000, over),
                                      d, ps.x))
            ps = emu.advance(ps, quantise_force(u))
            slot += 2 if over else 1
            skipped += 1 if over else 0
    return skipped


def test_replay_of_a_realtime_log_steps_over_slots_skipped_by_overruns(tmp_path: Path, capsys: Any) -> None:
    p = tmp_path / "rt.mcap"
    skipped = _realtime_like_log(p, 3000, {100, 1500, 2999 - 7})
    rc, out, err = run_hil(capsys, "replay", str(p))
    assert rc == 0, err
    assert "bit-identical: 3000 of 3000 cycles" in out and f"{skipped} real-time slots skipped by overruns" in out
    assert "recorder dropped" not in out + err


def test_replay_says_the_recorder_dropped_cycles_only_when_it_did(tmp_path: Path, capsys: Any) -> None:
    p = tmp_path / "drop.mcap"
    _realtime_like_log(p, 3000, set(), drop={2000, 2001})
    rc, _, err = run_hil(capsys, "replay", str(p))
    assert rc == 2 and "the recorder dropped 2 cycles" in err and "from cycle 1999 to 2002" in err
    assert "cycles 0..1999 replay bit-identically" in err


# ------------------------------------------------------------------------------ no input file gives a traceback


def _commands(f: Path, tmp: Path) -> list[list[str]]:
    return [["log", "info", str(f)], ["log", "info", str(f), "--recover"], ["replay", str(f), "--recover"],
            ["review", str(f), "--recover", "--save", str(tmp / "o.rrd")],
            ["log", "export", str(f), "--recover", "--format", "csv", "-o", str(tmp / "o.csv")],
            ["train", str(f), "--recover", "-o", str(tmp / "m.json"), "--no-plot", "--epochs", "0",
             "--no-progress"]]


@pytest.fixture(scope="module")
def seeds(sim_log: Path) -> dict[str, bytes]:
    small = sim_log.parent / "small.mcap"
    assert hil_main(["sim", "part-a", "--set", "duration_s=0.3", "--set", 'cases=[{name="a", x0=[0.5, 0.0]}]',
                     "--log", str(small)]) == 0
    return {"log": small.read_bytes(), "scenario": (ROOT / "hil" / "scenarios" / "part-a.toml").read_bytes(),
            "model": (ROOT / "controller" / "models" / "paper-structure.json").read_bytes()}


def _no_traceback(argv: list[str]) -> int:
    try:
        return hil_main(argv)
    except SystemExit as e:          # argparse
        return int(e.code or 0)


def _mutate(data: bytes, how: str, pos: float, bit: int, blob: bytes) -> bytes:
    i = min(int(pos * len(data)), len(data) - 1)
    if how == "flip":
        b = bytearray(data)
        b[i] ^= 1 << bit
        return bytes(b)
    if how == "scatter":              # several bytes overwritten across the file
        b = bytearray(data)
        for j, v in enumerate(blob[:20]):
            b[(i + j * 7919) % len(b)] = v
        return bytes(b)
    if how == "cut":
        return data[:i]
    if how == "splice":
        return data[:i] + blob + data[i + len(blob):]
    return blob                       # random bytes


hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture],
          derandomize=True)
@given(kind=st.sampled_from(["log", "scenario", "model"]), how=st.sampled_from(["flip", "scatter", "cut", "splice", "random"]),
       pos=st.floats(0, 1), bit=st.integers(0, 7), blob=st.binary(min_size=1, max_size=64))
def test_no_damaged_input_file_makes_a_command_print_a_traceback(seeds: dict[str, bytes], tmp_path: Path,
                                                                 capsys: Any, kind: str, how: str, pos: float,
                                                                 bit: int, blob: bytes) -> None:
    f = tmp_path / {"log": "x.mcap", "scenario": "x.toml", "model": "x.json"}[kind]
    f.write_bytes(_mutate(seeds[kind], how, pos, bit, blob))
    if kind == "log":
        cmds = _commands(f, tmp_path)
    elif kind == "scenario":
        cmds = [["sim", str(f), "--no-log", "--set", "duration_s=0.05"]]
    else:
        cmds = [["sim", "part-a", "--no-log", "--set", "duration_s=0.05", "--model", str(f)]]
    for argv in cmds:
        rc = _no_traceback(argv)      # any exception but a handled one fails the test here
        err = capsys.readouterr().err
        assert rc in (0, 1, 2), (argv, rc, err)
        assert "Traceback" not in err, (argv, err)


# ------------------------------------------------------------------------------ full disk, on a real bus


@pytest.mark.vcan
def test_a_full_disk_during_control_log_keeps_the_loop_and_the_summary(vcan0: str, spawn: Any,
                                                                        tmp_path: Path) -> None:
    """hil control --log on a full disk ran to the end, then exited 2 "nothing was sent" after the
    commands were sent, losing its summary and report.  A 256 KiB tmpfs in the guest fills a few
    seconds into the run: the loop must go on to its last cycle, warn at once, and keep the summary."""
    full = tmp_path / "full"
    full.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(full)], check=True)
    try:
        n = 6000
        emu = spawn("emulate", "part-a", "--mode", "lockstep", "--report", str(tmp_path / "e.json"),
                    name="emulator")
        ctl = spawn("control", "part-a", "--mode", "lockstep", "--steps", str(n), "--log", str(full / "c.mcap"),
                    "--report", str(tmp_path / "c.json"), name="controller")
        assert ctl.wait(300) == 0, ctl.output()
        emu.signal(signal.SIGTERM)
        emu.wait(30)
        out = ctl.output()
        print(out)
        c = json.loads((tmp_path / "c.json").read_text())
        e = json.loads((tmp_path / "e.json").read_text())
        assert c["cycles"] == n and e["commands"] >= n          # the loop ran to its end
        assert c["log_error"] and "No space left on device" in c["log_error"]
        assert "timing summary:" in out and "LOGGING STOPPED" in out
        warned = out.index("logging stopped after")
        assert warned < out.index("hil control: log ")         # at once, not at the end
        cols = read_cycles(full / "c.mcap", recover=True)     # what reached the disk is readable
        k = len(cols["cycle"])
        assert 0 < k < n and np.array_equal(cols["cycle"], np.arange(k))
    finally:
        subprocess.run(["umount", str(full)], check=False)


@pytest.mark.vcan
def test_sigkill_of_a_logged_control_loses_at_most_the_stated_bound(vcan0: str, spawn: Any,
                                                                     tmp_path: Path) -> None:
    """The documented bound for hil control --log on SIGKILL: the open chunk (at most 1 s of
    writing or 512 KiB) plus the queue.  Lockstep (the recorder waits, queue 1024 items), so a
    stall of the loaded guest changes the timing, not the outcome."""
    from logs import recorder, schema

    from hil.protocol import COMMAND_ID
    from hil.transport import BusSpec, open_bus

    mon = open_bus(BusSpec("socketcan", vcan0), rcvbuf_bytes=32 << 20)
    emu = spawn("emulate", "part-a", "--mode", "lockstep", name="emulator")
    log = tmp_path / "c.mcap"
    ctl = spawn("control", "part-a", "--mode", "lockstep", "--log", str(log), name="controller")
    try:
        seen = 0
        deadline = time.monotonic() + 120
        while seen < 6000 and time.monotonic() < deadline:
            f = mon.recv(0.1)
            if f is not None and f.arbitration_id == COMMAND_ID:
                seen += 1
        assert seen == 6000, ctl.output()
        ctl.signal(signal.SIGKILL)
        ctl.wait(10)
        # commands still in flight before the kill; the plant goes on re-sending SENSOR and its
        # heartbeat, so drain for a fixed time rather than until the bus is quiet
        until = time.monotonic() + 0.5
        while (left := until - time.monotonic()) > 0:
            f = mon.recv(left)
            seen += f is not None and f.arbitration_id == COMMAND_ID
    finally:
        ctl.kill()
        emu.signal(signal.SIGTERM)
        emu.wait(30)
        mon.close()
    cols = read_cycles(log, recover=True)
    n = len(cols["cycle"])
    assert np.array_equal(cols["cycle"], np.arange(n))
    meta = LogFile(log, recover=True).hil_metadata()
    record_bytes = schema.cycle_layout(int(meta["n_theta_f"]), int(meta["n_theta_g"])).size + 31
    bound = recorder.BLOCK_QUEUE_SIZE + recorder.DEFAULT_CHUNK_BYTES // record_bytes + 1
    print(f"commands on the bus {seen}, cycles in the log {n}, lost {seen - n} (bound {bound})")
    assert n > 0 and seen - n <= bound
