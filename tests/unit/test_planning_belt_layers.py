"""mark_belt marks layer by layer: the same masks and owners as the generic marking."""

from __future__ import annotations

import numpy as np
import pytest

from controller.planning import Workspace


def _reference_belt(ws: Workspace, top_mm: float, name: str = "belt") -> None:
    code = ws._register(name)
    z = ws.origin_mm[2] + np.arange(ws.shape[2]) * ws.cell_mm
    raw = np.broadcast_to(z <= top_mm, ws.shape)
    blocked = np.broadcast_to(z <= top_mm + ws.inflation_mm, ws.shape)
    ws._apply((slice(None), slice(None), slice(None)), raw, blocked, code)


def _scene(inflation: float) -> Workspace:
    ws = Workspace.from_bounds((-60.0, -40.0, -4.0), (60.0, 40.0, 50.0), 4.0, inflation)
    ws.mark_box((-10.0, -10.0, 0.0), (10.0, 10.0, 20.0), "box")
    rng = np.random.default_rng(2)
    ws.mark_point_cloud(rng.uniform((20.0, -20.0, 0.0), (40.0, 0.0, 15.0), (200, 3)))
    return ws


@pytest.mark.parametrize("top_mm", [-10.0, 0.0, 3.9, 12.0, 60.0, float("nan")])
@pytest.mark.parametrize("inflation", [0.0, 5.0, 9.0])
def test_belt_layers_equal_the_generic_marking(top_mm: float, inflation: float) -> None:
    a, b = _scene(inflation), _scene(inflation)
    a.mark_belt(top_mm)
    _reference_belt(b, top_mm)
    a.mark_belt(top_mm + 4.0, "second belt")  # over cells already marked
    _reference_belt(b, top_mm + 4.0, "second belt")
    for grid in ("raw", "occupied", "limits", "owner"):
        assert np.array_equal(getattr(a, grid), getattr(b, grid)), grid
    assert a.names == b.names


def test_belt_on_non_contiguous_grids() -> None:
    a, b = _scene(5.0), _scene(5.0)
    a.owner = np.asfortranarray(a.owner)
    a.mark_belt(2.0)
    _reference_belt(b, 2.0)
    assert np.array_equal(a.owner, b.owner)
    assert np.array_equal(a.occupied, b.occupied)
    assert np.array_equal(a.raw, b.raw)
