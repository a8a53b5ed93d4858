"""The pipeline path of a lockstep run hands vision bundles of all three exposures.

The vision pipeline itself is replaced by a recorder here (its results are the vision
tests' subject): what is checked is what ``PipelineVision`` builds from the capture
record and the plant's exposures (rendered by sim_hw), and what it does when an
exposure is missing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import pytest

from controller.configuration.cell import load_cell
from controller.configuration.recipe import load_recipe
from controller.goals import InspectionStatus, ObjectInspection
from harness.simulate import LockstepRun

ROOT = Path(__file__).resolve().parents[2]


class RecordingPipeline:
    """Stands in for :class:`controller.vision.pipeline.VisionPipeline`."""

    bundles: ClassVar[list[Any]] = []

    def __init__(self, calibration: Any, settings: Any) -> None:
        self.settings = settings

    def inspect(self, bundle: Any) -> ObjectInspection:
        RecordingPipeline.bundles.append(bundle)
        return ObjectInspection(bundle.meta.object_id, InspectionStatus.OK)


@pytest.fixture(scope="module")
def pipeline_run(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """Three objects; the camera side loses the second object's relief frame."""
    import controller.vision.pipeline as vp

    RecordingPipeline.bundles = []
    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(vp, "VisionPipeline", RecordingPipeline)
        lr = LockstepRun(
            cell,
            recipe,
            3,
            11,
            tmp_path_factory.mktemp("pipeline"),
            vision="pipeline",
            gap_mm=(150.0, 350.0),
            write_files=False,
        )
    plant = lr.plant

    def drop_second_relief() -> None:
        ex = plant.exposures
        # Exposures 3, 4, 5 are the second object's pattern, LED and relief.
        if (
            ex
            and ex[-1].index == 5
            and (ex[-1].laser, ex[-1].led, ex[-1].raking)
            == (
                False,
                True,
                False,
            )
        ):
            ex.pop()

    lr.after_plant_step.append(drop_second_relief)
    res = lr.run()
    return lr, res, list(RecordingPipeline.bundles)


def _captured(lr: LockstepRun) -> dict[int, dict[str, Any]]:
    return {ev.object_id: dict(ev.data) for ev in lr.events if ev.kind == "captured"}


def test_bundles_carry_the_relief_exposure(pipeline_run) -> None:  # type: ignore[no-untyped-def]
    lr, _res, bundles = pipeline_run
    captured = _captured(lr)
    assert sorted(captured) == [1, 2, 3]
    assert sorted(b.meta.object_id for b in bundles) == [1, 3]
    frame_s = lr.recipe.cameras.frame_interval_s
    for b in bundles:
        data = captured[b.meta.object_id]
        meta = b.meta
        assert meta.has_relief
        assert (meta.pattern_counts, meta.led_counts, meta.relief_counts) == (
            data["pattern_counts"],
            data["led_counts"],
            data["relief_counts"],
        )
        assert meta.pattern_t_s < meta.led_t_s < meta.relief_t_s
        assert meta.relief_t_s - meta.led_t_s == pytest.approx(frame_s, abs=0.0011)
        assert len(b.relief) == len(b.led) == len(b.pattern) == meta.camera_count
        b.validate()


def test_a_missing_relief_exposure_leaves_the_object_uninspected(pipeline_run) -> None:  # type: ignore[no-untyped-def]
    """The object whose relief frame was lost is uninspected with a reason naming the
    relief exposure; the others are inspected."""
    lr, res, _bundles = pipeline_run
    delivered = {i.object_id: i for i in lr.link.delivered}
    assert sorted(delivered) == [1, 2, 3]
    assert delivered[1].status is InspectionStatus.OK
    assert delivered[3].status is InspectionStatus.OK
    lost = delivered[2]
    assert lost.status is InspectionStatus.UNINSPECTED
    assert "relief" in lost.reason and "LED" not in lost.reason
    assert res.report["objects_uninspected"] == 1
