"""What vision hands to the cell: per-object inspection results and defect goals.

Every position here is in the object's belt frame B (mm): the machine frame M at
the instant the object's leading edge crossed the light barrier (encoder latched
at ``s0``). A point ``p`` in B is at ``p + (s - s0) * X`` in M, where ``s`` is the
belt travel in mm. See ARCHITECTURE.md, "Frames and units".

The same types travel through the vision worker's result queue (they pickle) and
through the oracle that replays sim_hw's ground truth, so the cell cannot tell the
two apart except by the ``source`` field the report names.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any

Vec3 = tuple[float, float, float]


class Treatment(enum.StrEnum):
    """What the tool does to a defect class (recipe ``defects.classes.*.treatment``)."""

    WATER_JET = "water_jet"
    MILL = "mill"
    IGNORE = "ignore"


class InspectionStatus(enum.StrEnum):
    OK = "ok"
    UNINSPECTED = "uninspected"


DOWN: Vec3 = (0.0, 0.0, -1.0)
"""The water jet's treatment direction: straight down (-Z)."""


def min_goal_offset_mm(cell_mm: float) -> float:
    """The goal standoff a planner cell of ``cell_mm`` needs, exclusive: the paper's
    ``l_offset > sqrt(3) * l_cell``. The goal lies in its cell's cube, whose diameter is
    ``sqrt(3) * l_cell``; farther than that from the surface, no point of its cell
    touches the object, so the goal cell is free of the object's own voxels."""
    return math.sqrt(3.0) * cell_mm


def goal_offset_ok(l_offset_mm: float, cell_mm: float) -> bool:
    """Whether a goal standoff of ``l_offset_mm`` satisfies :func:`min_goal_offset_mm`."""
    return l_offset_mm > min_goal_offset_mm(cell_mm)


def goal_for(
    surface: Vec3, normal: Vec3, treatment: Treatment, l_offset_mm: float
) -> tuple[Vec3, Vec3]:
    """The goal rule: the offset point and the approach direction of a defect.

    The tool moves along ``approach`` during the treatment: straight down for the
    water jet (and for a class that is ignored), ``-normal`` for a centripetal milling
    plunge. The goal lies ``l_offset_mm`` back from the surface point along it.
    """
    d = (-normal[0], -normal[1], -normal[2]) if treatment is Treatment.MILL else DOWN
    goal = (
        surface[0] - l_offset_mm * d[0],
        surface[1] - l_offset_mm * d[1],
        surface[2] - l_offset_mm * d[2],
    )
    return goal, d


@dataclass(frozen=True)
class DefectGoal:
    """One defect to treat, in the object's belt frame B.

    Attributes:
        defect_id: index of the defect within its object (0, 1, ...).
        defect_class: class name from the recipe (``dark_spot``, ``dent``, ...).
        treatment: what to do with it.
        surface_mm: centroid of the defect region on the object surface, B, mm.
        normal: outward unit surface normal at ``surface_mm``.
        goal_mm: the offset point the tool approaches first: ``surface_mm`` plus
            ``l_offset_mm`` along ``-approach_dir``.
        approach_dir: unit vector of the tool motion during treatment (towards the
            surface): straight down (-Z) for the water jet, ``-normal`` for a
            centripetal milling plunge.
        radius_mm: radius of the defect region (equivalent disc), mm.
        area_mm2: area of the defect region on the surface, mm^2.
        score: classifier confidence in [0, 1].
        uncertainty_mm: how far (mm) the true defect centre may lie from
            ``surface_mm``, as the source estimates it (0: known exactly, as sim_hw's
            truth is). The treatment covers it where the recipe says so (a milling
            pocket of ``uncertainty_mm - tolerance_mm``).
    """

    defect_id: int
    defect_class: str
    treatment: Treatment
    surface_mm: Vec3
    normal: Vec3
    goal_mm: Vec3
    approach_dir: Vec3
    radius_mm: float
    area_mm2: float
    score: float = 1.0
    uncertainty_mm: float = 0.0


@dataclass(frozen=True)
class ObjectInspection:
    """Result of inspecting one object (one capture bundle).

    ``surface_mm`` is an optional (N, 3) float array of closed-surface sample points
    in B (mm) for the planner's voxel workspace; ``None`` when the source has none.
    It is built by the producer (vision worker, camera link), never in the cycle.
    """

    object_id: int
    status: InspectionStatus
    goals: tuple[DefectGoal, ...] = ()
    reason: str = ""
    source: str = "pipeline"
    latency_ms: float = 0.0
    centroid_mm: Vec3 = (0.0, 0.0, 0.0)
    size_mm: Vec3 = (0.0, 0.0, 0.0)
    surface_mm: Any = field(default=None, compare=False)
