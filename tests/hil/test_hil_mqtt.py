"""HIL: the daemon (`controller run`) with sim_hw, as separate processes in a private
network namespace, publishes a 60-object production run to Debian's mosquitto (in the
same namespace, on its loopback); the broker is stopped and started again in the
middle of the run, and later the daemon restarts while the broker is away. A second
lane (a lockstep run, its own process) publishes into the same broker. ``controller
plant`` (its own process) aggregates both: its database equals the records of both
lanes, object by object and defect by defect, and nothing is counted twice."""

from __future__ import annotations

import json
import signal
import sqlite3
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from controller.ops.control import request
from tests.hil.conftest import PYTHON, ROOT, HilNamespace
from tests.hil.test_hil_daemon import Daemon, relaxed_cell
from tests.mqtt_broker import Mosquitto, need_mosquitto

pytestmark = pytest.mark.hil
PORT = 18830
PREFIX = "plant/line1"
OBJECTS = 60


class MqttDaemon(Daemon):
    """``controller run`` with the cell file's ``mqtt`` section pointing at the broker."""

    def __init__(self, hil: HilNamespace, tmp: Path, cell: Path, *extra: str, name: str) -> None:
        self.sock = tmp / "ctl.sock"
        self.db = tmp / "production.sqlite"
        self.lines: list[dict[str, Any]] = []
        self.proc = hil.spawn(
            [
                PYTHON, "-m", "harness.cli", "run", "--cell", str(cell),
                "--recipe", str(ROOT / "config/recipes/potato.yaml"), *hil.bus_args,
                "--socket", str(self.sock), "--records", str(self.db),
                "--log-format", "json", *extra,
            ],
            name=name,
        )  # fmt: skip
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()


def mqtt_cell(tmp: Path) -> Path:
    cell = relaxed_cell(tmp)
    with cell.open("a") as f:
        f.write(
            "\nmqtt:\n"
            "  host: 127.0.0.1\n"
            f"  port: {PORT}\n"
            "  lane: lane-a\n"
            f"  topic_prefix: {PREFIX}\n"
            "  counters_period_s: 1.0\n"
        )
    return cell


def rows(db: Path, sql: str, *params: Any) -> list[tuple[Any, ...]]:
    con = sqlite3.connect(db, timeout=5.0)
    try:
        return con.execute(sql, params).fetchall()
    finally:
        con.close()


def wait(cond: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


OBJ_SQL = (
    "SELECT object_id, {result}, lot, shift, operator, defects_seen, defects_treated,"
    " defects_missed FROM objects WHERE {where} ORDER BY 1"
)
DEF_SQL = (
    "SELECT object_id, defect_id, class, outcome, reason, radius_mm, area_mm2, confidence"
    " FROM defects WHERE {where} ORDER BY 1, 2"
)


def test_a_daemon_publishes_through_a_broker_restart_and_the_plant_equals_the_records(
    hil: HilNamespace, tmp_path: Path
) -> None:
    need_mosquitto()

    def ready(port: int) -> bool:
        probe = f"exec 3<>/dev/tcp/127.0.0.1/{port}"
        return (
            subprocess.run(
                hil._enter(["bash", "-c", probe]), capture_output=True, check=False
            ).returncode
            == 0
        )

    broker = Mosquitto(tmp_path / "broker", PORT, spawn=hil.spawn, ready=ready).start()
    plant_db = tmp_path / "plant.sqlite"
    plant = hil.spawn(
        [PYTHON, "-m", "harness.cli", "plant", "--broker", f"127.0.0.1:{PORT}", "--prefix",
         PREFIX, "--db", str(plant_db), "--json"],
        name="plant", rt_priority=None,
    )  # fmt: skip
    cam = tmp_path / "cam"
    hil.start_sim(
        "--objects", str(OBJECTS), "--seed", "5", "--gap-mm", "150", "300",
        "--camera-dir", str(cam), control=tmp_path / "sim.sock",
    )  # fmt: skip
    cell = mqtt_cell(tmp_path)
    d = MqttDaemon(hil, tmp_path, cell, "--vision", "oracle", "--camera-dir", str(cam),
                   name="controller")  # fmt: skip
    d.wait_event("running", 30.0)
    wait(lambda: (d.status().get("mqtt") or {}).get("connected") is True, 20.0, "MQTT")
    reply = request(d.sock, {"cmd": "set", "lot": "L-HIL-7", "shift": "A", "operator": "ann"})
    assert reply["ok"] and reply["quality"]["lot"] == "L-HIL-7", reply
    d.produce()

    # A third of the way through the run the broker goes away for three seconds.
    def producing(st: dict[str, Any]) -> dict[str, Any]:
        """As the operator at the line: a cell that a loaded machine made abort (lost
        scans, a silent bus) is cleared, reset and started again; the records and the
        messages must agree whatever the cell did."""
        step = {"ABORTED": "clear", "STOPPED": "reset", "IDLE": "start"}.get(str(st.get("state")))
        if step is not None:
            request(d.sock, {"cmd": step}, timeout_s=2.0)
        return st

    wait(lambda: producing(d.status())["objects"]["triggered"] >= OBJECTS // 3, 180.0, "a third")
    before = d.status()["mqtt"]
    broker.stop()
    t_down = time.monotonic()
    outage: dict[str, Any] = {"queued_max": 0, "oldest_max": 0.0}
    while time.monotonic() - t_down < 3.0:
        m = d.status()["mqtt"]
        outage["queued_max"] = max(outage["queued_max"], m["queued"])
        outage["oldest_max"] = max(outage["oldest_max"], m["oldest_queued_s"] or 0.0)
        outage["seen_down"] = outage.get("seen_down", False) or not m["connected"]
        time.sleep(0.2)
    triggered_at_restart = d.status()["objects"]["triggered"]
    broker.start()
    assert outage["seen_down"], outage
    assert outage["queued_max"] > 0 and outage["oldest_max"] > 0, outage
    assert triggered_at_restart < OBJECTS  # the run went on through the outage

    def all_through() -> bool:
        st = producing(d.status())
        return bool(st["objects"]["triggered"] >= OBJECTS and st["objects"]["in_flight"] == 0)

    wait(all_through, 300.0, f"{OBJECTS} objects")
    wait(lambda: d.status()["mqtt"]["queued"] == 0, 30.0, "the queue to empty")
    after = d.status()["mqtt"]
    assert after["connects"] >= 2 and after["dropped"] == 0, after

    # The daemon stops while the broker is away: the stop's state changes wait on disk
    # and go out after the next start.
    broker.stop()
    hil.kill(d.proc, signal.SIGTERM)
    assert d.proc.wait(timeout=10.0) == 0, hil.stderr("controller")
    left = rows(tmp_path / "mqtt-outbox.sqlite", "SELECT count(*) FROM messages")[0][0]
    assert left > 0  # at least STOPPING and STOPPED
    broker.start()
    d2 = MqttDaemon(hil, tmp_path, cell, "--vision", "none", name="controller2")
    d2.wait_event("running", 30.0)
    wait(lambda: (d2.status().get("mqtt") or {}).get("queued") == 0, 30.0, "the old queue")
    assert d2.status()["quality"]["lot"] == "L-HIL-7"  # kept across the restart

    # The second lane: a lockstep run in its own process, into the same broker.
    lane_b = hil.spawn(
        [PYTHON, "-m", "tests.mqtt_lane", "--port", str(PORT), "--lane", "lane-b", "--prefix",
         PREFIX, "--objects", "20", "--seed", "12", "--out", str(tmp_path / "lane-b"),
         "--lot", "LB-3"],
        name="lane_b", rt_priority=None,
    )  # fmt: skip
    assert lane_b.wait(timeout=240.0) == 0, hil.stderr("lane_b")
    assert lane_b.stdout is not None
    summary_b = json.loads(lane_b.stdout.read().strip().splitlines()[-1])

    rec_a = rows(d.db, OBJ_SQL.format(result="status", where="run_id = 1"))
    rec_b = rows(tmp_path / "lane-b" / "production.sqlite",
                 OBJ_SQL.format(result="status", where="run_id = ?"), summary_b["run"])  # fmt: skip
    assert len(rec_a) == OBJECTS and len(rec_b) == 20
    assert all(r[2:5] == ("L-HIL-7", "A", "ann") for r in rec_a)

    def plant_count() -> int:
        return int(rows(plant_db, "SELECT count(*) FROM objects")[0][0]) if plant_db.exists() else 0

    wait(lambda: plant_count() >= OBJECTS + 20, 60.0, "the plant to have every object")
    hil.kill(plant, signal.SIGTERM)
    assert plant.wait(timeout=20.0) == 0, hil.stderr("plant")
    assert plant.stdout is not None
    report = json.loads(plant.stdout.read())

    got_a = rows(plant_db, OBJ_SQL.format(result="result", where="lane = 'lane-a' AND run = 1"))
    got_b = rows(plant_db, OBJ_SQL.format(result="result", where="lane = 'lane-b'"))
    assert got_a == rec_a
    assert got_b == rec_b
    assert rows(plant_db, DEF_SQL.format(where="lane = 'lane-a'")) == rows(
        d.db, DEF_SQL.format(where="run_id = 1")
    )
    assert rows(plant_db, DEF_SQL.format(where="lane = 'lane-b'")) == rows(
        tmp_path / "lane-b" / "production.sqlite", DEF_SQL.format(where="run_id = 1")
    )
    # The stop of the first run reached the plant after the daemon's restart.
    states = [s for (s,) in rows(plant_db, "SELECT state FROM states WHERE lane = 'lane-a'"
                                 " AND run = 1 ORDER BY time_s")]  # fmt: skip
    assert states[-1] == "STOPPED", states
    lane_a = report["lanes"]["lane-a"]
    treated = rows(d.db, "SELECT count(*) FROM defects WHERE run_id = 1 AND outcome = 'treated'")
    assert lane_a["objects"] == OBJECTS and lane_a["removed"] == treated[0][0]
    assert report["total"]["objects"] == OBJECTS + 20
    assert lane_a["availability"] is not None and lane_a["performance"] is not None
    print(
        f"broker outage 3 s at object {triggered_at_restart}/{OBJECTS}: up to"
        f" {outage['queued_max']} messages queued (oldest {outage['oldest_max']:.1f} s),"
        f" {after['published']} acknowledged in the run, {before['published']} before the"
        f" outage; plant: {len(got_a)}/{len(rec_a)} objects of lane a,"
        f" {len(got_b)}/{len(rec_b)} of lane b, duplicates {report['total']['duplicates']}"
    )
