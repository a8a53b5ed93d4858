"""``controller bench flood``: the scan under floods of the operations side, A/B in one run.

    controller bench flood [--window-s 10] [--out runs/flood] [--json]

The daemon (``controller run``, the shipped cell file's supervision limits) and
sim_hw run in real time in a private network namespace (only ``lo``), the cell in
production. Quiet baseline windows alternate with windows of load on the operations
process:

* ``socket``: ``{"cmd": "status"}`` on the control socket at up to 5,000 requests/s;
* ``scrape``: ``/metrics`` at up to 500 scrapes/s;
* ``idle``: 300 idle TCP connections to the metrics port;
* ``big_recipe``: ``cellctl recipe load`` of a valid recipe padded to 1 MiB;
* ``nested``: ``cellctl recipe load`` of 40 KB of nested brackets (refused).

Per window: scans lost and overruns (from the scan's status), faults, the cell's
state, the largest gap between systemd watchdog pings (the bench is the daemon's
``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` = 2 s, pings due every second), the resident
memory of the operations and scan processes, and what the load achieved. The
report compares each load window's lost scans with the baseline windows of the
same run. Needs root (``unshare -n``); every load is bounded in rate and time and
goes to loopback or Unix sockets only.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from harness.bench.live import (
    ControlSocket,
    ScanWindow,
    cell_file,
    daemon_command,
    sim_hw_command,
)
from harness.bench.soak import Namespace, _cannot_run, rss_kib

METRICS_PORT = 9464
WATCHDOG_USEC = 2_000_000
SOCKET_RATE = 5000.0
SCRAPE_RATE = 500.0
IDLE_CONNECTIONS = 300
BIG_RECIPE_BYTES = 1 << 20
NESTED_BYTES = 40_000
LOADS = ("socket", "scrape", "idle", "big_recipe", "nested")


@dataclass
class Window(ScanWindow):
    max_ping_gap_s: float = 0.0
    pings: int = 0
    rss_kib: dict[str, int] = field(default_factory=dict)
    load: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        out = super().as_dict()
        out.update(
            max_ping_gap_s=round(self.max_ping_gap_s, 3),
            pings=self.pings,
            rss_kib=self.rss_kib,
            load=self.load,
        )
        return out


class PingListener:
    """The daemon's NOTIFY_SOCKET: records when each ``WATCHDOG=1`` arrives."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.pings: list[float] = []
        self.messages: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            text = data.decode(errors="replace")
            now = time.monotonic()
            if "WATCHDOG=1" in text:
                self.pings.append(now)
            if len(self.messages) < 1000:
                self.messages.append(text)

    def gap_in(self, t0: float, t1: float) -> tuple[float, int]:
        """The largest gap between pings (window edges included) and the count."""
        inside = [t for t in self.pings if t0 <= t <= t1]
        before = [t for t in self.pings if t < t0]
        marks = ([before[-1]] if before else [t0]) + inside + [t1]
        gaps = [b - a for a, b in itertools.pairwise(marks)]
        return (max(gaps) if gaps else t1 - t0), len(inside)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.sock.close()


def _write_loads(work: Path) -> None:
    recipes = work / "config" / "recipes"
    base = (recipes / "potato.yaml").read_text().replace("name: potato", "name: flood_big", 1)
    pad = "# " + "x" * 98 + "\n"
    n = max(0, (BIG_RECIPE_BYTES - len(base)) // len(pad))
    (recipes / "flood_big.yaml").write_text(base + pad * n)
    depth = NESTED_BYTES // 2
    (recipes / "flood_nested.yaml").write_text("[" * depth + "]" * depth + "\n")


class Flood:
    def __init__(self, args: argparse.Namespace, work: Path) -> None:
        self.args = args
        self.work = work
        self.sock = work / "control.sock"
        self.ctl = ControlSocket(self.sock)

    def status(self) -> dict[str, Any]:
        return self.ctl.status()

    def command(self, cmd: dict[str, Any], timeout_s: float = 2.0) -> dict[str, Any]:
        return self.ctl.command(cmd, timeout_s)

    def window(self, name: str, ns: Namespace, pings: PingListener, pids: dict[str, int]) -> Window:
        w = Window(name)
        seconds = self.args.window_s
        st0 = self.status()
        t0 = time.monotonic()
        load: subprocess.Popen[bytes] | None = None
        reply: dict[str, Any] = {}
        # The load comes from other machines on a real line: here it runs off the
        # scan's CPU (as sim_hw does), so what the windows compare is the daemon.
        module = [*_off_scan_core(), sys.executable, "-m", "harness.bench.flood_load"]
        if name == "socket":
            load = ns.spawn(
                [*module, "socket", str(self.sock), str(SOCKET_RATE), str(seconds)], name, rt=False
            )
        elif name == "scrape":
            load = ns.spawn(
                [*module, "scrape", str(METRICS_PORT), str(SCRAPE_RATE), str(seconds)],
                name,
                rt=False,
            )
        elif name == "idle":
            load = ns.spawn(
                [*module, "idle", str(METRICS_PORT), str(IDLE_CONNECTIONS), str(seconds)],
                name,
                rt=False,
            )
        elif name in ("big_recipe", "nested"):
            recipe = "flood_big" if name == "big_recipe" else "flood_nested"
            reply = self.command({"cmd": "recipe_load", "name": recipe}, timeout_s=40.0)
        states: set[str] = set()
        while time.monotonic() - t0 < seconds:
            states.add(str(self.status().get("state", "")))
            time.sleep(0.2)
        if load is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                load.wait(timeout=10.0)
            log = self.work / f"{name}.log"
            lines = [ln for ln in log.read_text().splitlines() if ln.startswith("{")]
            w.load = json.loads(lines[-1]) if lines else {"error": "no report"}
            w.load["rate_per_s"] = round(w.load.get("sent", 0) / seconds, 1)
        else:
            w.load = {
                "ok": reply.get("ok"),
                "error": str(reply.get("error", ""))[:120],
                "errors": len(reply.get("errors", []) or []),
            }
        t1 = time.monotonic()
        st1 = self.status()
        c0, c1 = st0.get("cycle", {}), st1.get("cycle", {})
        w.seconds = t1 - t0
        w.lost_cycles = int(c1.get("lost", 0)) - int(c0.get("lost", 0))
        w.overruns = int(c1.get("overruns", 0)) - int(c0.get("overruns", 0))
        w.faults = int(st1.get("faults", {}).get("total", 0)) - int(
            st0.get("faults", {}).get("total", 0)
        )
        w.states = states
        w.max_ping_gap_s, w.pings = pings.gap_in(t0, t1)
        w.rss_kib = {k: rss_kib(p) for k, p in pids.items()}
        return w

    def run(self) -> dict[str, Any]:
        a = self.args
        windows_n = 2 * len(LOADS) + 1
        lifetime = windows_n * (a.window_s + 15.0) + 120.0
        cell = cell_file(self.work, metrics_port=METRICS_PORT)
        _write_loads(self.work)
        notify = self.work / "notify.sock"
        notify.unlink(missing_ok=True)
        pings = PingListener(notify)
        ns = Namespace(self.work, lifetime)
        os.environ["NOTIFY_SOCKET"] = str(notify)
        os.environ["WATCHDOG_USEC"] = str(WATCHDOG_USEC)
        try:
            objects = max(20, math.ceil(lifetime / 60.0 * 110))
            ns.spawn(
                [*_off_scan_core(), *sim_hw_command(cell, ns.bus_args, objects, a.seed)],
                "sim_hw",
            )
            time.sleep(1.0)
            daemon = ns.spawn(
                daemon_command(cell, self.work, self.sock, ns.bus_args),
                "daemon",
                rt=False,  # the operations process runs SCHED_OTHER; the scan sets its own
            )
            deadline = time.monotonic() + 60.0
            while not self.status() and time.monotonic() < deadline:
                time.sleep(0.2)
            self.ctl.produce(30.0, poll_s=0.1)
            scan_pid = int(self.status().get("scan_pid") or 0)
            ops_pid = _ops_pid(daemon.pid)
            pids = {"ops": ops_pid, "scan": scan_pid}
            time.sleep(2.0)
            windows = [self.window("baseline", ns, pings, pids)]
            for name in LOADS:
                windows.append(self.window(name, ns, pings, pids))
                windows.append(self.window("baseline", ns, pings, pids))
            final = self.status()
        finally:
            os.environ.pop("NOTIFY_SOCKET", None)
            os.environ.pop("WATCHDOG_USEC", None)
            ns.close()
            pings.close()
        base = [w.lost_cycles for w in windows if w.name == "baseline"]
        return {
            "machine": {"cpus": os.cpu_count(), "load_avg": os.getloadavg()},
            "transport": ns.bus_args[1],
            "window_s": a.window_s,
            "watchdog_interval_s": WATCHDOG_USEC / 1e6,
            "windows": [w.as_dict() for w in windows],
            "baseline_lost_max": max(base),
            "load_lost_max": {w.name: w.lost_cycles for w in windows if w.name != "baseline"},
            "loads_within_baseline": all(
                w.lost_cycles <= max(base) for w in windows if w.name != "baseline"
            ),
            "faults": sum(w.faults for w in windows),
            "final_state": final.get("state"),
            "max_ping_gap_s": max(w.max_ping_gap_s for w in windows),
        }


def _off_scan_core() -> list[str]:
    """``taskset`` to the CPUs the shipped cell file leaves to others (all but CPU 1)."""
    cpus = sorted(os.sched_getaffinity(0) - {1})
    if not cpus or shutil.which("taskset") is None:
        return []
    return ["taskset", "-c", ",".join(map(str, cpus))]


def _ops_pid(spawned: int) -> int:
    """The daemon's own pid: the spawned ``nsenter`` (or ``chrt``) execs it or forks it."""
    for _ in range(50):
        with contextlib.suppress(OSError):
            for child in Path(f"/proc/{spawned}/task/{spawned}/children").read_text().split():
                cmd = Path(f"/proc/{child}/cmdline").read_bytes()
                if b"harness.cli" in cmd:
                    return int(child)
            if b"harness.cli" in Path(f"/proc/{spawned}/cmdline").read_bytes():
                return spawned
        time.sleep(0.1)
    return spawned


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--window-s", type=float, default=10.0, help="seconds per window")
    parser.add_argument("--seed", type=int, default=1, help="seed of the objects")
    parser.add_argument("--out", default="runs/flood", help="folder for logs and records")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def run(args: argparse.Namespace) -> int:
    why = _cannot_run()
    if why:
        print(json.dumps({"error": why}))
        return 2
    if not 1.0 <= args.window_s <= 120.0:
        print(json.dumps({"error": "--window-s must be within [1, 120]"}))
        return 2
    work = Path(args.out).resolve()
    work.mkdir(parents=True, exist_ok=True)
    for stale in ("control.sock", "production.sqlite", "production.sqlite-wal"):
        (work / stale).unlink(missing_ok=True)
    report = Flood(args, work).run()
    print(json.dumps(report, indent=2 if not args.json else None, default=str))
    return 0
