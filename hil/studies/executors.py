"""Where many independent tasks run: in this process, on a local process pool, or on Ray.

Every executor offers one call, imap(fn, items) -> iterator of (index, result) in the order
tasks finish, and map(fn, items) -> results in item order.  fn must be a module-level
function (it is pickled to the workers) and pure in what it returns: the same item gives
the same result on any executor, so a sweep's rows do not depend on where they ran.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, Protocol

from hil.errors import ConfigError, HilError

EXECUTORS = ("local", "ray", "serial")
RAY_INSTALL_HINT = "pip install 'hil[ray]' (or pip install ray)"


class Executor(Protocol):
    name: str
    workers: int

    def imap(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[tuple[int, Any]]: ...

    def close(self) -> None: ...


def map_ordered(executor: Executor, fn: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
    """fn over items on executor, results in item order."""
    out: list[Any] = [None] * len(items)
    for i, r in executor.imap(fn, items):
        out[i] = r
    return out


class SerialExecutor:
    """In this process, one task after the other (the reference the others are measured against)."""

    name = "serial"
    workers = 1

    def imap(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        for i, item in enumerate(items):
            yield i, fn(item)

    def close(self) -> None:
        pass


class LocalPool:
    """A pool of worker processes on this machine (fork where available), default one per core.

    At most 2 tasks per worker are in flight, so a stopped sweep leaves little work started
    and results stream back as they finish.
    """

    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        n = default_workers() if workers is None else workers
        if n < 1:
            raise ConfigError(f"--jobs must be >= 1, got {n}")
        self.workers = n
        methods = multiprocessing.get_all_start_methods()
        ctx = multiprocessing.get_context("fork" if "fork" in methods else None)
        self._pool = ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_worker_init)

    def imap(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        pending: dict[Future[Any], int] = {}
        nxt = 0
        try:
            while nxt < len(items) or pending:
                while nxt < len(items) and len(pending) < 2 * self.workers:
                    pending[self._pool.submit(fn, items[nxt])] = nxt
                    nxt += 1
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    yield pending.pop(fut), fut.result()
        finally:
            for fut in pending:
                fut.cancel()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def _worker_init() -> None:
    """Pool workers leave Ctrl-C and SIGTERM to the main process, which stops them in order."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class RayExecutor:
    """Tasks on Ray: a local Ray started here (loopback only, no dashboard, no usage report)
    when address is None, else the existing cluster at address ('auto' or 'ray://HOST:PORT')."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None) -> None:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")   # never report usage anywhere
        try:
            import ray
        except ImportError:
            raise HilError(f"--executor ray needs Ray, which is not installed: {RAY_INSTALL_HINT}") from None
        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                  "configure_logging": False}
            if address is None:
                kw.update(num_cpus=default_workers() if workers is None else workers,
                          _node_ip_address="127.0.0.1")
            try:
                ray.init(address=address, **kw)
            except Exception as e:   # noqa: BLE001 - Ray raises bare Exception when a local node fails to start
                where = f"--ray-address {address}: cannot connect to Ray" if address else "cannot start a local Ray"
                raise HilError(f"{where}: {e}") from None
            self._started = True
        self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._remote: dict[Callable[[Any], Any], Any] = {}

    def imap(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        ray = self._ray
        remote = self._remote.get(fn)
        if remote is None:
            remote = self._remote[fn] = ray.remote(num_cpus=1, max_retries=0)(fn)
        refs: dict[Any, int] = {}
        nxt = 0
        window = 2 * self.workers
        try:
            while nxt < len(items) or refs:
                while nxt < len(items) and len(refs) < window:
                    refs[remote.remote(items[nxt])] = nxt
                    nxt += 1
                done, _ = ray.wait(list(refs), num_returns=1)
                for ref in done:
                    yield refs.pop(ref), ray.get(ref)
        finally:
            for ref in refs:
                ray.cancel(ref)

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()


def default_workers() -> int:
    """One worker per core this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def make_executor(kind: str, workers: int | None = None, ray_address: str | None = None) -> Executor:
    """The executor named kind ('local', 'ray', 'serial'); a bad choice is a ConfigError."""
    if ray_address is not None and kind != "ray":
        raise ConfigError(f"--ray-address needs --executor ray, got --executor {kind}")
    if kind == "local":
        return LocalPool(workers)
    if kind == "ray":
        if workers is not None and workers < 1:
            raise ConfigError(f"--jobs must be >= 1, got {workers}")
        return RayExecutor(ray_address, workers)
    if kind == "serial":
        return SerialExecutor()
    raise ConfigError(f"--executor must be one of {', '.join(EXECUTORS)}, got {kind!r}")
