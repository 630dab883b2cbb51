"""The live view end to end: `hil control --rerun serve` and `hil demo --rerun serve` stream a
running loop to the Rerun web viewer on 127.0.0.1, and headless Chromium (logs.browser) shows
its plots while the loop still runs.  The buses are python-can udp_multicast in a private network
namespace (root; this kernel has no vcan): for hil control everything runs inside it, for hil demo
the viewer runs on the host and the namespace reaches it through hil.relay.  Plus the relay and
the demo's refusal of a live viewer in the guest, without a browser."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hil.relay import tcp_to_unix, unix_to_tcp

ROOT = Path(__file__).resolve().parent.parent
netns = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("ip") is None,
                           reason="needs root, unshare and ip for the private network namespace")
BLUE = (31, 119, 180)      # logs.rerun_view's first series colour (x1, x2, u, theta_f[0], ...)


def plotted_panels(png: bytes, rgb: tuple[int, int, int] = BLUE) -> list[int]:
    """Pixels of colour rgb (within 40 of it, summed over R, G, B) in each cell of a 3 x 2 grid
    below the viewer's top bar: where the six plot panels of the default view are.  The
    viewer's welcome page and loading screen have none (measured: 0 of 1400 x 880)."""
    import io

    import matplotlib.image as mpimg

    a = (mpimg.imread(io.BytesIO(png), format="png")[..., :3] * 255).astype(int)
    hit = np.abs(a - np.array(rgb)).sum(axis=-1) < 40
    h, w = hit.shape
    top, row = int(h * 0.08), int(h * 0.22)
    return [int(hit[top + i * row: top + (i + 1) * row, j * w // 2: (j + 1) * w // 2].sum())
            for i in range(3) for j in range(2)]


def shows_plots(png: bytes) -> bool:
    """At least three of the six panels have a blue series drawn in them (a line, not just a
    legend dot: more than 40 pixels)."""
    return sum(n > 40 for n in plotted_panels(png)) >= 3


# ------------------------------------------------------------------------------------- relay

def test_relay_carries_a_stream_both_ways_and_closes(tmp_path: Path) -> None:
    """TCP -> Unix socket -> TCP, as between the demo's namespace and the host (here both ends
    in one namespace): a server behind it answers each byte inverted, every byte crosses both
    relays both ways, and close() ends both at once (the accept threads do not linger)."""
    srv = socket.create_server(("127.0.0.1", 0))
    far = srv.getsockname()[1]

    def echo() -> None:
        conn, _ = srv.accept()
        with conn:
            while data := conn.recv(4096):
                conn.sendall(bytes(b ^ 0xFF for b in data))     # the far end's answer, not an echo
    threading.Thread(target=echo, daemon=True).start()
    with socket.socket() as probe:          # a free port for the near side
        probe.bind(("127.0.0.1", 0))
        near = probe.getsockname()[1]
    host = unix_to_tcp(str(tmp_path / "r.sock"), far)
    inside = tcp_to_unix(near, str(tmp_path / "r.sock"))
    try:
        with socket.create_connection(("127.0.0.1", near), timeout=10) as c:
            payload = bytes(range(256)) * 64
            c.sendall(payload)
            got = b""
            while len(got) < len(payload):
                got += c.recv(65536)
        assert got == bytes(b ^ 0xFF for b in payload)
        assert host.connections == inside.connections == 1
        assert host.bytes == inside.bytes == 2 * len(payload)
    finally:
        t0 = time.monotonic()
        inside.close()
        host.close()
        srv.close()
    assert time.monotonic() - t0 < 5.0, "close() waited for its accept thread"


# --------------------------------------------------------------------------------- demo guard

@pytest.mark.skipif(os.path.exists("/sys/class/net/vcan0"), reason="the fallback is used only without vcan0")
def test_demo_refuses_a_live_viewer_in_the_guest_before_anything_moves(capsys: pytest.CaptureFixture[str]) -> None:
    from hil.cli import main
    assert main(["demo", "--fallback", "guest", "--rerun", "serve", "--no-log"]) == 2
    err = capsys.readouterr().err
    assert "--rerun serve with --fallback guest: the guest cannot reach a viewer on this host" in err


# ------------------------------------------------------------------------------ end to end

def _read_until(log: Path, text: str, proc: subprocess.Popen[bytes], timeout_s: float) -> str:
    """The first line of log containing text; fails when proc exits first (hang detector)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for line in log.read_text(errors="replace").splitlines():
            if text in line:
                return line
        if proc.poll() is not None:
            pytest.fail(f"exited ({proc.returncode}) before printing {text!r}:\n{log.read_text()}")
        time.sleep(0.2)
    pytest.fail(f"no {text!r} within {timeout_s:.0f} s:\n{log.read_text()}")


@pytest.mark.slow
@netns
def test_live_view_of_hil_control_in_headless_chromium(tmp_path: Path, chromium: str) -> None:
    """In a private namespace: the emulator and `hil control --rerun serve` in lockstep (a 2000 s
    scenario: it outlasts the picture on a loaded machine; 200 s ended first once, with the vcan
    guest session beside it), Chromium on the printed URL; once the picture shows the plots the
    controller is stopped with SIGINT, as a user would."""
    body = tmp_path / "body.py"
    out = tmp_path / "out.json"
    body.write_text(textwrap.dedent(f"""
        import json, re, signal, sys, time
        from pathlib import Path
        sys.path.insert(0, {str(ROOT)!r})
        from hil.bench import MULTICAST_BUS, run_pair
        from logs.browser import screenshot_page
        sys.path.insert(0, {str(ROOT / "tests")!r})
        from test_live_view import shows_plots, _read_until

        work = Path({str(tmp_path)!r})
        seen = {{}}

        def shoot(emu, ctl):
            line = _read_until(work / "case0-lockstep-controller.log", "live view at", ctl, 300)
            seen["url"] = re.search(r"http://\\S+", line).group(0)
            png = screenshot_page(seen["url"], work / "control.png", timeout_s=300, until=shows_plots)
            seen["running_after_picture"] = ctl.poll() is None
            ctl.send_signal(signal.SIGINT)

        pair = run_pair(["part-a", "--set", "duration_s=2000"], 0, "lockstep", MULTICAST_BUS, work,
                        controller_args=["--rerun", "serve", "--no-log"], while_running=shoot)
        seen["controller_rc"] = pair.controller_rc
        seen["controller_log"] = pair.controller_log
        Path({str(out)!r}).write_text(json.dumps(seen))
    """))
    script = 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec "$@"'
    r = subprocess.run(["unshare", "--net", "--", "sh", "-c", script, "netns", sys.executable, str(body)],
                       capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert r.returncode == 0 and out.exists(), r.stdout + r.stderr
    seen = json.loads(out.read_text())
    assert seen["url"].startswith("http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876")
    assert seen["running_after_picture"], "the controller had ended: the picture is not of a live run"
    png = (tmp_path / "control.png").read_bytes()
    assert shows_plots(png), plotted_panels(png)
    assert seen["controller_rc"] == 0 and "stopped by SIGINT" in seen["controller_log"], seen["controller_log"]


@pytest.mark.slow
@netns
@pytest.mark.skipif(os.path.exists("/sys/class/net/vcan0"), reason="the namespace fallback is used only without vcan0")
def test_live_view_of_hil_demo_from_the_namespace_in_headless_chromium(tmp_path: Path, chromium: str) -> None:
    """`hil demo --fallback netns --rerun serve` on the host: the web viewer runs here, the demo
    in its namespace, and the host's Chromium shows the plots streamed through hil.relay while
    the demo runs; Ctrl-C (SIGINT to its process group) then ends it without a traceback and
    leaves none of its processes behind (within 60 s: a hang detector)."""
    log = tmp_path / "demo.log"
    with open(log, "wb") as f:
        p = subprocess.Popen([sys.executable, "-m", "hil", "demo", "--fallback", "netns", "--mode", "lockstep",
                              "--rerun", "serve", "--no-log", "--set", "duration_s=200"],
                             stdout=f, stderr=subprocess.STDOUT, cwd=tmp_path, start_new_session=True,
                             # Ctrl-C reaches it even when this suite was started in the background
                             # (which starts it with SIGINT ignored, and a child inherits that)
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        line = _read_until(log, "hil demo: live view at ", p, 300)
        url = line.split("live view at ", 1)[1].strip()
        png = (tmp_path / "demo.png")
        from logs.browser import screenshot_page
        shot = screenshot_page(url, png, timeout_s=300, until=shows_plots)
        assert p.poll() is None, "the demo had ended: the picture is not of a live run"
        assert "over CAN, lockstep" in log.read_text()
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGINT)
        try:
            p.wait(120)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    text = log.read_text()
    assert shows_plots(shot), plotted_panels(shot)
    assert "hil demo: interrupted" in text and "Traceback" not in text, text[-3000:]
    deadline = time.monotonic() + 60     # its children end on the same SIGINT, a moment later
    while (left := subprocess.run(["pgrep", "-g", str(p.pid)], capture_output=True,
                                  text=True).stdout.split()) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not left, f"processes of the demo still running 60 s after Ctrl-C: {left}"
