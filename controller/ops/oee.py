"""OEE (availability, performance, quality) over a sliding period, in the operations
process, from the state history the scan's status gives and the objects that left.

The terms (docs/operations.md, "OEE"), all over the last ``period_s`` of scan time
(or since the start when that is shorter):

* **planned time**: time in unit mode Production in a state where the cell is meant
  to produce: Starting, Execute, Holding, Held, Unholding, Suspending, Suspended,
  Unsuspending, Aborting, Aborted, Clearing. Stopped, Idle, Resetting and Stopping
  (an operator stopped, or has not started) and the other unit modes are not planned.
* **run time**: of that, time in Execute.
* **availability** = run time / planned time.
* **performance** = belt travel during run time / (rated speed x run time): the mean
  belt speed while executing against the rated speed, the fastest the running recipe
  may run (``belt.max_speed_mm_s``, default its ``belt.speed_mm_s``; within the
  cell's limit). Ramps and a slower setpoint lower it; at most 1.
* **quality** = good objects / processed objects, of the objects that left the cell
  in the period (processed: left inspected or uninspected; good: inspected and no
  defect missed, the complement of ``ProdDefectiveCount``).
* **OEE** = availability x performance x quality.

A term with nothing to divide by (no planned time, no run time, no object) is
``None``. The state history is sampled at the status block's rate (every
housekeeping cycle, 100 ms by default): a transition is placed at the first status
that shows it.

Pure logic on the times it is given: no clock is read here.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Final

from controller.ipc.records import PackMLState, UnitMode

PLANNED_STATES: Final = frozenset(
    {
        PackMLState.STARTING,
        PackMLState.EXECUTE,
        PackMLState.HOLDING,
        PackMLState.HELD,
        PackMLState.UNHOLDING,
        PackMLState.SUSPENDING,
        PackMLState.SUSPENDED,
        PackMLState.UNSUSPENDING,
        PackMLState.ABORTING,
        PackMLState.ABORTED,
        PackMLState.CLEARING,
    }
)
"""PackML states that count as planned production time (in unit mode Production)."""
MAX_GAP_S: Final = 5.0
"""A gap between two status samples longer than this (the operations process did not
run) is not attributed to any state."""


@dataclass
class _Segment:
    t0: float
    t1: float
    planned: bool
    run: bool
    travel_mm: float
    ideal_mm: float


class OeeCounter:
    """Availability, performance and quality over the last ``period_s`` seconds.

    Feed it with :meth:`sample` (each status: scan time, PackML state, unit mode,
    belt travel, rated speed) and :meth:`object_left` (each object that left the
    cell); :meth:`figures` gives the terms at the last sample's time.
    """

    def __init__(self, period_s: float) -> None:
        if not period_s > 0:
            raise ValueError(f"OEE period must be > 0 s, got {period_s}")
        self.period_s = period_s
        self._segments: deque[_Segment] = deque()
        self._objects: deque[tuple[float, bool]] = deque()
        self._last: tuple[float, int, int, float, float] | None = None
        self.now_s = 0.0

    def sample(
        self, t_s: float, state: int, mode: int, belt_s_mm: float, rated_mm_s: float
    ) -> None:
        """The status at scan time ``t_s``: the time since the previous sample is
        the previous sample's state's."""
        last = self._last
        self._last = (t_s, state, mode, belt_s_mm, rated_mm_s)
        if last is None:
            self.now_s = t_s
            return
        t0, st0, mode0, s0, rated0 = last
        dt = t_s - t0
        if dt < 0.0:  # an older status: ignored
            self._last = last
            return
        if dt == 0.0:  # the same instant: the newer view of it holds from here
            return
        self.now_s = t_s
        if dt > MAX_GAP_S:
            self._trim()
            return
        planned = mode0 == UnitMode.PRODUCTION and st0 in PLANNED_STATES
        run = planned and st0 == PackMLState.EXECUTE
        travel = max(belt_s_mm - s0, 0.0) if run else 0.0
        ideal = rated0 * dt if run else 0.0
        seg = self._segments[-1] if self._segments else None
        if seg is not None and seg.t1 == t0 and seg.planned == planned and seg.run == run:
            seg.t1 = t_s
            seg.travel_mm += travel
            seg.ideal_mm += ideal
        else:
            self._segments.append(_Segment(t0, t_s, planned, run, travel, ideal))
        self._trim()

    def object_left(self, t_s: float, good: bool) -> None:
        """An object left the cell at scan time ``t_s``; ``good``: inspected and no
        defect missed."""
        self._objects.append((t_s, good))
        if t_s > self.now_s:
            self.now_s = t_s
        self._trim()

    def _trim(self) -> None:
        start = self.now_s - self.period_s
        while self._segments and self._segments[0].t1 <= start:
            self._segments.popleft()
        while self._objects and self._objects[0][0] < start:
            self._objects.popleft()

    def figures(self) -> dict[str, Any]:
        """``availability``, ``performance``, ``quality``, ``oee`` (fractions 0-1 or
        ``None``), and what they come from: ``planned_s``, ``run_s``, ``processed``,
        ``good``, ``period_s``."""
        start = self.now_s - self.period_s
        planned = run = travel = ideal = 0.0
        for seg in self._segments:
            length = seg.t1 - seg.t0
            inside = seg.t1 - max(seg.t0, start)
            if inside <= 0.0 or length <= 0.0:
                continue
            share = min(inside / length, 1.0)
            if seg.planned:
                planned += inside
            if seg.run:
                run += inside
                travel += seg.travel_mm * share
                ideal += seg.ideal_mm * share
        processed = sum(1 for t, _ in self._objects if t >= start)
        good = sum(1 for t, g in self._objects if t >= start and g)
        availability = run / planned if planned > 0.0 else None
        performance = min(travel / ideal, 1.0) if ideal > 0.0 else None
        quality = good / processed if processed else None
        oee = (
            availability * performance * quality
            if availability is not None and performance is not None and quality is not None
            else None
        )
        return {
            "availability": _round(availability),
            "performance": _round(performance),
            "quality": _round(quality),
            "oee": _round(oee),
            "planned_s": round(planned, 3),
            "run_s": round(run, 3),
            "processed": processed,
            "good": good,
            "period_s": self.period_s,
        }


def _round(x: float | None) -> float | None:
    return None if x is None else round(x, 4)
