"""Several tool stations along the belt (config/cell.yaml: four gantries).

Each station treats in its own window and nowhere else; what an upstream station
cannot do in time goes on to the stations downstream; what none can do is missed
and its object diverted. sim_hw plays every gantry and says where each tool was.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from controller.configuration.cell import load_cell
from controller.configuration.recipe import load_recipe
from harness.simulate import LockstepRun

ROOT = Path(__file__).resolve().parents[2]


def test_dense_load_is_shared_by_the_stations_each_in_its_own_window(tmp_path: Path) -> None:
    cell = load_cell(ROOT / "config" / "cell.yaml")
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    lr = LockstepRun(cell, recipe, 14, 11, tmp_path, gap_mm=(40.0, 120.0), write_files=False)
    rep = lr.run().report
    stations = cell.tool_stations
    per = rep["stations"]
    assert [s["name"] for s in per] == [s.name for s in stations]
    # Dense load: more than the first station can take, so the others take their share.
    assert all(s["treated"] > 0 for s in per[:3]), per
    assert sum(s["treated"] for s in per) == rep["defects"]["treated"]
    assert per[0]["busy_pct"] > per[-1]["busy_pct"]
    d = rep["defects"]
    assert d["false_treatments"] == 0
    assert d["removed"] == d["treated"]
    assert rep["objects_shipped_defective"] == 0
    te = rep["tracking_error_mm"]
    assert te["rms"] <= 0.3 and te["max"] <= 1.0
    for s in per:
        if s["treated"]:
            assert s["tracking_rms_mm"] <= 0.3 and s["tracking_max_mm"] <= 1.0, s
    # sim_hw's truth: no tool ever entered another station's window, and each treated
    # (jet or spindle on) only inside its own.
    for k, (st, log) in enumerate(zip(stations, lr.station_logs, strict=True)):
        x = log.tool[: log.n, 0]
        for j, other in enumerate(stations):
            if j != k:
                inside = (x > other.window_start_x_mm) & (x < other.window_end_x_mm)
                assert not inside.any(), (st.name, other.name)
        on = log.jet[: log.n] | log.spindle[: log.n]
        if k < 3:
            assert on.any(), st.name
        xs = x[on]
        if xs.size:
            assert np.all((xs >= st.window_start_x_mm) & (xs <= st.window_end_x_mm)), st.name


def test_a_one_station_cell_and_the_shipped_cell_on_the_same_seed(tmp_path: Path) -> None:
    """The four stations remove what the one gantry had to leave (same objects)."""
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    reps = {}
    for name in ("cell-one-gantry.yaml", "cell.yaml"):
        cell = load_cell(ROOT / "config" / name)
        lr = LockstepRun(
            cell, recipe, 14, 11, tmp_path / name, gap_mm=(40.0, 120.0), write_files=False
        )
        reps[name] = lr.run().report
    one, four = reps["cell-one-gantry.yaml"], reps["cell.yaml"]
    assert one["defects"]["true"] == four["defects"]["true"]
    assert four["defects"]["removed"] > one["defects"]["removed"]
    assert one["objects_diverted"]["truth"] > four["objects_diverted"]["truth"]
    assert one["objects_shipped_defective"] == four["objects_shipped_defective"] == 0


def test_the_four_station_trace_is_the_same_run_to_run(tmp_path: Path) -> None:
    cell = load_cell(ROOT / "config" / "cell.yaml")
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    shas = []
    for k in range(2):
        lr = LockstepRun(cell, recipe, 6, 21, tmp_path / str(k), gap_mm=(40.0, 120.0))
        res = lr.run()
        assert res.report["defects"]["treated"] > 0
        shas.append(res.trace_sha256)
    assert shas[0] == shas[1]
