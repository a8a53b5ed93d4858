"""Camera models, the calibration file, and chessboard calibration.

Frames: the machine frame M (X downstream along the belt, Y across, Z up, origin on
the belt under the light barrier, mm). A camera's pose is the rigid transform machine
-> camera: ``x_cam = R @ x_M + t`` (``t`` in mm). Camera frame: OpenCV convention
(x right, y down, z along the optical axis), pixel centres at integer coordinates.

The calibration file (ARCHITECTURE.md) is one OpenCV FileStorage YAML::

    camera_count: 4
    module_count: 2
    cam0: {name, module, role, image_width, image_height, camera_matrix,
           dist_coeffs, rotation (3x3, M -> camera), translation (3x1, mm)}
    ...
    module0: {left: 0, right: 1, rms_px, baseline_mm}

Public API:

* :class:`CameraModel` (one camera), :class:`Calibration` (all cameras and the stereo
  modules): ``Calibration.load(path)``, ``Calibration.save(path)``; loading raises
  :class:`CalibrationError` naming the file and the missing or bad node.
* :func:`find_board_corners`, :func:`calibrate_stereo_pairs` (one module from
  chessboard image pairs), :func:`board_pose_in_machine` (a camera's pose from a
  board lying on the belt at a known place).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class CalibrationError(Exception):
    """A calibration file or calibration input is missing, unreadable or inconsistent."""


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera with lens distortion and its pose in M.

    Attributes:
        name: camera name (``m0_left`` ...).
        module: index of the stereo module it belongs to.
        role: ``left`` or ``right`` within its module (right is at +x of left).
        size: image (width, height) in px.
        k: 3x3 camera matrix (px).
        dist: distortion coefficients (OpenCV order k1, k2, p1, p2, k3).
        r: 3x3 rotation machine -> camera.
        t: translation machine -> camera (mm), ``x_cam = r @ x_M + t``.
    """

    name: str
    module: int
    role: str
    size: tuple[int, int]
    k: FloatArray
    dist: FloatArray
    r: FloatArray
    t: FloatArray

    @property
    def centre_m(self) -> FloatArray:
        """Optical centre in M (mm)."""
        return np.asarray(-self.r.T @ self.t, dtype=np.float64)

    def project(self, points_m: FloatArray) -> FloatArray:
        """Pixel coordinates (N, 2) of M points (N, 3, mm), with distortion."""
        p = np.ascontiguousarray(np.asarray(points_m, dtype=np.float64).reshape(-1, 1, 3))
        rvec, _ = cv2.Rodrigues(self.r)
        uv, _ = cv2.projectPoints(p, rvec, self.t.reshape(3, 1), self.k, self.dist)
        return np.asarray(uv.reshape(-1, 2), dtype=np.float64)

    def project_fast(self, points_m: FloatArray) -> FloatArray:
        """Same as :meth:`project` (k1, k2, p1, p2, k3 model), vectorised in numpy."""
        q = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        u, v = self.project_xyz(q[:, 0], q[:, 1], q[:, 2])
        return np.stack([u, v], axis=1)

    def project_xyz(
        self, qx: FloatArray, qy: FloatArray, qz: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Pixel coordinates (u, v) of M points given by their coordinate arrays (any
        shape, float64); the arithmetic of :meth:`project_fast`."""
        r, t = self.r, self.t
        cx = r[0, 0] * qx + r[0, 1] * qy + r[0, 2] * qz + t[0]
        cy = r[1, 0] * qx + r[1, 1] * qy + r[1, 2] * qz + t[1]
        cz = r[2, 0] * qx + r[2, 1] * qy + r[2, 2] * qz + t[2]
        z = np.where(np.abs(cz) < 1e-9, 1e-9, cz)
        x = cx / z
        y = cy / z
        d = np.zeros(5)
        d[: min(5, self.dist.size)] = self.dist.ravel()[:5]
        k1, k2, p1, p2, k3 = d
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        k = self.k
        u = k[0, 0] * xd + k[0, 1] * yd + k[0, 2]
        v = k[1, 1] * yd + k[1, 2]
        return u, v

    def pixel_rays_m(self) -> FloatArray:
        """Unit ray directions in M of every pixel centre, shape (H, W, 3)."""
        w, h = self.size
        xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pts = np.stack([xs.ravel(), ys.ravel()], axis=1).reshape(-1, 1, 2)
        und = cv2.undistortPoints(
            pts,
            self.k,
            self.dist,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9),
        ).reshape(-1, 2)
        rays_c = np.concatenate([und, np.ones((und.shape[0], 1))], axis=1)
        rays_m = rays_c @ self.r  # (R^T @ v)^T = v^T @ R
        rays_m /= np.linalg.norm(rays_m, axis=1)[:, None]
        return np.asarray(rays_m.reshape(h, w, 3), dtype=np.float64)


@dataclass(frozen=True)
class StereoModule:
    """A stereo module: indices of its left and right camera in the calibration."""

    left: int
    right: int
    rms_px: float = 0.0


@dataclass(frozen=True)
class Calibration:
    """All cameras of the cell and their stereo modules."""

    cameras: tuple[CameraModel, ...]
    modules: tuple[StereoModule, ...]
    source: str = field(default="", compare=False)

    def stereo_extrinsics(self, module: int) -> tuple[FloatArray, FloatArray]:
        """(R, T) from the module's left camera frame to its right camera frame (mm)."""
        m = self.modules[module]
        lc, rc = self.cameras[m.left], self.cameras[m.right]
        r = rc.r @ lc.r.T
        t = rc.t - r @ lc.t
        return r, t

    # --- file I/O -----------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """Write the calibration as OpenCV FileStorage YAML."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
        try:
            fs.write("camera_count", len(self.cameras))
            fs.write("module_count", len(self.modules))
            for i, cam in enumerate(self.cameras):
                fs.startWriteStruct(f"cam{i}", cv2.FILE_NODE_MAP)
                fs.write("name", cam.name)
                fs.write("module", cam.module)
                fs.write("role", cam.role)
                fs.write("image_width", int(cam.size[0]))
                fs.write("image_height", int(cam.size[1]))
                fs.write("camera_matrix", np.asarray(cam.k, dtype=np.float64))
                fs.write("dist_coeffs", np.asarray(cam.dist, dtype=np.float64).reshape(1, -1))
                fs.write("rotation", np.asarray(cam.r, dtype=np.float64))
                fs.write("translation", np.asarray(cam.t, dtype=np.float64).reshape(3, 1))
                fs.endWriteStruct()
            for j, mod in enumerate(self.modules):
                fs.startWriteStruct(f"module{j}", cv2.FILE_NODE_MAP)
                fs.write("left", mod.left)
                fs.write("right", mod.right)
                fs.write("rms_px", float(mod.rms_px))
                _, t = self.stereo_extrinsics(j)
                fs.write("baseline_mm", float(np.linalg.norm(t)))
                fs.endWriteStruct()
        finally:
            fs.release()

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read a calibration file.

        Raises:
            CalibrationError: the file is missing or unreadable, or a node is missing
                or has the wrong shape (the message names the file and the node).
        """
        p = Path(path)
        if not p.is_file():
            raise CalibrationError(f"{p}: calibration file not found")
        try:
            fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
        except cv2.error as exc:
            raise CalibrationError(f"{p}: not an OpenCV FileStorage file ({exc})") from exc
        if not fs.isOpened():
            raise CalibrationError(f"{p}: cannot open as OpenCV FileStorage")
        try:
            n_cam = _read_int(fs.getNode("camera_count"), p, "camera_count")
            cams = []
            for i in range(n_cam):
                node = fs.getNode(f"cam{i}")
                if node.empty():
                    raise CalibrationError(f"{p}: node cam{i} missing")
                cams.append(_read_camera(node, p, f"cam{i}"))
            n_mod_node = fs.getNode("module_count")
            mods = []
            n_mod = 0 if n_mod_node.empty() else _read_int(n_mod_node, p, "module_count")
            for j in range(n_mod):
                node = fs.getNode(f"module{j}")
                if node.empty():
                    raise CalibrationError(f"{p}: node module{j} missing")
                left = _read_int(node.getNode("left"), p, f"module{j}.left")
                right = _read_int(node.getNode("right"), p, f"module{j}.right")
                if not (0 <= left < n_cam and 0 <= right < n_cam):
                    raise CalibrationError(f"{p}: module{j} refers to a camera that is absent")
                rms_node = node.getNode("rms_px")
                rms = 0.0 if rms_node.empty() else float(rms_node.real())
                mods.append(StereoModule(left, right, rms))
        finally:
            fs.release()
        return cls(tuple(cams), tuple(mods), source=str(p))


def _read_int(node: cv2.FileNode, path: Path, name: str) -> int:
    if node.empty():
        raise CalibrationError(f"{path}: node {name} missing")
    return int(node.real())


def _read_mat(node: cv2.FileNode, path: Path, name: str, shape: tuple[int, ...]) -> FloatArray:
    if node.empty():
        raise CalibrationError(f"{path}: node {name} missing")
    m = node.mat()
    if m is None:
        raise CalibrationError(f"{path}: node {name} is not a matrix")
    arr = np.asarray(m, dtype=np.float64)
    if arr.size != int(np.prod(shape)):
        raise CalibrationError(f"{path}: node {name} has shape {arr.shape}, expected {shape}")
    return arr.reshape(shape)


def _read_camera(node: cv2.FileNode, path: Path, name: str) -> CameraModel:
    k = _read_mat(node.getNode("camera_matrix"), path, f"{name}.camera_matrix", (3, 3))
    dnode = node.getNode("dist_coeffs")
    if dnode.empty() or dnode.mat() is None:
        raise CalibrationError(f"{path}: node {name}.dist_coeffs missing")
    dist = np.asarray(dnode.mat(), dtype=np.float64).ravel()
    r = _read_mat(node.getNode("rotation"), path, f"{name}.rotation", (3, 3))
    t = _read_mat(node.getNode("translation"), path, f"{name}.translation", (3,))
    if abs(np.linalg.det(r) - 1.0) > 1e-3:
        raise CalibrationError(f"{path}: {name}.rotation is not a rotation matrix")
    w = _read_int(node.getNode("image_width"), path, f"{name}.image_width")
    h = _read_int(node.getNode("image_height"), path, f"{name}.image_height")
    nm = node.getNode("name")
    mod = node.getNode("module")
    role = node.getNode("role")
    return CameraModel(
        name=nm.string() if not nm.empty() else name,
        module=int(mod.real()) if not mod.empty() else 0,
        role=role.string() if not role.empty() else "left",
        size=(w, h),
        k=k,
        dist=dist,
        r=r,
        t=t,
    )


# --- chessboard calibration ------------------------------------------------------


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
