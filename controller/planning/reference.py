"""Slow, plain reference searches to check the planners against (benchmark and tests).

Written for obviousness, not speed, and sharing no search code with
:mod:`controller.planning.search`: a textbook Dijkstra over a heap, and
reachability from connected components (scipy.ndimage.label, 26-connectivity).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence

import numpy as np
from scipy import ndimage

from controller.planning.search import BoolGrid, Cell, NoPathError

_STEPS: tuple[tuple[int, int, int, float], ...] = tuple(
    (dx, dy, dz, math.sqrt(dx * dx + dy * dy + dz * dz))
    for dx in (-1, 0, 1)
    for dy in (-1, 0, 1)
    for dz in (-1, 0, 1)
    if (dx, dy, dz) != (0, 0, 0)
)


def reachable(occupied: BoolGrid, start: Sequence[int], goal: Sequence[int]) -> bool:
    """Whether free cells ``start`` and ``goal`` are 26-connected through free cells."""
    s, g = tuple(int(v) for v in start), tuple(int(v) for v in goal)
    if occupied[s] or occupied[g]:
        return False
    labels, _ = ndimage.label(~occupied, structure=np.ones((3, 3, 3), dtype=bool))
    return bool(labels[s] == labels[g])


def dijkstra_path(occupied: BoolGrid, start: Sequence[int], goal: Sequence[int]) -> list[Cell]:
    """Shortest 26-connected free path (step costs 1, sqrt2, sqrt3) by plain Dijkstra.

    Raises NoPathError when start or goal is occupied or no path exists.
    """
    nx, ny, nz = occupied.shape
    s = (int(start[0]), int(start[1]), int(start[2]))
    g = (int(goal[0]), int(goal[1]), int(goal[2]))
    if occupied[s] or occupied[g]:
        raise NoPathError(f"reference: start {s} or goal {g} is occupied")
    blocked = occupied.tolist()
    dist: dict[Cell, float] = {s: 0.0}
    prev: dict[Cell, Cell] = {}
    heap: list[tuple[float, Cell]] = [(0.0, s)]
    done: set[Cell] = set()
    while heap:
        d, c = heapq.heappop(heap)
        if c in done:
            continue
        if c == g:
            path = [g]
            while path[-1] != s:
                path.append(prev[path[-1]])
            return path[::-1]
        done.add(c)
        x, y, z = c
        for dx, dy, dz, w in _STEPS:
            a, b, e = x + dx, y + dy, z + dz
            if not (0 <= a < nx and 0 <= b < ny and 0 <= e < nz) or blocked[a][b][e]:
                continue
            n = (a, b, e)
            nd = d + w
            if nd < dist.get(n, math.inf):
                dist[n] = nd
                prev[n] = c
                heapq.heappush(heap, (nd, n))
    raise NoPathError(f"reference: no path from {s} to {g}")
