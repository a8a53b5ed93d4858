"""A short soak: the daemon and sim_hw in real time, faults injected and cleared.

The long soak (30 minutes, every kind of fault at random) is in docs/reliability.md;
this one injects a node reset (the drive is configured again while the cell runs),
a burst of dropped TPDOs and an e-stop in turn, and checks what must hold whatever
the machine's load: every injected fault detected, handled and reset, one record
per object seen, none dropped, a clean daemon stop. Faults of the cell's own (lost
cycles on a loaded machine) are reported, not asserted: they depend on timing.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FAULTS = "node_reset,tpdo_drop,estop"


@pytest.mark.timeout(300)
def test_short_soak_handles_every_injected_fault_and_keeps_every_record(
    tmp_path: Path,
) -> None:
    if os.geteuid() != 0:
        pytest.skip("the soak needs root for its private network namespace")
    out = tmp_path / "soak"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "harness.cli",
            "bench",
            "soak",
            "--cell",
            "config/cell-one-gantry.yaml",
            "--minutes",
            "0.5",
            "--fault-every-s",
            "2",
            "--seed",
            "2",
            "--faults",
            FAULTS,
            "--out",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=280,
        check=False,
    )
    assert proc.stdout.strip(), proc.stderr[-2000:]
    rep = json.loads(proc.stdout)
    assert "error" not in rep, rep
    print(json.dumps({k: rep[k] for k in ("cycles", "lost_cycles", "faults", "records")}))
    faults = rep["faults"]
    assert faults["injected"] >= 3, faults
    assert faults["handled"] == faults["injected"], faults["unhandled"]
    # Each kind at least once, node reset included (configured again, cell back in WAIT).
    for kind in FAULTS.split(","):
        assert faults["per_kind"][kind]["handled"] >= 1, faults["per_kind"]
    records = rep["records"]
    assert records["equal"], records
    assert records["dropped"] == 0
    assert rep["daemon_exit_code"] == 0
    assert rep["rss_kib"]["end"] > 0
