"""One tool station of the cell: a gantry, its working window and its motion state.

A cell has one or more stations along the belt (``CellConfig.tool_stations``, upstream
first). Each has its own trajectory generator, approach (choice of defect, plan,
corners), treatment in progress and outputs (setpoint, velocity, water jet, spindle).
The cell's state machine says what every station does outside Execute (start, hold,
stop, abort: all alike); inside Execute each station steps its own WAIT / APPROACH /
PROCESS / NEXT (the first station's is the cell's own state, the others'
:attr:`ToolStation.state`).

Stations share the defect tasks: a station chooses among the pending tasks inside its
window; one it cannot finish in time (or drops) stays pending for the stations
downstream, and only the last station that can still reach it misses it
(:func:`controller.cell.selection.select` with ``pass_on``).
"""

from __future__ import annotations

from controller.cell.approach import Approach, MissFn, PlanService
from controller.cell.io import StationOutputs
from controller.cell.selection import Window
from controller.cell.statemachine import CellState
from controller.cell.treating import ActiveTreatment
from controller.configuration.cell import CellConfig, StationConfig
from controller.motion.trajectory import AxisLimits, BeltEstimate, TrajectoryGenerator


class ToolStation:
    """One gantry with its window, generator, approach and outputs."""

    def __init__(
        self,
        index: int,
        cfg: StationConfig,
        cell: CellConfig,
        belt: BeltEstimate,
        planner: PlanService,
        window: Window,
        period_s: float,
        miss: MissFn,
        last: bool,
        history: int | None,
    ) -> None:
        self.index = index
        self.cfg = cfg
        self.name = cfg.name
        self.last = last
        """The most downstream station: what it cannot do is missed."""
        self.window = window
        """Where it may treat (its window less the recipe's margins)."""
        self.window_end_mm = cfg.window_end_x_mm
        ax = [cell.axes[n] for n in cfg.axes.names()]
        self.limits = AxisLimits(
            min_mm=(ax[0].min_mm + ax[0].offset_mm, ax[1].min_mm + ax[1].offset_mm,
                    ax[2].min_mm + ax[2].offset_mm),
            max_mm=(ax[0].max_mm + ax[0].offset_mm, ax[1].max_mm + ax[1].offset_mm,
                    ax[2].max_mm + ax[2].offset_mm),
            velocity=(ax[0].max_velocity_mm_s, ax[1].max_velocity_mm_s,
                      ax[2].max_velocity_mm_s),
            acceleration=(ax[0].max_acceleration_mm_s2, ax[1].max_acceleration_mm_s2,
                          ax[2].max_acceleration_mm_s2),
            jerk=(ax[0].max_jerk_mm_s3, ax[1].max_jerk_mm_s3, ax[2].max_jerk_mm_s3),
        )  # fmt: skip
        self.park_m = (
            ax[0].park_mm + ax[0].offset_mm,
            ax[1].park_mm + ax[1].offset_mm,
            ax[2].park_mm + ax[2].offset_mm,
        )
        self.gen = TrajectoryGenerator(self.limits, period_s)
        self.gen.safe_z_mm = cell.tool.clearance_z_mm
        self.approach = Approach(
            cell, self.gen, belt, planner, window, self.limits, miss, history, index, last
        )
        self.treat: ActiveTreatment | None = None
        self.retracting = False
        self.homed = False
        self.state = CellState.WAIT
        """Its own Execute state (stations after the first)."""
        self.o = StationOutputs()
        self.sent: list[float] | None = None
        """The setpoint sent last (the last limiter's reference)."""
        self.treated = 0

    @property
    def busy(self) -> bool:
        """A defect being approached or treated."""
        return self.approach.active is not None
