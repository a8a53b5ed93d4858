"""``controller bench plan``: the complete planner against the paper's greedy planner.

Seeded scenes in the belt frame B of the object being treated, at the planning
instant (objects stand still in B). The grid covers the working window: 600 mm along
X (x = 0 is the window start), 300 mm across (the belt width), 150 mm above the belt,
at ``--cell-mm`` (default 4 mm: ~150 x 75 x 38 cells). Defaults mirror
config/cell.yaml and config/recipes/potato.yaml: tool radius 3 mm + safety margin
2 mm (inflation 5 mm), goal offset l_offset = 10 mm, tool parked at x = 10 mm,
y = 0, z = 120 mm.

Scene kinds:

* ``tubers``: 4-7 tubers lying on the belt, deformed ellipsoids (star-shaped, 45-90 mm
  long, 35-60 mm wide and high, random yaw), never overlapping. Each scene gives
  ``--goals`` approaches: from the parked tool to a first goal, then from each goal to
  the next (defect to defect). Goals sit l_offset along the outward normal from a
  surface point; half of them low on the far (downstream) flank of a tuber.
* ``traps``: a cup (a box with a roof, open towards the parked tool) or a U (open
  towards the tool and at the top), 60-130 mm high, standing on the belt, the goal
  in its shadow behind the bottom; some with tubers around. A few have the goal
  sealed in a closed box (no path exists).

For every approach: solvability by connected components (scipy.ndimage.label, an
independent check), the complete planner (default method), the greedy planner and
scikit-image's Dijkstra (``mcp``) on the same grid, and the optimal length from a
plain Dijkstra (:mod:`controller.planning.reference`) on a crop certified not to cut
off a shorter path. Reported: success rates on solvable approaches, length ratios
to the optimum, planning times (``plan_path`` only, one call each, single-threaded:
wall clock and the thread's CPU time), corner counts after smoothing, the least
distance of the smoothed paths to the true tuber surfaces, workspace build times,
and the machine. Always prints JSON; exits 1 when a target (100 % success, length
within 1 %, p99 CPU time under 50 ms) is missed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from importlib.metadata import version

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from controller.planning import (
    NoPathError,
    Workspace,
    goal_cell,
    path_length,
    plan_in_mm,
    plan_path,
    sample_polyline,
    smooth_path,
)
from controller.planning.reference import dijkstra_path, reachable
from controller.planning.search import certified_crop

FloatArray = npt.NDArray[np.float64]

WINDOW_LO_MM = (0.0, -150.0, 0.0)
WINDOW_HI_MM = (600.0, 150.0, 150.0)
PARK_MM = (10.0, 0.0, 120.0)
DEFAULT_CELL_MM = 4.0
TOOL_RADIUS_MM = 3.0  # config/cell.yaml
DEFAULT_INFLATION_MM = 5.0  # tool radius 3 + safety margin 2 (config/cell.yaml)
DEFAULT_L_OFFSET_MM = 10.0  # config/recipes/potato.yaml
DEFAULT_SCENES = 50
DEFAULT_GOALS = 4
TARGET_P99_MS = 50.0
TARGET_LENGTH_RATIO = 1.01
REFERENCE_CROP_MARGIN = 4


# --------------------------------------------------------------------------- shapes


@dataclass(frozen=True)
class Tuber:
    """A star-shaped deformed ellipsoid lying on the belt (B frame, mm).

    Local frame: semi-axes ``axes`` along its own x, y, z, turned by ``yaw`` about Z.
    Surface: local point ``axes * u * d(u)`` for unit directions ``u``, where ``d`` is a
    smooth positive deformation; inside when the ellipsoidal radius is at most d(u).
    """

    centre: FloatArray
    axes: FloatArray
    yaw: float
    bumps: FloatArray

    def _deform(self, u: FloatArray) -> FloatArray:
        k = self.bumps
        ux, uy, uz = u[:, 0], u[:, 1], u[:, 2]
        out: FloatArray = (
            1.0
            + k[0] * ux * uy
            + k[1] * uy * uz
            + k[2] * ux * uz
            + k[3] * (ux * ux - uy * uy)
            + k[4] * uz * ux * ux
            + k[5] * uy
        )
        return out

    def _to_local(self, p: FloatArray) -> FloatArray:
        q = p - self.centre
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.stack((c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1], q[:, 2]), axis=1)

    def _to_world(self, q: FloatArray) -> FloatArray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        p = np.stack((c * q[:, 0] - s * q[:, 1], s * q[:, 0] + c * q[:, 1], q[:, 2]), axis=1)
        out: FloatArray = p + self.centre
        return out

    def level(self, p: FloatArray) -> FloatArray:
        """Negative inside, zero on the surface (dimensionless)."""
        q = self._to_local(np.asarray(p, dtype=np.float64).reshape(-1, 3)) / self.axes
        rho = np.linalg.norm(q, axis=1)
        u = q / np.maximum(rho, 1e-12)[:, None]
        out: FloatArray = rho - self._deform(u)
        return out

    def inside(self, p: FloatArray) -> npt.NDArray[np.bool_]:
        out: npt.NDArray[np.bool_] = self.level(p) <= 0.0
        return out

    def surface(self, u: FloatArray) -> FloatArray:
        """Surface points (B, mm) in the unit directions ``u`` (N, 3) of the local frame."""
        return self._to_world(u * self._deform(u)[:, None] * self.axes)

    def normals(self, p: FloatArray, h_mm: float = 0.05) -> FloatArray:
        """Outward unit normals at points ``p`` (numerical gradient of the level)."""
        grads = []
        for k in range(3):
            e = np.zeros(3)
            e[k] = h_mm
            grads.append(self.level(p + e) - self.level(p - e))
        g = np.stack(grads, axis=1)
        out: FloatArray = g / np.linalg.norm(g, axis=1, keepdims=True)
        return out

    def bounds(self, pad_mm: float = 1.0) -> tuple[FloatArray, FloatArray]:
        r = float(self.axes.max() * (1.0 + np.abs(self.bumps).sum())) + pad_mm
        return self.centre - r, self.centre + r

    @property
    def footprint_radius_mm(self) -> float:
        return float(self.axes[:2].max() * (1.0 + np.abs(self.bumps).sum()))


def unit_vectors(rng: np.random.Generator, n: int) -> FloatArray:
    u = rng.normal(size=(n, 3))
    out: FloatArray = u / np.linalg.norm(u, axis=1, keepdims=True)
    return out


def random_tuber(rng: np.random.Generator, x_mm: float, y_mm: float) -> Tuber:
    """A potato-like shape: length 45-90 mm, width and height 35-60 mm, on the belt."""
    length = rng.uniform(45.0, 90.0)
    width = rng.uniform(35.0, min(60.0, length))
    height = rng.uniform(35.0, min(60.0, width + 10.0))
    axes = np.array([length, width, height]) / 2.0
    bumps = rng.normal(0.0, 0.05, 6).clip(-0.12, 0.12)
    t = Tuber(np.array([x_mm, y_mm, 0.0]), axes, float(rng.uniform(0, 2 * math.pi)), bumps)
    lowest = float(t.surface(unit_vectors(rng, 4000))[:, 2].min())
    return Tuber(np.array([x_mm, y_mm, -lowest - 0.5]), axes, t.yaw, bumps)


def place_tubers(rng: np.random.Generator, n: int, x_range: tuple[float, float]) -> list[Tuber]:
    """Up to ``n`` tubers at random places in the window, footprints never overlapping."""
    out: list[Tuber] = []
    for _ in range(50 * n):
        if len(out) == n:
            break
        t = random_tuber(rng, rng.uniform(*x_range), rng.uniform(-110.0, 110.0))
        r = t.footprint_radius_mm
        if abs(t.centre[1]) + r > 148.0:
            continue
        if all(
            np.linalg.norm(t.centre[:2] - o.centre[:2]) > r + o.footprint_radius_mm + 5.0
            for o in out
        ):
            out.append(t)
    return out


# --------------------------------------------------------------------------- scenes


@dataclass
class Approach:
    start_mm: FloatArray
    goal_mm: FloatArray
    kind: str


@dataclass
class Scene:
    kind: str
    workspace: Workspace
    tubers: list[Tuber]
    approaches: list[Approach] = field(default_factory=list)
    build_ms: float = 0.0
    surface_trees: list[cKDTree] = field(default_factory=list)


def new_workspace(cell_mm: float, inflation_mm: float) -> Workspace:
    ws = Workspace.from_bounds(WINDOW_LO_MM, WINDOW_HI_MM, cell_mm, inflation_mm)
    ws.mark_belt()
    return ws


def mark_tubers(ws: Workspace, tubers: list[Tuber]) -> None:
    for i, t in enumerate(tubers):
        lo, hi = t.bounds()
        ws.mark_implicit(t.inside, lo, hi, name=f"object {i}")


def surface_goal(
    rng: np.random.Generator, t: Tuber, l_offset_mm: float, far_flank: bool, min_z_mm: float
) -> FloatArray:
    """A goal l_offset along the outward normal from a random surface point of ``t``,
    at least ``min_z_mm`` above the belt (lower goals are inside the belt's clearance)."""
    for _ in range(20):
        u = unit_vectors(rng, 2000)
        p = t.surface(u)
        n = t.normals(p)
        height = float(p[:, 2].max())
        goal_z = p[:, 2] + l_offset_mm * n[:, 2]
        if far_flank:  # low on the downstream side, away from the parked tool
            ok = (n[:, 0] > 0.5) & (p[:, 2] > 0.15 * height) & (p[:, 2] < 0.45 * height)
        else:  # anywhere the cameras see (not the underside)
            ok = n[:, 2] > -0.2
        ok &= goal_z >= min_z_mm
        idx = np.nonzero(ok)[0]
        if idx.size:
            k = int(rng.choice(idx))
            out: FloatArray = p[k] + l_offset_mm * n[k]
            return out
    out = t.centre + np.array([0.0, 0.0, t.axes[2] + l_offset_mm])
    return out


def tuber_scene(
    rng: np.random.Generator, cell_mm: float, inflation_mm: float, l_offset_mm: float, goals: int
) -> Scene:
    t0 = time.perf_counter()
    ws = new_workspace(cell_mm, inflation_mm)
    tubers = place_tubers(rng, int(rng.integers(4, 8)), (70.0, 550.0))
    mark_tubers(ws, tubers)
    build = (time.perf_counter() - t0) * 1e3
    scene = Scene("tubers", ws, tubers, build_ms=build)
    start = np.array(PARK_MM)
    for k in range(goals):
        far = k % 2 == 0
        t = tubers[int(rng.integers(len(tubers)))]
        goal = surface_goal(rng, t, l_offset_mm, far, inflation_mm + cell_mm)
        scene.approaches.append(Approach(start, goal, "far flank" if far else "surface"))
        start = goal
    return scene


def trap_scene(
    rng: np.random.Generator, cell_mm: float, inflation_mm: float, l_offset_mm: float
) -> Scene:
    t0 = time.perf_counter()
    ws = new_workspace(cell_mm, inflation_mm)
    wall = 8.0
    x0 = rng.uniform(120.0, 380.0)
    depth, width = rng.uniform(60.0, 120.0), rng.uniform(60.0, 140.0)
    height = rng.uniform(60.0, 130.0)
    yc = rng.uniform(-60.0, 60.0)
    y0, y1 = yc - width / 2, yc + width / 2
    x1 = x0 + depth
    style = str(rng.choice(["cup", "u", "sealed"], p=[0.45, 0.4, 0.15]))
    if style == "cup":  # bottom (downstream), sides, floor and roof; open upstream
        ws.mark_box((x1, y0, 0), (x1 + wall, y1, height), name="cup")
        ws.mark_box((x0, y0 - wall, 0), (x1 + wall, y0, height), name="cup")
        ws.mark_box((x0, y1, 0), (x1 + wall, y1 + wall, height), name="cup")
        ws.mark_box((x0, y0, height - wall), (x1, y1, height), name="cup")
        z_goal = rng.uniform(15.0, height - wall - 10.0)
        goal = np.array(
            [x1 + wall + rng.uniform(12.0, 30.0), rng.uniform(y0 + 10, y1 - 10), z_goal]
        )
    elif style == "u":  # a U open towards the tool and at the top: over or round it
        ws.mark_box((x1, y0, 0), (x1 + wall, y1, height), name="U channel")
        ws.mark_box((x0, y0 - wall, 0), (x1 + wall, y0, height), name="U channel")
        ws.mark_box((x0, y1, 0), (x1 + wall, y1 + wall, height), name="U channel")
        goal = np.array(
            [
                x1 + wall + rng.uniform(12.0, 30.0),
                rng.uniform(y0 + 10, y1 - 10),
                rng.uniform(15.0, height - 15.0),
            ]
        )
    else:  # the goal in a closed box: no path
        gx, gy, gz = x0 + depth / 2, yc, height / 2
        ws.mark_box((x0, y0, 0), (x1, y1, wall), name="closed box")
        ws.mark_box((x0, y0, height - wall), (x1, y1, height), name="closed box")
        ws.mark_box((x0, y0, 0), (x0 + wall, y1, height), name="closed box")
        ws.mark_box((x1 - wall, y0, 0), (x1, y1, height), name="closed box")
        ws.mark_box((x0, y0, 0), (x1, y0 + wall, height), name="closed box")
        ws.mark_box((x0, y1 - wall, 0), (x1, y1, height), name="closed box")
        goal = np.array([gx, gy, gz])
    tubers = place_tubers(rng, int(rng.integers(0, 4)), (x1 + 80.0, 560.0))
    mark_tubers(ws, tubers)
    build = (time.perf_counter() - t0) * 1e3
    scene = Scene("traps", ws, tubers, build_ms=build)
    scene.approaches.append(Approach(np.array(PARK_MM), goal, style))
    return scene


# --------------------------------------------------------------------------- measuring


def _surface_samples(t: Tuber, n: int = 40000) -> FloatArray:
    """Dense points of a tuber's true surface (fixed seed: the same for every call)."""
    return t.surface(unit_vectors(np.random.default_rng(0), n))


def _clearance(scene: Scene, corners_mm: FloatArray) -> tuple[float, bool]:
    """Least distance (mm) from a corner path to the true tuber surfaces, and whether
    any sample of it lies inside a tuber."""
    pts = sample_polyline(corners_mm, 0.5)
    best, inside = math.inf, False
    if not scene.surface_trees:
        scene.surface_trees = [cKDTree(_surface_samples(t)) for t in scene.tubers]
    for t, tree in zip(scene.tubers, scene.surface_trees, strict=True):
        d, _ = tree.query(pts)
        best = min(best, float(d.min()))
        inside = inside or bool(t.inside(pts).any())
    return (-best if inside else best), inside


def _timed(
    fn: Callable[[], list[tuple[int, int, int]]],
) -> tuple[list[tuple[int, int, int]] | None, float, float, str]:
    """Run a planner: (path or None, wall ms, CPU ms of this thread, failure reason)."""
    t0, c0 = time.perf_counter(), time.thread_time()
    try:
        path = fn()
        reason = ""
    except NoPathError as exc:
        path, reason = None, exc.reason
    return path, (time.perf_counter() - t0) * 1e3, (time.thread_time() - c0) * 1e3, reason


def _blocked_kind(reason: str) -> str:
    """The kind of a goal-check failure, without the numbers ("inside object", ...)."""
    if "outside the workspace" in reason:
        return "outside the workspace grid"
    why = reason.split(", ", 1)[-1] if "falls in cell" in reason else reason
    why = why.split("), ", 1)[-1]
    return "".join(c for c in why if not c.isdigit()).replace("  ", " ").strip()


def _reason_kind(reason: str) -> str:
    """A planner's failure reason without cells and numbers ("greedy: stuck", ...)."""
    head = reason.split(" at cell")[0].split(" from start")[0]
    words = [w for w in head.split() if not any(c.isdigit() for c in w)]
    return " ".join(words)


def _percentiles(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    a = np.asarray(values)
    return {
        "p50": round(float(np.percentile(a, 50)), 3),
        "p99": round(float(np.percentile(a, 99)), 3),
        "max": round(float(a.max()), 3),
        "n": len(values),
    }


def _ratios(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "max": None}
    a = np.asarray(values)
    return {
        "mean": round(float(a.mean()), 6),
        "max": round(float(a.max()), 6),
        "p50": round(float(np.percentile(a, 50)), 6),
    }


def _machine() -> dict[str, object]:
    model = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": model or platform.processor(),
        "cpus": os.cpu_count(),
        "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "loadavg_before": [round(v, 2) for v in os.getloadavg()],
        "python": platform.python_version(),
        "numpy": version("numpy"),
        "scipy": version("scipy"),
        "scikit_image": version("scikit-image"),
        "platform": platform.platform(),
    }


@dataclass
class Tally:
    times_ms: list[float] = field(default_factory=list)
    cpu_ms: list[float] = field(default_factory=list)
    ratios: list[float] = field(default_factory=list)
    solved: int = 0
    failed_solvable: int = 0
    wrong_on_unsolvable: int = 0
    invalid: int = 0
    reasons: dict[str, int] = field(default_factory=dict)

    def summary(self, solvable: int) -> dict[str, object]:
        return {
            "success_rate_on_solvable": round(self.solved / solvable, 4) if solvable else None,
            "solved": self.solved,
            "failed_on_solvable": self.failed_solvable,
            "path_on_unsolvable": self.wrong_on_unsolvable,
            "invalid_paths": self.invalid,
            "length_ratio_to_optimal": _ratios(self.ratios),
            "time_ms": _percentiles(self.times_ms),
            "cpu_ms": _percentiles(self.cpu_ms),
            "failure_reasons": dict(sorted(self.reasons.items())),
        }


def _valid(
    occ: npt.NDArray[np.bool_],
    path: list[tuple[int, int, int]],
    s: tuple[int, int, int],
    g: tuple[int, int, int],
) -> bool:
    if path[0] != s or path[-1] != g:
        return False
    a = np.asarray(path)
    if np.any(a < 0) or np.any(a >= np.array(occ.shape)) or occ[tuple(a.T)].any():
        return False
    return bool(np.all(np.abs(np.diff(a, axis=0)).max(axis=1) == 1)) if len(a) > 1 else True


def run_bench(
    scenes: int,
    seed: int,
    cell_mm: float,
    inflation_mm: float,
    l_offset_mm: float,
    goals: int,
    reference: bool,
    tool_radius_mm: float = TOOL_RADIUS_MM,
) -> dict[str, object]:
    """Build the scenes, run every planner on every approach, return the JSON-ready result."""
    command = (
        f"controller bench plan --scenes {scenes} --seed {seed} --cell-mm {cell_mm:g} "
        f"--inflation-mm {inflation_mm:g} --l-offset-mm {l_offset_mm:g} --goals {goals}"
        + ("" if reference else " --no-reference")
        + " --json"
    )
    rng = np.random.default_rng(seed)
    machine = _machine()
    started = time.perf_counter()
    all_scenes: list[Scene] = []
    for _ in range(scenes):
        all_scenes.append(tuber_scene(rng, cell_mm, inflation_mm, l_offset_mm, goals))
    for _ in range(max(1, scenes)):
        all_scenes.append(trap_scene(rng, cell_mm, inflation_mm, l_offset_mm))

    methods = ("complete", "greedy", "mcp")
    tallies = {kind: {m: Tally() for m in methods} for kind in ("tubers", "traps", "all")}
    counts = {
        kind: {"approaches": 0, "solvable": 0, "unsolvable": 0, "goal_blocked": 0}
        for kind in ("tubers", "traps", "all")
    }
    blocked_reasons: dict[str, int] = {}
    corners: list[int] = []
    smooth_ms: list[float] = []
    clearance: list[tuple[float, bool]] = []
    reference_ms: list[float] = []
    by_style: dict[str, dict[str, int]] = {}
    for scene in all_scenes:
        occ = scene.workspace.occupied
        for ap in scene.approaches:
            kinds = (scene.kind, "all")
            for kind in kinds:
                counts[kind]["approaches"] += 1
            try:
                s = goal_cell(scene.workspace, ap.start_mm, what="start")
                g = goal_cell(scene.workspace, ap.goal_mm)
            except NoPathError as exc:
                for kind in kinds:
                    counts[kind]["goal_blocked"] += 1
                key = _blocked_kind(exc.reason)
                blocked_reasons[key] = blocked_reasons.get(key, 0) + 1
                continue
            solvable = reachable(occ, s, g)
            for kind in kinds:
                counts[kind]["solvable" if solvable else "unsolvable"] += 1
            optimum = math.nan
            if solvable and reference:
                t0 = time.perf_counter()
                ref = certified_crop(dijkstra_path, occ, s, g, REFERENCE_CROP_MARGIN)
                reference_ms.append((time.perf_counter() - t0) * 1e3)
                optimum = path_length(ref)
            style = by_style.setdefault(
                ap.kind, {"approaches": 0, "greedy_solved": 0, "complete_solved": 0}
            )
            style["approaches"] += 1
            for method in methods:
                path, ms, cpu, reason = _timed(partial(plan_path, occ, s, g, method))
                for kind in kinds:
                    tally = tallies[kind][method]
                    tally.times_ms.append(ms)
                    tally.cpu_ms.append(cpu)
                    if path is None:
                        if solvable:
                            tally.failed_solvable += 1
                            key = _reason_kind(reason)
                            tally.reasons[key] = tally.reasons.get(key, 0) + 1
                        continue
                    if not _valid(occ, path, s, g):
                        tally.invalid += 1
                        continue
                    if not solvable:
                        tally.wrong_on_unsolvable += 1
                        continue
                    tally.solved += 1
                    if reference and optimum > 0:
                        tally.ratios.append(path_length(path) / optimum)
                if path is not None and method in ("complete", "greedy"):
                    style[f"{method}_solved"] += 1
                if method == "complete" and path is not None:
                    t0 = time.perf_counter()
                    corners.append(len(smooth_path(occ, path)))
                    smooth_ms.append((time.perf_counter() - t0) * 1e3)
                    if scene.tubers:
                        plan = plan_in_mm(scene.workspace, ap.start_mm, ap.goal_mm)
                        clearance.append(_clearance(scene, plan.corners_mm))

    builds = [sc.build_ms for sc in all_scenes]
    out: dict[str, object] = {
        "bench": "plan",
        "command": command,
        "settings": {
            "scenes": scenes,
            "trap_scenes": max(1, scenes),
            "seed": seed,
            "cell_mm": cell_mm,
            "inflation_mm": inflation_mm,
            "l_offset_mm": l_offset_mm,
            "goals_per_scene": goals,
            "window_mm": {"lo": list(WINDOW_LO_MM), "hi": list(WINDOW_HI_MM)},
            "grid_cells": list(all_scenes[0].workspace.shape),
            "park_mm": list(PARK_MM),
            "reference": "plain Dijkstra on a certified crop" if reference else "none",
        },
        "machine": machine,
        "counts": counts,
        "goal_blocked_reasons": blocked_reasons,
        "by_goal_kind": by_style,
    }
    for kind in ("all", "tubers", "traps"):
        n_solvable = counts[kind]["solvable"]
        out[kind] = {m: tallies[kind][m].summary(n_solvable) for m in methods}
    out["smoothing"] = {
        "corners": _percentiles([float(c) for c in corners]),
        "time_ms": _percentiles(smooth_ms),
    }
    gaps = [c for c, _ in clearance]
    out["clearance_to_tubers_mm"] = {
        "what": "least distance from the smoothed corner path (exact start and goal) to the "
        "true surface of any tuber, sampled every 0.5 mm; goals are l_offset away",
        "min": round(min(gaps), 3) if gaps else None,
        "p1": round(float(np.percentile(gaps, 1)), 3) if gaps else None,
        "p50": round(float(np.percentile(gaps, 50)), 3) if gaps else None,
        "below_tool_radius": sum(1 for c in gaps if c < tool_radius_mm),
        "inside_a_tuber": sum(1 for _, inside in clearance if inside),
        "n": len(gaps),
        "tool_radius_mm": tool_radius_mm,
    }
    out["workspace_build_ms"] = _percentiles(builds)
    out["reference_ms"] = _percentiles(reference_ms)
    complete = tallies["all"]["complete"]
    p99 = float(np.percentile(complete.times_ms, 99)) if complete.times_ms else math.inf
    p99_cpu = float(np.percentile(complete.cpu_ms, 99)) if complete.cpu_ms else math.inf
    worst = max(complete.ratios) if complete.ratios else None
    solvable_all = counts["all"]["solvable"]
    out["targets"] = {
        "complete_success_on_solvable": {
            "limit": 1.0,
            "value": complete.solved / solvable_all if solvable_all else None,
            "met": complete.solved == solvable_all
            and complete.invalid == 0
            and complete.wrong_on_unsolvable == 0,
        },
        "complete_length_ratio_max": {
            "limit": TARGET_LENGTH_RATIO,
            "value": worst,
            "met": worst is not None and worst <= TARGET_LENGTH_RATIO,
        },
        "complete_p99_cpu_ms": {
            "limit": TARGET_P99_MS,
            "value": round(p99_cpu, 3),
            "met": p99_cpu < TARGET_P99_MS,
        },
    }
    out["wall_clock_note"] = (
        f"wall-clock p99 {p99:.1f} ms at load average {machine['loadavg_before']} on "
        f"{machine['cpus']} CPUs; the target is judged on the planner thread's CPU time "
        "(one core's worth of work), which a shared machine does not inflate as much"
    )
    out["elapsed_s"] = round(time.perf_counter() - started, 1)
    machine["loadavg_after"] = [round(v, 2) for v in os.getloadavg()]
    return out


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``controller bench plan``."""
    parser.add_argument(
        "--scenes",
        type=int,
        default=DEFAULT_SCENES,
        help="tuber scenes (as many trap scenes are added)",
    )
    parser.add_argument("--seed", type=int, default=1, help="random seed")
    parser.add_argument("--cell-mm", type=float, default=DEFAULT_CELL_MM, help="voxel size, mm")
    parser.add_argument(
        "--inflation-mm",
        type=float,
        default=DEFAULT_INFLATION_MM,
        help="tool radius + safety margin, mm",
    )
    parser.add_argument(
        "--l-offset-mm",
        type=float,
        default=DEFAULT_L_OFFSET_MM,
        help="goal offset from the surface, mm",
    )
    parser.add_argument(
        "--goals",
        type=int,
        default=DEFAULT_GOALS,
        help="approaches per tuber scene (park -> goal -> goal ...)",
    )
    parser.add_argument(
        "--no-reference",
        action="store_true",
        help="skip the slow reference Dijkstra (no length ratios)",
    )
    parser.add_argument("--cpu", type=int, default=None, help="pin the run to this CPU")
    parser.add_argument("--json", action="store_true", help="print JSON (always on)")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print JSON; 0 when the targets are met, 1 if not, 2 on bad input."""
    if args.scenes < 1 or args.goals < 1 or args.cell_mm <= 0 or args.inflation_mm < 0:
        print(
            "--scenes and --goals must be >= 1, --cell-mm > 0, --inflation-mm >= 0", file=sys.stderr
        )
        return 2
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    result = run_bench(
        args.scenes,
        args.seed,
        args.cell_mm,
        args.inflation_mm,
        args.l_offset_mm,
        args.goals,
        not args.no_reference,
    )
    print(json.dumps(result, indent=2))
    targets = result["targets"]
    assert isinstance(targets, dict)
    judged = [
        t
        for name, t in targets.items()
        if not (args.no_reference and name == "complete_length_ratio_max")
    ]
    return 0 if all(t["met"] for t in judged) else 1
