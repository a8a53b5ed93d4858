"""The camera model and the calibration file: the contract of the camera devices.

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

:class:`CameraModel` (one camera), :class:`Calibration` (all cameras and the stereo
modules): ``Calibration.load(path)``, ``Calibration.save(path)``; loading raises
:class:`CalibrationError` naming the file and the missing or bad node. The camera
side (a real rig or sim_hw's) and the vision both read this file; how a calibration
is computed from chessboards is the vision's (:mod:`controller.vision.calibration`).
"""

from __future__ import annotations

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
