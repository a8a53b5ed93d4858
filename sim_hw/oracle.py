"""The oracle: sim_hw's ground truth published as goals through the vision interface.

Only behind an explicit option (``controller simulate --vision oracle``), named in
the report. It plays a perfect vision system: for each capture the controller made,
it finds the object that was in front of the cameras at the pattern exposure, and
reports its true defects and surface in the *controller's* belt frame of that
object, converted with the encoder counts the controller recorded in the capture
meta (as the real pipeline does). Results come back after a fixed virtual latency,
so lockstep runs stay repeatable.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from controller.cell.sequencer import CaptureRecord
from controller.configuration.recipe import Recipe
from controller.goals import DefectGoal, InspectionStatus, ObjectInspection, Treatment
from sim_hw.objects import _sphere_directions
from sim_hw.plant import ExposureEvent, SimPlant

IN_VIEW_TOLERANCE_MM = 40.0
SURFACE_SAMPLES = 1500
UP = (0.0, 0.0, 1.0)
DOWN = (0.0, 0.0, -1.0)


def goal_for(
    surface: tuple[float, float, float],
    normal: tuple[float, float, float],
    treatment: Treatment,
    l_offset_mm: float,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Goal point and approach direction for a treatment (see controller.goals)."""
    d = (-normal[0], -normal[1], -normal[2]) if treatment is Treatment.MILL else DOWN
    goal = (
        surface[0] - l_offset_mm * d[0],
        surface[1] - l_offset_mm * d[1],
        surface[2] - l_offset_mm * d[2],
    )
    return goal, d


class OracleVision:
    """An inspection source fed from captures; ``poll()`` releases after ``latency_s``."""

    def __init__(
        self,
        plant: SimPlant,
        recipes: Callable[[str], Recipe],
        camera_x_mm: float,
        latency_s: float = 0.06,
    ) -> None:
        self.plant = plant
        self.recipes = recipes
        self.camera_x_mm = camera_x_mm
        self.latency_s = latency_s
        self._pending: deque[tuple[float, ObjectInspection]] = deque()
        self._captures: deque[tuple[CaptureRecord, float]] = deque()
        self.now_s = 0.0
        self.t0_ns = 0
        self.matched: dict[int, int] = {}  # controller object id -> plant object index
        self.shifts: dict[int, float] = {}  # controller belt frame x - true belt frame x, mm

    def submit(self, rec: CaptureRecord, now_s: float) -> None:
        self._captures.append((rec, now_s))

    def _exposure_near(self, t_s: float) -> ExposureEvent | None:
        return exposure_near(self.plant, self.t0_ns, t_s)

    def _inspect(self, rec: CaptureRecord) -> ObjectInspection:
        ev = self._exposure_near(rec.pattern.t_s)
        if ev is None:
            return ObjectInspection(
                rec.object_id,
                InspectionStatus.UNINSPECTED,
                reason="camera gave no image",
                source="oracle",
            )
        truth = _truth_in_view(self.plant, ev, self.camera_x_mm)
        if truth is None:
            return ObjectInspection(
                rec.object_id,
                InspectionStatus.UNINSPECTED,
                reason="no object in view",
                source="oracle",
            )
        self.matched[rec.object_id] = int(truth["object_index"])
        insp, shift = inspection_from_truth(truth, rec, self.recipes(rec.recipe), self.latency_s)
        self.shifts[rec.object_id] = shift
        return insp

    def process(self, now_s: float) -> None:
        """Inspect captures whose last (relief) exposure has happened."""
        self.now_s = now_s
        while self._captures:
            rec, t_sub = self._captures[0]
            if now_s < rec.relief.t_s + 0.002:
                break
            self._captures.popleft()
            self._pending.append((t_sub + self.latency_s, self._inspect(rec)))

    def poll(self) -> list[ObjectInspection]:
        out = []
        while self._pending and self._pending[0][0] <= self.now_s + 1e-9:
            out.append(self._pending.popleft()[1])
        return out


def truth_in_view(plant: SimPlant, ev: ExposureEvent, camera_x_mm: float) -> dict[str, Any] | None:
    """Ground truth of the object in front of the cameras at exposure ``ev``, in M (mm).

    JSON-ready: ``object_index``, ``belt_travel_mm``, ``defects`` (class, surface
    point, outward normal, radius) and ``surface`` (sample points of the surface),
    all at the instant of the exposure.
    """
    truth = _truth_in_view(plant, ev, camera_x_mm)
    if truth is not None:
        truth["surface_mm"] = truth["surface_mm"].tolist()
    return truth


def _truth_in_view(plant: SimPlant, ev: ExposureEvent, camera_x_mm: float) -> dict[str, Any] | None:
    """:func:`truth_in_view` with the surface points as an (N, 3) array (same values)."""
    best, best_d = -1, math.inf
    for i, p in enumerate(plant.placed):
        d = abs((ev.belt_travel_mm - p.d_mm) - camera_x_mm)
        if d < best_d:
            best, best_d = i, d
    if best < 0 or best_d > IN_VIEW_TOLERANCE_MM:
        return None
    placed = plant.placed[best]
    spec = placed.spec
    shift = ev.belt_travel_mm - placed.d_mm  # true belt frame -> M at the exposure
    beam = plant.cell.layout.light_barrier_height_mm
    defects = []
    for dfc, pt, nv in spec.defects_in_b(beam):
        defects.append(
            {
                "class": dfc.defect_class,
                "surface_mm": [float(pt[0] + shift), float(pt[1]), float(pt[2])],
                "normal": [float(nv[0]), float(nv[1]), float(nv[2])],
                "radius_mm": float(dfc.radius_mm),
            }
        )
    dirs = _sphere_directions(SURFACE_SAMPLES)
    pts = spec.surface_body(dirs) @ spec.rotation.T + np.asarray(placed.centre_b)
    pts[:, 0] += shift
    return {
        "object_index": best,
        "d_mm": float(placed.d_mm),
        "exposure_index": ev.index,
        "t_ns": ev.t_ns,
        "encoder_count": ev.encoder_count,
        "belt_travel_mm": ev.belt_travel_mm,
        "laser": ev.laser,
        "led": ev.led,
        "raking": ev.raking,
        "defects": defects,
        "surface_mm": np.round(pts, 3),
    }


def inspection_from_truth(
    truth: dict[str, Any], rec: CaptureRecord, recipe: Recipe, latency_s: float
) -> tuple[ObjectInspection, float]:
    """The truth at the pattern exposure, in the controller's belt frame of the object.

    As vision does: a point seen at ``p`` (M) at the exposure is at
    ``p - (s_exposure - s0)`` in B, with the belt travel the controller recorded for
    the exposure and for the leading edge. Returns the inspection and the X shift
    from the true belt frame to the controller's (for scoring).
    """
    back = rec.pattern.s_mm - rec.s0_mm
    goals = []
    for k, d in enumerate(truth["defects"]):
        radius = float(d["radius_mm"])
        if 2.0 * radius < recipe.vision.min_defect_diameter_mm:
            continue
        sm = d["surface_mm"]
        surf = (float(sm[0]) - back, float(sm[1]), float(sm[2]))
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


EXPOSURE_MATCH_S = 0.01
RECENT_EXPOSURES = 12
"""Exposures :func:`exposure_near` looks back through: four objects' three each."""


def exposure_near(plant: SimPlant, t0_ns: int, t_s: float) -> ExposureEvent | None:
    """The recent exposure nearest to ``t_s`` (s since ``t0_ns``), within 10 ms."""
    best, best_dt = None, math.inf
    for ev in reversed(plant.exposures[-RECENT_EXPOSURES:]):
        dt = abs((ev.t_ns - t0_ns) / 1e9 - t_s)
        if dt < best_dt:
            best, best_dt = ev, dt
    return best if best_dt < EXPOSURE_MATCH_S else None
