"""Options and plumbing shared by 'hil jitter' and 'hil soak'; not a command.

--bus auto resolves as 'hil demo' does: socketcan:vcan0 when this kernel has it, else
$HIL_BUS, else the command re-runs itself inside the project's User-Mode-Linux guest (a real
SocketCAN vcan0) or, failing that, inside a private network namespace over udp_multicast.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hil.errors import ConfigError, TransportError

FALLBACKS = ("auto", "guest", "netns", "none")
VIA = {"guest": "inside the User-Mode-Linux guest (hil/guest): a real SocketCAN vcan0",
       "netns": "python-can udp_multicast inside a private network namespace"}


def add_common_arguments(p: argparse.ArgumentParser, stage_help: str) -> None:
    from hil.config import scenario_names

    p.add_argument("scenario", metavar="SCENARIO", nargs="?", default="part-a",
                   help=f"scenario whose controller, plant and period run ({', '.join(scenario_names())} "
                        "or a TOML file; default %(default)s)")
    from hil.commands import add_actuator_argument

    p.add_argument("--controller", metavar="KIND", help="controller kind (afwnc, hafc, afnc, ...)")
    add_actuator_argument(p)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario value, e.g. --set period_s=0.002 (repeatable)")
    p.add_argument("--model", metavar="FILE", help="model file (JSON) for the controller")
    p.add_argument("--case", type=int, default=0, metavar="N", help="scenario case (default 0)")
    p.add_argument("--bus", default="auto", metavar="INTERFACE:CHANNEL",
                   help="python-can bus, or 'auto' (default): vcan0, else the guest, else the "
                        "private-namespace udp_multicast fallback (see --fallback)")
    p.add_argument("--fallback", choices=FALLBACKS, default="auto",
                   help="what 'auto' does without vcan0 (default %(default)s: guest, then netns)")
    g = p.add_argument_group("real time (the same for every stage)")
    g.add_argument("--rt-priority", default="auto", metavar="N|auto|off",
                   help="SCHED_FIFO priority of the loop (the peer process gets N+10); auto "
                        "(default): 80 when SCHED_FIFO is allowed, else off")
    g.add_argument("--cpu", type=int, metavar="N", help="pin the loop (and cyclictest) to CPU N; "
                   "the peer process goes to another CPU when there is one")
    g.add_argument("--mlock", action="store_true", help="lock memory (mlockall; cyclictest -m)")
    p.add_argument("--phase", type=float, default=0.5, metavar="F",
                   help="the controller loop wakes F periods after the SENSOR frames arrive "
                        "(0 <= F < 1; default %(default)s, as hil control)")
    p.add_argument("--sensor-wait", type=float, default=0.0, metavar="F",
                   help="a slot whose SENSOR has not arrived at the wake waits up to F periods "
                        "for it and steps at once (0 <= F < 1; default 0 = off; use with a small "
                        "--phase, e.g. --phase 0 --sensor-wait 0.5)")
    p.add_argument("--load", choices=("cpu", "memory", "io", "network"),
                   help="background load during every stage: stress-ng, else a built-in generator "
                        "(network: UDP on 127.0.0.1 only)")
    p.add_argument("--load-workers", type=int, metavar="N",
                   help="load processes (default: one per CPU this process may use)")
    p.add_argument("--budget", metavar="KEY=V,...",
                   help="pass/fail limits, exit 1 when one is exceeded: p99_us, max_us (wake "
                        "lateness), overruns, latency_p99_us (sensor to command), lost (frames), "
                        "incomplete (runs ended early)")
    p.add_argument("--out", metavar="DIR", help=stage_help)
    p.add_argument("--no-log", action="store_true", help="do not record the MCAP log")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="print one JSON object (no progress)")
    out.add_argument("--quiet", action="store_true", help="print only the final table")


def study_setup(args: argparse.Namespace) -> tuple[list[str], Any, Any]:
    """The checks and the controller both studies start from: (--set overrides, scenario,
    controller); a bad --case or --load-workers is a ConfigError before anything runs."""
    from hil.commands import scenario_overrides
    from hil.config import load_scenario, make_controller

    overrides = scenario_overrides(args)
    scenario = load_scenario(args.scenario, overrides)
    if args.model:
        from controller.model_file import load_model
        controller = make_controller(scenario, load_model(args.model))
    else:
        controller = make_controller(scenario)
    if not 0 <= args.case < len(scenario.cases):
        raise ConfigError(f"--case must be in 0..{len(scenario.cases) - 1}, got {args.case}")
    if args.load_workers is not None and args.load_workers < 1:
        raise ConfigError(f"--load-workers must be >= 1, got {args.load_workers}")
    return overrides, scenario, controller


def rt_priority(text: str) -> int | None:
    """--rt-priority: N, 'off', or 'auto' (80 when SCHED_FIFO is allowed)."""
    import resource

    from hil.realtime import RtOptions

    t = str(text).strip().lower()
    if t == "off":
        return None
    if t == "auto":
        ok = os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= 90
        return 80 if ok else None
    try:
        n = int(t)
    except ValueError:
        raise ConfigError(f"--rt-priority must be N, auto or off, got {text!r}") from None
    RtOptions(n)
    return n


def common_argv(args: argparse.Namespace) -> list[str]:
    """The options above as given, for re-running the command elsewhere (--fallback none)."""
    argv = [args.scenario, "--case", str(args.case), "--rt-priority", str(args.rt_priority),
            "--phase", repr(args.phase), "--sensor-wait", repr(args.sensor_wait),
            "--fallback", "none"]
    from hil.commands import scenario_overrides

    for o in scenario_overrides(args):      # --controller and --actuator as --set items
        argv += ["--set", o]
    if args.model:
        argv += ["--model", str(Path(args.model).resolve())]
    if args.cpu is not None:
        argv += ["--cpu", str(args.cpu)]
    if args.mlock:
        argv.append("--mlock")
    if args.load:
        argv += ["--load", args.load]
    if args.load_workers:
        argv += ["--load-workers", str(args.load_workers)]
    if args.budget:
        argv += ["--budget", args.budget]
    if args.out:
        argv += ["--out", str(Path(args.out).resolve())]
    if args.no_log:
        argv.append("--no-log")
    if args.json:
        argv.append("--json")
    if args.quiet:
        argv.append("--quiet")
    return argv


def needs_fallback(bus: str) -> bool:
    from hil.transport import AUTO, ENV_BUS, vcan_present
    return bus.strip() == AUTO and not vcan_present() and not os.environ.get(ENV_BUS)


GUEST_MARGIN_S = 900          # boot, start-up, the report and its plots, on a slow guest


def run_elsewhere(prog: str, argv: Sequence[str], fallback: str, info: Any,
                  out_dir: Path | None, run_s: float) -> int:
    """Re-run ``hil PROG argv`` in the guest, else a private network namespace. ``run_s``: how
    long the run itself takes; the guest's timeout (HIL_UML_TIMEOUT, unless set) is that plus
    GUEST_MARGIN_S (its default of 1800 s killed a 1 h soak half-way)."""
    from hil.bench import MULTICAST_BUS

    from hil.guest import in_guest
    if in_guest():
        raise TransportError("inside the guest but vcan0 is missing")
    order = {"auto": ("guest", "netns"), "guest": ("guest",), "netns": ("netns",),
             "none": ()}[fallback]
    cmd = [sys.executable, "-m", "hil", prog, *argv]
    for how in order:
        if how == "guest":
            from hil.guest import run_in_guest, script_path
            if not script_path().is_file() or shutil.which("bash") is None:
                continue
            info(f"hil {prog}: this kernel has no SocketCAN vcan0: re-running inside the "
                 "project's User-Mode-Linux guest (hil/guest/vcan-guest), which has one")
            env = dict(os.environ, HIL_STUDY_VIA="guest", MPLCONFIGDIR="/tmp/hil-mpl")
            env.setdefault("HIL_UML_TIMEOUT", str(max(1800, round(run_s + GUEST_MARGIN_S))))
            if os.geteuid() == 0:
                try:
                    os.nice(-10)   # the guest is a host process: let the host serve it first
                except OSError:
                    pass
            if out_dir is not None:
                out_dir.mkdir(parents=True, exist_ok=True)
                env["HIL_UML_RW"] = ":".join(x for x in (env.get("HIL_UML_RW", ""),
                                                          str(out_dir)) if x)
            rc = run_in_guest(cmd, env=env)
            if rc in (124, 125):
                info(f"hil {prog}: the guest could not run it (status {rc})")
                continue
            return rc
        unshare, ip = shutil.which("unshare"), shutil.which("ip")
        if unshare is None or ip is None:
            continue
        info(f"hil {prog}: this kernel has no SocketCAN vcan0: re-running over python-can "
             f"{MULTICAST_BUS} inside a private network namespace (unshare -n; lo up; "
             "224.0.0.0/4 routed on lo) - no multicast leaves it")
        ns = [unshare, "--net"] if os.geteuid() == 0 else [unshare, "--map-root-user", "--net"]
        script = f'{ip} link set lo up && {ip} route add 224.0.0.0/4 dev lo && exec "$@"'
        env = dict(os.environ, HIL_STUDY_VIA="netns", HIL_BUS=MULTICAST_BUS)
        return subprocess.run([*ns, "--", "sh", "-c", script, f"hil-{prog}", *cmd], env=env,
                              check=False).returncode
    raise TransportError("no SocketCAN vcan0 here and no fallback could run "
                         f"(--fallback {fallback}); pass --bus INTERFACE:CHANNEL")


def bus_text(spec: str, reason: str) -> str:
    via = VIA.get(os.environ.get("HIL_STUDY_VIA", ""), "")
    return f"{spec} ({reason}{'; ' + via if via else ''})"
