"""Chessboard calibration of the stereo modules and of the cameras' poses on the belt.

The camera model and the calibration file are the camera devices' contract and live
in :mod:`drivers.cameras.model`; this module computes calibrations:

* :func:`find_board_corners`, :func:`calibrate_stereo_pairs` (one module from
  chessboard image pairs), :func:`board_pose_in_machine` (a camera's pose from a
  board lying on the belt at a known place).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.cameras.model import CalibrationError

FloatArray = NDArray[np.float64]


def board_object_points(board: tuple[int, int], square_mm: float) -> NDArray[np.float32]:
    """Inner-corner coordinates (N, 3) of a ``cols x rows`` board in its own frame, mm.

    Corner order matches ``cv2.findChessboardCorners``: x along the ``cols`` direction.
    """
    cols, rows = board
    grid = np.zeros((rows * cols, 3), np.float32)
    grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_mm
    return grid


def find_board_corners(
    image: NDArray[np.uint8], board: tuple[int, int]
) -> NDArray[np.float32] | None:
    """Sub-pixel inner corners (N, 1, 2) of a chessboard, or None if not found."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    ok, corners = cv2.findChessboardCorners(
        gray, board, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    )
    if not ok or corners is None:
        return None
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), crit)
    return np.asarray(corners, dtype=np.float32)


@dataclass(frozen=True)
class StereoResult:
    """Result of a stereo calibration (left camera frame -> right camera frame, mm)."""

    size: tuple[int, int]
    k_left: FloatArray
    dist_left: FloatArray
    k_right: FloatArray
    dist_right: FloatArray
    r: FloatArray
    t: FloatArray
    rms_px: float
    rms_left_px: float
    rms_right_px: float
    pairs_used: int
    pairs_rejected: tuple[str, ...]


_NUM = re.compile(r"(\d+)")


def list_pairs(folder: str | Path) -> list[tuple[Path, Path]]:
    """Matching (left, right) image files of a folder: ``left01.jpg`` / ``right01.jpg``.

    Also accepts ``camL_*`` / ``camR_*`` style names: any file whose name starts with
    ``left`` or ``right`` and whose first number matches.

    Raises:
        CalibrationError: the folder is missing or holds no pair.
    """
    d = Path(folder)
    if not d.is_dir():
        raise CalibrationError(f"{d}: pairs folder not found")
    exts = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}
    lefts: dict[str, Path] = {}
    rights: dict[str, Path] = {}
    for f in sorted(d.iterdir()):
        if f.suffix.lower() not in exts:
            continue
        m = _NUM.search(f.stem)
        key = m.group(1).lstrip("0") or "0" if m else f.stem
        low = f.stem.lower()
        if low.startswith("left"):
            lefts[key] = f
        elif low.startswith("right"):
            rights[key] = f
    keys = sorted(set(lefts) & set(rights), key=lambda s: (len(s), s))
    if not keys:
        raise CalibrationError(f"{d}: no left*/right* image pairs")
    return [(lefts[k], rights[k]) for k in keys]


def calibrate_stereo_pairs(
    pairs: Sequence[tuple[NDArray[np.uint8], NDArray[np.uint8]]],
    board: tuple[int, int],
    square_mm: float,
    names: Sequence[str] | None = None,
) -> StereoResult:
    """Stereo calibration of one module from chessboard image pairs.

    Each camera is calibrated on its own first (5-coefficient distortion), then the
    pair jointly (``cv2.stereoCalibrate`` refining intrinsics from that start). Pairs
    where the board is not found in both images are skipped and named.

    Raises:
        CalibrationError: fewer than 3 usable pairs, or the images differ in size.
    """
    obj = board_object_points(board, square_mm)
    objs: list[NDArray[np.float32]] = []
    pts_l: list[NDArray[np.float32]] = []
    pts_r: list[NDArray[np.float32]] = []
    rejected: list[str] = []
    size: tuple[int, int] | None = None
    for i, (left, right) in enumerate(pairs):
        label = names[i] if names is not None else f"pair {i}"
        if left.shape[:2] != right.shape[:2]:
            raise CalibrationError(f"{label}: left and right images differ in size")
        s = (int(left.shape[1]), int(left.shape[0]))
        if size is None:
            size = s
        elif s != size:
            raise CalibrationError(f"{label}: image size {s} differs from {size}")
        cl = find_board_corners(left, board)
        cr = find_board_corners(right, board)
        if cl is None or cr is None:
            rejected.append(label)
            continue
        objs.append(obj)
        pts_l.append(cl)
        pts_r.append(cr)
    if size is None or len(objs) < 3:
        raise CalibrationError(
            f"only {len(objs)} pairs with the {board[0]}x{board[1]} board found in both "
            f"images (need >= 3); rejected: {', '.join(rejected) or 'none'}"
        )
    flags = 0
    rms_l, k_l, d_l, _, _ = cv2.calibrateCamera(objs, pts_l, size, None, None, flags=flags)
    rms_r, k_r, d_r, _, _ = cv2.calibrateCamera(objs, pts_r, size, None, None, flags=flags)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 200, 1e-7)
    rms, k_l, d_l, k_r, d_r, r, t, _, _ = cv2.stereoCalibrate(
        objs,
        pts_l,
        pts_r,
        k_l,
        d_l,
        k_r,
        d_r,
        size,
        criteria=crit,
        flags=cv2.CALIB_USE_INTRINSIC_GUESS,
    )
    return StereoResult(
        size=size,
        k_left=np.asarray(k_l, np.float64),
        dist_left=np.asarray(d_l, np.float64).ravel(),
        k_right=np.asarray(k_r, np.float64),
        dist_right=np.asarray(d_r, np.float64).ravel(),
        r=np.asarray(r, np.float64),
        t=np.asarray(t, np.float64).ravel(),
        rms_px=float(rms),
        rms_left_px=float(rms_l),
        rms_right_px=float(rms_r),
        pairs_used=len(objs),
        pairs_rejected=tuple(rejected),
    )


def board_on_belt_points(
    board: tuple[int, int], square_mm: float, origin_m: Sequence[float], yaw_deg: float = 0.0
) -> FloatArray:
    """M coordinates (N, 3, mm) of the inner corners of a board lying flat on the belt.

    The board's first inner corner is at ``origin_m``; its x axis (the ``cols``
    direction) is turned by ``yaw_deg`` from M's X about Z; the board's y axis lies
    in the belt plane (+90 degrees from its x axis).
    """
    local = board_object_points(board, square_mm).astype(np.float64)
    a = math.radians(yaw_deg)
    rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0, 0, 1]])
    return np.asarray(local @ rz.T + np.asarray(origin_m, dtype=np.float64), dtype=np.float64)


def board_pose_in_machine(
    image: NDArray[np.uint8],
    k: FloatArray,
    dist: FloatArray,
    board: tuple[int, int],
    points_m: FloatArray,
    prior_centre_m: Sequence[float] | None = None,
) -> tuple[FloatArray, FloatArray, float]:
    """Pose (R, t, rms_px) machine -> camera from one view of a board on the belt.

    ``points_m`` are the board's inner corners in M (see :func:`board_on_belt_points`);
    ``prior_centre_m`` a rough camera position (mm, M) that settles which way round
    the corners were found.

    Raises:
        CalibrationError: the board is not found in the image.
    """
    corners = find_board_corners(image, board)
    if corners is None:
        raise CalibrationError(f"{board[0]}x{board[1]} board not found in the belt view")
    obj = np.ascontiguousarray(points_m.reshape(-1, 1, 3))
    if corners.shape[0] != obj.shape[0]:
        raise CalibrationError("corner count differs from the board points")
    # findChessboardCorners orders the corners by its own image-space convention:
    # seen from above, a board on the belt may come out turned by 180 degrees or
    # mirrored against the board's own axes. Try the four orders; keep those that fit
    # (mirrored ones do not), then the one nearest the prior camera position, else the
    # one looking down from +Z.
    cols, rows = board
    grid = corners.reshape(rows, cols, 2)
    fits: list[tuple[float, FloatArray, FloatArray, float]] = []
    for flip_r in (False, True):
        for flip_c in (False, True):
            g = grid[::-1] if flip_r else grid
            g = g[:, ::-1] if flip_c else g
            cand = np.ascontiguousarray(g.reshape(-1, 1, 2))
            ok, rvec, tvec = cv2.solvePnP(obj, cand, k, dist, flags=cv2.SOLVEPNP_ITERATIVE)
            if not ok:
                continue
            proj, _ = cv2.projectPoints(obj, rvec, tvec, k, dist)
            rms = float(np.sqrt(np.mean(np.sum((proj - cand) ** 2, axis=2))))
            r, _ = cv2.Rodrigues(rvec)
            centre = -r.T @ tvec.ravel()
            if prior_centre_m is not None:
                score = float(np.linalg.norm(centre - np.asarray(prior_centre_m, np.float64)))
            else:
                score = -float(centre[2])
            fits.append(
                (rms, np.asarray(r, np.float64), np.asarray(tvec, np.float64).ravel(), score)
            )
    if not fits:
        raise CalibrationError("solvePnP failed on the belt view")
    best_rms = min(f[0] for f in fits)
    good = [f for f in fits if f[0] <= 2.0 * best_rms + 0.5]
    rms, r, t, _ = min(good, key=lambda f: f[3])
    return r, t, rms
