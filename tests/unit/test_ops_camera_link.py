"""The daemon's camera link: pairing capture records with exposure files, timeouts."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from controller.cell.sequencer import CaptureRecord, Exposure
from controller.configuration.recipe import Recipe, load_recipe
from controller.goals import InspectionStatus
from controller.ops.camera_link import FileCameraLink

ROOT = Path(__file__).resolve().parents[2]
CPM = 100.0


def record(object_id: int, pattern_counts: int, t_s: float) -> CaptureRecord:
    """A capture record with exposures 1/49 s (10 mm at 490 mm/s) apart."""
    frame = 1.0 / 49.0
    step = round(10.0 * CPM)
    return CaptureRecord(
        object_id,
        0.0,
        pattern_counts - 5000,
        Exposure(pattern_counts / CPM, pattern_counts, t_s),
        Exposure((pattern_counts + step) / CPM, pattern_counts + step, t_s + frame),
        Exposure((pattern_counts + 2 * step) / CPM, pattern_counts + 2 * step, t_s + 2 * frame),
        490.0,
        "potato",
    )


def write_exposure(folder: Path, index: int, counts: int, laser: bool, raking: bool) -> None:
    doc: dict[str, Any] = {
        "exposure_index": index,
        "t_ns": index,
        "encoder_count": counts,
        "laser": laser,
        "led": not laser,
        "raking": raking,
        "truth": None,
    }
    (folder / f"exp_{index:06d}.json").write_text(json.dumps(doc))


def link(tmp_path: Path) -> FileCameraLink:
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")

    def recipes(_name: str) -> Recipe:
        return recipe

    return FileCameraLink(tmp_path, recipes, CPM, timeout_s=1.0)


def test_only_laser_exposures_are_matched(tmp_path: Path) -> None:
    cam = link(tmp_path)
    first = record(1, 100_000, 2.0)
    cam.on_capture(first)
    # The camera side's three files of the first object.
    write_exposure(tmp_path, 0, first.pattern.counts, laser=True, raking=False)
    write_exposure(tmp_path, 1, first.led.counts, laser=False, raking=True)
    write_exposure(tmp_path, 2, first.relief.counts, laser=False, raking=False)
    # A second record whose pattern counts are those of the first one's relief file:
    # a laser-off file must not stand in for its laser grid.
    second = record(2, first.relief.counts, 2.1)
    cam.on_capture(second)
    cam.process(2.2)
    out = cam.poll()
    assert [(i.object_id, i.status) for i in out] == [(1, InspectionStatus.UNINSPECTED)]
    assert out[0].reason == "no object in view"  # matched: the file said nothing in view
    assert cam.depth == 1  # the second still waits for its laser exposure
    assert not list(tmp_path.glob("exp_*.json"))  # every file consumed


def test_timeout_counts_from_the_relief_exposure(tmp_path: Path) -> None:
    cam = link(tmp_path)
    rec = record(7, 50_000, 4.0)  # LED at 4.020 s, relief at 4.041 s
    cam.on_capture(rec)
    # More than the timeout after the LED exposure, not yet after the relief exposure.
    now = rec.relief.t_s + 0.99
    assert now - rec.led.t_s > cam.timeout_s
    cam.process(now)
    assert cam.poll() == [] and cam.depth == 1
    cam.process(rec.relief.t_s + 1.01)
    out = cam.poll()
    assert [(i.object_id, i.status) for i in out] == [(7, InspectionStatus.UNINSPECTED)]
    assert "within 1.0 s" in out[0].reason
    assert cam.depth == 0 and cam.uninspected == 1
