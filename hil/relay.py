"""A loopback TCP port carried from one network namespace to another through a Unix socket.

A private network namespace (``unshare --net``: the demo's udp_multicast fallback) has its own
loopback, so a viewer on the host's 127.0.0.1 cannot be reached from inside it.  The file system
is shared, so a Unix socket in a directory both see carries the bytes:

    host:       unix_to_tcp(path, 9876)    # accepts on path, connects to the host's 127.0.0.1:9876
    namespace:  tcp_to_unix(9876, path)    # accepts on the namespace's 127.0.0.1:9876, connects to path

A Relay accepts connections on a thread and copies bytes both ways, one thread per direction,
until either side closes; ``close()`` ends it.  It knows nothing of what it carries (here the
Rerun SDK's gRPC stream to the viewer).  Nothing but loopback and the socket file is used.
"""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Callable

ENV = "HIL_RERUN_RELAY"     # PATH:PORT, set for a process in the namespace (hil demo's netns re-run)


class Relay:
    def __init__(self, listener: socket.socket, connect: Callable[[], socket.socket]) -> None:
        self._listener = listener
        self._connect = connect
        self._open: set[socket.socket] = set()
        self._lock = threading.Lock()
        self.connections = 0
        self.bytes = 0
        self._thread = threading.Thread(target=self._accept, name="hil-relay", daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while True:
            try:
                a, _ = self._listener.accept()
            except OSError:         # closed
                return
            try:
                b = self._connect()
            except OSError:
                a.close()
                continue
            with self._lock:
                self._open |= {a, b}
                self.connections += 1
            for src, dst in ((a, b), (b, a)):
                threading.Thread(target=self._pump, args=(src, dst), name="hil-relay-pump",
                                 daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(1 << 16):
                with self._lock:        # counted before it is passed on: a reader that has a
                    self.bytes += len(data)     # byte knows every relay before it counted it
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):        # one side ended: end the pair (the other pump sees it)
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def close(self) -> None:
        try:        # shutdown wakes the accept() of the thread (close alone does not, on Linux)
            self._listener.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._listener.close()
        with self._lock:
            for s in self._open:
                s.close()
            self._open.clear()
        self._thread.join(5.0)


def _loopback(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=10.0)
    s.settimeout(None)          # the stream may be idle for long
    return s


def _unix(path: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(path)
    return s


def unix_to_tcp(path: str, port: int) -> Relay:
    """Accept on the Unix socket path (created here; removed first if stale), connect each to
    127.0.0.1:port of this namespace."""
    if os.path.exists(path):
        os.unlink(path)
    ls = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    ls.bind(path)
    ls.listen(16)
    return Relay(ls, lambda: _loopback(port))


def tcp_to_unix(port: int, path: str) -> Relay:
    """Accept on 127.0.0.1:port of this namespace, connect each to the Unix socket path."""
    ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    ls.bind(("127.0.0.1", port))
    ls.listen(16)
    return Relay(ls, lambda: _unix(path))


def from_env() -> Relay | None:
    """The namespace side named by $HIL_RERUN_RELAY (PATH:PORT), or None when it is not set."""
    spec = os.environ.get(ENV)
    if not spec:
        return None
    path, _, port = spec.rpartition(":")
    if not path or not port.isdigit():
        raise ValueError(f"{ENV} must be PATH:PORT, got {spec!r}")
    return tcp_to_unix(int(port), path)
