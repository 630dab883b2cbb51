"""Process and interface faults (node_stop, node_kill, bus_down), applied by a campaign runner
to the processes it started, by PID only, and to the CAN interface of a guest it owns.

``plan(faults)`` turns the [[fault]] entries into timed actions (ns after the first COMMAND);
``ProcessFaults`` applies them to the emulator ("plant") and controller ("controller")
processes: node_stop = SIGSTOP, then SIGCONT after the duration; node_kill = SIGKILL;
bus_down = ``ip link set IF down``, then ``up`` after the duration. Every action is undone on
the way out (SIGCONT, link up) whatever happened. bus_down acts only where the interface
cannot be the machine's own: inside the project's User-Mode-Linux guest (a kernel of its own,
hil/guest) or a private network namespace holding nothing but loopback and virtual CAN
(hil.transport.in_private_netns), and only on a vcan interface; anywhere else it is a
ConfigError before anything runs.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from hil.errors import ConfigError, HilError
from hil.faults.spec import PROCESS_KINDS, FaultKind, FaultSpec

STOP, CONT, KILL, DOWN, UP = "SIGSTOP", "SIGCONT", "SIGKILL", "link down", "link up"
SIGNALS = {STOP: signal.SIGSTOP, CONT: signal.SIGCONT, KILL: signal.SIGKILL}


@dataclass(frozen=True, order=True)
class Action:
    at_ns: int              # after the first COMMAND
    what: str               # STOP, CONT, KILL, DOWN, UP
    target: str             # "controller" / "plant", or the interface
    fault: int              # index in the case's [[fault]] list


def plan(faults: Sequence[FaultSpec], interface: str) -> list[Action]:
    """The process faults of a case as timed actions, in time order (pure)."""
    out: list[Action] = []
    for i, f in enumerate(faults):
        if f.kind not in PROCESS_KINDS:
            continue
        start, end = f.window(0, False)   # real time: start_s / duration_s (period unused)
        if f.kind is FaultKind.NODE_KILL:
            out.append(Action(start, KILL, f.target, i))
        elif f.kind is FaultKind.NODE_STOP:
            assert end is not None        # spec validation requires a duration
            out += [Action(start, STOP, f.target, i), Action(end, CONT, f.target, i)]
        else:
            assert end is not None
            out += [Action(start, DOWN, interface, i), Action(end, UP, interface, i)]
    return sorted(out)


def in_uml_guest() -> bool:
    """This process runs in the project's User-Mode-Linux guest: HIL_GUEST=uml (set by
    hil/guest/vcan-guest) and a UML kernel (its /proc/cpuinfo says so)."""
    if os.environ.get("HIL_GUEST") != "uml":
        return False
    try:
        with open("/proc/cpuinfo") as f:
            return "User Mode Linux" in f.read()
    except OSError:
        return False


def is_vcan(interface: str) -> bool:
    try:
        out = subprocess.run(["ip", "-d", "link", "show", "dev", interface], capture_output=True,
                             text=True, timeout=10, check=False).stdout
    except (OSError, subprocess.TimeoutExpired):
        return False
    lines = out.splitlines()
    return len(lines) >= 3 and lines[2].split()[:1] == ["vcan"]


def check_bus_down_allowed(interface: str, where: str) -> None:
    """ConfigError unless ``ip link set INTERFACE down`` cannot touch the machine's own network."""
    from hil.transport import in_private_netns

    if not (in_uml_guest() or in_private_netns()):
        raise ConfigError(f"{where}.kind bus_down sets the interface {interface} down: it runs only "
                          "inside the project's User-Mode-Linux guest (hil/guest/vcan-guest) or a "
                          "private network namespace made for the bench, never on this machine's "
                          "own interfaces")
    if not is_vcan(interface):
        raise ConfigError(f"{where}.kind bus_down: {interface} is not a vcan interface here; the "
                          "bench sets only a virtual CAN interface down")


@dataclass
class ProcessFaults:
    """Applies a plan to the two processes of a case (by PID) and the interface."""

    pids: dict[str, int]                 # "plant" / "controller" -> PID
    actions: list[Action]
    done: list[tuple[Action, int]] = field(default_factory=list)   # (action, clock ns applied)
    errors: list[str] = field(default_factory=list)
    _stopped: set[int] = field(default_factory=set)
    _down: set[str] = field(default_factory=set)

    def apply(self, a: Action, now_ns: int) -> None:
        if a.what in SIGNALS:
            pid = self.pids[a.target]
            try:
                os.kill(pid, SIGNALS[a.what])
            except ProcessLookupError:
                self.errors.append(f"{a.what} {a.target} (PID {pid}): the process had already exited")
                return
            if a.what == STOP:
                self._stopped.add(pid)
            elif a.what == CONT:
                self._stopped.discard(pid)
        else:
            self._link(a.target, "down" if a.what == DOWN else "up")
        self.done.append((a, now_ns))

    def _link(self, interface: str, state: str) -> None:
        r = subprocess.run(["ip", "link", "set", interface, state], capture_output=True, text=True,
                           timeout=10, check=False)
        if r.returncode != 0:
            raise HilError(f"ip link set {interface} {state} failed: {r.stderr.strip()}")
        (self._down.add if state == "down" else self._down.discard)(interface)

    def run(self, origin_ns: int, alive: Callable[[], bool] = lambda: True) -> None:
        """Apply every action at origin_ns + at_ns (monotonic clock) while ``alive()``."""
        try:
            for a in self.actions:
                while True:
                    left = origin_ns + a.at_ns - time.monotonic_ns()
                    if left <= 0:
                        break
                    time.sleep(min(left, 20_000_000) * 1e-9)
                    if not alive():
                        return
                self.apply(a, time.monotonic_ns())
        finally:
            self.undo()

    def undo(self) -> None:
        """SIGCONT every process still stopped, every interface set down up again."""
        for pid in list(self._stopped):
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
            self._stopped.discard(pid)
        for interface in list(self._down):
            self._link(interface, "up")
