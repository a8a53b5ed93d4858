"""A cell that runs for months keeps bounded lists (the records keep everything)."""

from __future__ import annotations

from pathlib import Path

from controller.cell.controller import CellController
from controller.configuration.cell import load_cell
from controller.configuration.recipe import load_recipe
from harness.simulate import LockstepRun

ROOT = Path(__file__).resolve().parents[2]


def test_transitions_faults_and_plan_times_are_bounded_by_the_history(tmp_path: Path) -> None:
    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    lr = LockstepRun(cell, recipe, 5, 3, tmp_path, gap_mm=(150.0, 300.0), write_files=False)
    lr.ctrl = CellController(cell, recipe, lr.link, lr.planner, lr.link.on_capture, history=4)
    seen: list[int] = []
    lr.after_plant_step.append(lambda: seen.append(len(lr.ctrl.transitions)))
    res = lr.run()
    ctrl = lr.ctrl
    assert res.report["defects"]["treated"] >= 2  # it produced: many transitions, plans
    assert max(seen) == 4 and len(ctrl.transitions) == 4
    assert len(ctrl.plan_ms) <= 4
    # The last ones are kept: the run ends waiting for objects.
    assert ctrl.transitions[-1].target.value in ("WAIT", "NEXT", "PROCESS", "APPROACH")
