"""Shortcut a cell path to a few corners by conservative line-of-sight checks.

Coordinates here are continuous cell coordinates of one grid: cell ``(i, j, k)`` is
the closed cube ``[i - 1/2, i + 1/2] x [j - 1/2, j + 1/2] x [k - 1/2, k + 1/2]``, so
integer points are cell centres. A segment has line of sight when every cube it
touches, even at a single edge or corner point, is inside the grid and free: the
segment then lies in the union of free cubes.

A step between two 26-neighbour centres always lies in the union of their two
cubes, so the planner's own steps are safe even where they pass the corner of an
occupied cell; a shortcut over more than one step must pass the strict test.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from controller.planning.search import BoolGrid, Cell

FloatArray = npt.NDArray[np.float64]

# A coordinate this close to a cube face counts as on it (both cubes are touched).
_TOL = 1e-9

# the eight corners of a unit choice per axis (lower or upper cube)
_CORNERS = np.array([(a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)], dtype=np.int64)


def _pieces(a: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Cut parameters of the segment a -> b at cube faces: (cut points, piece midpoints)."""
    d = b - a
    ts = [np.array([0.0, 1.0])]
    for axis in range(3):
        if abs(d[axis]) < _TOL:
            continue
        lo, hi = sorted((a[axis], b[axis]))
        faces = np.arange(np.ceil(lo - 0.5 - _TOL), np.floor(hi - 0.5 + _TOL) + 1) + 0.5
        ts.append((faces - a[axis]) / d[axis])
    t = np.unique(np.clip(np.concatenate(ts), 0.0, 1.0))
    mids = 0.5 * (t[:-1] + t[1:])
    return a + t[:, None] * d, a + mids[:, None] * d


def _cubes_at(pts: FloatArray) -> npt.NDArray[np.int64]:
    """(P, 8, 3): for each point the cubes whose closure holds it (repeats where fewer)."""
    lower = np.floor(pts + 0.5 - _TOL).astype(np.int64)
    upper = np.floor(pts + 0.5 + _TOL).astype(np.int64)
    span = upper - lower  # 0 or 1 per axis: 1 where the point lies on a face
    out: npt.NDArray[np.int64] = lower[:, None, :] + _CORNERS[None, :, :] * span[:, None, :]
    return out


def segment_cells(p0: npt.ArrayLike, p1: npt.ArrayLike) -> npt.NDArray[np.int64]:
    """All cells whose closed cube the segment ``p0 -> p1`` touches (cell coordinates).

    Exact supercover: the segment is cut where it crosses a cube face; every piece
    between cuts lies inside one cube, and at each cut (and at the ends and piece
    midpoints) every cube whose closed boundary holds the point is taken, so edge and
    corner contacts are included. Returns a (M, 3) int array without duplicates.
    """
    a = np.asarray(p0, dtype=np.float64).reshape(3)
    b = np.asarray(p1, dtype=np.float64).reshape(3)
    cuts, mids = _pieces(a, b)
    cells = _cubes_at(np.vstack((cuts, mids)))
    out: npt.NDArray[np.int64] = np.unique(cells.reshape(-1, 3), axis=0)
    return out


def _blocked(occupied: BoolGrid, cells: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
    """Occupied-or-outside for an (..., 3) array of cells."""
    shape = np.array(occupied.shape)
    inside = np.all((cells >= 0) & (cells < shape), axis=-1)
    c = np.where(inside[..., None], cells, 0)
    out: npt.NDArray[np.bool_] = ~inside | occupied[c[..., 0], c[..., 1], c[..., 2]]
    return out


def line_of_sight(
    occupied: BoolGrid, p0: npt.ArrayLike, p1: npt.ArrayLike, allow_touching: bool = False
) -> bool:
    """Whether the segment ``p0 -> p1`` (cell coordinates) keeps to free cells.

    Default (conservative): every cube the segment touches, even at one edge or corner
    point, is inside the grid and free. With ``allow_touching`` the segment need only
    lie in the union of free closed cubes: it may graze an occupied cube along an edge
    or at a corner, exactly as a diagonal step of the cell path may (same clearance).
    """
    a = np.asarray(p0, dtype=np.float64).reshape(3)
    b = np.asarray(p1, dtype=np.float64).reshape(3)
    cuts, mids = _pieces(a, b)
    if not allow_touching:
        return not bool(_blocked(occupied, _cubes_at(np.vstack((cuts, mids)))).any())
    # each piece lies in (the closure of) the cubes holding its midpoint: one must be free
    return bool(np.all(~_blocked(occupied, _cubes_at(mids)).all(axis=1)))


def _runs(pts: FloatArray) -> list[int]:
    """Indices that end straight runs of the polyline (first and last included)."""
    d = np.diff(pts, axis=0)
    norm = np.linalg.norm(d, axis=1)
    u = d / np.where(norm > 0, norm, 1.0)[:, None]
    turn = np.linalg.norm(u[1:] - u[:-1], axis=1) > 1e-9
    return [0, *(np.nonzero(turn)[0] + 1).tolist(), len(pts) - 1]


def shortcut(occupied: BoolGrid, points: npt.ArrayLike, allow_touching: bool = False) -> list[int]:
    """Indices of the corners kept when shortcutting a polyline by line of sight.

    ``points`` (N, 3) in cell coordinates; the polyline itself is taken as safe (it is
    the planner's own steps), so straight runs of it merge freely, and a shortcut
    across a bend must pass :func:`line_of_sight`. The first and last points are
    always kept. From each kept corner the next is the farthest found by doubling then
    bisecting over the bends: fast and safe, not always the fewest corners.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(pts)
    if n <= 2:
        return list(range(n))
    bends = _runs(pts)
    m = len(bends)

    def visible(i: int, j: int) -> bool:
        return line_of_sight(occupied, pts[bends[i]], pts[bends[j]], allow_touching)

    kept = [0]
    i = 0
    while i < m - 1:
        good, bad, step = i + 1, -1, 2
        while True:
            j = min(i + step, m - 1)
            if visible(i, j):
                good = j
                if j == m - 1:
                    break
                step *= 2
            else:
                bad = j
                break
        if bad > 0:
            while bad - good > 1:
                mid = (good + bad) // 2
                if visible(i, mid):
                    good = mid
                else:
                    bad = mid
        kept.append(good)
        i = good
    return [bends[k] for k in kept]


def smooth_path(
    occupied: BoolGrid, cells: Sequence[Sequence[int]], allow_touching: bool = False
) -> list[Cell]:
    """Shortcut a 26-connected cell path to a few corner cells (first and last kept).

    Every straight segment between consecutive corners is either a straight run of the
    given path or passes :func:`line_of_sight` (conservative unless ``allow_touching``).
    """
    if not cells:
        return []
    pts = np.asarray(cells, dtype=np.float64).reshape(-1, 3)
    out: list[Cell] = []
    for i in shortcut(occupied, pts, allow_touching):
        c = cells[i]
        out.append((int(c[0]), int(c[1]), int(c[2])))
    return out
