"""Bring up actuator hardware: find the nodes on a bus and say what they are.

  hil actuator probe --actuator cia402 --bus socketcan:can0 [--node-id N] [--json]
  hil actuator probe --actuator moteus --bus socketcan:can0 [--node-id N] [--json]

cia402: lists every CANopen node that answers an SDO request (or sends a heartbeat, EMCY or
PDO while listening): node id, device type 0x1000 (profile 402 = drive, 406 = encoder),
identity 0x1018 (vendor, product, revision, serial), error register 0x1001, NMT state (from
its heartbeat), CiA 402 state (from statusword 0x6041) and device name 0x1008. Nothing is
written.

  hil actuator probe --actuator odrive --bus socketcan:can0 [--node-id N] [--json]

lists every ODrive axis that sends a CANSimple heartbeat (axis state, axis error) and asks
each for Get_Version (hardware and firmware version; firmware 0.5.x has none). Nothing that
changes an axis is sent.

  hil actuator probe --actuator moteus --bus socketcan:can0 [--node-id N] [--json]

moteus (CAN FD): one query of the identification registers (model 0x100, firmware 0x101,
register map 0x102, serial number 0x120-0x122) with mode, fault, voltage and temperature, to
the broadcast id (or each --node-id); every servo that answers is listed. Nothing is written.

Exit status: 0 = at least one node / axis answered, 1 = none did, 2 = bad option or bus.
"""

from __future__ import annotations

import argparse
import json

from hil.commands._bench import BUS_HELP

HELP = "bring up actuator hardware: 'probe' lists the nodes on a bus"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    pr = sub.add_parser("probe", help="list the CANopen nodes that answer on a bus",
                        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    pr.add_argument("--actuator", default="cia402", choices=["cia402", "odrive", "moteus"],
                    help="actuator protocol to probe (default %(default)s)")
    pr.add_argument("--bus", required=True, metavar="INTERFACE:CHANNEL", help=BUS_HELP)
    pr.add_argument("--node-id", type=int, action="append", metavar="N",
                    help="probe only node N (cia402: 1..127, odrive: 0..63, moteus: 1..126; repeatable); default: all")
    pr.add_argument("--listen-s", type=float, default=0.5, metavar="S",
                    help="how long to listen for answers and heartbeats (default %(default)s)")
    pr.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from hil.errors import ConfigError
    from hil.transport import open_bus, resolve_bus

    if args.actuator == "odrive":
        from hil.drives.odrive import probe as prober
        lo, hi, what = 0, 63, "axis"
    elif args.actuator == "moteus":
        from hil.drives.moteus import probe as prober   # type: ignore[no-redef]
        lo, hi, what = 1, 126, "servo"    # 127 is the broadcast id: what probe asks without --node-id
    else:
        from hil.drives.cia402 import probe as prober   # type: ignore[no-redef]
        lo, hi, what = 1, 127, "node"
    for nid in args.node_id or ():
        if not lo <= nid <= hi:
            raise ConfigError(f"--node-id must be in {lo}..{hi}, got {nid} (--actuator {args.actuator})")
    if not (0 < args.listen_s <= 60):
        raise ConfigError(f"--listen-s must be in (0, 60], got {args.listen_s}")
    choice = resolve_bus(args.bus)
    moteus = args.actuator == "moteus"
    transport = open_bus(choice.spec, fd=moteus, extended=moteus)
    try:   # moteus speaks through the bench's transport; CANopen and ODrive take the python-can bus
        infos: list = prober.probe(transport if moteus else transport.bus, args.node_id,
                                   listen_s=args.listen_s)
    finally:
        transport.close()
    if args.json:
        print(json.dumps({"bus": str(choice), "nodes": [i.as_dict() for i in infos]}))
    else:
        print(f"hil actuator probe: bus {choice}, {len(infos)} {what}(s) answered")
        if infos:
            print("\n".join(prober.format_table(infos)))
    return 0 if infos else 1
