"""Planning in millimetres for the cell: workspace + start/goal points -> corner points.

:func:`plan_in_mm` raises on failure. The cell runs it through
:mod:`controller.cell.planner_service` (in a worker process in the daemon), so that the
cyclic task only submits requests and polls for results.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from controller.planning.goals import GoalUnreachableError, goal_cell
from controller.planning.search import Cell, NoPathError, path_length, plan_path
from controller.planning.smoothing import shortcut
from controller.planning.workspace import Workspace


@dataclass(frozen=True)
class PlanResult:
    """A planned approach, in the belt frame B of the workspace's object (mm).

    ``corners_mm`` (K, 3): the points for the motion layer to follow as a chain of
    targets, from the exact start to the exact goal; each straight piece keeps to free
    cells. ``cells``: the 26-connected cell path found by the search. Lengths in mm:
    ``cell_path_length_mm`` between cell centres, ``length_mm`` along the corners.
    ``planning_time_s``: wall time of search and smoothing (not of building the
    workspace). ``tag``: a label of the caller's, passed through.
    """

    method: str
    corners_mm: npt.NDArray[np.float64]
    cells: list[Cell]
    cell_path_length_mm: float
    length_mm: float
    planning_time_s: float
    tag: object = None


def plan_in_mm(
    workspace: Workspace,
    start_mm: npt.ArrayLike,
    goal_mm: npt.ArrayLike,
    method: str = "complete",
    smooth: bool = True,
    allow_touching: bool = False,
    **options: object,
) -> PlanResult:
    """Plan the tool centre from ``start_mm`` to ``goal_mm`` (both in B, mm).

    Uses ``workspace.occupied`` (obstacles inflated by the tool clearance). With
    ``smooth`` the cell path is shortcut to a few corners (by the conservative
    line-of-sight test, or the grazing one with ``allow_touching``; see
    :func:`controller.planning.smoothing.line_of_sight`); without, every cell centre is
    a corner. The exact start and goal points are the first and last corners.

    Raises GoalUnreachableError (a NoPathError) when the goal lies outside the grid
    or in an occupied cell, NoPathError when the start does or no path exists; the
    ``reason`` says which and why. ValueError/TypeError for bad method or options.
    """
    t0 = time.perf_counter()
    try:
        start = goal_cell(workspace, start_mm, what="start")
    except GoalUnreachableError as exc:
        raise NoPathError(exc.reason) from None
    goal = goal_cell(workspace, goal_mm, what="goal")
    cells = plan_path(workspace.occupied, start, goal, method, **options)
    a = workspace.to_cell_coords(np.asarray(start_mm, dtype=np.float64).reshape(3))
    b = workspace.to_cell_coords(np.asarray(goal_mm, dtype=np.float64).reshape(3))
    pts = np.vstack((a, np.asarray(cells, dtype=np.float64), b))
    if smooth:
        pts = pts[shortcut(workspace.occupied, pts, allow_touching)]
    # drop repeated points (a start or goal exactly at its cell centre)
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    pts = np.vstack((pts[:1], pts[1:][step > 1e-12]))
    if len(pts) == 1:
        pts = np.vstack((pts, pts))
    corners = workspace.centre_mm(pts)
    corners[0] = np.asarray(start_mm, dtype=np.float64)
    corners[-1] = np.asarray(goal_mm, dtype=np.float64)
    length = float(np.linalg.norm(np.diff(corners, axis=0), axis=1).sum())
    return PlanResult(
        method=method,
        corners_mm=corners,
        cells=cells,
        cell_path_length_mm=path_length(cells) * workspace.cell_mm,
        length_mm=length,
        planning_time_s=time.perf_counter() - t0,
    )


def sample_polyline(corners_mm: npt.ArrayLike, step_mm: float = 0.5) -> npt.NDArray[np.float64]:
    """Points along a corner polyline (K, 3), at most ``step_mm`` apart, ends included.

    Same frame and unit as the corners. For checking a plan against ground truth, e.g.
    that no point comes within the tool radius of an object (add the belt travel to
    move them into the machine frame at a given encoder reading).
    """
    pts = np.asarray(corners_mm, dtype=np.float64).reshape(-1, 3)
    if step_mm <= 0:
        raise ValueError(f"step_mm = {step_mm}: must be > 0")
    out = [pts[:1]]
    for a, b in itertools.pairwise(pts):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step_mm)))
        t = np.arange(1, n + 1)[:, None] / n
        out.append(a + t * (b - a))
    return np.vstack(out)
