"""The last inspected object's images for the web HMI: detections drawn where the
calibration puts them, only in the cameras that face them; drawn once per object;
the vision service keeps the last object inspected in time, not a late one."""

from __future__ import annotations

import base64
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from controller.configuration.cell import load_cell
from controller.goals import DefectGoal, InspectionStatus, ObjectInspection, Treatment
from controller.hmi.view import class_colour
from controller.ops.inspection_images import LastInspection, draw_camera
from drivers.cameras.bundle import BundleMeta
from drivers.cameras.model import Calibration
from tests.unit.test_vision_service import MS, rig, submit  # noqa: F401 (fixture)

ROOT = Path(__file__).resolve().parents[2]
W, H = 752, 582
TRAVEL_MM = 90.0
"""Belt travel at the LED exposure: B (-40, 0, z) is then at M (50, 0, z), under the
cameras."""


def _calibration() -> Calibration:
    cell = load_cell(ROOT / "config/cell.yaml")
    return Calibration.load(cell.resolve(cell.cameras.calibration_file))


def _goal(defect_id: int, cls: str, surface: tuple[float, float, float], normal: Any) -> DefectGoal:
    return DefectGoal(
        defect_id=defect_id,
        defect_class=cls,
        treatment=Treatment.MILL,
        surface_mm=surface,
        normal=normal,
        goal_mm=surface,
        approach_dir=(0.0, 0.0, -1.0),
        radius_mm=4.0,
        area_mm2=50.0,
        score=0.9,
    )


def _inspection(*goals: DefectGoal) -> ObjectInspection:
    # a box of surface points 80 x 50 x 40 mm behind the leading edge
    g = np.mgrid[-80:1:10, -25:26:10, 0:41:10].reshape(3, -1).T.astype(np.float64)
    return ObjectInspection(7, InspectionStatus.OK, goals=goals, surface_mm=g)


def _meta(object_id: int = 7) -> BundleMeta:
    cpm = 100.0
    return BundleMeta(
        object_id=object_id,
        recipe="potato",
        counts_per_mm=cpm,
        s0_counts=0,
        pattern_counts=int((TRAVEL_MM - 10) * cpm),
        led_counts=int(TRAVEL_MM * cpm),
        pattern_t_s=1.0,
        led_t_s=1.02,
        velocity_mm_s=500.0,
        camera_count=4,
    )


def test_a_defect_is_drawn_in_its_class_colour_where_the_camera_sees_it() -> None:
    cal = _calibration()
    up = _goal(0, "greening", (-40.0, -15.0, 40.0), (0.0, -0.95, 0.31))  # faces -Y: module 0
    grey = np.full((H, W, 3), 90, np.uint8)
    colour = class_colour("greening").lstrip("#")
    bgr = np.array([int(colour[4:6], 16), int(colour[2:4], 16), int(colour[0:2], 16)])
    # without surface points the whole image is shown (halved)
    goals_only = ObjectInspection(7, InspectionStatus.OK, goals=(up,))
    for cam in cal.cameras:
        out, drawn = draw_camera(grey, cam, goals_only, TRAVEL_MM)
        assert out.shape == (291, 376, 3)
        faces = cam.module == 0  # module 0 looks from -Y, module 1 from +Y
        assert drawn == ([0] if faces else []), cam.name
        u, v = cam.project(np.array([[-40.0 + TRAVEL_MM, -15.0, 40.0]]))[0] * 0.5
        ring = out[int(v) - 8 : int(v) + 9, int(u) - 8 : int(u) + 9].astype(int)
        near = np.abs(ring - bgr).sum(axis=2) < 60
        assert near.any() == faces, cam.name
        # with them, a 4:3 window about the object, its outline (white) in every view
        out, drawn = draw_camera(grey, cam, _inspection(up), TRAVEL_MM)
        assert out.shape == (282, 376, 3) and drawn == ([0] if faces else [])
        assert (out.min(axis=2) > 200).sum() > 100, cam.name
        assert (np.abs(out.astype(int) - bgr).sum(axis=2) < 60).any() == faces


def test_the_reply_is_drawn_once_per_object() -> None:
    last = LastInspection(str(ROOT / "config/calibration/sim_rig.yaml"))
    assert not last.reply()["ok"] and last.summary() is None
    led = tuple(np.full((H, W, 3), 60 + 20 * i, np.uint8) for i in range(4))
    goal = _goal(0, "dark_spot", (-40.0, 15.0, 40.0), (0.0, 0.95, 0.31))
    last.set(_meta(), led, _inspection(goal))
    r = last.reply()
    assert r["ok"] and r["object_id"] == 7 and len(r["cameras"]) == 4
    assert [c["drawn"] for c in r["cameras"]] == [[], [], [0], [0]]
    assert r["defects"][0]["class"] == "dark_spot"
    jpg = base64.b64decode(r["cameras"][2]["jpeg_b64"])
    img = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (282, 376, 3)
    assert last.reply() is r and last.renders == 1
    assert last.summary() == {"object_id": 7, "at_s": round(r["inspected_at_s"], 3), "defects": 1}
    last.set(_meta(8), led, ObjectInspection(8, InspectionStatus.OK))
    assert last.reply()["object_id"] == 8 and last.renders == 2


def test_the_service_keeps_the_last_object_inspected_in_time(rig: Any) -> None:  # noqa: F811
    svc, sources, workers, clock, _cell, _recipe = rig
    for oid, late in ((1, False), (2, True)):
        submit(svc, clock, oid, deadline_ms=300)
        for s in sources:
            for v in (10, 20 + oid, 30):
                s.frame(v)
        svc.step()
        if late:
            clock.ns += 400 * MS
        workers[0].results.append(ObjectInspection(oid, InspectionStatus.OK))
        svc.step()
        svc.poll()
    assert svc.last.object_id == 1  # object 2's result came after its deadline
    item = svc.last._item
    assert item is not None and int(item.led[0][0, 0, 0]) == 21
