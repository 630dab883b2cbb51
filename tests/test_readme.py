"""Every command the README shows runs as shown (issue 15): each one is listed here with the
test that runs it, in a fresh directory, exactly as written (a shell expands globs as a
user's would), or in NOT_RUN with the reason it is not run yet (the open work); a command
added to the README without an entry here fails the first test.

The package table names only paths that exist, and every package of the tree has a row.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
HIL = [sys.executable, "-m", "hil"]

# README command -> the test below that runs it (or, for the two make targets, what they are)
COVERED = {
    "make demo": "the Makefile's demo target is `hil demo`: test_readme_demo_runs_as_shown",
    "make test": "the Makefile's test target is this suite itself",
    "make test-fast": "the same without the slow tests: test_makefile_targets_are_what_the_readme_says",
    "hil sim SCENARIO [--model FILE] [--set KEY=VALUE ...] [--json]": "test_readme_synopsis_matches_the_cli",
    "hil demo": "test_readme_demo_runs_as_shown",
    "hil emulate part-a --mode realtime --bus socketcan:vcan0 &": "test_readme_bench_pair_runs_as_shown",
    "hil control part-a --mode realtime --bus socketcan:vcan0 --rt-priority 50 --cpu 0 --mlock":
        "test_readme_bench_pair_runs_as_shown",
    "hil sim part-b --log runs/b.mcap": "test_readme_log_commands_run_as_shown",
    "hil log info runs/b-00.mcap": "test_readme_log_commands_run_as_shown",
    "hil review runs/b-00.mcap --save b.rrd": "test_readme_log_commands_run_as_shown",
    "hil replay runs/b-00.mcap": "test_readme_log_commands_run_as_shown",
    "hil demo --mode lockstep --set duration_s=2": "test_readme_export_of_a_can_log_runs_as_shown",
    "hil log export runs/*-demo-lockstep-00.mcap --format blf": "test_readme_export_of_a_can_log_runs_as_shown",
    "hil excite --log runs/excite.mcap": "test_readme_training_commands_run_as_shown",
    "hil train runs/excite-*.mcap -o model.json --plot fit.png": "test_readme_training_commands_run_as_shown",
    "hil sim part-a --model model.json": "test_readme_training_commands_run_as_shown",
    "hil train runs/excite-*.mcap -o controller/models/default.json --plot docs/training.png":
        "test_readme_training_commands_run_as_shown",
    "hil compare --lockstep --out runs/compare": "test_readme_compare_runs_as_shown",
    "hil campaign": "test_readme_campaign_runs_as_shown",
    "hil campaign my-campaign.toml --out runs/c --jobs 2 [--case NAME ...] [--json] [--quiet]":
        "test_readme_synopsis_matches_the_cli",
    # as shown it also opens the native viewer, which needs a display: the test runs the same
    # conversion with --save and opens no viewer
    "hil review runs/campaign/spoof-command.mcap": "test_readme_campaign_runs_as_shown",
    "hil sim part-a --actuator moteus": "test_readme_moteus_commands_run_as_shown",
    "hil emulate part-a --actuator moteus --mode lockstep": "test_readme_moteus_commands_run_as_shown",
    "hil control part-a --actuator moteus --mode lockstep": "test_readme_moteus_commands_run_as_shown",
    "hil sim part-a --actuator cia402": "test_readme_cia402_commands_run_as_shown",
    "hil emulate part-a --actuator cia402 --mode lockstep": "test_readme_cia402_commands_run_as_shown",
    "hil control part-a --actuator cia402 --mode lockstep": "test_readme_cia402_commands_run_as_shown",
    "hil/guest/vcan-guest .venv/bin/python -m hil campaign realtime --out runs/campaign-rt":
        "tests/test_campaign_vcan.py runs the same campaign in the same guest (conftest.py)",
}


# README commands this suite does NOT run yet, each with the reason. Not a pass: the list is the
# open work (issue 15), kept here so that the gap is named and a new command cannot slip in.
NOT_RUN = {
    "hil actuator probe --actuator cia402 --bus socketcan:can0 [--node-id N] [--json]": "a synopsis; needs a real drive on can0",
    "hil actuator probe --actuator cia402 --bus socketcan:can0": "needs a real CiA 402 drive on can0",
    "hil control part-a --actuator cia402 --bus socketcan:can0 --mode realtime --rt-priority 80 --cpu 1 --mlock "
    "--set actuator.pulley_radius_m=0.0318 --set actuator.node_id=5": "needs a real CiA 402 drive on can0",
    "hil sim part-a --actuator odrive": "not run as shown (its result is run_case's, the reference of tests/test_odrive*.py)",
    "hil emulate part-a --actuator odrive --mode lockstep": "run with --case/--trace/--report by tests/test_odrive_vcan.py",
    "hil control part-a --actuator odrive --mode lockstep": "run with --no-log/--trace/--report by tests/test_odrive_vcan.py",
    "hil actuator probe --actuator odrive --bus socketcan:can0 [--node-id N] [--json]": "a synopsis; needs a real ODrive on can0 (the probe function is tested on the emulator)",
    "hil actuator probe --actuator moteus --bus socketcan:can0 [--node-id N] [--json]":
        "a synopsis; tests/test_moteus_vcan.py runs it against the emulated servo on vcan0",
    "ip link set can0 type can bitrate 1000000 dbitrate 5000000 fd on; ip link set can0 up":
        "needs a real CAN FD adapter (can0)",
    "hil actuator probe --actuator moteus --bus socketcan:can0": "needs a real moteus on can0",
    "hil control part-a --actuator moteus --bus socketcan:can0 --mode realtime --rt-priority 80 --cpu 1 "
    "--mlock --set actuator.pulley_radius_m=0.0318 --set actuator.node_id=1": "needs a real moteus on can0",
    "hil sweep part-a-region": "not yet covered (added by the sweep branch)",
    "hil sweep my-sweep.toml --executor ray": "needs the optional ray extra and a user's file",
    "hil sweep report runs/sweeps/part-a-region/results.parquet": "not yet covered (needs hil sweep part-a-region first)",
    "hil jitter --cpu 1 --seconds 10": "not yet covered (added by the jitter branch)",
    "hil jitter --phase 0 --sensor-wait 0.5 --cpu 1": "not yet covered (added by the jitter branch)",
    "hil jitter --load cpu --budget p99_us=200,max_us=2000,overruns=0": "not yet covered (added by the jitter branch)",
    "hil soak --duration 1h --cpu 1": "a one-hour run",
    "hil jitter --seconds 10 --cpu 0 --fallback netns": "not yet covered (added by the jitter branch)",
    "hil jitter --seconds 10 --cpu 0 --fallback netns --phase 0 --sensor-wait 0.5": "not yet covered (added by the jitter branch)",
}


def readme_commands() -> list[str]:
    """The command lines of the README's ```sh blocks, comments stripped."""
    out, inside = [], False
    for line in README.read_text().splitlines():
        if line.startswith("```"):
            inside = line.strip() == "```sh"
            continue
        if inside:
            cmd = line.split("  #")[0].split(" # ")[0].strip()
            if out and out[-1].endswith("\\"):          # a continued line
                out[-1] = out[-1][:-1].rstrip() + " " + cmd
            elif cmd and not cmd.startswith("#"):
                out.append(cmd)
    return out


def user_env() -> dict[str, str]:
    """The environment a user's shell has, with this venv's hil first on PATH."""
    return dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")


def run_sh(cmd: str, cwd: Path, timeout_s: float = 1800) -> subprocess.CompletedProcess[str]:
    """Run a README line through the shell as a user would -> the finished process."""
    return subprocess.run(cmd, shell=True, cwd=cwd, env=user_env(), capture_output=True, text=True,
                          timeout=timeout_s)


def failed(cmd: str, r: subprocess.CompletedProcess[str]) -> str:
    """What a failed README line printed (head and tail of each stream)."""
    return f"$ {cmd}\nexit {r.returncode}\n{_ends(r.stdout)}\n{_ends(r.stderr)}"


def sh(cmd: str, cwd: Path, timeout_s: float = 1800) -> subprocess.CompletedProcess[str]:
    """run_sh, and the line must succeed."""
    r = run_sh(cmd, cwd, timeout_s)
    assert r.returncode == 0, failed(cmd, r)
    return r


def _ends(text: str, n: int = 4000) -> str:
    """The head and tail of a long output (a demo's table comes first, its timing last)."""
    return text if len(text) <= 2 * n else f"{text[:n]}\n[... {len(text) - 2 * n} characters ...]\n{text[-n:]}"


def test_every_readme_command_has_a_test():
    shown = readme_commands()
    assert not set(COVERED) & set(NOT_RUN)
    known = set(COVERED) | set(NOT_RUN)
    assert set(shown) == known, (f"not covered here: {sorted(set(shown) - known)}; "
                                 f"no longer in the README: {sorted(known - set(shown))}")
    names = {v for v in COVERED.values() if v.startswith("test_")} | {
        v.split(": ")[-1] for v in COVERED.values() if ": test_" in v}
    assert names <= set(globals()), sorted(names - set(globals()))


def test_makefile_targets_are_what_the_readme_says():
    mk = (ROOT / "Makefile").read_text()
    assert re.search(r"^demo: .*\n\t\$\(BIN\)/hil demo$", mk, re.MULTILINE)
    assert re.search(r"^test: .*\n\t\$\(BIN\)/python -m pytest -q$", mk, re.MULTILINE)
    assert re.search(r'^test-fast: .*\n\t\$\(BIN\)/python -m pytest -q -m "not slow" -n auto$', mk,
                     re.MULTILINE)
    readme = (ROOT / "README.md").read_text()
    assert 'make test-fast   # without the tests marked slow, on every core (pytest -q -m "not slow" -n auto)' in readme


def test_readme_synopsis_matches_the_cli():
    r = subprocess.run([*HIL, "sim", "--help"], capture_output=True, text=True, check=True)
    for opt in ("SCENARIO", "--model FILE", "--set KEY=VALUE", "--json"):
        assert opt in r.stdout, opt
    r = subprocess.run([*HIL, "campaign", "--help"], capture_output=True, text=True, check=True)
    for opt in ("CAMPAIGN", "--out DIR", "--jobs N", "--case NAME", "--json", "--quiet"):
        assert opt in r.stdout, opt


def test_readme_package_table_matches_the_tree():
    text = README.read_text()
    table = text.split("| package | holds |")[1].split("\n\n")[0]
    rows = {m.group(1): m.group(2) for m in re.finditer(r"^\| `([^`]+)`(?:, `[^`]+`)* \| (.*) \|$", table, re.MULTILINE)}
    named_pkgs = set(re.findall(r"^\| ((?:`[^`]+`(?:, )?)+) \|", table, re.MULTILINE))
    pkgs = {p.strip("`/") for cell in named_pkgs for p in cell.split(", ")}
    assert rows, table
    # every package (a directory with __init__.py at the top or in hil/) has a row or a mention
    tree = {p.parent.relative_to(ROOT).as_posix() for p in ROOT.glob("*/__init__.py")}
    tree |= {p.parent.relative_to(ROOT).as_posix() for p in (ROOT / "hil").glob("*/__init__.py")}
    missing = [p for p in sorted(tree) if p not in pkgs and f"`{p.split('/')[-1]}/`" not in table
               and f"`{p}/`" not in table]
    assert not missing, f"packages without a row in the README's table: {missing}"
    # every file or directory named in a row exists in that package
    for cell, holds in re.findall(r"^\| ((?:`[^`]+`(?:, )?)+) \| (.*) \|$", table, re.MULTILINE):
        base = cell.split(", ")[0].strip("`/")
        for name in re.findall(r"`([^`]+)`", holds):
            if not re.fullmatch(r"[\w./*-]+", name) or name.startswith("make"):
                continue
            hits = list((ROOT / base).glob(name)) + list(ROOT.glob(name))
            assert hits, f"README package table: `{name}` (row {base}) does not exist"


@pytest.mark.slow
def test_readme_log_commands_run_as_shown(tmp_path):
    for cmd in ("hil sim part-b --log runs/b.mcap", "hil log info runs/b-00.mcap",
                "hil review runs/b-00.mcap --save b.rrd", "hil replay runs/b-00.mcap"):
        r = sh(cmd, tmp_path)
    assert "bit-identical: 20000 of 20000 cycles" in r.stdout
    assert (tmp_path / "runs" / "b-01.mcap").is_file() and (tmp_path / "b.rrd").stat().st_size > 0


@pytest.mark.slow
@pytest.mark.vcan
def test_readme_export_of_a_can_log_runs_as_shown(vcan0, tmp_path):
    import can

    sh("hil demo --mode lockstep --set duration_s=2", tmp_path)
    sh("hil log export runs/*-demo-lockstep-00.mcap --format blf", tmp_path)
    (blf,) = (tmp_path / "runs").glob("*-demo-lockstep-00.blf")
    frames = list(can.BLFReader(str(blf)))
    ids = {m.arbitration_id for m in frames}
    assert len(frames) > 2 * 2000 and {0x100, 0x101} <= ids      # SENSOR and COMMAND, every cycle


@pytest.mark.slow
@pytest.mark.vcan
def test_readme_demo_runs_as_shown(vcan0, tmp_path):
    """``hil demo`` as shown: both lockstep rows bit-identical to the simulation, both real-time
    rows run and none diverged, exit 0. Inside the User-Mode-Linux guest the real-time rows run
    at the guest's period (2 ms, hil.guest.GUEST_REALTIME_PERIOD_S) and say so. On a loaded
    machine a real-time row may be stopped by the skip limit (OVERRUN, the README says so): that
    is accepted only when the controller's own count in its line exceeds the limit, the stop was
    safe, and nothing else failed; the demo then exits 1."""
    from hil.config import load_scenario
    from hil.guest import realtime_period_s

    r = run_sh("hil demo", tmp_path)
    rows = [ln for ln in r.stdout.splitlines() if ln.lstrip().startswith("over CAN, ")
            and "emulator + controller" not in ln]
    lockstep = [ln for ln in rows if "over CAN, lockstep" in ln]
    realtime = [ln for ln in rows if "over CAN, realtime" in ln]
    why = failed("hil demo", r)
    assert "socketcan:vcan0" in r.stdout, why
    assert len(lockstep) == 2 and all("bit-identical to the simulation: 20000/20000" in ln
                                      for ln in lockstep), why
    assert len(realtime) == 2, why
    stopped = []
    for ln in realtime:
        if "FAILED" not in ln:
            continue
        m = re.search(r"the loop cannot hold its period: (\d+) of the last (\d+) slots skipped by "
                      r"overruns \(--skip-limit ([0-9.]+)\); safe stop sent", ln)
        assert m is not None and int(m[1]) > float(m[3]) * int(m[2]), why
        stopped.append(ln.strip())
    assert r.returncode == (1 if stopped else 0), why
    assert r.stdout.count("final plant state SAFE_STOP") == 4, why     # every run ends safe
    if stopped:
        print("real-time row(s) stopped safely by the skip limit (loaded machine):", *stopped, sep="\n  ")
    scenario_period_s = load_scenario("part-a").period_s     # what `hil demo` runs
    if realtime_period_s(scenario_period_s) != scenario_period_s:
        period_ms = realtime_period_s(scenario_period_s) * 1e3
        assert all(f"realtime, {period_ms:g} ms" in ln for ln in realtime), why


def _max_us(label: str, text: str) -> float:
    """The max of a timing-summary row (``label ... max X us``), 0 when the row is absent."""
    m = re.search(re.escape(label) + r".*?max\s+([0-9.]+)\s+us", text)
    return float(m.group(1)) if m else 0.0


@pytest.mark.slow
@pytest.mark.vcan
def test_readme_bench_pair_runs_as_shown(vcan0, tmp_path):
    """The emulator in the background, the controller in front, as the README shows them: the
    controller starts on the running stream (it is streaming a second before), completes its
    run (20 s at 1 kHz), then the emulator is stopped as a user would. On a loaded machine a
    stall longer than the 5 ms timeouts, or a loop that cannot hold 1 kHz (OVERRUN), legitimately
    ends the run in the safe state: that is accepted only when the runs themselves measured
    it and both sides stopped safely (the README says so beside the commands)."""
    env = user_env()
    emu = subprocess.Popen("exec hil emulate part-a --mode realtime --bus socketcan:vcan0", shell=True,
                           cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    cmd = "hil control part-a --mode realtime --bus socketcan:vcan0 --rt-priority 50 --cpu 0 --mlock"
    try:
        time.sleep(1.0)
        r = subprocess.run(cmd, shell=True, cwd=tmp_path, env=env, capture_output=True, text=True,
                           timeout=300)
    finally:
        emu.send_signal(signal.SIGTERM)
        out = emu.communicate(timeout=60)[0]
    ctl = r.stdout + r.stderr
    print(ctl[-2500:], out[-1500:], sep="\n")
    assert emu.returncode == 0, out
    assert "timing summary:" in ctl, ctl
    if r.returncode == 0:
        assert "completed 20000 slots" in ctl
        return
    # stopped early: a controller that could not hold 1 kHz (its skipped slots, counted by
    # the run itself), or a stall the runs measured; in the safe state on both sides
    if "fault OVERRUN" in ctl:
        assert r.returncode == 1 and "cannot hold its period" in ctl, ctl
        assert "final state SAFE_STOP" in out, out
        print("stopped safely: the controller could not hold 1 kHz here (OVERRUN)")
        return
    stall_us = max(_max_us("tick lateness", out), _max_us("wake lateness", ctl))
    assert r.returncode == 1 and stall_us > 5000, f"$ {cmd}\nexit {r.returncode}\n{ctl[-3000:]}"
    assert "final state SAFE_STOP fault SENSOR_TIMEOUT" in ctl or "fault WATCHDOG_TIMEOUT" in ctl, ctl
    assert "final state SAFE_STOP" in out, out
    print(f"stopped safely on a measured stall of {stall_us / 1e3:.1f} ms (timeouts 5 ms)")


@pytest.mark.slow
@pytest.mark.vcan
def test_readme_moteus_commands_run_as_shown(vcan0, tmp_path):
    """moteus: the in-process run, then the emulated servo in the background and the controller
    in front over vcan0 (CAN FD), as the README shows them."""
    r = sh("hil sim part-a --actuator moteus", tmp_path)
    assert "stable" in r.stdout
    env = user_env()
    emu = subprocess.Popen("exec hil emulate part-a --actuator moteus --mode lockstep", shell=True,
                           cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        r = sh("hil control part-a --actuator moteus --mode lockstep", tmp_path)
        out = emu.communicate(timeout=60)[0]
    finally:
        if emu.poll() is None:
            emu.send_signal(signal.SIGTERM)
            emu.communicate(timeout=60)
    assert emu.returncode == 0 and "completed 20000 samples" in out, out
    assert "completed 20000 cycles" in r.stdout + r.stderr


@pytest.mark.slow
def test_readme_training_commands_run_as_shown(tmp_path):
    (tmp_path / "controller" / "models").mkdir(parents=True)
    (tmp_path / "docs").mkdir()
    for cmd in ("hil excite --log runs/excite.mcap",
                "hil train runs/excite-*.mcap -o model.json --plot fit.png",
                "hil sim part-a --model model.json",
                "hil train runs/excite-*.mcap -o controller/models/default.json --plot docs/training.png"):
        sh(cmd, tmp_path)
    assert (tmp_path / "fit.png").stat().st_size > 0 and (tmp_path / "docs" / "training.png").stat().st_size > 0
    # the same data and the same command give the same model (the shipped one was made so)
    import json
    a = json.loads((tmp_path / "model.json").read_text())
    b = json.loads((tmp_path / "controller" / "models" / "default.json").read_text())
    assert a["networks"] == b["networks"]


@pytest.mark.slow
def test_readme_compare_runs_as_shown(tmp_path):
    sh("hil compare --lockstep --out runs/compare", tmp_path)
    for name in ("report.md", "results.json"):
        assert (tmp_path / "runs" / "compare" / name).stat().st_size > 0


@pytest.mark.slow
def test_readme_campaign_runs_as_shown(tmp_path):
    sh("hil campaign", tmp_path)
    log = tmp_path / "runs" / "campaign" / "spoof-command.mcap"
    assert log.is_file() and (tmp_path / "runs" / "campaign" / "report.md").is_file()
    sh("hil review runs/campaign/spoof-command.mcap --save spoof.rrd", tmp_path)
    assert (tmp_path / "spoof.rrd").stat().st_size > 0


@pytest.mark.slow
@pytest.mark.vcan
def test_readme_cia402_commands_run_as_shown(vcan0, tmp_path):
    """The CiA 402 section: `hil sim` in process, then the emulated drive + encoder in the
    background and the controller as CANopen manager in front, as shown (the default bus is
    vcan0): the manager completes the whole Part A case, then takes the nodes out of
    operational, which ends the emulator (exit 0) with the drive in Switch on disabled."""
    r = sh("hil sim part-a --actuator cia402", tmp_path)
    assert "x0=[pi/6, 0]" in r.stdout and "x0=[pi/7, 0]" in r.stdout and "stable" in r.stdout
    env = user_env()
    emu = subprocess.Popen("exec hil emulate part-a --actuator cia402 --mode lockstep", shell=True,
                           cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True)
    try:
        ctl = sh("hil control part-a --actuator cia402 --mode lockstep", tmp_path)
        out = emu.communicate(timeout=60)[0]
    finally:
        if emu.poll() is None:
            emu.send_signal(signal.SIGTERM)
            emu.communicate(timeout=60)
    text = ctl.stdout + ctl.stderr
    assert "completed 20000 cycles" in text, text[-3000:]
    assert emu.returncode == 0, out
    assert "stopped by the manager" in out and "drive SWITCH_ON_DISABLED" in out, out
    assert list((tmp_path / "runs").glob("*.mcap")), "hil control records by default"
