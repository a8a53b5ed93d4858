"""Line of sight and path smoothing: never through (or touching) an occupied cell."""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.planning import NoPathError, line_of_sight, plan_path, segment_cells, smooth_path
from controller.planning.smoothing import shortcut


def touches_box(a: np.ndarray, b: np.ndarray, cell: np.ndarray, grow: float) -> bool:
    """Slab test: does the segment a->b meet the closed cube of ``cell`` grown by ``grow``?"""
    t0, t1 = 0.0, 1.0
    d = b - a
    for k in range(3):
        lo, hi = cell[k] - 0.5 - grow, cell[k] + 0.5 + grow
        if abs(d[k]) < 1e-15:
            if not lo <= a[k] <= hi:
                return False
            continue
        ta, tb = sorted(((lo - a[k]) / d[k], (hi - a[k]) / d[k]))
        t0, t1 = max(t0, ta), min(t1, tb)
        if t0 > t1:
            return False
    return True


def touched_by_slabs(a: np.ndarray, b: np.ndarray, grow: float) -> set[tuple[int, ...]]:
    lo = np.floor(np.minimum(a, b)).astype(int) - 1
    hi = np.ceil(np.maximum(a, b)).astype(int) + 1
    out: set[tuple[int, ...]] = set()
    for c in itertools.product(*(range(lo[k], hi[k] + 1) for k in range(3))):
        if touches_box(a, b, np.array(c, dtype=float), grow):
            out.add(c)
    return out


def check_segment_cells(a: np.ndarray, b: np.ndarray) -> None:
    got = {tuple(int(v) for v in c) for c in segment_cells(a, b)}
    surely = touched_by_slabs(a, b, -1e-7)  # cubes the segment enters for sure
    maybe = touched_by_slabs(a, b, 1e-7)  # cubes it might graze
    assert surely <= got <= maybe, (a, b, surely - got, got - maybe)


def test_segment_cells_is_the_exact_supercover_random_segments() -> None:
    rng = np.random.default_rng(5)
    for _ in range(300):
        a = rng.uniform(-3, 8, 3)
        b = a + rng.uniform(-6, 6, 3)
        check_segment_cells(a, b)


def test_segment_cells_includes_corner_and_edge_contacts() -> None:
    # diagonal through a corner point shared by 8 cubes
    cells = {tuple(int(v) for v in c) for c in segment_cells((0, 0, 0), (1, 1, 1))}
    assert cells == set(itertools.product((0, 1), repeat=3))
    # along an edge shared by 4 cubes
    cells = {tuple(int(v) for v in c) for c in segment_cells((0.5, 0.5, 0), (0.5, 0.5, 2))}
    assert cells == {(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1, 2)}
    rng = np.random.default_rng(6)
    for _ in range(200):  # lattice and half-lattice endpoints: all the degenerate cases
        a = rng.integers(-4, 5, 3) / 2.0
        b = rng.integers(-4, 5, 3) / 2.0
        check_segment_cells(a, b)


def test_line_of_sight_corner_touching() -> None:
    occ = np.zeros((3, 3, 1), dtype=bool)
    occ[1, 0, 0] = True  # touches the diagonal (0,0)->(1,1) at a corner
    assert not line_of_sight(occ, (0, 0, 0), (1, 1, 0))
    assert line_of_sight(occ, (0, 0, 0), (1, 1, 0), allow_touching=True)
    assert not line_of_sight(occ, (0, 0, 0), (2, 0, 0), allow_touching=True)
    assert not line_of_sight(occ, (0, 0, 0), (3, 0, 0))  # leaves the grid


def random_grid(rng: np.random.Generator) -> np.ndarray:
    shape = tuple(int(v) for v in rng.integers(6, 18, 3))
    occ = rng.random(shape) < rng.uniform(0.05, 0.3)
    return occ


def occupied_cells_touched(occ: np.ndarray, a: np.ndarray, b: np.ndarray) -> list[tuple[int, ...]]:
    """Occupied or outside cells whose closed cube the segment meets (independent slab test)."""
    hits: list[tuple[int, ...]] = []
    for c in touched_by_slabs(a, b, 1e-9):
        if not all(0 <= v < n for v, n in zip(c, occ.shape, strict=True)) or occ[c]:
            hits.append(c)
    return hits


def is_straight_run(path: list[tuple[int, int, int]], i: int, j: int) -> bool:
    steps = {tuple(np.subtract(path[k + 1], path[k])) for k in range(i, j)}
    return len(steps) == 1


def check_smoothing(occ: np.ndarray, path: list[tuple[int, int, int]]) -> None:
    corners = smooth_path(occ, path)
    assert corners[0] == path[0] and corners[-1] == path[-1]
    index = [path.index(c) for c in corners]
    assert index == sorted(index)  # corners are path cells, in order
    for i, j in itertools.pairwise(index):
        if is_straight_run(path, i, j):
            continue  # the planner's own steps, merged
        a, b = np.array(path[i], float), np.array(path[j], float)
        assert occupied_cells_touched(occ, a, b) == [], (path[i], path[j])


def test_smoothing_never_touches_an_occupied_cell_on_random_grids() -> None:
    rng = np.random.default_rng(8)
    checked = 0
    for _ in range(60):
        occ = random_grid(rng)
        free = np.argwhere(~occ)
        s, g = (tuple(int(v) for v in free[i]) for i in rng.choice(len(free), 2, replace=False))
        try:
            path = plan_path(occ, s, g)
        except NoPathError:
            continue
        check_smoothing(occ, path)
        checked += 1
    assert checked > 30


def test_smoothing_reduces_corners_in_open_space() -> None:
    occ = np.zeros((30, 20, 10), dtype=bool)
    occ[10:20, 5:15, :8] = True
    path = plan_path(occ, (0, 10, 2), (29, 10, 2))
    corners = smooth_path(occ, path)
    assert len(corners) < len(path) / 3
    check_smoothing(occ, path)


def test_grazing_mode_stays_in_free_cubes() -> None:
    rng = np.random.default_rng(9)
    for _ in range(40):
        occ = random_grid(rng)
        free = np.argwhere(~occ)
        s, g = (tuple(int(v) for v in free[i]) for i in rng.choice(len(free), 2, replace=False))
        try:
            path = plan_path(occ, s, g)
        except NoPathError:
            continue
        pts = np.asarray(path, dtype=float)
        kept = shortcut(occ, pts, allow_touching=True)
        for i, j in itertools.pairwise(kept):
            # every sample of the segment lies in some free closed cube
            t = np.linspace(0.0, 1.0, 801)[:, None]
            samples = pts[i] + t * (pts[j] - pts[i])
            for p in samples:
                lo = np.floor(p + 0.5 - 1e-9).astype(int)
                hi = np.floor(p + 0.5 + 1e-9).astype(int)
                cubes = itertools.product(*(range(lo[k], hi[k] + 1) for k in range(3)))
                assert any(
                    all(0 <= v < n for v, n in zip(c, occ.shape, strict=True)) and not occ[c]
                    for c in cubes
                ), (path[i], path[j], p)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), density=st.floats(0.0, 0.35))
def test_smoothing_property(seed: int, density: float) -> None:
    rng = np.random.default_rng(seed)
    shape = tuple(int(v) for v in rng.integers(4, 12, 3))
    occ = rng.random(shape) < density
    free = np.argwhere(~occ)
    if len(free) < 2:
        return
    s, g = (tuple(int(v) for v in free[i]) for i in rng.choice(len(free), 2, replace=False))
    try:
        path = plan_path(occ, s, g)
    except NoPathError:
        return
    check_smoothing(occ, path)
