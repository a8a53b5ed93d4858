"""Lost scans provoked in real time: no setpoint step faster than the axis.

A SCHED_FIFO hog above the scan's priority takes the scan's CPU for 20 ms at random
moments (``controller bench hog``), so the scan loses slots and the cell aborts
(more than ``watchdog_sensitivity`` lost) and is recovered by the bench. From the CAN
trace: the first halt target of every abort is within ``v_max x period`` plus one
count of the target before it, on every axis (before the halt followed the cell's
braking setpoints, it was the stale actual position: a step of 6-15 mm), and every
step is within that bound per SYNC slot it covers (before the scan served the slot
its SYNC went out in, the catch-up after a gap came one scan late, in one step)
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
def test_after_lost_scans_no_setpoint_step_is_faster_than_the_axis(tmp_path: Path) -> None:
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
        # Per SYNC slot, no step is faster than the axis: the scan after a gap serves
        # the slot its SYNC goes out in and catches up along the plan there.
        assert axis["max_step_per_slot_counts"] <= axis["bound_counts"], (name, axis)
    assert any(axis["halts"] for axis in rep["axes"].values()), rep
