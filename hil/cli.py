"""The `hil` command line: one subcommand per module in hil/commands.

Each command module has HELP (one line), add_arguments(parser) and run(args) -> exit code.
Errors of the bench (HilError) print one clear line and exit 2; nothing else calls sys.exit.

Start-up stays fast: the command modules import nothing heavy at module level (numpy, scipy,
python-can, cantools, rerun, ... are imported inside add_arguments / run), and only the
command being run gets its arguments added, so `hil --help` and `hil --version` import none
of them (tests/test_cli.py checks it; bench/bench_cli.py measures it).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from hil import __version__
from hil.errors import HilError

COMMANDS = ("sim", "compare", "sweep", "excite", "train", "emulate", "control", "actuator", "log",
            "review", "replay", "demo", "jitter", "soak", "campaign")


def _chosen(argv: list[str]) -> str | None:
    """The command named in argv (the first argument that is not an option), if any."""
    return next((a for a in argv if not a.startswith("-")), None)


def parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; with `command`, only that subcommand gets its options (the
    others' option definitions, and what they import, are skipped; "" skips all)."""
    ap = argparse.ArgumentParser(
        prog="hil",
        description="Hardware-in-the-loop bench for the observer-based adaptive fuzzy wavelet "
                    "network controller (AFWNC) over CAN.",
        epilog="Run 'hil COMMAND --help' for the options of each command.")
    ap.add_argument("--version", action="version", version=f"hil {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        mod = importlib.import_module(f"hil.commands.{name}")
        p = sub.add_parser(name, help=mod.HELP, description=mod.__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        if command is None or name == command:
            mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser(_chosen(argv) or "").parse_args(argv)
    try:
        return int(args._run(args))
    except HilError as e:
        print(f"hil {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hil {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:              # `hil log info x.mcap | head`: the reader left; no traceback
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
