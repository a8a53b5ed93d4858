"""sd_notify against a socket bound in the test, and the watchdog's health gate."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from controller.ops.notify import Notifier, WatchdogPinger, watchdog_interval_s


@pytest.fixture
def listener(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    path = tmp_path / "notify.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(5.0)
    yield s, str(path)
    s.close()


def received(s: socket.socket) -> str:
    return s.recv(4096).decode()


def test_messages_reach_the_socket(listener: tuple[socket.socket, str]) -> None:
    s, path = listener
    n = Notifier(path)
    assert n.enabled
    assert n.ready("running potato\nrecipe")
    assert received(s) == "READY=1\nSTATUS=running potato recipe"
    assert n.status("3 objects")
    assert received(s) == "STATUS=3 objects"
    assert n.watchdog()
    assert received(s) == "WATCHDOG=1"
    assert n.stopping("SIGTERM")
    assert received(s) == "STOPPING=1\nSTATUS=SIGTERM"
    assert n.sent == 4
    n.close()


def test_abstract_socket_name() -> None:
    name = f"cell-notify-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(5.0)
    try:
        n = Notifier("@" + name)
        assert n.ready()
        assert received(s) == "READY=1"
    finally:
        s.close()


def test_from_env(monkeypatch: pytest.MonkeyPatch, listener: tuple[socket.socket, str]) -> None:
    s, path = listener
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    n = Notifier.from_env(unset=True)
    assert "NOTIFY_SOCKET" not in os.environ
    assert n.watchdog()
    assert received(s) == "WATCHDOG=1"


def test_no_socket_is_a_no_op(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier.from_env()
    assert not n.enabled
    assert not n.ready()
    assert not n.watchdog()


def test_gone_socket_never_raises(tmp_path: Path) -> None:
    n = Notifier(str(tmp_path / "nobody.sock"))
    assert not n.ready()
    assert n.failed == 1


def test_watchdog_interval_from_env() -> None:
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000"}) == 2.0
    assert (
        watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}) == 2.0
    )
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval_s({}) is None


def test_pinger_pings_at_half_the_interval_only_while_healthy(
    listener: tuple[socket.socket, str],
) -> None:
    s, path = listener
    s.setblocking(False)
    p = WatchdogPinger(Notifier(path), interval_s=2.0)
    ticks = [
        (0.0, True),  # ping
        (0.5, True),
        (1.0, True),  # ping (1 s = interval / 2)
        (1.5, False),
        (2.5, False),  # unhealthy: no ping however long
        (3.0, True),  # ping
    ]
    sent = [p.tick(t, h) for t, h in ticks]
    assert sent == [True, False, True, False, False, True]
    assert p.pings == 3
    got = []
    while True:
        try:
            got.append(received(s))
        except BlockingIOError:
            break
    assert got == ["WATCHDOG=1"] * 3


def test_pinger_without_watchdog_never_pings(listener: tuple[socket.socket, str]) -> None:
    _, path = listener
    p = WatchdogPinger(Notifier(path), interval_s=None)
    assert not p.tick(0.0, True)
    assert not p.tick(100.0, True)
