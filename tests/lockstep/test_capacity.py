"""The capacity model against a production run in lockstep, on the same objects.

``controller capacity`` predicts the share of the treatable defects the cell treats
from the recipe's treatment times, the stations' windows and the objects' defects;
the lockstep run treats (and removes) them with the real cell on sim_hw. They must
agree within 5 points, at nominal and at dense load.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from controller.configuration.cell import load_cell
from controller.configuration.recipe import load_recipe
from harness.capacity import run_model
from harness.simulate import LockstepRun

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("gap_mm", [(150.0, 350.0), (40.0, 120.0)], ids=["nominal", "dense"])
def test_the_model_predicts_the_lockstep_removal_within_5_points(
    tmp_path: Path, gap_mm: tuple[float, float]
) -> None:
    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    n, seed = 30, 13
    model = run_model(cell, recipe, objects=n, seed=seed, gap_mm=gap_mm)
    rep = LockstepRun(cell, recipe, n, seed, tmp_path, gap_mm=gap_mm, write_files=False).run()
    sim = rep.report
    assert sim["defects"]["true"] == model["defects"]  # the same defects
    assert sim["treatable_removed_pct"] < 100.0  # the load is more than the gantry can take
    assert abs(model["removed_pct"] - sim["treatable_removed_pct"]) <= 5.0, (model, sim)


def test_the_command_says_what_reaches_a_target() -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "harness.cli",
            "capacity",
            "--cell",
            "config/cell-one-gantry.yaml",
            "--objects",
            "60",
            "--target",
            "90",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert res["station_count"] == 1 and res["removed_pct"] < 90.0
    t = res["target"]
    # one gantry reaches 90 % only on a slower belt; more stations reach it at 0.5 m/s
    assert t["max_belt_speed_mm_s"] is not None and t["max_belt_speed_mm_s"] < 500.0
    assert t["stations_needed"] is not None and t["stations_needed"] > 1
    slower = run_model(
        load_cell(ROOT / "config" / "cell-one-gantry.yaml"),
        load_recipe(ROOT / "config" / "recipes" / "potato.yaml"),
        objects=60,
        seed=1,
        gap_mm=(150.0, 350.0),
        belt_speed=t["max_belt_speed_mm_s"],
    )
    assert slower["removed_pct"] >= 90.0
