"""The bench demo: the plant emulator and the controller as two processes over a CAN bus.

For every case of SCENARIO (default part-a) it starts 'hil emulate' and 'hil control' as
separate OS processes that talk only over the bus, first in lockstep and then in real time
(--mode), and prints ISE/IAE of y - y_d over 10 s and 20 s beside the paper's Table 3
(proposed 0.0084/0.0340, HAFC 0.0149/0.0497, AFNC 0.0198/0.0587; x0 = [pi/6, 0]; hil/paper.py) and beside
the in-process lockstep simulation (hil.lockstep.run_case), says whether the lockstep run's
commands are bit-identical to the simulation's, and prints the controller's timing summary.
The real-time runs use SCHED_FIFO when permitted (--rt-priority) and 100 ms watchdog and
sensor timeouts, so that a stall of a shared machine does not end them.

Bus (--bus auto, the default):
  1. socketcan:vcan0 when this kernel has it;
  2. else $HIL_BUS if set (a demo already inside its fallback);
  3. else the fallback (--fallback): 'guest' re-runs this demo inside the project's
     User-Mode-Linux guest, which has a real SocketCAN vcan0 (hil/guest/vcan-guest);
     'netns' re-runs it inside a private network namespace (unshare -n, lo up, a
     224.0.0.0/4 route on lo) over python-can's udp_multicast — multicast never touches the
     machine's own namespace; 'auto' tries the guest, then the namespace.
The output says which one ran. --bus INTERFACE:CHANNEL uses that bus as it is.
While a run goes over the bus, the controller's progress line (cycles done, lateness so far)
is shown (not with --json or --quiet).

Recording: the controller process of every run records it to MCAP (hil control's log: cycles,
frames, events), runs/YYYYmmdd-HHMMSS-demo-{mode}-{case:02d}.mcap, unless --no-log; the
output lists the files (`hil log info`, `hil review`, `hil replay` read them).  --rerun
[spawn|serve|URL|FILE.rrd] streams every run live to Rerun (one viewer for all runs; FILE.rrd
becomes FILE-{mode}-{case:02d}.rrd).  The viewer runs on this host: from the private network
namespace it is reached through a Unix socket (hil.relay); the guest cannot reach it, so with
a viewer as the target 'auto' falls back to the namespace only, and --fallback guest is refused.

Exit status: 0 when every run completed (and lockstep matched the simulation bit for bit),
1 otherwise (a run that diverged, i.e. whose pendulum fell or whose state went non-finite,
is a failure), 2 on a configuration error.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from hil.commands import add_actuator_argument
from hil.commands._log_options import add_log_arguments, add_rerun_arguments, live_viewer

HELP = "emulator and controller as two processes over CAN: Part A vs Table 3 and the simulation"

FALLBACKS = ("auto", "guest", "netns", "none")
# Real-time runs of the demo use the largest watchdog / sensor timeout allowed (100 ms), so
# that a stall of a shared machine (tens of ms, measured in the UML guest under load) does not
# end the run; 'hil emulate' / 'hil control' default to 5 periods.
REALTIME_EMULATOR = ("--watchdog-ms", "100")
REALTIME_CONTROLLER = ("--sensor-timeout-ms", "100")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from hil.config import scenario_names

    p.add_argument("scenario", metavar="SCENARIO", nargs="?", default="part-a",
                   help=f"a shipped scenario ({', '.join(scenario_names())}) or a TOML file "
                        "(default: %(default)s)")
    p.add_argument("--controller", metavar="KIND",
                   help="controller kind (afwnc, hafc, afnc, ...); the same as "
                        "--set controller.kind=KIND")
    add_actuator_argument(p)
    p.add_argument("--model", metavar="FILE", help="model file (JSON) for the controller")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set duration_s=5 (repeatable)")
    p.add_argument("--mode", choices=("lockstep", "realtime", "both"), default="both",
                   help="which runs over the bus (default: %(default)s)")
    p.add_argument("--bus", default="auto", metavar="INTERFACE:CHANNEL",
                   help="'auto' (default; see above) or a python-can INTERFACE:CHANNEL")
    p.add_argument("--fallback", choices=FALLBACKS, default="auto",
                   help="what 'auto' does without vcan0 (default: %(default)s = guest, then netns)")
    p.add_argument("--rt-priority", default="auto", metavar="N|auto|off",
                   help="SCHED_FIFO priority of the controller and emulator processes; "
                        "auto (default): 50 when the OS allows SCHED_FIFO (root, or "
                        "RLIMIT_RTPRIO), else off. When the demo re-runs itself in the UML guest, "
                        "the guest is pinned to one host CPU and, as root, runs at nice -20 there")
    p.add_argument("--keep", metavar="DIR",
                   help="keep the processes' logs, JSON reports and traces in DIR")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of tables "
                   "(and no progress line)")
    p.add_argument("--quiet", action="store_true", help="no progress line (cycles done, lateness so far) "
                   "while a run goes over the bus")
    add_log_arguments(p)
    add_rerun_arguments(p)


def _rt_priority(text: str) -> int | None:
    """--rt-priority: N, 'off', or 'auto' (50 when SCHED_FIFO is allowed)."""
    from hil.errors import ConfigError
    from hil.realtime import RtOptions

    t = str(text).strip().lower()
    if t == "off":
        return None
    if t == "auto":
        import resource
        allowed = os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= 60
        return 50 if allowed else None
    try:
        n = int(t)
    except ValueError:
        raise ConfigError(f"--rt-priority must be N, auto or off, got {text!r}") from None
    RtOptions(n)
    RtOptions(min(n + 10, 99))
    return n


def _scenario_argv(args: argparse.Namespace) -> list[str]:
    argv = [args.scenario]
    if args.controller:
        argv += ["--controller", args.controller]
    if args.actuator:
        argv += ["--actuator", args.actuator]
    if args.model:
        argv += ["--model", str(Path(args.model).resolve())]
    for item in args.overrides:
        argv += ["--set", item]
    return argv


def _rerun_argv(args: argparse.Namespace, rerun: str | None = None) -> list[str]:
    """This demo's command line for a re-run elsewhere (rerun: its --rerun target there)."""
    argv = [sys.executable, "-m", "hil", "demo", *_scenario_argv(args), "--mode", args.mode,
            "--fallback", "none"]
    argv += ["--rt-priority", str(args.rt_priority)]
    if args.keep:
        argv += ["--keep", str(Path(args.keep).resolve())]
    if args.json:
        argv.append("--json")
    if args.quiet:
        argv.append("--quiet")
    if args.no_log:
        argv.append("--no-log")
    if rerun or args.rerun:
        argv += ["--rerun", rerun or args.rerun, "--rerun-every", str(args.rerun_every)]
    return argv


def _live_on_host(args: argparse.Namespace) -> bool:
    """--rerun names a viewer (spawn, serve, a URL) rather than a file."""
    return bool(args.rerun) and not args.rerun.endswith(".rrd")


def _loopback_port(target: str) -> int:
    """The port of a rerun+http://127.0.0.1:PORT/... target (only loopback crosses the relay)."""
    from urllib.parse import urlsplit

    from hil.errors import ConfigError

    u = urlsplit(target.replace("rerun+", "", 1))
    if u.hostname not in ("127.0.0.1", "localhost") or u.port is None:
        raise ConfigError(f"--rerun {target}: from the private network namespace only a viewer on "
                          "this host's loopback (rerun+http://127.0.0.1:PORT/proxy) can be reached")
    return u.port


def _log_path(scenario: Any, mode: str, index: int, stamp: float) -> Path:
    """runs/<time>-demo-<mode>-<case>.mcap (absolute: the same inside the guest)."""
    from logs.recorder import default_log_path
    return default_log_path(f"demo-{mode}", index, when=stamp).resolve()


def _controller_log_args(args: argparse.Namespace, scenario: Any, mode: str, index: int,
                         stamp: float, target: str | None) -> tuple[list[str], Path | None]:
    """hil control's --case, --log/--no-log and --rerun arguments for one run."""
    argv = ["--case", str(index)]
    path = None
    if args.no_log:
        argv.append("--no-log")
    else:
        path = _log_path(scenario, mode, index, stamp)
        argv += ["--log", str(path)]
    if target is not None:
        t = target
        if t.endswith(".rrd"):
            q = Path(t)
            t = str(q.with_name(f"{q.stem}-{mode}-{index:02d}{q.suffix}"))
        argv += ["--rerun", t, "--rerun-every", str(args.rerun_every)]
    return argv, path


class _Status:
    """The controller process's progress line (hil.progress), shown while a run goes over the bus:
    rewritten in place on a terminal, else printed as it comes."""

    def __init__(self) -> None:
        self.tty = sys.stdout.isatty()
        self.shown = False

    def __call__(self, line: str) -> None:
        from hil.progress import PREFIX
        text = "    " + line[len(PREFIX):].strip()
        print(("\r\033[K" + text) if self.tty else text, end="" if self.tty else "\n", flush=True)
        self.shown = True

    def done(self) -> None:
        if self.tty and self.shown:
            print(flush=True)


def _info(args: argparse.Namespace, line: str) -> None:
    print(line, file=sys.stderr if args.json else sys.stdout, flush=True)


def _in_guest(args: argparse.Namespace) -> int | None:
    """Re-run this demo inside the UML guest; None when the guest could not run it."""
    from hil.guest import run_in_guest, script_path

    if not script_path().is_file() or shutil.which("bash") is None:
        return None
    _info(args, "hil demo: this kernel has no SocketCAN vcan0: re-running the demo inside the "
                "project's User-Mode-Linux guest (hil/guest/vcan-guest), which has one")
    env = dict(os.environ, HIL_DEMO_VIA="guest")
    if args.keep:
        keep = Path(args.keep).resolve()
        keep.mkdir(parents=True, exist_ok=True)
        env["HIL_UML_RW"] = ":".join(x for x in (env.get("HIL_UML_RW", ""), str(keep)) if x)
    rc = run_in_guest(_rerun_argv(args), env=env)
    if rc in (124, 125):
        _info(args, f"hil demo: the guest could not run the demo (status {rc})")
        return None
    return rc


def _in_netns(args: argparse.Namespace) -> int | None:
    """Re-run this demo in a private network namespace over udp_multicast.  A live view on this
    host (--rerun spawn|serve|URL) is started here and reached from inside through hil.relay."""
    from hil import relay
    from hil.bench import MULTICAST_BUS

    unshare, ip = shutil.which("unshare"), shutil.which("ip")
    if unshare is None or ip is None:
        return None
    _info(args, "hil demo: this kernel has no SocketCAN vcan0: re-running the demo over "
                f"python-can {MULTICAST_BUS} inside a private network namespace "
                "(unshare -n; lo up; 224.0.0.0/4 routed on lo) - no multicast leaves it")
    ns = [unshare, "--net"] if os.geteuid() == 0 else [unshare, "--map-root-user", "--net"]
    script = f'{ip} link set lo up && {ip} route add 224.0.0.0/4 dev lo && exec "$@"'
    env = dict(os.environ, HIL_DEMO_VIA="netns", HIL_BUS=MULTICAST_BUS)
    viewer, host_side, sock_dir, inner = None, None, None, None
    try:
        if _live_on_host(args):
            viewer, target = live_viewer(args.rerun)
            port = _loopback_port(target)
            sock_dir = tempfile.mkdtemp(prefix="hil-relay-")
            path = os.path.join(sock_dir, "rerun.sock")
            host_side = relay.unix_to_tcp(path, port)
            env[relay.ENV] = f"{path}:{port}"
            inner = f"rerun+http://127.0.0.1:{port}/proxy"
            if viewer is not None:
                _info(args, f"hil demo: live view at {viewer[1]}")
        return subprocess.run([*ns, "--", "sh", "-c", script, "hil-netns", *_rerun_argv(args, inner)],
                              env=env, check=False).returncode
    finally:
        if host_side is not None:
            host_side.close()
        if viewer is not None:
            viewer[0].stop()
        if sock_dir is not None:
            shutil.rmtree(sock_dir, ignore_errors=True)


VIA = {"guest": "inside the User-Mode-Linux guest (hil/guest), a real SocketCAN vcan0",
       "netns": "python-can udp_multicast confined to a private network namespace"}


def run(args: argparse.Namespace) -> int:
    from controller.model_file import load_model
    from hil.commands import scenario_overrides
    from hil.config import load_scenario, make_controller
    from hil.errors import ConfigError, TransportError
    from hil.transport import AUTO, ENV_BUS, resolve_bus, vcan_present

    # ---- validate before anything moves
    scenario = load_scenario(args.scenario, scenario_overrides(args))
    model = load_model(args.model) if args.model else None
    make_controller(scenario, model)
    _rt_priority(args.rt_priority)
    if args.bus.strip() == AUTO and not vcan_present() and not os.environ.get(ENV_BUS):
        from hil.guest import in_guest
        if in_guest():
            raise TransportError("inside the guest but vcan0 is missing")
        order = {"auto": ("guest", "netns"), "guest": ("guest",), "netns": ("netns",),
                 "none": ()}[args.fallback]
        if _live_on_host(args) and "guest" in order:   # the guest has no network to this host
            if args.fallback == "guest":
                raise ConfigError(f"--rerun {args.rerun} with --fallback guest: the guest cannot reach "
                                  "a viewer on this host; use --fallback netns, or --rerun FILE.rrd")
            order = ("netns",)
            _info(args, f"hil demo: --rerun {args.rerun}: the live view is on this host, which the "
                        "User-Mode-Linux guest cannot reach: the private network namespace is used")
        for how in order:
            rc = (_in_guest if how == "guest" else _in_netns)(args)
            if rc is not None:
                return rc
        raise TransportError("no SocketCAN vcan0 here and no fallback could run "
                             f"(--fallback {args.fallback}); pass --bus INTERFACE:CHANNEL")
    choice = resolve_bus(args.bus)
    if choice.spec.interface == "virtual":
        raise ConfigError("--bus virtual:...: python-can's virtual bus works only inside one "
                          "process, and the demo runs two; use socketcan or udp_multicast")
    via = VIA.get(os.environ.get("HIL_DEMO_VIA", ""), "")
    if not via and choice.spec.interface == "socketcan":
        via = "SocketCAN on this kernel"
    if args.keep:
        Path(args.keep).mkdir(parents=True, exist_ok=True)
    if scenario.steps <= 0:
        raise ConfigError("the scenario has no samples")
    return _demo(args, scenario, model, str(choice.spec), f"{choice}{'; ' + via if via else ''}")


def _metrics_of(scenario: Any, trace: dict[str, Any]) -> Any:
    """ISE/IAE etc. of the emulator's first scenario.steps samples (a real-time emulator runs
    on in its safe state until it is stopped after the controller)."""
    import numpy as np

    from hil.metrics import case_metrics

    n = scenario.steps
    t = np.asarray(trace["t_s"])[:n]
    yd = np.array([scenario.reference.derivatives(float(ti), 0)[0] for ti in t])
    u = np.asarray(trace["u"])[:n]
    lim = scenario.plant.force_limit_n
    if lim is not None:
        u = np.clip(u, -lim, lim)
    return case_metrics(t, np.asarray(trace["x1"])[:n] - yd, u, scenario.period_s)


def _fell(scenario: Any, trace: dict[str, Any]) -> str | None:
    """Why the run diverged (non-finite state, or the pendulum fell past pi/2), or None."""
    import numpy as np

    x1 = np.asarray(trace["x1"])[:scenario.steps]
    if not np.all(np.isfinite(x1)):
        return "the plant state went non-finite"
    worst = float(np.max(np.abs(x1))) if x1.size else 0.0
    if worst >= math.pi / 2:
        return f"the pendulum fell (max |x1| {worst:.2f} rad)"
    return None


def _row(label: str, m: Any, note: str = "") -> str:
    def f(v: float | None, spec: str = ".4f") -> str:
        return "-" if v is None else format(v, spec)
    return (f"  {label:<34} {f(m.ise_10s):>8} {f(m.iae_10s):>8} {f(m.ise_20s):>8} "
            f"{f(m.iae_20s):>8} {f(m.max_abs_u, '.1f'):>9}  {note}")


def _demo(args: argparse.Namespace, scenario: Any, model: Any, bus: str, bus_text: str) -> int:
    import numpy as np

    from hil.bench import bit_identical, run_pair
    from hil.paper import LABELS, PAPER_TABLE_3
    from hil.config import make_controller
    from hil.lockstep import run_case

    modes = ("lockstep", "realtime") if args.mode == "both" else (args.mode,)
    out = sys.stdout
    info = (lambda s: _info(args, s))
    info(f"hil demo: {scenario.name} ({scenario.controller.kind}, period "
         f"{scenario.period_s * 1e3:g} ms, {scenario.steps} samples per case), modes "
         f"{', '.join(modes)}")
    info(f"hil demo: bus {bus_text}")
    prio = _rt_priority(args.rt_priority)
    if "realtime" in modes:
        info("hil demo: real-time runs " + (f"under SCHED_FIFO {prio} (controller and "
                                            "emulator)" if prio is not None
                                            else "without SCHED_FIFO (not permitted or off)")
             + "; watchdog and sensor timeout 100 ms")
    # Inside the UML guest a real-time pair holds 2 ms, not 1 ms (hil.guest.GUEST_REALTIME_PERIOD_S):
    # the real-time runs use that period there, the lockstep runs the scenario's.
    rt_scenario, rt_argv = scenario, _scenario_argv(args)
    if "realtime" in modes:
        from hil.commands import scenario_overrides
        from hil.config import load_scenario
        from hil.guest import realtime_period_s

        period = realtime_period_s(scenario.period_s)
        if period != scenario.period_s:
            rt_argv = [*rt_argv, "--set", f"period_s={period!r}"]
            rt_scenario = load_scenario(args.scenario, [*scenario_overrides(args), f"period_s={period!r}"])
            info(f"hil demo: in the User-Mode-Linux guest the real-time runs use period "
                 f"{period * 1e3:g} ms ({rt_scenario.steps} samples per case): every guest system "
                 "call is a round trip on the host, and a 1 kHz pair overruns its slots there; "
                 "1 kHz needs a kernel with SocketCAN (README, 'Under load')")
    sims = []
    for case in scenario.cases:
        t0 = time.perf_counter()
        sims.append(run_case(scenario, case, make_controller(scenario, model)))
        info(f"  in-process lockstep simulation of {case.name}: {time.perf_counter() - t0:.1f} s")

    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="hil-demo-"))
    results: list[dict[str, Any]] = []
    ok = True
    stamp = time.time()
    from hil import relay
    inside = relay.from_env()        # in the namespace: the host's viewer through hil.relay
    viewer, target = live_viewer(args.rerun) if args.rerun else (None, None)
    if viewer is not None:
        info(f"hil demo: live view at {viewer[1]}")
    logs: list[Path] = []
    try:
        for mode in modes:
            for i, case in enumerate(scenario.cases):
                info(f"  over CAN, {mode}, {case.name}: emulator + controller processes ...")
                rt = mode == "realtime"
                log_args, log = _controller_log_args(args, scenario, mode, i, stamp, target)
                status = None if args.json or args.quiet else _Status()
                sc = rt_scenario if rt else scenario
                pair = run_pair(rt_argv if rt else _scenario_argv(args), i, mode, bus, tmp,
                                rt_priority=prio if rt else None,
                                emulator_args=REALTIME_EMULATOR if rt else (),
                                controller_args=(*(REALTIME_CONTROLLER if rt else ()), *log_args),
                                on_progress=status)
                if status is not None:
                    status.done()
                if log is not None and log.exists():
                    logs.append(log)
                    info(f"    log {log}")
                else:
                    log = None
                entry: dict[str, Any] = {"case": case.name, "mode": mode, "period_s": sc.period_s,
                                         "ok": pair.ok,
                                         "log": None if log is None else str(log),
                                         "emulator_rc": pair.emulator_rc,
                                         "controller_rc": pair.controller_rc,
                                         "wall_s": round(pair.wall_s, 2),
                                         "emulator": pair.emulator, "controller": pair.controller}
                if not pair.ok or not pair.emulator_trace.get("t_s", np.empty(0)).size:
                    ok = False
                    entry["ok"] = False
                    info(f"    FAILED (emulator {pair.emulator_rc}, controller "
                         f"{pair.controller_rc}); their output:")
                    for line in (pair.emulator_log + pair.controller_log).splitlines()[-30:]:
                        info(f"    | {line}")
                    results.append(entry)
                    continue
                m = _metrics_of(sc, pair.emulator_trace)
                entry["metrics"] = m
                fell = _fell(sc, pair.emulator_trace)
                if fell is not None:        # a diverged run is a failure, not a footnote
                    entry["ok"] = False
                    entry["diverged"] = fell
                    ok = False
                if mode == "lockstep":
                    same, n_equal, first = bit_identical(pair.emulator_trace["u"], sims[i].u)
                    x_same = np.array_equal(np.c_[pair.emulator_trace["x1"],
                                                  pair.emulator_trace["x2"]], sims[i].x)
                    entry["bit_identical"] = bool(same and x_same)
                    entry["commands_equal"] = n_equal
                    entry["first_difference"] = first
                    ok = ok and same and x_same
                info(f"    done in {pair.wall_s:.1f} s")
                results.append(entry)
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
        if viewer is not None:
            viewer[0].stop()
        if inside is not None:
            inside.close()

    if args.json:
        def plain(m: Any) -> Any:
            return {k: getattr(m, k) for k in m.__dataclass_fields__}
        doc = {"scenario": scenario.name, "controller": scenario.controller.kind, "bus": bus_text,
               "paper_table_3": [{"label": f"paper: {LABELS[k]}", "ise": a, "iae": b}
                                 for k, (a, b) in PAPER_TABLE_3.items()],
               "simulation": [{"case": c.name, "metrics": plain(s.metrics)}
                              for c, s in zip(scenario.cases, sims)],
               "runs": [{**{k: v for k, v in r.items() if k != "metrics"},
                         **({"metrics": plain(r["metrics"])} if "metrics" in r else {})}
                        for r in results],
               "logs": [str(p) for p in logs], "ok": ok}
        print(json.dumps(doc, default=str), file=out)
        return 0 if ok else 1

    print(f"\nISE / IAE of y - y_d ({scenario.name}; the paper states no horizon, so both 10 s "
          f"and 20 s are shown)", file=out)
    head = (f"  {'':<34} {'ISE 10s':>8} {'IAE 10s':>8} {'ISE 20s':>8} {'IAE 20s':>8} "
            f"{'max|u| N':>9}")
    for i, case in enumerate(scenario.cases):
        print(f"\n{case.name}", file=out)
        print(head, file=out)
        if math.isclose(case.x0[0], math.pi / 6, rel_tol=1e-9) and case.x0[1] == 0:
            for kind, (ise, iae) in PAPER_TABLE_3.items():
                print(f"  {'paper: ' + LABELS[kind]:<34} {ise:>8.4f} {iae:>8.4f} {'':>8} {'':>8} {'':>9}  "
                      "(Table 3)", file=out)
        print(_row("in-process lockstep (run_case)", sims[i].metrics), file=out)
        for r in results:
            if r["case"] != case.name:
                continue
            label = f"over CAN, {r['mode']}"
            if r["period_s"] != scenario.period_s:
                label += f", {r['period_s'] * 1e3:g} ms"
            if "metrics" not in r:
                why = (r.get("controller") or {}).get("reason") or \
                    f"exit status {r.get('controller_rc')}/{r.get('emulator_rc')}"
                print(f"  {label:<34} FAILED: {why}", file=out)
                continue
            note = ""
            if r["mode"] == "lockstep":
                n = len(sims[i].u)
                note = (f"commands bit-identical to the simulation: {n}/{n}" if r["bit_identical"]
                        else f"DIFFERENT from the simulation at sample {r['first_difference']}")
            if r.get("diverged"):
                note = (note + "; " if note else "") + f"FAILED, DIVERGED: {r['diverged']}"
            trips = (r.get("emulator") or {}).get("watchdog_trips") or 0
            if trips:  # the plant went to its safe state (force ramped to zero): say so beside the numbers
                note = (note + "; " if note else "") + \
                    f"WATCHDOG TRIPPED {trips}x: plant in safe state, force ramped to 0 (see timing summary)"
            print(_row(label, r["metrics"], note), file=out)
    for r in results:
        c = r.get("controller") or {}
        e = r.get("emulator") or {}
        if not c:
            continue
        print(f"\ntiming summary, {r['mode']}, {r['case']} (controller process):", file=out)
        for line in _timing_lines(c, e):
            print(line, file=out)
    print(f"\nbus: {bus_text}", file=out)
    if logs:
        print("logs (hil log info / hil review / hil replay):", file=out)
        for p in logs:
            print(f"  {p}", file=out)
    elif not args.no_log:
        print("logs: none written", file=out)
    return 0 if ok else 1


def _timing_lines(c: dict[str, Any], e: dict[str, Any]) -> list[str]:
    from hil.nodes.common import format_counts
    from hil.realtime import format_stats

    what = "wake after SENSOR arrival" if c.get("mode") == "lockstep" else "wake lateness"
    lines = [format_stats(what, c.get("lateness_us")),
             format_stats("compute (controller.step)", c.get("compute_us")),
             format_stats("SENSOR rx -> COMMAND tx", c.get("sensor_to_command_us")),
             format_stats("round trip (emulator side)", e.get("round_trip_us"))]
    if c.get("mode") == "realtime":
        lines.append(f"  overruns {c.get('overruns')} (slots skipped {c.get('skipped_slots')}), "
                     f"cycles without a new sensor frame {c.get('stale_sensor_cycles')}; "
                     f"emulator tick overruns {e.get('overruns')}")
    tr_c, tr_e = c.get("transport") or {}, e.get("transport") or {}
    lines.append(f"  frames rejected: controller {format_counts(c.get('rejected', {}))}, emulator "
                 f"{format_counts(e.get('rejected', {}))}; watchdog trips "
                 f"{e.get('watchdog_trips')}; final plant state {e.get('state')}/{e.get('fault')}")
    lines.append(f"  send errors: controller {format_counts(tr_c.get('tx_errors', {}))}, emulator "
                 f"{format_counts(tr_e.get('tx_errors', {}))}; frames dropped "
                 f"{tr_c.get('tx_dropped', 0)} / {tr_e.get('tx_dropped', 0)}")
    return lines
