"""The simulated camera rig: four cameras in two stereo modules, two laser-grid
projectors and the LED lights.

Frames: machine frame M (X downstream, Y across, Z up, origin on the belt under the
light barrier, mm). Camera poses are machine -> camera (OpenCV convention).

Default geometry (the paper's cameras): 752 x 582 px, f = 8.5 mm on a 1/2" sensor
(8.6 um pixels, 988 px). Module 0 sits on the -Y side of the belt, module 1 on the +Y
side, each looking down obliquely (40 degrees from vertical) at the target point
(x_cam, 0, 25) from 500 mm. Within a module the left and right cameras are 52 mm
apart along X and both aim at the target: 6 degrees of parallax. Each module carries a
51 x 51 laser-dot projector between its cameras (dot pitch ~15 px in the images) and
an LED at the same place; a third LED lights from upstream at 40 degrees elevation
(raking light, so that relief shows in the LED images).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from drivers.cameras.model import Calibration, CameraModel, StereoModule

FloatArray = NDArray[np.float64]

SENSOR_SIZE = (752, 582)
FOCAL_PX = 8.5 / 0.0086  # 988.4 px
WORKING_DISTANCE_MM = 500.0
BASELINE_MM = 52.0
TILT_DEG = 40.0
TARGET_Z_MM = 25.0
DOT_PITCH_PX = 15.0
DOT_COUNT = 51


def look_at(centre: FloatArray, target: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(R, t) machine -> camera for a camera at ``centre`` aiming at ``target``.

    The image x axis follows M's +X as closely as possible.
    """
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z])
    return r, -r @ centre


@dataclass(frozen=True)
class Projector:
    """A laser-dot grid projector: a pinhole with dots at tangent-plane angles.

    Dot (i, j), ``|i|, |j| <= half``, is the ray ``(i * pitch, j * pitch, 1)`` in the
    projector frame; each dot has a Gaussian profile of ``sigma`` (same units).
    """

    r: FloatArray
    t: FloatArray
    pitch: float
    half: int = DOT_COUNT // 2
    sigma: float = 0.0

    @property
    def centre_m(self) -> FloatArray:
        return np.asarray(-self.r.T @ self.t, dtype=np.float64)


@dataclass(frozen=True)
class Light:
    """A point LED at ``position_m`` (mm) with a relative intensity; ``raking``: the
    raking LED bar (its own output: on in the LED exposure, off in the relief one)."""

    position_m: FloatArray
    weight: float
    raking: bool = False


@dataclass
class CameraRig:
    """Cameras (as calibrated), projectors and lights of the simulated cell.

    Attributes:
        calibration: the cameras (the renderer's truth, and what the shipped
            ``config/calibration/sim_rig.yaml`` holds).
        projectors: one per module.
        leds: LED lights of the LED exposure (the relief exposure: those not raking).
        led_ambient: ambient fraction in the LED exposure.
        pattern_ambient: ambient room light in the laser exposure (relative).
        laser_power: peak laser dot brightness (relative).
    """

    calibration: Calibration
    projectors: tuple[Projector, ...]
    leds: tuple[Light, ...]
    led_ambient: float = 0.12
    pattern_ambient: float = 0.30
    laser_power: float = 0.75
    _rays: dict[int, FloatArray] = field(default_factory=dict, repr=False)

    @property
    def cameras(self) -> tuple[CameraModel, ...]:
        return self.calibration.cameras

    def rays(self, cam: int) -> FloatArray:
        """Unit pixel rays (H, W, 3) in M of camera ``cam`` (cached)."""
        if cam not in self._rays:
            self._rays[cam] = self.cameras[cam].pixel_rays_m()
        return self._rays[cam]

    @cached_property
    def target_m(self) -> FloatArray:
        """Point (mm, M) the modules aim at: the mean of the optical axes' closest points."""
        pts = []
        for cam in self.cameras:
            c = cam.centre_m
            z = cam.r[2]
            # Closest point of the optical axis to the vertical line through x=mean.
            s = (TARGET_Z_MM - c[2]) / z[2] if abs(z[2]) > 1e-6 else WORKING_DISTANCE_MM
            pts.append(c + s * z)
        return np.asarray(np.mean(pts, axis=0), dtype=np.float64)

    @classmethod
    def default(cls, x_cam_mm: float = 50.0) -> CameraRig:
        """The rig of ``config/calibration/sim_rig.yaml`` (see the module docstring)."""
        target = np.array([x_cam_mm, 0.0, TARGET_Z_MM])
        tilt = math.radians(TILT_DEG)
        cams: list[CameraModel] = []
        modules: list[StereoModule] = []
        # Small, distinct principal-point offsets and distortions per camera.
        offsets = ((2.1, -1.4), (-1.7, 0.9), (1.2, 1.8), (-0.8, -2.2))
        dists = ((-0.060, 0.030), (-0.055, 0.025), (-0.065, 0.035), (-0.058, 0.028))
        for m, side in enumerate((-1.0, 1.0)):
            mc = target + WORKING_DISTANCE_MM * np.array(
                [0.0, side * math.sin(tilt), math.cos(tilt)]
            )
            for role, dx in (("left", -BASELINE_MM / 2), ("right", BASELINE_MM / 2)):
                i = len(cams)
                c = mc + np.array([dx, 0.0, 0.0])
                r, t = look_at(c, target)
                k = np.array(
                    [
                        [FOCAL_PX, 0.0, (SENSOR_SIZE[0] - 1) / 2 + offsets[i][0]],
                        [0.0, FOCAL_PX, (SENSOR_SIZE[1] - 1) / 2 + offsets[i][1]],
                        [0.0, 0.0, 1.0],
                    ]
                )
                dist = np.array([dists[i][0], dists[i][1], 0.0, 0.0, 0.0])
                cams.append(CameraModel(f"m{m}_{role}", m, role, SENSOR_SIZE, k, dist, r, t))
            modules.append(StereoModule(len(cams) - 2, len(cams) - 1, 0.0))
        calib = Calibration(tuple(cams), tuple(modules), source="sim_hw.scene default rig")
        return cls.with_lights(calib)

    @classmethod
    def from_calibration(cls, path: str | Path) -> CameraRig:
        """A rig whose cameras come from a calibration file; projectors and lights are
        placed from the module geometry (between each module's cameras)."""
        return cls.with_lights(Calibration.load(path))

    @classmethod
    def with_lights(cls, calib: Calibration) -> CameraRig:
        """Add a projector and an LED per module and a top LED to ``calib``'s cameras."""
        projectors = []
        leds = []
        tmp = cls(calib, (), ())
        target = tmp.target_m
        for mod in calib.modules:
            a, b = calib.cameras[mod.left], calib.cameras[mod.right]
            centre = 0.5 * (a.centre_m + b.centre_m)
            r, t = look_at(centre, target)
            pitch = DOT_PITCH_PX / FOCAL_PX
            projectors.append(Projector(r, t, pitch, DOT_COUNT // 2, 0.16 * pitch))
            leds.append(Light(centre + np.array([0.0, 0.0, 40.0]), 0.38))
        # A raking LED bar upstream, 40 degrees above the belt: relief (dents, bumps)
        # shows as bright and dark flanks along X.
        leds.append(Light(np.array([target[0] - 480.0, 0.0, 400.0]), 0.45, raking=True))
        return cls(calib, tuple(projectors), tuple(leds))
