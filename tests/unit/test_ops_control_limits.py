"""Control socket limits: trickling clients, duplicate keys, "too many clients" in cellctl."""

from __future__ import annotations

import contextlib
import io
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from controller.ops import cellctl
from controller.ops.control import (
    CellHandler,
    CommandQueue,
    ControlServer,
    RequestError,
    parse_request,
    request,
)
from controller.ops.snapshot import SnapshotBox


@pytest.fixture
def sock_path(tmp_path: Path) -> Path:
    return tmp_path / "run" / "control.sock"


def server(path: Path, **kwargs: float) -> ControlServer:
    snapshots = SnapshotBox()
    snapshots.publish({"state": "idle"})
    return ControlServer(path, "", CellHandler(CommandQueue(), snapshots), **kwargs)  # type: ignore[arg-type]


def connect(path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(5.0)
    s.connect(str(path))
    return s


def trickle_until_closed(s: socket.socket, data: bytes, every_s: float, limit_s: float) -> float:
    """Send ``data`` every ``every_s`` seconds until the server closes; the seconds it took
    (``inf`` if it never did within ``limit_s``)."""
    t0 = time.monotonic()
    s.settimeout(every_s)
    received = b""
    while time.monotonic() - t0 < limit_s:
        try:
            s.sendall(data)
        except OSError:
            return time.monotonic() - t0
        try:
            chunk = s.recv(4096)
        except TimeoutError:
            continue
        except OSError:
            return time.monotonic() - t0
        if not chunk:
            return time.monotonic() - t0
        received += chunk
    return float("inf")


def test_a_trickling_client_is_closed_at_the_request_deadline(sock_path: Path) -> None:
    with server(sock_path, idle_timeout_s=30.0, request_deadline_s=0.4):
        s = connect(sock_path)
        s.sendall(b'{"cmd":')
        t0 = time.monotonic()
        buf = b""
        s.settimeout(0.1)
        closed = False
        while time.monotonic() - t0 < 3.0 and not closed:
            try:
                s.sendall(b" ")  # one byte at a time: never idle, never finished
            except OSError:
                # Closed by the server: what it said before is still to be read.
                with contextlib.suppress(OSError):
                    buf += s.recv(4096)
                break
            try:
                chunk = s.recv(4096)
                closed = not chunk
                buf += chunk
            except TimeoutError:
                pass
            except OSError:
                break
        took = time.monotonic() - t0
        s.close()
        assert took < 1.5
        assert b"request not finished within 0.4 s of its first byte" in buf
        assert request(sock_path, {"cmd": "status"})["ok"] is True


def test_blank_lines_do_not_keep_a_client(sock_path: Path) -> None:
    with server(sock_path, idle_timeout_s=0.5, request_deadline_s=2.0):
        s = connect(sock_path)
        took = trickle_until_closed(s, b"\n", every_s=0.1, limit_s=3.0)
        s.close()
        assert took < 1.5


def test_many_trickling_clients_do_not_lock_out_stop(sock_path: Path) -> None:
    with server(sock_path, idle_timeout_s=30.0, request_deadline_s=0.3, max_clients=2):
        held = [connect(sock_path) for _ in range(2)]
        for h in held:
            h.sendall(b"{")
        time.sleep(0.9)  # past the deadline of both
        try:
            assert request(sock_path, {"cmd": "status"}, timeout_s=2.0)["ok"] is True
        finally:
            for h in held:
                h.close()


def test_a_request_in_time_is_answered(sock_path: Path) -> None:
    with server(sock_path, request_deadline_s=1.0):
        s = connect(sock_path)
        for part in (b'{"cmd"', b': "sta', b'tus"}\n'):
            s.sendall(part)
            time.sleep(0.1)
        assert b'"ok":true' in s.recv(4096)
        s.close()


@pytest.mark.parametrize(
    "line",
    [
        b'{"cmd":"status","cmd":"stop"}',
        b'{"cmd":"stop","cmd":"status"}',
        b'{"cmd":"bundles","on":false,"on":true}',
        b'{"cmd":"status","id":1,"id":2}',
    ],
)
def test_duplicate_keys_are_refused(line: bytes) -> None:
    with pytest.raises(RequestError, match="given twice"):
        parse_request(line)


def test_duplicate_cmd_does_not_reach_the_cell(sock_path: Path) -> None:
    commands = CommandQueue()
    with ControlServer(sock_path, "", CellHandler(commands, SnapshotBox(), timeout_s=0.05)):
        s = connect(sock_path)
        s.sendall(b'{"cmd":"status","cmd":"stop"}\n')
        reply = s.recv(4096)
        s.close()
    assert b'"ok":false' in reply and b"given twice" in reply
    assert commands.depth() == 0


def run_cellctl(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    code = cellctl.main(list(argv), out, err)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture
def full_server(sock_path: Path) -> Iterator[list[socket.socket]]:
    with server(sock_path, max_clients=1, idle_timeout_s=30.0):
        held = [connect(sock_path)]
        held[0].sendall(b'{"cmd":"status"}\n')
        assert b'"ok":true' in held[0].recv(4096)  # served: it holds the only slot
        yield held
        for h in held:
            h.close()


def test_cellctl_says_too_many_clients(full_server: list[socket.socket], sock_path: Path) -> None:
    for _ in range(20):  # the refusal races the request: each ordering must read the same
        code, out, err = run_cellctl("--socket", str(sock_path), "stop")
        assert code == cellctl.EXIT_TOO_MANY_CLIENTS == 4
        assert out == ""
        assert err.startswith("cellctl: refused: too many clients on ")
        assert "no controller" not in err


def test_cellctl_no_daemon_is_still_no_daemon(tmp_path: Path) -> None:
    code, _, err = run_cellctl("--socket", str(tmp_path / "none.sock"), "status")
    assert code == cellctl.EXIT_NO_DAEMON == 3
    assert "no controller listening" in err


def test_the_deadline_is_a_cell_file_option(tmp_path: Path) -> None:
    from controller.configuration.cell import load_cell
    from controller.configuration.schema import ConfigError

    root = Path(__file__).resolve().parents[2]
    assert load_cell(root / "config" / "cell-one-gantry.yaml").ops.request_deadline_s == 2.0
    cfg = tmp_path / "config"
    cfg.mkdir()
    text = (root / "config" / "cell-one-gantry.yaml").read_text()
    text = text.replace("eds: config/eds/", f"eds: {root}/config/eds/")
    (cfg / "cell.yaml").write_text(
        text.replace("request_deadline_s: 2.0", "request_deadline_s: 0.5")
    )
    assert load_cell(cfg / "cell.yaml").ops.request_deadline_s == 0.5
    (cfg / "cell.yaml").write_text(
        text.replace("request_deadline_s: 2.0", "request_deadline_s: 1e300")
    )
    with pytest.raises(ConfigError, match=r"ops\.request_deadline_s = 1e\+300: must be <= 60"):
        load_cell(cfg / "cell.yaml")
