"""Alarms after ISA-18.2 in the operations process: the state diagram, faults held by
the status, momentary warnings, acknowledgement by the control socket and cellctl,
the history in the records, status, metrics and systemd's STATUS= line."""

from __future__ import annotations

import dataclasses
import io
import re
import socket
import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from controller.cell.controller import FAULT_CODES
from controller.cell.events import CellEvent, EventKind
from controller.configuration.recipe import BeltSettings
from controller.ipc import records as rec
from controller.ops import cellctl
from controller.ops import daemon as daemon_mod
from controller.ops.alarms import ALARMS, AckError, AlarmManager, AlarmState, describe
from controller.ops.control import (
    CellHandler,
    Command,
    CommandName,
    CommandQueue,
    ControlServer,
    PendingCommand,
    RequestError,
    parse_request,
)
from controller.ops.metrics import SnapshotCollector
from controller.ops.notify import Notifier, StatusLine, cell_status
from controller.ops.oee import OeeCounter
from controller.ops.records import AlarmRecord, RecordWriter
from controller.ops.records_bridge import RecordsBridge
from controller.ops.snapshot import SnapshotBox

ROOT = Path(__file__).resolve().parents[2]


class Clock:
    def __init__(self) -> None:
        self.t = 1_766_000_000.0

    def __call__(self) -> float:
        self.t += 1.0
        return self.t


def manager() -> tuple[AlarmManager, list[AlarmRecord]]:
    rows: list[AlarmRecord] = []

    def put(r: object) -> bool:
        assert isinstance(r, AlarmRecord)
        rows.append(r)
        return True

    return AlarmManager(put, wall=Clock()), rows


def history(rows: list[AlarmRecord]) -> list[tuple[str, str, str]]:
    return [(r.code, r.action, r.state) for r in rows]


# -- the alarm table -----------------------------------------------------------------


def test_every_fault_code_has_an_alarm_and_ids_are_unique() -> None:
    codes = {a.code for a in ALARMS}
    assert set(FAULT_CODES[1:]) <= codes
    assert len({a.alarm_id for a in ALARMS}) == len(ALARMS) == len(codes)


def test_the_documented_alarms_are_the_alarms() -> None:
    text = (ROOT / "docs" / "operations.md").read_text()
    sec = text[text.index("\n## Alarms\n") :]
    sec = sec[: sec.index("\n## ", 1)]
    documented = re.findall(r"^\| (\d+) \| `(\w+)` \| (\w+) \|", sec, re.M)
    assert documented == [(str(a.alarm_id), a.code, str(a.severity)) for a in ALARMS]


# -- the ISA-18.2 state diagram ---------------------------------------------------------


def test_a_fault_alarm_walks_the_isa_18_2_states() -> None:
    m, rows = manager()
    m.on_event("fault", "guard_open", "guard door open", 10.0)
    a = m.alarms["guard_open"]
    assert (a.state, a.text) == (AlarmState.UNACK_ACTIVE, "guard door open")
    # a status published before the fault event does not clear it (scan clock)
    m.on_status("", "", 9.9, True, 0)
    assert a.state is AlarmState.UNACK_ACTIVE
    m.on_status("guard_open", "guard door open", 10.1, True, 0)
    m.acknowledge("1002", by="test")
    assert a.state is AlarmState.ACK_ACTIVE
    with pytest.raises(AckError, match="ack_active: nothing to acknowledge"):
        m.acknowledge("guard_open")
    m.on_status("", "", 11.0, True, 0)  # cleared (after Clear)
    assert a.state is AlarmState.NORMAL and m.shown() == []
    # raised again, cleared before anyone acknowledged it: unacknowledged-cleared
    m.on_event("fault", "guard_open", "guard door open", 12.0)
    m.on_status("", "", 12.5, True, 0)
    assert a.state is AlarmState.UNACK_CLEARED and m.shown() == [a]
    m.on_event("fault", "guard_open", "guard door open", 13.0)  # comes back
    assert a.state is AlarmState.UNACK_ACTIVE and a.count == 2
    m.on_status("", "", 13.5, True, 0)
    m.acknowledge("all")
    assert a.state is AlarmState.NORMAL
    assert history(rows) == [
        ("guard_open", "raised", "unack_active"),
        ("guard_open", "acknowledged", "ack_active"),
        ("guard_open", "cleared", "normal"),
        ("guard_open", "raised", "unack_active"),
        ("guard_open", "cleared", "unack_cleared"),
        ("guard_open", "raised", "unack_active"),
        ("guard_open", "cleared", "unack_cleared"),
        ("guard_open", "acknowledged", "normal"),
    ]
    assert rows[1].text == "by test"


def test_a_fault_named_by_the_status_whose_event_was_lost_is_raised() -> None:
    m, _ = manager()
    m.on_status("drive_fault", "axis drive in fault", 5.0, True, 0)
    assert m.alarms["drive_fault"].state is AlarmState.UNACK_ACTIVE
    assert m.top() is m.alarms["drive_fault"]


def test_a_fault_that_is_not_the_cause_returns_to_normal_unacknowledged() -> None:
    m, _ = manager()
    m.on_event("fault", "estop", "e-stop chain open", 1.0)
    m.on_status("estop", "e-stop chain open", 1.1, True, 0)
    m.on_event("fault", "field_device", "axis_x: heartbeat lost", 1.2)
    m.on_status("estop", "e-stop chain open", 1.3, True, 0)
    assert m.alarms["estop"].state is AlarmState.UNACK_ACTIVE
    assert m.alarms["field_device"].state is AlarmState.UNACK_CLEARED
    assert [a.spec.code for a in m.shown()] == ["estop", "field_device"]  # active first


def test_a_burst_of_warnings_is_one_alarm_with_a_count() -> None:
    m, rows = manager()
    for _ in range(50):
        m.on_event("cycles_lost", "", "3 scan(s) did not run", 1.0)
    a = m.alarms["cycles_lost"]
    assert (a.state, a.count) == (AlarmState.UNACK_CLEARED, 50)
    assert history(rows) == [
        ("cycles_lost", "raised", "unack_active"),
        ("cycles_lost", "cleared", "unack_cleared"),
    ]
    m.acknowledge("cycles_lost")
    assert a.state is AlarmState.NORMAL
    m.on_event("cycles_lost", "", "1 scan(s) did not run", 2.0)
    assert a.count == 1


def test_level_alarms_and_lost_events() -> None:
    m, _ = manager()
    m.on_status("", "", 1.0, False, 0)  # not healthy before it ever was: start-up
    assert m.alarms["scan_unhealthy"].state is AlarmState.NORMAL
    m.on_status("", "", 2.0, True, 0)
    m.on_status("", "", 3.0, False, 4)
    assert m.alarms["scan_unhealthy"].state is AlarmState.UNACK_ACTIVE
    m.on_status("", "", 3.5, True, 4)  # healthy again, but not for long enough
    m.on_status("", "", 3.6, False, 4)
    assert m.alarms["scan_unhealthy"].state is AlarmState.UNACK_ACTIVE
    m.on_status("", "", 4.7, True, 4)
    assert m.alarms["scan_unhealthy"].state is AlarmState.UNACK_CLEARED
    assert m.alarms["events_lost"].state is AlarmState.UNACK_CLEARED
    assert m.alarms["events_lost"].text == "4 cell event(s) lost on the event ring"
    m.set_level("records_write", True, "records: database or disk is full")
    assert m.alarms["records_write"].active
    m.set_level("records_write", False)
    assert m.alarms["records_write"].state is AlarmState.UNACK_CLEARED


def test_unknown_alarms_are_refused() -> None:
    m, _ = manager()
    with pytest.raises(AckError, match="no alarm '9999'"):
        m.acknowledge("9999")
    with pytest.raises(AckError, match="no alarm waits"):
        m.acknowledge("all")


# -- the daemon's wiring: events, status, STATUS=, records, snapshot, metrics -------------


@pytest.fixture
def listener(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    path = tmp_path / "notify.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(5.0)
    yield s, str(path)
    s.close()


def status_lines(s: socket.socket) -> list[str]:
    out: list[str] = []
    s.settimeout(0.2)
    try:
        while True:
            msg = s.recv(4096).decode()
            out += [ln[len("STATUS=") :] for ln in msg.splitlines() if ln.startswith("STATUS=")]
    except TimeoutError:
        return out


def ops_side(tmp_path: Path, notify_path: str) -> Any:
    """The operations process's parts as :class:`~controller.ops.daemon.Daemon` holds
    them (no scan process, no sockets), to drive its event and status rounds."""
    d: Any = daemon_mod.Daemon.__new__(daemon_mod.Daemon)
    d.writer = RecordWriter(tmp_path / "p.sqlite", recipe="potato")
    d.bridge = RecordsBridge(d.writer.put)
    d.alarms = AlarmManager(d.writer.put, on_change=daemon_mod._log_alarm)
    d.notifier = Notifier(notify_path)
    d.status_line = StatusLine(d.notifier)
    d.status = None
    d.vision = "none"
    d.link = None
    d.service = None
    d.view = daemon_mod.CellView()
    d.commands = CommandQueue()
    d.blocks = SimpleNamespace(commands=SimpleNamespace(dropped=0))
    d.bundles = False
    d.scan = None
    d.started_mono = time.monotonic()
    d.interrupted = 0
    d.mqtt = None
    d._request_id = 0
    d.recipes = {}
    d.recipe = SimpleNamespace(name="potato", belt=BeltSettings(speed_mm_s=200.0))
    d.cell = SimpleNamespace(belt=SimpleNamespace(max_speed_mm_s=600.0))
    d.oee = OeeCounter(3600.0)
    return d


def from_ring(ev: CellEvent) -> bytes:
    buf = bytearray(rec.EVENT.size)
    rec.EVENT.pack_into(buf, 0, ev)
    return bytes(buf)


def status(state: rec.PackMLState, sub: str, t_s: float, fault: str = "", text: str = "") -> Any:
    return rec.StatusRecord(
        state=state,
        mode=rec.UnitMode.PRODUCTION,
        substate=sub,
        t_s=t_s,
        healthy=True,
        recipe="potato",
        fault_code=FAULT_CODES.index(fault),
        fault_text=text,
    )


def test_systemd_status_follows_the_state_and_the_alarm(
    tmp_path: Path, listener: tuple[socket.socket, str]
) -> None:
    s, path = listener
    d = ops_side(tmp_path, path)
    st = status(rec.PackMLState.EXECUTE, "WAIT", 1.0)
    d.status = st
    d._alarms_round(st)
    d._alarms_round(st)  # unchanged: not sent again
    d._take(from_ring(CellEvent(EventKind.FAULT, 2.0, 0.0, text="guard door open",
                                data=(("code", "guard_open"),))))  # fmt: skip
    st = status(rec.PackMLState.ABORTED, "ABORTED", 2.5, "guard_open", "guard door open")
    d.status = st
    d._alarms_round(st)
    snap = d._snapshot()
    pending = PendingCommand(Command(CommandName.ACK, alarm="guard_open"))
    d._command(pending)
    reply = pending.wait(1.0)
    assert reply is not None and reply["ok"], reply
    d._alarms_round(st)
    st = status(rec.PackMLState.STOPPED, "STOPPED", 3.0)
    d.status = st
    d._alarms_round(st)
    assert d.writer.close(5.0)
    assert status_lines(s) == [
        "Execute (WAIT), production, recipe potato",
        "Aborted (ABORTED), production, recipe potato; ALARM 1002 guard_open (high, active,"
        " unacknowledged): guard door open",
        "Aborted (ABORTED), production, recipe potato; ALARM 1002 guard_open (high, active,"
        " acknowledged): guard door open",
        "Stopped (STOPPED), production, recipe potato",
    ]
    # the status and the metrics show the alarm while it is there
    assert snap["alarms"]["active"] == 1 and snap["alarms"]["unacknowledged"] == 1
    assert snap["alarms"]["shown"][0]["code"] == "guard_open"
    fams = {f.name: f for f in SnapshotCollector(lambda: snap).collect()}
    (sample,) = fams["cell_alarm"].samples
    assert sample.labels == {
        "id": "1002",
        "code": "guard_open",
        "severity": "high",
        "state": "unack_active",
    }
    assert fams["cell_alarms_active"].samples[0].value == 1.0
    # the history is in the records
    con = sqlite3.connect(tmp_path / "p.sqlite")
    got = con.execute("SELECT alarm_id, code, severity, action, state FROM alarms ORDER BY id")
    assert got.fetchall() == [
        (1002, "guard_open", "high", "raised", "unack_active"),
        (1002, "guard_open", "high", "acknowledged", "ack_active"),
        (1002, "guard_open", "high", "cleared", "normal"),
    ]
    con.close()


def test_an_acknowledgement_is_recorded_with_its_user_and_the_status_has_the_tools(
    tmp_path: Path, listener: tuple[socket.socket, str]
) -> None:
    d = ops_side(tmp_path, listener[1])
    d._take(from_ring(CellEvent(EventKind.FAULT, 2.0, 0.0, text="guard door open",
                                data=(("code", "guard_open"),))))  # fmt: skip
    st = dataclasses.replace(
        status(rec.PackMLState.ABORTED, "ABORTED", 2.5, "guard_open", "guard door open"),
        stations=(rec.StationStatus(612.345, -20.0, 85.5, True),),
    )
    d.status = st
    d._alarms_round(st)
    for user in ("alice", None):
        pending = PendingCommand(Command(CommandName.ACK, alarm="all", user=user))
        d._command(pending)
        assert pending.wait(1.0) is not None
    snap = d._snapshot()
    assert snap["stations"] == [{"x_mm": 612.35, "y_mm": -20.0, "z_mm": 85.5, "treating": True}]
    assert snap["alarms"]["shown"][0]["state"] == "ack_active"
    assert d.writer.close(5.0)
    con = sqlite3.connect(tmp_path / "p.sqlite")
    got = con.execute("SELECT action, text FROM alarms WHERE action = 'acknowledged'")
    assert got.fetchall() == [("acknowledged", "by alice")]  # the second had nothing to do
    con.close()


def test_the_snapshot_has_every_documented_metric_label(
    tmp_path: Path, listener: tuple[socket.socket, str]
) -> None:
    """docs/operations.md promises cell_objects_total{status} with triggered, done,
    uninspected, interrupted and cell_defects_total{outcome} with seen, treated,
    missed, ignored: the daemon's own snapshot must give them."""
    d = ops_side(tmp_path, listener[1])
    d.status = status(rec.PackMLState.EXECUTE, "WAIT", 1.0)
    d._take(from_ring(CellEvent(EventKind.GOALS_RECEIVED, 1.0, 0.0, 1, text="3 goals",
                                data=(("goals", 3),))))  # fmt: skip
    d._take(from_ring(CellEvent(EventKind.LEFT_WINDOW, 2.0, 0.0, 1, data=(("status", "ok"),))))
    fams = {f.name: f for f in SnapshotCollector(d._snapshot).collect()}
    objects = {s.labels["status"]: s.value for s in fams["cell_objects"].samples}
    defects = {s.labels["outcome"]: s.value for s in fams["cell_defects"].samples}
    d.writer.close(5.0)
    text = (ROOT / "docs" / "operations.md").read_text()
    row = re.search(r"^\| `cell_objects_total\{status\}` \| counter \| (.*) \|$", text, re.M)
    assert row is not None
    assert set(re.findall(r"`(\w+)`", row.group(1))) == set(objects)
    row = re.search(r"^\| `cell_defects_total\{outcome\}` \| counter \| (.*) \|$", text, re.M)
    assert row is not None
    assert set(re.findall(r"`(\w+)`", row.group(1))) == set(defects)
    assert (objects["done"], defects["seen"]) == (1.0, 3.0)


def test_cell_status_line() -> None:
    assert cell_status("Execute", "WAIT", "PRODUCTION", "potato") == (
        "Execute (WAIT), production, recipe potato"
    )
    alarm = {"id": 2001, "code": "cycles_lost", "severity": "medium",
             "state": "unack_cleared", "message": "3 scan(s) did not run"}  # fmt: skip
    assert cell_status("Held", "HELD", "PRODUCTION", "", alarm, 2) == (
        "Held (HELD), production, recipe -; ALARM 2001 cycles_lost (medium, cleared,"
        " unacknowledged): 3 scan(s) did not run; +2 more alarms"
    )


# -- the control socket and cellctl --------------------------------------------------------


def test_ack_requests_are_parsed() -> None:
    assert parse_request(b'{"cmd": "ack", "alarm": "1002"}') == Command(
        CommandName.ACK, alarm="1002"
    )
    assert parse_request(b'{"cmd": "ack", "alarm": "ALL"}').alarm == "all"
    assert parse_request(b'{"cmd": "alarms"}') == Command(CommandName.ALARMS)
    with pytest.raises(RequestError, match="ack needs 'alarm'"):
        parse_request(b'{"cmd": "ack"}')
    with pytest.raises(RequestError, match="alarm number, code or 'all'"):
        parse_request(b'{"cmd": "ack", "alarm": "../etc"}')


def test_cellctl_alarms_and_ack(tmp_path: Path) -> None:
    m, _ = manager()
    m.on_event("fault", "estop", "e-stop chain open", 1.0)
    m.on_event("cycles_lost", "", "2 scan(s) did not run", 1.0)
    commands = CommandQueue()
    snapshots = SnapshotBox()
    snapshots.publish({"state": "ABORTED", "alarms": m.snapshot()})
    sock = tmp_path / "ctl.sock"
    server = ControlServer(sock, "", CellHandler(commands, snapshots, timeout_s=2.0))
    server.start()
    answered: list[str] = []

    def answer() -> None:
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            pending = commands.poll()
            if pending is None:
                time.sleep(0.001)
                continue
            try:
                done = m.acknowledge(str(pending.command.alarm))
                pending.reply({"ok": True, "acknowledged": [a.as_dict() for a in done]})
            except AckError as exc:
                pending.reply({"ok": False, "error": str(exc)})
            answered.append(str(pending.command.alarm))
            if len(answered) == 2:
                return

    t = threading.Thread(target=answer, daemon=True)
    t.start()
    try:
        out, err = io.StringIO(), io.StringIO()
        assert cellctl.main(["--socket", str(sock), "alarms"], out, err) == 0
        assert out.getvalue().splitlines() == [
            "1001 estop (high, active, unacknowledged): e-stop chain open",
            "2001 cycles_lost (medium, cleared, unacknowledged): 2 scan(s) did not run",
        ]
        out = io.StringIO()
        assert cellctl.main(["--socket", str(sock), "ack", "2001"], out, err) == 0
        assert out.getvalue() == ("2001 cycles_lost (medium, normal): 2 scan(s) did not run\n")
        out, err = io.StringIO(), io.StringIO()
        assert cellctl.main(["--socket", str(sock), "ack", "2001"], out, err) == 1
        assert err.getvalue() == (
            "cellctl: ack: alarm 2001 cycles_lost is normal: nothing to acknowledge\n"
        )
    finally:
        t.join(5.0)
        server.stop()
    assert describe(m.alarms["estop"].as_dict()).startswith("1001 estop (high, active")
    text = cellctl.format_reply({"ok": True, "state": "ABORTED", "alarms": m.snapshot()})
    assert "alarms.shown:          1001 estop (high, active, unacknowledged): e-stop" in text
    assert "alarms.unacknowledged: 1" in text
