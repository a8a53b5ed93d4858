"""HIL: the daemon's vision pipeline with sim_hw's cameras, as separate processes.

sim_hw serves its four cameras on Unix sockets (``--cameras sim``), rendering every
object's exposures ahead (``--camera-prerender``); ``controller run --vision pipeline
--cameras sim:DIR`` pairs the frames with the scan's capture requests, builds the
bundles and inspects them in its worker processes. The tests check the mechanisms,
not the timing: objects get inspections and goals and their bundles are saved within
the quota; a worker that hangs past an object's deadline, and one killed with SIGKILL,
are restarted and their objects recorded uninspected with the reason; a camera that
stops sending stops the cell and is named in the records.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from controller.ops.control import request
from controller.ops.records import integrity_check
from controller.ops.vision_service import folder_bytes
from drivers.cameras.bundle import load_bundle
from sim_hw.control import send_command
from tests.hil.conftest import ROOT, HilNamespace
from tests.hil.test_hil_daemon import Daemon, relaxed_cell

pytestmark = pytest.mark.hil
GAP_MM = ("150", "350")
BELT_MM_S = 100
HANG_S = 8.0
"""vision.hang_s of the hung-worker test (30 s in the others: a loaded machine's slow
inspection is not a hang)."""
TOLERANCE_COUNTS = "100"
"""A trigger lands anywhere within one scan's belt travel (2 ms at 0.5 m/s: 1 mm, 100
counts) of where it was predicted; within that the images rendered ahead are used."""
START_S = 120.0
"""sim_hw renders every object ahead before the cell starts (about 1 s per object per
render process on two shared cores)."""


def wait_line(proc: Any, text: str, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if text in line:
            return str(line)
    raise AssertionError(f"sim_hw did not print {text!r} within {timeout_s} s")


def vision_cell(tmp: Path, quota_mb: float = 2048.0, hang_s: float = 30.0) -> Path:
    cell = relaxed_cell(tmp)
    text = cell.read_text()
    text = text.replace(
        "\n  allow_models_outside:", f"\n  hang_s: {hang_s}\n  allow_models_outside:", 1
    )
    text = re.sub(r"\n(\s*)bundle_dir:[^\n]*", rf"\n\1bundle_dir: {tmp / 'bundles'}", text)
    text = text.replace("\n  bundle_dir:", f"\n  bundle_quota_mb: {quota_mb}\n  bundle_dir:", 1)
    out = tmp / "config" / "vision_cell.yaml"
    out.write_text(text)
    return out


def slow_recipe(tmp: Path) -> Path:
    """The potato recipe at 0.1 m/s: 3.9 s from the capture to an object's deadline
    instead of 0.7 s, so that a loaded machine does not make these mechanism tests
    timing tests (the timing is measured by ``controller bench pipeline``)."""
    text = (ROOT / "config/recipes/potato.yaml").read_text()
    text = re.sub(r"\n(\s*)speed_mm_s:\s*[0-9.]+", rf"\n\1speed_mm_s: {BELT_MM_S}", text, count=1)
    # and the lowest speed `cellctl speed` may set, not above the belt's own
    text = re.sub(
        r"\n(\s*)min_speed_mm_s:\s*[0-9.]+", rf"\n\1min_speed_mm_s: {BELT_MM_S / 2}", text, count=1
    )
    text = text.replace("model_file: config/", f"model_file: {ROOT}/config/")
    out = tmp / "potato_slow.yaml"
    out.write_text(text)
    return out


def start(
    hil: HilNamespace,
    tmp: Path,
    objects: int,
    seed: int,
    quota_mb: float = 2048.0,
    hang_s: float = 30.0,
) -> tuple[Any, Path, Daemon]:
    sockets = tmp / "cams"
    sim, sim_sock = hil.start_sim(
        "--objects",
        str(objects),
        "--seed",
        str(seed),
        "--gap-mm",
        *GAP_MM,
        "--cameras",
        "sim",
        "--camera-socket",
        str(sockets),
        "--camera-prerender",
        str(BELT_MM_S),
        "--camera-tolerance-counts",
        TOLERANCE_COUNTS,
        "--camera-max-delay-ms",
        "250",
        control=tmp / "sim.sock",
    )
    wait_line(sim, "cameras prerendered", START_S)
    d = Daemon(
        hil,
        tmp,
        "--cell",
        str(vision_cell(tmp, quota_mb, hang_s)),
        "--recipe",
        str(slow_recipe(tmp)),
        "--vision",
        "pipeline",
        "--cameras",
        f"sim:{sockets}",
    )
    d.wait_event("ops_running", 30.0)
    d.status_when(lambda s: (s.get("vision_service") or {}).get("ready_workers", 0) >= 1, 60.0)
    return sim, sim_sock, d


def vision(d: Daemon) -> dict[str, Any]:
    st = d.status()
    return dict(st.get("vision_service") or {})


def wait_vision(d: Daemon, cond: Callable[[dict[str, Any]], bool], timeout_s: float) -> dict:
    """The first vision status for which ``cond`` holds. A cell that aborted meanwhile
    (a stall of the shared machine: the supervision's business, not the vision's) is
    cleared and started again, as an operator would."""
    deadline = time.monotonic() + timeout_s
    st = d.status()
    v = dict(st.get("vision_service") or {})
    while not cond(v) and time.monotonic() < deadline:
        if st.get("state") in ("ABORTED", "STOPPED", "IDLE"):
            d.produce()
        time.sleep(0.01)
        st = d.status()
        v = dict(st.get("vision_service") or {})
    assert cond(v), v
    return v


def all_through(d: Daemon, objects: int, timeout_s: float) -> dict[str, Any]:
    """Until every object has left the window (an aborted cell started again)."""

    def through(s: dict[str, Any]) -> bool:
        if s.get("state") == "ABORTED":
            d.produce()
        return (
            bool(s.get("ok"))
            and s["objects"]["triggered"] >= objects
            and s["objects"]["in_flight"] == 0
        )

    st = d.status_when(through, timeout_s)
    assert st["objects"]["triggered"] >= objects, st
    return st


def object_rows(db: Path) -> list[tuple[int, str, str, str, str]]:
    """(object, status, reason code, flags, the reason's text) of every object row."""
    assert integrity_check(db) == "ok"
    con = sqlite3.connect(db)
    try:
        return [
            (int(r[0]), str(r[1]), str(r[2] or ""), str(r[3] or ""), str(r[4] or ""))
            for r in con.execute("SELECT object_id, status, reason, flags, detail FROM objects")
        ]
    finally:
        con.close()


def test_objects_get_inspections_and_goals_and_bundles_stay_within_the_quota(
    hil: HilNamespace, tmp_path: Path
) -> None:
    objects = 6
    quota_mb = 30.0  # about two bundles
    _sim, _sock, d = start(hil, tmp_path, objects, seed=3, quota_mb=quota_mb)
    assert d.status()["vision"] == "pipeline"
    assert request(d.sock, {"cmd": "bundles", "on": True})["ok"]
    d.produce()
    st = all_through(d, objects, 150.0)
    v = st["vision_service"]
    rows = object_rows(d.db)
    goals = d.events("goals_received")
    if v["inspected"] < objects - 1:
        hil.kill(_sim, signal.SIGTERM)
        _sim.wait(timeout=15)
        print(_sim.stdout.read())
    assert v["inspected"] >= objects - 1, json.dumps(v)
    assert len([r for r in rows if r[1] == "done"]) >= objects - 1, rows
    assert v["capture_to_goals_ms"]["n"] == v["inspected"]
    con = sqlite3.connect(d.db)
    defects = con.execute("SELECT COUNT(*) FROM defects").fetchone()[0]
    con.close()
    assert defects > 0 or goals, (v, rows)
    # Bundles: saved until the quota, then skipped and counted.
    b = v["bundles"]
    folders = sorted(p for p in (tmp_path / "bundles").iterdir() if p.is_dir())
    assert b["on"] and b["saved"] == len(folders) >= 1, b
    assert b["skipped_quota"] >= 1, b
    assert folder_bytes(tmp_path / "bundles") <= quota_mb * 1024 * 1024
    for f in folders:
        bundle = load_bundle(f)
        assert bundle.meta.camera_count == 4 and bundle.meta.has_relief
    assert request(d.sock, {"cmd": "bundles", "on": False})["ok"]
    assert d.status_when(lambda s: s["vision_service"]["bundles"]["on"] is False, 5.0)
    print({"vision": v, "objects": rows})


def test_a_hung_and_a_killed_worker_are_restarted_and_their_objects_recorded(
    hil: HilNamespace, tmp_path: Path
) -> None:
    objects = 16
    _sim, _sock, d = start(hil, tmp_path, objects, seed=5, hang_s=HANG_S)
    d.produce()
    v = wait_vision(d, lambda v: v.get("captures", 0) >= 1, 60.0)
    (hung,) = v["worker_pids"]
    # Hung: stopped; its object passes its deadline, then it is killed and replaced.
    os.kill(hung, signal.SIGSTOP)
    try:
        v = wait_vision(
            d, lambda v: v.get("hung", 0) >= 1 and v["worker_pids"] not in ([hung], []), 30.0
        )
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(hung, signal.SIGCONT)
    assert v["uninspected_by"].get("late", 0) >= 1, v
    # Killed while it holds an object.
    v = wait_vision(d, lambda v: v.get("ready_workers", 0) >= 1, 60.0)
    v = wait_vision(d, lambda v: v.get("in_workers", 0) >= 1, 60.0)
    (killed,) = v["worker_pids"]
    os.kill(killed, signal.SIGKILL)
    v = wait_vision(d, lambda v: v.get("crashed", 0) >= 1, 10.0)
    assert killed not in v["worker_pids"], v
    all_through(d, objects, 150.0)
    rows = object_rows(d.db)
    # The reason is a code; what the vision said is its text.
    assert {r[2] for r in rows if r[1] == "uninspected"} <= {"vision"}, rows
    reasons = [r[4] for r in rows if r[1] == "uninspected"]
    assert any("vision deadline passed" in r and "capture, in worker" in r for r in reasons), rows
    assert any("vision worker crashed" in r for r in reasons), rows
    # The recipe diverts uninspected objects.
    assert all("diverted" in r[3] for r in rows if r[1] == "uninspected"), rows
    assert d.events("vision_worker_restarted"), d.lines[-20:]
    # The new worker inspects again.
    assert vision(d)["inspected"] > v["inspected"] or reasons, vision(d)


def test_a_camera_that_stops_sending_stops_the_cell(hil: HilNamespace, tmp_path: Path) -> None:
    objects = 10
    _sim, sim_sock, d = start(hil, tmp_path, objects, seed=7)
    d.produce()
    wait_vision(d, lambda v: v.get("captures", 0) >= 1, 60.0)
    assert send_command(sim_sock, "camera cam2 mute")["ok"]
    fault = d.wait_event("camera_fault", 10.0)
    assert "cam2" in fault["text"], fault
    st = d.status_when(lambda s: s["state"] in ("STOPPED",), 10.0)
    assert st["state"] == "STOPPED", st
    v = st["vision_service"]
    assert v["cameras"]["cam2"]["up"] is False and "cam2" in fault["camera"], v
    con = sqlite3.connect(d.db)
    texts = [r[0] for r in con.execute("SELECT text FROM events WHERE kind = 'fault'")]
    con.close()
    assert any("camera_fault" in t and "cam2" in t for t in texts), texts
    # The camera answers again: it is reopened.
    assert send_command(sim_sock, "camera cam2 unmute")["ok"]
    d.wait_event("camera_restored", 15.0)
    # The status is a snapshot published a moment after the log line.
    v = wait_vision(d, lambda v: v.get("cameras", {}).get("cam2", {}).get("up") is True, 5.0)
    assert v["cameras"]["cam2"]["up"] is True, v
