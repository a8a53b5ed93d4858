"""EDS files: loading (via the ``canopen`` package's parser) and typed access.

An :class:`Eds` wraps a parsed object dictionary with the few things the master
and the simulated slaves need: does an object exist, its data type as a ``struct``
code and bit length, its default value, its access type.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Final

import canopen
from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable

BOOLEAN: Final = 0x01
INTEGER8: Final = 0x02
INTEGER16: Final = 0x03
INTEGER32: Final = 0x04
UNSIGNED8: Final = 0x05
UNSIGNED16: Final = 0x06
UNSIGNED32: Final = 0x07
REAL32: Final = 0x08
VISIBLE_STRING: Final = 0x09
OCTET_STRING: Final = 0x0A
INTEGER64: Final = 0x15
UNSIGNED64: Final = 0x1B

STRUCT_CODE: Final = {
    BOOLEAN: "?",
    INTEGER8: "b",
    INTEGER16: "h",
    INTEGER32: "i",
    UNSIGNED8: "B",
    UNSIGNED16: "H",
    UNSIGNED32: "I",
    REAL32: "f",
    INTEGER64: "q",
    UNSIGNED64: "Q",
}
"""CiA 301 data type -> little-endian ``struct`` code (numeric types only)."""

STRUCT_BITS: Final = {
    "?": 8,
    "b": 8,
    "B": 8,
    "h": 16,
    "H": 16,
    "i": 32,
    "I": 32,
    "f": 32,
    "q": 64,
    "Q": 64,
}


class EdsError(ValueError):
    """An EDS lacks what the cell needs; the message names file, node and object."""


@dataclass(frozen=True)
class ObjectInfo:
    """One variable of the dictionary."""

    index: int
    sub: int
    name: str
    data_type: int
    access: str
    default: int | float | str | bytes | None
    pdo_mappable: bool

    @property
    def struct_code(self) -> str | None:
        return STRUCT_CODE.get(self.data_type)

    @property
    def bits(self) -> int:
        code = self.struct_code
        return STRUCT_BITS[code] if code else 0

    @property
    def writable(self) -> bool:
        return "w" in self.access


class Eds:
    """A parsed EDS for one node id (``$NODEID`` substituted)."""

    def __init__(self, path: str | Path, node_id: int) -> None:
        self.path = Path(path)
        self.node_id = node_id
        try:
            self.od: ObjectDictionary = canopen.import_od(str(self.path), node_id)
        except (OSError, ValueError, KeyError) as exc:
            raise EdsError(f"{self.path}: cannot parse EDS: {exc}") from exc
        self._cache: dict[tuple[int, int], ObjectInfo | None] = {}

    def has(self, index: int, sub: int | None = None) -> bool:
        """True if ``index`` (and ``sub``, when given) exists."""
        if sub is None:
            return index in self.od
        return self.info(index, sub) is not None

    def info(self, index: int, sub: int = 0) -> ObjectInfo | None:
        """The variable ``index:sub`` or None. Sub 0 of a plain variable is the variable."""
        key = (index, sub)
        if key in self._cache:
            return self._cache[key]
        result: ObjectInfo | None = None
        if index in self.od:
            obj = self.od[index]
            var: ODVariable | None = None
            if isinstance(obj, ODVariable):
                var = obj if sub == 0 else None
            elif isinstance(obj, ODRecord | ODArray):
                try:
                    var = obj[sub]
                except (KeyError, IndexError):
                    var = None
            if var is not None:
                result = ObjectInfo(
                    index,
                    sub,
                    var.name,
                    int(var.data_type or 0),
                    var.access_type,
                    var.default,
                    bool(var.pdo_mappable),
                )
        self._cache[key] = result
        return result

    def default_int(self, index: int, sub: int = 0, fallback: int = 0) -> int:
        """The integer default of ``index:sub`` (``fallback`` when absent)."""
        info = self.info(index, sub)
        if info is None or not isinstance(info.default, int):
            return fallback
        return int(info.default)

    def variables(self) -> list[ObjectInfo]:
        """Every variable of the dictionary."""
        out: list[ObjectInfo] = []
        for index in self.od:
            obj = self.od[index]
            if isinstance(obj, ODVariable):
                info = self.info(index, 0)
                if info is not None:
                    out.append(info)
            else:
                for sub in obj.subindices:
                    info = self.info(index, sub)
                    if info is not None:
                        out.append(info)
        return out
