"""Graph search on a voxel occupancy grid: the complete planner and the paper's greedy one.

Everything here works in cell indices of one grid: ``occupied`` is a boolean array
indexed ``(x, y, z)``, a cell is a tuple of three ints, and moves go to any of the 26
neighbours at Euclidean cost 1, sqrt(2) or sqrt(3) cells. Cells outside the array
count as occupied. Lengths are in cells; multiply by the cell size for millimetres.
Which physical frame the grid lives in is the caller's business (the workspace puts
it in the belt frame B of the object being treated).

Methods behind :func:`plan_path`:

* ``"complete"`` (default): bidirectional A* with the exact 26-connected free-space
  distance (octile) as heuristic, run in batches so that numpy does the per-node
  work. It finds a path whenever one exists and returns a shortest one.
* ``"greedy"``: the seed paper's rule, kept as the baseline. From the current cell it
  steps to the free, unvisited 26-neighbour nearest the goal. It may get stuck;
  it then raises :class:`NoPathError` with the reason, after at most a step budget.
* ``"mcp"``: Dijkstra from scikit-image (``MCP_Geometric``, compiled), on a grid
  cropped around start and goal with a certificate that the crop did not cut off a
  shorter path. Exact as well; kept as an independent cross-check and for
  comparison in ``controller bench plan``.
"""

from __future__ import annotations

import itertools
import math
import threading
from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt

Cell = tuple[int, int, int]
BoolGrid = npt.NDArray[np.bool_]

SQRT2 = math.sqrt(2.0)
SQRT3 = math.sqrt(3.0)

METHODS: tuple[str, ...] = ("complete", "greedy", "mcp")

# Improvements smaller than this (in cells) are not improvements: path lengths are
# sums of 1, sqrt2, sqrt3 and the same steps in another order round differently.
# A path can lose at most this much per step, so at most 1e-10 relative.
_EPS = 1e-10

# Batches of the A* (cells): each round expands the open nodes whose f is within
# _BATCH_F of the smallest f and, among those, whose h is within _BATCH_H of the
# smallest h, but at least the _BATCH_MIN best ones. A numpy round costs about as
# much as expanding ~100 nodes in it, so small batches waste rounds and large ones
# expand nodes a sequential A* would never touch. Any value keeps the result exact;
# these were chosen by measurement (docs/benchmarks.md, Planning).
_BATCH_F = 0.5
_BATCH_H = 2.0
_BATCH_MIN = 128

# Cells (beyond the start-goal box) within which the free-box shortcut is looked for.
_DIRECT_MARGIN = 8

# Work arrays of the A* are kept per thread for grids up to this many (padded) cells
# and reused by the next search: a fresh array of a few megabytes costs more to map
# in than the search spends writing it. Larger grids get arrays of their own.
_SCRATCH_MAX_CELLS = 2_000_000


class NoPathError(Exception):
    """No path: the start or goal is unusable, or no free 26-connected path joins them.

    ``reason`` is the human-readable cause (it names the cell and what is wrong).
    """

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def octile_distance(a: Sequence[int], b: Sequence[int]) -> float:
    """Length in cells of a shortest 26-connected path from ``a`` to ``b`` on an empty grid."""
    d = sorted(abs(int(p) - int(q)) for p, q in zip(a, b, strict=True))
    lo, mid, hi = d
    return (SQRT3 - SQRT2) * lo + (SQRT2 - 1.0) * mid + hi


def path_length(cells: Sequence[Sequence[int]]) -> float:
    """Length in cells of a cell path (sum of its step lengths, each 1, sqrt2 or sqrt3).

    Counts the steps of each kind and sums once, so equal paths give equal floats.
    Raises ValueError if two consecutive cells are not 26-neighbours.
    """
    counts = [0, 0, 0, 0]
    for p, q in itertools.pairwise(cells):
        d = [abs(int(a) - int(b)) for a, b in zip(p, q, strict=True)]
        if max(d) > 1:
            raise ValueError(f"cells {tuple(p)} and {tuple(q)} are not 26-neighbours")
        counts[sum(d)] += 1
    return counts[1] + SQRT2 * counts[2] + SQRT3 * counts[3]


def plan_path(
    occupied: BoolGrid,
    start: Sequence[int],
    goal: Sequence[int],
    method: str = "complete",
    **options: object,
) -> list[Cell]:
    """Plan a free 26-connected cell path from ``start`` to ``goal``.

    ``occupied`` is a 3-D boolean array indexed ``(x, y, z)`` (True = blocked);
    ``start`` and ``goal`` are cell indices. Returns the cells from start to goal
    inclusive, each a 26-neighbour of the previous one, all free.

    ``method``: ``"complete"`` (shortest path, default), ``"greedy"`` (the paper's
    baseline) or ``"mcp"`` (scikit-image Dijkstra on a certified crop). Options:

    * greedy: ``max_steps: int`` (default ``8 * chebyshev(start, goal) + 64``).
    * mcp: ``crop_margin: int`` (cells added around the start-goal box, default 8;
      the crop grows until it provably holds a shortest path).
    * complete: ``crop_margin: int | None`` (default None: search the whole grid;
      an int searches a certified crop as for mcp).

    Raises :class:`NoPathError` when start or goal lies outside the grid or in an
    occupied cell (the message says which, and the index), or when no path exists
    (or, for greedy, when the rule gets stuck or runs out of steps). Raises
    ValueError for an unknown method, a malformed grid or a cell that is not three
    integers, TypeError for an unknown option.
    """
    grid = _as_grid(occupied)
    s = _checked_cell(grid, start, "start")
    g = _checked_cell(grid, goal, "goal")
    if method == "complete":
        margin = _int_option(options, "crop_margin", None)
        _no_more(options, method)
        if margin is None:
            return _astar(grid, s, g)
        return certified_crop(_astar, grid, s, g, margin)
    if method == "greedy":
        max_steps = _int_option(options, "max_steps", None)
        _no_more(options, method)
        return _greedy(grid, s, g, max_steps)
    if method == "mcp":
        margin = _int_option(options, "crop_margin", 8)
        _no_more(options, method)
        assert margin is not None
        return certified_crop(_mcp, grid, s, g, margin)
    raise ValueError(f"unknown planning method {method!r}: expected one of {', '.join(METHODS)}")


# --------------------------------------------------------------------------- checks


def _as_grid(occupied: BoolGrid) -> BoolGrid:
    grid = np.asarray(occupied)
    if grid.ndim != 3:
        raise ValueError(f"occupied must be a 3-D array indexed (x, y, z), got shape {grid.shape}")
    if grid.dtype != np.bool_:
        raise ValueError(f"occupied must be a boolean array, got dtype {grid.dtype}")
    return grid


def _checked_cell(grid: BoolGrid, cell: Sequence[int], name: str) -> Cell:
    if len(cell) != 3 or any(int(v) != v for v in cell):
        raise ValueError(f"{name} {tuple(cell)} is not a 3-D integer cell index")
    c = (int(cell[0]), int(cell[1]), int(cell[2]))
    if not all(0 <= v < n for v, n in zip(c, grid.shape, strict=True)):
        raise NoPathError(f"{name} cell {c} is outside the grid of shape {grid.shape}")
    if grid[c]:
        raise NoPathError(f"{name} cell {c} is occupied")
    return c


def _int_option(options: dict[str, object], key: str, default: int | None) -> int | None:
    if key not in options:
        return default
    value = options.pop(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ValueError(f"option {key} = {value!r}: must be a non-negative integer")
    return int(value)


def _no_more(options: dict[str, object], method: str) -> None:
    if options:
        raise TypeError(f"method {method!r} takes no option(s) {', '.join(sorted(options))}")


# --------------------------------------------------------------------------- padded grid


_DELTAS: npt.NDArray[np.int64] = np.array(
    [
        (dx, dy, dz)
        for dx in (-1, 0, 1)
        for dy in (-1, 0, 1)
        for dz in (-1, 0, 1)
        if (dx, dy, dz) != (0, 0, 0)
    ],
    dtype=np.int64,
)
"""The 26 neighbour steps, in (dx, dy, dz) lexicographic order."""
_WEIGHTS: npt.NDArray[np.float64] = np.sqrt(np.abs(_DELTAS).sum(axis=1)).astype(np.float64)
"""Their lengths (cells): 1, sqrt2 or sqrt3."""


class _Padded:
    """The grid with a one-cell occupied border, flattened: neighbours never leave it."""

    def __init__(self, grid: BoolGrid) -> None:
        nx, ny, nz = grid.shape
        padded = np.ones((nx + 2, ny + 2, nz + 2), dtype=np.bool_)
        padded[1:-1, 1:-1, 1:-1] = grid
        self.shape = padded.shape
        self.blocked: npt.NDArray[np.bool_] = padded.ravel()
        self.size = self.blocked.size
        self.sy = nz + 2
        self.sx = (ny + 2) * (nz + 2)
        self.deltas = _DELTAS
        self.offsets: npt.NDArray[np.int64] = _DELTAS @ np.array([self.sx, self.sy, 1])
        self.weights = _WEIGHTS

    @property
    def free(self) -> npt.NDArray[np.bool_]:
        """Flat mask of the free cells (a new array; the A* reads :attr:`blocked`)."""
        out: npt.NDArray[np.bool_] = ~self.blocked
        return out

    def index(self, cell: Cell) -> int:
        return (cell[0] + 1) * self.sx + (cell[1] + 1) * self.sy + (cell[2] + 1)

    def cell(self, index: int) -> Cell:
        x, rem = divmod(index, self.sx)
        y, z = divmod(rem, self.sy)
        return (x - 1, y - 1, z - 1)

    def coords(
        self, idx: npt.NDArray[np.int64]
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """Padded coordinates of flat indices."""
        x, rem = np.divmod(idx, self.sx)
        y, z = np.divmod(rem, self.sy)
        return x, y, z


class _Scratch(threading.local):
    """Per-thread work arrays, by name, reused from one search to the next.

    A taken array holds whatever the previous search left in it: callers overwrite
    all of it, or read only what they wrote.
    """

    def __init__(self) -> None:
        self.floats: dict[str, npt.NDArray[np.float64]] = {}
        self.ints: dict[str, npt.NDArray[np.int64]] = {}

    def float64(self, name: str, size: int) -> npt.NDArray[np.float64]:
        if size > _SCRATCH_MAX_CELLS:
            return np.empty(size, dtype=np.float64)
        a = self.floats.get(name)
        if a is None or a.size < size:
            a = self.floats[name] = np.empty(size, dtype=np.float64)
        return a[:size]

    def int64(self, name: str, size: int) -> npt.NDArray[np.int64]:
        if size > _SCRATCH_MAX_CELLS:
            return np.empty(size, dtype=np.int64)
        a = self.ints.get(name)
        if a is None or a.size < size:
            a = self.ints[name] = np.empty(size, dtype=np.int64)
        return a[:size]

    def marks(self, name: str, size: int) -> npt.NDArray[np.int64]:
        """An int64 array that holds zeros or marks of earlier searches only (see
        :data:`_SEARCH_IDS`): zeros when new, never written by anything else."""
        if size > _SCRATCH_MAX_CELLS:
            return np.zeros(size, dtype=np.int64)
        a = self.ints.get("marks:" + name)
        if a is None or a.size < size:
            a = self.ints["marks:" + name] = np.zeros(size, dtype=np.int64)
        return a[:size]


_SCRATCH = _Scratch()
_SEARCH_IDS = itertools.count(1)
"""Ids of front searches, increasing for the process: a cell's cost belongs to this
search where its mark equals the search's id (no mark is ever reused)."""


def _octile_to(pad: _Padded, idx: npt.NDArray[np.int64], goal: Cell) -> npt.NDArray[np.float64]:
    """Octile distance (cells) from each flat index to ``goal`` (an unpadded cell)."""
    x, y, z = pad.coords(idx)
    return _octile_xyz(x - (goal[0] + 1), y - (goal[1] + 1), z - (goal[2] + 1))


def _octile_xyz(
    dx: npt.NDArray[np.int64], dy: npt.NDArray[np.int64], dz: npt.NDArray[np.int64]
) -> npt.NDArray[np.float64]:
    dx, dy, dz = np.abs(dx), np.abs(dy), np.abs(dz)
    hi = np.maximum(np.maximum(dx, dy), dz)
    lo = np.minimum(np.minimum(dx, dy), dz)
    mid = dx + dy + dz - hi - lo
    out: npt.NDArray[np.float64] = (SQRT3 - SQRT2) * lo + (SQRT2 - 1.0) * mid + hi
    return out


def _straight(a: Cell, b: Cell) -> list[Cell]:
    """A shortest 26-connected path from ``a`` to ``b`` inside their bounding box."""
    out = [a]
    x, y, z = a
    while (x, y, z) != b:
        x += (b[0] > x) - (b[0] < x)
        y += (b[1] > y) - (b[1] < y)
        z += (b[2] > z) - (b[2] < z)
        out.append((x, y, z))
    return out


# --------------------------------------------------------------------------- complete


class _BoxCounts:
    """Blocked cells in boxes of the padded grid, within the index box ``[lo, hi)``.

    A summed-volume table of the blocked cells there: the count in any box between
    two of its cells is eight look-ups (inclusion-exclusion), so whether a cell's whole
    box to a target is free costs the same for any box size. Cells outside ``[lo, hi)``
    count as not free, which only costs the shortcut (see :meth:`free_to`). Both fronts
    of a search share one table (the box is spanned by start and goal).
    """

    def __init__(self, pad: _Padded, lo: Sequence[int], hi: Sequence[int]) -> None:
        x0, y0, z0 = lo
        x1, y1, z1 = hi
        self.lo = (x0, y0, z0)
        self.hi = (x1, y1, z1)
        blocked = pad.blocked.reshape(pad.shape)[x0:x1, y0:y1, z0:z1]
        table = np.zeros((x1 - x0 + 1, y1 - y0 + 1, z1 - z0 + 1), dtype=np.int32)
        inner = table[1:, 1:, 1:]
        np.cumsum(blocked, axis=0, dtype=np.int32, out=inner)
        np.cumsum(inner, axis=1, out=inner)
        np.cumsum(inner, axis=2, out=inner)
        self.table = table
        self.sy = table.shape[2]
        self.sx = table.shape[1] * table.shape[2]

    def free_to(
        self,
        x: npt.NDArray[np.int64],
        y: npt.NDArray[np.int64],
        z: npt.NDArray[np.int64],
        target: tuple[int, int, int],
    ) -> npt.NDArray[np.bool_]:
        """For padded cells ``(x, y, z)``: whether each lies in ``[lo, hi)`` and its whole
        box to ``target`` (a padded cell in ``[lo, hi)``; box ends included) is free.

        From such a cell the target is exactly ``octile`` away (a straight staircase
        inside the box is a shortest path), so a search need not go on from there.
        """
        x0, y0, z0 = self.lo
        x1, y1, z1 = self.hi
        tx, ty, tz = target
        inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1) & (z >= z0) & (z < z1)
        # table index of the box's low corner (exclusive prefix) and high corner
        ax = (np.minimum(x, tx) - x0) * self.sx
        bx = (np.maximum(x, tx) - x0 + 1) * self.sx
        ay = (np.minimum(y, ty) - y0) * self.sy
        by = (np.maximum(y, ty) - y0 + 1) * self.sy
        az = np.minimum(z, tz) - z0
        bz = np.maximum(z, tz) - z0 + 1
        # outside the box the indices may leave the table: look up cell 0 there instead
        for a in (ax, bx, ay, by, az, bz):
            a[~inside] = 0
        t = self.table.ravel()
        count = (
            t[bx + by + bz]
            - t[ax + by + bz]
            - t[bx + ay + bz]
            - t[bx + by + az]
            + t[ax + ay + bz]
            + t[ax + by + az]
            + t[bx + ay + az]
            - t[ax + ay + az]
        )
        out: npt.NDArray[np.bool_] = inside & (count == 0)
        return out


def _free_boxes(
    pad: _Padded, target: tuple[int, int, int], lo: Sequence[int], hi: Sequence[int]
) -> npt.NDArray[np.bool_]:
    """Flat mask of the padded grid: cells in the padded-index box ``[lo, hi)`` (which
    holds the target) whose whole box to ``target`` is free (:meth:`_BoxCounts.free_to`
    for every cell; the search asks the table for the cells it reaches only)."""
    x, y, z = pad.coords(np.arange(pad.size, dtype=np.int64))
    return _BoxCounts(pad, lo, hi).free_to(x, y, z, target)


def _direct_boxes(pad: _Padded, s: Cell, g: Cell) -> _BoxCounts:
    """The table of the free-box shortcut between ``s`` and ``g``: it is looked for
    around their box only (it is an optimisation), the same box from either end."""
    lo = [max(1, min(a, b) + 1 - _DIRECT_MARGIN) for a, b in zip(s, g, strict=True)]
    hi = [
        min(n - 1, max(a, b) + 2 + _DIRECT_MARGIN) for a, b, n in zip(s, g, pad.shape, strict=True)
    ]
    return _BoxCounts(pad, lo, hi)


class _Front:
    """One direction of the bidirectional A*: costs from its source, open list to its target.

    The open list holds ``(node, g, h, f)`` entries; an entry is live while its node's
    cost is still ``g`` (else a cheaper entry superseded it) and ``f`` is below the
    best path cost found so far. A node is pushed again whenever its cost improves
    (label-correcting), so the order of expansion never changes the result, only the
    work. A node with a free box to the target is not pushed: its exact completion is
    offered as a candidate path instead (see :meth:`_BoxCounts.free_to`). ``work`` counts
    expanded nodes plus a per-round overhead.
    """

    # one numpy round costs about as much as expanding this many nodes in it
    ROUND_WORK = 150

    def __init__(
        self,
        pad: _Padded,
        source: Cell,
        target: Cell,
        slot: str = "",
        boxes: _BoxCounts | None = None,
    ) -> None:
        self.pad, self.source, self.target = pad, source, target
        self.target_pad = (target[0] + 1, target[1] + 1, target[2] + 1)
        self.boxes = boxes if boxes is not None else _direct_boxes(pad, source, target)
        self.src = pad.index(source)
        # Costs before the search are inf on free cells and -inf on blocked ones (so
        # that no candidate cost ever improves on a blocked cell). They are written
        # where the search first looks (see touch()), not over the whole grid: a cell's
        # cost is this search's where its mark is this search's id.
        self.cost = _SCRATCH.float64("cost" + slot, pad.size)
        self.marks = _SCRATCH.marks("cost" + slot, pad.size)
        self.search_id = next(_SEARCH_IDS)
        # read only where a search of this front wrote it
        self.parent = _SCRATCH.int64("parent" + slot, pad.size)
        self.cost[self.src] = 0.0
        self.marks[self.src] = self.search_id
        self.open_idx = np.zeros(0, dtype=np.int64)
        self.open_ghf = np.zeros((0, 3))
        self.work = 0
        self.f_min = math.inf
        # best completion through a free box: (cost, node)
        self.done_cost, self.done_node = math.inf, -1
        self._push(np.array([self.src], dtype=np.int64), np.zeros(1))

    def touch(self, idx: npt.NDArray[np.int64]) -> None:
        """Give the cells ``idx`` their cost before the search unless this search has
        written theirs already."""
        fresh = idx[self.marks[idx] != self.search_id]
        if fresh.size:
            # (0.5 - blocked) * inf: +inf free, -inf blocked
            self.cost[fresh] = (0.5 - self.pad.blocked[fresh]) * np.inf
            self.marks[fresh] = self.search_id

    def cost_at(self, idx: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
        """This search's cost at the cells ``idx``."""
        self.touch(idx)
        out: npt.NDArray[np.float64] = self.cost[idx]
        return out

    def _push(self, nodes: npt.NDArray[np.int64], costs: npt.NDArray[np.float64]) -> None:
        x, y, z = self.pad.coords(nodes)
        t = self.target_pad
        h = _octile_xyz(x - t[0], y - t[1], z - t[2])
        f = costs + h
        direct = self.boxes.free_to(x, y, z, t)
        if direct.any():
            k = int(np.argmin(np.where(direct, f, np.inf)))
            if f[k] < self.done_cost:
                self.done_cost, self.done_node = float(f[k]), int(nodes[k])
            keep = ~direct
            nodes, costs, h, f = nodes[keep], costs[keep], h[keep], f[keep]
        self.open_idx = np.concatenate((self.open_idx, nodes))
        self.open_ghf = np.concatenate((self.open_ghf, np.stack((costs, h, f), axis=1)))

    def prune(self, best: float) -> float:
        """Drop dead entries; return (and keep) the smallest live f (inf when none is left)."""
        live = (self.cost[self.open_idx] >= self.open_ghf[:, 0]) & (
            self.open_ghf[:, 2] < best - _EPS
        )
        if not live.all():
            self.open_idx, self.open_ghf = self.open_idx[live], self.open_ghf[live]
        self.f_min = float(self.open_ghf[:, 2].min()) if self.open_idx.size else math.inf
        return self.f_min

    def expand(
        self, stamp: npt.NDArray[np.int64]
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        """Expand the open entries with f near the least and, among them, h near the least.

        Call right after :meth:`prune`. Returns the nodes whose cost improved and their
        new costs (``stamp`` is scratch of the grid's size).
        """
        pad, cost = self.pad, self.cost
        ghf = self.open_ghf
        n_open = len(ghf)
        if n_open <= _BATCH_MIN:
            sel = np.ones(n_open, dtype=np.bool_)
        else:
            sel = ghf[:, 2] <= self.f_min + _BATCH_F
            if np.count_nonzero(sel) < _BATCH_MIN:  # take the _BATCH_MIN least f
                sel = ghf[:, 2] <= np.partition(ghf[:, 2], _BATCH_MIN - 1)[_BATCH_MIN - 1]
            else:  # many near the least f: prefer the least h (nearest the target)
                h = np.where(sel, ghf[:, 1], np.inf)
                near = h <= h.min() + _BATCH_H
                if np.count_nonzero(near) < _BATCH_MIN:
                    near = h <= np.partition(h, _BATCH_MIN - 1)[_BATCH_MIN - 1]
                sel = near
        batch, batch_g = self.open_idx[sel], ghf[sel, 0]
        keep = ~sel
        self.open_idx, self.open_ghf = self.open_idx[keep], ghf[keep]
        self.work += self.ROUND_WORK + batch.size

        nb = (batch[:, None] + pad.offsets).ravel()
        cand = (batch_g[:, None] + pad.weights).ravel()
        src = np.repeat(batch, pad.offsets.size)
        self.touch(nb)
        ok = cand < cost[nb] - _EPS
        nb, cand, src = nb[ok], cand[ok], src[ok]
        if nb.size:
            np.minimum.at(cost, nb, cand)
            ok = cand == cost[nb]
            nb, cand, src = nb[ok], cand[ok], src[ok]
            order = np.arange(nb.size)
            stamp[nb] = order
            ok = stamp[nb] == order
            nb, cand, src = nb[ok], cand[ok], src[ok]
            self.parent[nb] = src
            self._push(nb, cand)
        return nb, cand

    def chain(self, node: int) -> list[int]:
        """Flat indices from ``node`` back to this front's source."""
        out = [node]
        while out[-1] != self.src:
            out.append(int(self.parent[out[-1]]))
        return out


def _astar(grid: BoolGrid, s: Cell, g: Cell) -> list[Cell]:
    """Exact shortest path by bidirectional A* with the octile heuristic (consistent).

    One front searches from the start towards the goal, the other from the goal
    towards the start; in turn, the one with less work done goes next. ``best`` is the
    cheapest start-goal path found: through a node both fronts reached, or through a
    node whose box to the far end is free (then the rest is a straight staircase).
    The search stops when a front has no live entry left, or when ``best`` is no
    larger than the larger of the two fronts' smallest f. Both prove optimality: as
    long as ``best`` exceeds the optimum, each front holds, with its exact cost, an
    open node of a shortest path, whose f (consistent heuristic) is at most the
    optimum.

    Why both directions: A* is slow when its target sits in a pocket (it fills the
    pocket's mouth) and fast when its source does; the goal in front of a tuber's
    far flank is such a pocket, the parked tool is not, and the free-box completion
    lets the front that leaves the pocket stop as soon as it sees open space.
    """
    if s == g:
        return [s]
    pad = _Padded(grid)
    boxes = _direct_boxes(pad, s, g)
    fwd, bwd = _Front(pad, s, g, "fwd", boxes), _Front(pad, g, s, "bwd", boxes)
    stamp = _SCRATCH.int64("stamp", pad.size)
    best, meet = math.inf, -1
    fwd.prune(best)
    bwd.prune(best)
    while True:
        best = min(best, fwd.done_cost, bwd.done_cost)
        front, other = (fwd, bwd) if fwd.work <= bwd.work else (bwd, fwd)
        if not math.isfinite(front.prune(best)):
            break
        if best <= max(front.f_min, other.f_min) + _EPS:
            break
        nodes, costs = front.expand(stamp)
        if nodes.size:
            total = costs + other.cost_at(nodes)
            k = int(np.argmin(total))
            if total[k] < best:
                best, meet = float(total[k]), int(nodes[k])
    if not math.isfinite(best):
        raise NoPathError(
            f"no free 26-connected path from start {s} to goal {g}: "
            "the goal is sealed off from the start"
        )
    if fwd.done_cost <= best:
        head = [pad.cell(i) for i in fwd.chain(fwd.done_node)[::-1]]
        return head + _straight(head[-1], g)[1:]
    if bwd.done_cost <= best:
        tail = [pad.cell(i) for i in bwd.chain(bwd.done_node)]
        return _straight(s, tail[0]) + tail[1:]
    flat = fwd.chain(meet)[::-1] + bwd.chain(meet)[1:]
    return [pad.cell(i) for i in flat]


# --------------------------------------------------------------------------- greedy


def _greedy(grid: BoolGrid, s: Cell, g: Cell, max_steps: int | None) -> list[Cell]:
    """The paper's rule: step to the free, unvisited neighbour nearest the goal (Euclidean).

    Ties go to the first neighbour in (dx, dy, dz) lexicographic order, so the walk is
    deterministic. The visited set keeps it from looping; it fails when every
    neighbour is occupied or visited, or after ``max_steps`` steps. The paper stops
    "within the tolerance" of the goal; on the grid that is the last step onto the
    goal cell, which the rule takes as soon as the goal is a neighbour (at distance 0
    it beats every other neighbour).
    """
    if max_steps is None:
        max_steps = 8 * max(abs(a - b) for a, b in zip(s, g, strict=True)) + 64
    pad = _Padded(grid)
    free = pad.free.tobytes()
    visited = bytearray(pad.size)
    moves = [
        (int(o), int(d[0]), int(d[1]), int(d[2]))
        for o, d in zip(pad.offsets, pad.deltas, strict=True)
    ]
    gi = pad.index(g)
    cur = pad.index(s)
    cx, cy, cz = s
    gx, gy, gz = g
    visited[cur] = 1
    path = [cur]
    while cur != gi:
        if len(path) > max_steps:
            raise NoPathError(
                f"greedy: step budget of {max_steps} exhausted at cell {(cx, cy, cz)}, "
                f"{math.dist((cx, cy, cz), g):.1f} cells from goal {g}"
            )
        best, best_d = -1, math.inf
        bx = by = bz = 0
        for off, dx, dy, dz in moves:
            n = cur + off
            if free[n] and not visited[n]:
                ex, ey, ez = cx + dx - gx, cy + dy - gy, cz + dz - gz
                d = ex * ex + ey * ey + ez * ez
                if d < best_d:
                    best, best_d, bx, by, bz = n, d, cx + dx, cy + dy, cz + dz
        if best < 0:
            raise NoPathError(
                f"greedy: stuck at cell {(cx, cy, cz)} after {len(path) - 1} steps, "
                f"{math.dist((cx, cy, cz), g):.1f} cells from goal {g}: every 26-neighbour "
                "is occupied or already visited"
            )
        cur, cx, cy, cz = best, bx, by, bz
        visited[cur] = 1
        path.append(cur)
    return [pad.cell(i) for i in path]


# --------------------------------------------------------------------------- mcp + crop


def _mcp(grid: BoolGrid, s: Cell, g: Cell) -> list[Cell]:
    """Shortest path by scikit-image's MCP_Geometric (Dijkstra in C).

    With unit cost in free cells and infinite cost in occupied ones, its step cost
    (step length times the mean of the two cells' costs) is exactly 1, sqrt2 or
    sqrt3 between free cells, and every step into an occupied cell is barred.
    """
    if s == g:
        return [s]
    from skimage.graph import MCP_Geometric

    costs = np.where(grid, np.inf, 1.0)
    mcp = MCP_Geometric(costs, fully_connected=True, sampling=(1.0, 1.0, 1.0))
    cumulative, _ = mcp.find_costs([s], [g])
    if not np.isfinite(cumulative[g]):
        raise NoPathError(
            f"no free 26-connected path from start {s} to goal {g}: "
            "the goal is sealed off from the start"
        )
    return [(int(c[0]), int(c[1]), int(c[2])) for c in mcp.traceback(g)]


def certified_crop(
    solver: Callable[[BoolGrid, Cell, Cell], list[Cell]],
    grid: BoolGrid,
    s: Cell,
    g: Cell,
    margin: int,
) -> list[Cell]:
    """Run ``solver`` on a crop around start and goal, growing it until provably optimal.

    A path that leaves the box must pass a free cell of the one-cell shell around it,
    so it is at least ``min(octile(s, b) + octile(b, g))`` over those cells long. When
    the crop's best path is no longer than that bound, it is a shortest path of the
    whole grid; otherwise the margin doubles. The whole grid ends the loop.
    """
    shape = grid.shape
    margin = max(1, margin)
    while True:
        lo = [max(0, min(a, b) - margin) for a, b in zip(s, g, strict=True)]
        hi = [min(n, max(a, b) + margin + 1) for a, b, n in zip(s, g, shape, strict=True)]
        whole = all(v == 0 for v in lo) and all(h == n for h, n in zip(hi, shape, strict=True))
        if whole:
            return solver(grid, s, g)
        sub = grid[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
        s_loc = (s[0] - lo[0], s[1] - lo[1], s[2] - lo[2])
        g_loc = (g[0] - lo[0], g[1] - lo[1], g[2] - lo[2])
        try:
            local = solver(sub, s_loc, g_loc)
            length = path_length(local)
        except NoPathError:
            local, length = [], math.inf
        if length <= _shell_bound(grid, lo, hi, s, g) + _EPS:
            return [(c[0] + lo[0], c[1] + lo[1], c[2] + lo[2]) for c in local]
        margin *= 2


def _shell_bound(grid: BoolGrid, lo: list[int], hi: list[int], s: Cell, g: Cell) -> float:
    """Lower bound (cells) on any start-goal path leaving the box ``[lo, hi)``."""
    shape = grid.shape
    elo = [max(0, v - 1) for v in lo]
    ehi = [min(n, v + 1) for v, n in zip(hi, shape, strict=True)]
    region = grid[elo[0] : ehi[0], elo[1] : ehi[1], elo[2] : ehi[2]]
    outside = np.ones(region.shape, dtype=np.bool_)
    outside[
        lo[0] - elo[0] : hi[0] - elo[0],
        lo[1] - elo[1] : hi[1] - elo[1],
        lo[2] - elo[2] : hi[2] - elo[2],
    ] = False
    shell = np.argwhere(outside & ~region) + np.array(elo)
    if shell.size == 0:
        return math.inf
    sa = np.abs(shell - np.array(s))
    ga = np.abs(shell - np.array(g))
    total = np.zeros(len(shell))
    for d in (sa, ga):
        d.sort(axis=1)
        total += (SQRT3 - SQRT2) * d[:, 0] + (SQRT2 - 1.0) * d[:, 1] + d[:, 2]
    return float(total.min())
