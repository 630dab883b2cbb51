"""Inspect and export MCAP logs written by hil sim / control / demo.

  hil log info FILE.mcap [--json] [--recover]
      channels and message counts, duration and rates, bytes per cycle, timing summary
      (loop lateness, compute time, sensor-to-command latency, overruns), faults (Status
      flags, CAN *_STATUS faults decoded with the embedded DBC, recorder events), recorder
      drops, the run's config / case / versions.

  hil log export FILE.mcap --format blf|asc|csv [-o OUT] [--clock log|monotonic] [--recover]
      every raw CAN frame, sent and received, through python-can's BLF / ASC / CSV writers
      (open them in CANalyzer, SavvyCAN, python-can's `can.logger` tools, ...).

A log that was not finalised (the run was killed) is refused with exit status 2 unless
--recover is given; then everything up to its last complete chunk is read.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "inspect an MCAP log (info) or export its raw CAN frames to BLF / ASC / CSV (export)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="log_command", metavar="SUBCOMMAND", required=True)
    i = sub.add_parser("info", help="summarise a log", description="Summarise a log: channels, counts, "
                       "duration, rates, timing, faults.")
    i.add_argument("log", metavar="FILE.mcap")
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.add_argument("--recover", action="store_true", help="read a log that was not finalised up to its last "
                   "complete chunk")
    e = sub.add_parser("export", help="write the raw CAN frames as BLF, ASC or CSV (python-can writers)",
                       description="Write the raw CAN frames of a log with python-can's writers.")
    e.add_argument("log", metavar="FILE.mcap")
    e.add_argument("--format", required=True, choices=("blf", "asc", "csv"))
    e.add_argument("-o", "--output", metavar="OUT", help="output file (default: FILE with the format's suffix)")
    e.add_argument("--clock", choices=("log", "monotonic"), default="log",
                   help="timestamps: 'log' = MCAP log_time, Unix epoch (default); 'monotonic' = the bench clock")
    e.add_argument("--recover", action="store_true", help="read a log that was not finalised")


def run(args: argparse.Namespace) -> int:
    if args.log_command == "info":
        from logs.info import format_info, summarize

        d = summarize(args.log, recover=args.recover)
        print(json.dumps(d) if args.json else format_info(d))
        return 0
    from hil.commands._paths import output_file
    from logs.info import export_frames

    out = args.output or str(Path(args.log).with_suffix(f".{args.format}"))
    output_file(out, "-o")
    n = export_frames(args.log, out, args.format, recover=args.recover, clock=args.clock)
    print(f"wrote {n} frames to {out}")
    return 0
