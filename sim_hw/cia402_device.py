"""The CiA 402 power drive state machine, device side (what a drive does with a
controlword), as a pure class: :class:`DriveStateMachine`.

Transitions follow CiA 402 (numbers in comments). Motion reactions (quick stop
ramp, fault reaction) are the drive's business: it calls :meth:`quick_stop_done`
and :meth:`fault_reaction_done` when its axis has stopped.

Quick stop option code 0x605A (:attr:`DriveStateMachine.quick_stop_option`): the codes
in :data:`QUICK_STOP_OPTIONS` are implemented. 1 and 2 (slow down ramp / quick stop ramp)
end in SWITCH ON DISABLED (12, by itself once stopped); 5 and 6 (the same ramps) stay in
QUICK STOP ACTIVE at standstill until disable voltage (12) or enable operation (16).
0 (coast), 3, 4, 7 and 8 (current or voltage limit) are not simulated: a drive refuses
them (SDO abort 0x06090030).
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


QUICK_STOP_SLOW_DOWN_RAMP = 1
QUICK_STOP_QUICK_STOP_RAMP = 2
QUICK_STOP_SLOW_DOWN_RAMP_STAY = 5
QUICK_STOP_QUICK_STOP_RAMP_STAY = 6
QUICK_STOP_OPTIONS = frozenset(
    {
        QUICK_STOP_SLOW_DOWN_RAMP,
        QUICK_STOP_QUICK_STOP_RAMP,
        QUICK_STOP_SLOW_DOWN_RAMP_STAY,
        QUICK_STOP_QUICK_STOP_RAMP_STAY,
    }
)
"""Quick stop option codes 0x605A the simulated drives implement."""
QUICK_STOP_STAYS = frozenset({QUICK_STOP_SLOW_DOWN_RAMP_STAY, QUICK_STOP_QUICK_STOP_RAMP_STAY})
"""Codes that stay in QUICK STOP ACTIVE after the stop (CiA 402 codes 5-8)."""
QUICK_STOP_ON_SLOW_DOWN_RAMP = frozenset(
    {QUICK_STOP_SLOW_DOWN_RAMP, QUICK_STOP_SLOW_DOWN_RAMP_STAY}
)
"""Codes that stop on the slow down ramp (profile deceleration), not the quick stop ramp."""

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
        self.quick_stop_option = QUICK_STOP_QUICK_STOP_RAMP
        """0x605A, one of :data:`QUICK_STOP_OPTIONS` (set it with :meth:`set_quick_stop_option`)."""
        self._last_cw = 0
        self._steady: DriveState | None = None
        """A state that the last controlword, sent again, leaves as it is."""

    def set_quick_stop_option(self, code: int) -> None:
        """Use quick stop option code ``code`` (one of :data:`QUICK_STOP_OPTIONS`)."""
        if code not in QUICK_STOP_OPTIONS:
            raise ValueError(f"quick stop option code {code} is not implemented")
        self.quick_stop_option = code
        self._steady = None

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
            # Codes 1, 2 complete on their own (12); 5, 6 wait for enable operation (16).
            if switch_on and enable_op and self.quick_stop_option in QUICK_STOP_STAYS:
                self.state = DriveState.OPERATION_ENABLED  # 16
            return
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
        """The quick stop ramp has stopped the axis: 12 for option codes 1 and 2; codes 5
        and 6 stay in QUICK STOP ACTIVE."""
        if (
            self.state is DriveState.QUICK_STOP_ACTIVE
            and self.quick_stop_option not in QUICK_STOP_STAYS
        ):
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
