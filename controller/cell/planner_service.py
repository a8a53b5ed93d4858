"""Approach planning as a service the cyclic task polls and never waits on.

The cell asks for a path at the start of each approach, from where the tool will
be, to the defect goal, in the target object's belt frame B (where every nearby
object stands still). A :class:`PlanRequest` carries the surfaces of the objects
around (shifted into that frame); the answer is a list of corner points in B the
motion layer follows as a chain of Ruckig targets.

* :class:`InlinePlanService` answers on the next poll (lockstep: deterministic;
  the planning time is measured and reported, not simulated).
* :class:`ProcessPlanService` runs the planner in a worker process (the daemon): the
  cyclic task only puts requests into a queue and polls results, and no planner
  code can hold the interpreter lock the cyclic thread needs.

Methods: ``three_move`` (up to the clearance plane, across, down: no workspace
needed), and the voxel planners of :mod:`controller.planning` (``complete``, the
default, and the paper's ``greedy``).
"""

from __future__ import annotations

import contextlib
import math
import queue
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from controller.planning import Workspace

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class PlanRequest:
    ticket: int
    start_b: Vec3
    goal_b: Vec3
    method: str
    clearance_z_mm: float
    obstacles: tuple[np.ndarray, ...] = field(default=(), compare=False)
    cell_mm: float = 4.0
    inflate_mm: float = 5.0
    final_b: Vec3 | None = None
    """The goal itself when ``goal_b`` is a point before it on the approach line: the
    last leg runs straight along the treatment direction (the tool's own line)."""


@dataclass(frozen=True)
class PlanResult:
    ticket: int
    corners: tuple[Vec3, ...]
    ok: bool
    reason: str = ""
    plan_ms: float = 0.0
    method: str = ""


def three_move(req: PlanRequest) -> PlanResult:
    """Up to the clearance plane, across above the goal, straight down to it."""
    sx, sy, sz = req.start_b
    gx, gy, gz = req.goal_b
    z = max(req.clearance_z_mm, sz, gz)
    corners: list[Vec3] = []
    if z - sz > 0.5:
        corners.append((sx, sy, z))
    if math.hypot(gx - sx, gy - sy) > 0.5:
        corners.append((gx, gy, z))
    corners.append((gx, gy, gz))
    return PlanResult(req.ticket, tuple(corners), True, method="three_move")


PLAN_MARGIN_XY_MM = 150.0
PLAN_MARGIN_Z_MM = 30.0


def plan_workspace(req: PlanRequest) -> Workspace:
    """The voxels the planner searches for ``req``.

    The workspace covers the box spanned by start and goal plus a margin, in the
    target object's belt frame: the belt surface and every obstacle surface near it
    (sample points, filled as columns down to the belt) inflated by the tool radius
    plus the safety margin.
    """
    from controller.planning import Workspace

    start = np.asarray(req.start_b, dtype=np.float64)
    goal = np.asarray(req.goal_b, dtype=np.float64)
    lo = np.minimum(start, goal) - np.array([PLAN_MARGIN_XY_MM, PLAN_MARGIN_XY_MM, 0.0])
    hi = np.maximum(start, goal) + np.array(
        [PLAN_MARGIN_XY_MM, PLAN_MARGIN_XY_MM, PLAN_MARGIN_Z_MM]
    )
    lo[2] = -req.cell_mm
    ws = Workspace.from_bounds(lo, hi, req.cell_mm, req.inflate_mm)
    ws.mark_belt(0.0)
    near_lo, near_hi = lo - req.inflate_mm, hi + req.inflate_mm
    for i, pts in enumerate(req.obstacles):
        if _any_point_in_box(pts, near_lo, near_hi):
            ws.mark_point_cloud(pts, fill="columns", name=f"object{i}")
    return ws


def voxel_plan(req: PlanRequest) -> PlanResult:
    """The voxel planners of :mod:`controller.planning` in :func:`plan_workspace`."""
    from controller.planning import NoPathError, plan_in_mm

    ws = plan_workspace(req)
    try:
        res = plan_in_mm(ws, req.start_b, req.goal_b, method=req.method)
    except NoPathError as exc:
        return PlanResult(req.ticket, (), False, reason=exc.reason, method=req.method)
    corners = tuple((float(c[0]), float(c[1]), float(c[2])) for c in res.corners_mm[1:])
    return PlanResult(req.ticket, corners, True, method=req.method)


def _any_point_in_box(pts: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Whether any point (row of ``pts``, (N, 3)) lies in the box ``[lo, hi]``."""
    inside = pts >= lo
    inside &= pts <= hi
    if inside.ndim != 2 or inside.shape[1] != 3:
        return bool(np.any(np.all(inside, axis=1)))
    rows = inside[:, 0] & inside[:, 1]
    rows &= inside[:, 2]
    return bool(rows.any())


def run_plan(req: PlanRequest) -> PlanResult:
    t0 = time.perf_counter()
    try:
        res = three_move(req) if req.method == "three_move" else voxel_plan(req)
        if res.ok and req.final_b is not None:
            res = PlanResult(res.ticket, (*res.corners, req.final_b), True, method=res.method)
    except Exception as exc:  # a planner bug must not reach the cyclic task
        res = PlanResult(req.ticket, (), False, reason=f"planner error: {exc!r}", method=req.method)
    ms = (time.perf_counter() - t0) * 1000.0
    return PlanResult(res.ticket, res.corners, res.ok, res.reason, ms, res.method)


def warm_up(planner: Callable[[PlanRequest], PlanResult] = run_plan) -> float:
    """Plan once on a tiny scene so imports and caches are ready (returns ms)."""
    obstacle = np.array([[0.0, 0.0, 20.0], [10.0, 0.0, 20.0], [0.0, 10.0, 20.0]])
    req = PlanRequest(0, (-40.0, 0.0, 60.0), (5.0, 5.0, 40.0), "complete", 60.0, (obstacle,))
    return planner(req).plan_ms


class InlinePlanService:
    """Plans when asked; the result is there on the next poll (deterministic)."""

    def __init__(self, planner: Callable[[PlanRequest], PlanResult] = run_plan) -> None:
        self._planner = planner
        self._done: list[PlanResult] = []
        warm_up(planner)

    def submit(self, req: PlanRequest) -> bool:
        self._done.append(self._planner(req))
        return True

    def poll(self) -> list[PlanResult]:
        out, self._done = self._done, []
        return out

    def close(self) -> None:
        return None


def _plan_worker(requests: Any, results: Any) -> None:
    _die_with_parent()
    warm_up()
    results.put(None)  # ready
    while True:
        req = requests.get()
        if req is None:
            return
        results.put(run_plan(req))


def _die_with_parent() -> None:
    """Linux: the worker gets SIGKILL when the daemon dies (even by kill -9)."""
    import ctypes
    import signal

    pr_set_pdeathsig = 1
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)


class ProcessPlanService:
    """Plans in a separate process; submit and poll never block the caller."""

    def __init__(self, depth: int = 8, start_timeout_s: float = 30.0) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._in: Any = ctx.Queue(maxsize=depth)
        self._out: Any = ctx.Queue()
        self._proc = ctx.Process(
            target=_plan_worker, args=(self._in, self._out), name="planner", daemon=True
        )
        self._proc.start()
        first = self._out.get(timeout=start_timeout_s)  # the worker is warm
        if first is not None:
            self._pending_first: list[PlanResult] = [first]
        else:
            self._pending_first = []

    def submit(self, req: PlanRequest) -> bool:
        if not self._proc.is_alive():
            return False
        try:
            self._in.put_nowait(req)
        except queue.Full:
            return False
        return True

    def poll(self) -> list[PlanResult]:
        out, self._pending_first = self._pending_first, []
        while True:
            try:
                out.append(self._out.get_nowait())
            except queue.Empty:
                return out

    @property
    def alive(self) -> bool:
        return bool(self._proc.is_alive())

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._in.put_nowait(None)
        self._proc.join(timeout=1.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=1.0)
