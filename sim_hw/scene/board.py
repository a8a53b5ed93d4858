"""Chessboard views for calibration: a planar board at a pose in M, seen by a camera.

The board is rendered by inverse mapping: each pixel's ray is intersected with the
board plane and the square parity looked up (4x4 supersampled), then blurred and
noised like the other images.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from drivers.cameras.model import CameraModel

FloatArray = NDArray[np.float64]


_RAYS: dict[tuple[str, int, bytes], FloatArray] = {}


def _supersampled_rays(cam: CameraModel, ss: int) -> FloatArray:
    """Unit M rays (N, 3) at ``ss x ss`` sub-pixel positions of every pixel (cached)."""
    import cv2

    key = (cam.name, ss, cam.k.tobytes() + cam.dist.tobytes() + cam.r.tobytes())
    if key not in _RAYS:
        w, h = cam.size
        xs, ys = np.meshgrid(
            (np.arange(w * ss) + 0.5) / ss - 0.5, (np.arange(h * ss) + 0.5) / ss - 0.5
        )
        pts = np.stack([xs.ravel(), ys.ravel()], axis=1).reshape(-1, 1, 2)
        und = cv2.undistortPoints(
            pts,
            cam.k,
            cam.dist,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9),
        ).reshape(-1, 2)
        rays_c = np.concatenate([und, np.ones((und.shape[0], 1))], axis=1)
        if len(_RAYS) >= 4:
            _RAYS.pop(next(iter(_RAYS)))
        _RAYS[key] = (rays_c @ cam.r).astype(np.float32)
    return _RAYS[key]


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
    ss = 2
    rays_m = _supersampled_rays(cam, ss)
    o = cam.centre_m
    # Into board coordinates (column-wise float32 for speed).
    o_b = board_r_m.T @ (o - board_t_m)
    rb = board_r_m.astype(np.float32)
    rx, ry, rz = rays_m[:, 0], rays_m[:, 1], rays_m[:, 2]
    dbx = rx * rb[0, 0] + ry * rb[1, 0] + rz * rb[2, 0]
    dby = rx * rb[0, 1] + ry * rb[1, 1] + rz * rb[2, 1]
    dbz = rx * rb[0, 2] + ry * rb[1, 2] + rz * rb[2, 2]
    dbz = np.where(np.abs(dbz) < 1e-9, np.float32(1e-9), dbz)
    t = np.float32(-o_b[2]) / dbz
    cols, rows = board
    u = (np.float32(o_b[0]) + dbx * t) / np.float32(square_mm) + 1.0
    v = (np.float32(o_b[1]) + dby * t) / np.float32(square_mm) + 1.0
    front = t > 0
    inside = (u >= 0) & (u < cols + 1) & (v >= 0) & (v < rows + 1) & front
    margin = (u >= -1) & (u < cols + 2) & (v >= -1) & (v < rows + 2) & front
    parity = (np.floor(u).astype(np.int32) + np.floor(v).astype(np.int32)) % 2 == 0
    val = np.full(u.shape, 60.0, np.float32)
    val[margin] = 220.0
    val[inside & parity] = 25.0
    img = val.reshape(h * ss, w * ss)
    img = img.reshape(h, ss, w, ss).mean(axis=(1, 3)).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    img += rng.normal(0.0, noise_dn, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _rot_xyz(ax: float, ay: float, az: float) -> FloatArray:
    import math

    cx, sx = math.cos(ax), math.sin(ax)
    cy, sy = math.cos(ay), math.sin(ay)
    cz, sz = math.cos(az), math.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return np.asarray(rz @ ry @ rx, dtype=np.float64)


def write_calibration_set(
    cameras: tuple[CameraModel, ...],
    modules: tuple[tuple[int, int], ...],
    folder: str,
    rng: np.random.Generator,
    board: tuple[int, int] = (9, 6),
    square_mm: float = 25.0,
    pairs: int = 12,
    belt_origin_m: tuple[float, float, float] = (-50.0, -62.5, 0.0),
) -> list[FloatArray]:
    """Write synthetic calibration images; returns the board poses used (x_M = R p + t).

    Layout: ``folder/module{m}/left{NN}.png`` and ``right{NN}.png`` (a board held at
    varied poses ~400-600 mm in front of the module's left camera) and
    ``folder/belt/cam{i}_belt.png`` (the board lying flat on the belt, its first inner
    corner at ``belt_origin_m``, its x axis along M's X).
    """
    from pathlib import Path

    import cv2

    root = Path(folder)
    cols, rows = board
    size_mm = np.array([(cols - 1) * square_mm, (rows - 1) * square_mm])
    poses: list[FloatArray] = []
    for m, (li, ri) in enumerate(modules):
        d = root / f"module{m}"
        d.mkdir(parents=True, exist_ok=True)
        left = cameras[li]
        r_cm = left.r.T  # camera -> M
        c = left.centre_m
        for k in range(pairs):
            dist = rng.uniform(420.0, 580.0)
            off = rng.uniform(-60.0, 60.0, 2)
            # Board frame in the camera: facing the camera, tilted.
            r_bc = _rot_xyz(
                np.pi + rng.uniform(-0.45, 0.45), rng.uniform(-0.45, 0.45), rng.uniform(-0.3, 0.3)
            )
            centre_c = np.array([off[0], off[1], dist])
            t_bc = centre_c - r_bc @ np.array([size_mm[0] / 2, size_mm[1] / 2, 0.0])
            r_bm = r_cm @ r_bc
            t_bm = r_cm @ t_bc + c
            poses.append(np.concatenate([r_bm.ravel(), t_bm]))
            for role, ci in (("left", li), ("right", ri)):
                img = render_board_view(cameras[ci], board, square_mm, r_bm, t_bm, rng)
                cv2.imwrite(str(d / f"{role}{k + 1:02d}.png"), img)
    belt = root / "belt"
    belt.mkdir(parents=True, exist_ok=True)
    for i, cam in enumerate(cameras):
        img = render_board_view(cam, board, square_mm, np.eye(3), np.asarray(belt_origin_m), rng)
        cv2.imwrite(str(belt / f"cam{i}_belt.png"), img)
    return poses
