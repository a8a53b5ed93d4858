"""plan_path: validity, completeness and optimality against independent searches."""

from __future__ import annotations

import heapq
import itertools
import math
from collections import deque

import numpy as np
import pytest

from controller.planning import NoPathError, octile_distance, path_length, plan_path
from controller.planning.reference import dijkstra_path, reachable

Cell = tuple[int, int, int]
NEIGHBOURS = [d for d in itertools.product((-1, 0, 1), repeat=3) if d != (0, 0, 0)]


# ---------------------------------------------------------------- independent references


def bfs_reachable(occ: np.ndarray, s: Cell, g: Cell) -> bool:
    """Plain breadth-first search over free 26-neighbours."""
    seen = {s}
    todo = deque([s])
    while todo:
        c = todo.popleft()
        if c == g:
            return True
        for d in NEIGHBOURS:
            n = (c[0] + d[0], c[1] + d[1], c[2] + d[2])
            if n in seen or not all(0 <= v < m for v, m in zip(n, occ.shape, strict=True)):
                continue
            if occ[n]:
                continue
            seen.add(n)
            todo.append(n)
    return False


def dijkstra_length(occ: np.ndarray, s: Cell, g: Cell) -> float:
    """Plain Dijkstra over a dict; returns inf when unreachable."""
    dist = {s: 0.0}
    heap = [(0.0, s)]
    while heap:
        d, c = heapq.heappop(heap)
        if c == g:
            return d
        if d > dist[c]:
            continue
        for dx, dy, dz in NEIGHBOURS:
            n = (c[0] + dx, c[1] + dy, c[2] + dz)
            if not all(0 <= v < m for v, m in zip(n, occ.shape, strict=True)) or occ[n]:
                continue
            nd = d + math.sqrt(dx * dx + dy * dy + dz * dz)
            if nd < dist.get(n, math.inf):
                dist[n] = nd
                heapq.heappush(heap, (nd, n))
    return math.inf


def assert_valid(occ: np.ndarray, path: list[Cell], s: Cell, g: Cell) -> None:
    assert path[0] == s
    assert path[-1] == g
    for c in path:
        assert all(isinstance(v, int) for v in c)
        assert all(0 <= v < m for v, m in zip(c, occ.shape, strict=True)), c
        assert not occ[c], c
    for a, b in itertools.pairwise(path):
        step = [abs(p - q) for p, q in zip(a, b, strict=True)]
        assert max(step) == 1, (a, b)


def random_case(rng: np.random.Generator) -> tuple[np.ndarray, Cell, Cell]:
    shape = tuple(int(v) for v in rng.integers(2, 13, size=3))
    occ = rng.random(shape) < rng.uniform(0.0, 0.8)
    free = np.argwhere(~occ)
    if len(free) < 2:
        occ[...] = False
        free = np.argwhere(~occ)
    s, g = (tuple(int(v) for v in free[i]) for i in rng.choice(len(free), 2, replace=False))
    return occ, s, g  # type: ignore[return-value]


def blob_case(rng: np.random.Generator) -> tuple[np.ndarray, Cell, Cell]:
    """A larger grid with box obstacles, walls with holes and cups: long detours."""
    shape = (int(rng.integers(20, 41)), int(rng.integers(12, 26)), int(rng.integers(8, 18)))
    occ = np.zeros(shape, dtype=bool)
    for _ in range(int(rng.integers(3, 10))):
        lo = [int(rng.integers(0, n)) for n in shape]
        size = [int(rng.integers(1, max(2, n // 2))) for n in shape]
        occ[lo[0] : lo[0] + size[0], lo[1] : lo[1] + size[1], lo[2] : lo[2] + size[2]] = True
    if rng.random() < 0.5:  # a wall across x with one hole
        x = shape[0] // 2
        occ[x, :, :] = True
        hy, hz = int(rng.integers(0, shape[1])), int(rng.integers(0, shape[2]))
        occ[x, hy, hz] = False
    free = np.argwhere(~occ)
    s, g = (tuple(int(v) for v in free[i]) for i in rng.choice(len(free), 2, replace=False))
    return occ, s, g  # type: ignore[return-value]


# ---------------------------------------------------------------- properties


@pytest.mark.parametrize("method", ["complete", "mcp"])
def test_exact_planners_match_bfs_and_dijkstra_on_random_grids(method: str) -> None:
    rng = np.random.default_rng(20240601)
    found = sealed = 0
    for _ in range(250):
        occ, s, g = random_case(rng)
        exists = bfs_reachable(occ, s, g)
        if not exists:
            with pytest.raises(NoPathError):
                plan_path(occ, s, g, method)
            sealed += 1
            continue
        path = plan_path(occ, s, g, method)
        assert_valid(occ, path, s, g)
        best = dijkstra_length(occ, s, g)
        assert path_length(path) == pytest.approx(best, rel=1e-9, abs=1e-12)
        found += 1
    assert found > 100 and sealed >= 10  # both branches really exercised


@pytest.mark.parametrize("method", ["complete", "mcp"])
def test_exact_planners_on_larger_grids_with_detours(method: str) -> None:
    rng = np.random.default_rng(7)
    for _ in range(12):
        occ, s, g = blob_case(rng)
        best = dijkstra_length(occ, s, g)
        if math.isinf(best):
            with pytest.raises(NoPathError):
                plan_path(occ, s, g, method)
            continue
        path = plan_path(occ, s, g, method)
        assert_valid(occ, path, s, g)
        assert path_length(path) == pytest.approx(best, rel=1e-9)


def test_reference_module_agrees_with_test_references() -> None:
    rng = np.random.default_rng(3)
    for _ in range(60):
        occ, s, g = random_case(rng)
        assert reachable(occ, s, g) == bfs_reachable(occ, s, g)
        best = dijkstra_length(occ, s, g)
        if math.isinf(best):
            with pytest.raises(NoPathError):
                dijkstra_path(occ, s, g)
        else:
            path = dijkstra_path(occ, s, g)
            assert_valid(occ, path, s, g)
            assert path_length(path) == pytest.approx(best, rel=1e-12)


def test_crop_option_keeps_the_optimum_when_the_detour_leaves_the_crop() -> None:
    occ = np.zeros((30, 40, 6), dtype=bool)
    occ[15, :36, :] = True  # a wall with the only gap far to the side (y >= 36)
    s, g = (10, 2, 2), (20, 2, 2)
    best = dijkstra_length(occ, s, g)
    for method, margin in (("complete", 1), ("mcp", 1), ("mcp", 8)):
        path = plan_path(occ, s, g, method, crop_margin=margin)
        assert_valid(occ, path, s, g)
        assert path_length(path) == pytest.approx(best, rel=1e-9)
        assert max(c[1] for c in path) >= 36


def test_free_grid_gives_the_octile_distance() -> None:
    occ = np.zeros((20, 15, 9), dtype=bool)
    s, g = (1, 2, 3), (18, 7, 0)
    for method in ("complete", "mcp", "greedy"):
        path = plan_path(occ, s, g, method)
        assert_valid(occ, path, s, g)
        assert path_length(path) == pytest.approx(octile_distance(s, g), rel=1e-12)


def test_start_equal_to_goal() -> None:
    occ = np.zeros((3, 3, 3), dtype=bool)
    for method in ("complete", "mcp", "greedy"):
        assert plan_path(occ, (1, 1, 1), (1, 1, 1), method) == [(1, 1, 1)]


# ---------------------------------------------------------------- failures


def sealed_goal_grid() -> tuple[np.ndarray, Cell, Cell]:
    occ = np.zeros((12, 12, 12), dtype=bool)
    occ[5:10, 5:10, 5:10] = True
    occ[6:9, 6:9, 6:9] = False  # a hollow box: the goal inside is sealed (26-connected too)
    return occ, (1, 1, 1), (7, 7, 7)


@pytest.mark.parametrize("method", ["complete", "mcp", "greedy"])
def test_sealed_goal_raises(method: str) -> None:
    occ, s, g = sealed_goal_grid()
    assert not bfs_reachable(occ, s, g)
    with pytest.raises(NoPathError) as err:
        plan_path(occ, s, g, method)
    assert err.value.reason == str(err.value)
    assert err.value.reason


@pytest.mark.parametrize("method", ["complete", "mcp", "greedy"])
@pytest.mark.parametrize(
    ("start", "goal", "words"),
    [
        ((-1, 0, 0), (3, 3, 3), ["start", "(-1, 0, 0)", "outside"]),
        ((0, 0, 0), (3, 3, 4), ["goal", "(3, 3, 4)", "outside"]),
        ((2, 2, 2), (3, 3, 3), ["start", "(2, 2, 2)", "occupied"]),
        ((0, 0, 0), (1, 3, 1), ["goal", "(1, 3, 1)", "occupied"]),
    ],
)
def test_bad_start_or_goal_is_named(method: str, start: Cell, goal: Cell, words: list[str]) -> None:
    occ = np.zeros((4, 4, 4), dtype=bool)
    occ[2, 2, 2] = True
    occ[1, 3, 1] = True
    with pytest.raises(NoPathError) as err:
        plan_path(occ, start, goal, method)
    for w in words:
        assert w in err.value.reason


def test_bad_arguments() -> None:
    occ = np.zeros((4, 4, 4), dtype=bool)
    with pytest.raises(ValueError, match="unknown planning method"):
        plan_path(occ, (0, 0, 0), (1, 1, 1), "astar")
    with pytest.raises(TypeError, match="max_steps"):
        plan_path(occ, (0, 0, 0), (1, 1, 1), "complete", max_steps=3)
    with pytest.raises(ValueError, match="boolean"):
        plan_path(occ.astype(np.uint8), (0, 0, 0), (1, 1, 1))
    with pytest.raises(ValueError, match="3-D"):
        plan_path(np.zeros((4, 4), dtype=bool), (0, 0, 0), (1, 1, 1))
    with pytest.raises(ValueError, match="integer cell index"):
        plan_path(occ, (0, 0, 0.5), (1, 1, 1))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="integer cell index"):
        plan_path(occ, (0, 0), (1, 1, 1))


# ---------------------------------------------------------------- greedy


def u_trap() -> tuple[np.ndarray, Cell, Cell]:
    """A cup open towards the start, the goal right behind its bottom."""
    occ = np.zeros((30, 21, 21), dtype=bool)
    occ[18, 3:18, 3:18] = True  # bottom of the cup, facing -x
    occ[8:19, 3, 3:18] = True
    occ[8:19, 17, 3:18] = True
    occ[8:19, 3:18, 3] = True
    occ[8:19, 3:18, 17] = True
    return occ, (2, 10, 10), (22, 10, 10)


def test_greedy_fails_cleanly_in_a_u_trap_where_complete_succeeds() -> None:
    occ, s, g = u_trap()
    with pytest.raises(NoPathError) as err:
        plan_path(occ, s, g, "greedy")
    assert "greedy" in err.value.reason
    path = plan_path(occ, s, g)
    assert_valid(occ, path, s, g)
    assert path_length(path) == pytest.approx(dijkstra_length(occ, s, g), rel=1e-9)


def test_greedy_respects_the_step_budget() -> None:
    occ, s, g = u_trap()
    for budget in (5, 40, 200):
        with pytest.raises(NoPathError):
            plan_path(occ, s, g, "greedy", max_steps=budget)
    occ = np.zeros((10, 10, 10), dtype=bool)
    with pytest.raises(NoPathError, match="budget of 3"):
        plan_path(occ, (0, 0, 0), (9, 9, 9), "greedy", max_steps=3)
    assert len(plan_path(occ, (0, 0, 0), (9, 9, 9), "greedy", max_steps=9)) == 10


def test_greedy_paths_are_valid_or_fail_cleanly_on_random_grids() -> None:
    rng = np.random.default_rng(11)
    outcomes = {"ok": 0, "failed": 0}
    for _ in range(200):
        occ, s, g = random_case(rng)
        try:
            path = plan_path(occ, s, g, "greedy")
        except NoPathError as err:
            assert err.reason.startswith("greedy") or "occupied" in err.reason
            outcomes["failed"] += 1
            continue
        assert_valid(occ, path, s, g)
        assert len(set(path)) == len(path)  # never revisits a cell
        outcomes["ok"] += 1
    assert outcomes["ok"] > 50 and outcomes["failed"] >= 5


def test_octile_and_path_length() -> None:
    assert octile_distance((0, 0, 0), (3, 0, 0)) == 3
    assert octile_distance((0, 0, 0), (2, 2, 0)) == pytest.approx(2 * math.sqrt(2))
    assert octile_distance((0, 0, 0), (4, 2, 1)) == pytest.approx(math.sqrt(3) + math.sqrt(2) + 2)
    assert path_length([(0, 0, 0), (1, 1, 1), (2, 1, 1)]) == pytest.approx(math.sqrt(3) + 1)
    with pytest.raises(ValueError, match="not 26-neighbours"):
        path_length([(0, 0, 0), (2, 0, 0)])


def test_long_grid_with_far_apart_ends() -> None:
    """Start and goal farther apart than the free-box shortcut's margin, round obstacles."""
    rng = np.random.default_rng(12)
    occ = np.zeros((70, 22, 12), dtype=bool)
    x, y, z = np.indices(occ.shape)
    for _ in range(9):
        c = rng.uniform((5, 2, 0), (65, 20, 6))
        r = rng.uniform(2.0, 5.0)
        occ |= (x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2 <= r * r
    occ[:, :, 0] = True  # the belt
    free = np.argwhere(~occ[:4, :, 1:4])
    s = tuple(int(v) for v in free[0] + (0, 0, 1))
    free = np.argwhere(~occ[-4:, :, 1:4])
    g = tuple(int(v) for v in free[-1] + (66, 0, 1))
    best = dijkstra_length(occ, s, g)  # type: ignore[arg-type]
    path = plan_path(occ, s, g)
    assert_valid(occ, path, s, g)  # type: ignore[arg-type]
    assert path_length(path) == pytest.approx(best, rel=1e-9)


def test_free_box_mask_matches_brute_force() -> None:
    from controller.planning.search import _free_boxes, _Padded

    rng = np.random.default_rng(4)
    occ = rng.random((20, 15, 10)) < 0.04
    pad = _Padded(occ)
    free = pad.free.reshape(pad.shape)
    target = (9, 7, 5)
    lo, hi = (3, 2, 1), (17, 14, 11)
    mask = _free_boxes(pad, target, lo, hi).reshape(pad.shape)
    for v in itertools.product(*(range(n) for n in pad.shape)):
        inside = all(a <= c < b for a, c, b in zip(lo, v, hi, strict=True))
        a = [min(p, q) for p, q in zip(v, target, strict=True)]
        b = [max(p, q) + 1 for p, q in zip(v, target, strict=True)]
        expected = inside and bool(free[a[0] : b[0], a[1] : b[1], a[2] : b[2]].all())
        assert mask[v] == expected, v
