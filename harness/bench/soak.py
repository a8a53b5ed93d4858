"""``controller bench soak --minutes M``: the daemon and sim_hw in real time, faults
injected at random times and cleared, for M minutes; prints one JSON report.

Both processes run in a private network namespace (``unshare -n``, loopback only,
``239.0.0.0/8`` routed to ``lo``) on python-can's ``udp_multicast`` transport, so no
frame leaves the machine; it needs root. This process stays outside and talks to
both through their Unix control sockets: sim_hw's fault injection line protocol
(:mod:`sim_hw.control`) and the daemon's control socket (:mod:`controller.ops.control`,
what ``cellctl`` uses).

Each fault is injected while the cell is working (WAIT or busy), must bring the cell
to ABORTING / ABORTED (detected), is then cleared at sim_hw, and the cell is cleared,
reset and started until it is back in WAIT (handled). The report:

* ``cycles``, ``lost_cycles``, ``overruns`` of the daemon's fast task;
* ``faults``: injected, detected, handled, per kind, the unhandled ones, and
  faults nobody injected (the cell's own; recorded, then reset like the others);
* ``records``: objects seen by the cell, object rows written (must be equal),
  rows still in flight when the daemon stopped, records dropped;
* ``machine_pauses``: the times every CPU of the machine stopped at once
  (:mod:`harness.bench.pauses`; a virtual machine whose host stops it), and for each
  fault nobody injected, whether it came at one (``not_injected_at``);
* ``rss_kib``: the daemon's resident memory at start (cell in WAIT), after a warm-up
  (``WARM_UP_S`` or a quarter of the run) and at the end, and the growth in percent.

Exit code 0 when every injected fault was handled, no other fault happened and the
records are complete,
1 otherwise, 2 when the soak cannot run here (no root, no ``unshare``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import random
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from controller.ops.control import ControlClientError, request
from harness.bench.pauses import PauseProbe, at_pause, utc
from sim_hw.control import send_command

ROOT = Path(__file__).resolve().parents[2]
GROUP = "239.74.163.2"
NS_SETUP = "ip link set lo up && ip route add 239.0.0.0/8 dev lo"
RT_PRIORITY = 40
READY_S = 30.0
DETECT_S = 5.0
RECOVER_S = 30.0
POLL_S = 0.2
RUNNING = ("WAIT", "APPROACH", "PROCESS", "NEXT")
ABORT_STATES = ("ABORTING", "ABORTED")
"""States in which a fault is injected (the cell producing)."""
SIM_RT_PRIORITY = 70
"""sim_hw's SCHED_FIFO priority: below the daemon's scan thread (80 in config/cell.yaml)."""
STOP_S = 20.0
WARM_UP_S = 60.0  # resident memory is also sampled this long after WAIT (caches filled)
OBJECTS_PER_MINUTE = 120  # at 0.5 m/s and 150-300 mm gaps about 100 pass a minute


@dataclass(frozen=True)
class FaultKind:
    """A fault sim_hw can inject, how to clear it, and what the cell must show."""

    name: str
    inject: str
    clear: str | None
    hold_s: float = 0.5


FAULTS: tuple[FaultKind, ...] = (
    FaultKind("estop", "estop open", "estop close"),
    FaultKind("drive_fault", "trip axis_y 0x2310", None),
    FaultKind("drive_fault_persistent", "trip axis_x 0x3210 persistent", "clear axis_x", 1.0),
    FaultKind("node_silent", "silence axis_z on", "silence axis_z off"),
    FaultKind("encoder_silent", "silence belt_encoder on", "silence belt_encoder off"),
    FaultKind("tpdo_drop", "drop axis_x 10", None),
    FaultKind("error_frames", "errorframes 3", None),
    FaultKind("encoder_jump", "encoder jump 2000", None),
    FaultKind("encoder_freeze", "encoder freeze", "encoder release", 1.0),
    FaultKind("node_reset", "powercycle axis_z", None, 1.0),
)
FAULT_NAMES = tuple(f.name for f in FAULTS)


@dataclass
class Tally:
    injected: int = 0
    detected: int = 0
    handled: int = 0
    per_kind: dict[str, list[int]] = field(default_factory=dict)
    unhandled: list[str] = field(default_factory=list)

    def count(self, kind: str, column: int) -> None:
        self.per_kind.setdefault(kind, [0, 0, 0])[column] += 1


class Namespace:
    """A private network namespace (a holder process) and processes started in it."""

    def __init__(self, workdir: Path, lifetime_s: float) -> None:
        self.workdir = workdir
        self.holder = subprocess.Popen(
            ["unshare", "-n", "sh", "-c", f"{NS_SETUP} && exec sleep {math.ceil(lifetime_s)}"],
            start_new_session=True,
        )
        self.procs: list[tuple[subprocess.Popen[bytes], IO[bytes]]] = []
        deadline = time.monotonic() + 5.0
        while True:
            out = subprocess.run(self.enter(["ip", "route"]), capture_output=True, text=True)
            if "239.0.0.0/8" in out.stdout:
                break
            if time.monotonic() > deadline or self.holder.poll() is not None:
                self.close()
                raise RuntimeError(f"network namespace not ready: {out.stderr.strip()}")
            time.sleep(0.02)
        # SocketCAN where the kernel has vcan, else udp_multicast (it cannot leave
        # this namespace: loopback only).
        vcan = subprocess.run(
            self.enter(["ip", "link", "add", "vcan0", "type", "vcan"]),
            capture_output=True,
            text=True,
            check=False,
        )
        if vcan.returncode == 0:
            subprocess.run(self.enter(["ip", "link", "set", "vcan0", "up"]), check=True)
            self.bus_args = ["--bus-interface", "socketcan", "--bus-channel", "vcan0"]
        else:
            self.bus_args = ["--bus-interface", "udp_multicast", "--bus-channel", GROUP]
        names = subprocess.run(
            self.enter([sys.executable, "-c", "import socket; print(socket.if_nameindex())"]),
            capture_output=True,
            text=True,
        ).stdout
        allowed = 2 if vcan.returncode == 0 else 1
        if "'lo'" not in names or names.count("(") > allowed:
            self.close()
            raise RuntimeError(f"namespace has more than loopback: {names.strip()}")

    def enter(self, argv: Sequence[str]) -> list[str]:
        return ["nsenter", f"--net=/proc/{self.holder.pid}/ns/net", "--", *argv]

    def spawn(self, argv: Sequence[str], name: str, rt: bool = True) -> subprocess.Popen[bytes]:
        """Start ``argv`` in the namespace (under SCHED_FIFO at ``RT_PRIORITY`` when
        ``rt``), its output to ``NAME.log``."""
        if rt and shutil.which("chrt"):
            argv = ["chrt", "-f", str(RT_PRIORITY), *argv]
        log = open(self.workdir / f"{name}.log", "wb")  # noqa: SIM115
        env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
        proc = subprocess.Popen(
            self.enter(argv),
            cwd=ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        self.procs.append((proc, log))
        return proc

    def close(self) -> None:
        for proc, _ in self.procs:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
        for proc, log in self.procs:
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5.0)
            log.close()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.holder.pid, signal.SIGKILL)
        self.holder.wait(timeout=5.0)


def _cannot_run() -> str | None:
    if os.geteuid() != 0:
        return "the soak needs root for unshare -n"
    for tool in ("unshare", "nsenter", "ip"):
        if shutil.which(tool) is None:
            return f"the soak needs {tool}"
    return None


def rss_kib(pid: int) -> int:
    """Resident set size (KiB) of ``pid`` from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def _wait(cond: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(POLL_S)
    return cond()


class Soak:
    def __init__(self, args: argparse.Namespace, workdir: Path) -> None:
        self.args = args
        self.workdir = workdir
        self.ctrl_sock = workdir / "control.sock"
        self.sim_sock = workdir / "sim.sock"
        self.db = workdir / "production.sqlite"
        self.rng = random.Random(args.seed)
        self.tally = Tally()
        self.last_status: dict[str, Any] = {}
        self.spontaneous: list[str] = []
        self.spontaneous_at: list[float] = []
        """When each fault nobody injected was seen (Unix time)."""
        self.probe = PauseProbe(workdir)
        self.transport = "udp_multicast"

    def status(self) -> dict[str, Any]:
        try:
            reply = request(self.ctrl_sock, {"cmd": "status"}, timeout_s=2.0)
        except ControlClientError:
            return self.last_status
        st = reply.get("status", reply)
        if isinstance(st, dict) and "state" in st:
            self.last_status = st
        return self.last_status

    def state(self) -> str:
        return str(self.status().get("state", ""))

    def sim(self, line: str) -> bool:
        try:
            return bool(send_command(self.sim_sock, line).get("ok"))
        except OSError:
            return False

    def command(self, name: str) -> bool:
        try:
            reply = request(self.ctrl_sock, {"cmd": name}, timeout_s=2.0)
        except ControlClientError:
            return False
        return reply.get("ok") is True

    def next_fault_kind(self) -> FaultKind:
        """A random fault of the list, or the ``--faults`` given, in turn."""
        if self.args.faults:
            names = self.args.faults.split(",")
            name = names[self.tally.injected % len(names)]
            return next(f for f in FAULTS if f.name == name)
        return self.rng.choice(FAULTS)

    def stop_cell(self) -> bool:
        """Stop the cell (belt and axes to rest) and wait for STOPPED."""
        deadline = time.monotonic() + STOP_S
        while time.monotonic() < deadline:
            st = self.state()
            if st == "STOPPED":
                return True
            if st in ABORT_STATES:
                # Aborted: the belt ramps down on its own; wait for it to stand.
                if abs(float(self.status().get("belt", {}).get("v_mm_s", 1.0))) < 1.0:
                    return True
            else:
                with contextlib.suppress(ControlClientError):
                    request(self.ctrl_sock, {"cmd": "stop"}, timeout_s=2.0)
            time.sleep(POLL_S)
        return False

    def recover(self) -> bool:
        """As an operator: Clear an abort, Reset a stopped cell, Start an idle one, until
        the cell produces again (refusals are expected while the cause persists)."""
        deadline = time.monotonic() + RECOVER_S
        while time.monotonic() < deadline:
            st = self.state()
            if st in RUNNING:  # back in production (WAIT may last less than a poll)
                return True
            step = {"ABORTED": "clear", "STOPPED": "reset", "IDLE": "start"}.get(st)
            if step is not None:
                self.command(step)
            time.sleep(POLL_S)
        return False

    def one_fault(self, fault: FaultKind) -> None:
        t = self.tally
        t.injected += 1
        t.count(fault.name, 0)
        if not self.sim(fault.inject):
            t.unhandled.append(f"{fault.name}: injection refused")
            return
        if not _wait(lambda: self.state() in ABORT_STATES, DETECT_S):
            t.unhandled.append(f"{fault.name}: not detected (state {self.state()})")
            if fault.clear:
                self.sim(fault.clear)
            return
        t.detected += 1
        t.count(fault.name, 1)
        time.sleep(fault.hold_s)
        if fault.clear:
            self.sim(fault.clear)
        if self.recover():
            t.handled += 1
            t.count(fault.name, 2)
        else:
            t.unhandled.append(
                f"{fault.name}: not recovered (state {self.state()}, fault"
                f" {self.last_status.get('faults', {}).get('active')})"
            )

    def run(self) -> dict[str, Any]:
        a = self.args
        seconds = a.minutes * 60.0
        cam = self.workdir / "camera"
        cam.mkdir(exist_ok=True)
        objects = max(10, math.ceil(a.minutes * OBJECTS_PER_MINUTE))
        ns = Namespace(self.workdir, seconds + 300.0)
        self.transport = ns.bus_args[1]
        cell = str(ROOT / a.cell)
        try:
            ns.spawn(
                [
                    sys.executable,
                    "-m",
                    "sim_hw",
                    "--cell",
                    cell,
                    *ns.bus_args,
                    "--objects",
                    str(objects),
                    "--seed",
                    str(a.seed),
                    "--gap-mm",
                    "150",
                    "300",
                    "--camera-dir",
                    str(cam),
                    "--control",
                    str(self.sim_sock),
                    # Field devices do not stall; a simulation that does (a loaded
                    # machine) shows up as the cell's own faults.
                    "--rt-priority",
                    str(SIM_RT_PRIORITY),
                ],
                "sim_hw",
            )
            if not _wait(self.sim_sock.exists, READY_S):
                raise RuntimeError("sim_hw did not open its control socket")
            daemon = ns.spawn(
                [
                    sys.executable,
                    "-m",
                    "harness.cli",
                    "run",
                    "--cell",
                    cell,
                    "--recipe",
                    str(ROOT / a.recipe),
                    *ns.bus_args,
                    "--socket",
                    str(self.ctrl_sock),
                    "--records",
                    str(self.db),
                    "--vision",
                    "oracle",
                    "--camera-dir",
                    str(cam),
                    *(["--trace", str(self.workdir / "trace.log")] if a.trace else []),
                ],
                "daemon",
            )
            if not _wait(lambda: self.state() == "STOPPED", READY_S):
                raise RuntimeError(f"the daemon did not come up STOPPED (state {self.state()!r})")
            # Nothing moves until the operator resets and starts the cell.
            if not self.recover():
                if self.state() in ABORT_STATES:
                    self.spontaneous.append(str(self.last_status.get("faults", {}).get("active")))
                raise RuntimeError(f"the cell did not reach WAIT (state {self.state()!r})")
            rss0 = rss_kib(daemon.pid)
            self.probe.start()
            rss_warm = 0
            t_warm = time.monotonic() + min(WARM_UP_S, seconds / 4.0)
            t_end = time.monotonic() + seconds
            next_fault = time.monotonic() + self.rng.expovariate(1.0 / a.fault_every_s)
            while time.monotonic() < t_end:
                if not rss_warm and time.monotonic() >= t_warm:
                    rss_warm = rss_kib(daemon.pid)
                st = self.state()
                if st in ABORT_STATES:
                    # Not injected: a fault of the cell itself; record it and recover.
                    self.spontaneous.append(str(self.last_status.get("faults", {}).get("active")))
                    self.spontaneous_at.append(time.time())
                    self.recover()
                elif time.monotonic() >= next_fault and st in RUNNING:
                    self.one_fault(self.next_fault_kind())
                    next_fault = time.monotonic() + self.rng.expovariate(1.0 / a.fault_every_s)
                time.sleep(POLL_S)
            # A controlled stop first: once the belt stands, no object can be triggered
            # between the count below and the daemon's exit, so seen and rows compare.
            self.stop_cell()
            final = self.status()
            rss1 = rss_kib(daemon.pid)
            daemon.send_signal(signal.SIGTERM)
            try:
                code = daemon.wait(timeout=STOP_S)
            except subprocess.TimeoutExpired:
                code = -1
        finally:
            if self.probe.procs:
                self.probe.stop()
            ns.close()
        return self.report(final, (rss0, rss_warm or rss1, rss1), code)

    def _spontaneous_faults(self, con: sqlite3.Connection) -> list[dict[str, Any]]:
        """The faults nobody injected, each at its recorded time, and the machine pause
        it came at (``None``: the cell's own)."""
        faults = con.execute(
            "SELECT time_s, text FROM events WHERE kind = 'fault' ORDER BY time_s"
        ).fetchall()
        out = []
        for seen in self.spontaneous_at:
            before = [(t, text) for t, text in faults if t <= seen + 0.05]
            if not before:
                continue
            t, text = before[-1]
            pause = at_pause(t, self.probe.pauses)
            out.append(
                {
                    "utc": utc(t),
                    "text": text,
                    "at_machine_pause_ms": round(pause.ms, 1) if pause is not None else None,
                }
            )
        return out

    def report(
        self, final: dict[str, Any], rss: tuple[int, int, int], exit_code: int
    ) -> dict[str, Any]:
        rss0, rss_warm, rss1 = rss
        rows: dict[str, int] = {}
        with contextlib.closing(sqlite3.connect(self.db)) as con:
            rows = dict(con.execute("SELECT status, COUNT(*) FROM objects GROUP BY status"))
            spontaneous = self._spontaneous_faults(con)
        cyc = final.get("cycle", {})
        objs = final.get("objects", {})
        seen = int(objs.get("triggered", 0))
        written = sum(rows.values())
        t = self.tally
        rep = {
            "minutes": self.args.minutes,
            "seed": self.args.seed,
            "transport": f"{self.transport} in a private network namespace",
            "cycles": int(cyc.get("count", 0)),
            "lost_cycles": int(cyc.get("lost", 0)),
            "overruns": int(cyc.get("overruns", 0)),
            "faults": {
                "injected": t.injected,
                "detected": t.detected,
                "handled": t.handled,
                "per_kind": {
                    k: dict(zip(("injected", "detected", "handled"), v, strict=True))
                    for k, v in sorted(t.per_kind.items())
                },
                "unhandled": t.unhandled,
                "not_injected": self.spontaneous,
                "not_injected_at": spontaneous,
                "not_injected_at_machine_pauses": sum(
                    1 for f in spontaneous if f["at_machine_pause_ms"] is not None
                ),
            },
            "machine_pauses": self.probe.report(),
            "records": {
                "objects_seen": seen,
                "object_rows": written,
                "by_status": rows,
                "equal": seen == written,
                "dropped": int(final.get("records", {}).get("dropped", 0)),
            },
            "rss_kib": {
                "start": rss0,
                "after_warm_up": rss_warm,
                "end": rss1,
                "growth_pct": round(100.0 * (rss1 - rss0) / rss0, 2) if rss0 else None,
                "growth_after_warm_up_pct": round(100.0 * (rss1 - rss_warm) / rss_warm, 2)
                if rss_warm
                else None,
            },
            "daemon_exit_code": exit_code,
            "workdir": str(self.workdir),
        }
        return rep


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=1.0, help="soak duration")
    parser.add_argument("--seed", type=int, default=1, help="seed of faults and objects")
    parser.add_argument("--cell", default="config/cell.yaml", help="cell file")
    parser.add_argument("--recipe", default="config/recipes/potato.yaml", help="recipe file")
    parser.add_argument(
        "--fault-every-s", type=float, default=15.0, help="mean time between injected faults"
    )
    parser.add_argument("--out", default="runs/soak", help="folder for logs and records")
    parser.add_argument(
        "--faults",
        help="comma-separated faults to inject in turn (default: random among"
        f" {','.join(FAULT_NAMES)})",
    )
    parser.add_argument(
        "--trace", action="store_true", help="the daemon records every CAN frame to OUT/trace.log"
    )


def run(args: argparse.Namespace) -> int:
    unknown = sorted(set((args.faults or "").split(",")) - set(FAULT_NAMES) - {""})
    if unknown:
        print(json.dumps({"error": f"--faults: unknown {unknown} (known: {list(FAULT_NAMES)})"}))
        return 2
    why = _cannot_run()
    if why:
        print(json.dumps({"error": why}))
        return 2
    workdir = Path(args.out).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    for stale in ("control.sock", "sim.sock"):
        (workdir / stale).unlink(missing_ok=True)
    for suffix in ("", "-wal", "-shm"):
        (workdir / f"production.sqlite{suffix}").unlink(missing_ok=True)
    try:
        rep = Soak(args, workdir).run()
    except RuntimeError as exc:
        print(json.dumps({"error": str(exc), "workdir": str(workdir)}))
        return 1
    print(json.dumps(rep, indent=2, sort_keys=True))
    ok = (
        rep["faults"]["handled"] == rep["faults"]["injected"]
        and not rep["faults"]["not_injected"]
        and rep["records"]["equal"]
        and rep["daemon_exit_code"] == 0
    )
    return 0 if ok else 1
