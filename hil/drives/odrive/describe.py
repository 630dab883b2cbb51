"""The README's ODrive CANSimple table, generated from the shipped DBC files (read with
cantools) and the roles this bench gives each message: ``python -m hil.drives.odrive.describe``."""

from __future__ import annotations

from typing import Any

from hil.drives.odrive import protocol as P

C = P.Cmd
ROLES = {   # command -> (direction, when)
    C.GET_VERSION: ("controller ⇄ each axis", "hil actuator probe (request: RTR or 0 bytes)"),
    C.HEARTBEAT: ("each axis → controller", "every heartbeat_rate_ms, and at once on a change"),
    C.SET_AXIS_STATE: ("controller → motor axis", "bring-up / re-arm: CLOSED_LOOP_CONTROL (8); stop: IDLE (1)"),
    C.GET_ENCODER_ESTIMATES: ("each axis → controller", "every encoder_every samples; the pendulum axis' paces the cycle"),
    C.SET_CONTROLLER_MODE: ("controller → motor axis", "bring-up / re-arm: TORQUE_CONTROL (1), PASSTHROUGH (1)"),
    C.SET_INPUT_TORQUE: ("controller → motor axis", "every cycle (feeds the axis watchdog)"),
    C.CLEAR_ERRORS: ("controller → axis with an error", "only on an explicit re-arm (or --rearm at bring-up)"),
}


def describe_odrive(motor_id: int = 1, pendulum_id: int = 2) -> str:
    rows = ["| Cmd | Message (DBC) | Id, motor / pendulum axis | Direction | When | Bytes | Signal | Type | Unit |",
            "|---|---|---|---|---|---|---|---|---|"]
    for cmd, (direction, when) in ROLES.items():
        m = P.message(cmd)
        ids = f"0x{P.arbitration_id(motor_id, cmd):03X} / 0x{P.arbitration_id(pendulum_id, cmd):03X}"
        name = m.name.split("_", 1)[1]
        sigs: list[Any] = sorted(m.signals, key=lambda s: s.start) or [None]
        for j, s in enumerate(sigs):
            if j:               # the message's columns once, on its first signal
                cmd_c = name_c = ids_c = dir_c = when_c = ""
            else:
                cmd_c, name_c, ids_c, dir_c, when_c = f"0x{cmd:02X}", name, ids, direction, when
            if s is None:
                rows.append(f"| 0x{cmd:02X} | {name} | {ids} | {direction} | {when} | 0 | – | – | – |")
                continue
            span = f"{s.start // 8}" if s.length <= 8 else f"{s.start // 8}–{(s.start + s.length - 1) // 8}"
            if s.length < 8:
                span += f" bit {s.start % 8}"
            kind = "float32" if s.is_float else f"{'int' if s.is_signed else 'uint'}{s.length}"
            rows.append(f"| {cmd_c} | {name_c} | {ids_c} | {dir_c} | {when_c} | {span} | {s.name} "
                        f"| {kind} | {s.unit or '–'} |")
    rows += ["", f"Arbitration id = node_id << 5 | cmd (node ids {motor_id}: motor axis, "
             f"{pendulum_id}: pendulum axis; 0..63). Classic CAN, little endian. Sources: "
             "`hil/drives/odrive/odrive-cansimple.dbc` (ODrive's, firmware 0.5.6) and "
             "`hil/drives/odrive/odrive-get-version.dbc` (Get_Version, from the 0.6 documentation)."]
    return "\n".join(rows)


if __name__ == "__main__":
    print(describe_odrive())
