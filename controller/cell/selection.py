"""Choosing what to treat next: earliest deadline first, or first-in-first-out.

A defect goal sits still in its object's belt frame B; in the machine frame its X
is ``x_B + (s - s0)``. The usable stretch of the working window is
``[window_start + entry_margin, window_end - exit_margin]`` (M, mm). A defect's
*deadline* is when it reaches the downstream end; it is *ready* when it will be in
the window by the time the tool gets there; it is *feasible* when the approach
(time from the trajectory generator), the treatment and the margin fit before the
deadline. A defect that is not feasible now can only get worse, so it is missed
with the reason. EDF takes the ready, feasible defect with the earliest deadline;
FIFO takes the oldest defect (object order, then defect order) and waits for it.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from controller.cell.events import MissReason
from controller.frames import BeltFrame
from controller.goals import DefectGoal

APPROACH_FACTOR = 1.25
"""Planned paths are longer than the straight Ruckig move the estimate is based on."""
APPROACH_OVERHEAD_S = 0.008
"""Planning hand-over and settling at the goal, s."""


class TaskStatus(enum.StrEnum):
    PENDING = "pending"
    ACTIVE = "active"
    TREATED = "treated"
    MISSED = "missed"
    IGNORED = "ignored"


@dataclass
class DefectTask:
    """A defect goal the cell still has to deal with."""

    object_id: int
    s0_mm: float
    goal: DefectGoal
    seq: int
    recipe: str
    status: TaskStatus = TaskStatus.PENDING
    reason: str = ""
    miss: MissReason | None = None
    """Why it was missed (``status`` MISSED); ``reason`` says it with the numbers."""
    treat_s: float = 0.0
    passed: int = -1
    """The most downstream tool station that gave it up (it is left to those below)."""

    @property
    def frame(self) -> BeltFrame:
        """The belt frame of the task's object."""
        return BeltFrame(self.s0_mm)

    @property
    def key(self) -> tuple[int, int]:
        return (self.object_id, self.goal.defect_id)


@dataclass(frozen=True)
class Window:
    start_mm: float
    end_mm: float


@dataclass(frozen=True)
class Decision:
    chosen: DefectTask | None
    missed: tuple[tuple[DefectTask, MissReason, str], ...]


def x_machine(task: DefectTask, s_mm: float) -> float:
    """Machine-frame X (mm) of the task's goal at belt travel ``s_mm``."""
    return task.frame.x_to_machine(task.goal.goal_mm[0], s_mm)


def select(
    tasks: Sequence[DefectTask],
    policy: str,
    s_mm: float,
    v_mm_s: float,
    window: Window,
    approach_s: Callable[[DefectTask], float],
    margin_s: float,
    pass_on: bool = False,
) -> Decision:
    """Pick the next task (or none) and list the tasks that can no longer be done.

    ``pass_on``: a station with others downstream; what it cannot do any more is not
    missed but left to them (skipped here).

    ``approach_s(task)`` is the time Ruckig needs to bring the tool straight to the
    goal from where it is (s); the path may be longer (``APPROACH_FACTOR``).
    ``task.treat_s`` is the treatment time; ``v_mm_s`` the belt velocity.
    """
    missed: list[tuple[DefectTask, MissReason, str]] = []
    ready: list[tuple[float, int, DefectTask]] = []
    slack: dict[int, tuple[float, float, float]] = {}
    """Per ready task (by seq): time to spare, time needed, approach time (s)."""
    fifo_head: DefectTask | None = None
    v = max(v_mm_s, 1e-6)
    for task in sorted(tasks, key=lambda t: t.seq):
        if task.status is not TaskStatus.PENDING:
            continue
        x_now = x_machine(task, s_mm)
        t_exit = (window.end_mm - x_now) / v
        t_enter = (window.start_mm - x_now) / v
        if t_exit <= 0 and pass_on:
            continue
        if t_exit <= 0:
            missed.append(
                (
                    task,
                    MissReason.LEFT_WINDOW,
                    f"left the window before treatment (x = {x_now:.1f} mm)",
                )
            )
            continue
        t_app = approach_s(task)
        need = t_app * APPROACH_FACTOR + APPROACH_OVERHEAD_S + task.treat_s + margin_s
        if not math.isfinite(t_app) and pass_on:
            continue
        if not math.isfinite(t_app):
            missed.append((task, MissReason.NO_TRAJECTORY, "no trajectory to the goal"))
            continue
        if need > t_exit and pass_on:
            continue
        if need > t_exit:
            left_ms = t_exit * 1000
            missed.append(
                (
                    task,
                    MissReason.INFEASIBLE,
                    f"infeasible: needs {need * 1000:.0f} ms, {left_ms:.0f} ms left",
                )
            )
            continue
        # Ready: even a tool as fast as Ruckig says gets there after the goal entered.
        is_ready = t_app >= t_enter
        if fifo_head is None:
            fifo_head = task
        if is_ready:
            ready.append((t_exit, task.seq, task))
            slack[task.seq] = (t_exit - need, need, t_app)
    if policy == "fifo":
        chosen = (
            fifo_head if fifo_head is not None and any(r[2] is fifo_head for r in ready) else None
        )
        return Decision(chosen, tuple(missed))
    ready.sort(key=lambda r: (r[0], r[1]))
    if policy == "tour" and len(ready) > 1:
        return Decision(_short_tour(ready, slack), tuple(missed))
    return Decision(ready[0][2] if ready else None, tuple(missed))


def _short_tour(
    ready: list[tuple[float, int, DefectTask]], slack: dict[int, tuple[float, float, float]]
) -> DefectTask:
    """The ready task nearest to the tool (shortest approach) that leaves the task with
    the earliest deadline its time: it is done first only if the earliest still fits
    after it (its whole need fits in the earliest one's spare time)."""
    first = ready[0][2]
    spare = slack[first.seq][0]
    best = first
    best_app = slack[first.seq][2]
    for _t_exit, seq, task in ready[1:]:
        _s, need, t_app = slack[seq]
        if t_app < best_app and need <= spare:
            best, best_app = task, t_app
    return best
