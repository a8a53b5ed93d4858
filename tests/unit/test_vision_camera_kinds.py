"""Colour and monochrome cameras: the cell file's kinds, grey bundles, the object mask
on grey images, a capture of the wrong kind refused, mono and two-exposure bundles
inspected."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from controller.goals import InspectionStatus
from controller.vision.pipeline import (
    VisionPipeline,
    _object_mask,
    default_settings,
)
from drivers.cameras.bundle import BundleError, CaptureBundle, load_bundle, save_bundle
from harness.training import two_exposure
from sim_hw.objects import DefectSpec
from sim_hw.scene import CameraRig, GroundTruth, render_scene
from sim_hw.scene.appearance import Appearance
from tests.scenes import sample_tuber
from tests.unit.test_config_cell import cell_data, make_project, messages


@pytest.fixture(scope="module")
def rig() -> CameraRig:
    return CameraRig.default()


def _pipe(rig: CameraRig, kind: str) -> VisionPipeline:
    st = replace(default_settings("svm"), camera_kinds=(kind, kind))
    return VisionPipeline(rig.calibration, st)


SPOT = (DefectSpec("dark_spot", (0.0, 0.0, 1.0), 5.0),)


@pytest.fixture(scope="module")
def mono_scene(rig: CameraRig) -> tuple[CaptureBundle, GroundTruth]:
    return render_scene(
        sample_tuber(SPOT), 1, rig, np.random.default_rng(11), appearance=Appearance(mono=True)
    )


def test_cell_file_camera_kinds(tmp_path: Path) -> None:
    cell_file = make_project(tmp_path) / "config" / "cell-one-gantry.yaml"
    data = cell_data(cell_file)
    data["cameras"]["module_kinds"] = ["mono", "colour"]
    assert messages(cell_file, data) == []
    from controller.configuration.cell import CameraKind, load_cell

    cell = load_cell(cell_file)
    assert cell.cameras.kind_of_module(0) is CameraKind.MONO
    assert cell.cameras.kind_of_module(1) is CameraKind.COLOUR
    data["cameras"]["module_kinds"] = ["grey"]
    (msg,) = messages(cell_file, data)
    assert "cameras.module_kinds[0]" in msg and "colour, mono" in msg


def test_grey_bundle_round_trips(
    tmp_path: Path, mono_scene: tuple[CaptureBundle, GroundTruth]
) -> None:
    bundle, _ = mono_scene
    assert all(img.ndim == 2 for img in bundle.led + bundle.relief)
    got = load_bundle(save_bundle(bundle, tmp_path / "b"))
    assert got.led_kind(0) == "mono"
    for a, b in zip(bundle.led + bundle.relief, got.led + got.relief, strict=True):
        np.testing.assert_array_equal(a, b)


def test_relief_of_another_kind_than_its_led_image_is_refused(
    mono_scene: tuple[CaptureBundle, GroundTruth],
) -> None:
    bundle, _ = mono_scene
    colour = np.repeat(bundle.relief[0][..., None], 3, axis=2)
    bad = CaptureBundle(bundle.meta, bundle.pattern, bundle.led, (colour, *bundle.relief[1:]))
    with pytest.raises(BundleError, match=r"cam0_relief\.png.*as cam0_led\.png"):
        bad.validate()


def test_object_mask_on_grey_images(rig: CameraRig) -> None:
    """The defect stage's mask of a tight window around the object: on grey images as
    on colour (it thresholded colour saturation, so on grey it came out empty)."""
    colour, _ = render_scene(sample_tuber(SPOT), 1, rig, np.random.default_rng(11))
    mono, _ = render_scene(
        sample_tuber(SPOT), 1, rig, np.random.default_rng(11), appearance=Appearance(mono=True)
    )
    c_full, _ = _object_mask(colour.led[0])
    m_full, level = _object_mask(mono.led[0], mono=True)
    assert m_full.sum() > 5000
    iou = (c_full & m_full).sum() / (c_full | m_full).sum()
    assert iou > 0.9
    # A tight window that is mostly skin, with the wide window's level.
    ys, xs = np.nonzero(m_full)
    y0, y1, x0, x1 = ys.min() + 15, ys.max() - 15, xs.min() - 4, xs.max() + 4
    tight, _ = _object_mask(mono.led[0][y0:y1, x0:x1], level, mono=True)
    assert tight.mean() > 0.8


def test_capture_of_the_wrong_camera_kind_is_refused(
    rig: CameraRig, mono_scene: tuple[CaptureBundle, GroundTruth]
) -> None:
    bundle, _ = mono_scene
    res = _pipe(rig, "colour").inspect(bundle)
    assert res.status is InspectionStatus.UNINSPECTED
    assert "cam0_led.png is grey (Mono8)" in res.reason
    assert "cameras.module_kinds[0] = colour" in res.reason
    colour, _ = render_scene(sample_tuber(SPOT), 1, rig, np.random.default_rng(11))
    res = _pipe(rig, "mono").inspect(colour)
    assert res.status is InspectionStatus.UNINSPECTED
    assert "cam0_led.png is colour (BGR8)" in res.reason


def test_camera_kinds_must_cover_the_calibration(rig: CameraRig) -> None:
    st = replace(default_settings("svm"), camera_kinds=("mono",))
    with pytest.raises(ValueError, match=r"cameras\.module_kinds lists 1 modules"):
        VisionPipeline(rig.calibration, st)
    with pytest.raises(ValueError, match="must be colour or mono"):
        replace(default_settings("svm"), camera_kinds=("grey", "mono"))


def test_mono_cameras_find_a_dark_spot(
    rig: CameraRig, mono_scene: tuple[CaptureBundle, GroundTruth]
) -> None:
    bundle, gt = mono_scene
    res = _pipe(rig, "mono").inspect(bundle)
    assert res.status is InspectionStatus.OK, res.reason
    spots = [g for g in res.goals if g.defect_class == "dark_spot"]
    assert len(spots) == 1
    assert math.dist(spots[0].surface_mm, gt.defects[0].centre_b) < 2.0


@pytest.mark.parametrize("kind", ["colour", "mono"])
def test_two_exposure_bundle_inspected_with_the_cues_left(rig: CameraRig, kind: str) -> None:
    """Laser and LED only (no relief exposure): inspected, the spot found, the object's
    centroid and size measured (not the [0, 0, 0] of an uninspected object)."""
    bundle, gt = render_scene(
        sample_tuber(SPOT),
        1,
        rig,
        np.random.default_rng(11),
        appearance=Appearance(mono=kind == "mono"),
    )
    res = _pipe(rig, kind).inspect(two_exposure(bundle))
    assert res.status is InspectionStatus.OK, res.reason
    assert [g.defect_class for g in res.goals] == ["dark_spot"]
    assert math.dist(res.goals[0].surface_mm, gt.defects[0].centre_b) < 2.0
    assert res.size_mm[0] > 60.0 and math.dist(res.centroid_mm, gt.centre_b) < 5.0
