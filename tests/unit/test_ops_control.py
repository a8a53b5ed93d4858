"""The control socket and cellctl: good requests, malformed ones, abusive clients."""

from __future__ import annotations

import grp
import io
import json
import os
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest

from controller.ops import cellctl
from controller.ops.control import (
    CellHandler,
    Command,
    CommandName,
    CommandQueue,
    ControlClientError,
    ControlServer,
    ControlServerError,
    RequestError,
    parse_request,
    request,
)
from controller.ops.snapshot import SnapshotBox

ROOT = Path(__file__).resolve().parents[2]
MY_GROUP = grp.getgrgid(os.getgid()).gr_name

KNOWN = (
    "(one of status, start, stop, reset, clear, hold, unhold, abort, mode, jog, home,"
    " speed, recipe_load, bundles, alarms, ack, last_inspection, set)"
)


class FakeCell:
    """Polls the command queue like the cyclic task would and answers each command."""

    def __init__(self, commands: CommandQueue) -> None:
        self.commands = commands
        self.seen: list[Command] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        while not self.stop.is_set():
            pending = self.commands.poll()
            if pending is None:
                time.sleep(0.001)
                continue
            cmd = pending.command
            self.seen.append(cmd)
            if cmd.name is CommandName.RECIPE_LOAD and cmd.recipe == "broken":
                pending.reply(
                    {"ok": False, "error": "broken.yaml: belt.speed_mm_s = -3: must be > 0"}
                )
            else:
                pending.reply({"ok": True, "did": cmd.name.value})


@pytest.fixture
def sock_path(tmp_path: Path) -> Path:
    return tmp_path / "run" / "cell-controller" / "control.sock"


@pytest.fixture
def cell_server(sock_path: Path) -> Iterator[tuple[ControlServer, FakeCell, SnapshotBox]]:
    commands = CommandQueue()
    snapshots = SnapshotBox()
    snapshots.publish({"state": "running", "objects": {"done": 3}, "cycle": {"lost": 0}})
    cell = FakeCell(commands)
    cell.thread.start()
    server = ControlServer(
        sock_path,
        MY_GROUP,
        CellHandler(commands, snapshots, timeout_s=2.0),
        idle_timeout_s=30.0,
        max_clients=4,
    )
    server.start()
    yield server, cell, snapshots
    server.stop()
    cell.stop.set()
    cell.thread.join()


class Client:
    """A raw line-oriented client."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(10.0)
        self.sock.connect(str(path))
        self.buf = b""

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def line(self) -> dict[str, Any] | None:
        """The next reply, or None when the server closed the connection."""
        while b"\n" not in self.buf:
            chunk = self.sock.recv(65536)
            if not chunk:
                return None
            self.buf += chunk
        line, self.buf = self.buf.split(b"\n", 1)
        reply = json.loads(line)
        assert isinstance(reply, dict)
        return reply

    def ask(self, obj: Any) -> dict[str, Any] | None:
        self.send(json.dumps(obj).encode() + b"\n")
        return self.line()

    def closed(self) -> bool:
        try:
            while True:
                chunk = self.sock.recv(65536)
                if not chunk:
                    return True
        except (ConnectionResetError, BrokenPipeError):
            return True

    def close(self) -> None:
        self.sock.close()


# -- parsing --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("line", "command"),
    [
        (b'{"cmd": "status"}', Command(CommandName.STATUS)),
        (b'{"cmd": "start", "id": 7}', Command(CommandName.START, request_id=7)),
        (
            b'{"cmd": "recipe_load", "name": "apple"}',
            Command(CommandName.RECIPE_LOAD, recipe="apple"),
        ),
        (b'{"cmd": "bundles", "on": false}', Command(CommandName.BUNDLES, on=False)),
        (b'{"cmd": "speed", "mm_s": 320}', Command(CommandName.SPEED, mm_s=320.0)),
    ],
)
def test_parse_good_requests(line: bytes, command: Command) -> None:
    assert parse_request(line) == command


@pytest.mark.parametrize(
    ("line", "error"),
    [
        (b"status", "malformed request: not JSON: Expecting value: line 1 column 1 (char 0)"),
        (
            b'{"cmd": "status"',
            "malformed request: not JSON: Expecting ',' delimiter: line 1 column 17 (char 16)",
        ),
        (b"\xff\xfe", "malformed request: not UTF-8"),
        (b"[1, 2]", "malformed request: must be a JSON object"),
        (
            b"{}",
            "missing cmd " + KNOWN,
        ),
        (
            b'{"cmd": 3}',
            "missing cmd " + KNOWN,
        ),
        (
            b'{"cmd": "explode"}',
            "unknown command 'explode' " + KNOWN,
        ),
        (b'{"cmd": "start", "now": true}', "unknown field 'now' for start"),
        (b'{"cmd": "recipe_load"}', "recipe_load needs 'name' (str)"),
        (b'{"cmd": "recipe_load", "name": 5}', "recipe_load needs 'name' (str)"),
        (
            b'{"cmd": "recipe_load", "name": "../../etc/passwd"}',
            "recipe name must be 1-64 letters, digits, '_', '.' or '-' (no path)",
        ),
        (
            b'{"cmd": "recipe_load", "name": ".hidden"}',
            "recipe name must be 1-64 letters, digits, '_', '.' or '-' (no path)",
        ),
        (b'{"cmd": "bundles", "on": "yes"}', "bundles needs 'on' (bool)"),
        (b'{"cmd": "bundles", "on": 1}', "bundles needs 'on' (bool)"),
        (b'{"cmd": "speed"}', "speed needs 'mm_s' (float)"),
        (b'{"cmd": "speed", "mm_s": "fast"}', "speed needs 'mm_s' (float)"),
        (b'{"cmd": "speed", "mm_s": 1e999}', "speed needs a finite 'mm_s'"),
        (b'{"cmd": "status", "id": [1]}', "id must be a string or an integer"),
        (b"[" * 100_000, None),
    ],
)
def test_parse_bad_requests(line: bytes, error: str | None) -> None:
    with pytest.raises(RequestError) as exc:
        parse_request(line)
    if error is not None:
        assert str(exc.value) == error
    else:
        assert str(exc.value).startswith("malformed request: not JSON")


# -- the server -----------------------------------------------------------------------


def test_socket_is_created_with_mode_and_group(cell_server: Any, sock_path: Path) -> None:
    st = os.stat(sock_path)
    assert stat.S_ISSOCK(st.st_mode)
    assert stat.S_IMODE(st.st_mode) == 0o660
    assert st.st_gid == os.getgid()
    assert stat.S_IMODE(os.stat(sock_path.parent).st_mode) == 0o750


def test_status_comes_from_the_snapshot(cell_server: Any, sock_path: Path) -> None:
    _, cell, snapshots = cell_server
    reply = request(sock_path, {"cmd": "status", "id": "a1"})
    assert reply["ok"] is True
    assert reply["id"] == "a1"
    assert reply["state"] == "running"
    assert reply["objects"] == {"done": 3}
    assert cell.seen == []  # status never reaches the cell
    snapshots.publish({"state": "fault", "cycle": {"mean_us": float("nan")}})
    reply = request(sock_path, {"cmd": "status"})
    assert reply["state"] == "fault"
    assert reply["cycle"] == {"mean_us": None}  # non-finite floats are valid JSON null


def test_commands_go_to_the_cell_and_back(cell_server: Any, sock_path: Path) -> None:
    _, cell, _ = cell_server
    assert request(sock_path, {"cmd": "start"}) == {"ok": True, "did": "start"}
    assert request(sock_path, {"cmd": "bundles", "on": True, "id": 4}) == {
        "ok": True,
        "did": "bundles",
        "id": 4,
    }
    assert request(sock_path, {"cmd": "recipe_load", "name": "broken"}) == {
        "ok": False,
        "error": "broken.yaml: belt.speed_mm_s = -3: must be > 0",
    }
    assert [c.name for c in cell.seen] == ["start", "bundles", "recipe_load"]
    assert cell.seen[1].on is True


def test_many_requests_on_one_connection_and_malformed_in_between(
    cell_server: Any, sock_path: Path
) -> None:
    _, cell, _ = cell_server
    c = Client(sock_path)
    c.send(b'{"cmd": "status"}\nnot json\n\n{"cmd": "nope"}\r\n{"cmd": "stop"}\n')
    replies = [c.line() for _ in range(4)]
    c.close()
    assert replies[0] is not None and replies[0]["ok"] is True
    assert replies[1] == {
        "ok": False,
        "error": "malformed request: not JSON: Expecting value: line 1 column 1 (char 0)",
    }
    assert replies[2] is not None and replies[2]["error"].startswith("unknown command 'nope'")
    assert replies[3] == {"ok": True, "did": "stop"}
    assert [x.name for x in cell.seen] == ["stop"]


def test_oversized_request_gets_an_error_and_is_dropped(cell_server: Any, sock_path: Path) -> None:
    server, cell, _ = cell_server
    c = Client(sock_path)
    c.send(b'{"cmd": "start", "pad": "' + b"x" * 5000 + b'"}\n')
    assert c.line() == {"ok": False, "error": "request too large (more than 4096 bytes)"}
    assert c.closed()
    c.close()
    # A long line without a newline is refused before it ends.
    c = Client(sock_path)
    with pytest.raises((BrokenPipeError, ConnectionResetError)):
        for _ in range(1024):
            c.send(b"y" * 4096)
    c.close()
    assert cell.seen == []
    assert request(sock_path, {"cmd": "status"})["ok"] is True
    assert server.stats().dropped >= 2


def test_slow_client_is_dropped(sock_path: Path) -> None:
    snapshots = SnapshotBox()
    snapshots.publish({"state": "idle"})
    with ControlServer(sock_path, "", CellHandler(CommandQueue(), snapshots), idle_timeout_s=0.2):
        c = Client(sock_path)
        c.send(b'{"cmd": "sta')  # and never finishes the line
        assert c.closed()
        c.close()
        assert request(sock_path, {"cmd": "status"})["ok"] is True


def test_too_many_connections(cell_server: Any, sock_path: Path) -> None:
    held = [Client(sock_path) for _ in range(4)]
    for h in held:  # every one of them is being served
        reply = h.ask({"cmd": "status"})
        assert reply is not None and reply["ok"] is True
    extra = Client(sock_path)
    assert extra.line() == {"ok": False, "error": "too many connections"}
    assert extra.closed()
    extra.close()
    for h in held:
        h.close()


def test_client_that_never_reads_is_dropped(sock_path: Path) -> None:
    snapshots = SnapshotBox()
    snapshots.publish({"state": "idle", "pad": "z" * 2000})
    server = ControlServer(
        sock_path, "", CellHandler(CommandQueue(), snapshots), max_reply_backlog_bytes=64 * 1024
    )
    with server:
        c = Client(sock_path)
        c.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        with pytest.raises((BrokenPipeError, ConnectionResetError)):
            for _ in range(100_000):
                c.send(b'{"cmd": "status"}\n' * 50)
        c.close()
        assert request(sock_path, {"cmd": "status"})["state"] == "idle"
        assert server.stats().dropped >= 1


def test_handler_exception_is_an_error_reply(sock_path: Path) -> None:
    def handler(cmd: Command) -> Mapping[str, Any]:
        raise RuntimeError("boom")

    with ControlServer(sock_path, "", handler):
        assert request(sock_path, {"cmd": "start", "id": 1}) == {
            "ok": False,
            "error": "internal error: boom",
            "id": 1,
        }


def test_command_the_cell_does_not_take_is_withdrawn(sock_path: Path) -> None:
    commands = CommandQueue()
    with ControlServer(sock_path, "", CellHandler(commands, SnapshotBox(), timeout_s=0.05)):
        assert request(sock_path, {"cmd": "stop"}) == {
            "ok": False,
            "error": "the cell did not take the command within 0.05 s; not executed",
        }
        assert commands.poll() is None  # the withdrawn stop never reaches the cell
        assert request(sock_path, {"cmd": "status"}) == {
            "ok": False,
            "error": "the cell has not published a status yet",
        }


def test_full_command_queue_is_refused(sock_path: Path) -> None:
    commands = CommandQueue(maxsize=1)
    commands.submit(Command(CommandName.START))
    with ControlServer(sock_path, "", CellHandler(commands, SnapshotBox(), timeout_s=0.05)):
        assert request(sock_path, {"cmd": "reset"}) == {
            "ok": False,
            "error": "the cell is busy (command queue full); not executed",
        }


def test_stale_socket_is_replaced_and_removed_at_stop(sock_path: Path) -> None:
    sock_path.parent.mkdir(parents=True)
    old = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old.bind(str(sock_path))
    old.close()  # a dead daemon's socket file
    server = ControlServer(sock_path, "", lambda c: {"ok": True})
    server.start()
    assert request(sock_path, {"cmd": "start"}) == {"ok": True}
    server.stop()
    assert not sock_path.exists()


def test_live_socket_is_not_stolen(sock_path: Path) -> None:
    with ControlServer(sock_path, "", lambda c: {"ok": True}):
        with pytest.raises(ControlServerError, match="another controller is listening"):
            ControlServer(sock_path, "", lambda c: {"ok": True}).start()
        assert request(sock_path, {"cmd": "start"}) == {"ok": True}


def test_a_regular_file_is_not_removed(sock_path: Path) -> None:
    sock_path.parent.mkdir(parents=True)
    sock_path.write_text("keep me")
    with pytest.raises(ControlServerError, match="exists and is not a socket"):
        ControlServer(sock_path, "", lambda c: {"ok": True}).start()
    assert sock_path.read_text() == "keep me"


def test_unknown_group(sock_path: Path) -> None:
    with pytest.raises(ControlServerError, match="socket group 'no-such-group-x' does not exist"):
        ControlServer(sock_path, "no-such-group-x", lambda c: {"ok": True}).start()


def test_no_daemon(tmp_path: Path) -> None:
    with pytest.raises(ControlClientError, match="no controller listening on"):
        request(tmp_path / "none.sock", {"cmd": "status"})


# -- cellctl --------------------------------------------------------------------------


def run_cellctl(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    code = cellctl.main(list(argv), out, err)
    return code, out.getvalue(), err.getvalue()


def test_cellctl_status(cell_server: Any, sock_path: Path) -> None:
    code, out, err = run_cellctl("--socket", str(sock_path), "status")
    assert code == 0
    assert err == ""
    lines = out.splitlines()
    assert "state:          running" in lines
    assert "objects.done:   3" in lines
    assert "cycle.lost:     0" in lines


def test_cellctl_status_json(cell_server: Any, sock_path: Path) -> None:
    code, out, _ = run_cellctl("--socket", str(sock_path), "status", "--json")
    assert code == 0
    assert json.loads(out)["state"] == "running"


def test_cellctl_commands(cell_server: Any, sock_path: Path) -> None:
    _, cell, _ = cell_server
    s = ("--socket", str(sock_path))
    assert run_cellctl(*s, "start") == (0, "did: start\n", "")
    assert run_cellctl(*s, "stop")[0] == 0
    assert run_cellctl(*s, "reset")[0] == 0
    assert run_cellctl(*s, "recipe", "load", "apple")[0] == 0
    assert run_cellctl(*s, "bundles", "off")[0] == 0
    assert [(c.name, c.recipe, c.on) for c in cell.seen] == [
        ("start", None, None),
        ("stop", None, None),
        ("reset", None, None),
        ("recipe_load", "apple", None),
        ("bundles", None, False),
    ]


def test_cellctl_refused(cell_server: Any, sock_path: Path) -> None:
    assert run_cellctl("--socket", str(sock_path), "recipe", "load", "broken") == (
        1,
        "",
        "cellctl: recipe: broken.yaml: belt.speed_mm_s = -3: must be > 0\n",
    )


def test_cellctl_no_daemon(tmp_path: Path) -> None:
    code, out, err = run_cellctl("--socket", str(tmp_path / "x.sock"), "status")
    assert code == 3
    assert out == ""
    assert err.startswith(f"cellctl: no controller listening on {tmp_path / 'x.sock'}: ")


def test_cellctl_usage_error() -> None:
    assert run_cellctl("bundles", "maybe")[0] == 2
    assert run_cellctl()[0] == 2


def test_cellctl_as_a_process(cell_server: Any, sock_path: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT), CELL_CONTROLLER_SOCKET=str(sock_path))
    proc = subprocess.run(
        [sys.executable, "-m", "controller.ops.cellctl", "start"],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    assert (proc.returncode, proc.stdout) == (0, "did: start\n")
