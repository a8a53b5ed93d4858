"""The transition table: guards, reasons, impossible transitions."""

from __future__ import annotations

import pytest

from controller.cell.statemachine import (
    ABORTABLE,
    ANY_OPERATING,
    EXECUTE,
    CellState,
    ImpossibleTransitionError,
    StateMachine,
    Transition,
    TransitionLog,
    packml_state,
)


def machine(flags: dict[str, bool]) -> tuple[StateMachine, list[TransitionLog]]:
    log: list[TransitionLog] = []
    table = [
        Transition(ABORTABLE, CellState.ABORTING, "e-stop chain open", lambda: flags["estop"]),
        Transition(ANY_OPERATING, CellState.ABORTING, "fault", lambda: flags["fault"]),
        Transition(CellState.STARTING, CellState.WAIT, "ready", lambda: flags["ready"]),
        Transition(CellState.WAIT, CellState.APPROACH, "defect chosen", lambda: flags["goal"]),
        Transition(CellState.APPROACH, CellState.PROCESS, "arrived", lambda: flags["arrived"]),
        Transition(CellState.PROCESS, CellState.NEXT, "done", lambda: flags["done"]),
        Transition(CellState.NEXT, CellState.WAIT, "nothing left", lambda: True),
        Transition(CellState.ABORTING, CellState.ABORTED, "at rest", lambda: True),
        Transition(CellState.ABORTED, CellState.CLEARING, "clear", lambda: flags["reset"]),
    ]
    return StateMachine(CellState.STARTING, table, log.append), log


def test_normal_cycle_through_the_states_with_reasons() -> None:
    f = dict(
        estop=False, fault=False, ready=False, goal=False, arrived=False, done=False, reset=False
    )
    sm, log = machine(f)
    assert sm.step(0, 0.0) is CellState.STARTING and not log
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
        (CellState.STARTING, CellState.WAIT, "ready"),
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
        assert sm.step(0, 0.0) is CellState.ABORTING
        assert log[-1].reason == "e-stop chain open"


def test_one_transition_per_step_and_clear_from_aborted() -> None:
    f = dict(
        estop=False, fault=True, ready=True, goal=False, arrived=False, done=False, reset=False
    )
    sm, _ = machine(f)
    assert sm.step(0, 0.0) is CellState.ABORTING
    f["fault"] = False
    assert sm.step(1, 0.0) is CellState.ABORTED
    assert sm.step(2, 0.0) is CellState.ABORTED  # no clear requested yet
    f["reset"] = True
    assert sm.step(3, 0.0) is CellState.CLEARING


def test_a_set_source_applies_from_each_of_its_states_but_never_to_itself() -> None:
    f = dict(
        estop=True, fault=False, ready=False, goal=False, arrived=False, done=False, reset=False
    )
    for start in (*EXECUTE, CellState.STOPPED, CellState.CLEARING):
        sm, log = machine(f)
        sm.state = start
        assert sm.step(0, 0.0) is CellState.ABORTING
    sm, log = machine(f)
    sm.state = CellState.ABORTING
    assert sm.step(0, 0.0) is CellState.ABORTED  # not ABORTING -> ABORTING again
    assert [e.reason for e in log] == ["at rest"]


def test_packml_names() -> None:
    assert packml_state(CellState.APPROACH) == "Execute"
    assert packml_state(CellState.STOPPED) == "Stopped"
    assert packml_state(CellState.UNSUSPENDING) == "Unsuspending"


def test_impossible_transition_names_both_states() -> None:
    f = dict(
        estop=False, fault=False, ready=False, goal=False, arrived=False, done=False, reset=False
    )
    sm, _ = machine(f)
    with pytest.raises(ImpossibleTransitionError, match="STARTING -> PROCESS"):
        sm.request(CellState.PROCESS, "bug", 0, 0.0)
