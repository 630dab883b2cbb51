"""hil emulate / control / demo from the command line: help, errors before anything moves,
clean stops on SIGINT/SIGTERM (python-can virtual bus: one process each)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import can.interfaces.virtual as virtual
import pytest

from hil.cli import main
from hil.transport import vcan_present


def hil(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:   # a hang detector
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize(("command", "words"), [
    ("emulate", ["--case", "lockstep", "realtime", "--watchdog-ms", "--ramp-ms", "REARM",
                 "--bus", "auto", "--rt-priority", "--cpu", "--mlock", "--report", "--trace",
                 "--steps", "--set", "--model", "bad CRC"]),
    ("control", ["lockstep", "realtime", "--sensor-timeout-ms", "--phase", "SCHED_FIFO",
                 "--cpu", "--mlock", "overrun", "p99.9", "--bus", "--report", "--trace",
                 "garbage collector", "SAFE_STOP"]),
    ("demo", ["Table 3", "0.0084", "guest", "netns", "unshare", "--mode", "--fallback",
              "--rt-priority", "--keep", "--json", "bit"]),
])
def test_help_is_complete(command: str, words: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    for w in words:
        assert w in out, w


@pytest.mark.parametrize(("argv", "message"), [
    (["emulate", "part-a", "--case", "7"], "--case must be in 0..1"),
    (["emulate", "part-a", "--watchdog-ms", "500"], "at most 100 ms in real time"),
    (["emulate", "part-a", "--watchdog-ms", "0"], "must be > 0"),
    (["emulate", "part-a", "--ramp-ms", "-1"], "--ramp-ms"),
    (["emulate", "part-a", "--set", "plant.l=-1"], "plant.l"),
    (["emulate", "no-such-scenario"], "no scenario named"),
    (["control", "part-a", "--sensor-timeout-ms", "-1"], "--sensor-timeout-ms must be > 0"),
    (["control", "part-a", "--phase", "1.5"], "--phase"),
    (["control", "part-a", "--rt-priority", "500"], "--rt-priority must be in"),
    (["control", "part-a", "--cpu", "4096"], "--cpu must be one of"),
    (["control", "part-a", "--steps", "0"], "--steps"),
    (["control", "part-a", "--report", "/no/such/dir/r.json"], "does not exist"),
    (["control", "part-a", "--set", "controller.r=-2"], "controller.r"),
])
def test_config_errors_exit_2_before_the_bus_is_opened(
        argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    channel = f"cli-{os.getpid()}-{len(argv)}"
    assert main([*argv, "--bus", f"virtual:{channel}"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.startswith(f"hil {argv[0]}: error:")
    assert channel not in virtual.channels


@pytest.mark.parametrize("command", ["emulate", "control"])
def test_bad_bus_is_a_transport_error(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([command, "part-a", "--bus", "nosuch:x"]) == 2
    assert "unknown python-can interface" in capsys.readouterr().err


@pytest.mark.skipif(vcan_present(), reason="this kernel has vcan0")
def test_auto_without_vcan_says_what_to_do(capsys: pytest.CaptureFixture[str],
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HIL_BUS", raising=False)
    assert main(["control", "part-a"]) == 2
    err = capsys.readouterr().err
    assert "no SocketCAN vcan0" in err and "vcan-guest" in err and "hil demo" in err


def test_lonely_controller_gives_up_and_prints_its_summary(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["control", "part-a", "--no-log", "--bus", "virtual:lonely-c", "--start-timeout-s", "0.2"])
    out = capsys.readouterr().out
    assert rc == 1
    assert "bus virtual:lonely-c (from --bus)" in out
    assert "no valid SENSOR within 0.2 s" in out and "timing summary:" in out
    assert "lonely-c" not in virtual.channels


def test_lonely_emulator_gives_up(capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    report = tmp_path / "e.json"
    rc = main(["emulate", "part-a", "--bus", "virtual:lonely-e", "--mode", "lockstep",
               "--start-timeout-s", "0.2", "--report", str(report)])
    out = capsys.readouterr().out
    assert rc == 1 and "no command within the start timeout" in out
    import json
    doc = json.loads(report.read_text())
    # it re-sent its first SENSOR while waiting (how often depends on how the 0.2 s went)
    assert doc["node"] == "emulator" and doc["sensor_resends"] >= 1 and doc["commands"] == 0


@pytest.mark.parametrize(("command", "sig"), [("emulate", signal.SIGTERM),
                                              ("control", signal.SIGINT),
                                              ("emulate", signal.SIGINT)])
@pytest.mark.slow
def test_signals_stop_cleanly_with_a_summary(command: str, sig: signal.Signals) -> None:
    p = subprocess.Popen([sys.executable, "-m", "hil", command, "part-a", "--bus", "virtual:sig",
                          "--steps", "0" if command == "emulate" else "100000"],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert p.stdout is not None
    deadline = time.monotonic() + 600   # a hang detector: start-up takes 30 s on a loaded machine
    seen = ""
    while time.monotonic() < deadline:
        line = p.stdout.readline()
        seen += line
        if line.startswith(f"hil {command}: part-a"):
            break
    time.sleep(0.3)
    p.send_signal(sig)
    out, _ = p.communicate(timeout=600)
    out = seen + out
    assert p.returncode == 0, out   # a requested stop is a clean stop
    if command == "emulate":
        assert f"stopped by {sig.name}" in out
    else:
        assert "stopped by SIGINT before the loop started" in out
    assert "Traceback" not in out
