"""plan_in_mm: corners in the belt frame."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from controller.planning import (
    NoPathError,
    PlanResult,
    Workspace,
    line_of_sight,
    plan_in_mm,
    plan_path,
    sample_polyline,
)
from controller.planning.search import path_length


def scene() -> Workspace:
    ws = Workspace.from_bounds((0, -60, 0), (300, 60, 120), cell_mm=4.0, inflation_mm=5.0)
    ws.mark_belt()
    centre = np.array([150.0, 0.0, 25.0])
    axes = np.array([40.0, 25.0, 25.0])

    def inside(p: np.ndarray) -> np.ndarray:
        return (((p - centre) / axes) ** 2).sum(axis=1) <= 1.0

    ws.mark_implicit(inside, centre - axes, centre + axes, name="object 3")
    return ws


START = (10.0, 3.0, 100.0)
GOAL = (202.0, 1.0, 14.0)  # low on the far flank of the tuber


@pytest.mark.parametrize("method", ["complete", "mcp", "greedy"])
def test_plan_in_mm_corners(method: str) -> None:
    ws = scene()
    res = plan_in_mm(ws, START, GOAL, method)
    assert isinstance(res, PlanResult) and res.method == method
    assert res.corners_mm[0].tolist() == list(START)
    assert res.corners_mm[-1].tolist() == list(GOAL)
    assert 2 <= len(res.corners_mm) < len(res.cells)
    # each corner-to-corner piece keeps to free cells (grid coordinates)
    pts = ws.to_cell_coords(res.corners_mm)
    cells = [tuple(c) for c in res.cells]
    for a, b in itertools.pairwise(pts):
        if line_of_sight(ws.occupied, a, b):
            continue
        # else it must be a straight run of the planner's own steps between cell centres
        i = cells.index(tuple(int(v) for v in np.rint(a)))
        j = cells.index(tuple(int(v) for v in np.rint(b)))
        assert np.allclose(a, cells[i]) and np.allclose(b, cells[j]) and j > i
        steps = {tuple(np.subtract(cells[k + 1], cells[k])) for k in range(i, j)}
        assert len(steps) == 1
    assert res.cell_path_length_mm == pytest.approx(path_length(res.cells) * 4.0)
    straight = float(np.linalg.norm(np.subtract(GOAL, START)))
    assert straight <= res.length_mm <= res.cell_path_length_mm + 2 * 4.0
    assert res.planning_time_s >= 0.0


def test_complete_is_never_longer_than_greedy() -> None:
    ws = scene()
    best = plan_in_mm(ws, START, GOAL).cell_path_length_mm
    greedy = plan_in_mm(ws, START, GOAL, "greedy").cell_path_length_mm
    assert best <= greedy + 1e-9


def test_unsmoothed_plan_visits_every_cell_centre() -> None:
    ws = scene()
    res = plan_in_mm(ws, START, GOAL, smooth=False)
    s = ws.cell_tuple(START)
    g = ws.cell_tuple(GOAL)
    assert res.cells == plan_path(ws.occupied, s, g)
    assert len(res.corners_mm) == len(res.cells) + 2


def test_start_and_goal_failures_name_the_point() -> None:
    ws = scene()
    with pytest.raises(NoPathError, match=r"^start .* inside object 3"):
        plan_in_mm(ws, (150.0, 0.0, 25.0), GOAL)
    with pytest.raises(NoPathError, match=r"^goal .* tool clearance of belt"):
        plan_in_mm(ws, START, (100.0, 0.0, 3.0))


def test_sample_polyline() -> None:
    corners = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [10.0, 3.0, 4.0]])
    pts = sample_polyline(corners, step_mm=1.0)
    assert pts[0].tolist() == [0.0, 0.0, 0.0] and pts[-1].tolist() == [10.0, 3.0, 4.0]
    assert len(pts) == 1 + 10 + 5
    assert np.linalg.norm(np.diff(pts, axis=0), axis=1).max() <= 1.0 + 1e-12
    with pytest.raises(ValueError, match="step_mm"):
        sample_polyline(corners, 0.0)


def test_planned_corners_stay_out_of_the_true_object() -> None:
    ws = scene()
    centre, axes = np.array([150.0, 0.0, 25.0]), np.array([40.0, 25.0, 25.0])
    res = plan_in_mm(ws, START, GOAL)
    pts = sample_polyline(res.corners_mm, 0.25)
    rho = np.sqrt((((pts - centre) / axes) ** 2).sum(axis=1))
    assert rho.min() > 1.0  # never inside the ellipsoid
    assert pts[:, 2].min() > 0.0  # nor in the belt
