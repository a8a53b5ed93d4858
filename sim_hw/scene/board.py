"""Chessboard views for calibration: a planar board at a pose in M, seen by a camera.

The board is rendered by inverse mapping: each pixel's ray is intersected with the
board plane and the square parity looked up (4x4 supersampled), then blurred and
noised like the other images.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from controller.vision.calibration import CameraModel

FloatArray = NDArray[np.float64]


def render_board_view(
    cam: CameraModel,
    board: tuple[int, int],
    square_mm: float,
    board_r_m: FloatArray,
    board_t_m: FloatArray,
    rng: np.random.Generator,
    noise_dn: float = 1.5,
) -> NDArray[np.uint8]:
    """Grey image of a chessboard with ``board`` inner corners (cols, rows).

    The board frame maps to M by ``x_M = board_r_m @ x_board + board_t_m`` (mm); its
    first inner corner is the board origin, squares run along +x (cols) and +y (rows),
    with one square of white margin around the pattern.
    """
    import cv2

    w, h = cam.size
    ss = 3
    xs, ys = np.meshgrid((np.arange(w * ss) + 0.5) / ss - 0.5, (np.arange(h * ss) + 0.5) / ss - 0.5)
    pts = np.stack([xs.ravel(), ys.ravel()], axis=1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(
        pts,
        cam.k,
        cam.dist,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9),
    ).reshape(-1, 2)
    rays_c = np.concatenate([und, np.ones((und.shape[0], 1))], axis=1)
    rays_m = rays_c @ cam.r
    o = cam.centre_m
    # Into board coordinates.
    o_b = board_r_m.T @ (o - board_t_m)
    d_b = rays_m @ board_r_m
    t = -o_b[2] / np.where(np.abs(d_b[:, 2]) < 1e-9, 1e-9, d_b[:, 2])
    p = o_b[None, :2] + d_b[:, :2] * t[:, None]
    cols, rows = board
    u = p[:, 0] / square_mm + 1.0
    v = p[:, 1] / square_mm + 1.0
    inside = (u >= 0) & (u < cols + 1) & (v >= 0) & (v < rows + 1) & (t > 0)
    margin = (u >= -1) & (u < cols + 2) & (v >= -1) & (v < rows + 2) & (t > 0)
    parity = (np.floor(u).astype(np.int64) + np.floor(v).astype(np.int64)) % 2 == 0
    val = np.full(u.shape, 60.0)
    val[margin] = 220.0
    val[inside & parity] = 25.0
    img = val.reshape(h * ss, w * ss)
    img = img.reshape(h, ss, w, ss).mean(axis=(1, 3)).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    img += rng.normal(0.0, noise_dn, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
