"""Whole production runs in lockstep: counts, tracking error, determinism, no collision."""

from __future__ import annotations

import gc
import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from controller.cell.statemachine import CellState
from controller.configuration.cell import load_cell
from controller.configuration.recipe import load_recipe
from controller.ops.records import integrity_check
from harness.simulate import LockstepRun

ROOT = Path(__file__).resolve().parents[2]
WALL_KEYS = ("wall_s", "realtime_factor", "plan_ms", "cycle", "compiled")


@pytest.fixture(scope="module")
def cell():  # type: ignore[no-untyped-def]
    return load_cell(ROOT / "config" / "cell-one-gantry.yaml")


@pytest.fixture(scope="module")
def recipe():  # type: ignore[no-untyped-def]
    return load_recipe(ROOT / "config" / "recipes" / "potato.yaml")


@pytest.fixture(scope="module")
def run20(cell, recipe, tmp_path_factory):  # type: ignore[no-untyped-def]
    out = tmp_path_factory.mktemp("sim20")
    lr = LockstepRun(cell, recipe, 20, 3, out, gap_mm=(150.0, 350.0))
    states: list[str] = []
    tool_outside: list[bool] = []
    plant = lr.plant
    # Objects another test left frozen would make the run keep its own frozen too (it
    # unfreezes only what it froze on an empty permanent generation).
    gc.unfreeze()
    gc_before = (gc.isenabled(), gc.get_freeze_count())
    gc_during: set[bool] = set()

    def watch() -> None:
        gc_during.add(gc.isenabled())
        st = lr.ctrl.sm.state
        states.append(str(st))
        if st in (CellState.APPROACH, CellState.WAIT, CellState.NEXT):
            inside = plant.points_inside_objects_m(np.asarray([plant.tool_position_m()]))
            tool_outside.append(not bool(inside[0]))

    lr.after_plant_step.append(watch)
    res = lr.run()
    gc_seen = (gc_before, gc_during, (gc.isenabled(), gc.get_freeze_count()))
    return lr, res, states, tool_outside, gc_seen


def test_run_collects_garbage_as_the_daemon_and_restores_the_collector(run20) -> None:  # type: ignore[no-untyped-def]
    """Automatic collection is off during the run (the daemon's policy: start-up
    objects frozen, young collections in housekeeping) and as before afterwards."""
    _lr, _res, _states, _, gc_seen = run20
    before, during, after = gc_seen
    assert during == {False}
    assert after == before


def test_twenty_objects_are_tracked_treated_and_recorded(run20) -> None:  # type: ignore[no-untyped-def]
    lr, res, _states, _, _ = run20
    rep = res.report
    d = rep["defects"]
    assert rep["objects"] == 20
    assert rep["objects_uninspected"] == 0
    assert rep["vision"] == "oracle"
    assert d["true"] > 10
    assert d["treated"] >= 0.8 * d["feasible"]
    # Every treatment with oracle goals removes its defect (a jet stopped at the window
    # end may still have covered its defect: removed, yet recorded missed).
    assert d["removed"] >= d["treated"]
    assert d["false_treatments"] == 0
    assert d["removed_of_feasible_pct"] >= 90.0
    assert rep["final_state"] not in ("FAULT", "ESTOP")
    assert not rep["faults"]
    # Every triggered object left a record row, the database is intact.
    db = lr.out / "production.sqlite"
    assert integrity_check(db) == "ok"
    import sqlite3

    con = sqlite3.connect(db)
    rows = con.execute("SELECT status, COUNT(*) FROM objects GROUP BY status").fetchall()
    con.close()
    counts = dict(rows)
    assert counts.get("done", 0) + counts.get("uninspected", 0) == 20
    assert counts.get("in_flight", 0) == 0


def test_tracking_error_during_treatment_within_bounds(run20) -> None:  # type: ignore[no-untyped-def]
    _lr, res, _s, _, _ = run20
    te = res.report["tracking_error_mm"]
    assert te["samples"] > 500
    assert te["rms"] <= 0.3
    assert te["max"] <= 1.0


def test_approach_never_brings_the_tool_into_an_object(run20) -> None:  # type: ignore[no-untyped-def]
    _lr, _res, states, outside, _ = run20
    assert "APPROACH" in states and len(outside) > 1000
    assert all(outside)


def test_outputs_written(run20) -> None:  # type: ignore[no-untyped-def]
    lr, res, _s, _, _ = run20
    import can

    frames = list(can.LogReader(str(lr.out / "trace.log")))
    assert len(frames) > 10_000
    assert any(f.arbitration_id == 0x080 for f in frames)  # SYNC
    assert 0 < res.report["bus_load_pct"] < 60.0


def test_every_object_exposed_pattern_led_relief_with_the_right_lights(run20) -> None:  # type: ignore[no-untyped-def]
    """The plant saw three exposures per captured object, one frame interval apart, with
    laser / modules' LEDs / raking LED = (1, 0, 0), (0, 1, 1), (0, 1, 0), at the encoder
    counts the controller predicted for them."""
    lr, _res, _s, _, _ = run20
    captured = [ev for ev in lr.events if ev.kind == "captured"]
    assert len(captured) == 20
    exposures = lr.plant.exposures
    assert len(exposures) == 3 * len(captured)
    period_s = lr.cell.cycle.period_us / 1e6
    frame_s = lr.recipe.cameras.frame_interval_s
    tolerance = 0.5 * lr.cell.belt.encoder_counts_per_mm  # 0.5 mm of belt
    for k, cap in enumerate(captured):
        triple = exposures[3 * k : 3 * k + 3]
        assert [(e.laser, e.led, e.raking) for e in triple] == [
            (True, False, False),
            (False, True, True),
            (False, True, False),
        ]
        for a, b in itertools.pairwise(triple):
            assert abs((b.t_ns - a.t_ns) / 1e9 - frame_s) <= period_s / 2 + 1e-9
        data = dict(cap.data)
        for key, ev in zip(("pattern_counts", "led_counts", "relief_counts"), triple, strict=True):
            assert abs(data[key] - ev.encoder_count) <= tolerance, (cap.object_id, key)


def _strip(report: dict) -> dict:  # type: ignore[type-arg]
    return {k: v for k, v in report.items() if k not in WALL_KEYS}


def test_same_seed_gives_identical_report_and_trace(cell, recipe, tmp_path) -> None:  # type: ignore[no-untyped-def]
    a = LockstepRun(cell, recipe, 4, 11, tmp_path / "a").run()
    b = LockstepRun(cell, recipe, 4, 11, tmp_path / "b").run()
    assert a.trace_sha256 == b.trace_sha256
    assert json.dumps(_strip(a.report), sort_keys=True) == json.dumps(
        _strip(b.report), sort_keys=True
    )
    assert a.transitions == b.transitions
    c = LockstepRun(cell, recipe, 4, 12, tmp_path / "c").run()
    assert c.trace_sha256 != a.trace_sha256
