"""udp_multicast loops every datagram back to its sender: open_bus drops those echoes."""

from __future__ import annotations

from collections import deque

from drivers.bus import OwnEcho


class FakeSocket:
    """python-can's multicast socket as OwnEcho sees it: what is sent comes back."""

    def __init__(self) -> None:
        self.queue: deque[bytes] = deque()
        self.sent: list[bytes] = []

    def send(self, data: bytes, timeout: float | None = None) -> None:
        self.sent.append(data)
        self.queue.append(data)  # multicast loopback

    def recv(self, timeout: float | None = None) -> tuple[bytes, tuple[str, int], float] | None:
        if not self.queue:
            return None
        return self.queue.popleft(), ("127.0.0.1", 43113), 0.0

    def fileno(self) -> int:
        return 7

    def shutdown(self) -> None:
        self.queue.clear()


def received(echo: OwnEcho) -> list[bytes]:
    out = []
    while echo.inner.queue:
        r = echo.recv(0.0)
        if r is not None:
            out.append(r[0])
    return out


def test_own_frames_are_dropped_and_the_others_kept() -> None:
    sock = FakeSocket()
    echo = OwnEcho(sock)
    echo.send(b"sync")
    sock.queue.append(b"tpdo of a drive")
    echo.send(b"rpdo")
    sock.queue.append(b"sync")  # another node sending the same bytes: received
    assert received(echo) == [b"tpdo of a drive", b"sync"]
    assert echo.dropped == 2 and not echo.pending
    assert echo.fileno() == 7


def test_a_lost_echo_is_forgotten_with_the_next_one() -> None:
    sock = FakeSocket()
    echo = OwnEcho(sock)
    echo.send(b"a")
    echo.send(b"b")
    sock.queue.popleft()  # the echo of a is lost
    assert received(echo) == []
    assert not echo.pending


def test_memory_is_bounded() -> None:
    sock = FakeSocket()
    echo = OwnEcho(sock, limit=8)
    for k in range(100):
        echo.send(bytes([k]))
    assert len(echo.pending) == 8


def test_a_frame_queued_behind_echoes_comes_in_the_same_call() -> None:
    # The master reads with recv(0.0) until None: an echo must not end its read.
    sock = FakeSocket()
    echo = OwnEcho(sock)
    echo.send(b"sync")
    echo.send(b"rpdo")
    sock.queue.append(b"tpdo")
    r = echo.recv(0.0)
    assert r is not None and r[0] == b"tpdo"
    assert echo.recv(0.0) is None and echo.dropped == 2
