"""Goal checks: the paper's offset condition and whether a goal lands in a free cell.

A goal is the point (belt frame B, mm) the tool centre must reach before treating a
defect: the surface point offset by ``l_offset_mm`` along the treatment direction.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from controller.goals import goal_offset_ok, min_goal_offset_mm
from controller.planning.search import Cell, NoPathError
from controller.planning.workspace import Workspace


class GoalUnreachableError(NoPathError):
    """The goal cannot be planned to: outside the grid, or in an occupied cell.

    ``reason`` names the goal (mm and cell) and what blocks it; ``cell`` is the cell
    index (possibly outside the grid).
    """

    def __init__(self, reason: str, cell: Cell) -> None:
        super().__init__(reason)
        self.cell = cell


def check_offset_condition(l_offset_mm: float, cell_mm: float) -> None:
    """Refuse a goal offset that does not satisfy the paper's ``l_offset > sqrt(3) * l_cell``.

    Why: the goal point lies in its cell's cube, whose diameter is ``sqrt(3) * l_cell``;
    if the goal is farther than that from the surface, no point of its cell touches
    the object, so the goal cell is free of the object's own voxels. Raises ValueError
    naming both values (for the recipe loader to report with the file and key).
    """
    if not (math.isfinite(cell_mm) and cell_mm > 0):
        raise ValueError(f"cell size {cell_mm} mm: must be a finite number > 0")
    if not math.isfinite(l_offset_mm):
        raise ValueError(f"goal offset {l_offset_mm} mm: must be a finite number")
    limit = min_goal_offset_mm(cell_mm)
    if not goal_offset_ok(l_offset_mm, cell_mm):
        raise ValueError(
            f"goal offset l_offset = {l_offset_mm:g} mm must exceed sqrt(3) * cell size = "
            f"sqrt(3) * {cell_mm:g} mm = {limit:.3f} mm, or the goal cell may touch the "
            "object; raise the offset or lower the cell size"
        )


def check_goal_clearance(l_offset_mm: float, cell_mm: float, inflation_mm: float) -> None:
    """Refuse a goal offset that the obstacle inflation could swallow (worst case).

    With obstacles grown by ``inflation_mm`` (tool radius + margin), a goal cell is
    blocked by its own object when its centre is within ``inflation_mm`` of one of
    the object's voxels (cubes of inside cells). The goal cell's centre is at most half
    a cell diagonal from the goal, and every voxel of the object lies within half a
    cell diagonal of it, so ``l_offset > inflation + sqrt(3) * l_cell`` keeps the goal
    cell free: the paper's condition with the tool clearance added. Raises
    ValueError naming the three values. This is a guarantee, not a prediction: goals
    that break it are usually still free, and :func:`goal_cell` checks each at run
    time (with 4 mm cells, 5 mm inflation and a 10 mm offset the guarantee needs
    11.9 mm, yet ``controller bench plan`` found every such goal free).
    """
    check_offset_condition(l_offset_mm, cell_mm)
    limit = inflation_mm + min_goal_offset_mm(cell_mm)
    if not l_offset_mm > limit:
        raise ValueError(
            f"goal offset l_offset = {l_offset_mm:g} mm must exceed tool clearance + a cell "
            f"diagonal = {inflation_mm:g} mm + sqrt(3) * {cell_mm:g} mm = {limit:.3f} mm, "
            "or the goal may fall in the inflated object"
        )


def goal_cell(workspace: Workspace, goal_mm: npt.ArrayLike, what: str = "goal") -> Cell:
    """Cell of a goal point (B, mm) if it is free; else raise GoalUnreachableError.

    The reason tells whether the point is outside the grid, inside an obstacle
    (naming it, e.g. a neighbouring object), within the tool clearance of one, or
    outside the tool's reach. ``what`` names the point in messages ("goal", "start").
    """
    p = np.asarray(goal_mm, dtype=np.float64).reshape(3)
    where = f"{what} ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm"
    if not np.all(np.isfinite(p)):
        raise GoalUnreachableError(f"{where} is not a finite point", (0, 0, 0))
    cell = workspace.cell_tuple(p)
    if not bool(workspace.in_grid(np.array(cell))):
        lo, hi = workspace.lo_mm, workspace.hi_mm
        raise GoalUnreachableError(
            f"{where} is outside the workspace grid "
            f"({lo[0]:.0f}..{hi[0]:.0f}, {lo[1]:.0f}..{hi[1]:.0f}, {lo[2]:.0f}..{hi[2]:.0f} mm)",
            cell,
        )
    if not workspace.occupied[cell]:
        return cell
    name = workspace.blocked_by(cell)
    if workspace.raw[cell]:
        why = f"inside {name}"
    elif workspace.limits[cell]:
        why = f"blocked: {name}"
    else:
        why = f"within the {workspace.inflation_mm:g} mm tool clearance of {name}"
    raise GoalUnreachableError(f"{where} falls in cell {cell}, {why}", cell)
