"""Pictures of the Rerun web viewer in headless Chromium, as a user's browser shows it.

    from logs.browser import screenshot_page
    png = screenshot_page("http://127.0.0.1:9090/?url=...", "view.png")   # bytes, also written

Chromium runs headless with its software rasteriser (SwiftShader: no GPU, no display) and is
driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``: JSON messages ending
in NUL on file descriptors 3 and 4), so nothing listens on a port and no client library is
needed.  The web viewer draws into a canvas once its WebAssembly has started and then fetches
the recording; a picture is kept once the page has a canvas and two pictures in a row, taken
``settle_s`` apart, are the same (as ``logs.review.screenshot`` does for the native viewer).
The browser is a process we started, ended by its PID.  Chromium: Debian's ``chromium``
(``make view-tools`` installs it as root), or the binary named by ``HIL_CHROMIUM``.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import tempfile
import time
from pathlib import Path
from collections.abc import Callable
from typing import Any

from controller.errors import HilError

# Debian's /usr/bin/chromium is a shell wrapper that does not keep descriptors 3 and 4 open:
# the binary behind it is used when it is there.
CANDIDATES = ("/usr/lib/chromium/chromium", "chromium", "chromium-browser", "google-chrome")


def chromium_binary() -> str | None:
    """The Chromium to run: $HIL_CHROMIUM, else the first of CANDIDATES found, else None."""
    env = os.environ.get("HIL_CHROMIUM")
    if env:
        return shutil.which(env) or env
    for c in CANDIDATES:
        path = c if os.path.isabs(c) and os.access(c, os.X_OK) else shutil.which(c)
        if path:
            return path
    return None


class _DevTools:
    """One Chromium process and its DevTools pipe (requests answered in order of their id)."""

    def __init__(self, binary: str, size: tuple[int, int], profile: str) -> None:
        to_browser, self._w = os.pipe()       # the browser reads its commands on its descriptor 3
        self._r, from_browser = os.pipe()     # and writes its answers on its descriptor 4
        argv = [binary, "--headless=new", "--remote-debugging-pipe", "--no-first-run",
                "--no-default-browser-check", f"--user-data-dir={profile}",
                f"--window-size={size[0]},{size[1]}", "--hide-scrollbars", "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader", "--disable-dev-shm-usage",
                # loopback only: every other host goes to a closed local port, nothing is resolved
                "--proxy-server=127.0.0.1:9", "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
                "--disable-background-networking", "--disable-component-update", "--no-pings",
                *(("--no-sandbox",) if os.geteuid() == 0 else ()), "about:blank"]
        # posix_spawn, not fork + preexec_fn (unsafe beside threads); its dup2 clears close-on-exec
        # (keep3/keep4: copies, so that 3 and 4 are never the source of another dup2)
        keep3, keep4 = os.dup(to_browser), os.dup(from_browser)
        try:
            self.pid = os.posix_spawn(argv[0], argv, dict(os.environ), file_actions=[
                (os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0),
                (os.POSIX_SPAWN_OPEN, 1, os.devnull, os.O_WRONLY, 0),
                (os.POSIX_SPAWN_OPEN, 2, os.devnull, os.O_WRONLY, 0),
                (os.POSIX_SPAWN_DUP2, keep3, 3), (os.POSIX_SPAWN_DUP2, keep4, 4)],
                setpgroup=0)      # its own process group: its helper processes end with it
        finally:
            for fd in (to_browser, from_browser, keep3, keep4):
                os.close(fd)
        self.status: int | None = None
        self._buf = b""
        self._id = 0

    def call(self, method: str, params: dict[str, Any] | None = None, session: str | None = None,
             timeout_s: float = 60.0) -> dict[str, Any]:
        import select

        self._id += 1
        msg: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if session is not None:
            msg["sessionId"] = session
        try:
            os.write(self._w, json.dumps(msg).encode() + b"\0")
        except BrokenPipeError:
            raise HilError(f"headless Chromium exited (status {self.poll()})") from None
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\0" not in self._buf:
                left = deadline - time.monotonic()
                if left <= 0 or not select.select([self._r], [], [], left)[0]:
                    raise HilError(f"headless Chromium did not answer {method} within {timeout_s:.0f} s")
                chunk = os.read(self._r, 1 << 20)
                if not chunk:
                    raise HilError(f"headless Chromium exited (status {self.poll()}) during {method}")
                self._buf += chunk
            raw, self._buf = self._buf.split(b"\0", 1)
            reply = json.loads(raw)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise HilError(f"headless Chromium: {method} failed: {reply['error'].get('message')}")
                result: dict[str, Any] = reply.get("result", {})
                return result

    def poll(self) -> int | None:
        """Its exit status once it has exited, else None."""
        if self.status is None:
            pid, st = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.status = os.waitstatus_to_exitcode(st)
        return self.status

    def close(self) -> None:
        for fd in (self._w, self._r):
            try:
                os.close(fd)
            except OSError:
                pass
        # the whole group: the browser and its helpers, which write to the profile until they
        # exit. SIGTERM; SIGKILL after 10 s; returns when none of them is left.
        try:
            os.killpg(self.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        deadline = time.monotonic() + 10.0
        while True:
            self.poll()         # reap the browser itself (an unreaped leader keeps the group)
            try:
                os.killpg(self.pid, signal.SIGKILL if time.monotonic() > deadline else 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)


def screenshot_page(url: str, png: str | Path | None = None, *, size: tuple[int, int] = (1400, 880),
                    timeout_s: float = 120.0, settle_s: float = 2.0,
                    until: Callable[[bytes], bool] | None = None) -> bytes:
    """A PNG of url as headless Chromium shows it, written to png when given.  Pictures are taken
    every settle_s once the page has a canvas; the one kept is the first for which until(picture)
    is true (by default: the same as the one before, a page that has settled; a live view never
    settles, so its callers say what they wait for).  HilError when Chromium is missing or exits,
    or when no picture satisfies until within timeout_s (the last one is still written to png)."""
    binary = chromium_binary()
    if binary is None:
        raise HilError("no Chromium found for the headless screenshot (apt-get install chromium, "
                       "as root: make view-tools; or set HIL_CHROMIUM to its binary)")
    shots: list[bytes] = []

    def done() -> bool:
        if until is not None:
            return until(shots[-1])
        return len(shots) >= 2 and shots[-1] == shots[-2]

    def keep(picture: bytes) -> None:
        if png is not None:
            Path(png).parent.mkdir(parents=True, exist_ok=True)
            Path(png).write_bytes(picture)

    # (ignore_cleanup_errors: a profile file written as the last helper exits must not turn a
    # picture that was taken into an error)
    with tempfile.TemporaryDirectory(prefix="hil-chromium-", ignore_cleanup_errors=True) as profile:
        dt = _DevTools(binary, size, profile)
        try:
            target = dt.call("Target.createTarget", {"url": url})["targetId"]
            session = dt.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
            deadline = time.monotonic() + timeout_s
            while True:
                time.sleep(settle_s)
                canvas = dt.call("Runtime.evaluate", {"expression": "document.querySelectorAll('canvas').length",
                                                      "returnByValue": True}, session)
                if canvas.get("result", {}).get("value"):
                    shot = dt.call("Page.captureScreenshot", {"format": "png"}, session)["data"]
                    shots.append(base64.b64decode(shot))
                    if done():
                        break
                if time.monotonic() > deadline:
                    if shots:
                        keep(shots[-1])
                    what = "drew a canvas" if not shots else "settled" if until is None else "showed what was waited for"
                    raise HilError(f"headless Chromium: {url} never {what} within {timeout_s:.0f} s"
                                   + (f" (last picture: {png})" if shots and png is not None else ""))
        finally:
            dt.close()
    keep(shots[-1])
    return shots[-1]
