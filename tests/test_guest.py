"""The User-Mode-Linux guest with a real SocketCAN vcan0 (hil/guest)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from hil.guest import run_in_guest, script_path, vcan_available

# Send one frame from one bus and receive it on a second one; exit 0 when it arrived intact.
SEND_RECEIVE = textwrap.dedent(
    """
    import can
    with can.Bus(interface="socketcan", channel="vcan0") as rx, \\
            can.Bus(interface="socketcan", channel="vcan0") as tx:
        tx.send(can.Message(arbitration_id=0x123, data=b"\\x01\\x02\\x03", is_extended_id=False))
        msg = rx.recv(timeout=2.0)
    assert msg is not None, "no frame received on vcan0"
    assert msg.arbitration_id == 0x123 and bytes(msg.data) == b"\\x01\\x02\\x03", msg
    print("vcan0 send/receive ok")
    """
)

guest_only = pytest.mark.skipif(
    os.environ.get("HIL_TEST_GUEST") != "1" or os.environ.get("HIL_GUEST") == "uml",
    reason="boots a User-Mode-Linux guest; set HIL_TEST_GUEST=1 on the host to run",
)


@pytest.mark.slow
@pytest.mark.vcan
def test_guest_vcan0_is_set_up_as_documented_and_carries_the_benchs_frames(vcan0: str) -> None:
    """The guest's side of the contract (hil/guest/README.md): vcan0 up with txqueuelen 1000,
    rmem_max 8 MiB so hil.transport can raise SO_RCVBUF, and hil's own transport and codec
    work across two sockets on it."""
    from hil.protocol import SENSOR_ID, Sensor, decode, encode_sensor
    from hil.transport import DEFAULT_RCVBUF, BusSpec, open_bus

    details = subprocess.run(["ip", "-details", "link", "show", vcan0], capture_output=True, text=True,
                             check=True).stdout
    assert re.search(r"^\s+vcan\b", details, re.MULTILINE), details  # the "vcan ..." kind line
    if os.environ.get("HIL_GUEST") == "uml":
        assert Path(f"/sys/class/net/{vcan0}/tx_queue_len").read_text().strip() == "1000"
        assert int(Path("/proc/sys/net/core/rmem_max").read_text()) == 8 * 1024 * 1024
    rx, tx = open_bus(BusSpec("socketcan", vcan0)), open_bus(BusSpec("socketcan", vcan0))
    try:
        if os.environ.get("HIL_GUEST") == "uml":
            assert rx.rcvbuf_bytes is not None and rx.rcvbuf_bytes >= DEFAULT_RCVBUF  # the kernel doubles it
        frame = encode_sensor(Sensor(0.25, 7, 3))
        assert tx.send(*frame[:2])
        got = rx.recv(2.0)
    finally:
        rx.close()
        tx.close()
    assert got is not None and got.arbitration_id == SENSOR_ID and got.stamp_ns > 0
    sensor = decode(got.arbitration_id, got.data)
    assert isinstance(sensor, Sensor) and (sensor.angle_rad, sensor.sample, sensor.counter) == (0.25, 7, 3)


def test_script_is_executable() -> None:
    assert script_path().is_file()
    assert os.access(script_path(), os.X_OK)


def test_help_mentions_settings() -> None:
    out = subprocess.run(
        [str(script_path()), "--help"], capture_output=True, text=True, check=True
    ).stdout
    for word in ("--setup", "HIL_CACHE", "HIL_UML_MEM", "HIL_UML_TIMEOUT", "HIL_UML_SECCOMP", "--env"):
        assert word in out


def test_a_bad_seccomp_setting_is_refused_before_anything_runs() -> None:
    res = subprocess.run([str(script_path()), "true"], capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, HIL_UML_SECCOMP="maybe"), check=False)
    assert res.returncode == 2
    assert "HIL_UML_SECCOMP must be auto, on or off, not 'maybe'" in res.stderr


@guest_only
@pytest.mark.usefixtures("whole_machine")   # not beside the vcan guest session
def test_guest_send_receive_and_status() -> None:
    proc = subprocess.run(
        [str(script_path()), sys.executable, "-c", SEND_RECEIVE],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    # Only the command's output on stdout: no kernel console messages.
    assert proc.stdout == "vcan0 send/receive ok\n", proc.stdout

    status = subprocess.run(
        [str(script_path()), sys.executable, "-c", "import sys; sys.exit(3)"],
        capture_output=True,
        timeout=600,
        check=False,
    ).returncode
    assert status == 3


# Boots the guest like the vcan tests do (about 3 s), where those boot it.
boots_guest = pytest.mark.skipif(
    os.path.exists("/sys/class/net/vcan0") or os.environ.get("HIL_GUEST") == "uml"
    or os.environ.get("HIL_VCAN_GUEST", "1") == "0",
    reason="the vcan guest is not used here (vcan0 on the host, inside the guest, or HIL_VCAN_GUEST=0)")


@pytest.mark.slow
@boots_guest
@pytest.mark.usefixtures("whole_machine")   # not beside the vcan guest session
def test_a_venv_under_tmp_is_visible_in_the_guest(request: pytest.FixtureRequest) -> None:
    """The guest mounts a fresh tmpfs on /tmp; a venv there must still run (issue 15, item 5)."""
    import venv

    import shutil
    import tempfile

    root = Path(tempfile.mkdtemp(prefix="hil-venv-", dir="/tmp"))
    request.addfinalizer(lambda: shutil.rmtree(root, ignore_errors=True))
    venv.create(root / "v", with_pip=False)
    py = root / "v" / "bin" / "python"
    proc = subprocess.run([str(script_path()), str(py), "-c", "import sys; print(sys.prefix)"],
                          capture_output=True, text=True, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == f"{root / 'v'}\n"
    assert "replaces with a fresh tmpfs: mounting" in proc.stderr


@guest_only
@pytest.mark.usefixtures("whole_machine")   # not beside the vcan guest session
def test_run_in_guest_env_and_status() -> None:
    env = dict(os.environ, HIL_GUEST_TEST_VALUE="42")
    code = "import os, sys; sys.exit(0 if os.environ.get('HIL_GUEST_TEST_VALUE') == '42' else 7)"
    assert run_in_guest([sys.executable, "-c", code], env=env) == 0
    assert run_in_guest(["sh", "-c", "exit 5"]) == 5


def test_a_long_study_in_the_guest_gets_a_timeout_that_covers_it(monkeypatch: pytest.MonkeyPatch,
                                                                 tmp_path: Path) -> None:
    """hil soak / hil jitter re-run in the guest: its timeout (HIL_UML_TIMEOUT, default 1800 s)
    killed a 1 h soak half-way; it is now the run's length plus a margin, unless the user set it."""
    import hil.guest
    from hil.commands import _study

    seen: list[dict[str, str]] = []
    monkeypatch.setattr(hil.guest, "run_in_guest", lambda argv, env=None: seen.append(dict(env or {})) or 0)
    monkeypatch.setattr(hil.guest, "in_guest", lambda: False)
    monkeypatch.delenv("HIL_UML_TIMEOUT", raising=False)
    assert _study.run_elsewhere("soak", ["part-a"], "guest", lambda s: None, tmp_path, 3600.0) == 0
    assert int(seen[-1]["HIL_UML_TIMEOUT"]) == 3600 + _study.GUEST_MARGIN_S
    assert _study.run_elsewhere("soak", ["part-a"], "guest", lambda s: None, tmp_path, 10.0) == 0
    assert seen[-1]["HIL_UML_TIMEOUT"] == "1800"          # never below the default
    monkeypatch.setenv("HIL_UML_TIMEOUT", "99")
    assert _study.run_elsewhere("soak", ["part-a"], "guest", lambda s: None, tmp_path, 3600.0) == 0
    assert seen[-1]["HIL_UML_TIMEOUT"] == "99"            # the user's setting wins
