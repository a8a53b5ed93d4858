"""The HMI as a child of ``controller run``: started after the control socket is up,
restarted when it dies (at most every :data:`RESTART_S`), ended with the daemon.

It is a separate interpreter (``python -m controller.hmi``): page traffic, however
heavy, shares neither the operations process's interpreter lock nor the scan's, and
it is started after the operations process has moved off the scan's CPUs, so it
inherits that affinity.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from controller.configuration.cell import CellConfig
from controller.hmi.users import UsersFileError, load_users

log = logging.getLogger("controller.hmi")

RESTART_S = 5.0
STOP_S = 2.0


class HmiStartupError(RuntimeError):
    """The HMI cannot start (port taken, users file unreadable): the daemon exits 2."""


def preflight(cell: CellConfig) -> None:
    """Before the bus: the users file reads and the port is free. Raise
    :class:`HmiStartupError`."""
    hmi = cell.hmi
    if not hmi.port:
        return
    if hmi.users_file:
        try:
            load_users(cell.resolve(hmi.users_file))
        except UsersFileError as exc:
            raise HmiStartupError(f"hmi.users_file: {exc}") from None
    family = socket.AF_INET6 if ":" in hmi.address else socket.AF_INET
    probe = socket.socket(family, socket.SOCK_STREAM)
    try:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        probe.bind((hmi.address, hmi.port))
    except OSError as exc:
        raise HmiStartupError(
            f"hmi.port = {hmi.port}: cannot listen on {hmi.address}:{hmi.port}:"
            f" {exc.strerror or exc}"
        ) from None
    finally:
        probe.close()


class HmiChild:
    """``python -m controller.hmi`` for this daemon's cell file and control socket."""

    def __init__(self, cell_file: str | Path, socket_path: str | Path) -> None:
        self.argv = [
            sys.executable,
            "-m",
            "controller.hmi",
            "--cell",
            str(cell_file),
            "--socket",
            str(socket_path),
            "--parent-pid",
            str(os.getpid()),
        ]
        self.proc: subprocess.Popen[bytes] | None = None
        self._started_s = 0.0
        self.restarts = 0

    @classmethod
    def for_cell(
        cls, cell: CellConfig, cell_file: str | Path, socket_path: str | Path
    ) -> HmiChild | None:
        return cls(cell_file, socket_path) if cell.hmi.port else None

    def start(self) -> None:
        self._started_s = time.monotonic()
        # Its output goes where the daemon's stderr goes (the journal).
        self.proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)

    def tick(self) -> int | None:
        """From the operations loop: start it again if it ended; its exit code then."""
        if self.proc is None or self.proc.poll() is None:
            return None
        if time.monotonic() - self._started_s < RESTART_S:
            return None
        code = self.proc.returncode
        self.restarts += 1
        self.start()
        return code

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(STOP_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.proc.wait(STOP_S)
        self.proc = None
