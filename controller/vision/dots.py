"""Laser dots triangulated one by one: a relief cue finer than the SGBM field.

SGBM interpolates its disparity between the laser dots (7.5 mm apart on the object)
and smooths it, so relief of a few millimetres across (bumps, dents) is mostly lost
in it. Each dot, though, is a bright spot whose centre can be found to a fraction of
a pixel in both rectified views; its disparity is the difference of the two centres.
Skin mottling under a dot shifts its centre in both views alike (the same surface
point), so it cancels in the disparity. A dot's point is then compared with a smooth
surface through its neighbouring dots (a local quadric in the tangent frame of the
closed surface, the dot itself left out): what is left is the relief at the dot,
+ outward.

Frames: dot pixels are in the module's rectified left window (the pattern exposure),
which is also the pixel grid of the registered LED view; points are in B (mm).

Public API: :func:`detect_dots`, :func:`match_dots`, :func:`dot_relief` and
:func:`relief_images` (the per-dot relief spread onto the window's pixels).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from controller.vision.model3d import SurfaceModel

FloatArray = NDArray[np.float64]

# A dot: a local maximum of the lightly smoothed image this much (grey levels) above
# the darkest pixel around it (between the dots of a ~15 px grid).
DOT_PEAK_DN = 25.0
PEAK_WINDOW_PX = 7
# Centre: centroid of the 9x9 patch above half its height over the patch minimum
# (on rendered scenes: median 0.09 mm, p90 0.33 mm from the true surface; a 7x7 patch
# above a quarter: 0.19 / 0.67 mm; SGBM's points: 0.42 / 1.10 mm).
DOT_HALF_PX = 4
DOT_LEVEL = 0.5
# Right-view dot on the same rectified row (px) and near the SGBM disparity (px).
ROW_TOL_PX = 1.0
PRIOR_TOL_PX = 4.0
# Reference surface at a dot: a quadric through its nearest NEIGHBOURS_K dots within
# NEIGHBOUR_MM (the grid pitch is ~7.5 mm on the object), at least MIN_NEIGHBOURS;
# residuals below ROBUST_MM keep full weight in the reweighting.
NEIGHBOURS_K = 12
NEIGHBOUR_MM = 16.0
MIN_NEIGHBOURS = 8
ROBUST_MM = 0.2
# Relief below this many robust spreads counts as noise in the relief images.
RELIEF_NOISE_SIGMA = 2.0
SPLAT_SIGMA_PX = 4.0
RELIEF_SPREAD_FLOOR_MM = 0.15


@dataclass
class DotRelief:
    """Dots of one module's window.

    Attributes:
        x, y: subpixel dot centres in the rectified left window (px).
        disparity: dot disparities (px).
        points_b: (N, 3) dot points in B (mm).
        relief_mm: relief at each dot (mm, + outward), NaN without enough neighbours.
        spread_mm: robust spread of ``relief_mm`` over the module's dots.
    """

    x: FloatArray
    y: FloatArray
    disparity: FloatArray
    points_b: FloatArray
    relief_mm: FloatArray
    spread_mm: float


def detect_dots(
    img: NDArray[np.uint8], peak_dn: float = DOT_PEAK_DN
) -> tuple[FloatArray, FloatArray]:
    """Subpixel centres (x, y) of the laser dots of a grey image (px).

    The centre is the centroid of the dot's 9x9 patch above half its height over the
    patch minimum (saturated cores are symmetric, so they do not bias it).
    """
    f = img.astype(np.float32)
    sm = cv2.GaussianBlur(f, (0, 0), 1.0)
    k = PEAK_WINDOW_PX
    floor = cv2.erode(sm, np.ones((9, 9), np.uint8))
    top = cv2.dilate(sm, np.ones((k, k), np.uint8))
    peak = (sm >= top) & (sm - floor > peak_dn)
    ys, xs = np.nonzero(peak)
    h, w = f.shape
    m = DOT_HALF_PX
    ok = (ys >= m) & (ys < h - m) & (xs >= m) & (xs < w - m)
    ys, xs = ys[ok], xs[ok]
    if ys.size == 0:
        return np.zeros(0), np.zeros(0)
    oy, ox = np.mgrid[-m : m + 1, -m : m + 1]
    patch = f[ys[:, None] + oy.ravel()[None, :], xs[:, None] + ox.ravel()[None, :]]
    lo = patch.min(axis=1, keepdims=True)
    hi = patch.max(axis=1, keepdims=True)
    wts = np.maximum(patch - lo - DOT_LEVEL * (hi - lo), 0.0)
    s = np.maximum(wts.sum(axis=1), 1e-6)
    cx = xs + (wts * ox.ravel()[None, :]).sum(axis=1) / s
    cy = ys + (wts * oy.ravel()[None, :]).sum(axis=1) / s
    return cx.astype(np.float64), cy.astype(np.float64)


def match_dots(
    lx: FloatArray,
    ly: FloatArray,
    rx: FloatArray,
    ry: FloatArray,
    prior: FloatArray,
) -> FloatArray:
    """Disparity of each left dot (px; NaN when unmatched): the right dot on its row
    (within ``ROW_TOL_PX``) nearest ``lx - prior``, if within ``PRIOR_TOL_PX`` (the
    grid repeats every ~15 px, so the prior picks the period)."""
    disp = np.full(lx.shape[0], np.nan)
    if rx.size == 0 or lx.size == 0:
        return disp
    order = np.argsort(ry)
    rys, rxs = ry[order], rx[order]
    lo = np.searchsorted(rys, ly - ROW_TOL_PX)
    hi = np.searchsorted(rys, ly + ROW_TOL_PX)
    sel = np.flatnonzero((hi > lo) & np.isfinite(prior))
    if sel.size == 0:
        return disp
    # Each left dot's candidates (its row's right dots) side by side, padded with inf
    # errors; the first smallest error wins.
    lo_s, cnt = lo[sel], hi[sel] - lo[sel]
    slot = np.arange(int(cnt.max()))
    idx = np.minimum(lo_s[:, None] + slot[None, :], rxs.size - 1)
    cand = rxs[idx]
    err = np.where(
        slot[None, :] < cnt[:, None], np.abs((lx[sel] - prior[sel])[:, None] - cand), np.inf
    )
    k = np.argmin(err, axis=1)
    rows = np.arange(sel.size)
    ok = err[rows, k] < PRIOR_TOL_PX
    disp[sel[ok]] = lx[sel[ok]] - cand[rows[ok], k[ok]]
    return disp


def dot_relief(
    lx: FloatArray,
    ly: FloatArray,
    disp: FloatArray,
    points_b: FloatArray,
    model: SurfaceModel,
) -> DotRelief:
    """Relief at each matched dot: its height above a quadric fitted to the
    neighbouring dots (within ``NEIGHBOUR_MM`` in B, the dot itself left out; robust,
    one reweighting), in the tangent frame of the closed surface's normal there."""
    ok = np.isfinite(disp) & np.isfinite(points_b[:, 0])
    lx, ly, disp, pts = lx[ok], ly[ok], disp[ok], points_b[ok]
    n = lx.shape[0]
    relief = np.full(n, np.nan)
    if n > MIN_NEIGHBOURS:
        k = min(NEIGHBOURS_K + 1, n)
        dist, idx = cKDTree(pts).query(pts, k=k)
        dist, idx = dist[:, 1:], idx[:, 1:]  # the dot itself comes first
        use = dist < NEIGHBOUR_MM
        enough = use.sum(axis=1) >= MIN_NEIGHBOURS
        nrm = model.normal_at(pts)
        ref = np.where(np.abs(nrm[:, :1]) < 0.8, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        ta = np.cross(nrm, ref)
        ta /= np.maximum(np.linalg.norm(ta, axis=1), 1e-9)[:, None]
        tb = np.cross(nrm, ta)
        rel = pts[idx] - pts[:, None, :]
        u = np.einsum("nkc,nc->nk", rel, ta)
        v = np.einsum("nkc,nc->nk", rel, tb)
        hgt = np.einsum("nkc,nc->nk", rel, nrm)
        # Curvature terms in units of NEIGHBOUR_MM (well-conditioned normal equations).
        us, vs = u / NEIGHBOUR_MM, v / NEIGHBOUR_MM
        design = np.stack([np.ones_like(u), us, vs, us * us, us * vs, vs * vs], axis=-1)
        wts = use.astype(np.float64)
        coef = np.zeros((n, 6))
        for _ in range(2):
            aw = design * wts[..., None]
            ata = np.einsum("nki,nkj->nij", aw, design) + 1e-6 * np.eye(6)[None]
            atb = np.einsum("nki,nk->ni", aw, hgt)
            coef = np.linalg.solve(ata, atb[..., None])[..., 0]
            resid = hgt - np.einsum("nki,ni->nk", design, coef)
            wts = use / np.maximum(np.abs(resid), ROBUST_MM)
        relief = np.where(enough, -coef[:, 0], np.nan)
    fin = relief[np.isfinite(relief)]
    spread = float(1.4826 * np.median(np.abs(fin - np.median(fin)))) if fin.size else 1.0
    return DotRelief(lx, ly, disp, pts, relief, max(spread, RELIEF_SPREAD_FLOOR_MM))


def relief_images(
    dots: DotRelief, shape: tuple[int, int]
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """(relief_mm, relief_z, cover) images of a window: each dot's relief (mm, and in
    robust spreads) as a Gaussian bump of ``SPLAT_SIGMA_PX`` peaking at the dot, dots
    within ``RELIEF_NOISE_SIGMA`` spreads of zero left out; ``cover`` the same bump of
    height 1 for every dot with a relief (how near a measured dot is: where it is ~0,
    a zero relief means no dot, not a flat surface)."""
    h, w = shape
    fin = np.isfinite(dots.relief_mm)
    z = np.where(fin, dots.relief_mm, 0.0) / dots.spread_mm
    sel = fin & (np.abs(z) > RELIEF_NOISE_SIGMA)
    iy = np.clip(np.rint(dots.y).astype(np.int64), 0, h - 1)
    ix = np.clip(np.rint(dots.x).astype(np.int64), 0, w - 1)
    mm = np.zeros((h, w), np.float32)
    mm[iy[sel], ix[sel]] = dots.relief_mm[sel].astype(np.float32)
    cover = np.zeros((h, w), np.float32)
    cover[iy[fin], ix[fin]] = 1.0
    s = SPLAT_SIGMA_PX
    gain = np.float32(2.0 * np.pi * s * s)
    mm_img = np.asarray(cv2.GaussianBlur(mm, (0, 0), s) * gain, dtype=np.float32)
    cover_img = np.asarray(cv2.GaussianBlur(cover, (0, 0), s) * gain, dtype=np.float32)
    z_img = (mm_img / np.float32(dots.spread_mm)).astype(np.float32)
    return mm_img, z_img, np.minimum(cover_img, np.float32(1.0))
