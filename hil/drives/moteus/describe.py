"""The README's moteus protocol table, generated from the frames the drive really sends (built
by the `moteus` library) and the emulated servo's reply, decoded with the register table:
``python -m hil.drives.moteus.describe``."""

from __future__ import annotations

from hil.drives import ActuatorConfig, ActuatorKind
from hil.drives.moteus import registers as R
from hil.drives.moteus.drive import MoteusDrive
from hil.drives.moteus.servo import MoteusServo, ServoParams

UNITS = {R.Reg.POSITION: "rev", R.Reg.VELOCITY: "rev/s", R.Reg.TORQUE: "N·m",
         R.Reg.COMMAND_POSITION: "rev (NaN: hold)", R.Reg.COMMAND_VELOCITY: "rev/s",
         R.Reg.COMMAND_FEEDFORWARD_TORQUE: "N·m", R.Reg.COMMAND_KP_SCALE: "–",
         R.Reg.COMMAND_KD_SCALE: "–", R.Reg.ENCODER_1_POSITION: "rev (the pendulum)",
         R.Reg.ENCODER_1_VELOCITY: "rev/s (NaN in the emulator)",
         R.Reg.MILLISECOND_COUNTER: "ms (emulator: plant time)", R.Reg.MODE: "0 stop, 10 position",
         R.Reg.FAULT: "moteus fault code"}
TYPES = {R.Type.INT8: "int8", R.Type.INT16: "int16", R.Type.INT32: "int32", R.Type.FLOAT: "float32"}


def _regs(start: int, count: int) -> str:
    names = []
    for r in range(start, start + count):
        name = R.Reg(r).name.lower() if r in R.Reg._value2member_map_ else "?"
        unit = UNITS.get(r)  # type: ignore[call-overload]
        names.append(f"0x{r:03x} {name}" + (f" [{unit}]" if unit else ""))
    return "; ".join(names)


def _rows(frame: str, aid: int, direction: str, when: str, data: bytes) -> list[str]:
    src, dst, reply, _ = R.split_id(aid)
    head = (f"| {frame} | 0x{aid & 0x1FFFFFFF:04X} | {direction} | {when} | {len(data)} ")
    rows = []
    i = 0
    while i < len(data):
        op = data[i]
        if op == R.NOP:
            rows.append(head + f"| 0x50 ×{len(data) - i} | NOP padding to a CAN FD length | – |")
            break
        kind = {R.WRITE: "write", R.READ: "read", R.REPLY: "reply"}[op & 0xF0]
        typ = R.Type((op >> 2) & 3)
        count, j = R._count(data, op, i + 1)
        start, j = R.varuint(data, j)
        size = R.INT_STRUCT[typ].size * count if kind != "read" else 0
        rows.append(head + f"| 0x{op:02x} {kind} {TYPES[typ]} ×{count} | {_regs(start, count)} "
                    f"| {data[i:j + size].hex(' ')} |")
        i = j + size
    return rows


def describe_moteus() -> str:
    cfg = ActuatorConfig(kind=ActuatorKind.MOTEUS)
    drive = MoteusDrive(cfg, 1e-3)
    servo = MoteusServo(ServoParams.of(cfg, 100_000_000))
    q_id, q = drive.begin_cycle(0)[0]
    c_id, c = drive.setpoint(10.0, 0)[0]
    s_id, s = drive.safe_setpoint(0)[0]
    servo.handle(c_id, c, 0, 0)
    servo.angle_rad = 0.5235987755982988
    reply = servo.handle(q_id, q, 0, 0).reply
    assert reply is not None
    rows = ["| Frame | Id (29 bit) | Direction | When | Bytes | Subframe | Registers | Example bytes |",
            "|---|---|---|---|---|---|---|---|"]
    rows += _rows("query", q_id, "controller → servo", "the first slot's, alone (reply bit 0x8000)", q)
    rows += _rows("reply", reply[0], "servo → controller", "answers the query", reply[1])
    rows += _rows("command", c_id, "controller → servo",
                  "after the step: 10 N = 0.5 N·m, with the next slot's query", c)
    rows += _rows("stop", s_id, "controller → servo", "safe set-point, re-arm, bring-down", s)
    rows += ["", "Ids: destination | 0x8000 (reply requested) | source << 8 (the controller is "
             "source 0, the servo `actuator.node_id`, default 1; 0x7F broadcasts), sent as 29-bit "
             "CAN FD frames with bit-rate switch; values little endian. Integer resolutions "
             "(moteus' register reference): position 0.01 / 0.0001 / 0.00001 rev, velocity "
             "0.1 / 0.00025 / 0.00001 rev/s, torque 0.5 / 0.01 / 0.001 N·m for int8 / int16 / "
             "int32; the bench uses float32 for every value. Sources: `hil/drives/moteus/drive.py`"
             " (the `moteus` library's frames), `hil/drives/moteus/registers.py`."]
    return "\n".join(rows)


if __name__ == "__main__":
    print(describe_moteus())
