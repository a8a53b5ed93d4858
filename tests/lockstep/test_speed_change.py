"""A belt speed change mid-run (``cellctl speed``, OPC UA ``MachSpeed``) in lockstep:
the belt ramps to the new setpoint at the recipe's ramp, treatments go on during the
ramp and the tool tracks the defects within the recipe's tolerance."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from controller.cell.statemachine import CellState
from controller.configuration.cell import load_cell
from controller.configuration.recipe import load_recipe
from harness.simulate import LockstepRun

ROOT = Path(__file__).resolve().parents[2]
NEW_MM_S = 300.0


def test_speed_change_mid_run_ramps_and_tracking_holds(tmp_path: Path) -> None:
    cell = load_cell(ROOT / "config" / "cell.yaml")
    potato = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    # A gentle ramp (500 -> 300 mm/s in 2 s) so that treatments run while the belt ramps.
    recipe = dataclasses.replace(potato, belt=dataclasses.replace(potato.belt, ramp_mm_s2=100.0))
    lr = LockstepRun(cell, recipe, 12, 3, tmp_path / "out", gap_mm=(150.0, 300.0))
    seen: dict[str, float] = {}
    refusals: list[str] = []

    def operator() -> None:
        c = lr.ctrl
        if "asked" not in seen and c.counters["objects"] >= 3 and c.sm.state is CellState.PROCESS:
            refusals.append(c.request_speed(700.0))  # beyond the recipe's range
            refusals.append(c.request_speed(150.0))  # below it
            assert c.request_speed(NEW_MM_S) == ""
            seen["asked"] = c.t_s
        near = abs(lr.plant.belt_velocity_mm_s - NEW_MM_S) < 1.0
        if "asked" in seen and "reached" not in seen and near:
            seen["reached"] = c.t_s

    lr.after_plant_step.append(operator)
    res = lr.run()
    assert refusals == [
        "speed 700 mm/s outside [200, 500] (recipe potato)",
        "speed 150 mm/s outside [200, 500] (recipe potato)",
    ]
    assert "reached" in seen, "the belt never reached the new setpoint"
    ramp_s = seen["reached"] - seen["asked"]
    # 200 mm/s at 100 mm/s^2: about 2 s (within the belt drive's PDO period and lag).
    assert 1.7 < ramp_s < 2.6, ramp_s
    assert abs(lr.plant.belt_velocity_mm_s - NEW_MM_S) < 1.0
    assert lr.ctrl.speed_mm_s == NEW_MM_S
    tol = recipe.treatment.tolerance_mm
    during = [
        key
        for key, tr in lr.treatments.items()
        if tr.t_start < seen["reached"]
        and (tr.t_end if math.isfinite(tr.t_end) else math.inf) > seen["asked"]
        and key in lr.tracking
        and lr.tracking[key].size
    ]
    assert len(during) >= 2, "no treatment ran while the belt ramped"
    for key in during:
        assert float(lr.tracking[key].max()) <= tol, (key, float(lr.tracking[key].max()))
    te = res.report["tracking_error_mm"]
    assert te["max"] <= tol
    assert res.report["objects"] == 12
