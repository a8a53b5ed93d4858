"""The A*'s work arrays are reused between searches: results never depend on it."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from controller.planning import NoPathError, plan_path
from controller.planning import search as search_mod

Cell = tuple[int, int, int]


def _scenes(seed: int, count: int) -> list[tuple[np.ndarray, Cell, Cell]]:
    """Random grids of varying size (larger and smaller than the previous one)."""
    rng = np.random.default_rng(seed)
    out: list[tuple[np.ndarray, Cell, Cell]] = []
    for _ in range(count):
        nx, ny, nz = (int(n) for n in rng.integers((8, 6, 4), (40, 30, 12)))
        occ = rng.random((nx, ny, nz)) < rng.uniform(0.05, 0.3)
        free = np.argwhere(~occ)
        a, b = rng.choice(len(free), size=2, replace=False)
        s = (int(free[a][0]), int(free[a][1]), int(free[a][2]))
        g = (int(free[b][0]), int(free[b][1]), int(free[b][2]))
        out.append((occ, s, g))
    return out


def _plan_all(scenes: list[tuple[np.ndarray, Cell, Cell]]) -> list[object]:
    out: list[object] = []
    for occ, s, g in scenes:
        try:
            out.append(plan_path(occ, s, g))
        except NoPathError as exc:
            out.append(exc.reason)
    return out


def test_reused_work_arrays_give_the_same_paths_as_fresh_ones(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    scenes = _scenes(3, 40)
    reused = _plan_all(scenes)
    again = _plan_all(scenes[::-1])[::-1]
    monkeypatch.setattr(search_mod, "_SCRATCH_MAX_CELLS", 0)  # every search allocates
    fresh = _plan_all(scenes)
    assert reused == fresh
    assert again == fresh


def test_work_arrays_are_per_thread() -> None:
    scenes = _scenes(5, 20)
    expected = _plan_all(scenes)
    results: dict[int, list[object]] = {}

    def work(k: int) -> None:
        order = scenes if k % 2 == 0 else scenes[::-1]
        got = _plan_all(order)
        results[k] = got if k % 2 == 0 else got[::-1]

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(results[k] == expected for k in range(4))
