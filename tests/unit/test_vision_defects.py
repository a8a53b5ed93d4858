"""Candidate seeds: what is left of a seed after its region seeds again only when it
is another defect."""

from __future__ import annotations

import numpy as np

from controller.vision.defects import STRONG_SIGMA, _seed_rest


def _blob(h: int, w: int, cy: float, cx: float, peak: float, sigma: float) -> np.ndarray:
    gy, gx = np.mgrid[0:h, 0:w]
    return peak * np.exp(-((gy - cy) ** 2 + (gx - cx) ** 2) / (2.0 * sigma**2))


def _rests(z: np.ndarray, region_thr: float) -> list[tuple[float, np.ndarray, np.ndarray]]:
    sy, sx = np.nonzero(z > STRONG_SIGMA)
    ry, rx = np.nonzero(z > region_thr)
    return _seed_rest(sy, sx, ry, rx, z.astype(np.float32), 8)


def test_halo_of_one_defect_does_not_seed_again() -> None:
    # One strong spot: the seed (z > 4) reaches well past its half-peak region, and its
    # contrast falls off all the way out.
    z = _blob(80, 80, 40.0, 40.0, 30.0, 9.0)
    assert _rests(z, 0.45 * 30.0) == []


def test_second_defect_in_the_same_seed_seeds_again() -> None:
    # A fainter defect joined to the strong one by the strong one's flank.
    z = np.maximum(_blob(80, 120, 40.0, 35.0, 30.0, 9.0), _blob(80, 120, 40.0, 78.0, 9.0, 4.0))
    rests = _rests(z, 0.45 * 30.0)
    assert len(rests) == 1
    peak, ys, xs = rests[0]
    assert 8.0 < peak <= 9.0
    assert abs(float(xs.mean()) - 78.0) < 6.0 and abs(float(ys.mean()) - 40.0) < 3.0
