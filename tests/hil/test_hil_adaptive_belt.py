"""HIL: the adaptive belt speed (``belt.adaptive``) in the daemon, with sim_hw as a
separate process on the bus: the one-gantry cell on close-packed objects slows its
belt below the setpoint while the tool has more work than it can finish at speed, runs
at the setpoint again once the objects are through, and the status, the metrics' source,
carries both the setpoint and where the belt is going."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from controller.ops.control import request
from tests.hil.conftest import PYTHON, ROOT, HilNamespace
from tests.hil.test_hil_daemon import EXECUTE, relaxed_cell
from tests.hil.test_hil_plant import produce, wait_status

pytestmark = pytest.mark.hil
RESTART_STATES = ("ABORTING", "ABORTED", "CLEARING", "STOPPED", "RESETTING", "IDLE", "STARTING")


def adaptive_recipe(tmp: Path) -> Path:
    data = yaml.safe_load((ROOT / "config" / "recipes" / "potato.yaml").read_text())
    data["belt"]["adaptive"] = {"min_mm_s": 200, "max_mm_s": 500, "hold_s": 1.0}
    data["vision"]["model_file"] = str(ROOT / data["vision"]["model_file"])
    out = tmp / "potato-adaptive.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


def test_the_daemon_slows_the_belt_for_work_and_speeds_up_after(
    hil: HilNamespace, tmp_path: Path
) -> None:
    cell = relaxed_cell(tmp_path)
    cam = tmp_path / "cam"
    hil.start_sim(
        "--objects", "14", "--seed", "3", "--gap-mm", "40", "120", "--camera-dir", str(cam)
    )  # fmt: skip
    sock = tmp_path / "ctl.sock"
    proc = hil.spawn(
        [
            PYTHON, "-m", "harness.cli", "run", "--cell", str(cell),
            "--recipe", str(adaptive_recipe(tmp_path)), *hil.bus_args,
            "--socket", str(sock), "--records", str(tmp_path / "records.sqlite"),
            "--vision", "oracle", "--camera-dir", str(cam),
        ],
        name="controller",
    )  # fmt: skip
    threading.Thread(target=lambda: proc.stdout and proc.stdout.read(), daemon=True).start()
    seen: list[dict[str, Any]] = []
    try:
        wait_status(sock, lambda st: st["state"] == "STOPPED", 40.0)
        produce(sock)
        deadline = time.monotonic() + 90.0
        aborts: list[str] = []
        while time.monotonic() < deadline:
            st = request(sock, {"cmd": "status"}, timeout_s=2.0)
            if st["state"] not in EXECUTE:
                # A loaded machine may fault the bus: the cell aborts, as it should;
                # then, as an operator would, Clear, Reset, Start (at most twice).
                aborts.append(f"{st['state']}: {st['faults']['active']}")
                assert len(aborts) <= 2 and st["state"] in RESTART_STATES, aborts
                produce(sock)
                continue
            seen.append(st)
            slowed = any(s["belt"]["target_mm_s"] < 450.0 for s in seen)
            through = st["objects"]["triggered"] >= 14 and st["objects"]["in_flight"] == 0
            if slowed and through and st["belt"]["target_mm_s"] == 500.0:
                break
            time.sleep(0.1)
        else:
            raise AssertionError(f"no slow-down and recovery: {seen[-1] if seen else None}")
    finally:
        hil.kill(proc, signal.SIGTERM)
        code = proc.wait(timeout=10.0)
    assert code == 0, hil.stderr("controller")
    belts = [s["belt"] for s in seen]
    # The setpoint stays the operator's; the target goes below it, within the range.
    assert {b["set_mm_s"] for b in belts} == {500.0}
    targets = [b["target_mm_s"] for b in belts]
    assert 200.0 <= min(targets) < 450.0
    # The belt followed the target down (measured, not only commanded), after it had
    # come up to speed.
    up = next(i for i, b in enumerate(belts) if b["v_mm_s"] > 450.0)
    assert min(b["v_mm_s"] for b in belts[up:]) < 450.0
    assert seen[-1]["belt"]["speed_changes"] >= 2
