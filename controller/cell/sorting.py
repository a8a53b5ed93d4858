"""Sorting: which objects the diverter pushes off the belt, and when it is open.

When an object leaves the working window, :meth:`Diverter.decide` says whether its
recipe wants it diverted for its outcome (uninspected, a defect missed) and, if so,
books the stretch of belt travel during which the gate is open for it: from its
leading edge reaching the gate to its trailing edge past it, with a margin on both
sides. :meth:`Diverter.is_open` is the gate's output for a belt position.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Final

from controller.cell.selection import DefectTask, TaskStatus
from controller.cell.tracking import TrackedObject
from controller.configuration.recipe import DivertWhen, Recipe
from controller.goals import InspectionStatus

DIVERTER_MARGIN_MM: Final = 10.0
"""The diverter opens this far before an object's leading edge and closes this far
after its trailing edge (belt travel)."""


_UNDONE: Final = frozenset({TaskStatus.MISSED, TaskStatus.PENDING, TaskStatus.ACTIVE})


class Diverter:
    """The booked openings of the diverter at ``x_mm`` (M; None: the cell has none)."""

    def __init__(self, x_mm: float | None) -> None:
        self.x_mm = x_mm
        self.queue: deque[tuple[float, float, int]] = deque()
        """(belt travel opening, belt travel closing, object id) of objects to divert."""

    def decide(
        self,
        obj: TrackedObject,
        recipe: Recipe,
        inspected: InspectionStatus | None,
        tasks: Sequence[DefectTask],
        s_mm: float,
    ) -> list[str]:
        """Why the object leaving now (belt travel ``s_mm``) is diverted, empty if it is
        not; when it is, its opening is booked."""
        when = recipe.sorting.divert
        x_div = self.x_mm
        if not when or x_div is None:
            return []
        why = []
        if DivertWhen.UNINSPECTED in when and inspected is not InspectionStatus.OK:
            why.append("uninspected")
        # An object is sorted when its trailing edge has left the (last) working window,
        # upstream of the gate: every defect it still has is missed by then (one still
        # active cannot be finished outside the window either).
        if DivertWhen.MISSED in when and any(t.status in _UNDONE for t in tasks):
            why.append("defect missed")
        if not why:
            return why
        length = obj.length_mm if obj.length_mm is not None else recipe.product_size.length_mm[1]
        # Belt travel at which the leading edge reaches the gate, less a margin; open
        # until the trailing edge is past it.
        s_open = s_mm + (x_div - obj.x_machine(s_mm)) - DIVERTER_MARGIN_MM
        self.queue.append((s_open, s_open + length + 2.0 * DIVERTER_MARGIN_MM, obj.object_id))
        return why

    def is_open(self, s_mm: float) -> bool:
        """Whether the gate is open at belt travel ``s_mm`` (drops openings passed)."""
        q = self.queue
        while q and q[0][1] < s_mm:
            q.popleft()
        return any(lo <= s_mm <= hi for lo, hi, _ in q)
