"""The CiA 402 power drive state machine, device side (what a drive does with a
controlword), as a pure class: :class:`DriveStateMachine`.

Transitions follow CiA 402 (numbers in comments). Motion reactions (quick stop
ramp, fault reaction) are the drive's business: it calls :meth:`quick_stop_done`
and :meth:`fault_reaction_done` when its axis has stopped.
"""

from __future__ import annotations

from drivers.canopen.cia402 import STATUSWORD_OF_STATE, DriveState
from drivers.canopen.objects import Controlword, Statusword

_FAULT_RESET = int(Controlword.FAULT_RESET)
_ENABLE_VOLTAGE = int(Controlword.ENABLE_VOLTAGE)
_QUICK_STOP = int(Controlword.QUICK_STOP)
_SWITCH_ON = int(Controlword.SWITCH_ON)
_ENABLE_OPERATION = int(Controlword.ENABLE_OPERATION)
_REMOTE = int(Statusword.REMOTE)
_VOLTAGE_ENABLED = int(Statusword.VOLTAGE_ENABLED)

_VOLTAGE_STATES = frozenset(
    {
        DriveState.READY_TO_SWITCH_ON,
        DriveState.SWITCHED_ON,
        DriveState.OPERATION_ENABLED,
        DriveState.QUICK_STOP_ACTIVE,
        DriveState.FAULT_REACTION_ACTIVE,
    }
)


_BASE_STATUSWORD = {
    state: bits | _REMOTE | (_VOLTAGE_ENABLED if state in _VOLTAGE_STATES else 0)
    for state, bits in STATUSWORD_OF_STATE.items()
}
"""Statusword of each state with the remote and voltage-enabled bits (no extra bits)."""
BASE_STATUSWORD_BY_NAME = {state._name_: bits for state, bits in _BASE_STATUSWORD.items()}
"""The same by member name: a str key hashes in C, an enum member's hash is Python code."""


class DriveStateMachine:
    """Device-side CiA 402 state machine.

    Starts in SWITCH ON DISABLED (transitions 0 and 1 happen at power-on).
    ``fault_cause_active`` blocks the fault reset (transition 15) while the cause
    persists.
    """

    def __init__(self) -> None:
        self.state = DriveState.SWITCH_ON_DISABLED
        self.fault_cause_active = False
        self.fault_code = 0
        self._last_cw = 0
        self._steady: DriveState | None = None
        """A state that the last controlword, sent again, leaves as it is."""

    def controlword(self, cw: int) -> None:
        """Apply a controlword 0x6040."""
        # The transition is a function of (state, controlword, previous controlword) and,
        # for a rising fault-reset edge, the fault cause. A controlword repeated (no edge)
        # in a state it left unchanged before leaves it unchanged again: skip the rules.
        if cw == self._last_cw and self.state is self._steady:
            return
        before = self.state
        repeated = cw == self._last_cw
        self._transition(cw)
        self._steady = before if repeated and self.state is before else None

    def _transition(self, cw: int) -> None:
        prev = self._last_cw
        self._last_cw = cw
        s = self.state
        if s is DriveState.FAULT_REACTION_ACTIVE:
            return
        if s is DriveState.FAULT:
            rising = cw & _FAULT_RESET and not prev & _FAULT_RESET
            if rising and not self.fault_cause_active:
                self.state = DriveState.SWITCH_ON_DISABLED  # 15
                self.fault_code = 0
            return
        voltage = bool(cw & _ENABLE_VOLTAGE)
        quick_stop = not cw & _QUICK_STOP
        switch_on = bool(cw & _SWITCH_ON)
        enable_op = bool(cw & _ENABLE_OPERATION)
        if not voltage:
            if s is not DriveState.NOT_READY_TO_SWITCH_ON:
                self.state = DriveState.SWITCH_ON_DISABLED  # 7, 9, 10, 12
            return
        if quick_stop:
            if s is DriveState.OPERATION_ENABLED:
                self.state = DriveState.QUICK_STOP_ACTIVE  # 11
            elif s in (DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON):
                self.state = DriveState.SWITCH_ON_DISABLED  # 7, 10
            return
        if s is DriveState.QUICK_STOP_ACTIVE:
            return  # completes on its own (quick stop option code 2)
        if not switch_on:  # shutdown
            if s in (
                DriveState.SWITCH_ON_DISABLED,
                DriveState.SWITCHED_ON,
                DriveState.OPERATION_ENABLED,
            ):
                self.state = DriveState.READY_TO_SWITCH_ON  # 2, 6, 8
            return
        if not enable_op:  # switch on
            if s in (DriveState.READY_TO_SWITCH_ON, DriveState.OPERATION_ENABLED):
                self.state = DriveState.SWITCHED_ON  # 3, 5
            return
        if s is DriveState.SWITCHED_ON:
            self.state = DriveState.OPERATION_ENABLED  # 4
        elif s is DriveState.READY_TO_SWITCH_ON:
            self.state = DriveState.SWITCHED_ON  # 3 (then 4 on the next controlword)

    def fault(self, code: int, persistent: bool = False) -> bool:
        """Enter FAULT REACTION ACTIVE (13); returns True if this is a new fault."""
        self.fault_cause_active = self.fault_cause_active or persistent
        if self.state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            return False
        self.fault_code = code
        self.state = DriveState.FAULT_REACTION_ACTIVE
        return True

    def fault_reaction_done(self) -> None:
        """The fault reaction has stopped the axis (14)."""
        if self.state is DriveState.FAULT_REACTION_ACTIVE:
            self.state = DriveState.FAULT

    def quick_stop_done(self) -> None:
        """The quick stop ramp has stopped the axis (12, option code 2)."""
        if self.state is DriveState.QUICK_STOP_ACTIVE:
            self.state = DriveState.SWITCH_ON_DISABLED

    @property
    def powered(self) -> bool:
        """The power stage is on (the drive controls the motor)."""
        return self.state in (
            DriveState.OPERATION_ENABLED,
            DriveState.QUICK_STOP_ACTIVE,
            DriveState.FAULT_REACTION_ACTIVE,
        )

    def statusword(self, extra: int = 0) -> int:
        """Statusword 0x6041: state bits, voltage enabled, remote, plus ``extra`` bits."""
        return BASE_STATUSWORD_BY_NAME[self.state._name_] | extra
