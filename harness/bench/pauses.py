"""Pauses of the whole machine, measured beside a real-time bench.

On a virtual machine the host can stop every virtual CPU at once (its scheduler, a CPU
quota on the VM): then no process of the guest runs, whatever its priority, and the
scan and sim_hw stop together. Such a pause is not the cell's fault, but the cell sees
it as lost scans or a silent bus. :class:`PauseProbe` tells it apart: one small process
per CPU, pinned there at the lowest SCHED_FIFO priority (above every ordinary process,
below the scan and sim_hw, so it takes nothing from them), sleeps 1 ms at a time and
notes every gap longer than :data:`GAP_MS`. A gap on one CPU is that CPU's real-time
work (the scan, sim_hw); a gap on every CPU at the same time is the machine
(:func:`machine_pauses`). The benches report the machine's pauses and, for each fault
of the cell, whether it came at one (:func:`at_pause`).
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

GAP_MS: Final = 3.0
"""A probe's sleep of 1 ms that lasted longer than this is a gap."""
PROBE_PRIORITY: Final = 1
"""SCHED_FIFO 1: above every SCHED_OTHER process, below every real-time one."""
FAULT_AFTER_PAUSE_S: Final = 0.25
"""A fault raised within this time after a machine pause ended came at that pause (the
scan notices it on its first cycle after, the daemon records it a little later)."""

_PROBE = """
import json, os, signal, sys, time
cpu, prio, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[4]
gap_ns = int(float(sys.argv[3]) * 1e6)
os.sched_setaffinity(0, {cpu})
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    policy = "fifo"
except OSError:
    policy = "other"
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
gaps = []
last = time.monotonic_ns()
while not stop and len(gaps) < 100000:
    time.sleep(0.001)
    now = time.monotonic_ns()
    if now - last > gap_ns:
        gaps.append((time.time_ns() - (time.monotonic_ns() - now), now - last))
    last = now
with open(out, "w") as f:
    json.dump({"cpu": cpu, "policy": policy, "gaps": gaps}, f)
"""


@dataclass(frozen=True)
class Pause:
    """An interval in which no CPU of the machine ran the probe."""

    start_s: float
    """Unix time (s)."""
    ms: float

    @property
    def end_s(self) -> float:
        return self.start_s + self.ms / 1e3


def machine_pauses(per_cpu: Sequence[Sequence[tuple[int, int]]]) -> list[Pause]:
    """The intervals in which every CPU had a gap: ``per_cpu`` holds, for each CPU, its
    gaps as (end, length) in ns (end: Unix time)."""
    if not per_cpu or any(not g for g in per_cpu):
        return []
    spans = [sorted((end - length, end) for end, length in gaps) for gaps in per_cpu]
    common = spans[0]
    for other in spans[1:]:
        merged: list[tuple[int, int]] = []
        j = 0
        for a0, a1 in common:
            while j < len(other) and other[j][1] <= a0:
                j += 1
            k = j
            while k < len(other) and other[k][0] < a1:
                lo, hi = max(a0, other[k][0]), min(a1, other[k][1])
                if hi > lo:
                    merged.append((lo, hi))
                k += 1
        common = merged
    return [Pause(lo / 1e9, (hi - lo) / 1e6) for lo, hi in common if hi - lo >= GAP_MS * 1e6 / 2]


def at_pause(t_s: float, pauses: Iterable[Pause]) -> Pause | None:
    """The machine pause that ended shortly before ``t_s`` (a fault's time), if any."""
    best = None
    for p in pauses:
        if p.start_s - 0.05 <= t_s and t_s - p.end_s <= FAULT_AFTER_PAUSE_S:
            best = p
    return best


def summary(pauses: Sequence[Pause], seconds: float) -> dict[str, Any]:
    """Count, longest, time lost and the longest five (UTC) of ``pauses``."""
    worst = sorted(pauses, key=lambda p: p.ms, reverse=True)[:5]
    return {
        "count": len(pauses),
        "over_10_ms": sum(1 for p in pauses if p.ms >= 10.0),
        "max_ms": round(max((p.ms for p in pauses), default=0.0), 1),
        "total_ms": round(sum(p.ms for p in pauses), 1),
        "per_minute": round(60.0 * len(pauses) / seconds, 2) if seconds > 0 else None,
        "longest": [[round(p.ms, 1), utc(p.start_s)] for p in worst],
    }


def utc(t_s: float) -> str:
    return time.strftime("%H:%M:%S", time.gmtime(t_s)) + f"{t_s % 1:.3f}"[1:]


class PauseProbe:
    """One probe process per CPU from :meth:`start` to :meth:`stop` (see the module
    docstring); :attr:`pauses` and :attr:`per_cpu` afterwards."""

    def __init__(self, workdir: Path, cpus: Sequence[int] | None = None) -> None:
        self.workdir = workdir
        self.cpus = list(cpus) if cpus is not None else sorted(os.sched_getaffinity(0))
        self.procs: list[subprocess.Popen[bytes]] = []
        self.per_cpu: list[list[tuple[int, int]]] = []
        self.policies: list[str] = []
        self.pauses: list[Pause] = []
        self.t0 = 0.0
        self.seconds = 0.0

    def _out(self, cpu: int) -> Path:
        return self.workdir / f"pause_probe_cpu{cpu}.json"

    def start(self) -> None:
        self.t0 = time.monotonic()
        for cpu in self.cpus:
            self._out(cpu).unlink(missing_ok=True)
            argv = [sys.executable, "-c", _PROBE, str(cpu), str(PROBE_PRIORITY), str(GAP_MS)]
            self.procs.append(subprocess.Popen([*argv, str(self._out(cpu))]))

    def stop(self) -> None:
        self.seconds = time.monotonic() - self.t0
        for p in self.procs:
            with contextlib.suppress(ProcessLookupError):
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5.0)
        self.procs = []
        self.per_cpu = []
        for cpu in self.cpus:
            try:
                doc = json.loads(self._out(cpu).read_text())
            except (OSError, ValueError):
                continue
            self.per_cpu.append([(int(e), int(n)) for e, n in doc["gaps"]])
            self.policies.append(str(doc["policy"]))
        self.pauses = machine_pauses(self.per_cpu) if len(self.per_cpu) == len(self.cpus) else []

    def __enter__(self) -> PauseProbe:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def report(self) -> dict[str, Any]:
        """The machine's pauses, and what each CPU saw on its own."""
        return {
            "probe": f"one process per CPU {self.cpus}, SCHED_FIFO {PROBE_PRIORITY}, 1 ms"
            f" sleeps, gaps > {GAP_MS} ms"
            + ("" if all(p == "fifo" for p in self.policies) else " (not real-time here)"),
            "machine": summary(self.pauses, self.seconds),
            "gaps_per_cpu": [len(g) for g in self.per_cpu],
        }
