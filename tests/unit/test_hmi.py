"""The web HMI without a browser: users file, recipe errors, the belt view from
events, and the HTTP server against a stand-in control socket (reads open, writes
need a login and this page's origin, commands carry the user)."""

from __future__ import annotations

import http.client
import json
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from controller.configuration.cell import load_cell
from controller.hmi.link import ControlLink
from controller.hmi.server import Hmi, make_server, recipe_errors
from controller.hmi.users import (
    UsersFileError,
    check_login,
    load_users,
    parse_users,
    set_password,
)
from controller.hmi.view import CellView
from controller.ops.control import (
    CellHandler,
    Command,
    CommandQueue,
    ControlServer,
    RequestError,
    parse_request,
)
from controller.ops.snapshot import SnapshotBox

ROOT = Path(__file__).resolve().parents[2]


def test_users_file_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "users"
    set_password(path, "alice", "s3cret")
    set_password(path, "bob", "other")
    set_password(path, "alice", "new")  # replaced, not added
    text = path.read_text()
    assert text.count("alice:") == 1 and "s3cret" not in text and "new" not in text
    assert path.stat().st_mode & 0o777 == 0o640
    users = load_users(path)
    assert set(users) == {"alice", "bob"}
    assert check_login(users, "alice", "new")
    assert not check_login(users, "alice", "s3cret")
    assert not check_login(users, "carol", "new")
    # the same password gets another salt, so another hash
    assert users["alice"].salt != load_users(path)["bob"].salt


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("alice", ":1: must be NAME:scrypt$"),
        ("alice:md5$x", ":1: must be scrypt$N$r$p$SALT$HASH"),
        ("# c\n\nbad name:scrypt$16384$8$1$00$00", ":3: user name"),
        ("a:scrypt$1000$8$1$" + "00" * 16 + "$" + "00" * 32, "power of two"),
    ],
)
def test_users_file_errors_name_the_line(text: str, message: str) -> None:
    with pytest.raises(UsersFileError, match=message.replace("$", r"\$")):
        parse_users(text, "users")


def test_users_file_name_given_twice(tmp_path: Path) -> None:
    path = tmp_path / "users"
    set_password(path, "alice", "a")
    path.write_text(path.read_text() * 2)
    with pytest.raises(UsersFileError, match="given twice"):
        load_users(path)


def test_recipe_errors_name_their_field() -> None:
    out = recipe_errors(
        [
            "config/recipes/bad.yaml: belt.speed_mm_s = -3: must be > 0",
            "config/recipes/bad.yaml: defects[2].name: missing key",
            "something else",
        ]
    )
    assert out[0] == {
        "field": "belt.speed_mm_s",
        "value": "-3",
        "rule": "must be > 0",
        "text": "config/recipes/bad.yaml: belt.speed_mm_s = -3: must be > 0",
    }
    assert out[1]["field"] == "defects[2].name" and out[1]["rule"] == "missing key"
    assert out[2]["field"] == "" and out[2]["rule"] == "something else"


def test_control_requests_carry_a_user() -> None:
    cmd = parse_request(b'{"cmd": "start", "user": "alice"}')
    assert cmd.user == "alice"
    assert parse_request(b'{"cmd": "recipe_load", "name": "apple", "user": "bob"}').user == "bob"
    assert parse_request(b'{"cmd": "stop"}').user is None
    with pytest.raises(RequestError, match="user must be"):
        parse_request(b'{"cmd": "start", "user": "a b"}')


def test_the_belt_view_only_when_asked() -> None:
    box = SnapshotBox()
    box.publish({"state": "WAIT", "view": {"objects": []}})
    handler = CellHandler(CommandQueue(), box)
    plain = handler(parse_request(b'{"cmd": "status"}'))
    assert plain["state"] == "WAIT" and "view" not in plain  # cellctl status stays short
    full = handler(parse_request(b'{"cmd": "status", "view": true}'))
    assert full["view"] == {"objects": []}
    with pytest.raises(RequestError, match="unknown field 'view' for start"):
        parse_request(b'{"cmd": "start", "view": true}')
    with pytest.raises(RequestError, match="'view'"):
        parse_request(b'{"cmd": "status", "view": 1}')


@dataclass
class Ev:
    kind: str
    object_id: int = 0
    defect_id: int = -1
    text: str = ""
    data: tuple[tuple[str, Any], ...] = ()
    t_s: float = 0.0
    s_mm: float = 0.0


def test_view_follows_objects_and_outcomes() -> None:
    clock = [1000.0]
    view = CellView(wall=lambda: clock[0])
    view.feed(Ev("transition", text="IDLE -> STARTING: start command"))
    view.feed(Ev("triggered", 1, data=(("s0_mm", 100.0), ("flags", ""))))
    view.feed(Ev("length", 1, data=(("length_mm", 70.0),)))
    view.feed(Ev("goals_received", 1))
    defect = (("defect_class", "dark_spot"), ("treatment", "water_jet"), ("x_mm", -30.0))
    view.feed(Ev("defect_treated", 1, 0, data=(*defect, ("y_mm", 10.0))))
    view.feed(Ev("defect_missed", 1, 1, text="object left the window", data=defect))
    view.feed(Ev("diverted", 1, text="missed"))
    clock[0] = 1010.0
    snap = view.snapshot(600.0, "WAIT")
    (obj,) = snap["objects"]
    assert obj["x_mm"] == 500.0 and obj["length_mm"] == 70.0 and obj["status"] == "inspected"
    assert [d["outcome"] for d in obj["defects"]] == ["treated", "missed"]
    assert obj["defects"][0]["y_mm"] == 10.0
    assert obj["flags"] == ["diverted"]
    assert snap["classes"] == {"dark_spot": {"treated": 1, "missed": 1, "ignored": 0}}
    assert snap["diverted"] == 1
    assert snap["timeline"] == [{"t_s": 1000.0, "state": "STARTING", "reason": "start command"}]
    view.feed(Ev("left_window", 1, s_mm=1200.0, data=(("length_mm", 70.0),)))
    assert view.snapshot(1700.0)["objects"] == []  # gone from the view after it left


def test_view_counts_what_was_shipped_with_a_known_untreated_defect() -> None:
    view = CellView(wall=lambda: 0.0)

    def left(oid: int, status: str, missed: int, flags: str = "") -> None:
        view.feed(Ev("triggered", oid, data=(("s0_mm", 10.0 * oid), ("flags", ""))))
        if "diverted" in flags:
            view.feed(Ev("diverted", oid, text="defect missed"))
        data = (("status", status), ("missed", missed), ("treated", 1), ("flags", flags))
        view.feed(Ev("left_window", oid, s_mm=900.0, data=data))

    left(1, "ok", 0)  # clean, or every defect removed
    left(2, "ok", 1)  # a defect missed, not diverted: shipped with it
    left(3, "ok", 2, "diverted")  # missed but diverted
    left(4, "uninspected", 0)  # nothing known of its defects
    left(5, "uninspected", 0, "diverted")
    snap = view.snapshot(1000.0)
    assert (snap["left"], snap["diverted"]) == (5, 2)
    assert snap["shipped_untreated"] == 1 and snap["shipped_uninspected"] == 1


# -- the server against a stand-in control socket ---------------------------------------


class FakeCell:
    def __init__(self) -> None:
        self.commands: list[Command] = []
        self.inspected: int | None = None
        self.image_requests = 0

    def __call__(self, command: Command) -> Mapping[str, Any]:
        if command.name.value == "status":
            last = None if self.inspected is None else {"object_id": self.inspected}
            view = {"last_inspection": last}
            return {"ok": True, "state": "STOPPED", "packml_state": "Stopped", "view": view}
        if command.name.value == "last_inspection":
            self.image_requests += 1
            if self.inspected is None:
                return {"ok": False, "error": "no object inspected yet"}
            return {"ok": True, "object_id": self.inspected, "cameras": [], "defects": []}
        self.commands.append(command)
        if command.name.value == "ack":
            return {"ok": True, "acknowledged": [{"id": 1002, "code": "guard_open"}]}
        if command.name.value == "recipe_load":
            return {
                "ok": False,
                "error": "recipe refused",
                "errors": ["config/recipes/bad.yaml: belt.speed_mm_s = -3: must be > 0"],
            }
        return {"ok": True, "state": "IDLE"}


@dataclass
class Served:
    port: int
    cell: FakeCell

    def call(
        self, method: str, path: str, body: Any = None, headers: dict[str, str] | None = None
    ) -> tuple[int, dict[str, Any], http.client.HTTPResponse]:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)
        hdrs = {"Content-Type": "application/json"} if body is not None else {}
        hdrs.update(headers or {})
        conn.request(method, path, None if body is None else json.dumps(body), hdrs)
        resp = conn.getresponse()
        raw = resp.read()
        conn.close()
        try:
            data = json.loads(raw)
        except ValueError:
            data = {"raw": raw.decode(errors="replace")}
        return resp.status, data, resp


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    users_file = tmp_path / "users"
    set_password(users_file, "alice", "pw")
    fake = FakeCell()
    sock = tmp_path / "ctl.sock"
    control = ControlServer(sock, "", fake)
    control.start()
    cell = load_cell(ROOT / "config/cell-one-gantry.yaml")
    link = ControlLink(sock)
    hmi = Hmi(cell, link, load_users(users_file), 3600.0)
    server = make_server(hmi, "127.0.0.1", 0)
    hmi.poller.start()
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield Served(server.server_address[1], fake)
    finally:
        server.shutdown()
        hmi.poller.stop()
        server.server_close()
        link.close()
        control.stop()


def test_reads_need_no_login(served: Served) -> None:
    status, data, _ = served.call("GET", "/")
    assert status == 200 and "Cell HMI" in data["raw"]
    status, data, _ = served.call("GET", "/api/layout")
    assert status == 200 and data["user"] is None and data["logins"] is True
    assert data["window_start_x_mm"] == 450.0 and "potato" in data["recipes"]
    (station,) = data["stations"]
    assert station["window_start_x_mm"] == 450.0 and station["window_end_x_mm"] == 1050.0
    assert set(station["reach_mm"]) == {"x", "y", "z"}
    assert data["class_colours"]["dark_spot"].startswith("#")
    status, data, _ = served.call("GET", "/api/status")
    assert status == 200 and data["state"] == "STOPPED"
    status, _, _ = served.call("GET", "/static/../server.py")
    assert status == 404


def test_writes_need_a_login_and_this_origin(served: Served) -> None:
    origin = {"Origin": f"http://127.0.0.1:{served.port}"}
    status, data, _ = served.call("POST", "/api/command", {"cmd": "start"}, origin)
    assert status == 401 and "log in" in data["error"]
    status, data, _ = served.call("POST", "/api/login", {"user": "alice", "password": "no"}, origin)
    assert status == 401
    status, data, resp = served.call(
        "POST", "/api/login", {"user": "alice", "password": "pw"}, origin
    )
    assert status == 200 and data["user"] == "alice"
    cookie = resp.getheader("Set-Cookie", "").split(";")[0]
    assert "HttpOnly" in resp.getheader("Set-Cookie", "")
    # another site's page: refused even with the cookie
    status, data, _ = served.call(
        "POST",
        "/api/command",
        {"cmd": "start"},
        {"Origin": "http://evil.example", "Cookie": cookie},
    )
    assert status == 403
    assert served.cell.commands == []
    status, data, _ = served.call(
        "POST", "/api/command", {"cmd": "start"}, {**origin, "Cookie": cookie}
    )
    assert status == 200 and data["ok"] and data["state"] == "IDLE"
    assert [(c.name.value, c.user) for c in served.cell.commands] == [("start", "alice")]
    status, data, _ = served.call(
        "POST", "/api/command", {"cmd": "recipe_load", "name": "bad"}, {**origin, "Cookie": cookie}
    )
    assert status == 200 and not data["ok"]
    assert data["fields"][0]["field"] == "belt.speed_mm_s"
    status, data, _ = served.call(
        "POST", "/api/command", {"cmd": "jog"}, {**origin, "Cookie": cookie}
    )
    assert status == 400  # not a command of the page
    served.call("POST", "/api/logout", {}, {**origin, "Cookie": cookie})
    status, _, _ = served.call(
        "POST", "/api/command", {"cmd": "stop"}, {**origin, "Cookie": cookie}
    )
    assert status == 401


def test_wrong_logins_lock_the_address_out(served: Served) -> None:
    origin = {"Origin": f"http://127.0.0.1:{served.port}"}
    for _ in range(5):
        status, _, _ = served.call("POST", "/api/login", {"user": "alice", "password": "x"}, origin)
        assert status == 401
    status, data, _ = served.call("POST", "/api/login", {"user": "alice", "password": "pw"}, origin)
    assert status == 429 and "too many wrong logins" in data["error"]


def _login(served: Served) -> dict[str, str]:
    origin = {"Origin": f"http://127.0.0.1:{served.port}"}
    _, _, resp = served.call("POST", "/api/login", {"user": "alice", "password": "pw"}, origin)
    return {**origin, "Cookie": resp.getheader("Set-Cookie", "").split(";")[0]}


def test_acknowledging_an_alarm_needs_a_login_and_carries_the_user(served: Served) -> None:
    origin = {"Origin": f"http://127.0.0.1:{served.port}"}
    status, data, _ = served.call("POST", "/api/command", {"cmd": "ack", "alarm": "1002"}, origin)
    assert status == 401 and "log in" in data["error"]
    assert served.cell.commands == []
    headers = _login(served)
    for which in ("1002", "all"):
        status, data, _ = served.call(
            "POST", "/api/command", {"cmd": "ack", "alarm": which}, headers
        )
        assert status == 200 and data["ok"], data
    assert [(c.name.value, c.alarm, c.user) for c in served.cell.commands] == [
        ("ack", "1002", "alice"),
        ("ack", "all", "alice"),
    ]


def test_the_last_inspection_is_asked_once_per_object(served: Served) -> None:
    status, data, _ = served.call("GET", "/api/last-inspection")
    assert status == 200 and not data["ok"] and "no object" in data["error"]
    served.cell.inspected = 5
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:  # until the poller's status names object 5
        _, st, _ = served.call("GET", "/api/status")
        if (st["view"].get("last_inspection") or {}).get("object_id") == 5:
            break
        time.sleep(0.02)
    asked = served.cell.image_requests
    for _ in range(3):  # three pages
        status, data, _ = served.call("GET", "/api/last-inspection")
        assert status == 200 and data["ok"] and data["object_id"] == 5
    assert served.cell.image_requests == asked + 1
