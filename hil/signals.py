"""What a run does on a signal: the one ``stop_on_signals`` every command uses.

With a flag (the CAN nodes): SIGINT and SIGTERM set it and the loop, which polls it, stops
cleanly (safe stop sent, summary printed); SIGUSR1 sets ``rearm`` when one is given (the
operator's explicit re-arm, ``hil control --on-actuator-fault wait``). Without a flag (sim,
review): SIGTERM raises KeyboardInterrupt as Ctrl-C does, so ``with`` blocks unwind and logs
are finalised. Off the main thread it does nothing (Python delivers signals there only).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType
from typing import Any


class StopFlag:
    """Set (with a reason) to ask a runner loop to stop cleanly (or to re-arm); loops poll
    ``bool(flag)``."""

    __slots__ = ("reason",)

    def __init__(self) -> None:
        self.reason: str | None = None

    def set(self, reason: str) -> None:
        if self.reason is None:
            self.reason = reason

    def __bool__(self) -> bool:
        return self.reason is not None


@contextlib.contextmanager
def stop_on_signals(flag: StopFlag | None = None, rearm: StopFlag | None = None) -> Iterator[None]:
    """Within the block, signals act as the module docstring says; the old handlers are
    restored at the end."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def set_flag(signum: int, _frame: FrameType | None) -> None:
        assert flag is not None
        flag.set(signal.Signals(signum).name)

    def interrupt(signum: int, _frame: FrameType | None) -> None:
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    def set_rearm(signum: int, _frame: FrameType | None) -> None:
        assert rearm is not None
        rearm.set(signal.Signals(signum).name)

    handlers: dict[int, Any] = ({signal.SIGINT: set_flag, signal.SIGTERM: set_flag} if flag is not None
                                else {signal.SIGTERM: interrupt})
    if rearm is not None:
        handlers[signal.SIGUSR1] = set_rearm
    old = {s: signal.signal(s, h) for s, h in handlers.items()}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
