"""The uncertainty a vision goal carries: dents by their size, spots and greening seen
by one module at a grazing angle by a fixed bound; sim_hw's truth none."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.vision.defects import Candidate
from controller.vision.pipeline import (
    GRAZING_UNCERTAINTY_MM,
    GRAZING_VIEW_COS,
    LOCATION_UNCERTAINTY,
    Detection,
    location_uncertainty_mm,
)


def cand(module: int, view_cos: float) -> Candidate:
    none = np.zeros(0, dtype=np.intp)
    z = np.zeros(3)
    return Candidate(module, (none, none), z, np.array([0.0, 0.0, 1.0]), 20.0, view_cos, z)


def det(cls: str, radius_mm: float, *cands: Candidate) -> Detection:
    area = math.pi * radius_mm**2
    return Detection(cls, 0.9, np.zeros(3), np.array([0.0, 0.0, 1.0]), area, list(cands))


def test_a_dent_is_uncertain_in_proportion_to_its_size() -> None:
    share, plus = LOCATION_UNCERTAINTY["dent"]
    small = location_uncertainty_mm(det("dent", 2.0, cand(0, 0.9), cand(1, 0.9)))
    large = location_uncertainty_mm(det("dent", 6.0, cand(0, 0.9), cand(1, 0.9)))
    assert small == pytest.approx(share * 2.0 + plus)
    assert large == pytest.approx(share * 6.0 + plus)
    assert small < 1.0 < large  # a small dent's plunge is enough, a large one's is not


@pytest.mark.parametrize("cls", ["dark_spot", "greening"])
def test_a_spot_seen_once_at_a_grazing_angle_is_uncertain(cls: str) -> None:
    grazing = GRAZING_VIEW_COS - 0.2
    square = GRAZING_VIEW_COS + 0.1
    assert location_uncertainty_mm(det(cls, 4.0, cand(1, grazing))) == GRAZING_UNCERTAINTY_MM
    # two candidates of the same module: still one view
    one_view = det(cls, 4.0, cand(1, grazing), cand(1, grazing + 0.1))
    assert location_uncertainty_mm(one_view) == GRAZING_UNCERTAINTY_MM
    # seen squarely, or by both modules: located as well as any
    assert location_uncertainty_mm(det(cls, 4.0, cand(1, square))) == 0.0
    assert location_uncertainty_mm(det(cls, 4.0, cand(0, grazing), cand(1, grazing))) == 0.0


def test_a_bump_is_not_given_an_uncertainty() -> None:
    assert location_uncertainty_mm(det("bump", 5.0, cand(0, 0.3))) == 0.0
