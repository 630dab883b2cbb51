"""Subcommands of `hil`; each module: HELP, add_arguments(parser), run(args) -> int."""

import argparse


def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    """SCENARIO, --controller, --actuator, --model and --set, shared by every command that
    runs a scenario."""
    from hil.config import scenario_names

    p.add_argument("scenario", metavar="SCENARIO",
                   help=f"a shipped scenario ({', '.join(scenario_names())}) or a TOML file")
    p.add_argument("--controller", metavar="KIND", help="controller kind (afwnc, hafc, afnc, ...); "
                   "the same as --set controller.kind=KIND")
    add_actuator_argument(p)
    p.add_argument("--model", metavar="FILE", help="model file (JSON) for the controller; "
                   "default: the scenario's controller.model, else the shipped default model")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set plant.m=0.2 "
                        "--set controller.force_limit_n=50 (repeatable)")


def add_actuator_argument(p: argparse.ArgumentParser) -> None:
    """--actuator: checked with the scenario (actuator.kind), so that building the parser
    imports nothing heavy."""
    p.add_argument("--actuator", metavar="KIND",
                   help="actuator protocol of the nodes and of the in-process link: bench (the "
                        "bench's DBC protocol), cia402 (CiA 402 over CANopen), odrive (ODrive "
                        "CANSimple) or moteus (one moteus servo over CAN FD); the same as --set "
                        "actuator.kind=KIND (default: the scenario's, else bench)")


def scenario_overrides(args: argparse.Namespace) -> list[str]:
    """--set items plus --controller and --actuator, in the order they take effect."""
    extra = [f"controller.kind={args.controller!r}"] if args.controller else []
    if getattr(args, "actuator", None):
        extra.append(f"actuator.kind={args.actuator!r}")
    return extra + list(args.overrides)


def add_executor_arguments(p: argparse.ArgumentParser, what: str) -> None:
    """--executor, --jobs, --ray-address, shared by the commands that fan work out (sweep, train)."""
    p.add_argument("--executor", choices=("local", "ray", "serial"), default="local",
                   help=f"where {what} run: local, a process pool on this machine (default); ray, on Ray "
                        "(a local one unless --ray-address; needs pip install 'hil[ray]'); serial, in this process")
    p.add_argument("--jobs", metavar="N", type=int,
                   help="workers of the local pool / CPUs of a local Ray (default: all cores)")
    p.add_argument("--ray-address", metavar="ADDR",
                   help="an existing Ray cluster ('auto', or ray://HOST:PORT); implies --executor ray")


def executor_from_args(args: argparse.Namespace, tasks: int | None = None):
    """The executor the options ask for; serial when there is at most one task."""
    from hil.studies.executors import make_executor

    kind = "ray" if args.ray_address else args.executor
    if tasks is not None and tasks <= 1 and kind == "local":
        kind = "serial"
    return make_executor(kind, args.jobs, args.ray_address)
