"""Background load for a timing study: ``--load cpu|memory|io|network``.

stress-ng when it is installed (Debian's package; make setup installs it where it can),
else a built-in generator of the same kind in child processes. Network load is UDP to
127.0.0.1 only (loopback of this process's namespace: inside 'hil jitter''s private
namespace when it runs there). Every generator stops when the study ends (SIGTERM to the
process group it started, by PID) and at the latest after its own timeout.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from enum import Enum

LOAD_BYTES = 256 << 20


class Load(Enum):
    CPU = "cpu"
    MEMORY = "memory"
    IO = "io"
    NETWORK = "network"


def stress_ng_argv(kind: Load, workers: int, timeout_s: int, tmp: str) -> list[str] | None:
    exe = shutil.which("stress-ng")
    if exe is None:
        return None
    base = [exe, "--quiet", "--timeout", f"{timeout_s}s", "--temp-path", tmp]
    return base + {
        Load.CPU: ["--cpu", str(workers)],
        Load.MEMORY: ["--vm", str(workers), "--vm-bytes", str(LOAD_BYTES)],
        Load.IO: ["--hdd", str(workers), "--hdd-bytes", str(64 << 20)],
        Load.NETWORK: ["--udp", str(workers), "--udp-if", "lo"],
    }[kind]


class LoadGenerator:
    """Start with ``with LoadGenerator(kind, workers, timeout_s):``; ``.how`` says what runs."""

    def __init__(self, kind: Load, workers: int | None = None, timeout_s: int = 7200) -> None:
        self.kind = kind
        self.workers = workers or len(os.sched_getaffinity(0))
        self.timeout_s = timeout_s
        self.tmp = tempfile.mkdtemp(prefix="hil-load-")
        self.procs: list[subprocess.Popen[bytes]] = []
        argv = stress_ng_argv(kind, self.workers, timeout_s, self.tmp)
        if argv is not None:
            self.how = f"stress-ng {' '.join(argv[1:])}"
            self._argvs = [argv]
        else:
            self.how = (f"built-in {kind.value} generator, {self.workers} process(es) "
                        "(stress-ng is not installed: apt-get install stress-ng)")
            self._argvs = [[sys.executable, "-m", "hil.studies.load", kind.value, self.tmp,
                            str(timeout_s)] for _ in range(self.workers)]

    def __enter__(self) -> LoadGenerator:
        for argv in self._argvs:
            self.procs.append(subprocess.Popen(argv, stdout=subprocess.DEVNULL,
                                               stderr=subprocess.DEVNULL, start_new_session=True))
        time.sleep(0.5)      # let the load ramp up before the first stage
        return self

    def __exit__(self, *exc: object) -> None:
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)   # its own session: stress-ng and its workers
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        shutil.rmtree(self.tmp, ignore_errors=True)


def _generate(kind: Load, tmp: str, until: float) -> None:
    if kind is Load.CPU:
        x = 0
        while time.monotonic() < until:
            for i in range(100_000):
                x ^= i * i
    elif kind is Load.MEMORY:
        while time.monotonic() < until:
            b = bytearray(LOAD_BYTES)
            for i in range(0, len(b), 4096):
                b[i] = 1
            del b
    elif kind is Load.IO:
        path = os.path.join(tmp, f"io-{os.getpid()}")
        block = os.urandom(1 << 20)
        while time.monotonic() < until:
            with open(path, "wb") as f:
                for _ in range(16):
                    f.write(block)
                f.flush()
                os.fsync(f.fileno())
    else:
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        addr = rx.getsockname()
        payload = b"\0" * 1024
        while time.monotonic() < until:
            for _ in range(64):
                tx.sendto(payload, addr)
            try:
                while True:
                    rx.recv(2048)
            except BlockingIOError:
                pass


if __name__ == "__main__":
    _generate(Load(sys.argv[1]), sys.argv[2], time.monotonic() + float(sys.argv[3]))
