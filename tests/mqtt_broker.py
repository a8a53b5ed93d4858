"""Debian's mosquitto for the MQTT tests: started on a free loopback port with a
generated configuration (persistence on, anonymous clients allowed), stopped and
restarted on request, always ended at teardown.

``Mosquitto(workdir).start()`` runs it on this machine's loopback; give ``spawn``
(e.g. :meth:`tests.hil.conftest.HilNamespace.spawn`) to run it in a private network
namespace instead.
"""

from __future__ import annotations

import contextlib
import os
import pwd
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import pytest

MOSQUITTO = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
START_TIMEOUT_S = 10.0


def need_mosquitto() -> None:
    """Skip (with the install hint) where Debian's mosquitto is missing."""
    if not Path(MOSQUITTO).is_file():
        pytest.skip("needs Debian's mosquitto (apt-get install mosquitto; .ci/setup does)")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


Spawn = Callable[..., "subprocess.Popen[str]"]


class Mosquitto:
    """One broker: its config, its persistence folder, its process."""

    def __init__(
        self,
        workdir: Path,
        port: int | None = None,
        spawn: Spawn | None = None,
        ready: Callable[[int], bool] | None = None,
    ) -> None:
        self.workdir = workdir
        self.port = port or free_port()
        self._spawn = spawn
        self._ready = ready or _port_open
        self.proc: subprocess.Popen[Any] | None = None
        self.starts = 0
        data = workdir / "mosquitto-data"
        data.mkdir(parents=True, exist_ok=True)
        self.log = workdir / "mosquitto.log"
        self.conf = workdir / "mosquitto.conf"
        self.conf.write_text(
            f"listener {self.port} 127.0.0.1\n"
            # Started as root, mosquitto would drop to the user mosquitto, which cannot
            # write its persistence here: it stays the test's user.
            f"user {pwd.getpwuid(os.geteuid()).pw_name}\n"
            "allow_anonymous true\n"
            "persistence true\n"
            f"persistence_location {data}/\n"
            "autosave_interval 1\n"
            "max_queued_messages 0\n"
            "max_inflight_messages 0\n"
            f"log_dest file {self.log}\n"
            "log_type error\nlog_type warning\nlog_type notice\n"
        )

    def argv(self) -> Sequence[str]:
        return [MOSQUITTO, "-c", str(self.conf)]

    def start(self) -> Mosquitto:
        if self._spawn is not None:
            self.proc = self._spawn(self.argv(), name=f"mosquitto{self.starts}", rt_priority=None)
        else:
            self.proc = subprocess.Popen(
                self.argv(),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,
            )
        self.starts += 1
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self._ready(self.port):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                text = self.log.read_text() if self.log.exists() else ""
                raise RuntimeError(f"mosquitto did not start on port {self.port}: {text[-2000:]}")
            time.sleep(0.05)
        return self

    def stop(self, sig: int = signal.SIGTERM) -> None:
        """End the broker (SIGTERM: it saves its sessions and queued messages first)."""
        if self.proc is None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, sig)
        try:
            self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=5.0)
        self.proc = None

    def restart(self, down_s: float = 1.0) -> None:
        self.stop()
        time.sleep(down_s)
        self.start()

    def __enter__(self) -> Mosquitto:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop(signal.SIGKILL)


def _port_open(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False
