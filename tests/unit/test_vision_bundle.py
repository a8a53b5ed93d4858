"""Capture bundles: round trip and clear errors for corrupt or incomplete folders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drivers.cameras.bundle import (
    BundleError,
    BundleMeta,
    CaptureBundle,
    load_bundle,
    save_bundle,
)

W, H = 752, 582


def _bundle(n: int = 4, relief: bool = True) -> CaptureBundle:
    rng = np.random.default_rng(0)
    meta = BundleMeta(
        object_id=7,
        recipe="potato",
        counts_per_mm=20.0,
        s0_counts=1000,
        pattern_counts=2800,
        led_counts=2963,
        pattern_t_s=1.0,
        led_t_s=1.0 + 1 / 49,
        velocity_mm_s=400.0,
        camera_count=n,
        relief_counts=3126 if relief else None,
        relief_t_s=1.0 + 2 / 49 if relief else None,
    )
    pats = tuple(rng.integers(0, 255, (H, W), dtype=np.uint8) for _ in range(n))
    leds = tuple(rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(n))
    reliefs = tuple(rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(n))
    return CaptureBundle(meta, pats, leds, reliefs if relief else ())


def test_round_trip(tmp_path: Path) -> None:
    b = _bundle()
    save_bundle(b, tmp_path / "b")
    got = load_bundle(tmp_path / "b")
    assert got.meta == b.meta
    assert got.meta.pattern_travel_mm == pytest.approx(90.0)
    assert got.meta.led_travel_mm == pytest.approx(98.15)
    assert got.meta.relief_travel_mm == pytest.approx(106.3)
    assert len(got.relief) == 4
    for a, c in zip(b.pattern + b.led + b.relief, got.pattern + got.led + got.relief, strict=True):
        np.testing.assert_array_equal(a, c)


def test_bundle_without_relief_exposure_round_trips(tmp_path: Path) -> None:
    """A two-exposure bundle (no relief images) is still a valid bundle folder."""
    b = _bundle(relief=False)
    d = save_bundle(b, tmp_path / "b")
    assert not list(d.glob("*_relief.png"))
    assert "relief" not in json.loads((d / "meta.json").read_text())
    got = load_bundle(d)
    assert not got.meta.has_relief and got.relief == ()
    with pytest.raises(BundleError, match="no relief exposure"):
        _ = got.meta.relief_travel_mm


def test_missing_relief_image_is_named(tmp_path: Path) -> None:
    d = save_bundle(_bundle(), tmp_path / "b")
    (d / "cam1_relief.png").unlink()
    with pytest.raises(BundleError, match=r"cam1_relief\.png: missing \(camera 1 relief image\)"):
        load_bundle(d)


def test_relief_images_must_match_the_meta() -> None:
    b = _bundle()
    short = CaptureBundle(b.meta, b.pattern, b.led, b.relief[:3])
    with pytest.raises(BundleError, match="3 relief images, meta says 4 cameras"):
        short.validate()
    grey = CaptureBundle(b.meta, b.pattern, b.led, (b.pattern[0], *b.relief[1:]))
    with pytest.raises(BundleError, match=r"cam0_relief\.png: shape \(582, 752\)"):
        grey.validate()


def test_missing_camera_is_named(tmp_path: Path) -> None:
    d = save_bundle(_bundle(), tmp_path / "b")
    (d / "cam2_led.png").unlink()
    with pytest.raises(BundleError, match=r"cam2_led\.png: missing"):
        load_bundle(d)


def test_unreadable_png_is_named(tmp_path: Path) -> None:
    d = save_bundle(_bundle(), tmp_path / "b")
    (d / "cam1_pattern.png").write_bytes(b"not a png at all")
    with pytest.raises(BundleError, match=r"cam1_pattern\.png: unreadable PNG"):
        load_bundle(d)


def test_wrong_size_is_named(tmp_path: Path) -> None:
    import cv2

    d = save_bundle(_bundle(), tmp_path / "b")
    cv2.imwrite(str(d / "cam3_pattern.png"), np.zeros((100, 100), np.uint8))
    with pytest.raises(BundleError, match=r"cam3_pattern\.png: shape \(100, 100\)"):
        load_bundle(d)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m.pop("counts_per_mm"), "counts_per_mm missing"),
        (lambda m: m.update(counts_per_mm=-2.0), "counts_per_mm = -2.0: must be > 0"),
        (lambda m: m["pattern"].pop("counts"), "pattern.counts missing"),
        (lambda m: m.update(object_id="seven"), "object_id = 'seven': must be int"),
    ],
)
def test_bad_meta_is_named(tmp_path: Path, edit: object, message: str) -> None:
    d = save_bundle(_bundle(), tmp_path / "b")
    meta = json.loads((d / "meta.json").read_text())
    edit(meta)  # type: ignore[operator]
    (d / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(BundleError, match=message):
        load_bundle(d)


def test_meta_not_json(tmp_path: Path) -> None:
    d = save_bundle(_bundle(), tmp_path / "b")
    (d / "meta.json").write_text("{ nope")
    with pytest.raises(BundleError, match=r"meta\.json: not valid JSON"):
        load_bundle(d)


def test_missing_folder(tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="bundle folder not found"):
        load_bundle(tmp_path / "absent")
