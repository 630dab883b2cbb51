"""The README's CiA 402 protocol tables, generated from the shipped EDS files (read with the
`canopen` library) and the manager's PDO and SDO plans: ``python -m hil.drives.cia402.describe``."""

from __future__ import annotations

import canopen
from canopen import objectdictionary as od

from hil.drives.cia402 import profile as P
from hil.drives.cia402.manager import PDO_PLAN, SDO_PLAN

_TYPES = {od.BOOLEAN: "BOOLEAN", od.INTEGER8: "INTEGER8", od.INTEGER16: "INTEGER16",
          od.INTEGER32: "INTEGER32", od.UNSIGNED8: "UNSIGNED8", od.UNSIGNED16: "UNSIGNED16",
          od.UNSIGNED32: "UNSIGNED32", od.REAL32: "REAL32", od.VISIBLE_STRING: "VISIBLE_STRING"}
_COB = {"drive RPDO": P.RPDO_BASE, "drive TPDO": P.TPDO_BASE, "encoder TPDO": P.TPDO_BASE}


def _var(dictionary: od.ObjectDictionary, index: int, sub: int = 0) -> od.ODVariable:
    obj = dictionary[index]
    return obj if isinstance(obj, od.ODVariable) else obj[sub]


def _type(v: od.ODVariable) -> str:
    t = v.data_type
    return "–" if t is None else _TYPES.get(t, hex(t))


def describe_cia402(drive_id: int = 1, encoder_id: int = 2) -> str:
    """Markdown: the cyclic PDOs (bytes, objects, units), then the SDO bring-up."""
    ods = {"drive": canopen.import_od(str(P.DRIVE_EDS), drive_id),
           "encoder": canopen.import_od(str(P.ENCODER_EDS), encoder_id)}
    ids = {"drive": drive_id, "encoder": encoder_id}
    rows = ["| PDO | COB-ID | Direction | Trigger | Bytes | Object | Name | Type | Unit |",
            "|---|---|---|---|---|---|---|---|---|",
            f"| SYNC | 0x{P.SYNC_ID:03X} | controller → all | every period | 0 | – | "
            "SYNC counter 1..240 | UNSIGNED8 | – |"]
    for name, maps in PDO_PLAN.items():
        node = name.split()[0]
        d = ods[node]
        for number, objects in maps.items():
            cob = _COB[name][number - 1] + ids[node]
            direction = "controller → drive" if "RPDO" in name else f"{node} → controller"
            trigger = "acts at the next SYNC" if "RPDO" in name else "on every SYNC"
            offset = 0
            for index in objects:
                v = _var(d, index)
                size = len(v) // 8
                span = str(offset) if size == 1 else f"{offset}–{offset + size - 1}"
                note = " (emulator only)" if index == P.SAMPLE_COUNTER else ""
                rows.append(f"| {name.split()[0]} {'RPDO' if 'RPDO' in name else 'TPDO'}{number}"
                            f" | 0x{cob:03X} | {direction} | {trigger} | {span} | 0x{index:04X} "
                            f"| {v.name}{note} | {_type(v)} "
                            f"| {v.unit or '–'} |")
                offset += size
    rows += ["", "| Node | Object | Name | Type | Access | Bring-up |", "|---|---|---|---|---|---|"]
    for who, index, sub, what in SDO_PLAN:
        for node in (("drive", "encoder") if who == "both" else (who,)):
            d = ods[node]
            if index not in d:
                continue
            var = _var(d, index, sub) if sub or isinstance(d[index], od.ODVariable) else None
            label = f"0x{index:04X}" + (f":{sub}" if sub else "")
            if var is None:   # a record: name the record
                rows.append(f"| {node} | {label} | {d[index].name} | RECORD | – | {what} |")
            else:
                rows.append(f"| {node} | {label} | {var.name} | {_type(var)} | "
                            f"{var.access_type} | {what} |")
    rows += ["", f"Node ids {drive_id} (drive) and {encoder_id} (encoder), the manager's "
             "heartbeat 0x77F (node id 0x7F); NMT 0x000, EMCY 0x080 + id, heartbeat 0x700 + id, "
             "SDO 0x600/0x580 + id. Classic CAN, little endian. Sources: "
             "`hil/drives/cia402/servo_drive.eds`, `hil/drives/cia402/encoder.eds`."]
    return "\n".join(rows)


if __name__ == "__main__":
    print(describe_cia402())
