"""Lost cycles below the watchdog's sensitivity: the cell keeps running, safely.

A scan slot that does not run sends no SYNC and no setpoint; the drives go on along
their last setpoint step while the belt goes on. When the scan comes back, the
setpoint must continue the motion where it would be (the drive follows it within the
following-error window: no FAULT), and a treatment that lost its cycles is stopped
and recorded as missed, never finished blind.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from controller.cell.statemachine import CellState
from controller.configuration.cell import load_cell
from controller.configuration.recipe import load_recipe
from controller.runtime.scheduler import TaskContext
from harness.simulate import LockstepRun

ROOT = Path(__file__).resolve().parents[2]
GAP_SLOTS = 4
"""Consecutive scan slots lost per gap: 8 ms, 4 mm of belt travel at 500 mm/s."""
MAX_GAPS = 12


def _lockstep(tmp_path: Path, objects: int) -> LockstepRun:
    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    return LockstepRun(cell, recipe, objects, 5, tmp_path, gap_mm=(150.0, 300.0), write_files=False)


def _replace_scan(
    lr: LockstepRun, body: Callable[[TaskContext], None]
) -> Callable[[TaskContext], None]:
    """Run ``body`` instead of the scan task; returns the original (``body`` calls it
    when it wants)."""
    return lr.sched.replace_body("scan", body)


def test_lost_scan_slots_neither_fault_the_cell_nor_finish_a_treatment_blind(
    tmp_path: Path,
) -> None:
    lr = _lockstep(tmp_path, 10)
    cell = lr.cell
    state = {"skip": 0, "next_ok_t": 0.0, "gaps": 0, "in_process": 0, "in_approach": 0}
    steps: list[tuple[float, tuple[float, ...]]] = []
    last_t = [0.0]

    def lossy_scan(ctx: TaskContext) -> None:
        c = lr.ctrl
        if state["skip"] > 0:
            state["skip"] -= 1
            return  # a lost slot: no SYNC, no RPDO, no heartbeat
        before = list(c.out.tool_setpoint_m)
        t_before = last_t[0]
        scan(ctx)
        last_t[0] = c.t_s
        if state["gaps"] and c.sm.state in (
            CellState.APPROACH,
            CellState.PROCESS,
            CellState.WAIT,
            CellState.NEXT,
        ):
            delta = tuple(abs(a - b) for a, b in zip(before, c.out.tool_setpoint_m, strict=True))
            steps.append((c.t_s - t_before, delta))
        moving_in_belt = c.sm.state in (CellState.APPROACH, CellState.PROCESS)
        if moving_in_belt and state["gaps"] < MAX_GAPS and c.t_s >= state["next_ok_t"]:
            key = "in_process" if c.sm.state is CellState.PROCESS else "in_approach"
            state[key] += 1
            state["gaps"] += 1
            state["skip"] = GAP_SLOTS
            state["next_ok_t"] = c.t_s + 0.4

    scan = _replace_scan(lr, lossy_scan)

    res = lr.run()
    rep = res.report
    assert state["in_process"] >= 2 and state["in_approach"] >= 2, state
    assert "ABORTING" not in " ".join(res.transitions), res.transitions
    # The setpoint never jumps: per axis at most what its maximum velocity covers in
    # the time since the last setpoint, the scan right after a gap included.
    for i, name in enumerate(("x", "y", "z")):
        vmax = cell.axes[name].max_velocity_mm_s
        worst = max(d[i] - vmax * dt for dt, d in steps)
        assert worst <= 0.05, (name, worst)
    reasons = rep["defects"]["missed_reasons"]
    lost = reasons.get("cycles_lost", 0)
    assert lost >= 1, reasons
    assert rep["defects"]["false_treatments"] == 0
    assert rep["defects"]["removed"] >= 3
    assert rep["tracking_error_mm"]["max"] <= 1.0


def test_a_gap_longer_than_the_watchdog_allows_is_a_controlled_stop_then_reset(
    tmp_path: Path,
) -> None:
    lr = _lockstep(tmp_path, 8)
    cell = lr.cell
    gap = cell.cycle.watchdog_sensitivity + 3
    state: dict[str, object] = {"skip": 0}

    def lossy_scan(ctx: TaskContext) -> None:
        c = lr.ctrl
        skip = state["skip"]
        assert isinstance(skip, int)
        if skip > 0:
            state["skip"] = skip - 1
            return
        scan(ctx)
        if "gap_at" not in state and c.sm.state is CellState.PROCESS:
            state["gap_at"] = c.t_s
            state["skip"] = gap
        if "gap_at" in state and "fault" not in state and c.sm.state is CellState.ABORTING:
            state["fault"] = (c.t_s, c.fault_text, c.out.water_jet, c.out.spindle)
        fault = state.get("fault")
        if isinstance(fault, tuple) and "reset" not in state and c.sm.state is CellState.ABORTED:
            state["reset"] = lr.operator.recover()

    scan = _replace_scan(lr, lossy_scan)
    res = lr.run()
    t_fault, text, jet, spindle = state["fault"]  # type: ignore[misc]
    assert f"{gap} scans lost in a row" in text
    assert any(e.kind == "fault" and "scans lost in a row" in e.text for e in lr.events)
    # The scan right after the gap is the one that stops (jet and spindle off).
    assert t_fault == state["gap_at"] + (gap + 1) * cell.cycle.period_us / 1e6
    assert not jet and not spindle
    assert state["reset"] == ""
    assert "ABORTED->CLEARING clear requested" in [t.split(" ", 1)[1] for t in res.transitions]
    assert res.report["defects"]["treated"] >= 1


def test_outputs_sent_late_take_the_next_slot_which_is_then_no_gap(tmp_path: Path) -> None:
    # A scan whose SYNC goes out more than half a period late reaches the drives in
    # the next slot, which the scheduler then skips: that slot took its outputs, so
    # the scan after it must make one period's step, not catch up two in one.
    lr = _lockstep(tmp_path, 6)
    cell = lr.cell
    period_s = cell.cycle.period_us / 1e6
    state = {"skip": 0, "late": 0, "next_t": 0.0}
    after_late: list[tuple[float, ...]] = []

    def late_scan(ctx: TaskContext) -> None:
        c = lr.ctrl
        if state["skip"]:
            state["skip"] = 0
            return  # the slot the late outputs went out in
        before = list(c.out.tool_setpoint_m)
        was_late = state["late"]
        scan(ctx)
        if was_late:
            state["late"] = 0
            after_late.append(
                tuple(abs(a - b) for a, b in zip(before, c.out.tool_setpoint_m, strict=True))
            )
        if c.sm.state is CellState.APPROACH and c.t_s >= state["next_t"] and len(after_late) < 30:
            c.outputs_sent_late(1)
            state.update(skip=1, late=1, next_t=c.t_s + 0.05)

    scan = _replace_scan(lr, late_scan)
    res = lr.run()
    assert len(after_late) >= 10, len(after_late)
    assert "ABORTING" not in " ".join(res.transitions), res.transitions
    assert lr.ctrl.counters["lost_scans"] == 0
    for i, name in enumerate(("x", "y", "z")):
        vmax = cell.axes[name].max_velocity_mm_s
        worst = max(d[i] for d in after_late)
        assert worst <= vmax * period_s + 0.001, (name, worst)
    # The treatments still follow their objects.
    assert res.report["tracking_error_mm"]["max"] <= 1.0
