"""The oracle's inspections equal those made from its JSON truth (as a camera link sends)."""

from __future__ import annotations

import json
from pathlib import Path

from controller.cell.sequencer import CaptureRecord
from controller.configuration.cell import load_cell
from controller.configuration.recipe import load_recipe
from controller.goals import InspectionStatus, ObjectInspection
from controller.vision.oracle import inspection_from_truth
from harness.oracle import OracleVision
from harness.simulate import LockstepRun
from sim_hw.truth import exposure_near, truth_in_view

ROOT = Path(__file__).resolve().parents[2]


def test_inspections_match_the_json_truth_path(tmp_path: Path) -> None:
    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    lr = LockstepRun(cell, recipe, 4, 11, tmp_path, gap_mm=(150.0, 350.0), write_files=False)
    oracle = lr.oracle
    assert isinstance(oracle, OracleVision)
    compared = 0

    def both(rec: CaptureRecord, insp: ObjectInspection) -> None:
        ev = exposure_near(oracle.plant, oracle.t0_ns, rec.pattern.t_s)
        truth = truth_in_view(oracle.plant, ev, oracle.camera_x_mm) if ev is not None else None
        if truth is not None:
            nonlocal compared
            sent = json.loads(json.dumps(truth))
            ref, _shift = inspection_from_truth(
                sent, rec, oracle.recipes(rec.recipe), oracle.latency_s
            )
            assert insp.status is InspectionStatus.OK
            assert insp.goals == ref.goals
            assert insp.centroid_mm == ref.centroid_mm
            assert insp.size_mm == ref.size_mm
            assert insp.surface_mm is not None and ref.surface_mm is not None
            assert insp.surface_mm.tobytes() == ref.surface_mm.tobytes()
            compared += 1

    oracle.observers.append(both)
    lr.run()
    assert compared == 4
