"""Removal by sim_hw's truth log (what a real-time run is scored with) agrees with the
lockstep run's own scoring of the same run."""

from __future__ import annotations

from pathlib import Path

import pytest

from controller.configuration.cell import load_cell
from controller.configuration.recipe import load_recipe
from harness.scoring import realtime_removal
from harness.simulate import LockstepRun
from sim_hw.truthlog import TruthLog

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("cell_file", ["cell-one-gantry.yaml", "cell.yaml"])
def test_truth_log_scores_the_run_as_the_lockstep_run_does(tmp_path: Path, cell_file: str) -> None:
    # the truth log records every station's tool: one gantry, and the shipped four
    cell = load_cell(ROOT / "config" / cell_file)
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    run = LockstepRun(cell, recipe, 12, 21, tmp_path, gap_mm=(150.0, 350.0), write_files=False)
    log = TruthLog(run.plant)
    run.after_plant_step.append(log.tick)
    rep = run.run().report
    log.save(tmp_path / "truth.npz")
    tol = recipe.treatment.tolerance_mm
    r = realtime_removal(
        tmp_path / "truth.npz",
        [p.spec for p in run.plant.placed],
        beam_height_mm=cell.layout.light_barrier_height_mm,
        window_end_x_mm=cell.layout.window_end_x_mm,
        treatment_of=lambda c: str(recipe.treatment_of(c).value),
        min_defect_diameter_mm=recipe.vision.min_defect_diameter_mm,
        jet_reach_mm=recipe.treatment.water_jet.pitch_mm / 2.0 + tol,
        mill_depth_mm=recipe.treatment.mill.depth_mm,
        tolerance_mm=tol,
    )
    assert r.rows == log.rows > 1000
    d = rep["defects"]
    assert d["removed"] >= 3, d
    assert r.true_treatable == d["true"]
    # The lockstep run pairs each treatment with its true defect; the truth log counts a
    # defect the tool covered at any time, so it can only find more, and here the same.
    assert r.removed == d["removed"], (r, d)
