"""CiA 402 state machine: statusword decoding, controlword logic, device side."""

from __future__ import annotations

import pytest

from drivers.canopen.cia402 import (
    STATUSWORD_OF_STATE,
    DriveRequest,
    DriveState,
    decode_statusword,
    next_controlword,
)
from drivers.canopen.objects import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
)
from sim_hw.cia402_device import DriveStateMachine

# DOMAIN.md: statusword (mask -> value) per state.
DOMAIN_TABLE = [
    (0x4F, 0x00, DriveState.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, DriveState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, DriveState.READY_TO_SWITCH_ON),
    (0x6F, 0x23, DriveState.SWITCHED_ON),
    (0x6F, 0x27, DriveState.OPERATION_ENABLED),
    (0x6F, 0x07, DriveState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, DriveState.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, DriveState.FAULT),
]


@pytest.mark.parametrize(("mask", "value", "state"), DOMAIN_TABLE)
def test_decode_statusword_domain_table(mask: int, value: int, state: DriveState) -> None:
    # Every combination of the bits outside the mask decodes to the same state.
    free = [b for b in range(16) if not (mask >> b) & 1]
    for k in range(1 << min(len(free), 8)):
        sw = value
        for i, b in enumerate(free[:8]):
            if k >> i & 1:
                sw |= 1 << b
        assert decode_statusword(sw) is state, hex(sw)


def test_controlword_commands_match_domain() -> None:
    assert (CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION) == (0x06, 0x07, 0x0F)
    assert (CW_DISABLE_VOLTAGE, CW_QUICK_STOP, CW_FAULT_RESET) == (0x00, 0x02, 0x80)


def test_enable_path_one_step_per_state() -> None:
    prev = 0
    assert next_controlword(DriveState.SWITCH_ON_DISABLED, DriveRequest.ENABLE, prev) == 0x06
    assert next_controlword(DriveState.READY_TO_SWITCH_ON, DriveRequest.ENABLE, prev) == 0x07
    assert next_controlword(DriveState.SWITCHED_ON, DriveRequest.ENABLE, prev) == 0x0F
    assert next_controlword(DriveState.OPERATION_ENABLED, DriveRequest.ENABLE, prev) == 0x0F
    assert next_controlword(DriveState.FAULT, DriveRequest.ENABLE, prev) == 0x00
    assert next_controlword(DriveState.OPERATION_ENABLED, DriveRequest.HALT, prev) == 0x10F


def test_fault_reset_is_a_rising_edge() -> None:
    assert next_controlword(DriveState.FAULT, DriveRequest.FAULT_RESET, 0x00) == 0x80
    assert next_controlword(DriveState.FAULT, DriveRequest.FAULT_RESET, 0x80) == 0x00


def _drive_to(
    sm: DriveStateMachine, request: DriveRequest, goal: DriveState, steps: int = 10
) -> list[DriveState]:
    cw = 0
    seen = [sm.state]
    for _ in range(steps):
        state = decode_statusword(sm.statusword())
        if state is goal:
            break
        cw = next_controlword(state, request, cw)
        sm.controlword(cw)
        if sm.state is DriveState.QUICK_STOP_ACTIVE:
            sm.quick_stop_done()
        seen.append(sm.state)
    return seen


def test_master_logic_drives_device_to_operation_enabled() -> None:
    sm = DriveStateMachine()
    path = _drive_to(sm, DriveRequest.ENABLE, DriveState.OPERATION_ENABLED)
    assert path == [
        DriveState.SWITCH_ON_DISABLED,
        DriveState.READY_TO_SWITCH_ON,
        DriveState.SWITCHED_ON,
        DriveState.OPERATION_ENABLED,
    ]


def test_statusword_of_every_device_state_decodes_back() -> None:
    sm = DriveStateMachine()
    for state in STATUSWORD_OF_STATE:
        sm.state = state
        assert decode_statusword(sm.statusword()) is state


def test_quick_stop_then_disabled_then_enable_again() -> None:
    sm = DriveStateMachine()
    _drive_to(sm, DriveRequest.ENABLE, DriveState.OPERATION_ENABLED)
    sm.controlword(next_controlword(sm.state, DriveRequest.QUICK_STOP, 0x0F))
    assert sm.state is DriveState.QUICK_STOP_ACTIVE
    sm.quick_stop_done()
    assert sm.state is DriveState.SWITCH_ON_DISABLED
    _drive_to(sm, DriveRequest.ENABLE, DriveState.OPERATION_ENABLED)
    assert sm.state is DriveState.OPERATION_ENABLED


def test_fault_reset_refused_while_cause_persists() -> None:
    sm = DriveStateMachine()
    _drive_to(sm, DriveRequest.ENABLE, DriveState.OPERATION_ENABLED)
    assert sm.fault(0x2310, persistent=True)
    assert sm.state is DriveState.FAULT_REACTION_ACTIVE
    sm.fault_reaction_done()
    assert sm.state is DriveState.FAULT
    _drive_to(sm, DriveRequest.FAULT_RESET, DriveState.SWITCH_ON_DISABLED, steps=4)
    assert sm.state is DriveState.FAULT
    sm.fault_cause_active = False
    _drive_to(sm, DriveRequest.FAULT_RESET, DriveState.SWITCH_ON_DISABLED, steps=4)
    assert sm.state is DriveState.SWITCH_ON_DISABLED


@pytest.mark.parametrize(
    "start",
    [
        DriveState.SWITCH_ON_DISABLED,
        DriveState.READY_TO_SWITCH_ON,
        DriveState.SWITCHED_ON,
        DriveState.OPERATION_ENABLED,
    ],
)
def test_disable_and_quick_stop_from_any_powered_state(start: DriveState) -> None:
    sm = DriveStateMachine()
    sm.state = start
    _drive_to(sm, DriveRequest.DISABLE, DriveState.READY_TO_SWITCH_ON)
    assert sm.state is DriveState.READY_TO_SWITCH_ON
    sm.state = start
    sm.controlword(next_controlword(start, DriveRequest.QUICK_STOP, 0))
    assert sm.state in (DriveState.QUICK_STOP_ACTIVE, DriveState.SWITCH_ON_DISABLED)
