"""Lost scans provoked in real time: the halt of an abort makes no step.

A SCHED_FIFO hog above the scan's priority takes the scan's CPU for 20 ms at random
moments (``controller bench hog``), so the scan loses slots and the cell aborts
(more than ``watchdog_sensitivity`` lost) and is recovered by the bench. From the CAN
trace: the first halt target of every abort is within ``v_max x period`` plus one
count of the target before it, on every axis; before the halt followed the cell's
braking setpoints, it was the stale actual position (a step of 6-15 mm).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.timeout(240)
def test_the_halt_of_an_abort_after_lost_scans_makes_no_setpoint_step(tmp_path: Path) -> None:
    if os.geteuid() != 0:
        pytest.skip("the hog bench needs root for its namespace and SCHED_FIFO")
    if (os.cpu_count() or 1) < 2:
        pytest.skip("the hog needs a second CPU (it takes the scan's)")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "harness.cli",
            "bench",
            "hog",
            "--seconds",
            "20",
            "--out",
            str(tmp_path / "hog"),
            "--json",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=200,
        check=False,
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert lines, proc.stderr[-2000:]
    rep = json.loads(lines[-1])
    assert rep["hogs"] >= 3, rep
    assert proc.returncode == 0, rep
    for name, axis in rep["axes"].items():
        assert axis["steps"] > 1000, (name, axis)
        if axis["halts"]:
            # The halt of every abort goes on from the commanded motion.
            assert axis["max_halt_step_counts"] <= axis["bound_counts"], (name, axis)
    assert any(axis["halts"] for axis in rep["axes"].values()), rep
