"""HIL harness: a private network namespace with processes on one CAN transport.

The ``hil`` fixture starts a long-lived holder process in a new network namespace
(``unshare -n``; loopback up, ``239.0.0.0/8`` routed to ``lo``) and runs every
command given to :meth:`HilNamespace.spawn` inside the SAME namespace through
``nsenter --net=/proc/PID/ns/net``. Where ``ip link add vcan0 type vcan`` works in
that namespace the bus is SocketCAN ``vcan0``, else python-can ``udp_multicast`` on
:data:`MULTICAST_GROUP`, which cannot leave the namespace. A cell of several buses
takes the next ones from there (``--bus-channel`` counts up: vcan1 ... or the groups
239.74.163.3 ...; :data:`VCAN_COUNT` vcan interfaces are made). On teardown every spawned
process group and the holder are terminated, then killed, whatever the test outcome.

Reuse: ``hil.spawn(argv, name=...)`` starts any command (e.g. ``controller run``);
``hil.bus_args`` gives ``["--bus-interface", ..., "--bus-channel", ...]``;
``hil.start_sim(...)`` starts ``python -m sim_hw`` with a control socket.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
PYTHON = sys.executable
MULTICAST_GROUP = "239.74.163.2"
VCAN_COUNT = 4
"""vcan0 .. vcan3: enough for the buses of config/cell.yaml."""
NS_SETUP = "ip link set lo up && ip route add 239.0.0.0/8 dev lo"
READY_TIMEOUT_S = 5.0
TERM_GRACE_S = 3.0
RT_PRIORITY = 40
"""SCHED_FIFO priority of spawned processes (they sleep between cycles, never spin)."""


def _skip_reason() -> str | None:
    if os.geteuid() != 0:
        return "HIL needs root for unshare -n"
    for tool in ("unshare", "nsenter", "ip"):
        if shutil.which(tool) is None:
            return f"HIL needs {tool}"
    probe = subprocess.run(
        ["unshare", "-n", "sh", "-c", NS_SETUP], capture_output=True, text=True, check=False
    )
    if probe.returncode != 0:
        return f"unshare -n not permitted here: {probe.stderr.strip()}"
    return None


class HilNamespace:
    """A private network namespace and the processes started in it."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.holder = subprocess.Popen(
            ["unshare", "-n", "sh", "-c", f"{NS_SETUP} && exec sleep 3600"],
            start_new_session=True,
        )
        self.procs: list[tuple[str, subprocess.Popen[str], IO[str]]] = []
        deadline = time.monotonic() + READY_TIMEOUT_S
        while True:
            routes = subprocess.run(
                self._enter(["ip", "route"]), capture_output=True, text=True, check=False
            )
            if "239.0.0.0/8" in routes.stdout:
                break
            if time.monotonic() > deadline or self.holder.poll() is not None:
                self.close()
                raise RuntimeError(f"network namespace not ready: {routes.stderr}")
            time.sleep(0.02)
        vcan = subprocess.run(
            self._enter(["ip", "link", "add", "vcan0", "type", "vcan"]),
            capture_output=True,
            check=False,
        )
        if vcan.returncode == 0:
            for k in range(1, VCAN_COUNT):
                subprocess.run(
                    self._enter(["ip", "link", "add", f"vcan{k}", "type", "vcan"]), check=True
                )
            for k in range(VCAN_COUNT):
                subprocess.run(self._enter(["ip", "link", "set", f"vcan{k}", "up"]), check=True)
            self.interface, self.channel = "socketcan", "vcan0"
        else:
            self.interface, self.channel = "udp_multicast", MULTICAST_GROUP

    @property
    def netns(self) -> str:
        return f"/proc/{self.holder.pid}/ns/net"

    def _enter(self, argv: Sequence[str]) -> list[str]:
        return ["nsenter", f"--net={self.netns}", "--", *argv]

    @property
    def bus_args(self) -> list[str]:
        """Command-line options naming the namespace's bus (the first of several: the
        others follow it, :func:`drivers.config.bus_channels`)."""
        return ["--bus-interface", self.interface, "--bus-channel", self.channel]

    def spawn(
        self,
        argv: Sequence[str],
        *,
        name: str,
        env: dict[str, str] | None = None,
        rt_priority: int | None = RT_PRIORITY,
    ) -> subprocess.Popen[str]:
        """Start ``argv`` inside the namespace in its own process group.

        With ``rt_priority`` (and ``chrt`` present) it runs under SCHED_FIFO, so the
        load of other work on the machine does not stall its cycles. stdout is piped
        (read it with :meth:`events`), stderr goes to ``<workdir>/<name>.err``.
        """
        if rt_priority is not None and shutil.which("chrt"):
            argv = ["chrt", "-f", str(rt_priority), *argv]
        err = open(self.workdir / f"{name}.err", "w")  # noqa: SIM115
        full_env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
        full_env.update(env or {})
        proc = subprocess.Popen(
            self._enter(argv),
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
            env=full_env,
            start_new_session=True,
        )
        self.procs.append((name, proc, err))
        return proc

    def start_sim(
        self,
        *extra: str,
        control: Path | None = None,
        cell: str = "config/cell-one-gantry.yaml",
    ) -> tuple[subprocess.Popen[str], Path]:
        """Start ``python -m sim_hw`` on the namespace's bus with the cell file ``cell``;
        returns (process, control socket)."""
        sock = control or self.workdir / "sim.sock"
        proc = self.spawn(
            [
                PYTHON,
                "-m",
                "sim_hw",
                "--cell",
                str(ROOT / cell),
                *self.bus_args,
                "--control",
                str(sock),
                *extra,
            ],
            name="sim_hw",
        )
        assert proc.stdout is not None
        line = proc.stdout.readline()
        if "nodes on" not in line:
            raise RuntimeError(f"sim_hw did not start: {line!r} {self.stderr('sim_hw')}")
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not sock.exists():
            if time.monotonic() > deadline:
                raise RuntimeError("sim_hw control socket did not appear")
            time.sleep(0.01)
        return proc, sock

    def stderr(self, name: str) -> str:
        p = self.workdir / f"{name}.err"
        return p.read_text() if p.exists() else ""

    @staticmethod
    def events(proc: subprocess.Popen[str], timeout_s: float) -> Iterator[dict[str, Any]]:
        """JSON lines from a process's stdout until it exits or ``timeout_s`` passes."""
        assert proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                return
            with contextlib.suppress(json.JSONDecodeError):
                yield json.loads(line)

    def _signal_group(self, proc: subprocess.Popen[str], sig: int) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)

    def kill(self, proc: subprocess.Popen[str], sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to the process group of ``proc`` (e.g. kill -9 the controller)."""
        self._signal_group(proc, sig)

    def close(self) -> None:
        """Terminate everything started here (TERM, then KILL), then the holder."""
        for _, proc, _ in self.procs:
            if proc.poll() is None:
                self._signal_group(proc, signal.SIGTERM)
        deadline = time.monotonic() + TERM_GRACE_S
        for _, proc, err in self.procs:
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self._signal_group(proc, signal.SIGKILL)
                proc.wait(timeout=TERM_GRACE_S)
            self._signal_group(proc, signal.SIGKILL)  # stragglers of the group
            if proc.stdout is not None:
                proc.stdout.close()
            err.close()
        self._signal_group(self.holder, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.holder.wait(timeout=TERM_GRACE_S)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@pytest.fixture
def hil(tmp_path: Path) -> Iterator[HilNamespace]:
    """A private network namespace; everything spawned in it is gone after the test."""
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    ns = HilNamespace(tmp_path)
    try:
        yield ns
    finally:
        ns.close()
        groups = [p.pid for _, p, _ in ns.procs] + [ns.holder.pid]
        # Killed processes need a moment to be reaped (orphaned children included).
        deadline = time.monotonic() + TERM_GRACE_S
        left = [g for g in groups if _group_alive(g)]
        while left and time.monotonic() < deadline:
            time.sleep(0.05)
            left = [g for g in groups if _group_alive(g)]
        assert not left, f"processes left behind: {left}"
