"""The guard door: opening it in production aborts the cell; clear only once it is closed."""

from __future__ import annotations

from pathlib import Path

from controller.cell.statemachine import CellState
from controller.configuration.cell import load_cell
from controller.configuration.recipe import load_recipe
from harness.simulate import LockstepRun

ROOT = Path(__file__).resolve().parents[2]


def test_open_guard_door_stops_the_cell_and_blocks_the_reset(tmp_path: Path) -> None:
    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    lr = LockstepRun(cell, recipe, 3, 2, tmp_path, write_files=False)
    seen: dict[str, object] = {}

    def script() -> None:
        c, plant = lr.ctrl, lr.plant
        t = c.t_s
        inp = c.last_inputs
        if (
            "opened" in seen
            and "seen_open" not in seen
            and inp is not None
            and not inp.guard_closed
        ):
            seen["seen_open"] = c.cycle
        if "seen_open" in seen and "fault_cycle" not in seen and c.sm.state is CellState.ABORTING:
            seen["fault_cycle"] = c.cycle
        if "opened" not in seen and c.sm.state is CellState.WAIT and t > 1.5:
            plant.open_guard(True)
            seen["opened"] = t
        elif "opened" in seen and "fault" not in seen and c.sm.state is CellState.ABORTING:
            seen["fault"] = c.fault_text
            seen["outputs_safe"] = not plant.water_jet and not plant.spindle
            seen["refused"] = lr.operator.recover()
            plant.open_guard(False)
        elif "fault" in seen and "accepted" not in seen and c.sm.state is CellState.ABORTED:
            seen["accepted"] = lr.operator.recover()
        elif "accepted" in seen and c.sm.state is CellState.WAIT:
            seen["resumed"] = True

    lr.after_plant_step.append(script)
    lr.run()
    assert seen["fault"] == "guard door open"
    # The scan that reads the open door already writes the safe outputs.
    assert seen["fault_cycle"] == seen["seen_open"]
    assert seen["outputs_safe"] is True
    assert seen["refused"] == "clear refused: guard door still open"
    assert seen["accepted"] == ""
    assert seen.get("resumed") is True
