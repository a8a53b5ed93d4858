"""Named CANopen constants: CiA 301 communication, CiA 402 drives, CiA 406 encoders, CiA 401 I/O.

Every index, sub-index, bit and command the drivers and the simulated devices use is
named here, so no other module carries a bare CANopen number.
"""

from __future__ import annotations

import enum
from typing import Final

# --- CiA 301: function codes (COB-ID bases, 11-bit identifiers) -------------------------------

NMT_COB_ID: Final = 0x000
SYNC_COB_ID: Final = 0x080
EMCY_BASE: Final = 0x080
TPDO_BASES: Final = (0x180, 0x280, 0x380, 0x480)
RPDO_BASES: Final = (0x200, 0x300, 0x400, 0x500)
SDO_TX_BASE: Final = 0x580
"""Server -> client (response) SDO: 0x580 + node id."""
SDO_RX_BASE: Final = 0x600
"""Client -> server (request) SDO: 0x600 + node id."""
HEARTBEAT_BASE: Final = 0x700
NODE_ID_MASK: Final = 0x7F
FUNCTION_CODE_MASK: Final = 0x780
COB_ID_MASK_11BIT: Final = 0x7FF
PDO_COB_ID_INVALID: Final = 1 << 31
"""Bit 31 of a PDO COB-ID: the PDO does not exist / is disabled."""
PDO_COB_ID_NO_RTR: Final = 1 << 30
MAX_NODE_ID: Final = 127
MAX_PDO_MAPPINGS: Final = 8
CAN_MAX_DLC: Final = 8


class NmtCommand(enum.IntEnum):
    """NMT command specifiers (byte 0 of a frame on COB-ID 0x000)."""

    START = 0x01
    STOP = 0x02
    PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """NMT states as carried in the heartbeat byte."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


NMT_STATE_TOGGLE_MASK: Final = 0x7F

# --- CiA 301: object dictionary --------------------------------------------------------------

DEVICE_TYPE: Final = 0x1000
ERROR_REGISTER: Final = 0x1001
COB_ID_SYNC: Final = 0x1005
COMM_CYCLE_PERIOD: Final = 0x1006
"""us."""
SYNC_WINDOW: Final = 0x1007
"""us."""
DEVICE_NAME: Final = 0x1008
COB_ID_EMCY: Final = 0x1014
CONSUMER_HEARTBEAT_TIME: Final = 0x1016
"""sub n: (node id << 16) | time in ms."""
PRODUCER_HEARTBEAT_TIME: Final = 0x1017
"""ms."""
IDENTITY: Final = 0x1018
IDENTITY_VENDOR_ID: Final = 1
IDENTITY_PRODUCT_CODE: Final = 2
IDENTITY_REVISION: Final = 3
IDENTITY_SERIAL: Final = 4
ERROR_BEHAVIOUR: Final = 0x1029

RPDO_COMM_BASE: Final = 0x1400
RPDO_MAP_BASE: Final = 0x1600
TPDO_COMM_BASE: Final = 0x1800
TPDO_MAP_BASE: Final = 0x1A00
PDO_COMM_COB_ID: Final = 1
PDO_COMM_TRANSMISSION_TYPE: Final = 2
PDO_COMM_INHIBIT_TIME: Final = 3
PDO_COMM_EVENT_TIMER: Final = 5
PDO_MAP_COUNT: Final = 0
"""Sub 0 of a mapping object: number of mapped objects."""
CONSUMER_HEARTBEAT_NODE_SHIFT: Final = 16
CONSUMER_HEARTBEAT_TIME_MASK: Final = 0xFFFF

TRANSMISSION_SYNC_ACYCLIC: Final = 0
TRANSMISSION_SYNC_EVERY: Final = 1
"""Transmission type 1: every SYNC; 1..240 = every n-th SYNC."""
TRANSMISSION_SYNC_MAX: Final = 240
TRANSMISSION_EVENT_MANUFACTURER: Final = 254
TRANSMISSION_EVENT_PROFILE: Final = 255

# --- CiA 402: drives ---------------------------------------------------------------------------

CONTROLWORD: Final = 0x6040
STATUSWORD: Final = 0x6041
QUICK_STOP_OPTION_CODE: Final = 0x605A
MODES_OF_OPERATION: Final = 0x6060
MODES_OF_OPERATION_DISPLAY: Final = 0x6061
POSITION_DEMAND_VALUE: Final = 0x6062
POSITION_ACTUAL_VALUE: Final = 0x6064
"""counts."""
FOLLOWING_ERROR_WINDOW: Final = 0x6065
"""counts."""
FOLLOWING_ERROR_TIMEOUT: Final = 0x6066
VELOCITY_ACTUAL_VALUE: Final = 0x606C
"""counts/s."""
TARGET_POSITION: Final = 0x607A
"""counts."""
SOFTWARE_POSITION_LIMIT: Final = 0x607D
SOFTWARE_LIMIT_MIN: Final = 1
SOFTWARE_LIMIT_MAX: Final = 2
MAX_PROFILE_VELOCITY: Final = 0x607F
PROFILE_ACCELERATION: Final = 0x6083
"""counts/s^2."""
PROFILE_DECELERATION: Final = 0x6084
QUICK_STOP_DECELERATION: Final = 0x6085
"""counts/s^2."""
MAX_DECELERATION: Final = 0x60C6
"""counts/s^2."""
INTERPOLATION_TIME_PERIOD: Final = 0x60C2
INTERPOLATION_PERIOD_MANTISSA: Final = 1
INTERPOLATION_PERIOD_EXPONENT: Final = 2
"""Period = mantissa x 10^exponent seconds."""
FOLLOWING_ERROR_ACTUAL_VALUE: Final = 0x60F4
TARGET_VELOCITY: Final = 0x60FF
"""counts/s (PV mode)."""
SUPPORTED_DRIVE_MODES: Final = 0x6502


class OperationMode(enum.IntEnum):
    """Modes of operation 0x6060 / 0x6061."""

    NONE = 0
    PROFILE_POSITION = 1
    PROFILE_VELOCITY = 3
    HOMING = 6
    CYCLIC_SYNC_POSITION = 8
    CYCLIC_SYNC_VELOCITY = 9


SUPPORTED_MODE_BIT: Final = {
    OperationMode.PROFILE_POSITION: 0,
    OperationMode.PROFILE_VELOCITY: 2,
    OperationMode.HOMING: 5,
    OperationMode.CYCLIC_SYNC_POSITION: 7,
    OperationMode.CYCLIC_SYNC_VELOCITY: 8,
}
"""Bit of 0x6502 that says the mode is supported."""


class Controlword(enum.IntFlag):
    """Bits of the controlword 0x6040."""

    SWITCH_ON = 1 << 0
    ENABLE_VOLTAGE = 1 << 1
    QUICK_STOP = 1 << 2
    """Active low: 0 requests a quick stop."""
    ENABLE_OPERATION = 1 << 3
    FAULT_RESET = 1 << 7
    HALT = 1 << 8


class Statusword(enum.IntFlag):
    """Bits of the statusword 0x6041."""

    READY_TO_SWITCH_ON = 1 << 0
    SWITCHED_ON = 1 << 1
    OPERATION_ENABLED = 1 << 2
    FAULT = 1 << 3
    VOLTAGE_ENABLED = 1 << 4
    QUICK_STOP = 1 << 5
    """Active low: 0 while a quick stop is active."""
    SWITCH_ON_DISABLED = 1 << 6
    WARNING = 1 << 7
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT_ACTIVE = 1 << 11
    DRIVE_FOLLOWS_COMMAND = 1 << 12
    """CSP: the drive follows the target value."""
    FOLLOWING_ERROR = 1 << 13
    """CSP/PP: following error beyond the window."""


# Controlword commands (DOMAIN.md / CiA 402 table).
CW_DISABLE_VOLTAGE: Final = 0x0000
CW_SHUTDOWN: Final = int(Controlword.ENABLE_VOLTAGE | Controlword.QUICK_STOP)
CW_SWITCH_ON: Final = CW_SHUTDOWN | int(Controlword.SWITCH_ON)
CW_ENABLE_OPERATION: Final = CW_SWITCH_ON | int(Controlword.ENABLE_OPERATION)
CW_QUICK_STOP: Final = int(Controlword.ENABLE_VOLTAGE)
CW_FAULT_RESET: Final = int(Controlword.FAULT_RESET)
CW_COMMAND_MASK: Final = 0x008F
"""Bits 0-3 and 7 select the state machine command."""

QUICK_STOP_OPTION_RAMP_THEN_DISABLED: Final = 2
"""0x605A = 2: slow down on the quick stop ramp, then switch on disabled."""

# --- CiA 406: encoder --------------------------------------------------------------------------

ENCODER_OPERATING_PARAMETERS: Final = 0x6000
ENCODER_RESOLUTION: Final = 0x6001
"""units per revolution."""
ENCODER_POSITION_VALUE: Final = 0x6004
"""UNSIGNED32 counts, wraps."""
ENCODER_SPEED_VALUE: Final = 0x6030
ENCODER_COUNT_MODULUS: Final = 1 << 32

# --- CiA 401: I/O ----------------------------------------------------------------------------

DIGITAL_INPUTS_8: Final = 0x6000
"""sub 1: inputs 0-7 (UNSIGNED8)."""
DIGITAL_OUTPUTS_8: Final = 0x6200
"""sub 1: outputs 0-7 (UNSIGNED8)."""
IO_FIRST_BLOCK: Final = 1
IO_SECOND_BLOCK: Final = 2

DEVICE_PROFILE_MASK: Final = 0xFFFF
PROFILE_DRIVE: Final = 402
PROFILE_ENCODER: Final = 406
PROFILE_IO: Final = 401

# --- SDO (CiA 301, expedited and segmented transfer) -----------------------------------------


class SdoCommand(enum.IntEnum):
    """Client/server command specifiers (top 3 bits of byte 0)."""

    DOWNLOAD_SEGMENT = 0
    INITIATE_DOWNLOAD = 1
    INITIATE_UPLOAD = 2
    UPLOAD_SEGMENT = 3
    ABORT = 4


SDO_CCS_SHIFT: Final = 5
SDO_EXPEDITED: Final = 0x02
SDO_SIZE_INDICATED: Final = 0x01
SDO_UNUSED_SHIFT: Final = 2
SDO_UNUSED_MASK: Final = 0x03
SDO_SEGMENT_TOGGLE: Final = 0x10
SDO_SEGMENT_LAST: Final = 0x01
SDO_SEGMENT_UNUSED_SHIFT: Final = 1
SDO_SEGMENT_UNUSED_MASK: Final = 0x07
SDO_SEGMENT_DATA: Final = 7
SDO_EXPEDITED_MAX: Final = 4
SDO_INITIATE_UPLOAD_RESPONSE: Final = SdoCommand.INITIATE_UPLOAD << SDO_CCS_SHIFT
SDO_INITIATE_DOWNLOAD_RESPONSE: Final = 3 << SDO_CCS_SHIFT
SDO_DOWNLOAD_SEGMENT_RESPONSE: Final = 1 << SDO_CCS_SHIFT
SDO_UPLOAD_SEGMENT_RESPONSE: Final = 0 << SDO_CCS_SHIFT
SDO_ABORT: Final = SdoCommand.ABORT << SDO_CCS_SHIFT


class SdoAbort(enum.IntEnum):
    """SDO abort codes (CiA 301) the simulated servers send and the client decodes."""

    TOGGLE_BIT = 0x05030000
    TIMEOUT = 0x05040000
    INVALID_COMMAND = 0x05040001
    UNSUPPORTED_ACCESS = 0x06010000
    WRITE_ONLY = 0x06010001
    READ_ONLY = 0x06010002
    NO_OBJECT = 0x06020000
    CANNOT_MAP = 0x06040041
    PDO_TOO_LONG = 0x06040042
    LENGTH_MISMATCH = 0x06070010
    NO_SUBINDEX = 0x06090011
    VALUE_RANGE = 0x06090030
    GENERAL = 0x08000000
    STATE = 0x08000022


SDO_ABORT_TEXT: Final = {
    SdoAbort.TOGGLE_BIT: "toggle bit not alternated",
    SdoAbort.TIMEOUT: "SDO protocol timed out",
    SdoAbort.INVALID_COMMAND: "command specifier not valid or unknown",
    SdoAbort.UNSUPPORTED_ACCESS: "unsupported access to an object",
    SdoAbort.WRITE_ONLY: "attempt to read a write only object",
    SdoAbort.READ_ONLY: "attempt to write a read only object",
    SdoAbort.NO_OBJECT: "object does not exist in the object dictionary",
    SdoAbort.CANNOT_MAP: "object cannot be mapped to the PDO",
    SdoAbort.PDO_TOO_LONG: "number and length of mapped objects exceed the PDO length",
    SdoAbort.LENGTH_MISMATCH: "data type does not match, length of service parameter does not",
    SdoAbort.NO_SUBINDEX: "sub-index does not exist",
    SdoAbort.VALUE_RANGE: "value range of parameter exceeded",
    SdoAbort.GENERAL: "general error",
    SdoAbort.STATE: "data cannot be transferred because of the present device state",
}

# --- EMCY --------------------------------------------------------------------------------------

EMCY_LENGTH: Final = 8
EMCY_ERROR_RESET: Final = 0x0000
EMCY_GENERIC: Final = 0x1000
EMCY_OVERCURRENT_OUTPUT: Final = 0x2310
EMCY_OVERVOLTAGE_MAINS: Final = 0x3210
EMCY_UNDERVOLTAGE_DC_LINK: Final = 0x3220
EMCY_EXCESS_TEMPERATURE_DEVICE: Final = 0x4210
EMCY_HARDWARE_DATA_STORAGE: Final = 0x5530
EMCY_SOFTWARE_INTERNAL: Final = 0x6100
EMCY_COMMUNICATION_CAN_OVERRUN: Final = 0x8110
EMCY_COMMUNICATION_PASSIVE: Final = 0x8120
EMCY_HEARTBEAT_ERROR: Final = 0x8130
EMCY_BUS_OFF_RECOVERED: Final = 0x8140
EMCY_PDO_LENGTH: Final = 0x8210
EMCY_FOLLOWING_ERROR: Final = 0x8611
EMCY_POSITION_SENSOR: Final = 0x7320
EMCY_SOFTWARE_LIMIT: Final = 0xFF01
"""Manufacturer specific: a target beyond the software limits was clamped."""

ERROR_REGISTER_GENERIC: Final = 0x01
ERROR_REGISTER_CURRENT: Final = 0x02
ERROR_REGISTER_COMMUNICATION: Final = 0x10
ERROR_REGISTER_MANUFACTURER: Final = 0x80
