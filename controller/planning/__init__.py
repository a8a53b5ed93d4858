"""Path planning for the tool: a voxel workspace in the belt frame and graph search on it.

* :mod:`.workspace`: the voxel grid (belt, machine parts, objects; inflation by the tool
  clearance; frames and conversions).
* :mod:`.goals`: the paper's offset condition and the free-goal check.
* :mod:`.search`: :func:`plan_path` with the complete planner (default), the paper's
  greedy planner and a scikit-image Dijkstra; :class:`NoPathError`.
* :mod:`.smoothing`: line-of-sight shortcutting of a cell path to corners.
* :mod:`.planner`: :func:`plan_in_mm`, corners in mm.
* :mod:`.reference`: slow, plain searches the planners are checked against.
"""

from controller.planning.goals import (
    GoalUnreachableError,
    check_goal_clearance,
    check_offset_condition,
    goal_cell,
)
from controller.planning.planner import (
    PlanResult,
    plan_in_mm,
    sample_polyline,
)
from controller.planning.search import (
    METHODS,
    Cell,
    NoPathError,
    octile_distance,
    path_length,
    plan_path,
)
from controller.planning.smoothing import line_of_sight, segment_cells, smooth_path
from controller.planning.workspace import (
    Workspace,
    belt_shift_mm,
    belt_to_machine,
    machine_box_in_belt_frame,
    machine_to_belt,
    reach_in_belt_frame,
)

__all__ = [
    "METHODS",
    "Cell",
    "GoalUnreachableError",
    "NoPathError",
    "PlanResult",
    "Workspace",
    "belt_shift_mm",
    "belt_to_machine",
    "check_goal_clearance",
    "check_offset_condition",
    "goal_cell",
    "line_of_sight",
    "machine_box_in_belt_frame",
    "machine_to_belt",
    "octile_distance",
    "path_length",
    "plan_in_mm",
    "plan_path",
    "reach_in_belt_frame",
    "sample_polyline",
    "segment_cells",
    "smooth_path",
]
