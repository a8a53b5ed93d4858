"""Goal checks: the paper's offset condition and free goal cells with reasons."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.planning import (
    GoalUnreachableError,
    NoPathError,
    Workspace,
    check_goal_clearance,
    check_offset_condition,
    goal_cell,
)


def test_offset_condition() -> None:
    check_offset_condition(7.0, 4.0)  # sqrt(3) * 4 = 6.93
    for bad in (6.9, 4 * math.sqrt(3), 0.0, -1.0):
        with pytest.raises(ValueError) as err:
            check_offset_condition(bad, 4.0)
        assert f"{bad:g} mm" in str(err.value) and "4 mm" in str(err.value)
    with pytest.raises(ValueError, match="cell size"):
        check_offset_condition(7.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        check_offset_condition(math.nan, 4.0)


def test_goal_clearance_condition() -> None:
    check_goal_clearance(12.0, 4.0, 5.0)  # 5 + 6.93 = 11.93
    with pytest.raises(ValueError) as err:
        check_goal_clearance(10.0, 4.0, 5.0)
    assert "10 mm" in str(err.value) and "5 mm" in str(err.value) and "4 mm" in str(err.value)


def test_goal_offset_by_the_condition_lands_in_a_free_cell() -> None:
    """Goals at l_offset above a sphere's surface (in every direction) are free."""
    cell, inflation, r = 4.0, 5.0, 25.0
    l_offset = inflation + math.sqrt(3) * cell + 0.01
    check_goal_clearance(l_offset, cell, inflation)
    ws = Workspace.from_bounds((0, 0, 0), (120, 120, 120), cell, inflation)
    centre = np.array([60.7, 59.3, 61.1])
    ws.mark_implicit(lambda p: np.linalg.norm(p - centre, axis=1) <= r, centre - r, centre + r)
    rng = np.random.default_rng(0)
    u = rng.normal(size=(2000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    for goal in centre + (r + l_offset) * u:
        goal_cell(ws, goal)  # raises if blocked


def workspace() -> Workspace:
    ws = Workspace.from_bounds((0, -50, 0), (200, 50, 100), cell_mm=4.0, inflation_mm=5.0)
    ws.mark_belt()
    ws.mark_box((100, -20, 0), (140, 20, 40), name="object 12")
    ws.mark_outside((0, -50, 0), (180, 50, 100))
    return ws


@pytest.mark.parametrize(
    ("goal", "words"),
    [
        ((120, 0, 20), ["inside object 12", "goal (120.0, 0.0, 20.0) mm"]),
        ((120, 0, 43), ["within the 5 mm tool clearance of object 12"]),
        ((50, 0, 2), ["within the 5 mm tool clearance of belt"]),
        ((50, 0, -3), ["outside the workspace grid"]),
        ((190, 0, 50), ["outside the tool's reach"]),
    ],
)
def test_goal_in_occupied_cell_is_unreachable_with_the_reason(
    goal: tuple[float, float, float], words: list[str]
) -> None:
    ws = workspace()
    with pytest.raises(GoalUnreachableError) as err:
        goal_cell(ws, goal)
    assert isinstance(err.value, NoPathError)
    for w in words:
        assert w in err.value.reason
    assert "cell" in err.value.reason or "outside" in err.value.reason


def test_free_goal_gives_its_cell() -> None:
    ws = workspace()
    assert goal_cell(ws, (50.0, 0.0, 50.0)) == ws.cell_tuple((50.0, 0.0, 50.0))
