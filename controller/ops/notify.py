"""The systemd notify protocol (``sd_notify``) over ``$NOTIFY_SOCKET``.

``READY=1`` when the cell is up, ``STATUS=...`` for ``systemctl status`` (the PackML
state, the unit mode, the recipe and the most urgent alarm: :func:`cell_status`, sent
by :class:`StatusLine` whenever it changes),
``WATCHDOG=1`` keep-alives and ``STOPPING=1`` at a controlled stop. Each message
is one datagram on the Unix socket systemd names in ``$NOTIFY_SOCKET`` (a name
starting with ``@`` is in the abstract namespace). Without the variable (not run
by systemd, or ``Type=simple``) every call is a no-op that returns ``False``.
Sending never raises and never blocks.

The watchdog must prove that the *cyclic scheduler* is alive, not merely that a
thread is: :class:`WatchdogPinger` is ticked from the housekeeping task with the
scheduler's health and sends ``WATCHDOG=1`` only while it is healthy, at half the
interval systemd asks for (``$WATCHDOG_USEC``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
from collections.abc import Mapping
from typing import Any

log = logging.getLogger(__name__)


def watchdog_interval_s(env: Mapping[str, str] | None = None) -> float | None:
    """systemd's watchdog interval in seconds, or ``None`` when not asked for.

    Honours ``$WATCHDOG_PID``: when set to another process the watchdog is not ours.
    """
    e = os.environ if env is None else env
    usec = e.get("WATCHDOG_USEC", "")
    pid = e.get("WATCHDOG_PID", "")
    if not usec.isdigit() or int(usec) == 0:
        return None
    if pid and pid != str(os.getpid()):
        return None
    return int(usec) / 1e6


class Notifier:
    """Sends notify messages to ``socket_path`` (``None``: no-op).

    Use :meth:`from_env` to take ``$NOTIFY_SOCKET``.
    """

    def __init__(self, socket_path: str | None) -> None:
        self.address: str | None = None
        self._sock: socket.socket | None = None
        self.sent = 0
        self.failed = 0
        if socket_path:
            self.address = "\0" + socket_path[1:] if socket_path.startswith("@") else socket_path
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            except OSError as exc:
                log.warning("notify: cannot create a socket: %s", exc)
                self._sock = None

    @classmethod
    def from_env(cls, unset: bool = False) -> Notifier:
        """A notifier for ``$NOTIFY_SOCKET``; ``unset`` removes the variable so that
        child processes (vision workers) do not inherit it."""
        path = os.environ.get("NOTIFY_SOCKET")
        if unset:
            os.environ.pop("NOTIFY_SOCKET", None)
        return cls(path)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *fields: str) -> bool:
        """Send ``fields`` (``"KEY=value"``) as one message; ``True`` when sent."""
        if self._sock is None or self.address is None:
            return False
        data = "\n".join(fields).encode("utf-8", "replace")
        try:
            self._sock.sendto(data, self.address)
        except OSError as exc:
            self.failed += 1
            if self.failed == 1 or self.failed % 1000 == 0:
                log.warning("notify: cannot send to %r: %s", self.address, exc)
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> bool:
        """``READY=1`` (with a ``STATUS=`` line when ``status`` is given)."""
        return self.notify("READY=1", *([f"STATUS={_one_line(status)}"] if status else []))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={_one_line(text)}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str = "") -> bool:
        return self.notify("STOPPING=1", *([f"STATUS={_one_line(status)}"] if status else []))

    def close(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    return " ".join(text.split())


class WatchdogPinger:
    """Decides when to send ``WATCHDOG=1``; tick it from the housekeeping task.

    Args:
        notifier: where to send.
        interval_s: systemd's watchdog interval (see :func:`watchdog_interval_s`);
            ``None`` disables pinging.

    A ping goes out at most every ``interval_s / 2`` seconds of the clock the
    caller passes, and only while ``healthy`` is true: when the scheduler stalls or
    loses cycles, the pings stop and systemd restarts the service.
    """

    def __init__(self, notifier: Notifier, interval_s: float | None) -> None:
        self.notifier = notifier
        self.period_s = None if not interval_s else interval_s / 2.0
        self._last_s: float | None = None
        self.pings = 0

    def tick(self, now_s: float, healthy: bool) -> bool:
        """``now_s``: a monotonic clock reading in seconds. ``True`` when it pinged."""
        if self.period_s is None or not healthy:
            return False
        if self._last_s is not None and now_s - self._last_s < self.period_s:
            return False
        self._last_s = now_s
        if self.notifier.watchdog():
            self.pings += 1
            return True
        return False


def cell_status(
    packml_state: str,
    substate: str,
    mode: str,
    recipe: str,
    alarm: Mapping[str, Any] | None = None,
    more_alarms: int = 0,
) -> str:
    """The ``STATUS=`` line: ``Execute (WAIT), production, recipe potato`` and, when an
    alarm is shown, ``; ALARM 1002 guard_open (high, active, unacknowledged): guard door
    open`` (``; +N more alarms`` when there are others)."""
    text = f"{packml_state} ({substate}), {mode.lower()}, recipe {recipe or '-'}"
    if alarm is not None:
        state = str(alarm.get("state", ""))
        words = {
            "unack_active": "active, unacknowledged",
            "ack_active": "active, acknowledged",
            "unack_cleared": "cleared, unacknowledged",
        }.get(state, state)
        text += (
            f"; ALARM {alarm.get('id')} {alarm.get('code')} ({alarm.get('severity')},"
            f" {words}): {alarm.get('message')}"
        )
        if more_alarms:
            text += f"; +{more_alarms} more alarm{'s' if more_alarms > 1 else ''}"
    return text


class StatusLine:
    """Sends ``STATUS=`` when its text changes (never more often)."""

    def __init__(self, notifier: Notifier) -> None:
        self.notifier = notifier
        self.text = ""
        self.sent = 0

    def update(self, text: str) -> bool:
        """``True`` when ``text`` differs from the last one and was sent."""
        text = _one_line(text)
        if text == self.text:
            return False
        self.text = text
        if self.notifier.status(text):
            self.sent += 1
            return True
        return False
