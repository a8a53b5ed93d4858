"""Debian's PostgreSQL for the plant database tests: a private server of its own.

``Postgres().start()`` makes a cluster with ``initdb`` in a fresh temporary folder
and runs it with ``pg_ctl``: no TCP at all (``listen_addresses=''``), its Unix socket
in that folder, password logins only (SCRAM) for its one role ``plant``. As root (CI,
the developers' machines) initdb refuses to run, so the server runs as the
``postgres`` system user that Debian's package creates, owner of the folder. ``stop()``
ends it (``pg_ctl stop -m fast``, then the postmaster's process group if that did not
do), and removes the folder: cluster, socket, log; nothing is left behind.

Every call is bounded in time; a server that does not come up raises with its log.
"""

from __future__ import annotations

import contextlib
import glob
import os
import pwd
import secrets
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

START_TIMEOUT_S = 60
STEP_TIMEOUT_S = 120.0
ROLE = "plant"


def pg_bin() -> Path | None:
    """The newest ``/usr/lib/postgresql/N/bin`` with initdb, pg_ctl and postgres."""
    found = []
    for initdb in glob.glob("/usr/lib/postgresql/*/bin/initdb"):
        bindir = Path(initdb).parent
        if (bindir / "pg_ctl").is_file() and (bindir / "postgres").is_file():
            with contextlib.suppress(ValueError):
                found.append((int(bindir.parent.name), bindir))
    return max(found)[1] if found else None


def need_postgres() -> Path:
    """The server's binaries; skipped with the install hint where they are missing
    (where CI is set, a failure: CI installs them, so there the tests must run)."""
    bindir = pg_bin()
    if bindir is None:
        why = "needs Debian's postgresql (apt-get install postgresql; .ci/setup does)"
        if os.environ.get("CI"):
            pytest.fail(why)
        pytest.skip(why)
    if os.geteuid() == 0:
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            pytest.fail("running as root needs the user 'postgres' (Debian's postgresql makes it)")
    return bindir


class Postgres:
    """One private cluster: its folder (data, socket, log), its role's password."""

    def __init__(self, bindir: Path) -> None:
        self.bindir = bindir
        self.password = secrets.token_urlsafe(12)
        self.root = Path(tempfile.mkdtemp(prefix="plant-pg-"))
        self.data = self.root / "data"
        self.socket_dir = self.root
        self.log = self.root / "server.log"
        self.pid: int | None = None
        self._user: pwd.struct_passwd | None = None
        if os.geteuid() == 0:
            self._user = pwd.getpwnam("postgres")
            os.chown(self.root, self._user.pw_uid, self._user.pw_gid)
        os.chmod(self.root, 0o700)

    # -- the server's own commands, as its user ------------------------------------------

    def _run(self, *argv: str) -> subprocess.CompletedProcess[str]:
        cmd = list(argv)
        if self._user is not None:
            cmd = ["setpriv", "--reuid", str(self._user.pw_uid), "--regid",
                   str(self._user.pw_gid), "--init-groups", "--", *cmd]  # fmt: skip
        return subprocess.run(
            cmd,
            capture_output=True,
            text=True,
            timeout=STEP_TIMEOUT_S,
            cwd=self.root,
            env={**os.environ, "LC_ALL": "C.UTF-8", "LANG": "C.UTF-8"},
        )

    def start(self) -> Postgres:
        """initdb and pg_ctl start; on a failure the folder is removed and the error
        raised with the server's words."""
        try:
            return self._start()
        except BaseException:
            self.stop()
            raise

    def _start(self) -> Postgres:
        pwfile = self.root / "pw"
        pwfile.write_text(self.password + "\n")
        if self._user is not None:
            os.chown(pwfile, self._user.pw_uid, self._user.pw_gid)
        try:
            done = self._run(
                str(self.bindir / "initdb"), "-D", str(self.data), "-U", ROLE,
                f"--pwfile={pwfile}", "--auth=scram-sha-256", "--encoding=UTF8",
                "--no-instructions", "--no-sync",
            )  # fmt: skip
        finally:
            pwfile.unlink()
        if done.returncode != 0:
            raise RuntimeError(f"initdb failed: {done.stdout[-2000:]}{done.stderr[-2000:]}")
        options = (
            f"-c listen_addresses='' -c unix_socket_directories='{self.socket_dir}'"
            " -c fsync=off -c shared_buffers=16MB -c max_connections=20"
        )
        done = self._run(
            str(self.bindir / "pg_ctl"), "start", "-D", str(self.data), "-l", str(self.log),
            "-w", "-t", str(START_TIMEOUT_S), "-o", options,
        )  # fmt: skip
        text = self.log.read_text(errors="replace") if self.log.exists() else ""
        if done.returncode != 0:
            raise RuntimeError(f"PostgreSQL did not start: {done.stderr[-1000:]} {text[-2000:]}")
        self.pid = int((self.data / "postmaster.pid").read_text().split()[0])
        return self

    def url(self, database: str = "postgres", password: str | None = None) -> str:
        """A libpq URL of ``database`` through the socket, as the role (its password
        unless another is given)."""
        pw = self.password if password is None else password
        return f"postgresql://{ROLE}:{pw}@/{database}?host={self.socket_dir}"

    def create_database(self, name: str) -> str:
        """A new empty database; its URL."""
        import psycopg

        with psycopg.connect(self.url(), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')  # a test's own name, not user input
        return self.url(name)

    def running(self) -> bool:
        """Whether the postmaster is there (a zombie not yet reaped is not)."""
        if self.pid is None:
            return False
        try:
            stat = Path(f"/proc/{self.pid}/stat").read_text()
        except OSError:
            return False
        return stat.rpartition(")")[2].split()[0] not in ("Z", "X")

    def stop(self) -> None:
        """End the server and remove its folder (data, socket, log)."""
        pidfile = self.data / "postmaster.pid"
        if self.pid is None and pidfile.exists():  # a start that failed half-way
            with contextlib.suppress(OSError, ValueError, IndexError):
                self.pid = int(pidfile.read_text().split()[0])
        if pidfile.exists():
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._run(str(self.bindir / "pg_ctl"), "stop", "-D", str(self.data), "-m",
                          "fast", "-w", "-t", "30")  # fmt: skip
        if self.pid is not None and self.running():
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.pid, signal.SIGKILL)  # pg_ctl started it in its own session
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(self.pid, signal.SIGKILL)
            deadline = time.monotonic() + 10.0
            while self.running() and time.monotonic() < deadline:
                time.sleep(0.05)
        shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> Postgres:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
