"""The HMI's side of the control socket: one connection, kept open, shared by the
poller (status at :data:`POLL_S`) and the commands of the page's users.

Every open page reads the same latest status: five pages cost the daemon one status
request per poll, not five.
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

POLL_S = 0.05
"""The status poll period (20 Hz: the page updates at 10 Hz or more)."""
RETRY_S = 0.25
"""The poll period while the daemon does not answer with a status."""
REQUEST_TIMEOUT_S = 5.0
RECIPE_TIMEOUT_S = 40.0


class ControlLink:
    """A persistent control-socket client; :meth:`call` is thread-safe."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._sock: socket.socket | None = None
        self._buf = bytearray()
        self._lock = threading.Lock()

    def _connect(self, timeout_s: float) -> socket.socket:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(timeout_s)
        try:
            sock.connect(str(self.path))
        except OSError:
            sock.close()
            raise
        self._buf.clear()
        return sock

    def close(self) -> None:
        with self._lock:
            self._drop()

    def _drop(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None
        self._buf.clear()

    def call(
        self, payload: Mapping[str, Any], timeout_s: float = REQUEST_TIMEOUT_S
    ) -> dict[str, Any]:
        """One request, one reply; a broken connection is made again once. A daemon
        that does not answer gives ``{"ok": false, "error": ...}``, never an exception."""
        line = json.dumps(dict(payload), separators=(",", ":")).encode() + b"\n"
        with self._lock:
            for attempt in (0, 1):
                try:
                    if self._sock is None:
                        self._sock = self._connect(timeout_s)
                    self._sock.settimeout(timeout_s)
                    self._sock.sendall(line)
                    return self._read_reply()
                except (OSError, ValueError) as exc:
                    self._drop()
                    if attempt:
                        return {"ok": False, "error": f"no controller on {self.path}: {exc}"}
            raise AssertionError("unreachable")

    def _read_reply(self) -> dict[str, Any]:
        assert self._sock is not None
        while b"\n" not in self._buf:
            chunk = self._sock.recv(65536)
            if not chunk:
                raise ConnectionResetError("the controller closed the connection")
            self._buf += chunk
        nl = self._buf.index(b"\n")
        raw = bytes(self._buf[:nl])
        del self._buf[: nl + 1]
        reply = json.loads(raw)
        if not isinstance(reply, dict):
            raise ValueError("reply is not a JSON object")
        return reply


class StatusPoller:
    """A thread that polls the status and hands the latest to every waiting page."""

    def __init__(self, link: ControlLink, period_s: float = POLL_S) -> None:
        self.link = link
        self.period_s = period_s
        self._cond = threading.Condition()
        self._seq = 0
        self._latest: bytes = b'{"ok":false,"error":"no status yet"}'
        self.latest_reply: dict[str, Any] = {}
        """The latest status as a mapping (replaced, never changed)."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hmi-poller", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._thread.join(2.0)

    def latest(self) -> tuple[int, bytes]:
        with self._cond:
            return self._seq, self._latest

    def wait_newer(self, seq: int, timeout_s: float) -> tuple[int, bytes]:
        """The first status after ``seq`` (or the same one after ``timeout_s``)."""
        with self._cond:
            self._cond.wait_for(lambda: self._seq != seq or self._stop.is_set(), timeout_s)
            return self._seq, self._latest

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            reply = self.link.call({"cmd": "status", "view": True}, timeout_s=2.0)
            reply["hmi_time_s"] = time.time()
            data = json.dumps(reply, separators=(",", ":"), default=str).encode()
            with self._cond:
                self._seq += 1
                self._latest = data
                self.latest_reply = reply
                self._cond.notify_all()
            next_t += self.period_s
            now = time.monotonic()
            if not reply.get("ok"):
                next_t = now + RETRY_S  # no daemon, or no status yet: ask less often
            elif next_t < now:
                next_t = now  # late (a slow reply): the next at once, no catching up
            self._stop.wait(next_t - now)
