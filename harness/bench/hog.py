"""``controller bench hog``: lost scans provoked in real time; no setpoint step too large.

    controller bench hog [--seconds 60] [--hog-ms 20] [--out runs/hog] [--json]

The daemon (the shipped cell file) and sim_hw run in real time in a private network
namespace, the cell in production, the daemon recording every CAN frame. A hog
process on the scan's CPU (CPU 1 in ``config/cell.yaml``), under SCHED_FIFO above
the scan's priority, busy-loops ``--hog-ms`` at random moments (every 0.5-3 s,
seeded), so the scan loses slots. When the cell aborts (more slots lost than
``cycle.watchdog_sensitivity``), the bench clears, resets and starts it again, as
an operator would.

From the trace it reports, per axis, the largest step between two consecutive RPDO
targets sent while the drive was commanded to operation enabled, and the largest at
the first target of a halt (an abort's controlled stop), against ``v_max x period``
plus one count, and the hogs, lost scans and aborts of the run. The drives bridge a
gap shorter than the watchdog's along their last step (setpoint extrapolation), so
the step after a gap of ``n`` lost slots covers ``n + 1`` periods: the slot measure
(``max_step_per_slot_counts``, ``within_slot_bound``) divides each step by the SYNC
slots it covers (from the trace's scan times) and holds it to the same bound;
``within_bound`` holds the raw steps to it. Needs root (``unshare -n``, SCHED_FIFO); the hog is
bounded in count and time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can

from controller.configuration.cell import CellConfig, load_cell
from drivers.canopen import objects as o
from harness.bench.live import (
    EXECUTE,
    ROOT,
    ControlSocket,
    cell_file,
    daemon_command,
    sim_hw_command,
)
from harness.bench.soak import Namespace, _cannot_run

HOG_PRIORITY = 90
"""Above the scan's SCHED_FIFO priority (80 in config/cell.yaml)."""
ENABLE_OPERATION = 0x000F
HALT_BIT = 0x0100


def hog(cpu: int, busy_ms: float, seconds: float, seed: int) -> int:
    """The hog (run as its own process): pinned to ``cpu`` under SCHED_FIFO, busy
    ``busy_ms`` at random moments for ``seconds``; returns how many times."""
    os.sched_setaffinity(0, {cpu})
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(HOG_PRIORITY))
    rng = random.Random(seed)
    t_end = time.monotonic() + seconds
    n = 0
    while time.monotonic() < t_end and n < 10_000:
        time.sleep(rng.uniform(0.5, 3.0))
        t0 = time.monotonic()
        while time.monotonic() - t0 < busy_ms / 1000.0:
            pass
        n += 1
    return n


def setpoint_steps(trace: Path, cell: CellConfig) -> dict[str, dict[str, float]]:
    """Per axis: the largest |target step| (counts) between consecutive RPDO1 frames
    that both command operation enabled, the largest per SYNC slot it covers (the
    frames' scan times apart, in periods), and the bound ``v_max x period + 1``."""
    ids = {name: cell.node(a.node).node_id for name, a in cell.axes.items()}
    period_s = cell.cycle.period_us / 1e6
    last: dict[int, int | None] = {nid: None for nid in ids.values()}
    last_t: dict[int, float] = {nid: 0.0 for nid in ids.values()}
    last_cw: dict[int, int] = {nid: 0 for nid in ids.values()}
    worst: dict[int, int] = {nid: 0 for nid in ids.values()}
    worst_slot: dict[int, float] = {nid: 0.0 for nid in ids.values()}
    worst_halt: dict[int, int] = {nid: 0 for nid in ids.values()}
    frames: dict[int, int] = {nid: 0 for nid in ids.values()}
    after_gaps: dict[int, int] = {nid: 0 for nid in ids.values()}
    halts: dict[int, int] = {nid: 0 for nid in ids.values()}
    cob_of = {o.RPDO_BASES[0] + nid: nid for nid in ids.values()}
    for msg in can.LogReader(str(trace)):
        nid = cob_of.get(msg.arbitration_id)
        if nid is None or len(msg.data) < 6:
            continue
        cw = int.from_bytes(msg.data[:2], "little")
        target = int.from_bytes(msg.data[2:6], "little", signed=True)
        enabled = cw & ENABLE_OPERATION == ENABLE_OPERATION
        prev = last[nid]
        if enabled and prev is not None:
            step = abs(target - prev)
            # The master stamps what it sends with the scan's slot time.
            slots = max(1, round((msg.timestamp - last_t[nid]) / period_s))
            worst[nid] = max(worst[nid], step)
            worst_slot[nid] = max(worst_slot[nid], step / slots)
            frames[nid] += 1
            after_gaps[nid] += slots > 1
            if cw & HALT_BIT and not last_cw[nid] & HALT_BIT:
                # The first target of a halt (an abort's controlled stop).
                worst_halt[nid] = max(worst_halt[nid], step)
                halts[nid] += 1
        last[nid] = target if enabled else None
        last_t[nid] = msg.timestamp
        last_cw[nid] = cw
    out: dict[str, dict[str, float]] = {}
    for name, nid in ids.items():
        a = cell.axes[name]
        bound = a.max_velocity_mm_s * period_s * a.counts_per_mm + 1
        out[name] = {
            "max_step_counts": worst[nid],
            "max_step_per_slot_counts": round(worst_slot[nid], 1),
            "max_halt_step_counts": worst_halt[nid],
            "bound_counts": bound,
            "steps": frames[nid],
            "steps_after_gaps": after_gaps[nid],
            "halts": halts[nid],
        }
    return out


class HogRun:
    def __init__(self, args: argparse.Namespace, work: Path) -> None:
        self.args = args
        self.work = work
        self.sock = work / "control.sock"
        self.ctl = ControlSocket(self.sock)

    def run(self) -> dict[str, Any]:
        a = self.args
        cell_path = cell_file(self.work)
        cell = load_cell(cell_path)
        trace = self.work / "trace.log"
        trace.unlink(missing_ok=True)
        ns = Namespace(self.work, a.seconds + 120.0)
        aborts = 0
        seen_abort = False
        try:
            ns.spawn(
                sim_hw_command(
                    cell_path,
                    ns.bus_args,
                    max(20, int(a.seconds * 2)),
                    a.seed,
                    ["--camera-dir", str(self.work / "camera")],
                ),
                "sim_hw",
            )
            time.sleep(1.0)
            daemon = ns.spawn(
                daemon_command(
                    cell_path,
                    self.work,
                    self.sock,
                    ns.bus_args,
                    [
                        "--trace",
                        str(trace),
                        # Goals from sim_hw's truth: the tool moves (approaches and
                        # treatments), which is what the steps are about.
                        "--vision",
                        "oracle",
                        "--camera-dir",
                        str(self.work / "camera"),
                    ],
                ),
                "daemon",
                rt=False,
            )
            ctl = self.ctl
            ctl.produce(60.0)
            lost0 = int(ctl.status().get("cycle", {}).get("lost", 0))
            cpu = max(cell.cycle.realtime.cpu_affinity or (0,))
            hogger = subprocess.Popen(
                [
                    sys.executable,
                    "-c",
                    "import sys; from harness.bench.hog import hog;"
                    f" print(hog({cpu}, {a.hog_ms}, {a.seconds}, {a.seed}))",
                ],
                cwd=ROOT,
                stdout=subprocess.PIPE,
                text=True,
            )
            t_end = time.monotonic() + a.seconds
            while time.monotonic() < t_end:
                state = ctl.state()
                if state in ("ABORTING", "ABORTED") and not seen_abort:
                    aborts += 1
                    seen_abort = True
                elif state in EXECUTE:
                    seen_abort = False
                ctl.operator_step(state)
                time.sleep(0.2)
            out, _ = hogger.communicate(timeout=10.0)
            hogs = int(out.strip() or 0)
            final = ctl.status()
            lost = int(final.get("cycle", {}).get("lost", 0)) - lost0
            daemon.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                daemon.wait(timeout=10.0)
        finally:
            ns.close()
        steps = setpoint_steps(trace, cell)
        return {
            "machine": {"cpus": os.cpu_count(), "load_avg": os.getloadavg()},
            "transport": ns.bus_args[1],
            "seconds": a.seconds,
            "hog_ms": a.hog_ms,
            "hogs": hogs,
            "lost_cycles": lost,
            "aborts": aborts,
            "treated": int(final.get("defects", {}).get("treated", 0)),
            "axes": steps,
            "within_bound": all(s["max_step_counts"] <= s["bound_counts"] for s in steps.values()),
            "within_slot_bound": all(
                s["max_step_per_slot_counts"] <= s["bound_counts"] for s in steps.values()
            ),
            "halts_within_bound": all(
                s["max_halt_step_counts"] <= s["bound_counts"] for s in steps.values()
            ),
        }


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=60.0, help="how long to hog")
    parser.add_argument("--hog-ms", type=float, default=20.0, help="each busy stretch (ms)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the moments and objects")
    parser.add_argument("--out", default="runs/hog", help="folder for logs, trace, records")
    parser.add_argument("--json", action="store_true", help="print the report as one line")


def run(args: argparse.Namespace) -> int:
    why = _cannot_run()
    if why:
        print(json.dumps({"error": why}))
        return 2
    if not (1.0 <= args.seconds <= 3600.0 and 1.0 <= args.hog_ms <= 100.0):
        print(json.dumps({"error": "--seconds within [1, 3600], --hog-ms within [1, 100]"}))
        return 2
    if (os.cpu_count() or 1) < 2:
        print(json.dumps({"error": "needs 2 CPUs (the hog takes the scan's)"}))
        return 2
    work = Path(args.out).resolve()
    work.mkdir(parents=True, exist_ok=True)
    for stale in ("control.sock", "production.sqlite", "production.sqlite-wal"):
        (work / stale).unlink(missing_ok=True)
    report = HogRun(args, work).run()
    print(json.dumps(report, indent=None if args.json else 2))
    return 0
