"""The transition table: guards, reasons, impossible transitions."""

from __future__ import annotations

import pytest

from controller.cell.statemachine import (
    ANY_OPERATING,
    CellState,
    ImpossibleTransitionError,
    StateMachine,
    Transition,
    TransitionLog,
)


def machine(flags: dict[str, bool]) -> tuple[StateMachine, list[TransitionLog]]:
    log: list[TransitionLog] = []
    table = [
        Transition(ANY_OPERATING, CellState.ESTOP, "e-stop chain open", lambda: flags["estop"]),
        Transition(ANY_OPERATING, CellState.FAULT, "fault", lambda: flags["fault"]),
        Transition(CellState.STARTUP, CellState.WAIT, "ready", lambda: flags["ready"]),
        Transition(CellState.WAIT, CellState.APPROACH, "defect chosen", lambda: flags["goal"]),
        Transition(CellState.APPROACH, CellState.PROCESS, "arrived", lambda: flags["arrived"]),
        Transition(CellState.PROCESS, CellState.NEXT, "done", lambda: flags["done"]),
        Transition(CellState.NEXT, CellState.WAIT, "nothing left", lambda: True),
        Transition(CellState.FAULT, CellState.STARTUP, "reset", lambda: flags["reset"]),
    ]
    return StateMachine(CellState.STARTUP, table, log.append), log


def test_normal_cycle_through_the_states_with_reasons() -> None:
    f = dict(
        estop=False, fault=False, ready=False, goal=False, arrived=False, done=False, reset=False
    )
    sm, log = machine(f)
    assert sm.step(0, 0.0) is CellState.STARTUP and not log
    f["ready"] = True
    assert sm.step(1, 0.002) is CellState.WAIT
    f["goal"] = True
    sm.step(2, 0.004)
    f["arrived"] = True
    sm.step(3, 0.006)
    f["done"] = True
    sm.step(4, 0.008)
    sm.step(5, 0.010)
    assert [(e.source, e.target, e.reason) for e in log] == [
        (CellState.STARTUP, CellState.WAIT, "ready"),
        (CellState.WAIT, CellState.APPROACH, "defect chosen"),
        (CellState.APPROACH, CellState.PROCESS, "arrived"),
        (CellState.PROCESS, CellState.NEXT, "done"),
        (CellState.NEXT, CellState.WAIT, "nothing left"),
    ]
    assert log[2].cycle == 3


def test_safety_transitions_win_from_every_operating_state_and_estop_first() -> None:
    for start in (CellState.WAIT, CellState.APPROACH, CellState.PROCESS):
        f = dict(
            estop=True, fault=True, ready=True, goal=True, arrived=True, done=True, reset=False
        )
        sm, log = machine(f)
        sm.state = start
        assert sm.step(0, 0.0) is CellState.ESTOP
        assert log[-1].reason == "e-stop chain open"


def test_one_transition_per_step_and_reset_from_fault() -> None:
    f = dict(
        estop=False, fault=True, ready=True, goal=False, arrived=False, done=False, reset=False
    )
    sm, _ = machine(f)
    assert sm.step(0, 0.0) is CellState.FAULT
    f["fault"] = False
    assert sm.step(1, 0.0) is CellState.FAULT  # no reset requested yet
    f["reset"] = True
    assert sm.step(2, 0.0) is CellState.STARTUP


def test_impossible_transition_names_both_states() -> None:
    f = dict(
        estop=False, fault=False, ready=False, goal=False, arrived=False, done=False, reset=False
    )
    sm, _ = machine(f)
    with pytest.raises(ImpossibleTransitionError, match="STARTUP -> PROCESS"):
        sm.request(CellState.PROCESS, "bug", 0, 0.0)
