"""EMCY frames (CiA 301) decoded to readable text, error codes of CiA 301 and CiA 402."""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Final

from drivers.canopen.objects import (
    EMCY_BUS_OFF_RECOVERED,
    EMCY_COMMUNICATION_CAN_OVERRUN,
    EMCY_COMMUNICATION_PASSIVE,
    EMCY_ERROR_RESET,
    EMCY_EXCESS_TEMPERATURE_DEVICE,
    EMCY_FOLLOWING_ERROR,
    EMCY_GENERIC,
    EMCY_HARDWARE_DATA_STORAGE,
    EMCY_HEARTBEAT_ERROR,
    EMCY_OVERCURRENT_OUTPUT,
    EMCY_OVERVOLTAGE_MAINS,
    EMCY_PDO_LENGTH,
    EMCY_POSITION_SENSOR,
    EMCY_SOFTWARE_INTERNAL,
    EMCY_SOFTWARE_LIMIT,
    EMCY_UNDERVOLTAGE_DC_LINK,
)

EMCY_TEXT: Final = {
    EMCY_ERROR_RESET: "error reset or no error",
    EMCY_GENERIC: "generic error",
    EMCY_OVERCURRENT_OUTPUT: "over-current on the output side (short circuit)",
    EMCY_OVERVOLTAGE_MAINS: "mains over-voltage",
    EMCY_UNDERVOLTAGE_DC_LINK: "DC link under-voltage",
    EMCY_EXCESS_TEMPERATURE_DEVICE: "excess temperature of the device",
    EMCY_HARDWARE_DATA_STORAGE: "data storage (non-volatile memory) error",
    EMCY_SOFTWARE_INTERNAL: "internal software error",
    EMCY_COMMUNICATION_CAN_OVERRUN: "CAN overrun (objects lost)",
    EMCY_COMMUNICATION_PASSIVE: "CAN in error passive mode",
    EMCY_HEARTBEAT_ERROR: "life guard or heartbeat error",
    EMCY_BUS_OFF_RECOVERED: "recovered from bus off",
    EMCY_PDO_LENGTH: "PDO not processed due to length error",
    EMCY_FOLLOWING_ERROR: "following error",
    EMCY_POSITION_SENSOR: "position sensor error",
    EMCY_SOFTWARE_LIMIT: "target beyond the software position limit (manufacturer)",
}
"""Exact error codes known by name."""

EMCY_CLASS_TEXT: Final = (
    (0xFF00, 0xFF00, "device specific"),
    (0xFF00, 0x8600, "position control"),
    (0xFF00, 0x8500, "position control"),
    (0xFF00, 0x8100, "communication"),
    (0xFF00, 0x8200, "protocol error"),
    (0xF000, 0x8000, "monitoring"),
    (0xF000, 0x9000, "external error"),
    (0xFF00, 0xF000, "additional functions"),
    (0xF000, 0x7000, "additional modules"),
    (0xF000, 0x6000, "device software"),
    (0xF000, 0x5000, "device hardware"),
    (0xF000, 0x4000, "temperature"),
    (0xF000, 0x3000, "voltage"),
    (0xF000, 0x2000, "current"),
    (0xF000, 0x1000, "generic error"),
)
"""(mask, value, class) of the CiA 301 error code classes, most specific first."""

_EMCY = struct.Struct("<HB5s")


@dataclass(frozen=True)
class Emcy:
    """One decoded EMCY frame: error code, error register 0x1001, manufacturer bytes."""

    node_id: int
    code: int
    register: int
    manufacturer: bytes

    @property
    def text(self) -> str:
        return emcy_text(self.code)


def emcy_text(code: int) -> str:
    """Readable text of an EMCY error code, e.g. 0x2310 -> 'over-current ...'."""
    known = EMCY_TEXT.get(code)
    if known is not None:
        return f"0x{code:04X} {known}"
    for mask, value, cls in EMCY_CLASS_TEXT:
        if code & mask == value:
            return f"0x{code:04X} {cls} error"
    return f"0x{code:04X} unknown error"


def decode_emcy(node_id: int, data: bytes | bytearray) -> Emcy:
    """Decode an EMCY payload (shorter payloads are padded with zeros)."""
    raw = bytes(data[: _EMCY.size]).ljust(_EMCY.size, b"\0")
    code, register, manufacturer = _EMCY.unpack(raw)
    return Emcy(node_id, code, register, manufacturer)


def encode_emcy(code: int, register: int, manufacturer: bytes = b"") -> bytes:
    """The 8-byte EMCY payload."""
    return _EMCY.pack(code, register, manufacturer[:5].ljust(5, b"\0"))
