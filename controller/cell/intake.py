"""The objects on the belt, from the light barrier to past the working window.

Every object the tracker triggers on becomes an :class:`ObjectEntry`; its inspection
(from the vision or the oracle) turns its defect goals into :class:`DefectTask` s, or
marks it uninspected with the reason; when it has left the window its pending tasks
are missed, the sorting decides whether it is diverted, and its entry goes with a
``left_window`` event that carries its outcome. :class:`Intake` also records the
outcome of a task (missed, ignored, treated) for the others, so that every outcome
is counted and reported the same way.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Final

import numpy as np

from controller.cell.events import CellLog, EventKind, MissReason, UninspectedReason
from controller.cell.selection import DefectTask, TaskStatus
from controller.cell.sorting import Diverter
from controller.cell.tracking import TrackedObject
from controller.cell.treating import treatment_duration_s
from controller.configuration.cell import CellConfig
from controller.configuration.recipe import Recipe
from controller.frames import BeltFrame
from controller.goals import InspectionStatus, ObjectInspection, Treatment
from controller.motion.trajectory import AxisLimits

TASK_SWEEP_SCANS: Final = 64
"""Finished tasks leave the task list when an object leaves, or every this many scans."""


@dataclass
class ObjectEntry:
    obj: TrackedObject
    recipe: Recipe
    inspected: InspectionStatus | None = None
    inspection_reason: str = ""
    tasks: list[DefectTask] = field(default_factory=list)
    surface: np.ndarray | None = None
    in_window: bool = False
    left: bool = False
    captured: bool = False

    @property
    def frame(self) -> BeltFrame:
        """The object's belt frame."""
        return self.obj.frame


class Intake:
    """The objects in the cell and the defect tasks they brought."""

    def __init__(self, cell: CellConfig, limits: AxisLimits, log: CellLog) -> None:
        self.cell = cell
        self.limits = limits
        self.log = log
        self.diverter = Diverter(cell.layout.diverter_x_mm)
        self.objects: dict[int, ObjectEntry] = {}
        self.tasks: list[DefectTask] = []
        """The tasks still to do (finished ones are swept out now and then)."""
        self._task_seq = 0

    def add(self, obj: TrackedObject, recipe: Recipe) -> ObjectEntry:
        """A new object, triggered at the barrier, under ``recipe``."""
        entry = ObjectEntry(obj, recipe)
        self.objects[obj.object_id] = entry
        return entry

    # -- outcomes ----------------------------------------------------------------------

    def uninspected(self, entry: ObjectEntry, code: UninspectedReason, reason: str) -> None:
        """The object will not be inspected (the first reason wins)."""
        if entry.inspected is not None:
            return
        entry.inspected = InspectionStatus.UNINSPECTED
        entry.inspection_reason = reason
        self.log.counters["uninspected"] += 1
        self.log.emit(EventKind.UNINSPECTED, reason, entry.obj.object_id, reason=code)

    def miss(self, task: DefectTask, code: MissReason, reason: str) -> None:
        """The task will not be treated: marked missed, counted and reported."""
        task.status = TaskStatus.MISSED
        task.reason = reason
        task.miss = code
        self.log.counters["missed"] += 1
        self.defect_event(EventKind.DEFECT_MISSED, task)

    def treated(self, task: DefectTask) -> None:
        """The task's treatment is done."""
        task.status = TaskStatus.TREATED
        self.log.counters["treated"] += 1
        task.reason = ""
        self.defect_event(EventKind.DEFECT_TREATED, task)

    def defect_event(self, kind: EventKind, task: DefectTask) -> None:
        """The event of a task's outcome, with its defect's class, treatment and place."""
        g = task.goal
        self.log.emit(
            kind,
            task.reason,
            task.object_id,
            g.defect_id,
            task.miss if kind is EventKind.DEFECT_MISSED else None,
            defect_class=g.defect_class,
            treatment=str(g.treatment),
            x_mm=g.surface_mm[0],
            y_mm=g.surface_mm[1],
            z_mm=g.surface_mm[2],
        )

    # -- inspections -------------------------------------------------------------------

    def take_inspections(self, inspections: Iterable[ObjectInspection]) -> None:
        """Inspections that came back: goals become tasks (or ignored or missed ones)."""
        counters = self.log.counters
        for insp in inspections:
            entry = self.objects.get(insp.object_id)
            if entry is None or entry.inspected is not None:
                continue
            if insp.status is not InspectionStatus.OK:
                self.uninspected(
                    entry, UninspectedReason.VISION, insp.reason or "vision gave no result"
                )
                continue
            entry.inspected = InspectionStatus.OK
            if insp.surface_mm is not None and len(insp.surface_mm):
                entry.surface = insp.surface_mm
            rcp = entry.recipe
            self.log.emit(
                EventKind.GOALS_RECEIVED,
                f"{len(insp.goals)} goals",
                insp.object_id,
                goals=len(insp.goals),
                latency_ms=insp.latency_ms,
            )
            for g in insp.goals:
                treatment = g.treatment
                self._task_seq += 1
                task = DefectTask(insp.object_id, entry.obj.s0_mm, g, self._task_seq, rcp.name)
                if treatment is Treatment.IGNORE:
                    task.status = TaskStatus.IGNORED
                    task.reason = f"class {g.defect_class} is not treated by recipe {rcp.name}"
                    counters["ignored"] += 1
                    self.defect_event(EventKind.DEFECT_IGNORED, task)
                elif not self._within_limits(g.goal_mm, g.surface_mm):
                    task.status = TaskStatus.MISSED
                    task.reason = "goal outside the software limits"
                    task.miss = MissReason.OUTSIDE_LIMITS
                    counters["missed"] += 1
                    self.defect_event(EventKind.DEFECT_MISSED, task)
                else:
                    task.treat_s = treatment_duration_s(task, rcp, treatment)
                entry.tasks.append(task)
                if task.status is TaskStatus.PENDING:
                    self.tasks.append(task)

    def _within_limits(
        self, goal_b: tuple[float, float, float], surf_b: tuple[float, float, float]
    ) -> bool:
        lim = self.limits
        for p in (goal_b, surf_b):
            if not (lim.min_mm[1] <= p[1] <= lim.max_mm[1]):
                return False
        return lim.min_mm[2] <= goal_b[2] <= lim.max_mm[2]

    # -- the window --------------------------------------------------------------------

    def update_window(self, s: float, cycle: int) -> None:
        """Objects entering the window, and those that have left it (belt travel ``s``)."""
        lay = self.cell.layout
        done: list[int] = []
        for oid, e in self.objects.items():
            lead = e.obj.x_machine(s)
            if not e.in_window and lead >= lay.window_start_x_mm:
                e.in_window = True
                self.log.emit(EventKind.ENTERED_WINDOW, "", oid)
            length = (
                e.obj.length_mm
                if e.obj.length_mm is not None
                else e.recipe.product_size.length_mm[1]
            )
            if lead - length > lay.window_end_x_mm and not e.left:
                e.left = True
                done.append(oid)
        for oid in done:
            e = self.objects[oid]
            if e.inspected is None:
                self.uninspected(
                    e,
                    UninspectedReason.NO_RESULT,
                    "no vision result before the object left the window",
                )
            for t in e.tasks:
                if t.status is TaskStatus.PENDING:
                    self.miss(t, MissReason.OBJECT_LEFT, "object left the window")
            self._sort(e, s)
            self.log.emit(
                EventKind.LEFT_WINDOW,
                e.inspection_reason,
                oid,
                recipe=e.recipe.name,
                s0_mm=e.obj.s0_mm,
                s0_counts=e.obj.s0_counts,
                length_mm=e.obj.length_mm if e.obj.length_mm is not None else -1.0,
                flags=",".join(sorted(e.obj.flags)),
                seen=len(e.tasks),
                status=str(e.inspected or "uninspected"),
                treated=sum(t.status is TaskStatus.TREATED for t in e.tasks),
                missed=sum(t.status is TaskStatus.MISSED for t in e.tasks),
                ignored=sum(t.status is TaskStatus.IGNORED for t in e.tasks),
            )
            del self.objects[oid]
        if done or not cycle % TASK_SWEEP_SCANS:
            self.tasks = [
                t for t in self.tasks if t.status in (TaskStatus.PENDING, TaskStatus.ACTIVE)
            ]

    def _sort(self, e: ObjectEntry, s: float) -> None:
        """Divert the object at the diverter if its recipe says so for its outcome."""
        why = self.diverter.decide(e.obj, e.recipe, e.inspected, e.tasks, s)
        if not why:
            return
        e.obj.flags.add("diverted")
        self.log.counters["diverted"] += 1
        self.log.emit(EventKind.DIVERTED, ", ".join(why), e.obj.object_id)
