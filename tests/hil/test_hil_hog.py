"""Lost scans provoked in real time: no setpoint step larger than the axis allows.

A SCHED_FIFO hog above the scan's priority takes the scan's CPU for 20 ms at random
moments (``controller bench hog``), so the scan loses slots and the cell aborts
(more than ``watchdog_sensitivity`` lost) and is recovered by the bench. From the CAN
trace: every step between consecutive RPDO targets to an enabled drive stays within
``v_max x period`` plus one count, on every axis; before the halt followed the
cell's braking setpoints, the first halt target was the stale actual position (a
step of 6-15 mm in this run).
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
def test_lost_scans_never_make_a_setpoint_step_beyond_the_axis_limits(tmp_path: Path) -> None:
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
    for name, axis in rep["axes"].items():
        assert axis["steps"] > 1000, (name, axis)
        assert axis["max_step_counts"] <= axis["bound_counts"], (name, axis)
    assert proc.returncode == 0, rep
