"""The last inspected object's LED images with its detections drawn on them, for the
web HMI (``{"cmd": "last_inspection"}`` on the control socket).

The vision service keeps the last object it inspected: the LED image of each camera,
the bundle's meta (the belt travel at the LED exposure) and the inspection. Nothing
is drawn until a page asks for it: :meth:`LastInspection.reply` draws it once per
object, in the thread that asks (the control socket's, in the operations process;
never the scan's), and keeps the reply for the next page.

What is drawn, with the calibration's cameras (``CameraModel.project``): a point
``p`` of the object's belt frame B was at ``p + travel * X`` in the machine frame M
at the LED exposure, so

* the object's outline is the convex hull of its surface points (the inspection's
  ``surface_mm``) in each image, white;
* each defect the cell was given (the goals: classes the recipe treats) is the ring
  of its equivalent disc (``radius_mm`` about ``surface_mm``, across its normal), in
  its class's colour, with ``#id class`` beside it; only in the cameras that face it
  (its normal towards the camera).

Each image is cut to a 4:3 window about the object, scaled to :data:`IMAGE_WIDTH_PX`
wide and sent as JPEG (base64).
"""

from __future__ import annotations

import base64
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

import cv2
import numpy as np
from numpy.typing import NDArray

from controller.goals import DefectGoal, ObjectInspection
from controller.hmi.view import class_colour
from drivers.cameras.bundle import BundleMeta
from drivers.cameras.model import Calibration, CameraModel

IMAGE_WIDTH_PX: Final = 376
"""Width of each image sent (4:3, cut about the object)."""
JPEG_QUALITY: Final = 80
RING_POINTS: Final = 32
OUTLINE_POINTS: Final = 3000
"""Surface points used for the outline at most (a sample of the inspection's)."""
CROP_ROOM: Final = 1.5
"""The window cut about the object: this many times its size, plus the margin."""
CROP_MARGIN_PX: Final = 20
MIN_CROP_PX: Final = 160
LABEL_SCALE: Final = 0.45


@dataclass(frozen=True)
class Inspected:
    """What the vision service keeps of the last object it inspected."""

    meta: BundleMeta
    led: tuple[Any, ...]
    """The LED image (BGR) of each camera, camera 0 first."""
    inspection: ObjectInspection
    wall_s: float
    """When its result came (Unix s)."""


def _hex_bgr(colour: str) -> tuple[int, int, int]:
    c = colour.lstrip("#")
    r, g, b = int(c[0:2], 16), int(c[2:4], 16), int(c[4:6], 16)
    return (b, g, r)


def _ring_b(goal: DefectGoal) -> NDArray[np.float64]:
    """The defect's equivalent disc's rim in B (RING_POINTS x 3, mm)."""
    c = np.asarray(goal.surface_mm, dtype=np.float64)
    n = np.asarray(goal.normal, dtype=np.float64)
    norm = float(np.linalg.norm(n))
    n = n / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    r = max(float(goal.radius_mm), 1.0)
    th = np.linspace(0.0, 2.0 * math.pi, RING_POINTS, endpoint=False)
    return np.asarray(c + r * (np.cos(th)[:, None] * u + np.sin(th)[:, None] * v), dtype=np.float64)


def _faces(goal: DefectGoal, shift: NDArray[np.float64], cam: CameraModel) -> bool:
    c = np.asarray(goal.surface_mm, dtype=np.float64) + shift
    n = np.asarray(goal.normal, dtype=np.float64)
    return float(np.dot(n, cam.centre_m - c)) > 0.0


def _crop(uv: NDArray[np.float64], size: tuple[int, int]) -> tuple[int, int, int, int]:
    """A 4:3 window about the object's projected points (x0, y0, width, height px),
    room around it, inside the image."""
    w, h = size
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    span = (
        max(float(hi[0] - lo[0]), float(hi[1] - lo[1]) * 4.0 / 3.0) * CROP_ROOM + 2 * CROP_MARGIN_PX
    )
    cw = int(min(max(span, MIN_CROP_PX), w, h * 4.0 / 3.0))
    ch = round(cw * 3.0 / 4.0)
    cx, cy = (lo + hi) / 2.0
    x0 = int(min(max(cx - cw / 2.0, 0), w - cw))
    y0 = int(min(max(cy - ch / 2.0, 0), h - ch))
    return x0, y0, cw, ch


def draw_camera(
    image: Any,
    cam: CameraModel,
    inspection: ObjectInspection,
    travel_mm: float,
    width_px: int = IMAGE_WIDTH_PX,
) -> tuple[Any, list[int]]:
    """One camera's LED image cut to the object (4:3, ``width_px`` wide), with the
    object's outline and the defects it faces drawn; and the ids of those defects."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    h, w = img.shape[:2]
    shift = np.array([travel_mm, 0.0, 0.0])
    hull_uv: NDArray[np.float64] | None = None
    pts = inspection.surface_mm
    if pts is not None and len(pts) >= 3:
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        if len(p) > OUTLINE_POINTS:
            p = p[:: math.ceil(len(p) / OUTLINE_POINTS)]
        uv = cam.project(p + shift)
        uv = uv[np.all(np.isfinite(uv), axis=1)]
        if len(uv) >= 3:
            hull_uv = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    if hull_uv is not None:
        x0, y0, cw, ch = _crop(hull_uv, (w, h))
    else:
        x0, y0, cw, ch = 0, 0, w, h
    k = width_px / cw
    crop = img[y0 : y0 + ch, x0 : x0 + cw]
    interp = cv2.INTER_AREA if k < 1.0 else cv2.INTER_CUBIC
    out = cv2.resize(crop, (width_px, max(1, round(ch * k))), interpolation=interp)
    out = np.ascontiguousarray(out, dtype=np.uint8)
    origin = np.array([x0, y0], dtype=np.float64)

    def px(uv: NDArray[np.float64]) -> NDArray[np.int32]:
        return np.round((uv - origin) * k).astype(np.int32)

    if hull_uv is not None:
        cv2.polylines(out, [px(hull_uv)], True, (255, 255, 255), 1, cv2.LINE_AA)
    drawn: list[int] = []
    font = cv2.FONT_HERSHEY_SIMPLEX
    for goal in inspection.goals:
        if not _faces(goal, shift, cam):
            continue
        uv = cam.project(_ring_b(goal) + shift)
        if not np.all(np.isfinite(uv)):
            continue
        ring = px(uv)
        rx0, ry0 = ring.min(axis=0)
        rx1, ry1 = ring.max(axis=0)
        if rx1 < 0 or ry1 < 0 or rx0 >= out.shape[1] or ry0 >= out.shape[0]:
            continue
        colour = _hex_bgr(class_colour(goal.defect_class))
        cv2.polylines(out, [ring], True, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.polylines(out, [ring], True, colour, 2, cv2.LINE_AA)
        label = f"#{goal.defect_id} {goal.defect_class}"
        (tw, th), base = cv2.getTextSize(label, font, LABEL_SCALE, 1)
        tx = int(min(max(rx1 + 4, 2), out.shape[1] - tw - 3))
        ty = int(min(max(ry0 + th, th + 3), out.shape[0] - base - 2))
        cv2.rectangle(out, (tx - 2, ty - th - 3), (tx + tw + 2, ty + base + 1), colour, -1)
        cv2.putText(out, label, (tx, ty), font, LABEL_SCALE, (255, 255, 255), 1, cv2.LINE_AA)
        drawn.append(goal.defect_id)
    return out, drawn


def render(item: Inspected, calibration: Calibration) -> dict[str, Any]:
    """The control socket's reply for ``item``: each camera's image (JPEG, base64)
    with what was drawn on it, and the object's defects."""
    insp = item.inspection
    travel = item.meta.led_travel_mm
    cameras = []
    for i, (img, cam) in enumerate(zip(item.led, calibration.cameras, strict=False)):
        out, drawn = draw_camera(img, cam, insp, travel)
        ok, jpg = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            continue
        cameras.append(
            {
                "camera": i,
                "name": cam.name,
                "width": int(out.shape[1]),
                "height": int(out.shape[0]),
                "drawn": drawn,
                "jpeg_b64": base64.b64encode(jpg.tobytes()).decode("ascii"),
            }
        )
    return {
        "ok": True,
        "object_id": insp.object_id,
        "recipe": item.meta.recipe,
        "inspected_at_s": item.wall_s,
        "latency_ms": round(insp.latency_ms, 1),
        "defects": [
            {
                "id": g.defect_id,
                "class": g.defect_class,
                "treatment": str(g.treatment),
                "radius_mm": round(g.radius_mm, 1),
                "score": round(g.score, 2),
                "colour": class_colour(g.defect_class),
            }
            for g in insp.goals
        ],
        "cameras": cameras,
    }


class LastInspection:
    """The last inspected object (set from the vision thread) and its drawn reply
    (made on the first request, kept for the next)."""

    def __init__(self, calibration_file: str) -> None:
        self.calibration_file = calibration_file
        self._calibration: Calibration | None = None
        self._item: Inspected | None = None
        self._reply: dict[str, Any] | None = None
        self._drawn: Inspected | None = None
        self._lock = threading.Lock()
        self.renders = 0

    def set(self, meta: BundleMeta, led: Sequence[Any], inspection: ObjectInspection) -> None:
        self._item = Inspected(meta, tuple(led), inspection, time.time())

    @property
    def object_id(self) -> int | None:
        item = self._item
        return None if item is None else item.inspection.object_id

    def summary(self) -> dict[str, Any] | None:
        """For the status the page reads: which object, when, how many defects."""
        item = self._item
        if item is None:
            return None
        return {
            "object_id": item.inspection.object_id,
            "at_s": round(item.wall_s, 3),
            "defects": len(item.inspection.goals),
        }

    def reply(self) -> dict[str, Any]:
        item = self._item
        if item is None:
            return {"ok": False, "error": "no object inspected yet"}
        with self._lock:
            if self._reply is not None and self._drawn is item:
                return self._reply
            if self._calibration is None:
                self._calibration = Calibration.load(self.calibration_file)
            self._reply = render(item, self._calibration)
            self._drawn = item
            self.renders += 1
            return self._reply
