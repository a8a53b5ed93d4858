"""A controller that stalls past the drives' heartbeat consumer time, then recovers.

Every drive (the belt's included) stops by its own watchdog and goes to FAULT; the
cell aborts; after Clear the cell sends the fault reset to all of them, and after
Reset and Start it comes back to WAIT and treats again.
"""

from __future__ import annotations

from pathlib import Path

from controller.cell.statemachine import CellState
from controller.configuration.cell import load_cell
from controller.configuration.recipe import load_recipe
from controller.runtime.scheduler import TaskContext
from harness.simulate import LockstepRun

ROOT = Path(__file__).resolve().parents[2]
STALL_S = 0.3


def test_drives_fault_on_a_stalled_controller_and_all_recover_after_reset(tmp_path: Path) -> None:
    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    lr = LockstepRun(cell, recipe, 6, 3, tmp_path, gap_mm=(150.0, 300.0), write_files=False)
    seen: dict[str, float | str] = {}

    def stalling_scan(ctx: TaskContext) -> None:
        t = lr.ctrl.t_s
        if "stall_from" not in seen and lr.ctrl.sm.state is CellState.WAIT and t > 1.5:
            seen["stall_from"] = t
        start = seen.get("stall_from")
        if isinstance(start, float) and start <= lr.time_s(ctx.now_ns) < start + STALL_S:
            return  # the controller sends nothing: no SYNC, no RPDO, no heartbeat
        scan(ctx)

    scan = lr.sched.replace_body("scan", stalling_scan)

    def watch() -> None:
        c = lr.ctrl
        if "stall_from" in seen and "fault" not in seen and c.sm.state is CellState.ABORTING:
            seen["fault"] = c.fault_text
            seen["belt_state"] = lr.plant.belt_drive.sm.state.value if lr.plant.belt_drive else ""
        if "fault" in seen and "reset" not in seen and c.sm.state is CellState.ABORTED:
            seen["reset"] = lr.operator.recover()
        if "reset" in seen and "back" not in seen and c.sm.state is CellState.WAIT:
            seen["back"] = c.t_s

    lr.after_plant_step.append(watch)
    res = lr.run()
    # The scan after the stall sees the gap first (more scans lost than the drives
    # bridge); meanwhile every drive's own watchdog has tripped.
    assert "scans lost in a row" in str(seen["fault"]), seen
    assert seen["belt_state"] in ("fault", "fault_reaction_active"), seen
    assert seen["reset"] == ""
    assert "back" in seen, (seen, res.transitions[-6:])
    assert res.report["defects"]["treated"] >= 1
