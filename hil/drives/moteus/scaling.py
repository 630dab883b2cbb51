"""What the moteus wire does to values (pure; the drive, the emulator and the in-process
lockstep share these functions, so a run over CAN FD equals ``hil sim --actuator moteus`` bit
for bit).

* The pendulum angle: moteus' auxiliary encoder, register 0x052 (encoder 1 position), in
  revolutions as float32: ``angle = f32(angle / TAU) * TAU``.
* The force: the controller's set-point, clamped to ``max_force_n``, becomes the feedforward
  torque (register 0x022, float32) of a position-mode command with kp_scale = kd_scale = 0:
  ``force = force_n(f32(torque_nm(clamp(force))))`` (``ActuatorConfig``'s transmission).
"""

from __future__ import annotations

import math
import struct

from hil.drives import ActuatorConfig, Link
from hil.errors import ConfigError

TAU = 2.0 * math.pi
CLIENT_ID = 0                       # the controller's source id (moteus' default)
BROADCAST_ID = 0x7F
_F32 = struct.Struct("<f")


def f32(x: float) -> float:
    """x rounded to float32 as the wire carries it (struct, as the moteus library packs it)."""
    return float(_F32.unpack(_F32.pack(x))[0])


def clamp(x: float, limit: float) -> float:
    return -limit if x < -limit else (limit if x > limit else x)


def servo_id_of(config: ActuatorConfig) -> int:
    """The moteus id of the servo (actuator.node_id); 127 is moteus' broadcast address."""
    sid = config.node_id
    if not 1 <= sid <= 126:
        raise ConfigError(f"actuator.node_id must be a moteus id in 1..126 (127 is broadcast), "
                          f"got {sid!r}")
    return sid


def max_torque_nm(config: ActuatorConfig) -> float:
    """The servo's torque limit as the wire carries it (float32 of max_force_n's torque)."""
    return f32(config.torque_nm(config.max_force_n))


def moteus_link(config: ActuatorConfig) -> Link:
    lim = config.max_force_n
    return Link(lambda angle_rad: f32(angle_rad / TAU) * TAU,
                lambda force_n: config.force_n(f32(config.torque_nm(clamp(force_n, lim)))))
