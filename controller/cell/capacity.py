"""The cell's tool stations as deadline-bound servers in series: how much of a set of
defect tasks they can treat at a belt speed.

One model for two users: ``controller capacity`` (``harness/capacity.py``) sweeps belt
speeds and station counts over a sample of objects, and the scan's belt-speed policy
(:mod:`controller.cell.belt_speed`) asks it, a few times a second, which belt speed
still lets the stations finish the defects they already know of.

* **Service time** of a defect at a station: its treatment time plus an approach time
  :func:`approach_s` from the station's axis limits (up to the clearance height,
  across, down again: three jerk-limited moves from rest to rest, as the planner's
  corners are followed) and the cell's selection and planning overhead.
* **Windows**: station k can treat a defect while it is inside k's window (less the
  recipe's margins), if the approach (x the cell's approach factor), the treatment
  and the recipe's margin fit before it leaves; each station takes the earliest
  deadline first, as the cell does, and what it cannot do goes on to the next
  station; what the last cannot do is missed.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

from controller.cell.approach import SELECT_EVERY_SCANS
from controller.cell.selection import APPROACH_FACTOR, APPROACH_OVERHEAD_S
from controller.configuration.cell import CellConfig

TYPICAL_GOAL_Z_MM: Final = 45.0
"""Height of a typical goal above the belt (mid-height of a tuber, plus the standoff)."""
TYPICAL_ACROSS_MM: Final = 50.0
"""A typical move across the belt and along it between defects (mm)."""


@dataclass(frozen=True)
class StationWindow:
    start_mm: float
    end_mm: float
    approach_s: float


@dataclass(frozen=True)
class Defect:
    x0_mm: float
    """Its X in M at time 0 (it moves downstream at the belt speed)."""
    treat_s: float
    first: int = 0
    """The first station that may take it (the ones upstream have passed it on)."""


@dataclass(frozen=True)
class Served:
    """What the stations did with the defects: per station, the indices it treated and
    the time it was busy (s); ``left``: the indices no station could treat."""

    treated: tuple[tuple[int, ...], ...]
    busy_s: tuple[float, ...]
    left: tuple[int, ...]

    @property
    def count(self) -> int:
        return sum(len(t) for t in self.treated)


def move_s(d_mm: float, v: float, a: float, j: float) -> float:
    """Time of a move over ``d_mm`` from rest to rest (s): the trapezoid of ``v`` and
    ``a``, plus ``a / j`` for the jerk-limited corners."""
    d = abs(d_mm)
    if d <= 0.0:
        return 0.0
    t = d / v + v / a if d >= v * v / a else 2.0 * math.sqrt(d / a)
    return t + a / j


def approach_s(cell: CellConfig, station: int) -> float:
    """The approach of a typical defect at ``station`` (s): up to the clearance height,
    across, down to the goal, one move after the other, plus the cell's selection and
    planning overhead."""
    st = cell.tool_stations[station]
    ax = {k: cell.axes[n] for k, n in zip("xyz", st.axes.names(), strict=True)}
    z = ax["z"]
    dz = max(cell.tool.clearance_z_mm - TYPICAL_GOAL_Z_MM, 0.0)
    t_z = move_s(dz, z.max_velocity_mm_s, z.max_acceleration_mm_s2, z.max_jerk_mm_s3)
    y = ax["y"]
    t_xy = move_s(
        TYPICAL_ACROSS_MM, y.max_velocity_mm_s, y.max_acceleration_mm_s2, y.max_jerk_mm_s3
    )
    period_s = cell.cycle.period_us / 1e6
    return 2.0 * t_z + t_xy + SELECT_EVERY_SCANS * period_s / 2.0 + APPROACH_OVERHEAD_S


def serve(
    defects: Sequence[Defect],
    wins: Sequence[StationWindow],
    v_mm_s: float,
    margin_s: float,
    free_s: Sequence[float] = (),
) -> Served:
    """Stations in series, each EDF with what the one upstream could not do.

    ``free_s[k]``: when station k is free for a new defect (s from time 0; 0 when not
    given), as when it is busy with one already.
    """
    v = max(v_mm_s, 1e-6)
    left = list(range(len(defects)))
    treated: list[tuple[int, ...]] = []
    busy_all: list[float] = []
    for k, w in enumerate(wins):
        # (release, deadline, index): in the window from release to deadline
        jobs = sorted(
            ((w.start_mm - defects[i].x0_mm) / v, (w.end_mm - defects[i].x0_mm) / v, i)
            for i in left
            if defects[i].first <= k
        )
        t = free_s[k] if k < len(free_s) else 0.0
        busy = 0.0
        n = 0
        ready: list[tuple[float, float, int]] = []
        done: list[int] = []
        while n < len(jobs) or ready:
            if not ready and n < len(jobs) and jobs[n][0] - w.approach_s > t:
                t = jobs[n][0] - w.approach_s
            # released: the tool reaches the goal when (or after) it enters the window
            while n < len(jobs) and jobs[n][0] - w.approach_s <= t:
                r, d, i = jobs[n]
                heapq.heappush(ready, (d, r, i))
                n += 1
            if not ready:
                continue
            d, r, i = heapq.heappop(ready)
            need = w.approach_s * APPROACH_FACTOR + defects[i].treat_s + margin_s
            if t + need > d:
                continue  # cannot finish it here any more: for the next station
            service = w.approach_s + defects[i].treat_s
            t = max(t, r - w.approach_s) + service
            busy += service
            done.append(i)
        gone = set(done)
        left = [i for i in left if i not in gone]
        treated.append(tuple(done))
        busy_all.append(busy)
    return Served(tuple(treated), tuple(busy_all), tuple(left))
