"""Run a fault-injection campaign: every case with its faults, checked against its expected outcome.

CAMPAIGN is a shipped campaign (default: every bus and plant fault kind on the bench actuator,
lockstep; realtime: process, interface and bus faults on SocketCAN vcan0, run it where vcan0
exists, e.g. inside hil/guest/vcan-guest) or a TOML file (format in hil/studies/campaign.py and
the README). Real-time cases run one at a time after the lockstep pool; one that fails while the
machine stalled at least as long as its shortest timeout is INCONCLUSIVE (not a pass). Each case runs with its faults and
is compared with the same case run fault-free; cases run in a pool of --jobs processes.
Writes to DIR: report.md (expected vs observed per check, pass/fail per case), results.json
(the same, with the evidence: times, counters, log path) and one MCAP log per case
(the faults are events in it: `hil review DIR/CASE.mcap`).
Exit code: 0 when every expectation holds, 1 on any violation, 2 on a bad campaign file.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

HELP = "run a fault-injection campaign; write report.md, results.json and one MCAP per case"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("campaign", metavar="CAMPAIGN", nargs="?", default="default",
                   help="a shipped campaign (default) or a campaign TOML file")
    p.add_argument("--out", metavar="DIR", default="runs/campaign",
                   help="output directory (default: %(default)s)")
    p.add_argument("--jobs", metavar="N", type=int, default=min(2, os.cpu_count() or 1),
                   help="worker processes (default: %(default)s; 1 runs in this process)")
    p.add_argument("--case", metavar="NAME", action="append",
                   help="run only these cases (repeatable)")
    p.add_argument("--json", action="store_true", help="print results.json on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from hil.errors import ConfigError
    from hil.studies.campaign import load_campaign, results_doc, run_campaign, write_report

    if args.jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {args.jobs}")
    campaign = load_campaign(args.campaign)
    if args.case:
        names = {c.name for c in campaign.cases}
        for n in args.case:
            if n not in names:
                raise ConfigError(f"--case {n!r}: no such case (cases: {', '.join(sorted(names))})")
        campaign = replace(campaign, cases=tuple(c for c in campaign.cases if c.name in args.case))
    quiet = args.quiet or args.json
    bar = None
    if not quiet:
        from tqdm import tqdm
        from hil.studies.campaign import NEEDS_REFERENCE
        refs = len({c.reference_key() for c in campaign.cases if NEEDS_REFERENCE & set(c.expect)})
        bar = tqdm(total=len(campaign.cases) + refs, unit="run", desc=f"campaign {campaign.name}",
                   file=sys.stderr)

    def progress(name: str) -> None:
        if bar is not None:
            bar.set_postfix_str(name[:40])
            bar.update(1)

    try:
        results, wall = run_campaign(campaign, args.out, jobs=args.jobs, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    doc = results_doc(campaign, results, wall)
    md, js = write_report(args.out, doc)
    if args.json:
        print(json.dumps(doc, default=str))
    else:
        for r in results:
            print(f"{r.status}  {r.spec.name}"
                  + (f"  (the machine stalled {r.observed.realtime.stall_ms:g} ms, "
                     f">= the case's shortest timeout)" if r.inconclusive else ""))
            if r.error:
                print(f"      error: {r.error}")
            for ch in r.checks:
                if not ch.passed:
                    print(f"      {ch.name}: expected {ch.expected}, observed {ch.observed}")
        print(f"\n{doc['passed']} passed, {doc['failed']} failed"
              + (f" ({doc['inconclusive']} inconclusive)" if doc["inconclusive"] else "")
              + f" in {wall:.1f} s; "
              f"report {md}, results {js}")
    return 0 if doc["failed"] == 0 else 1
