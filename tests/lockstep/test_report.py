"""The run report: ``controller simulate`` draws it, ``controller report DIR`` redraws it
from the folder alone, and what the plots show is what the records and the trace hold."""

from __future__ import annotations

import base64
import json
import shutil
import sqlite3
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from matplotlib.collections import PolyCollection
from matplotlib.patches import Rectangle

from harness import report as rp
from harness.cli import main

ROOT = Path(__file__).resolve().parents[2]
FILES = [*rp.PLOTS, rp.HTML]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, dict]:  # type: ignore[type-arg]
    """A short simulate (its own plots checked, then removed), then ``controller report``."""
    out = tmp_path_factory.mktemp("report") / "run"
    argv = ["simulate", "--objects", "6", "--seed", "1", "--vision", "oracle", "--quiet"]
    argv += ["--cell", str(ROOT / "config/cell-one-gantry.yaml")]
    argv += ["--recipe", str(ROOT / "config/recipes/potato.yaml"), "--out", str(out)]
    assert main(argv) == 0
    written_by_simulate = {name: (out / name).is_file() for name in FILES}
    for old in ("tool_vs_belt.png", "tracking_error_hist.png", "cycle_hist.png"):
        assert not (out / old).exists()
    for name in FILES:
        (out / name).unlink(missing_ok=True)
    assert main(["report", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    return out, report, written_by_simulate


def _records(out: Path, sql: str) -> list[tuple]:  # type: ignore[type-arg]
    con = sqlite3.connect(out / rp.RECORDS)
    try:
        return con.execute(sql).fetchall()
    finally:
        con.close()


def test_simulate_and_report_write_every_file(run_dir) -> None:  # type: ignore[no-untyped-def]
    out, report, by_simulate = run_dir
    assert all(by_simulate.values()), by_simulate
    for name in FILES:
        assert (out / name).stat().st_size > 1000, name
    assert report["plots"] == FILES
    assert (out / rp.RUN_DATA).is_file()


def test_page_holds_the_numbers_and_every_image(run_dir) -> None:  # type: ignore[no-untyped-def]
    out, report, _ = run_dir
    page = (out / rp.HTML).read_text()
    te = report["tracking_error_mm"]
    d = report["defects"]
    for number in (
        f"{report['objects']} of {report['objects_generated']} generated",
        f"{d['treated']} treated, {d['missed']} missed",
        f"max {te['max']} over {te['samples']} samples",
        f"{report['cycle']['cycles']} of 2000 us",
        report["trace_sha256"],
        f"{report['bus_load_pct']} %",
    ):
        assert str(number) in page, number
    for name in rp.PLOTS:
        assert f'data-file="{name}"' in page and f'href="{name}"' in page
        data = base64.b64encode((out / name).read_bytes()).decode("ascii")
        assert f"data:image/png;base64,{data}" in page, name


def test_outcome_strip_has_one_entry_per_object_with_the_records_counts(run_dir) -> None:  # type: ignore[no-untyped-def]
    out, report, _ = run_dir
    run = rp.load_run(out)
    fig = rp.draw_object_outcomes(run)
    ax = fig.axes[0]
    cells = [p for p in ax.patches if isinstance(p, Rectangle)]
    rows = _records(
        out, "SELECT object_id, status, flags, defects_treated, defects_missed FROM objects"
    )
    assert len(cells) == len(rows) == report["objects"]
    outcomes = rp.object_outcomes(run)
    assert sorted(outcomes) == sorted(r[0] for r in rows)
    # the objects table's own counters say the same
    want = Counter(
        "diverted"
        if "diverted" in (flags or "")
        else "uninspected"
        if status != "done"
        else "missed"
        if missed
        else "treated"
        if treated
        else "clean"
        for _oid, status, flags, treated, missed in rows
    )
    assert Counter(k for k, _ in outcomes.values()) == want
    colours = Counter(tuple(np.round(c.get_facecolor(), 3)) for c in cells)
    from matplotlib.colors import to_rgba

    assert colours == Counter(
        {tuple(np.round(to_rgba(rp.OUTCOME_COLOURS[k]), 3)): n for k, n in want.items()}
    )
    # a missed object shows the reasons of its missed defect records
    for oid, (kind, why) in outcomes.items():
        if kind == "missed":
            codes = _records(
                out, f"SELECT reason FROM defects WHERE object_id = {oid} AND outcome = 'missed'"
            )
            assert why == ", ".join(sorted({r[0].split(":")[0] for r in codes}))
            assert why in [t.get_text() for t in ax.texts]
    # seed 1: one infeasible; the shipped recipe diverts its object, with the reasons
    assert sum(k in ("missed", "diverted") for k, _ in outcomes.values()) >= 1
    for oid, (kind, why) in outcomes.items():
        if kind == "diverted" and why:
            assert why in [t.get_text() for t in ax.texts], (oid, why)


def test_tracking_error_plot_has_the_target_and_the_reported_samples(run_dir) -> None:  # type: ignore[no-untyped-def]
    out, report, _ = run_dir
    run = rp.load_run(out)
    assert run.target_mm == 1.0
    fig = rp.draw_tracking_error(run)
    ax = fig.axes[0]
    flat = [
        ln for ln in ax.lines if np.allclose(ln.get_ydata(), 1.0) and list(ln.get_xdata()) == [0, 1]
    ]
    assert len(flat) == 1 and flat[0].get_linestyle() == "--"
    points = [ln for ln in ax.lines if ln.get_marker() == "."]
    ys = np.concatenate([np.asarray(ln.get_ydata(), dtype=float) for ln in points])
    te = report["tracking_error_mm"]
    assert ys.size == te["samples"] > 100
    assert round(float(ys.max()), 4) == pytest.approx(te["max"], abs=2e-4)


def test_timeline_shows_the_recorded_states(run_dir) -> None:  # type: ignore[no-untyped-def]
    out, report, _ = run_dir
    run = rp.load_run(out)
    assert run.transitions_timed  # run times from run_data.json, matched to the records
    texts = [
        r[0] for r in _records(out, "SELECT text FROM events WHERE kind = 'transition' ORDER BY id")
    ]
    recorded = [texts[0].split(" -> ")[0]] + [t.split(" -> ")[1].split(":")[0] for t in texts]
    fig = rp.draw_state_timeline(run)
    ax = fig.axes[0]
    bars = [c for c in ax.collections if isinstance(c, PolyCollection)]
    labels = [t.get_text() for t in ax.get_yticklabels()]
    drawn = []
    for bar in bars:  # one collection per state, a rectangle per interval
        for path in bar.get_paths():
            row = round(float(path.vertices[:, 1].mean()))
            drawn.append((float(path.vertices[:, 0].min()), labels[row]))
            assert bar.get_label() == labels[row]
    # every interval drawn, where the run times of run_data.json put it
    starts = [min(0.0, run.transitions[0][0])] + [t for t, *_ in run.transitions]
    want = sorted(zip(starts, recorded, strict=True))
    assert [s for _, s in sorted(drawn)] == [s for _, s in want]
    assert [t for t, _ in sorted(drawn)] == pytest.approx([t for t, _ in want], abs=1e-6)
    assert [s for s, _a, _b in rp.state_intervals(run)] == recorded
    assert recorded[-1] == report["final_state"]
    assert set(labels) == set(recorded)


def test_tool_position_is_the_trace_and_shows_the_objects(run_dir) -> None:  # type: ignore[no-untyped-def]
    out, _report, _ = run_dir
    run = rp.load_run(out)
    fig = rp.draw_tool_position(run)
    x_ax = fig.axes[0]
    assert [a.get_ylabel() for a in fig.axes] == ["x in M (mm)", "y in M (mm)", "z in M (mm)"]
    labels = {ln.get_label() for ln in x_ax.lines}
    assert {"commanded (RPDO target)", "actual (TPDO)"} <= labels
    ids = {t.get_text() for t in x_ax.texts if t.get_text().startswith("#")}
    assert ids == {f"#{r[0]}" for r in _records(out, "SELECT object_id FROM objects")}
    # the actual x after production is the drives' TPDO: within the axis range of the cell
    act = run.axes["x"].act_mm[run.axes["x"].act_t > 0]
    assert act.min() >= 400.0 and act.max() <= 1100.0
    assert "whole run: 0.00-" in fig.get_suptitle()
    z = rp.draw_tool_position_treatment(run)
    assert "one treatment" in z.get_suptitle() and "object #" in z.get_suptitle()


def test_defect_maps_show_the_recorded_defects_of_each_treated_object(run_dir) -> None:  # type: ignore[no-untyped-def]
    out, _report, _ = run_dir
    run = rp.load_run(out)
    treated = sorted(
        {r[0] for r in _records(out, "SELECT object_id FROM defects WHERE outcome != 'ignored'")}
    )
    assert treated == rp.treated_objects(run) and treated
    fig = rp.draw_defect_maps(run)
    maps = [ax for ax in fig.axes if ax.get_title()]
    assert [ax.get_title().split(":")[0] for ax in maps] == [f"object #{i}" for i in treated]
    for oid, ax in zip(treated, maps, strict=True):
        rows = _records(out, f"SELECT x_mm, y_mm, outcome FROM defects WHERE object_id = {oid}")
        dots = [ln for ln in ax.lines if ln.get_marker() == "o"]
        assert sorted((ln.get_xdata()[0], ln.get_ydata()[0]) for ln in dots) == sorted(
            (x, y) for x, y, _ in rows
        )
        assert ax.patches  # its outline as inspected, from run_data.json


def test_planned_path_and_scan_plot(run_dir) -> None:  # type: ignore[no-untyped-def]
    out, _report, _ = run_dir
    run = rp.load_run(out)
    plan = run.data["plan"] if run.data else None
    assert plan and plan["corners_b"] and plan["solid"]
    fig = rp.draw_planned_path(run)
    path = next(ln for ln in fig.axes[0].lines if ln.get_label() == "planned path")
    assert len(path.get_xdata()) == 1 + len(plan["corners_b"])
    scan = rp.draw_scan_work_time(run)
    assert "not lateness" in scan.get_suptitle()
    assert scan.axes[1].get_xlabel() == "wall-clock work of one scan (ms)"


def test_report_without_run_data_still_draws(run_dir, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A folder of records and trace only (e.g. from ``controller run``)."""
    out, _report, _ = run_dir
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in (rp.RECORDS, rp.TRACE):
        shutil.copy(out / name, bare / name)
    code = main(["report", str(bare), "--cell", str(ROOT / "config/cell-one-gantry.yaml")])
    assert code == 0
    page = (bare / rp.HTML).read_text()
    assert f"{rp.RUN_DATA} absent" in page
    run = rp.load_run(bare, ROOT / "config/cell-one-gantry.yaml")
    assert not run.transitions_timed and run.transitions


def test_a_folder_without_records_or_trace_exits_2_naming_the_file(  # type: ignore[no-untyped-def]
    run_dir, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, _report, _ = run_dir
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["report", str(empty)]) == 2
    assert f"{empty / rp.RECORDS}: no production records" in capsys.readouterr().err
    shutil.copy(out / rp.RECORDS, empty / rp.RECORDS)
    assert main(["report", str(empty)]) == 2
    assert f"{empty / rp.TRACE}: no CAN trace" in capsys.readouterr().err
    (empty / rp.RECORDS).write_bytes(b"not a database" * 100)
    assert main(["report", str(empty)]) == 2
    assert f"{empty / rp.RECORDS}: cannot read the production records" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "nowhere")]) == 2
    assert "nowhere: no such folder" in capsys.readouterr().err
    assert not (empty / rp.HTML).exists()
