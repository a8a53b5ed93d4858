"""Sorting: the diverter pushes off the objects the recipe names, and only those.

The recipe's ``sorting.divert`` lists the outcomes that send an object off the line
at the diverter (``layout.diverter_x_mm``): ``uninspected`` (no vision result: a
crashed or hung worker, a broken bundle, objects too close) and ``missed`` (a defect
to treat was left). sim_hw's truth says which objects the gate actually pushed off.
"""

from __future__ import annotations

import dataclasses
import sqlite3
from pathlib import Path

from controller.configuration.cell import load_cell
from controller.configuration.recipe import (
    DivertWhen,
    SortingSettings,
    check_against_cell,
    load_recipe,
)
from controller.configuration.schema import ConfigError
from tests.lockstep.test_faults import FaultyVision, Scenario

ROOT = Path(__file__).resolve().parents[2]


def _flags(sc: Scenario) -> dict[int, tuple[str, set[str]]]:
    con = sqlite3.connect(sc.lr.out / "production.sqlite")
    try:
        rows = con.execute("SELECT object_id, status, flags FROM objects").fetchall()
    finally:
        con.close()
    return {int(r[0]): (str(r[1]), set(str(r[2] or "").split(",")) - {""}) for r in rows}


def test_the_diverter_pushes_off_uninspected_and_missed_objects_and_only_those(
    tmp_path: Path,
) -> None:
    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    recipe = dataclasses.replace(
        recipe, sorting=SortingSettings((DivertWhen.UNINSPECTED, DivertWhen.MISSED))
    )
    sc = Scenario.make(cell, recipe, tmp_path, objects=10, seed=7)
    vision = FaultyVision(sc.lr.ctrl.inspections)
    vision.crashed = {2}
    vision.hung = {4}
    sc.lr.ctrl.inspections = vision
    sc.run()
    ctrl = sc.lr.ctrl
    flags = _flags(sc)
    missed = {e.object_id for e in sc.lr.events if e.kind == "defect_missed"}
    should = {oid for oid, (status, _) in flags.items() if status == "uninspected"} | missed
    assert {2, 4} <= should
    assert len(should) < len(flags)  # some objects pass
    # The controller's decision is recorded, and is what the recipe asks for.
    diverted = {oid for oid, (_, f) in flags.items() if "diverted" in f}
    assert diverted == should
    assert ctrl.counters["diverted"] == len(should)
    # ... with its reason as the recipe's codes, in the events table
    con = sqlite3.connect(sc.lr.out / "production.sqlite")
    try:
        why = dict(con.execute("SELECT object_id, code FROM events WHERE kind = 'diverted'"))
    finally:
        con.close()
    assert set(why) == should
    assert why[2] == why[4] == "uninspected"
    assert all(set(c.split(",")) <= {"uninspected", "missed"} for c in why.values()), why
    # The gate really pushed exactly those off (sim_hw truth), none of the others.
    matched = sc.lr.oracle.matched
    truth = {oid for oid, idx in matched.items() if idx in set(sc.lr.plant.diverted)}
    assert truth == should
    sc.records_complete()


def test_a_recipe_that_diverts_needs_a_cell_with_a_diverter() -> None:
    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    bare = dataclasses.replace(
        cell,
        layout=dataclasses.replace(cell.layout, diverter_x_mm=None),
        io=dataclasses.replace(
            cell.io, outputs=dataclasses.replace(cell.io.outputs, diverter=None)
        ),
    )
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    recipe = dataclasses.replace(recipe, sorting=SortingSettings((DivertWhen.UNINSPECTED,)))
    check_against_cell(recipe, cell)
    try:
        check_against_cell(recipe, bare)
    except ConfigError as exc:
        assert "sorting.divert" in str(exc) and "no diverter" in str(exc)
    else:
        raise AssertionError("a recipe that diverts was accepted by a cell without a diverter")


def test_the_report_counts_decided_and_truly_diverted_objects(tmp_path: Path) -> None:
    from harness.simulate import LockstepRun

    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    # the shipped recipe diverts what was not inspected and what was not treated
    assert set(recipe.sorting.divert) == {DivertWhen.UNINSPECTED, DivertWhen.MISSED}
    recipe = dataclasses.replace(recipe, sorting=SortingSettings((DivertWhen.UNINSPECTED,)))
    lr = LockstepRun(cell, recipe, 6, 7, tmp_path, gap_mm=(150.0, 350.0), write_files=False)
    vision = FaultyVision(lr.ctrl.inspections)
    vision.crashed = {1, 3}
    lr.ctrl.inspections = vision
    rep = lr.run().report
    assert rep["objects_uninspected"] == 2
    assert rep["objects_diverted"] == {
        "decided": 2,
        "truth": 2,
        "by_reason": {"uninspected": 2},
    }


def test_with_the_shipped_recipe_what_leaves_the_line_is_treated_or_diverted(
    tmp_path: Path,
) -> None:
    """Dense load: the one gantry cannot treat every defect; the objects it left a
    defect on are diverted, none is shipped with one (sim_hw's truth). The same run
    with a recipe that diverts only uninspected objects ships them."""
    from harness.simulate import LockstepRun

    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    reports = []
    for divert in (recipe.sorting.divert, (DivertWhen.UNINSPECTED,)):
        r = dataclasses.replace(recipe, sorting=SortingSettings(divert))
        lr = LockstepRun(cell, r, 12, 5, tmp_path, gap_mm=(40.0, 120.0), write_files=False)
        reports.append(lr.run().report)
    shipped, leaky = reports
    d = shipped["defects"]
    assert d["missed"] > 0 and d["removed"] < d["true"]
    assert shipped["objects_shipped_defective"] == 0
    assert shipped["objects_diverted"]["by_reason"].get("missed", 0) > 0
    assert shipped["objects_shipped"] + shipped["objects_diverted"]["truth"] == 12
    assert shipped["treatable_removed_pct"] == round(100.0 * d["removed"] / d["true"], 3)
    assert leaky["objects_shipped_defective"] > 0
    assert leaky["objects_diverted"]["truth"] == 0
