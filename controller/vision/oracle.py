"""The oracle stand-in: a ground-truth document turned into an inspection.

Only behind the explicit ``--vision oracle`` option (test stand-in; every
inspection it makes says ``source="oracle"``). The document is what the simulated
camera side writes beside an exposure: ``belt_travel_mm`` and ``d_mm`` (the belt
travel at the exposure and at the object's true leading-edge crossing), ``defects``
(each ``class``, ``surface_mm`` in M at the exposure, outward unit ``normal``,
``radius_mm``) and ``surface_mm`` (surface sample points in M). The conversion into
the controller's belt frame is the one vision does, and the goals follow the one
goal rule of :func:`controller.goals.goal_for`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from controller.cell.sequencer import CaptureRecord
from controller.configuration.recipe import Recipe
from controller.goals import DefectGoal, InspectionStatus, ObjectInspection, goal_for


def inspection_from_truth(
    truth: dict[str, Any], rec: CaptureRecord, recipe: Recipe, latency_s: float
) -> tuple[ObjectInspection, float]:
    """The truth at the pattern exposure, in the controller's belt frame of the object.

    As vision does: a point seen at ``p`` (M) at the exposure is at
    ``p - (s_exposure - s0)`` in B, with the belt travel the controller recorded for
    the exposure and for the leading edge. Returns the inspection and the X shift
    from the true belt frame to the controller's (for scoring).
    """
    frame = rec.frame
    back = frame.travel(rec.pattern.s_mm)
    goals = []
    for k, d in enumerate(truth["defects"]):
        radius = float(d["radius_mm"])
        if 2.0 * radius < recipe.vision.min_defect_diameter_mm:
            continue
        sm = d["surface_mm"]
        surf = frame.to_belt((float(sm[0]), float(sm[1]), float(sm[2])), rec.pattern.s_mm)
        nv = d["normal"]
        nrm = (float(nv[0]), float(nv[1]), float(nv[2]))
        treatment = recipe.treatment_of(str(d["class"]))
        goal, approach = goal_for(surf, nrm, treatment, recipe.treatment.l_offset_mm)
        goals.append(
            DefectGoal(
                defect_id=k,
                defect_class=str(d["class"]),
                treatment=treatment,
                surface_mm=surf,
                normal=nrm,
                goal_mm=goal,
                approach_dir=approach,
                radius_mm=radius,
                area_mm2=math.pi * radius**2,
                score=1.0,
            )
        )
    pts = np.array(truth["surface_mm"], dtype=np.float64)  # a copy: shifted below
    pts[:, 0] -= back
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    c = pts.mean(axis=0)
    insp = ObjectInspection(
        rec.object_id,
        InspectionStatus.OK,
        tuple(goals),
        source="oracle",
        latency_ms=latency_s * 1000.0,
        centroid_mm=(float(c[0]), float(c[1]), float(c[2])),
        size_mm=(float(hi[0] - lo[0]), float(hi[1] - lo[1]), float(hi[2] - lo[2])),
        surface_mm=pts,
    )
    # true frame x + (s_true_exposure - d) - back = controller frame x
    shift = float(truth["belt_travel_mm"]) - float(truth.get("d_mm", 0.0)) - back
    return insp, shift
