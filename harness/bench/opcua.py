"""``controller bench opcua``: the scan's lost cycles with and without a plant's OPC UA
client reading the PackTags at 10 Hz, A/B in one run.

    controller bench opcua [--window-s 20] [--pairs 3] [--out runs/opcua] [--json]

The daemon (``controller run`` with ``ops.opcua_port`` and a users' file, ``--vision
oracle``) and sim_hw run in real time in a private network namespace (only ``lo``),
the cell in production. Windows without a client (``baseline``) alternate with
windows in which a client (:mod:`harness.bench.opcua_client`, in the namespace, off
the scan's CPU) is connected as a user over Basic256Sha256 Sign&Encrypt and reads
every PackTag it knows (25 values, one Read request) at 10 Hz. Per window: the scan's
lost cycles and overruns (from the status), faults, states (a fault of the loaded
machine aborts the cell: the bench clears, resets and starts it, as an operator
would), and for the client windows the reads it made. The client window starts
once the client reads (its connection and secure channel are set up before).
Needs root (``unshare -n``); everything goes to loopback only.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from controller.ops.opcua import hash_password
from harness.bench.flood import _off_scan_core
from harness.bench.live import (
    ControlSocket,
    ScanWindow,
    cell_file,
    daemon_command,
    sim_hw_command,
)
from harness.bench.soak import Namespace, _cannot_run

OPCUA_PORT: Final = 48402
USER: Final = "plant"
CELL_NAME: Final = "potato-cell-sim"


@dataclass
class Window(ScanWindow):
    reads: int = 0
    recoveries: int = 0
    """Status polls that found the cell out of production (a Clear, Reset or Start sent)."""

    def as_dict(self) -> dict[str, Any]:
        out = super().as_dict()
        out["recovery_steps"] = self.recoveries
        if self.name == "client":
            out["reads"] = self.reads
            out["reads_per_s"] = round(self.reads / self.seconds, 2) if self.seconds else 0.0
        return out


def opcua_cell(work: Path) -> Path:
    """The shipped cell file with the OPC UA server on and a users' file of one user."""
    cell = cell_file(work)
    password = work / "plant-password"
    password.write_text("bench-only\n")
    users = work / "opcua-users"
    users.write_text(f"{USER}:{hash_password('bench-only', rounds=1000)}\n")
    text = cell.read_text().replace(
        "metrics_port: 0",
        f"metrics_port: 0\n  opcua_port: {OPCUA_PORT}\n  opcua_users: {users}\n"
        f"  opcua_pki_dir: {work / 'pki'}",
    )
    cell.write_text(text)
    return cell


def client_command(work: Path, seconds: float = 0.0, probe: bool = False) -> list[str]:
    """The plant client's command line (:mod:`harness.bench.opcua_client`)."""
    argv = [
        sys.executable, "-m", "harness.bench.opcua_client",
        "--endpoint", f"opc.tcp://127.0.0.1:{OPCUA_PORT}/cell-controller/",
        "--work", str(work), "--cell", CELL_NAME, "--user", USER,
        "--password-file", str(work / "plant-password"),
    ]  # fmt: skip
    if seconds:
        argv += ["--seconds", f"{seconds:g}"]
    if probe:
        argv.append("--probe")
    return argv


def _json_lines(path: Path) -> list[dict[str, Any]]:
    out = []
    with contextlib.suppress(OSError):
        for line in path.read_text().splitlines():
            if line.startswith("{"):
                with contextlib.suppress(json.JSONDecodeError):
                    out.append(json.loads(line))
    return out


class Bench:
    def __init__(self, args: argparse.Namespace, work: Path) -> None:
        self.args = args
        self.work = work
        self.ctl = ControlSocket(work / "control.sock")
        self.clients = 0

    def window(self, name: str, ns: Namespace) -> Window:
        w = Window(name)
        seconds = self.args.window_s
        client: subprocess.Popen[bytes] | None = None
        log = self.work / f"client{self.clients}.log"
        if name == "client":
            client = ns.spawn(
                [*_off_scan_core(), *client_command(self.work, seconds)],
                f"client{self.clients}",
                rt=False,
            )
            self.clients += 1
            deadline = time.monotonic() + 60.0
            while not any(x.get("reading") for x in _json_lines(log)):
                if time.monotonic() > deadline or client.poll() is not None:
                    raise RuntimeError(f"the OPC UA client did not start: {log.read_text()}")
                time.sleep(0.1)
        st0 = self.ctl.status()
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            state = str(self.ctl.status().get("state", ""))
            w.states.add(state)
            if state in ("ABORTED", "STOPPED", "IDLE"):
                w.recoveries += 1
            self.ctl.operator_step(state)  # back to production after a fault, as an operator
            time.sleep(0.2)
        st1 = self.ctl.status()
        w.seconds = time.monotonic() - t0
        if client is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                client.wait(timeout=30.0)
            ends = [x for x in _json_lines(log) if "reads" in x]
            w.reads = len(ends[-1]["reads"]) if ends else 0
        c0, c1 = st0.get("cycle", {}), st1.get("cycle", {})
        w.lost_cycles = int(c1.get("lost", 0)) - int(c0.get("lost", 0))
        w.overruns = int(c1.get("overruns", 0)) - int(c0.get("overruns", 0))
        w.faults = int(st1.get("faults", {}).get("total", 0)) - int(
            st0.get("faults", {}).get("total", 0)
        )
        return w

    def run(self) -> dict[str, Any]:
        a = self.args
        n_windows = 2 * a.pairs + 1
        lifetime = n_windows * (a.window_s + 20.0) + 420.0
        cell = opcua_cell(self.work)
        cam = self.work / "cam"
        cam.mkdir(exist_ok=True)
        ns = Namespace(self.work, lifetime)
        try:
            # Enough objects for the whole run at nominal gaps (about 2 a second).
            objects = max(20, math.ceil(lifetime * 2.2))
            ns.spawn(
                [
                    *_off_scan_core(),
                    *sim_hw_command(cell, ns.bus_args, objects, a.seed, ["--camera-dir", str(cam)]),
                ],
                "sim_hw",
            )
            time.sleep(1.0)
            ns.spawn(
                daemon_command(
                    cell,
                    self.work,
                    self.ctl.path,
                    ns.bus_args,
                    ["--vision", "oracle", "--camera-dir", str(cam)],
                ),
                "daemon",
                rt=False,
            )
            # A loaded machine takes a while to start the daemon and boot the nodes.
            deadline = time.monotonic() + 180.0
            while not self.ctl.status() and time.monotonic() < deadline:
                time.sleep(0.2)
            self.ctl.produce(60.0, poll_s=0.1)
            # The server builds its address space for seconds after the start: wait
            # for it with a first client before measuring.
            probe = ns.spawn(
                [*_off_scan_core(), *client_command(self.work, 1.0)], "client_warmup", rt=False
            )
            probe.wait(timeout=180.0)
            self.ctl.produce(60.0, poll_s=0.1)
            time.sleep(2.0)
            windows = [self.window("baseline", ns)]
            for _ in range(a.pairs):
                windows.append(self.window("client", ns))
                windows.append(self.window("baseline", ns))
            final = self.ctl.status()
        finally:
            ns.close()
        base = [w.lost_cycles for w in windows if w.name == "baseline"]
        with_client = [w.lost_cycles for w in windows if w.name == "client"]
        return {
            "machine": {"cpus": os.cpu_count(), "load_avg": os.getloadavg()},
            "transport": ns.bus_args[1],
            "window_s": a.window_s,
            "windows": [w.as_dict() for w in windows],
            "lost_cycles": {
                "without_client": sum(base),
                "with_client": sum(with_client),
                "without_client_max": max(base),
                "with_client_max": max(with_client) if with_client else 0,
            },
            "client_within_baseline": all(x <= max(base) for x in with_client),
            "faults": sum(w.faults for w in windows),
            "final_state": final.get("state"),
        }


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--window-s", type=float, default=20.0, help="seconds per window")
    parser.add_argument(
        "--pairs", type=int, default=3, help="client windows, each between baselines"
    )
    parser.add_argument("--seed", type=int, default=1, help="seed of the objects")
    parser.add_argument("--out", default="runs/opcua", help="folder for logs and records")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON line")


def run(args: argparse.Namespace) -> int:
    why = _cannot_run()
    if why:
        print(json.dumps({"error": why}))
        return 2
    if not 1.0 <= args.window_s <= 300.0 or not 1 <= args.pairs <= 20:
        print(json.dumps({"error": "--window-s must be within [1, 300], --pairs [1, 20]"}))
        return 2
    work = Path(args.out).resolve()
    work.mkdir(parents=True, exist_ok=True)
    for stale in ("control.sock", "production.sqlite", "production.sqlite-wal"):
        (work / stale).unlink(missing_ok=True)
    report = Bench(args, work).run()
    print(json.dumps(report, indent=None if args.json else 2, default=str))
    return 0
