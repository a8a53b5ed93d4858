"""The adaptive belt speed (the recipe's ``belt.adaptive``): slow the belt while the
tool stations cannot finish the defects they know of, speed it up again when they can.

Every ``every_s`` the scan hands :meth:`BeltSpeedPolicy.decide` the defect tasks still
to do (their place on the belt now, their treatment time, the stations that passed them
on) and when each station is free again. The policy asks the capacity model
(:func:`controller.cell.capacity.serve`: the stations in series, each earliest deadline
first) how many of them the stations treat at each speed of its grid, from
``min_mm_s`` to ``max_mm_s`` in ``step_mm_s``, and takes the fastest speed that treats
as many as the slowest. The queue it judges is what the vision has already reported:
the objects between the cameras and the last window, a few seconds of belt.

The belt ramps to the chosen speed at the recipe's ``belt.ramp_mm_s2``. A slower belt
only gives every known defect more time; a faster one takes time away, so the belt
speeds up only when the model says nothing known is lost by it, and not within
``hold_s`` of the last change (no hunting on every new object). The tracking is by the
encoder and the motion is belt-compensated from the measured belt velocity, as for an
operator's speed change.

Objects are assumed to lie on the belt at a spacing in mm that does not depend on the
belt's speed (the infeed follows the cell's belt, as when the line upstream takes the
cell's speed from OPC UA ``CurMachSpeed``): a slower belt brings fewer objects per
second.
"""

from __future__ import annotations

from collections.abc import Sequence

from controller.cell.capacity import Defect, StationWindow, serve
from controller.configuration.recipe import AdaptiveSpeedSettings


class BeltSpeedPolicy:
    """Chooses production's belt speed from the known defect tasks."""

    def __init__(
        self,
        settings: AdaptiveSpeedSettings,
        windows: Sequence[StationWindow],
        margin_s: float,
        period_s: float,
    ) -> None:
        self.settings = settings
        self.windows = tuple(windows)
        self.margin_s = margin_s
        self.every_scans = max(1, round(settings.every_s / period_s))
        self.chosen_mm_s = settings.max_mm_s
        """The speed chosen last (mm/s)."""
        self.changed_t_s = -1e9
        self.changes = 0
        """How many times the chosen speed changed."""
        self.slowest_mm_s = settings.max_mm_s
        """The slowest speed chosen so far (mm/s)."""

    def grid(self, hi_mm_s: float) -> list[float]:
        """The speeds to choose from, slowest first, up to ``hi_mm_s``."""
        s = self.settings
        hi = max(s.min_mm_s, min(s.max_mm_s, hi_mm_s))
        out = [s.min_mm_s]
        v = s.min_mm_s + s.step_mm_s
        while v < hi - 1e-9:
            out.append(v)
            v += s.step_mm_s
        if hi > out[-1]:
            out.append(hi)
        return out

    def treated(self, defects: Sequence[Defect], free_s: Sequence[float], v_mm_s: float) -> int:
        """How many of ``defects`` the stations treat at ``v_mm_s``."""
        return serve(defects, self.windows, v_mm_s, self.margin_s, free_s).count

    def decide(
        self,
        t_s: float,
        defects: Sequence[Defect],
        free_s: Sequence[float],
        hi_mm_s: float,
    ) -> float:
        """The belt speed to run at now (mm/s), at most ``hi_mm_s`` (the operator's).

        ``defects``: the pending tasks, X in M now; ``free_s[k]``: when station k is
        free (s from now).
        """
        grid = self.grid(hi_mm_s)
        best = grid[-1]
        if defects:
            want = self.treated(defects, free_s, grid[0])
            if want and self.treated(defects, free_s, best) < want:
                # The fastest speed that treats as many as the slowest (bisection on
                # the grid: fewer are treated the faster the belt runs).
                lo, hi = 0, len(grid) - 1
                while hi - lo > 1:
                    mid = (lo + hi) // 2
                    if self.treated(defects, free_s, grid[mid]) >= want:
                        lo = mid
                    else:
                        hi = mid
                best = grid[lo]
        cur = self.chosen_mm_s
        if best > cur and t_s - self.changed_t_s < self.settings.hold_s:
            best = cur
        if best != cur:
            self.chosen_mm_s = best
            self.changed_t_s = t_s
            self.changes += 1
            self.slowest_mm_s = min(self.slowest_mm_s, best)
        return self.chosen_mm_s
