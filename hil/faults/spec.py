"""The ``[[fault]]`` table of a scenario or campaign case: one validated FaultSpec per entry.

Every fault has a kind, a target (a frame name for bus faults, ``m``/``l`` for a parameter
jump, ``controller``/``plant`` for a node fault), a start (``start_sample``, or ``start_s``
in real time), an optional length (``duration_samples`` / ``duration_s``; none: to the end)
and an optional ``count`` (the most frames or samples it touches), plus the kind's own
parameters (KIND_PARAMS). A key that the kind does not take, a missing one or a bad value is
a ConfigError naming ``fault[i].key`` and the value, raised before anything moves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from hil.drives import ALIASES, WIRE_NAMES
from hil.errors import ConfigError
from hil.protocol import FRAME_IDS
from hil.protocol.codec import DATABASE
from plant_emulator.faults import PlantFault, PlantFaultKind


class FaultKind(StrEnum):
    # on the bus (hil.faults.bus.FaultyTransport), both modes
    DROP = "drop"
    DELAY = "delay"
    DUPLICATE = "duplicate"
    REORDER = "reorder"
    CORRUPT = "corrupt"
    STALE_COUNTER = "stale_counter"
    SKIP_COUNTER = "skip_counter"
    SPOOF = "spoof"
    BABBLE = "babble"
    # of a process or the interface (the campaign runner, real time on SocketCAN only)
    BUS_DOWN = "bus_down"
    NODE_STOP = "node_stop"
    NODE_KILL = "node_kill"
    # in the plant (plant_emulator.faults via the emulation)
    SENSOR_STUCK = "sensor_stuck"
    SENSOR_OFFSET = "sensor_offset"
    SENSOR_NOISE = "sensor_noise"
    SENSOR_NAN = "sensor_nan"
    ACTUATOR_SATURATION = "actuator_saturation"
    DEAD_BAND = "dead_band"
    LOST_TORQUE = "lost_torque"
    SIGN_FLIP = "sign_flip"
    PARAMETER_JUMP = "parameter_jump"


BUS_KINDS = frozenset({FaultKind.DROP, FaultKind.DELAY, FaultKind.DUPLICATE, FaultKind.REORDER,
                       FaultKind.CORRUPT, FaultKind.STALE_COUNTER, FaultKind.SKIP_COUNTER,
                       FaultKind.SPOOF, FaultKind.BABBLE})
PROCESS_KINDS = frozenset({FaultKind.BUS_DOWN, FaultKind.NODE_STOP, FaultKind.NODE_KILL})
PLANT_KINDS = frozenset(FaultKind) - BUS_KINDS - PROCESS_KINDS
FRAME_NAMES = {DATABASE.get_message_by_frame_id(i).name: i for i in sorted(FRAME_IDS)}
TARGETS = {k: (*v, *ALIASES) for k, v in {"bench": tuple(FRAME_NAMES), **WIRE_NAMES}.items()}
E2E_KINDS = frozenset({FaultKind.STALE_COUNTER, FaultKind.SKIP_COUNTER})
NODES = ("controller", "plant")
CORRUPT_FIELDS = ("payload", "crc", "counter")

COMMON = ("kind", "target", "start_sample", "start_s", "duration_samples", "duration_s", "count")
# kind -> (required parameters, optional parameters with their defaults)
KIND_PARAMS: dict[FaultKind, tuple[tuple[str, ...], dict[str, Any]]] = {
    FaultKind.DROP: ((), {"probability": 1.0, "burst": 1}),
    FaultKind.DELAY: (("delay_ms",), {"jitter_ms": 0.0}),
    FaultKind.DUPLICATE: ((), {"probability": 1.0}),
    FaultKind.REORDER: ((), {"probability": 1.0}),
    FaultKind.CORRUPT: ((), {"field": "payload", "bits": 1, "probability": 1.0}),
    FaultKind.STALE_COUNTER: ((), {"probability": 1.0}),
    FaultKind.SKIP_COUNTER: ((), {"skip": 2, "probability": 1.0}),
    FaultKind.SPOOF: (("value",), {}),
    FaultKind.BABBLE: ((), {"frames_per_sample": 3, "frame_id": 0}),
    FaultKind.BUS_DOWN: ((), {}),
    FaultKind.NODE_STOP: ((), {}),
    FaultKind.NODE_KILL: ((), {}),
    FaultKind.SENSOR_STUCK: ((), {}),
    FaultKind.SENSOR_OFFSET: (("value",), {}),
    FaultKind.SENSOR_NOISE: (("value",), {}),
    FaultKind.SENSOR_NAN: ((), {}),
    FaultKind.ACTUATOR_SATURATION: (("value",), {}),
    FaultKind.DEAD_BAND: (("value",), {}),
    FaultKind.LOST_TORQUE: ((), {"value": 0.0}),
    FaultKind.SIGN_FLIP: ((), {}),
    FaultKind.PARAMETER_JUMP: (("value",), {}),
}
PARAM_TYPES = {"probability": float, "burst": int, "delay_ms": float, "jitter_ms": float,
               "field": str, "bits": int, "skip": int, "value": float, "frames_per_sample": int,
               "frame_id": int}


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """One validated ``[[fault]]`` entry (see the module docstring and the README's table)."""

    kind: FaultKind
    target: str = ""
    start_sample: int | None = None
    start_s: float | None = None
    duration_samples: int | None = None
    duration_s: float | None = None
    count: int | None = None
    probability: float = 1.0
    burst: int = 1
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    field: str = "payload"
    bits: int = 1
    skip: int = 2
    value: float = 0.0
    frames_per_sample: int = 3
    frame_id: int = 0

    @property
    def timed(self) -> bool:
        """Positioned by time (start_s) rather than by sample."""
        return self.start_s is not None

    def window(self, period_ns: int, lockstep: bool) -> tuple[int, int | None]:
        """(start, end) in samples (lockstep) or ns since the start (real time)."""
        if lockstep:
            if self.timed or self.duration_s is not None:
                raise ConfigError(f"fault {self.kind}: lockstep positions faults by sample; give "
                                  f"start_sample/duration_samples, not start_s/duration_s")
            start = self.start_sample or 0
            return start, None if self.duration_samples is None else start + self.duration_samples
        start_ns = (round(self.start_s * 1e9) if self.start_s is not None
                    else (self.start_sample or 0) * period_ns)
        if self.duration_s is not None:
            return start_ns, start_ns + round(self.duration_s * 1e9)
        if self.duration_samples is not None:
            return start_ns, start_ns + self.duration_samples * period_ns
        return start_ns, None

    def sample_window(self, period_s: float) -> tuple[int, int | None]:
        """(first sample, first sample after) of a plant fault; times rounded to samples."""
        start = (self.start_sample if self.start_s is None else round(self.start_s / period_s)) or 0
        if self.duration_samples is not None:
            return start, start + self.duration_samples
        if self.duration_s is not None:
            return start, start + round(self.duration_s / period_s)
        if self.count is not None:
            return start, start + self.count
        return start, None

    def describe(self) -> str:
        where = (f"from {self.start_s:g} s" if self.timed else f"from sample {self.start_sample or 0}")
        extra = []
        if self.duration_samples is not None:
            extra.append(f"for {self.duration_samples} samples")
        if self.duration_s is not None:
            extra.append(f"for {self.duration_s:g} s")
        if self.count is not None:
            extra.append(f"count {self.count}")
        _, optional = KIND_PARAMS[self.kind]
        params = [f"{p}={getattr(self, p)}" for p in (*KIND_PARAMS[self.kind][0], *optional)]
        target = f" {self.target}" if self.target else ""
        return " ".join([f"{self.kind.value}{target}", where, *extra, *params])


def _number(value: Any, tp: type, key: str) -> Any:
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key} must be a number, got {value!r}")
    if tp is int:
        if not isinstance(value, int):
            raise ConfigError(f"{key} must be an integer, got {value!r}")
        return value
    if not math.isfinite(value):
        raise ConfigError(f"{key} must be a finite number, got {value!r}")
    return float(value)


def parse_fault(entry: Any, key: str) -> FaultSpec:
    """One ``[[fault]]`` table -> FaultSpec, or ConfigError naming key.field and the value."""
    if not isinstance(entry, dict):
        raise ConfigError(f"{key} must be a table, got {entry!r}")
    raw_kind = entry.get("kind")
    if raw_kind not in {k.value for k in FaultKind}:
        raise ConfigError(f"{key}.kind must be one of {', '.join(k.value for k in FaultKind)}, "
                          f"got {raw_kind!r}")
    kind = FaultKind(str(raw_kind))
    required, optional = KIND_PARAMS[kind]
    allowed = set(COMMON) | set(required) | set(optional)
    for name in entry:
        if name not in allowed:
            raise ConfigError(f"unknown key {key}.{name} for kind {kind.value} "
                              f"(its keys: {', '.join(sorted(allowed))})")
    for name in required:
        if name not in entry:
            raise ConfigError(f"{key}.{name} is required for kind {kind.value}")
    kw: dict[str, Any] = {"kind": kind}
    for name in ("start_sample", "duration_samples", "count"):
        if name in entry:
            kw[name] = _number(entry[name], int, f"{key}.{name}")
    for name in ("start_s", "duration_s"):
        if name in entry:
            kw[name] = _number(entry[name], float, f"{key}.{name}")
    for name in (*required, *optional):
        if name in entry:
            kw[name] = _number(entry[name], PARAM_TYPES[name], f"{key}.{name}")
    if "target" in entry:
        kw["target"] = _number(entry["target"], str, f"{key}.target")
    spec = FaultSpec(**kw)
    _validate(spec, key)
    return spec


def _validate(f: FaultSpec, key: str) -> None:
    def bad(name: str, why: str) -> ConfigError:
        return ConfigError(f"{key}.{name} {why}, got {getattr(f, name)!r}")

    if f.start_sample is not None and f.start_s is not None:
        raise ConfigError(f"{key}: give start_sample or start_s, not both")
    if f.duration_samples is not None and f.duration_s is not None:
        raise ConfigError(f"{key}: give duration_samples or duration_s, not both")
    for name in ("start_sample",):
        if getattr(f, name) is not None and getattr(f, name) < 0:
            raise bad(name, "must be >= 0")
    if f.start_s is not None and f.start_s < 0:
        raise bad("start_s", "must be >= 0")
    for name in ("duration_samples", "count"):
        if getattr(f, name) is not None and getattr(f, name) < 1:
            raise bad(name, "must be >= 1")
    if f.duration_s is not None and not f.duration_s > 0:
        raise bad("duration_s", "must be > 0")
    if not 0.0 < f.probability <= 1.0:
        raise bad("probability", "must be in (0, 1]")
    kind = f.kind
    if kind in BUS_KINDS and kind is not FaultKind.BABBLE:
        if not any(f.target in names for names in TARGETS.values()):
            raise bad("target", "must be a frame of the actuator's protocol ("
                      + "; ".join(f"{k}: {', '.join(v)}" for k, v in TARGETS.items()) + ")")
    elif kind is FaultKind.PARAMETER_JUMP:
        if f.target not in ("m", "l"):
            raise bad("target", "must be 'm' or 'l' (the parameter that jumps)")
    elif kind in (FaultKind.NODE_STOP, FaultKind.NODE_KILL):
        if f.target not in NODES:
            raise bad("target", f"must be one of {', '.join(NODES)}")
    elif f.target:
        raise bad("target", f"is not used by kind {kind.value}")
    if kind in (FaultKind.BUS_DOWN, FaultKind.NODE_STOP) and f.duration_samples is None \
            and f.duration_s is None:
        raise ConfigError(f"{key}: kind {kind.value} needs duration_s (how long the fault lasts)")
    if f.burst < 1:
        raise bad("burst", "must be >= 1")
    if f.delay_ms < 0 or f.jitter_ms < 0:
        raise bad("delay_ms" if f.delay_ms < 0 else "jitter_ms", "must be >= 0")
    if kind is FaultKind.DELAY and not f.delay_ms + f.jitter_ms > 0:
        raise bad("delay_ms", "must be > 0 (or jitter_ms > 0)")
    if f.field not in CORRUPT_FIELDS:
        raise bad("field", f"must be one of {', '.join(CORRUPT_FIELDS)}")
    if not 1 <= f.bits <= (4 if f.field == "counter" else 8):
        raise bad("bits", "must be in 1..8 (1..4 in the counter)")
    if not 1 <= f.skip <= 7:
        raise bad("skip", "must be in 1..7 (a 4-bit counter sees at most 7 lost frames)")
    if f.frames_per_sample < 1:
        raise bad("frames_per_sample", "must be >= 1")
    if not 0 <= f.frame_id <= 0x7FF:
        raise bad("frame_id", "must be an 11-bit id (0..2047)")
    if kind is FaultKind.BABBLE and f.frame_id in FRAME_IDS:
        raise bad("frame_id", "must not be a frame of the bench protocol (that is a spoof)")
    v = f.value
    if kind in (FaultKind.ACTUATOR_SATURATION, FaultKind.PARAMETER_JUMP) and not v > 0:
        raise bad("value", "must be > 0")
    if kind in (FaultKind.DEAD_BAND, FaultKind.SENSOR_NOISE) and not v >= 0:
        raise bad("value", "must be >= 0")
    if kind is FaultKind.LOST_TORQUE and not 0.0 <= v < 1.0:
        raise bad("value", "must be in [0, 1) (the fraction of force that remains)")


def parse_faults(entries: Any, key: str = "fault") -> tuple[FaultSpec, ...]:
    if entries is None:
        return ()
    if not isinstance(entries, list):
        raise ConfigError(f"{key} must be a list of [[{key}]] tables, got {entries!r}")
    return tuple(parse_fault(e, f"{key}[{i}]") for i, e in enumerate(entries))


def plant_faults(faults: tuple[FaultSpec, ...], period_s: float, seed: int = 0) -> tuple[PlantFault, ...]:
    """The plant-side faults as the emulation takes them (positions in samples)."""
    out = []
    for i, f in enumerate(faults):
        if f.kind not in PLANT_KINDS:
            continue
        start, end = f.sample_window(period_s)
        out.append(PlantFault(PlantFaultKind(f.kind.value), start, end, f.value, f.target,
                              seed * 1000 + i))
    return tuple(out)


def check_faults_fit(faults: tuple[FaultSpec, ...] | list[FaultSpec], actuator: Any, key: str = "fault") -> None:
    """ConfigError (before anything runs) for a bus fault that the actuator's protocol cannot
    carry: a target that is not one of its frames (it would silently never fire), a fault on the
    bench's AUTOSAR E2E (the CRC or counter fields, stale / skipped counters) on a protocol
    without it, or a spoof of a frame the protocol's spoofer cannot write (hil.drives.wire_frames)."""
    from hil.drives import ActuatorConfig, ActuatorKind, wire_frames
    kind = str(getattr(actuator, "value", actuator))
    frames = wire_frames(ActuatorConfig(kind=ActuatorKind(kind)), lockstep=True)
    names = frames.names
    for i, f in enumerate(faults):
        if f.kind not in BUS_KINDS or f.kind is FaultKind.BABBLE:
            continue
        if f.target not in names:
            raise ConfigError(f"{key}[{i}].target {f.target!r} is not a frame of actuator.kind "
                              f"{kind!r} (its frames: {', '.join(names)})")
        if kind != "bench" and (f.kind in E2E_KINDS or (f.kind is FaultKind.CORRUPT and f.field != "payload")):
            what = f"field {f.field}" if f.kind is FaultKind.CORRUPT else f"kind {f.kind.value}"
            raise ConfigError(f"{key}[{i}] ({f.kind.value} {f.target}): {what} acts on the bench "
                              f"protocol's E2E (CRC and counter); actuator.kind {kind!r} has none "
                              "(corrupt its payload instead)")
        if f.kind is FaultKind.SPOOF and frames.names[f.target] not in frames.spoofable:
            can = [n for n, i in frames.names.items() if i in frames.spoofable]
            raise ConfigError(f"{key}[{i}].target {f.target!r}: a spoof on actuator.kind {kind!r} "
                              f"forges {', '.join(can)} only")
