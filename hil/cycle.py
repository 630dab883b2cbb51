"""One control cycle: the path every runner takes (ControlLoop) and what it leaves behind for
the recorder (timing, diagnostics, truth)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from controller.protocol import NUMERICAL, Controller, Diagnostics


class CycleTiming(NamedTuple):
    """Monotonic-clock stamps of one cycle [ns]; zeros in lockstep simulation."""

    scheduled_ns: int      # the deadline the loop aimed at
    woke_ns: int           # when the loop actually woke
    sensor_rx_ns: int      # when the sensor frame used this cycle arrived
    command_tx_ns: int     # when the command frame left
    compute_ns: int        # time inside controller.step
    overrun: bool          # the cycle missed its slot (the next slot was skipped to)


NO_TIMING = CycleTiming(0, 0, 0, 0, 0, False)


class CycleRecord(NamedTuple):
    cycle: int                          # sample index k
    timing: CycleTiming
    diag: Diagnostics                   # what the controller computed (y, y_d, x_hat, u, theta, ...)
    truth: tuple[float, float] | None   # the emulator's true (x1, x2), when known


class ControlLoop:
    """The one per-cycle path: measurement in -> controller.step -> command out -> record.

    Every runner uses it: the in-process lockstep (hil.lockstep.run_case), the controller
    node's lockstep and real-time loops (hil.nodes.controller) and replay (logs.replay).
    The state starts from ``initial_state`` of the first measurement (the contract every
    runner follows). ``sink``, if given, receives a CycleRecord per recorded cycle; it must
    not block (the recorder's is a deque append).
    """

    __slots__ = ("controller", "_step", "state", "sink", "numerical")

    def __init__(self, controller: Controller, sink: Callable[[CycleRecord], None] | None = None) -> None:
        self.controller = controller
        self._step = controller.step
        self.state: Any = None
        self.sink = sink
        self.numerical = 0          # cycles whose diagnostics flagged NUMERICAL

    def step(self, y_rad: float, t_s: float) -> tuple[float, Diagnostics]:
        """One controller step on measurement y_rad at t_s -> (command [N], diagnostics)."""
        state = self.state
        if state is None:
            state = self.controller.initial_state(y_rad)
        self.state, u, diag = self._step(state, y_rad, t_s)
        if diag.status & NUMERICAL:
            self.numerical += 1
        return u, diag

    def record(self, k: int, timing: CycleTiming, diag: Diagnostics,
               truth: tuple[float, float] | None) -> None:
        if self.sink is not None:
            self.sink(CycleRecord(k, timing, diag, truth))
