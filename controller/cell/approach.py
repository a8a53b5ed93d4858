"""The approach to a defect: choosing it, asking the planner for a path, following it.

In WAIT and NEXT the cell picks the next defect (:func:`controller.cell.selection.select`,
EDF or FIFO), asks the planning service for a path from where the tool will be to a
point :data:`PRE_GOAL_MM` back from the goal on the approach line, in the object's belt
frame B, and in APPROACH follows the corners the planner returned as a chain of Ruckig
targets. :class:`Approach` keeps what that takes between scans: the task being
approached or treated (``active``), the plan awaited, the corners left, and the retreat
point of the last treatment (where the next approach starts from in NEXT). What cannot
be done any more is handed to the ``miss`` callback with its reason.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Sequence
from typing import Final, Protocol

import numpy as np

from controller.cell.events import MissReason
from controller.cell.planner_service import PlanRequest, PlanResult
from controller.cell.selection import DefectTask, TaskStatus, Window, select
from controller.cell.statemachine import CellState
from controller.configuration.cell import CellConfig
from controller.configuration.recipe import Recipe
from controller.frames import BeltFrame
from controller.motion.trajectory import AxisLimits, BeltEstimate, Frame, TrajectoryGenerator

Vec3 = tuple[float, float, float]

PRE_GOAL_MM: Final = 10.0
"""The planner's goal lies this far back from the defect goal along the approach line;
the last leg is straight along the treatment direction, which the tool follows anyway."""
CORNER_EDGE_MM: Final = 25.0
"""A corner this close to the end of the X travel cannot be reached with a margin."""
SELECT_EVERY_SCANS: Final = 4
"""In WAIT, look for work every 4th scan (Ruckig per candidate)."""

STATION_TICKETS: Final = 16
"""Plan tickets carry their station: ``ticket % STATION_TICKETS`` is its index."""

MissFn = Callable[[DefectTask, MissReason, str], None]


class PlanService(Protocol):
    def submit(self, req: PlanRequest) -> bool: ...
    def poll(self) -> list[PlanResult]: ...


class Obstacle(Protocol):
    """An object on the belt as the approach sees it: its frame and sampled surface."""

    @property
    def frame(self) -> BeltFrame: ...
    @property
    def surface(self) -> np.ndarray | None: ...


def retreat_point(goal: Vec3, approach_dir: Vec3) -> Vec3:
    """The point :data:`PRE_GOAL_MM` back from ``goal`` along the approach line."""
    g, d = goal, approach_dir
    return (g[0] - d[0] * PRE_GOAL_MM, g[1] - d[1] * PRE_GOAL_MM, g[2] - d[2] * PRE_GOAL_MM)


class Approach:
    """Choosing, planning and following the approach to one defect at a time."""

    def __init__(
        self,
        cell: CellConfig,
        gen: TrajectoryGenerator,
        belt: BeltEstimate,
        planner: PlanService,
        window: Window,
        limits: AxisLimits,
        miss: MissFn,
        history: int | None = None,
        station: int = 0,
        last: bool = True,
    ) -> None:
        """``station``: the index of its tool station (upstream first); ``last``: it is
        the most downstream one, so what it cannot do is missed (else it stays
        pending for the stations downstream)."""
        self.cell = cell
        self.gen = gen
        self.belt = belt
        self.planner = planner
        self.window = window
        self.limits = limits
        self._miss_fn = miss
        self.station = station
        self.last = last
        self.active: DefectTask | None = None
        """The task being approached or treated."""
        self.corners: list[Vec3] = []
        """The planned corners still to reach, in the active task's belt frame."""
        self.plan_wait: tuple[int, DefectTask, float] | None = None
        """(ticket, task, scan time submitted) of the plan awaited."""
        self.retreat: tuple[float, Vec3] | None = None
        """(s0 of its frame, point) the tool backs out to after a treatment."""
        self.plan_ms: deque[float] = deque(maxlen=history)
        self._ticket = station
        self._prefix: list[Vec3] = []

    def _miss(self, task: DefectTask, code: MissReason, reason: str) -> None:
        """The task is given up here: missed at the last station, else left to the
        stations downstream (never taken again by this one or one upstream)."""
        if self.last:
            self._miss_fn(task, code, reason)
            return
        task.status = TaskStatus.PENDING
        task.passed = max(task.passed, self.station)

    def clear(self) -> None:
        """Drop the approach (hold, stop, abort): no active task, no plan, no corners."""
        self.active = None
        self.corners = []
        self.plan_wait = None

    def approach_time(self, task: DefectTask) -> float:
        """What Ruckig needs to bring the tool straight to the task's goal (s)."""
        return self.gen.duration_to(Frame.BELT, task.s0_mm, task.goal.goal_mm, self.belt)

    def choose_and_plan(
        self,
        state: CellState,
        cycle: int,
        t_s: float,
        tasks: Sequence[DefectTask],
        recipe: Recipe,
        recipes: dict[str, Recipe],
        objects: Iterable[Obstacle],
    ) -> None:
        """In WAIT or NEXT: give up on a plan that is late, else pick the next task and
        submit its plan request (misses what the selection says cannot be done)."""
        if self.plan_wait is not None:
            _ticket, waiting, t_sub = self.plan_wait
            timeout = recipes[waiting.recipe].planning.timeout_s
            if t_s - t_sub > timeout:
                self.plan_wait = None
                self.active = None
                self._miss(
                    waiting,
                    MissReason.PLAN_LATE,
                    f"plan did not arrive within {timeout * 1000:.0f} ms",
                )
            return
        if self.corners:
            return
        if state is CellState.WAIT and cycle % SELECT_EVERY_SCANS:
            return
        k = self.station
        pending = [t for t in tasks if t.status is TaskStatus.PENDING and t.passed < k]
        if not pending:
            return
        dec = select(
            pending,
            recipe.scheduling.policy.value,
            self.belt.predicted(),
            self.belt.v_mm_s,
            self.window,
            self.approach_time,
            recipe.scheduling.margin_s,
            pass_on=not self.last,
        )
        for missed, code, reason in dec.missed:
            self._miss(missed, code, reason)
        task = dec.chosen
        if task is None:
            return
        task.status = TaskStatus.ACTIVE
        self.active = task
        self._ticket += STATION_TICKETS
        start_b, _ = self.gen.state_in(Frame.BELT, task.s0_mm)
        prefix: list[Vec3] = []
        if state is CellState.NEXT and self.retreat is not None:
            # Where the tool will be: the retreat point it is backing out to, in the
            # new task's frame (a point p' of frame s0' is p' + (s0 - s0') in frame s0).
            s0_old, t = self.retreat
            shift = task.frame.shift_from(BeltFrame(s0_old))
            start_b = [t[0] + shift, t[1], t[2]]
            prefix = [(start_b[0], start_b[1], start_b[2])]
        self.retreat = None
        planning = recipes[task.recipe].planning
        if state is CellState.WAIT:
            # Parked in M, the tool drifts upstream in B while the plan is made.
            start_b[0] -= self.belt.v_mm_s * planning.timeout_s
        g = task.goal.goal_mm
        tool = self.cell.tool
        req = PlanRequest(
            ticket=self._ticket,
            start_b=(start_b[0], start_b[1], start_b[2]),
            goal_b=retreat_point(g, task.goal.approach_dir),
            final_b=g,
            method=planning.method,
            clearance_z_mm=tool.clearance_z_mm,
            obstacles=obstacles_for(task, objects),
            cell_mm=planning.voxel_mm,
            inflate_mm=tool.radius_mm + tool.safety_margin_mm,
        )
        if not self.planner.submit(req):
            self.active = None
            self._miss(task, MissReason.PLANNER_FULL, "planner queue full")
            return
        self.plan_wait = (self._ticket, task, t_s)
        self._prefix = prefix

    def take_plans(self, results: Iterable[PlanResult] | None = None) -> None:
        """The plans that arrived (``results``: this station's, polled by the cell; None:
        poll the planner): the awaited one starts the corners (or is a miss)."""
        for res in self.planner.poll() if results is None else results:
            if results is None:
                self.plan_ms.append(res.plan_ms)
            if self.plan_wait is None or res.ticket != self.plan_wait[0]:
                continue
            _, task, _ = self.plan_wait
            self.plan_wait = None
            if not res.ok or not res.corners:
                self.active = None
                self._miss(task, MissReason.NO_PATH, f"no path: {res.reason}")
                continue
            self.corners = [*self._prefix, *res.corners]
            self._start_corner(task)

    def _start_corner(self, task: DefectTask) -> None:
        if self.corners:
            c = self.corners[0]
            self.gen.set_target_belt(task.s0_mm, c)

    def follow(self) -> None:
        """In APPROACH: on to the next corner when this one is reached (or out of the X
        travel); a miss when the window would end before the treatment."""
        task = self.active
        if task is None:
            return
        # Give up if the goal can no longer be treated inside the window.
        x_goal = task.frame.x_to_machine(task.goal.goal_mm[0], self.belt.predicted())
        left_s = (self.window.end_mm - x_goal) / max(self.belt.v_mm_s, 1e-6)
        if left_s < task.treat_s:
            self.corners = []
            self.active = None
            self._miss(
                task,
                MissReason.APPROACH_TOO_SLOW,
                "approach too slow: the window ends before the treatment would",
            )
            return
        if self.corners and self.gen.finished:
            self.corners.pop(0)
            self._start_corner(task)
        elif len(self.corners) > 1 and self._corner_out_of_travel(task):
            # A corner the X travel cannot reach any more (the retreat point of an
            # object leaving the window): go on to the next one, which is near the
            # target object.
            self.corners.pop(0)
            self._start_corner(task)

    def _corner_out_of_travel(self, task: DefectTask) -> bool:
        c = self.corners[0]
        x_m = task.frame.x_to_machine(c[0], self.belt.predicted())
        return (
            x_m > self.limits.max_mm[0] - CORNER_EDGE_MM
            or x_m < self.limits.min_mm[0] + CORNER_EDGE_MM
        )

    # -- what the transitions ask ------------------------------------------------------

    @property
    def ready(self) -> bool:
        """A task chosen and its path planned (WAIT/NEXT -> APPROACH)."""
        return bool(self.corners) and self.active is not None

    @property
    def arrived(self) -> bool:
        """At the goal with the task still on (APPROACH -> PROCESS)."""
        return not self.corners and self.gen.finished and self.active is not None

    @property
    def idle(self) -> bool:
        """Nothing chosen, planned or followed (NEXT -> WAIT)."""
        return self.plan_wait is None and not self.corners and self.active is None


def obstacles_for(task: DefectTask, objects: Iterable[Obstacle]) -> tuple[np.ndarray, ...]:
    """The surfaces of the objects on the belt, in the belt frame of ``task``'s object."""
    obs: list[np.ndarray] = []
    for e in objects:
        surface = e.surface
        if surface is None:
            continue
        shift = np.array([task.frame.shift_from(e.frame), 0.0, 0.0])
        obs.append(surface + shift)
    return tuple(obs)
