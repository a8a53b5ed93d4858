"""MQTT without a broker: the cell file's mqtt keys, the messages made from committed
records, the store-and-forward queue on disk, the quality context by command, and the
plant's store (once per key) and its OEE arithmetic. The broker tests are in
tests/lockstep/test_mqtt_lanes.py and tests/hil/test_hil_mqtt.py."""

from __future__ import annotations

import argparse
import json
import re
import sqlite3
from pathlib import Path
from typing import Any

import pytest
import yaml

from controller.cell.events import CellEvent, EventKind, MissReason
from controller.configuration.cell import load_cell
from controller.configuration.schema import ConfigError
from controller.goals import DefectGoal, InspectionStatus, ObjectInspection, Treatment
from controller.ops import cellctl, plant
from controller.ops.control import CommandName, RequestError, parse_request
from controller.ops.mqtt import (
    MessageMaker,
    MqttConfigError,
    MqttSettings,
    Outbox,
    reconcile,
    settings_from_cell,
)
from controller.ops.plant import PlantError, PlantStore, format_report, oee, state_times
from controller.ops.records import (
    DefectOutcome,
    DefectRecord,
    EventRecord,
    ObjectRecord,
    ObjectStatus,
    RecordWriter,
    latest_context,
)
from controller.ops.records_bridge import RecordsBridge
from tests.mqtt_broker import free_port
from tests.unit.test_config_cell import SHOWN, cell_data, make_project

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "operations.md"
SETTINGS = MqttSettings("127.0.0.1", 1883, "cell-a", "a", "plant/line1")


def doc_fields(heading: str) -> list[str]:
    """The field names of a payload table in docs/operations.md, "MQTT"."""
    text = DOC.read_text()
    sec = text[text.index("\n## MQTT\n") :]
    sec = sec[: sec.find("\n## ", 5)]
    m = re.search(rf"^#### {re.escape(heading)}\n(.*?)(?=^###|\Z)", sec, re.S | re.M)
    assert m, heading
    names: list[str] = []
    for cell in re.findall(r"^\| (`[\w.\[\]]+`(?:, `[\w.\[\]]+`)*) \|", m.group(1), re.M):
        names += re.findall(r"`([\w.\[\]]+)`", cell)
    return names


# -- the cell file ------------------------------------------------------------------------


def test_mqtt_keys_are_checked_and_errors_name_the_key(tmp_path: Path) -> None:
    cell_file = make_project(tmp_path) / "config" / "cell-one-gantry.yaml"
    data = cell_data(cell_file)
    data["mqtt"] = {
        "host": "bad host!",
        "port": 0,
        "topic_prefix": "plant/+/x",
        "lane": "a/b",
        "client_id": "x" * 80,
        "key_file": "k.pem",
    }
    cell_file.write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(ConfigError) as err:
        load_cell(cell_file, SHOWN)
    text = str(err.value)
    for key in ("mqtt.host", "mqtt.port", "mqtt.topic_prefix", "mqtt.lane", "mqtt.client_id"):
        assert key in text, (key, text)
    data["mqtt"] = {"host": "broker.plant.local", "key_file": "k.pem"}
    cell_file.write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(ConfigError) as err:
        load_cell(cell_file, SHOWN)
    assert "mqtt.cert_file" in str(err.value) and "mqtt.key_file" in str(err.value)


def test_credentials_come_from_the_file_the_cell_names(tmp_path: Path) -> None:
    cell_file = make_project(tmp_path) / "config" / "cell-one-gantry.yaml"
    data = cell_data(cell_file)
    data["mqtt"] = {"host": "10.1.2.3", "credentials_file": "config/mqtt.cred", "lane": "l1"}
    cell_file.write_text(yaml.safe_dump(data, sort_keys=False))
    cell = load_cell(cell_file, SHOWN)
    with pytest.raises(
        MqttConfigError, match=re.escape("mqtt.credentials_file = config/mqtt.cred")
    ):
        settings_from_cell(cell)
    (tmp_path / "config" / "mqtt.cred").write_text("nobody\n")
    with pytest.raises(MqttConfigError, match="USER:PASSWORD"):
        settings_from_cell(cell)
    (tmp_path / "config" / "mqtt.cred").write_text("cell1:s3cr:et\n")
    s = settings_from_cell(cell)
    assert (s.username, s.password, s.client_id, s.topic("object")) == (
        "cell1", "s3cr:et", "cell-l1", "cells/l1/object"
    )  # fmt: skip


# -- messages from committed records ---------------------------------------------------------


def test_an_object_message_has_the_documented_fields_and_its_defects() -> None:
    maker = MessageMaker(SETTINGS, lambda: 7)
    msgs = maker.messages(
        [
            ObjectRecord(3, "potato", ObjectStatus.IN_FLIGHT, 10.0, 1000, 100.0, lot="L1"),
            DefectRecord(3, 0, "dent", "mill", 1.0, 2.0, 3.0, DefectOutcome.TREATED,
                         time_s=101.0, radius_mm=2.5, area_mm2=19.6, confidence=0.8,
                         source="pipeline", bundle="20261222T060000-o000003-potato"),
            DefectRecord(3, 1, "dark_spot", "water_jet", 4.0, 5.0, 6.0, DefectOutcome.MISSED,
                         "infeasible", 101.5, "needs 1016 ms"),
            EventRecord(101.7, "transition", "WAIT -> APPROACH: defect 3/0"),
            EventRecord(101.9, "diverted", "defect missed", "missed", 3),
            ObjectRecord(3, "potato", ObjectStatus.DONE, 10.0, 1000, 100.0, 80.0,
                         ("diverted",), 2, 1, 1, 102.0, lot="L1", shift="B", operator="ann"),
        ]
    )  # fmt: skip
    assert [t for t, _, _ in msgs] == ["plant/line1/a/state", "plant/line1/a/object"]
    obj = json.loads(msgs[1][1])
    assert msgs[1][2] == (7, 3)
    assert sorted(obj) == sorted(f for f in doc_fields("`object`") if "." not in f)
    assert sorted(obj["defects"][0]) == sorted(
        f.split(".", 1)[1] for f in doc_fields("`object`") if f.startswith("defects[].")
    )
    assert (obj["lane"], obj["run"], obj["object_id"], obj["result"]) == ("a", 7, 3, "done")
    assert (obj["lot"], obj["shift"], obj["operator"], obj["diverted"]) == ("L1", "B", "ann", True)
    assert obj["divert_reasons"] == ["missed"]  # the code of its diverted event
    d0, d1 = obj["defects"]
    assert (d0["class"], d0["radius_mm"], d0["area_mm2"], d0["confidence"]) == (
        "dent", 2.5, 19.6, 0.8
    )  # fmt: skip
    assert (d0["outcome"], d0["treatment"], d0["bundle"]) == (
        "treated", "mill", "20261222T060000-o000003-potato"
    )  # fmt: skip
    assert (d1["outcome"], d1["reason"], d1["confidence"]) == ("missed", "infeasible", None)
    state = json.loads(msgs[0][1])
    assert sorted(state) == sorted(doc_fields("`state`"))
    assert (state["state"], state["packml"], state["previous"]) == ("APPROACH", "Execute", "WAIT")


def test_the_outbox_keeps_messages_until_acknowledged_across_a_restart(tmp_path: Path) -> None:
    path = tmp_path / "outbox.sqlite"
    box = Outbox(path, max_messages=3)
    assert box.put([("t/a/object", b"1", (1, 1)), ("t/a/object", b"2", (1, 2))]) == 2
    assert box.put([("t/a/state", b"3", None), ("t/a/object", b"4", (1, 3))]) == 1
    assert box.stats().dropped == 1
    first = box.after(0, 10)
    assert [p for _, _, p in first] == [b"1", b"2", b"3"]
    box.delete([first[0][0]])  # only the first was acknowledged
    box.close()
    again = Outbox(path, max_messages=3)  # the daemon restarted
    assert [p for _, _, p in again.after(0, 10)] == [b"2", b"3"]
    assert again.stats().queued == 2 and again.stats().oldest_queued_s is not None
    assert again.queued_keys(1) == {1, 2, 3}  # queued once (the full queue dropped 3)
    again.close()


def test_reconcile_queues_the_objects_a_run_closed_without_a_message(tmp_path: Path) -> None:
    db = tmp_path / "p.sqlite"
    with RecordWriter(db) as w:
        w.put(ObjectRecord(1, "potato", ObjectStatus.DONE, 0.0, 0, 100.0, left_at_s=101.0))
        w.put(DefectRecord(2, 0, "dent", "mill", 1, 2, 3, DefectOutcome.MISSED, "cell_stopped",
                           102.0, radius_mm=1.5))  # fmt: skip
        w.put(ObjectRecord(2, "potato", ObjectStatus.IN_FLIGHT, 0.0, 0, 100.5))
        # object 3 left diverted, committed, but its message was never queued (a kill)
        w.put(EventRecord(103.0, "diverted", "uninspected, defect missed", "uninspected,missed",
                          3))  # fmt: skip
        w.put(ObjectRecord(3, "potato", ObjectStatus.UNINSPECTED, 0.0, 0, 101.0,
                           flags=("diverted",), left_at_s=103.1))  # fmt: skip
        run = w.run_id
    box = Outbox(tmp_path / "o.sqlite")
    box.put([("cells/a/object", b"{}", (run, 1))])  # object 1's message went out live
    assert reconcile(db, run, SETTINGS, box) == 2  # object 2: closed as interrupted; 3
    sent = {p["object_id"]: p for p in (json.loads(m[2]) for m in box.after(0, 10)[1:])}
    payload = sent[2]
    assert (payload["object_id"], payload["result"], payload["reason"]) == (
        2, "interrupted", "daemon_stopped"
    )  # fmt: skip
    assert payload["defects"][0]["reason"] == "cell_stopped"
    assert payload["defects"][0]["radius_mm"] == 1.5
    assert (payload["diverted"], payload["divert_reasons"]) == (False, [])
    assert (sent[3]["diverted"], sent[3]["divert_reasons"]) == (True, ["uninspected", "missed"])
    assert reconcile(db, run, SETTINGS, box) == 0  # never twice
    box.close()


# -- the quality context ------------------------------------------------------------------------


def test_lot_shift_and_operator_are_set_by_command() -> None:
    cmd = parse_request(b'{"cmd": "set", "lot": "L-2026-12-22/A", "operator": "ann"}')
    assert cmd.name is CommandName.SET
    assert cmd.context == (("lot", "L-2026-12-22/A"), ("operator", "ann"))
    for line, error in (
        (b'{"cmd": "set"}', "at least one of lot, shift, operator"),
        (b'{"cmd": "set", "lot": 1}', "'lot' as a string"),
        (b'{"cmd": "set", "batch": "x"}', "unknown field 'batch'"),
        (b'{"cmd": "set", "shift": "\\u0007"}', "printable"),
        (b'{"cmd": "set", "lot": "' + b"x" * 65 + b'"}', "at most 64"),
    ):
        with pytest.raises(RequestError, match=re.escape(error)):
            parse_request(line)
    parser = cellctl.build_parser()
    assert cellctl.payload_of(parser.parse_args(["lot", "L7"])) == {"cmd": "set", "lot": "L7"}
    assert cellctl.payload_of(parser.parse_args(["set", "shift=B", "operator=bo"])) == {
        "cmd": "set", "shift": "B", "operator": "bo"
    }  # fmt: skip
    assert cellctl.main(["set", "batch=7"]) == cellctl.EXIT_USAGE


def ev(kind: EventKind, t: float, obj: int = 0, defect: int = -1, text: str = "",
       reason: MissReason | None = None, **data: Any) -> CellEvent:  # fmt: skip
    return CellEvent(kind, t, 0.0, obj, defect, text, tuple(sorted(data.items())), reason)


def test_each_object_row_carries_the_context_of_its_trigger_and_defects_their_size(
    tmp_path: Path,
) -> None:
    db = tmp_path / "p.sqlite"
    with RecordWriter(db) as w:
        bridge = RecordsBridge(w.put, wall=lambda: 1_766_000_000.0)
        bridge.set_context("lot", "L1")
        bridge.set_context("shift", "A")
        bridge.feed([ev(EventKind.TRIGGERED, 1.0, 1, recipe="potato")])
        bridge.set_context("lot", "L2")  # object 1 stays in lot L1
        bridge.feed([ev(EventKind.TRIGGERED, 2.0, 2, recipe="potato")])
        goal = DefectGoal(0, "dent", Treatment.MILL, (1, 2, 3), (0, 0, 1), (1, 2, 9), (0, 0, -1),
                          radius_mm=3.0, area_mm2=28.3, score=0.71)  # fmt: skip
        bridge.inspection(ObjectInspection(1, InspectionStatus.OK, (goal,), source="pipeline"),
                          bundle="b-o000001")  # fmt: skip
        bridge.feed(
            [
                ev(EventKind.DEFECT_TREATED, 3.0, 1, 0, defect_class="dent", treatment="mill"),
                ev(EventKind.LEFT_WINDOW, 4.0, 1, status="ok", seen=1, treated=1),
                ev(EventKind.LEFT_WINDOW, 4.5, 2, status="ok"),
            ]
        )
        assert w.flush(5.0)
    con = sqlite3.connect(db)
    try:
        objs = con.execute(
            "SELECT object_id, lot, shift, operator FROM objects ORDER BY 1"
        ).fetchall()
        defect = con.execute(
            "SELECT radius_mm, area_mm2, confidence, source, bundle FROM defects"
        ).fetchall()
        events = con.execute("SELECT kind, text FROM events ORDER BY id").fetchall()
    finally:
        con.close()
    assert objs == [(1, "L1", "A", ""), (2, "L2", "A", "")]
    assert defect == [(3.0, 28.3, 0.71, "pipeline", "b-o000001")]
    assert events == [("lot_set", "L1"), ("shift_set", "A"), ("lot_set", "L2")]
    assert latest_context(db) == {"lot": "L2", "shift": "A", "operator": ""}


# -- the plant's store and report -------------------------------------------------------------


def _object_msg(lane: str, oid: int, **over: Any) -> bytes:
    m: dict[str, Any] = {
        "schema": 1, "lane": lane, "run": 1, "object_id": oid, "recipe": "potato",
        "lot": "L1", "shift": "A", "operator": "", "result": "done", "reason": "",
        "triggered_at_s": 1000.0 + oid, "left_at_s": 1002.0 + oid, "length_mm": 80.0,
        "flags": [], "diverted": False, "defects_seen": 1, "defects_treated": 1,
        "defects_missed": 0,
        "defects": [{"defect_id": 0, "class": "dent", "treatment": "mill", "outcome": "treated",
                     "reason": "", "radius_mm": 2.0, "area_mm2": 12.0, "confidence": 0.9,
                     "x_mm": 0.0, "y_mm": 0.0, "z_mm": 0.0, "source": "pipeline",
                     "bundle": ""}],
    }  # fmt: skip
    m.update(over)
    return json.dumps(m).encode()


def _state_msg(lane: str, t: float, packml: str) -> bytes:
    return json.dumps(
        {"schema": 1, "lane": lane, "run": 1, "time_s": t, "state": packml.upper(),
         "packml": packml, "previous": "", "reason": ""}
    ).encode()  # fmt: skip


def test_the_plant_stores_each_message_once_and_reports_per_lane_and_total(
    tmp_path: Path,
) -> None:
    store = PlantStore(tmp_path / "plant.sqlite")
    for lane in ("a", "b"):
        assert store.take(f"cells/{lane}/state", _state_msg(lane, 1000.0, "Starting")) == "stored"
        assert store.take(f"cells/{lane}/state", _state_msg(lane, 1001.0, "Execute")) == "stored"
        for oid in range(1, 6):
            assert store.take(f"cells/{lane}/object", _object_msg(lane, oid)) == "stored"
    # QoS 1 redelivery: the same messages again are stored once.
    assert store.take("cells/a/object", _object_msg("a", 3)) == "duplicate"
    assert store.take("cells/a/state", _state_msg("a", 1001.0, "Execute")) == "duplicate"
    diverted_6 = _object_msg("b", 6, diverted=True, result="uninspected", defects=[],
                             defects_treated=0, divert_reasons=["uninspected"])  # fmt: skip
    assert store.take("cells/b/object", diverted_6) == "stored"
    assert store.take("cells/b/object", diverted_6) == "duplicate"
    store.take("cells/b/state", _state_msg("b", 1011.0, "Held"))
    store.take("cells/b/state", _state_msg("b", 1013.0, "Stopped"))
    rep = store.report({"*": 60.0})
    a, b, total = rep["lanes"]["a"], rep["lanes"]["b"], rep["total"]
    assert (a["objects"], a["defects"], a["removed"], a["diverted"], a["duplicates"]) == (
        5, 5, 5, 0, 2
    )  # fmt: skip
    assert (b["objects"], b["processed"], b["good"], b["diverted"]) == (6, 6, 5, 1)
    assert b["diverted_by_reason"] == {"uninspected": 1, "missed": 0}  # once, not twice
    assert a["diverted_by_reason"] == {"uninspected": 0, "missed": 0}
    assert total["diverted_by_reason"] == {"uninspected": 1, "missed": 0}
    assert total["objects"] == 11 and total["defect_classes"]["dent"]["treated"] == 10
    # a: Starting 1 s, Execute until its last object left (1007): 6 s
    assert (a["execute_s"], a["planned_s"]) == (6.0, 7.0)
    # b: Execute 1001-1011, Held 2 s, then Stopped (not planned)
    assert (b["execute_s"], b["planned_s"]) == (10.0, 13.0)
    assert b["availability"] == round(10 / 13, 4)
    assert b["performance"] == round(6 / 10, 4)  # 6 objects in 10 s at 1/s nominal
    assert b["quality"] == round(5 / 6, 4)
    assert total["availability"] == round(16 / 20, 4)
    with pytest.raises(ValueError, match="lane 'b' differs"):
        store.take("cells/a/object", _object_msg("b", 9))
    with pytest.raises(ValueError, match="divert_reasons must be a list"):
        store.take("cells/a/object", _object_msg("a", 9, diverted=True, divert_reasons="missed"))
    assert store.report()["lanes"]["a"]["objects"] == 5  # the refused one is not stored
    text = format_report(rep)
    assert "OEE" in text and "total" in text and "dent" in text
    lines = text.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("diverted (objects)"))
    assert lines[at].split()[-3:] == ["0", "1", "1"]  # a, b, total
    assert lines[at + 1].split() == ["uninspected", "0", "1", "1"]
    assert lines[at + 2].split() == ["missed", "0", "0", "0"]
    store.close()


def test_oee_arithmetic() -> None:
    assert state_times([(0.0, "Idle"), (10.0, "Execute"), (70.0, "Held"), (80.0, "Execute")],
                       100.0) == (80.0, 90.0)  # fmt: skip
    f = oee(80.0, 90.0, 72, 60, 60.0)
    assert f == {"availability": 0.8889, "performance": 0.9, "quality": 0.8333,
                 "oee": round(80 / 90 * 0.9 * 60 / 72, 4)}  # fmt: skip
    assert oee(0.0, 0.0, 0, 0, 60.0)["oee"] is None


def test_a_postgresql_server_that_is_not_there_is_named_without_the_password(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """(A real server, and a wrong password, in tests/unit/test_ops_plant_postgres.py.)"""
    port = free_port()  # nothing listens there
    url = f"postgresql://plant:s3cr3t-pw@127.0.0.1:{port}/line1"
    with pytest.raises(PlantError) as err:
        PlantStore(url)
    text = str(err.value)
    assert f"PostgreSQL database 'line1' on 127.0.0.1:{port} as user 'plant'" in text
    assert "Connection refused" in text and "s3cr3t" not in text and "\n" not in text
    for bad in (
        "postgresql://plant:s3cr3t-pw@[::1/line1",
        "postgresql://plant@h/x?password=s3cr3t&x=1",
    ):
        with pytest.raises(PlantError) as err:
            PlantStore(bad)
        assert "not a PostgreSQL URL" in str(err.value) and "s3cr3t" not in str(err.value)
    # the command: one line on stderr, exit code 2, nothing on stdout
    parser = argparse.ArgumentParser()
    plant.configure(parser)
    assert plant.run(parser.parse_args(["--db", url, "--report-only"])) == 2
    out, errors = capsys.readouterr()
    assert out == ""
    assert errors.count("\n") == 1 and errors.startswith("controller plant: PostgreSQL database")
    assert "s3cr3t" not in errors


def test_the_mqtt_status_is_in_the_metrics() -> None:
    from controller.ops.metrics import SnapshotCollector

    snap = {"mqtt": {"connected": False, "queued": 12, "oldest_queued_s": 3.5, "published": 40,
                     "dropped": 0}}  # fmt: skip
    got = {m.name: m.samples[0].value for m in SnapshotCollector(lambda: snap).collect()}
    assert got["cell_mqtt_connected"] == 0.0
    assert got["cell_mqtt_queued"] == 12.0
    assert got["cell_mqtt_oldest_queued_seconds"] == 3.5
    assert got["cell_mqtt_published"] == 40.0  # exposed as cell_mqtt_published_total
    assert got["cell_mqtt_dropped"] == 0.0
