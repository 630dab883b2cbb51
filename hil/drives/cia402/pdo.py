"""Per-cycle PDO packing precompiled from the `canopen` library's PDO map.

``PdoLayout.of(pdo_map)`` reads a configured ``canopen.pdo.PdoMap`` (after ``read()`` or
``save()``) once and builds one ``struct.Struct`` for it; ``pack(*raw)`` / ``unpack(data)``
then cost one C call per frame instead of the library's per-variable Python path. Only
byte-aligned maps of whole integer objects compile (every map the bench uses); anything else
is refused with the variable named. The tests check every layout bit for bit against the
library (``PdoVariable.raw`` on the same map).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from canopen import objectdictionary as od
from canopen.pdo.base import PdoBase, PdoMap, PdoMaps

from hil.errors import ConfigError

_CODES = {
    (od.UNSIGNED8, 8): "B", (od.INTEGER8, 8): "b",
    (od.UNSIGNED16, 16): "H", (od.INTEGER16, 16): "h",
    (od.UNSIGNED32, 32): "I", (od.INTEGER32, 32): "i",
    (od.UNSIGNED64, 64): "Q", (od.INTEGER64, 64): "q",
    (od.REAL32, 32): "f", (od.REAL64, 64): "d",
}


def maps_of(pdos: PdoBase) -> PdoMaps:
    """A node's RPDO or TPDO maps (canopen types them optional: only its base class has none)."""
    if pdos.map is None:
        raise ConfigError(f"{pdos!r} has no PDO maps (an RPDO or TPDO set has)")
    return pdos.map


@dataclass(frozen=True)
class PdoLayout:
    """One PDO: its COB-ID, the mapped objects (index, subindex) in order, its struct."""

    cob_id: int
    objects: tuple[tuple[int, int], ...]
    struct: struct.Struct

    @classmethod
    def of(cls, pdo_map: PdoMap) -> PdoLayout:
        cob_id = pdo_map.cob_id
        if cob_id is None:
            raise ConfigError(f"{pdo_map!r}: read or configure the PDO map before compiling it")
        fmt = "<"
        objs: list[tuple[int, int]] = []
        offset = 0
        for var in pdo_map.map:
            where = f"PDO 0x{cob_id:X} entry 0x{var.index:04X}:{var.subindex:02X}"
            if var.offset != offset or var.length % 8:
                raise ConfigError(f"{where}: not byte aligned (offset {var.offset}, "
                                  f"{var.length} bits); the fast path needs whole bytes")
            code = _CODES.get((var.od.data_type, var.length))
            if code is None:
                raise ConfigError(f"{where}: data type 0x{var.od.data_type:X} with "
                                  f"{var.length} bits has no fast layout")
            fmt += code
            objs.append((var.index, var.subindex))
            offset += var.length
        if offset > 64:
            raise ConfigError(f"PDO 0x{cob_id:X}: {offset} bits exceed a classic frame")
        return cls(cob_id, tuple(objs), struct.Struct(fmt))

    @property
    def size(self) -> int:
        return self.struct.size

    def pack(self, *raw: int | float) -> bytes:
        return self.struct.pack(*raw)

    def unpack(self, data: bytes | bytearray) -> tuple[int | float, ...]:
        """The raw values, or struct.error when the length is wrong (the caller counts it)."""
        return self.struct.unpack(data)

    def index_of(self, index: int, subindex: int = 0) -> int:
        """Position of object (index, subindex) in the tuple ``unpack`` returns."""
        try:
            return self.objects.index((index, subindex))
        except ValueError:
            raise ConfigError(f"PDO 0x{self.cob_id:X} does not map 0x{index:04X}:{subindex:02X} "
                              f"(it maps {', '.join(f'0x{i:04X}' for i, _ in self.objects)})"
                              ) from None
