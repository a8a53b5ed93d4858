"""CiA 402 drive state machine, master side: decode the statusword, choose the controlword.

Pure functions, no I/O: :func:`decode_statusword` maps a statusword 0x6041 to a
:class:`DriveState` by the mask/value table of CiA 402; :func:`next_controlword`
picks the controlword 0x6040 that moves a drive one transition closer to what the
cell asked for (:class:`DriveRequest`). Call it every cycle with the latest
statusword; it never skips a state, so any conforming drive follows.
"""

from __future__ import annotations

import enum
from typing import Final

from drivers.canopen.objects import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    Controlword,
)


class DriveState(enum.Enum):
    """The states of the CiA 402 power drive state machine (plus UNKNOWN: no statusword)."""

    UNKNOWN = "unknown"
    NOT_READY_TO_SWITCH_ON = "not_ready_to_switch_on"
    SWITCH_ON_DISABLED = "switch_on_disabled"
    READY_TO_SWITCH_ON = "ready_to_switch_on"
    SWITCHED_ON = "switched_on"
    OPERATION_ENABLED = "operation_enabled"
    QUICK_STOP_ACTIVE = "quick_stop_active"
    FAULT_REACTION_ACTIVE = "fault_reaction_active"
    FAULT = "fault"


_HALT: Final = int(Controlword.HALT)
_FAULT_RESET: Final = int(Controlword.FAULT_RESET)
MASK_4F: Final = 0x4F
MASK_6F: Final = 0x6F

STATUSWORD_TABLE: Final[tuple[tuple[int, int, DriveState], ...]] = (
    (MASK_4F, 0x00, DriveState.NOT_READY_TO_SWITCH_ON),
    (MASK_4F, 0x40, DriveState.SWITCH_ON_DISABLED),
    (MASK_6F, 0x21, DriveState.READY_TO_SWITCH_ON),
    (MASK_6F, 0x23, DriveState.SWITCHED_ON),
    (MASK_6F, 0x27, DriveState.OPERATION_ENABLED),
    (MASK_6F, 0x07, DriveState.QUICK_STOP_ACTIVE),
    (MASK_4F, 0x0F, DriveState.FAULT_REACTION_ACTIVE),
    (MASK_4F, 0x08, DriveState.FAULT),
)
"""(mask, value, state) of CiA 402 / DOMAIN.md."""

STATUSWORD_OF_STATE: Final = {
    DriveState.NOT_READY_TO_SWITCH_ON: 0x00,
    DriveState.SWITCH_ON_DISABLED: 0x40,
    DriveState.READY_TO_SWITCH_ON: 0x21,
    DriveState.SWITCHED_ON: 0x23,
    DriveState.OPERATION_ENABLED: 0x27,
    DriveState.QUICK_STOP_ACTIVE: 0x07,
    DriveState.FAULT_REACTION_ACTIVE: 0x0F,
    DriveState.FAULT: 0x08,
}
"""The state bits a drive reports in each state (other bits are added by the drive)."""

_DECODE_CACHE: dict[int, DriveState] = {}


def decode_statusword(statusword: int) -> DriveState:
    """The CiA 402 state a statusword 0x6041 reports (UNKNOWN if no row matches)."""
    key = statusword & 0x7F
    state = _DECODE_CACHE.get(key)
    if state is None:
        state = DriveState.UNKNOWN
        for mask, value, candidate in STATUSWORD_TABLE:
            if key & mask == value:
                state = candidate
                break
        _DECODE_CACHE[key] = state
    return state


class DriveRequest(enum.Enum):
    """What the cell wants from a drive; :func:`next_controlword` drives it there.

    * ENABLE: operation enabled (the drive follows its targets).
    * DISABLE: ready to switch on (power stage off, quick to re-enable).
    * QUICK_STOP: stop on the quick stop ramp; the drive then ends switch on disabled.
    * HALT: operation enabled with the halt bit: the drive stops and holds.
    * FAULT_RESET: clear a fault (rising edge of bit 7); afterwards the drive waits in
      switch on disabled until ENABLE.
    """

    ENABLE = "enable"
    DISABLE = "disable"
    QUICK_STOP = "quick_stop"
    HALT = "halt"
    FAULT_RESET = "fault_reset"


_ENABLE_PATH: Final = {
    DriveState.UNKNOWN: CW_DISABLE_VOLTAGE,
    DriveState.NOT_READY_TO_SWITCH_ON: CW_DISABLE_VOLTAGE,
    DriveState.SWITCH_ON_DISABLED: CW_SHUTDOWN,
    DriveState.READY_TO_SWITCH_ON: CW_SWITCH_ON,
    DriveState.SWITCHED_ON: CW_ENABLE_OPERATION,
    DriveState.OPERATION_ENABLED: CW_ENABLE_OPERATION,
    DriveState.QUICK_STOP_ACTIVE: CW_QUICK_STOP,
    DriveState.FAULT_REACTION_ACTIVE: CW_DISABLE_VOLTAGE,
    DriveState.FAULT: CW_DISABLE_VOLTAGE,
}
"""One step along the way to operation enabled. A quick stop completes first (the drive
then reaches switch on disabled by itself); a fault needs an explicit FAULT_RESET."""


def next_controlword(state: DriveState, request: DriveRequest, previous: int) -> int:
    """The controlword to send now, given the drive's state and the previous controlword.

    Args:
        state: decoded from the last statusword received.
        request: what the cell wants.
        previous: the controlword sent last cycle (for the fault reset edge).

    Returns:
        The controlword 0x6040 (16 bit).
    """
    if request is DriveRequest.ENABLE:
        return _ENABLE_PATH[state]
    if request is DriveRequest.HALT:
        return _ENABLE_PATH[state] | _HALT
    if request is DriveRequest.DISABLE:
        if state in (DriveState.SWITCH_ON_DISABLED, DriveState.UNKNOWN):
            return CW_SHUTDOWN
        if state is DriveState.QUICK_STOP_ACTIVE:
            return CW_QUICK_STOP
        if state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            return CW_DISABLE_VOLTAGE
        return CW_SHUTDOWN
    if request is DriveRequest.QUICK_STOP:
        if state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            return CW_DISABLE_VOLTAGE
        return CW_QUICK_STOP
    # FAULT_RESET: a rising edge of bit 7 while in FAULT, else a plain disable voltage.
    if state is DriveState.FAULT:
        if previous & _FAULT_RESET:
            return CW_DISABLE_VOLTAGE
        return CW_FAULT_RESET
    return CW_DISABLE_VOLTAGE
