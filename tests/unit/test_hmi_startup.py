"""``controller run`` with an ``hmi`` section: its port and users file are checked
before the bus like the others (exit 2, one line), and the HMI child is started and
ended with the daemon."""

from __future__ import annotations

import http.client
import socket
import time
from pathlib import Path
from typing import Any

import pytest

from controller.hmi.child import HmiChild
from controller.hmi.users import set_password
from controller.ops import daemon
from tests.unit.test_ops_daemon_startup import args_for, project
from tests.unit.test_ops_daemon_startup import bus_calls as bus_calls  # the fixture


def _hmi(port: int, users: str = "") -> dict[str, str]:
    return {
        "ops:\n": f"hmi:\n  port: {port}\n  users_file: {users or chr(34) * 2}\nops:\n",
    }


def test_hmi_port_in_use(
    tmp_path: Path, bus_calls: list[Any], capsys: pytest.CaptureFixture[str]
) -> None:
    busy = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    port = busy.getsockname()[1]
    cell = project(tmp_path, _hmi(port))
    try:
        assert daemon.run(args_for(tmp_path, cell)) == 2
    finally:
        busy.close()
    err = capsys.readouterr().err
    assert err.startswith(f"controller: hmi.port = {port}: cannot listen on 127.0.0.1:{port}: ")
    assert bus_calls == []


def test_hmi_users_file_that_does_not_read(
    tmp_path: Path, bus_calls: list[Any], capsys: pytest.CaptureFixture[str]
) -> None:
    users = tmp_path / "users"
    users.write_text("alice:plain-text-password\n")
    cell = project(tmp_path, _hmi(18471, str(users)))
    assert daemon.run(args_for(tmp_path, cell)) == 2
    err = capsys.readouterr().err
    assert err == (f"controller: hmi.users_file: {users}:1: must be scrypt$N$r$p$SALT$HASH\n"), err
    assert bus_calls == []


def test_hmi_child_starts_and_ends(tmp_path: Path) -> None:
    users = tmp_path / "users"
    set_password(users, "alice", "pw")
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    cell = project(tmp_path, _hmi(port, str(users)))
    child = HmiChild(cell, tmp_path / "nobody.sock")
    child.start()
    try:
        deadline = time.monotonic() + 20.0
        while True:
            try:
                conn = http.client.HTTPConnection("127.0.0.1", port, timeout=2)
                conn.request("GET", "/api/status")
                reply = conn.getresponse().read()
                conn.close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        assert b'"ok":false' in reply and b"no controller" in reply  # no daemon there
    finally:
        child.stop()
    assert child.proc is None
