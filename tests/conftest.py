"""Shared fixtures, and how tests marked ``vcan`` get a real SocketCAN stack.

vcan tests (marker ``vcan``) need SocketCAN's vcan0:

* on a host whose kernel has vcan0, and inside the project's User-Mode-Linux guest
  (HIL_GUEST=uml), they run here as usual;
* on a host without vcan0 (this kernel has no CONFIG_CAN), every selected vcan test is
  replaced by a stand-in with the same node id. Once collection is done the guest boots
  (hil/guest/vcan-guest) and runs all selected vcan tests there in one pytest session
  (``python -m pytest -p no:cacheprovider NODEIDS``) in the background, while the host tests
  run; the stand-ins run last and each reports its own test's outcome from that session: pass,
  fail (with the guest's traceback and output) or skip. So ``pytest -q`` here runs every vcan
  test, each reported under its own name, for the price of one guest boot, beside the host
  tests (an xdist worker boots it at its first stand-in instead). The guest is pinned to one
  host CPU and runs at nice -20 there (see hil.guest.priority_prefix), so a CPU hog on every
  core cannot starve its real-time loops; while it runs the host tests keep off that CPU.
* when the guest cannot run (it could not boot, or timed out), the vcan tests are skipped
  with the reason — or fail when HIL_REQUIRE_VCAN=1 (set by .ci/run): missing vcan is then
  a failure, not a skip. HIL_VCAN_GUEST=0 turns the guest off (vcan tests skip or fail).

The ``virtual_bus`` fixture opens python-can ``virtual`` transports on a channel private to
the test and fails the test if any bus it opened was left open (python-can's own leak
check: a virtual channel disappears from ``can.interfaces.virtual.channels`` only when its
last bus is shut down).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hil  # noqa: F401  - before numpy loads: one BLAS thread per process (hil/__init__.py)
import pytest
from hypothesis import HealthCheck, settings

# Property tests have no time bound: hypothesis' default 200 ms deadline per example is a
# timing assertion, and on a loaded machine it fails tests whose logic is right (measured: one
# codec example took 856 ms with a CPU hog on both cores). too_slow is the same check for
# generating data.
settings.register_profile("hil", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("hil")
pytest.register_assert_rewrite("pair_checks")   # its checks explain a failure as a test's do

ROOT = Path(__file__).resolve().parent.parent
RESULTS_ENV = "HIL_VCAN_RESULTS"     # the guest session writes its reports here (JSON lines)
_TICK = " tests done in the guest after "   # the guest session's progress lines
GUEST_TIMEOUT_S = 1800   # the whole guest session (every vcan test, one after the other); a hang ends here


def _require_vcan() -> bool:
    return os.environ.get("HIL_REQUIRE_VCAN") == "1"


def _vcan_here() -> bool:
    return os.path.exists("/sys/class/net/vcan0")


def _use_guest() -> bool:
    return (not _vcan_here() and os.environ.get("HIL_GUEST") != "uml"
            and os.environ.get("HIL_VCAN_GUEST", "1") != "0")


# ----------------------------------------------------------------------------------- vcan

class GuestRun:
    """The one guest session of this pytest run: nodeid -> outcome."""

    def __init__(self) -> None:
        self.done = False
        self.results: dict[str, dict[str, Any]] = {}
        self.error: str | None = None
        self.output = ""
        self.seconds = 0.0
        self.priority = ""
        self._thread: threading.Thread | None = None     # the background session (start)
        self._proc: subprocess.Popen[bytes] | None = None
        self._lines: list[str] = []                        # its progress lines, not said yet
        self._affinity: set[int] | None = None             # this thread's CPUs before _fence

    def start(self, nodeids: list[str]) -> None:
        """Run nodeids in one guest session in the background; wait() collects the outcome."""
        self.done = True
        # the environment as it is now: the host tests that run meanwhile may change os.environ
        self._thread = threading.Thread(target=self.run, args=(nodeids, self._lines.append, dict(os.environ)),
                                        name="vcan-guest", daemon=True)
        self._thread.start()
        self._fence()

    def _fence(self) -> None:
        """While the guest runs, the host tests (this thread and all it starts) keep off its CPU
        (vcan-guest's HIL_UML_CPU: auto = the last one): beside it, host tests at SCHED_FIFO or just
        busy stalled its real-time pairs (an emulator tick 102 ms late tripped a 100 ms watchdog)."""
        want = os.environ.get("HIL_UML_CPU", "auto")
        cpus = os.sched_getaffinity(0)
        guest = max(cpus) if want == "auto" else int(want) if want.isdigit() else None
        if guest is not None and cpus - {guest}:
            self._affinity = cpus
            os.sched_setaffinity(0, cpus - {guest})

    def _unfence(self) -> None:
        if self._affinity is not None:
            os.sched_setaffinity(0, self._affinity)
            self._affinity = None

    def wait(self, say: Callable[[str], None]) -> None:
        """Until the background session ends; its progress lines go to say() meanwhile."""
        while True:
            alive = self._thread is not None and self._thread.is_alive()
            backlog, self._lines[:] = self._lines[:], []
            for i, line in enumerate(backlog):     # of a backlog's progress lines, the newest
                if not (_TICK in line and any(_TICK in later for later in backlog[i + 1:])):
                    say(line)
            if not alive:
                self._unfence()
                return
            self._thread.join(1.0)    # type: ignore[union-attr]

    def stop(self) -> None:
        """A session that ends before its stand-ins ran (-x, an error): stop the background guest
        (SIGTERM: vcan-guest stops the UML process tree), so none outlives the run."""
        thread, proc = self._thread, self._proc
        if thread is not None and thread.is_alive() and proc is not None and proc.poll() is None:
            proc.terminate()
            thread.join(120)
        self._unfence()

    def run(self, nodeids: list[str], say: Callable[[str], None] = lambda line: None,
            environ: dict[str, str] | None = None) -> None:
        """Run nodeids in one guest session; say(line) gets its progress (start, tests done)."""
        self.done = True
        from hil.guest import priority_prefix, script_path

        script = script_path()
        if not script.is_file():
            self.error = f"no guest harness at {script}"
            return
        with tempfile.TemporaryDirectory(prefix="hil-vcan-") as tmp:
            # The guest's /tmp is its own: mount this directory read-write in it (--rw).
            results = Path(tmp) / "results.jsonl"
            log = Path(tmp) / "guest.log"
            env = dict(os.environ if environ is None else environ, **{RESULTS_ENV: str(results)})
            env.setdefault("HIL_UML_TIMEOUT", str(GUEST_TIMEOUT_S))
            prio = priority_prefix()
            self.priority = " ".join(prio) or "normal priority"
            argv = [*prio, "bash", str(script), "--rw", tmp, "--", sys.executable, "-m", "pytest", "-q",
                    "-p", "no:cacheprovider", "-o", "addopts=", "--rootdir", str(ROOT),
                    *nodeids]
            t0 = time.perf_counter()
            cache = Path(env.get("HIL_CACHE") or Path.home() / ".cache" / "hil") / "uml" / "ready"
            say(f"vcan: booting the User-Mode-Linux guest for {len(nodeids)} vcan tests ({self.priority})"
                + ("" if cache.exists() else "; first run: downloading about 38 MB (user-mode-linux, libc6) "
                   "from the Debian mirror of this machine's apt sources"))
            stop = threading.Event()

            def ticker() -> None:      # tests done so far, from the guest's reports
                while not stop.wait(15.0):
                    done = 0
                    if results.exists():
                        done = len({ln.split('"nodeid": ', 1)[1].split(", ", 1)[0]
                                    for ln in results.read_text().splitlines() if '"nodeid": ' in ln})
                    say(f"vcan: {done} of {len(nodeids)}{_TICK}"
                        f"{time.perf_counter() - t0:.0f} s")
            tick = threading.Thread(target=ticker, daemon=True)
            tick.start()
            try:
                with open(log, "wb") as out:
                    self._proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
                                                  stdin=subprocess.DEVNULL)
                    rc = self._proc.wait()
            finally:
                stop.set()
                tick.join()
            self.seconds = time.perf_counter() - t0
            say(f"vcan: guest session done in {self.seconds:.0f} s")
            self.output = log.read_text(errors="replace")
            if results.exists():
                for line in results.read_text().splitlines():
                    rep = json.loads(line)
                    cur = self.results.setdefault(rep["nodeid"], {"outcome": "passed",
                                                                  "longrepr": "", "sections": ""})
                    if rep["outcome"] == "failed":
                        cur["outcome"] = "failed"
                        cur["longrepr"] += f"[{rep['when']}] {rep['longrepr']}\n"
                    elif rep["outcome"] == "skipped" and cur["outcome"] == "passed":
                        cur["outcome"] = "skipped"
                        cur["longrepr"] = rep["longrepr"]
                    if rep.get("sections"):
                        cur["sections"] += rep["sections"]
            if rc in (124, 125) or not self.results:
                tail = "\n".join(self.output.splitlines()[-25:])
                self.error = (f"the vcan guest could not run the tests (vcan-guest exit status "
                              f"{rc}; HIL_UML_TIMEOUT={env['HIL_UML_TIMEOUT']} s):\n{tail}")


_GUEST = GuestRun()


class GuestFailure(Exception):
    """A vcan test failed inside the guest; its text is the guest's report."""


class VcanGuestItem(pytest.Item):
    """Stands in on the host for a vcan test that runs in the guest session."""

    def __init__(self, *, original: pytest.Item, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.original_location = original.location
        # the test's own markers (-m selects on them), not those that act on the host run
        for mark in original.own_markers:
            if mark.name not in ("skip", "skipif", "xfail", "usefixtures", "parametrize",
                                 "filterwarnings"):
                self.own_markers.append(mark)
                self.keywords[mark.name] = mark

    def runtest(self) -> None:
        if not _GUEST.done:        # an xdist worker: its first stand-in boots the guest
            ids = [it.nodeid for it in self.session.items if isinstance(it, VcanGuestItem)]
            _GUEST.run(ids, say=self._say)
        _GUEST.wait(self._say)
        if _GUEST.error is not None and self.nodeid not in _GUEST.results:
            self._missing(_GUEST.error)
        res = _GUEST.results.get(self.nodeid)
        if res is None:
            self._missing("the guest session did not report this test:\n"
                          + "\n".join(_GUEST.output.splitlines()[-25:]))
            return
        if res["sections"]:
            self.add_report_section("call", "guest", res["sections"])
        if res["outcome"] == "failed":
            raise GuestFailure(res["longrepr"])
        if res["outcome"] == "skipped":
            pytest.skip(f"(in the vcan guest) {res['longrepr']}")

    def _say(self, line: str) -> None:
        """A line on the terminal now, past pytest's output capture (as live logging does)."""
        tr = self.config.pluginmanager.getplugin("terminalreporter")
        capman = self.config.pluginmanager.getplugin("capturemanager")
        if tr is None or self.config.option.verbose < -1:       # -qq: quiet
            return
        with capman.global_and_fixture_disabled() if capman else contextlib.nullcontext():
            tr.write_line(line)

    def _missing(self, why: str) -> None:
        if _require_vcan():
            pytest.fail(f"HIL_REQUIRE_VCAN=1 and no vcan: {why}", pytrace=False)
        pytest.skip(f"no vcan0 on this kernel and {why}")

    def repr_failure(self, excinfo: pytest.ExceptionInfo[BaseException], style: Any = None) -> str:
        if isinstance(excinfo.value, GuestFailure):
            return f"failed inside the vcan guest (hil/guest/vcan-guest):\n{excinfo.value}"
        return str(super().repr_failure(excinfo))

    def reportinfo(self) -> tuple[Any, int | None, str]:
        path, lineno, name = self.original_location
        return self.path, lineno, f"{name} [in the vcan guest]"


@pytest.hookimpl(tryfirst=True)      # before -m deselects: the stand-ins carry the markers
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if not _use_guest():
        return
    for i, item in enumerate(items):
        if item.get_closest_marker("vcan") is not None:
            items[i] = VcanGuestItem.from_parent(item.parent, name=item.name, original=item)
            # booting the guest costs its session (100 s idle here): slow on this host, so
            # `make test-fast` (-m "not slow") leaves the guest out; with vcan0 they run there
            items[i].add_marker(pytest.mark.slow)
    # the stand-ins last, while the guest session runs the host tests do (pytest_collection_finish);
    # after them the tests that need the machine without it (fixture whole_machine)
    items.sort(key=lambda it: 2 if "whole_machine" in getattr(it, "fixturenames", ())
               else isinstance(it, VcanGuestItem))


def pytest_collection_finish(session: pytest.Session) -> None:
    """Boot the guest for the selected vcan tests now, in the background (not in an xdist worker,
    which does not know the other workers' share: its first stand-in boots one for its own)."""
    if session.config.option.collectonly or hasattr(session.config, "workerinput"):
        return
    ids = [it.nodeid for it in session.items if isinstance(it, VcanGuestItem)]
    if ids and not _GUEST.done:
        _GUEST.start(ids)
        tr = session.config.pluginmanager.getplugin("terminalreporter")
        if tr is not None and session.config.option.verbose >= -1:
            tr.write_line(f"vcan: {len(ids)} vcan tests run in a User-Mode-Linux guest in the background; "
                          "their results come last")


def pytest_sessionfinish(session: pytest.Session) -> None:
    _GUEST.stop()


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if _GUEST.done:
        terminalreporter.write_line(
            f"vcan guest: {len(_GUEST.results)} test(s) in one User-Mode-Linux session, "
            f"{_GUEST.seconds:.1f} s, at {_GUEST.priority} on the host")


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Inside the guest session: write each report for the host (see GuestRun)."""
    path = os.environ.get(RESULTS_ENV)
    if not path or os.environ.get("HIL_GUEST") != "uml":
        return
    if report.when != "call" and report.outcome == "passed":
        return
    longrepr = ""
    if report.outcome == "skipped" and isinstance(report.longrepr, tuple):
        longrepr = str(report.longrepr[2])
    elif report.longrepr is not None:
        longrepr = report.longreprtext
    # the test's output (its measured figures) for the host's report: all of it on failure,
    # what it printed on a pass (pytest -rA shows it)
    sections = "".join(f"--- {title} ---\n{text}\n" for title, text in report.sections
                       if report.outcome == "failed" or title == "Captured stdout call")
    with open(path, "a") as f:
        f.write(json.dumps({"nodeid": report.nodeid, "when": report.when,
                            "outcome": report.outcome, "longrepr": longrepr,
                            "sections": sections}) + "\n")


@pytest.fixture(scope="session", autouse=True)
def _work_in_a_tmp_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """Every test runs in a directory of pytest's tmp dirs, so whatever a command writes by
    default (runs/*.mcap, runs/compare, ...) never lands in the checkout."""
    old = Path.cwd()
    cwd = tmp_path_factory.mktemp("cwd")
    os.chdir(cwd)
    try:
        yield cwd
    finally:
        os.chdir(old)


@pytest.fixture
def whole_machine() -> None:
    """Wait until the vcan tests' guest session ended: every CPU is this test's again. Tests that
    use it (directly or through a fixture) run after that session: those that boot a guest of
    their own (two at once would time each other), those driving headless Chromium (beside the
    guest on a 2-core machine it was starved: a CDP call unanswered for 60 s, a picture taken
    after the run it was of had ended) and those that need every CPU (the host tests keep off
    the guest's while it runs)."""
    _GUEST.wait(lambda line: None)


@pytest.fixture
def chromium(whole_machine: None) -> str:
    """Headless Chromium's binary (logs.browser); else skip, or fail with HIL_REQUIRE_TOOLS=1
    (set by .ci/run, where `make test` installs it as root: make view-tools). After the vcan
    guest session (whole_machine)."""
    from logs.browser import chromium_binary
    binary = chromium_binary()
    if binary is None:
        if os.environ.get("HIL_REQUIRE_TOOLS") == "1":
            pytest.fail("HIL_REQUIRE_TOOLS=1 and no Chromium (make view-tools installs it as root)")
        pytest.skip("no Chromium here (apt-get install chromium; make view-tools does it as root)")
    return binary


@pytest.fixture
def vcan0() -> str:
    """'vcan0' when this kernel has it; else skip (or fail with HIL_REQUIRE_VCAN=1)."""
    if not _vcan_here():
        if _require_vcan():
            pytest.fail("HIL_REQUIRE_VCAN=1 and this kernel has no vcan0")
        pytest.skip("no vcan0 on this kernel (these tests run inside hil/guest/vcan-guest)")
    return "vcan0"


# ----------------------------------------------------------------------------------- virtual

@pytest.fixture
def virtual_bus() -> Iterator[Callable[..., Any]]:
    """open(channel=None, **kw) -> CanTransport on a python-can virtual channel private to the
    test; fails the test if a bus it opened is still open at the end."""
    import can.interfaces.virtual as virtual

    from hil.transport import BusSpec, open_bus

    default = f"hil-test-{uuid.uuid4().hex[:8]}"
    opened: list[Any] = []

    def open_(channel: str | None = None, **kw: Any) -> Any:
        t = open_bus(BusSpec("virtual", channel or default), **kw)
        opened.append(t)
        return t

    yield open_
    leaked = [t for t in opened if not t.bus._is_shutdown]
    channels = {t.spec.channel for t in opened}
    for t in leaked:
        t.close()
    assert not leaked, f"{len(leaked)} bus(es) left open: {[t.name for t in leaked]}"
    still = channels & set(virtual.channels)
    assert not still, f"virtual channel(s) still in use after the test: {sorted(still)}"


# ----------------------------------------------------------------------------------- processes

@dataclass
class Child:
    """A forked process running ``hil.cli.main(argv)``: a separate OS process that shares
    nothing with the test but what it inherited at fork time (no interpreter start-up cost)."""

    pid: int
    argv: list[str]
    log: Path
    rc: int | None = None

    def wait(self, timeout_s: float) -> int:
        deadline = time.monotonic() + timeout_s
        while self.rc is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.rc = os.waitstatus_to_exitcode(status)
                break
            if time.monotonic() > deadline:
                raise TimeoutError(f"hil {' '.join(self.argv)} still running after {timeout_s} s;"
                                   f" output:\n{self.output()}")
            time.sleep(0.01)
        return self.rc

    def signal(self, sig: int) -> None:
        if self.rc is None:
            os.kill(self.pid, sig)

    def output(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def kill(self) -> None:
        if self.rc is None:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.wait(10)


@pytest.fixture
def spawn(tmp_path: Path) -> Iterator[Callable[..., Child]]:
    """spawn(*argv) -> Child running ``hil argv...`` in a forked process; all are reaped."""
    children: list[Child] = []

    def spawn_(*argv: str, name: str | None = None) -> Child:
        from hil.cli import main

        log = tmp_path / f"{name or argv[0]}-{len(children)}.log"
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # child
            rc = 70
            try:
                # a test process raised for its bus monitor: the node starts at normal
                # priority and takes its own (--rt-priority)
                if os.sched_getscheduler(0) != os.SCHED_OTHER:
                    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
                fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
                os.dup2(fd, 1)
                os.dup2(fd, 2)
                sys.stdout = open(1, "w", buffering=1, closefd=False)
                sys.stderr = open(2, "w", buffering=1, closefd=False)
                signal.signal(signal.SIGINT, signal.default_int_handler)
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                rc = main(list(argv))
            except SystemExit as e:
                rc = e.code if isinstance(e.code, int) else 1
            except BaseException:
                import traceback
                traceback.print_exc()
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(rc)
        child = Child(pid, list(argv), log)
        children.append(child)
        return child

    yield spawn_
    for c in children:
        c.kill()
