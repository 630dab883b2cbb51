"""Options and plumbing shared by the bench commands (emulate, control, demo); not a command."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.errors import ConfigError

if TYPE_CHECKING:   # the modules below import python-can, cantools and numpy: only when a command runs
    from hil.nodes.common import RunMode, Supervision
    from hil.realtime import RtOptions
    from hil.transport import BusChoice, CanTransport

BUS_HELP = ("python-can bus as INTERFACE:CHANNEL (socketcan:vcan0, virtual:NAME, "
            "udp_multicast:GROUP, pcan:PCAN_USBBUS1, ...); 'auto' (default) = socketcan:vcan0 "
            "when this kernel has it, else $HIL_BUS (set by 'hil demo' for the processes it starts "
            "in its fallback)")


def add_mode_argument(p: argparse.ArgumentParser) -> None:
    from hil.nodes.common import RunMode

    p.add_argument("--mode", choices=[m.value for m in RunMode], default=RunMode.REALTIME.value,
                   help="lockstep: one period per frame exchange, bit-reproducible, as fast as the "
                        "bus allows; realtime: the monotonic clock at the scenario's period "
                        "(default: %(default)s)")


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    from hil.transport import DEFAULT_RCVBUF

    p.add_argument("--bus", default="auto", metavar="INTERFACE:CHANNEL", help=BUS_HELP)
    p.add_argument("--rcvbuf", type=int, default=DEFAULT_RCVBUF, metavar="BYTES",
                   help="socket receive buffer to ask for (SO_RCVBUFFORCE when permitted, else "
                        "SO_RCVBUF up to net.core.rmem_max; default %(default)s)")


def add_rt_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("real-time settings (a clear error, before anything moves, when "
                             "the OS refuses one)")
    g.add_argument("--rt-priority", type=int, metavar="N",
                   help="run the loop under SCHED_FIFO with priority N (1..99; needs root or "
                        "CAP_SYS_NICE / RLIMIT_RTPRIO)")
    g.add_argument("--cpu", type=int, metavar="N", help="pin the process to CPU N")
    g.add_argument("--mlock", action="store_true",
                   help="lock all memory (mlockall MCL_CURRENT|MCL_FUTURE)")


DEFAULT_BAD_FRAME_LIMIT = 10                # hil.nodes.common's defaults, without importing it
DEFAULT_BAD_FRAME_WINDOW_MS = 100.0


def add_supervision_arguments(p: argparse.ArgumentParser, peer: str) -> None:
    g = p.add_argument_group(f"supervision of the {peer} (a fault latches the safe state)")
    g.add_argument("--peer-timeout-ms", type=float, metavar="MS",
                   help=f"fault HEARTBEAT_TIMEOUT after this long without the {peer}'s heartbeat "
                        "(default: 10 heartbeat periods, 100 ms; 1000 in lockstep; 0 = off)")
    g.add_argument("--bad-frame-limit", type=int, default=DEFAULT_BAD_FRAME_LIMIT, metavar="N",
                   help="fault BAD_FRAME_LIMIT after more than N rejected frames within "
                        "--bad-frame-window-ms (default %(default)s); any frame with this node's "
                        "own id from another sender is that fault at once")
    g.add_argument("--bad-frame-window-ms", type=float,
                   default=DEFAULT_BAD_FRAME_WINDOW_MS, metavar="MS",
                   help="the window of --bad-frame-limit (default %(default)s)")


def supervision(args: argparse.Namespace, mode: RunMode, peer_heartbeat_ns: int) -> Supervision:
    from hil.nodes.common import RunMode, Supervision, default_peer_timeout_ns

    if args.peer_timeout_ms is None:
        peer = default_peer_timeout_ns(peer_heartbeat_ns, mode is RunMode.LOCKSTEP)
    elif args.peer_timeout_ms == 0:
        peer = None
    else:
        peer = positive_ms(args.peer_timeout_ms, "--peer-timeout-ms")
    return Supervision(peer, args.bad_frame_limit,
                       positive_ms(args.bad_frame_window_ms, "--bad-frame-window-ms"))


def add_output_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--report", metavar="FILE", help="also write the summary as JSON to FILE")
    p.add_argument("--trace", metavar="FILE", help="write the per-cycle trace to FILE (.npz)")


def add_steps_argument(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--steps", type=int, metavar="N",
                   help=f"{what} (default: the scenario's duration_s / period_s)")


def rt_options(args: argparse.Namespace) -> RtOptions:
    from hil.realtime import RtOptions

    return RtOptions(args.rt_priority, args.cpu, args.mlock)


def period_ns_of(period_s: float) -> int:
    ns = round(period_s * 1e9)
    if ns <= 0 or not math.isclose(ns, period_s * 1e9, rel_tol=0, abs_tol=1e-3):
        raise ConfigError(f"period_s must be a whole number of nanoseconds, got {period_s!r}")
    return ns


def timeout_ns(value_ms: float | None, period_ns: int, mode: RunMode, option: str) -> int:
    """A watchdog/sensor timeout: the default (5 periods capped at 100 ms; 1 s in lockstep) or
    value_ms, checked (> 0; the plant's watchdog at most 100 ms in real time)."""
    from hil.nodes.common import WATCHDOG_CAP_NS, RunMode, default_timeout_ns

    if value_ms is None:
        return default_timeout_ns(period_ns, mode is RunMode.LOCKSTEP)
    if not (math.isfinite(value_ms) and value_ms > 0):
        raise ConfigError(f"{option} must be > 0, got {value_ms!r}")
    ns = round(value_ms * 1e6)
    if mode is RunMode.REALTIME and ns > WATCHDOG_CAP_NS and option == "--watchdog-ms":
        raise ConfigError(f"{option} must be at most {WATCHDOG_CAP_NS / 1e6:g} ms in real time, "
                          f"got {value_ms:g}")
    return ns


def positive_ms(value_ms: float, option: str, allow_zero: bool = False) -> int:
    if not math.isfinite(value_ms) or value_ms < 0 or (value_ms == 0 and not allow_zero):
        raise ConfigError(f"{option} must be {'>= 0' if allow_zero else '> 0'}, got {value_ms!r}")
    return round(value_ms * 1e6)


def check_output_paths(args: argparse.Namespace) -> None:
    """Fail before anything moves when --report/--trace cannot be written."""
    from hil.commands._paths import output_file
    for opt in ("report", "trace"):
        path = getattr(args, opt, None)
        if path:
            output_file(path, f"--{opt}", make_parents=False)


def open_transport(args: argparse.Namespace, prog: str, *, fd: bool = False,
                   realtime_now: bool = True) -> tuple[BusChoice, CanTransport, list[str]]:
    """Resolve --bus, open the bus (``fd``: CAN FD with 29-bit ids, for moteus), apply the
    real-time settings (unless ``realtime_now`` is False: then the caller applies them with
    ``enter_realtime`` once its set-up is done); print what was chosen."""
    from hil.transport import open_bus, resolve_bus

    choice = resolve_bus(args.bus)
    rt_options(args)            # a bad --rt-priority / --cpu stops before the bus opens
    if args.rcvbuf < 0:
        raise ConfigError(f"--rcvbuf must be >= 0, got {args.rcvbuf}")
    transport = open_bus(choice.spec, rcvbuf_bytes=args.rcvbuf or None, fd=fd, extended=fd)
    extra = (", CAN FD" if fd else "") + (f", SO_RCVBUF {transport.rcvbuf_bytes} B"
                                          if transport.rcvbuf_bytes else "")
    say(f"{prog}: bus {choice}{extra}")
    done = enter_realtime(args, prog) if realtime_now else []
    return choice, transport, done


def enter_realtime(args: argparse.Namespace, prog: str) -> list[str]:
    """Apply --cpu / --mlock / --rt-priority to this thread -> what was done (printed).
    Called right before the loop: set-up (the log file, its writer thread, progress) at
    SCHED_FIFO would starve everything else on that CPU, a peer on the same bus included."""
    from hil.realtime import apply_rt
    done = apply_rt(rt_options(args))
    if done:
        say(f"{prog}: real time: {', '.join(done)}")
    return done


def say(line: str) -> None:
    print(line, flush=True)


def write_outputs(args: argparse.Namespace, summary: dict[str, Any], run: Any) -> None:
    """--report and --trace; a write that fails (disk full) is an error after the summary was
    printed. SIGTERM / SIGINT are only noted meanwhile: a node that ended by itself (a CiA 402
    drive the manager stopped) can get its runner's SIGTERM while it writes, which would cut
    the report short (the study peer's was: an empty file, EOFError in the runner, in CI)."""
    from hil.errors import HilError
    from hil.signals import StopFlag, stop_on_signals
    try:
        with stop_on_signals(StopFlag()):
            _write(args, summary, run)
    except OSError as e:
        raise HilError(f"could not write {e.filename or 'an output'}: {e.strerror or e} "
                       "(the summary above is complete)") from None


def _write(args: argparse.Namespace, summary: dict[str, Any], run: Any) -> None:
    if getattr(args, "report", None):
        Path(args.report).write_text(json.dumps(summary, indent=2, default=str) + "\n")
    if getattr(args, "trace", None):
        run.save_trace(args.trace)


def err(line: str) -> None:
    print(line, file=sys.stderr, flush=True)
