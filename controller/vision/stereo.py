"""One stereo module: rectification, bounded SGBM disparity, triangulation into B.

Frames: M (machine), B (the object's belt frame: ``p_M = p_B + travel * X`` during an
exposure, travel in mm from the bundle's encoder counts), the module's rectified left
camera frame (``x_rect = r_rect @ x_M + t_rect``, mm).

The disparity search is bounded per capture from the region of B the object can occupy
(``x in [-max_length - 5, 5]``, ``|y| <= max_halfwidth``, ``z in [0, max_height]``):
the laser grid repeats every ~15 px, so an unbounded search would be ambiguous. After
SGBM (3-way, with its speckle filter and left-right check) every disparity outside the
per-pixel interval between the belt plane and the maximum height along that pixel's
ray is dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.cameras.model import Calibration

FloatArray = NDArray[np.float64]

BLOCK_SIZE = 5


@dataclass(frozen=True)
class SearchBox:
    """The region of B an object can occupy (mm)."""

    x_min: float
    x_max: float
    half_width: float
    z_max: float

    def corners(self) -> FloatArray:
        xs = (self.x_min, self.x_max)
        ys = (-self.half_width, self.half_width)
        zs = (0.0, self.z_max)
        return np.array([[x, y, z] for x in xs for y in ys for z in zs], dtype=np.float64)


@dataclass
class ModuleResult:
    """Disparity and 3D data of one module, over a window of the rectified left view.

    Attributes:
        x0, y0: top-left of the window in the rectified left image (px).
        disparity: (h, w) float32 disparity in px, NaN where invalid.
        points_b: (h, w, 3) float32 points in B (mm), NaN where invalid.
        rect_pattern: (h, w) rectified left pattern image window.
        rect_right: rectified right pattern image over the rows of the window, from
            column ``right_x0`` (it reaches left of the window by the disparity range).
        right_x0: rectified column of ``rect_right[:, 0]``.
    """

    module: int
    x0: int
    y0: int
    disparity: NDArray[np.float32]
    points_b: NDArray[np.float32]
    rect_pattern: NDArray[np.uint8]
    rect_right: NDArray[np.uint8] = field(default_factory=lambda: np.zeros((0, 0), np.uint8))
    right_x0: int = 0


class StereoModuleRig:
    """Rectification and disparity of one stereo module of a calibration."""

    def __init__(self, calib: Calibration, module: int) -> None:
        mod = calib.modules[module]
        self.module = module
        self.left = calib.cameras[mod.left]
        self.right = calib.cameras[mod.right]
        self.size = self.left.size
        r, t = calib.stereo_extrinsics(module)
        r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(
            self.left.k,
            self.left.dist,
            self.right.k,
            self.right.dist,
            self.size,
            r,
            t.reshape(3, 1),
            flags=cv2.CALIB_ZERO_DISPARITY,
            alpha=0.0,
        )
        self.map_l = cv2.initUndistortRectifyMap(
            self.left.k, self.left.dist, r1, p1, self.size, cv2.CV_32FC1
        )
        self.map_r = cv2.initUndistortRectifyMap(
            self.right.k, self.right.dist, r2, p2, self.size, cv2.CV_32FC1
        )
        self.f = float(p1[0, 0])
        self.cx = float(p1[0, 2])
        self.cy = float(p1[1, 2])
        self.baseline = float(-p2[0, 3] / p2[0, 0])
        self.r_rect = np.asarray(r1 @ self.left.r, dtype=np.float64)
        self.t_rect = np.asarray(r1 @ self.left.t, dtype=np.float64)
        self.q = q
        # Unit rays in M of every rectified-left pixel (they never change).
        w, h = self.size
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        self.origin_m, self._rays = self.rays_rect_to_m(uu, vv)
        self._bounds: dict[float, tuple[FloatArray, FloatArray]] = {}
        if self.baseline <= 0:
            raise ValueError(
                f"module {module}: right camera is not at +x of the left one after "
                f"rectification (baseline {self.baseline:.1f} mm)"
            )

    def to_rect(self, p_m: FloatArray) -> FloatArray:
        return np.asarray(p_m @ self.r_rect.T + self.t_rect, dtype=np.float64)

    def rays_rect_to_m(self, u: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Origin (3,) and unit directions (N, 3) in M of rectified-left pixels."""
        d = np.stack([(u - self.cx) / self.f, (v - self.cy) / self.f, np.ones_like(u)], axis=-1)
        dm = d @ self.r_rect  # R^T v
        dm /= np.linalg.norm(dm, axis=-1, keepdims=True)
        origin = -self.r_rect.T @ self.t_rect
        return origin, dm

    def rays_window(self, x0: int, y0: int, x1: int, y1: int, step: int = 1) -> FloatArray:
        """Unit rays in M (h, w, 3) of the rectified-left pixels of a window (a view of
        the cached table; every ``step`` px). Their origin is ``origin_m``."""
        return self._rays[y0:y1:step, x0:x1:step]

    def window(self, box: SearchBox, travel_mm: float) -> tuple[int, int, int, int]:
        """(x0, y0, x1, y1): rectified-left window covering the search box at belt
        travel ``travel_mm``."""
        c = box.corners() + np.array([travel_mm, 0.0, 0.0])
        pr = self.to_rect(c)
        z = np.maximum(pr[:, 2], 1.0)
        u = self.f * pr[:, 0] / z + self.cx
        v = self.f * pr[:, 1] / z + self.cy
        w, h = self.size
        x0 = int(np.clip(math.floor(u.min()) - BLOCK_SIZE, 0, w - 1))
        x1 = int(np.clip(math.ceil(u.max()) + BLOCK_SIZE, 1, w))
        y0 = int(np.clip(math.floor(v.min()) - BLOCK_SIZE, 0, h - 1))
        y1 = int(np.clip(math.ceil(v.max()) + BLOCK_SIZE, 1, h))
        return x0, y0, x1, y1

    def compute(
        self,
        left_img: NDArray[np.uint8],
        right_img: NDArray[np.uint8],
        window: tuple[int, int, int, int],
        z_max: float,
        travel_mm: float,
    ) -> ModuleResult:
        """Disparity and B points of one laser exposure at belt travel ``travel_mm``.

        ``window`` = (x0, y0, x1, y1) in the rectified left image; the disparity range
        is the union of the per-pixel intervals between the belt plane and ``z_max``.
        """
        x0, y0, x1, y1 = window
        # Pixel coordinates as a row and a column (broadcast against the window).
        uu = np.arange(x0, x1, dtype=np.float64)[None, :]
        vv = np.arange(y0, y1, dtype=np.float64)[:, None]
        lo_all, hi_all = self.prepare(z_max)
        lo, hi = lo_all[y0:y1, x0:x1], hi_all[y0:y1, x0:x1]
        min_d = math.floor(float(lo.min()) - 2.0)
        num = int(math.ceil((float(hi.max()) + 2.0 - min_d) / 16.0) * 16)
        # SGBM leaves the first min_d + num columns without a full search: pad them.
        pad = min(x0, min_d + num + 1)
        xa = x0 - pad
        ml = (self.map_l[0][y0:y1, xa:x1], self.map_l[1][y0:y1, xa:x1])
        mr = (self.map_r[0][y0:y1, xa:x1], self.map_r[1][y0:y1, xa:x1])
        rl = cv2.remap(left_img, ml[0], ml[1], cv2.INTER_LINEAR)
        rr = cv2.remap(right_img, mr[0], mr[1], cv2.INTER_LINEAR)
        sgbm = cv2.StereoSGBM.create(
            minDisparity=min_d,
            numDisparities=num,
            blockSize=BLOCK_SIZE,
            P1=8 * BLOCK_SIZE * BLOCK_SIZE,
            P2=32 * BLOCK_SIZE * BLOCK_SIZE,
            disp12MaxDiff=1,
            uniquenessRatio=8,
            speckleWindowSize=60,
            speckleRange=2,
            mode=cv2.StereoSGBM_MODE_SGBM_3WAY,
        )
        raw = sgbm.compute(rl, rr)
        disp = raw[:, pad:].astype(np.float32) / 16.0
        disp[raw[:, pad:] <= min_d * 16] = np.nan
        bad = ~((disp >= lo - 1.0) & (disp <= hi + 1.0))
        disp[bad] = np.nan
        pm = self.rect_pixels_to_b(uu, vv, disp.astype(np.float64), travel_mm)
        return ModuleResult(
            self.module,
            x0,
            y0,
            disp.astype(np.float32),
            pm.astype(np.float32),
            np.ascontiguousarray(rl[:, pad:]),
            np.asarray(rr, dtype=np.uint8),
            xa,
        )

    def prepare(self, z_max: float) -> tuple[FloatArray, FloatArray]:
        """The per-pixel disparity bounds between the belt plane and ``z_max`` over the
        whole image (computed once per height, ~15 ms; call it at start-up so that
        the first object does not pay it)."""
        if z_max not in self._bounds:
            if len(self._bounds) > 4:
                self._bounds.clear()
            self._bounds[z_max] = self._disparity_bounds(self.origin_m, self._rays, z_max)
        return self._bounds[z_max]

    def _disparity_bounds(
        self, origin: FloatArray, rays: FloatArray, z_max: float
    ) -> tuple[FloatArray, FloatArray]:
        dz = np.minimum(rays[..., 2], -1e-6)
        t0 = -origin[2] / dz
        t1 = (z_max - origin[2]) / dz
        zr = rays @ self.r_rect[2]  # depth per unit ray length in the rectified frame
        d0 = self.f * self.baseline / np.maximum(t0 * zr, 1.0)
        d1 = self.f * self.baseline / np.maximum(t1 * zr, 1.0)
        return d0, d1

    def belt_points_b(
        self,
        x0: int,
        y0: int,
        w: int,
        h: int,
        travel_mm: float,
        where: NDArray[np.bool_] | None = None,
    ) -> FloatArray:
        """B points (h, w, 3) where the window's rays meet the belt plane z = 0; with
        ``where`` (h, w), those of its pixels only (N, 3)."""
        origin = self.origin_m
        rays = self.rays_window(x0, y0, x0 + w, y0 + h)
        if where is not None:
            rays = rays[where]
        t = -origin[2] / np.minimum(rays[..., 2], -1e-6)
        p = origin + rays * t[..., None]
        p[..., 0] -= travel_mm
        return np.asarray(p, dtype=np.float64)

    def rect_pixels_to_b(
        self, uu: FloatArray, vv: FloatArray, disp: FloatArray, travel_mm: float
    ) -> FloatArray:
        """B points (..., 3) of rectified-left pixels with disparities ``disp`` (the three
        arrays broadcast against each other)."""
        z = self.f * self.baseline / disp
        t = self.t_rect
        pr = np.empty((*np.broadcast_shapes(np.shape(uu), np.shape(vv), np.shape(z)), 3))
        pr[..., 0] = (uu - self.cx) * z / self.f - t[0]
        pr[..., 1] = (vv - self.cy) * z / self.f - t[1]
        pr[..., 2] = z - t[2]
        pm = pr @ self.r_rect
        pm[..., 0] -= travel_mm
        return np.asarray(pm, dtype=np.float64)
