"""The closed surface of an object from its stereo points, in the belt frame B.

The object is taken as star-shaped about a centre ``c`` (B, mm): x and y at the middle
of the robust extent of the points, z at half the top height (it rests on the belt).
Points are binned on a coarse spherical grid (pole along B's +X, see
:mod:`controller.vision.surface`); each bin keeps the median radius; bins without data
(the underside, hidden flanks) are filled by normalized Gaussian smoothing on the
sphere, then clipped to the belt plane (no surface below z = 0). Normals come from the
finished grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from controller.vision.surface import (
    RadialSurface,
    direction_to_grid,
    grid_directions,
    row_norm,
)

FloatArray = NDArray[np.float64]

MODEL_ROWS = 46  # 4 degrees
MODEL_COLS = 90


@dataclass
class SurfaceModel:
    """A closed surface in B: ``centre_b + r(d) * d``.

    Attributes:
        centre_b: centre (mm, B).
        surface: radius grid (mm) about the centre.
        normals: outward unit normals (rows, cols, 3) in B.
        observed: (rows, cols) bool, True where the bin had stereo points.
    """

    centre_b: FloatArray
    surface: RadialSurface
    normals: NDArray[np.float32]
    observed: NDArray[np.bool_]

    def radius_at(self, points_b: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(model radius, point radius) along the directions of B points (N, 3)."""
        q = points_b - self.centre_b
        n = row_norm(q)
        d = q / np.maximum(n, 1e-9)[:, None]
        return self.surface.radius_at(d), n

    def normal_at(self, points_b: FloatArray) -> FloatArray:
        q = points_b - self.centre_b
        d = q / np.maximum(row_norm(q), 1e-9)[:, None]
        nv = self.surface.sample(self.normals, d)
        return np.asarray(nv / np.maximum(row_norm(nv), 1e-9)[:, None])

    def raycast(
        self, origin_b: FloatArray, dirs: FloatArray, t_hint: FloatArray | None = None
    ) -> FloatArray:
        """Distance (mm) along rays from ``origin_b`` (3,) along unit ``dirs`` (N, 3) to
        their first hit; NaN where a ray misses. ``t_hint``: nearby guesses (NaN: none)."""
        o = np.broadcast_to(origin_b - self.centre_b, dirs.shape).copy()
        return self.surface.raycast(
            o, np.ascontiguousarray(dirs), steps=16, t_hint=t_hint, march_unhinted=True
        )

    def sample_points(self, observed_only: bool = False) -> FloatArray:
        """Surface points (N, 3) in B at the grid nodes."""
        p = self.surface.points() + self.centre_b
        if observed_only:
            return np.asarray(p[self.observed], dtype=np.float64)
        return np.asarray(p.reshape(-1, 3), dtype=np.float64)


def _wrap_blur(img: NDArray[np.float32], sigma: float) -> NDArray[np.float32]:
    """Gaussian blur of a (theta, phi) grid, wrapping in phi."""
    pad = math.ceil(3 * sigma)
    ext = np.concatenate([img[:, -pad:], img, img[:, :pad]], axis=1)
    out = cv2.GaussianBlur(ext, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    return np.asarray(out[:, pad:-pad], dtype=np.float32)


def fit_surface(
    points_b: FloatArray, rows: int = MODEL_ROWS, cols: int = MODEL_COLS
) -> SurfaceModel:
    """Closed surface from stereo points (N, 3, B, mm) of one object.

    Raises:
        ValueError: fewer than 200 points.
    """
    p = np.asarray(points_b, dtype=np.float64)
    if p.shape[0] < 200:
        raise ValueError(f"only {p.shape[0]} surface points")
    lo, hi = np.percentile(p, [0.5, 99.5], axis=0)
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] / 2])
    # Each point's radius and grid node, once; all further steps work on the points
    # sorted by bin, then radius (a subset of a sorted list stays sorted).
    q = p - centre
    n = row_norm(q)
    d = q / np.maximum(n, 1e-9)[:, None]
    col, row = direction_to_grid(d, rows, cols)
    ri = np.clip(np.rint(row).astype(np.int64), 0, rows - 1)
    ci = np.rint(col).astype(np.int64) % cols
    key = ri * cols + ci
    # One float sort key (radii are far below 1024 mm).
    order = np.argsort(key * 1024.0 + np.minimum(n, 1023.0))
    ns, ks, ri, ci = n[order], key[order], ri[order], ci[order]
    # Outliers: patches matched one laser-grid period off sit ~10 mm off the surface
    # and can fill whole bins, so compare against a much smoother version first.
    for sigma, limit in ((3.0, 4.0), (0.0, 4.0)):
        radius, _, _ = _bin(ns, ks, centre, rows, cols)
        ref_grid = _wrap_blur(radius, sigma) if sigma > 0 else radius
        keep = np.abs(ns - ref_grid[ri, ci]) < limit
        if keep.sum() >= 200:
            ns, ks, ri, ci = ns[keep], ks[keep], ri[keep], ci[keep]
    radius, observed, _counts = _bin(ns, ks, centre, rows, cols)
    surface = RadialSurface(radius.astype(np.float32))
    return SurfaceModel(centre, surface, surface.normals(), observed)


def _bin(
    ns: FloatArray, ks: NDArray[np.int64], centre: FloatArray, rows: int, cols: int
) -> tuple[NDArray[np.float32], NDArray[np.bool_], NDArray[np.float32]]:
    """Radius grid (median per bin, gaps filled), observed bins and bin weights from
    point radii ``ns`` and their bins ``ks`` (row * cols + col), sorted by bin, then
    radius."""
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    ends = np.r_[starts[1:], ks.size]
    med = ns[(starts + ends - 1) // 2]
    cnt = (ends - starts).astype(np.float32)
    rad = np.zeros(rows * cols, np.float32)
    w = np.zeros(rows * cols, np.float32)
    rad[ks[starts]] = med
    w[ks[starts]] = np.minimum(cnt, 8.0)
    rad_g = rad.reshape(rows, cols)
    w_g = w.reshape(rows, cols)
    observed = w_g >= 2.0
    w_g = np.where(observed, w_g, 0.0).astype(np.float32)
    # Light smoothing of the observed part, wider filling of the rest.
    num = _wrap_blur(rad_g * w_g, 0.8)
    den = _wrap_blur(w_g, 0.8)
    smooth = np.where(den > 1e-3, num / np.maximum(den, 1e-6), 0.0).astype(np.float32)
    filled = smooth.copy()
    have = den > 0.3
    for sigma in (2.0, 4.0, 8.0, 16.0):
        if np.all(have):
            break
        num2 = _wrap_blur(np.where(have, filled, 0.0).astype(np.float32), sigma)
        den2 = _wrap_blur(have.astype(np.float32), sigma)
        fill = num2 / np.maximum(den2, 1e-6)
        new = (~have) & (den2 > 0.05)
        filled[new] = fill[new]
        have = have | new
    if not np.all(have):
        filled[~have] = float(np.median(filled[have])) if np.any(have) else 30.0
    # No surface below the belt plane.
    dirs = grid_directions(rows, cols)
    dz = dirs[..., 2]
    below = dz < -1e-6
    limit = np.where(below, centre[2] / np.maximum(-dz, 1e-6), np.inf)
    filled = np.minimum(filled, limit).astype(np.float32)
    return filled, observed, w_g
