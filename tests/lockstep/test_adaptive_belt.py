"""The adaptive belt speed (``belt.adaptive``) in lockstep, the paper's one-gantry cell
at 0.5 m/s, where one tool cannot keep up with the defects the line brings: the belt
slows while the known work exceeds what the tool can finish, runs at speed again when
it can, and the tool tracks the defects within the recipe's tolerance through the
ramps. The same objects at a fixed 0.5 m/s are the baseline."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest

from controller.configuration.cell import load_cell
from controller.configuration.recipe import AdaptiveSpeedSettings, Recipe, load_recipe
from harness.simulate import LockstepRun

ROOT = Path(__file__).resolve().parents[2]
OBJECTS = 30
SEED = 3  # a development seed


def run(recipe: Recipe, out: Path) -> tuple[dict[str, Any], LockstepRun]:
    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    lr = LockstepRun(cell, recipe, OBJECTS, SEED, out, gap_mm=(150.0, 350.0))
    speeds: list[float] = []
    lr.after_plant_step.append(lambda: speeds.append(lr.plant.belt_velocity_mm_s))
    res = lr.run()
    res.report["_speeds"] = speeds
    return res.report, lr


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Any]]:
    potato = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    adaptive = dataclasses.replace(
        potato,
        belt=dataclasses.replace(
            potato.belt, adaptive=AdaptiveSpeedSettings(min_mm_s=200.0, max_mm_s=500.0)
        ),
    )
    fixed, _ = run(potato, tmp_path_factory.mktemp("fixed"))
    adapt, _ = run(adaptive, tmp_path_factory.mktemp("adaptive"))
    return {"fixed": fixed, "adaptive": adapt}


def test_slowing_the_belt_treats_what_one_tool_cannot_at_speed(
    runs: dict[str, dict[str, Any]],
) -> None:
    fixed, adapt = runs["fixed"], runs["adaptive"]
    assert fixed["belt"]["adaptive"] is False and adapt["belt"]["adaptive"] is True
    assert fixed["belt"]["speed_changes"] == 0
    # At a fixed 0.5 m/s the tool misses much; slowed, it treats nearly all.
    assert fixed["treatable_removed_pct"] < 75.0
    assert adapt["treatable_removed_pct"] >= fixed["treatable_removed_pct"] + 20.0
    assert adapt["treatable_removed_pct"] >= 90.0
    for rep in (fixed, adapt):
        assert rep["objects_shipped_defective"] == 0  # what is missed is diverted
        assert rep["defects"]["false_treatments"] == 0
        assert rep["objects"] == OBJECTS
    # The price: fewer objects per minute, at a lower mean speed.
    assert adapt["belt"]["objects_per_min"] < fixed["belt"]["objects_per_min"]
    assert adapt["belt"]["mean_mm_s"] < 480.0 <= fixed["belt"]["mean_mm_s"]


def test_the_belt_slows_and_speeds_up_within_its_range(runs: dict[str, dict[str, Any]]) -> None:
    adapt = runs["adaptive"]
    b = adapt["belt"]
    assert 200.0 <= b["slowest_target_mm_s"] < 500.0
    assert b["speed_changes"] >= 2
    speeds = adapt["_speeds"]
    start = next(i for i, v in enumerate(speeds) if v >= 499.0)  # started up
    at_speed = speeds[start:]
    assert min(at_speed) >= 200.0 - 1.0
    assert max(adapt["_speeds"]) <= 500.0 + 1.0
    # It ran faster again after slowing (when the tool could keep up).
    slowest = min(range(len(at_speed)), key=lambda i: at_speed[i])
    assert max(at_speed[slowest:]) >= at_speed[slowest] + 150.0


def test_tracking_holds_through_the_ramps(runs: dict[str, dict[str, Any]]) -> None:
    adapt = runs["adaptive"]
    tol = load_recipe(ROOT / "config" / "recipes" / "potato.yaml").treatment.tolerance_mm
    assert adapt["tracking_error_mm"]["max"] <= tol
    assert adapt["tracking_error_mm"]["rms"] <= 0.3
    assert adapt["motion"] == {"trajectory_errors": 0, "setpoints_clamped": 0}
    assert adapt["faults"] == []
