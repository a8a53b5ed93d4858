"""Ground truth of the plant: what was in front of the cameras at an exposure.

The plant knows where every object is and what defects it has. These functions
turn that into a JSON-ready document (the format the camera side writes beside
each exposure file, and that the ``--vision oracle`` stand-in reads) in M (mm), at
the instant of the exposure. The truth never travels through the camera interface
as images do; only the oracle stand-in and the scoring of a run read it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from sim_hw.objects import sphere_directions
from sim_hw.plant import ExposureEvent, PlacedObject, SimPlant

IN_VIEW_TOLERANCE_MM = 40.0
SURFACE_SAMPLES = 1500


class Scene(Protocol):
    """What the truth of an exposure is worked out from: the objects as placed on
    the belt and the light barrier's height (a :class:`SimPlant`, or a
    :class:`PlacedScene` in a process of its own)."""

    @property
    def placed(self) -> Sequence[PlacedObject]: ...

    @property
    def beam_height_mm(self) -> float: ...


@dataclass(frozen=True)
class PlacedScene:
    """The objects' placements and the beam height, without the plant."""

    placed: Sequence[PlacedObject]
    beam_height_mm: float


def truth_in_view(plant: Scene, ev: ExposureEvent, camera_x_mm: float) -> dict[str, Any] | None:
    """Ground truth of the object in front of the cameras at exposure ``ev``, in M (mm).

    JSON-ready: ``object_index``, ``belt_travel_mm``, ``defects`` (class, surface
    point, outward normal, radius) and ``surface`` (sample points of the surface),
    all at the instant of the exposure.
    """
    truth = truth_arrays_in_view(plant, ev, camera_x_mm)
    if truth is not None:
        truth["surface_mm"] = truth["surface_mm"].tolist()
    return truth


def truth_arrays_in_view(
    plant: Scene, ev: ExposureEvent, camera_x_mm: float
) -> dict[str, Any] | None:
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
    beam = plant.beam_height_mm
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
    dirs = sphere_directions(SURFACE_SAMPLES)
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
