"""Hot recipe change in a lockstep run: applied at an object boundary, refused when invalid."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

from controller.configuration.cell import load_cell
from controller.configuration.recipe import load_recipe
from controller.ops.recipe_change import load_for_change
from harness.simulate import LockstepRun

ROOT = Path(__file__).resolve().parents[2]


def test_recipe_change_mid_run(tmp_path: Path) -> None:
    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    potato = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    recipes = tmp_path / "recipes"
    recipes.mkdir()
    shutil.copy(ROOT / "config" / "recipes" / "apple.yaml", recipes / "apple.yaml")
    (recipes / "broken.yaml").write_text(
        (ROOT / "config" / "recipes" / "apple.yaml")
        .read_text()
        .replace("speed_mm_s: 300", "speed_mm_s: -3")
    )
    lr = LockstepRun(cell, potato, 10, 4, tmp_path / "out", gap_mm=(150.0, 300.0))
    log: dict[str, object] = {}

    def switch() -> None:
        c = lr.ctrl
        if "refused" not in log and c.counters["objects"] >= 3:
            recipe, errors = load_for_change(cell, "broken", recipes)
            log["refused"] = errors
            assert recipe is None
            c.note_recipe_refused("broken", errors)
            log["after_refusal"] = c.recipe.name
            good, errs = load_for_change(cell, "apple", recipes)
            assert good is not None and not errs
            c.request_recipe(good)
            log["switch_at_objects"] = c.counters["objects"]

    lr.after_plant_step.append(switch)
    res = lr.run()
    errors = log["refused"]
    assert isinstance(errors, list)
    assert "config/recipes/broken.yaml: belt.speed_mm_s = -3: must be > 0" in errors
    assert log["after_refusal"] == "potato"  # the running recipe was untouched
    triggered = [e for e in lr.events if e.kind == "triggered"]
    under = [dict(e.data)["recipe"] for e in triggered]
    n = int(str(log["switch_at_objects"]))
    assert under[:n] == ["potato"] * n  # already in the cell: finish under theirs
    assert under[n:] and set(under[n:]) == {"apple"}
    changes = [e for e in lr.events if e.kind == "recipe_changed"]
    assert len(changes) == 1 and changes[0].object_id == n + 1
    # The belt ramped to the apple recipe's speed.
    assert abs(lr.plant.belt_velocity_mm_s - 300.0) < 5.0
    assert res.report["objects"] == 10
    con = sqlite3.connect(tmp_path / "out" / "production.sqlite")
    rows = dict(con.execute("SELECT recipe, COUNT(*) FROM objects GROUP BY recipe").fetchall())
    changes_db = con.execute("SELECT new_recipe, accepted FROM recipe_changes").fetchall()
    con.close()
    assert rows == {"potato": n, "apple": 10 - n}
    assert ("apple", 1) in changes_db
    assert ("broken", 0) in changes_db  # the refusal is recorded too
