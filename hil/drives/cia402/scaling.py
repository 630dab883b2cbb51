"""The CiA 402 actuator's settings and the scaling every path shares (pure).

Force on the cart <-> drive torque through the transmission (a pulley of radius
``pulley_radius_m`` after a gear of ratio ``gear_ratio``, motor turns per pulley turn):

    torque_motor_nm = force_n * pulley_radius_m / gear_ratio
    target torque 0x6071 [per mille of rated torque 0x6076] = round(1000 * torque / rated)

Angle <-> CiA 406 position value 0x6004: counts = round(angle / q) modulo the total measuring
range 0x6002 (one revolution, single-turn), q = 2 pi / 0x6001; the manager reads counts in
the upper half as negative angles (upright = 0). The in-process run (``hil sim`` with this
actuator) passes values through exactly these functions, so its commands equal, bit for bit,
those of the same run over CANopen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hil.errors import ConfigError

INT16_MAX = 0x7FFF


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be a positive number, got {value!r}")


def _node_id(name: str, value: int) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= 127):
        raise ConfigError(f"{name} must be a CANopen node id in 1..127, got {value!r}")


@dataclass(frozen=True, slots=True)
class Cia402Params:
    """One CiA 402 axis: the drive, the pendulum's CiA 406 encoder, the transmission.

    The motor values (rated torque and current, torque constant, torque slope) describe the
    emulated drive; a manager reads the rated torque from the drive (0x6076) and writes the
    torque limit (0x6072) and the torque slope (0x6087, also the quick-stop ramp).
    """

    drive_node_id: int = 1
    encoder_node_id: int = 2
    manager_node_id: int = 0x7F          # the controller's heartbeat id (0x700 + this)
    pulley_radius_m: float = 0.05        # force = torque * gear_ratio / pulley_radius_m
    gear_ratio: float = 1.0
    rated_torque_mnm: int = 20_000       # 0x6076 of the emulated motor: 20 N m (400 N)
    rated_current_ma: int = 20_000       # 0x6075: 20 A
    torque_constant_unm_per_a: int = 1_000_000   # 0x2000: 1 N m / A
    max_torque_permille: int = 3000      # 0x6072, written by the manager: 60 N m = 1200 N
    torque_slope_permille_s: int = 60_000   # 0x6087: 3000 per mille -> 0 in 50 ms
    heartbeat_period_ms: int = 10        # 0x1017 of every node and of the manager

    def __post_init__(self) -> None:
        _node_id("drive_node_id", self.drive_node_id)
        _node_id("encoder_node_id", self.encoder_node_id)
        _node_id("manager_node_id", self.manager_node_id)
        ids = (self.drive_node_id, self.encoder_node_id, self.manager_node_id)
        if len(set(ids)) != 3:
            raise ConfigError(f"drive_node_id, encoder_node_id and manager_node_id must differ, "
                              f"got {ids}")
        _positive("pulley_radius_m", self.pulley_radius_m)
        _positive("gear_ratio", self.gear_ratio)
        for name, hi in (("rated_torque_mnm", 0xFFFFFFFF), ("rated_current_ma", 0xFFFFFFFF),
                         ("torque_constant_unm_per_a", 0xFFFFFFFF),
                         ("max_torque_permille", 0xFFFF), ("torque_slope_permille_s", 0xFFFFFFFF),
                         ("heartbeat_period_ms", 0xFFFF)):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and 0 < v <= hi):
                raise ConfigError(f"{name} must be an integer in 1..{hi}, got {v!r}")

    @property
    def force_limit_n(self) -> float:
        """The force at the drive's torque limit."""
        return permille_to_force(self.max_torque_permille, self.rated_torque_mnm, self)

    @property
    def force_resolution_n(self) -> float:
        return permille_to_force(1, self.rated_torque_mnm, self)


def force_to_permille(force_n: float, rated_torque_mnm: int, max_permille: int,
                      p: Cia402Params) -> tuple[int, bool]:
    """A force -> (target torque 0x6071 in per mille of rated, clamped to +-max_permille?)."""
    torque_nm = force_n * p.pulley_radius_m / p.gear_ratio
    x = torque_nm * 1e6 / rated_torque_mnm
    lim = min(max_permille, INT16_MAX)
    if not math.isfinite(x):
        return 0, True
    r = round(x)
    if r > lim:
        return lim, True
    if r < -lim:
        return -lim, True
    return r, False


def permille_to_force(permille: float, rated_torque_mnm: int, p: Cia402Params) -> float:
    """Target or actual torque [per mille of rated] -> the force on the cart [N]."""
    torque_nm = permille * rated_torque_mnm * 1e-6
    return torque_nm * p.gear_ratio / p.pulley_radius_m


def angle_to_counts(angle_rad: float, units_per_rev: int) -> int:
    """Encoder position value 0x6004: the angle in counts, modulo one revolution."""
    return round(angle_rad / (2.0 * math.pi / units_per_rev)) % units_per_rev


def counts_to_angle(counts: int, units_per_rev: int) -> float:
    """0x6004 -> angle [rad] in [-pi, pi): the upper half of the range is negative."""
    c = counts % units_per_rev
    if c >= (units_per_rev + 1) // 2:
        c -= units_per_rev
    return c * (2.0 * math.pi / units_per_rev)


@dataclass(frozen=True)
class Cia402Link:
    """What the CANopen wire does to values, for the in-process run (``hil.lockstep.Link``'s
    shape: ``sensor(angle) -> angle``, ``command(force) -> force``)."""

    params: Cia402Params
    units_per_rev: int

    def __post_init__(self) -> None:
        if not (isinstance(self.units_per_rev, int) and self.units_per_rev > 1):
            raise ConfigError("a CiA 406 encoder needs sensor.counts_per_rev > 1 (an ideal "
                              f"sensor cannot be sent as counts), got {self.units_per_rev!r}")

    def sensor(self, angle_rad: float) -> float:
        return counts_to_angle(angle_to_counts(angle_rad, self.units_per_rev), self.units_per_rev)

    def command(self, force_n: float) -> float:
        p = self.params
        permille, _ = force_to_permille(force_n, p.rated_torque_mnm, p.max_torque_permille, p)
        return permille_to_force(permille, p.rated_torque_mnm, p)
