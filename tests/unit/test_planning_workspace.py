"""Workspace: frames, conversions, filling from shapes and point clouds, inflation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.planning import (
    Workspace,
    belt_shift_mm,
    belt_to_machine,
    machine_box_in_belt_frame,
    machine_to_belt,
    reach_in_belt_frame,
)


def centres(ws: Workspace) -> np.ndarray:
    idx = np.stack(np.meshgrid(*(np.arange(n) for n in ws.shape), indexing="ij"), axis=-1)
    return ws.centre_mm(idx)


def sphere(centre: np.ndarray, radius: float):  # type: ignore[no-untyped-def]
    def inside(p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(p - centre, axis=1) <= radius

    return inside


# ---------------------------------------------------------------- frames


def test_frames() -> None:
    # an object latched 100 mm of belt travel after the treated one lies 100 mm upstream
    assert belt_shift_mm(s0_mm=500.0, s0_other_mm=600.0) == -100.0
    p_b = np.array([[10.0, 5.0, 3.0]])
    p_m = belt_to_machine(p_b, s_mm=750.0, s0_mm=500.0)
    assert p_m.tolist() == [[260.0, 5.0, 3.0]]
    assert machine_to_belt(p_m, s_mm=750.0, s0_mm=500.0).tolist() == p_b.tolist()
    # the same machine point seen from the two objects' frames differs by the shift
    q_treated = machine_to_belt(p_m, 750.0, 500.0)
    q_other = machine_to_belt(p_m, 750.0, 600.0)
    assert (q_other[0, 0] + belt_shift_mm(500.0, 600.0)) == q_treated[0, 0]


def test_machine_parts_sweep_upstream_through_the_belt_frame() -> None:
    lo, hi = machine_box_in_belt_frame(
        (300, -10, 0), (320, 10, 50), s0_mm=1000.0, s_from_mm=1100.0, s_to_mm=1250.0
    )
    # in B the part is at x - (s - s0): from 200..220 (s = 1100) to 50..70 (s = 1250)
    assert lo.tolist() == [50.0, -10.0, 0.0]
    assert hi.tolist() == [220.0, 10.0, 50.0]
    lo, hi = reach_in_belt_frame(
        (0, -150, 0), (600, 150, 200), s0_mm=0.0, s_from_mm=100.0, s_to_mm=300.0
    )
    # positions reachable for the whole interval: x_B + travel in [0, 600] for travel 100..300
    assert lo.tolist() == [-100.0, -150.0, 0.0]
    assert hi.tolist() == [300.0, 150.0, 200.0]


# ---------------------------------------------------------------- grid


def test_conversions_and_bounds() -> None:
    ws = Workspace.from_bounds((0, -150, 0), (600, 150, 150), cell_mm=4.0)
    assert ws.shape == (150, 75, 38)
    assert ws.origin_mm.tolist() == [2.0, -148.0, 2.0]
    assert ws.lo_mm.tolist() == [0.0, -150.0, 0.0]
    cells = np.array([[0, 0, 0], [149, 74, 37], [10, 20, 30]])
    assert (ws.cell_of(ws.centre_mm(cells)) == cells).all()
    assert ws.cell_tuple((3.9, -146.1, 0.1)) == (0, 0, 0)
    assert ws.cell_tuple((4.0, -146.0, 4.0)) == (1, 1, 1)  # faces go to the upper cell
    assert ws.in_grid(np.array([[0, 0, 0], [150, 0, 0], [0, -1, 0]])).tolist() == [
        True,
        False,
        False,
    ]
    with pytest.raises(ValueError, match="cell_mm"):
        Workspace.from_bounds((0, 0, 0), (1, 1, 1), cell_mm=0.0)
    with pytest.raises(ValueError, match="inflation_mm"):
        Workspace((0, 0, 0), 1.0, (2, 2, 2), inflation_mm=-1.0)


def test_belt_and_its_inflation() -> None:
    ws = Workspace.from_bounds((0, 0, -8), (40, 40, 60), cell_mm=4.0, inflation_mm=6.0)
    ws.mark_belt()
    z = ws.origin_mm[2] + np.arange(ws.shape[2]) * ws.cell_mm  # -6, -2, 2, 6, 10, ...
    assert (ws.raw[:, :, z <= 0].all()) and not ws.raw[:, :, z > 0].any()
    assert (ws.occupied[:, :, z <= 6].all()) and not ws.occupied[:, :, z > 6].any()
    assert ws.blocked_by((0, 0, 0)) == "belt"


def test_box_inflation_is_exact() -> None:
    ws = Workspace.from_bounds((0, 0, 0), (80, 60, 40), cell_mm=2.0, inflation_mm=5.0)
    lo, hi = np.array([20.0, 15.0, 10.0]), np.array([40.0, 30.0, 20.0])
    ws.mark_box(lo, hi, name="guard")
    c = centres(ws)
    excess = np.maximum(np.maximum(lo - c, c - hi), 0.0)
    dist = np.linalg.norm(excess, axis=-1)
    assert (ws.raw == (dist == 0.0)).all()
    assert (ws.occupied == (dist <= 5.0)).all()
    assert ws.blocked_by(ws.cell_tuple((30, 20, 15))) == "guard"


def test_implicit_fill_and_inflation_radius() -> None:
    cell, r, inflation = 2.0, 8.0, 5.0
    ws = Workspace.from_bounds((0, 0, 0), (40, 40, 40), cell_mm=cell, inflation_mm=inflation)
    centre = np.array([20.3, 19.1, 20.7])
    ws.mark_implicit(sphere(centre, r), centre - r, centre + r, name="ball")
    c = centres(ws)
    d = np.linalg.norm(c - centre, axis=-1)
    assert (ws.raw == (d <= r)).all()  # cells whose centre is inside
    # inflated: exactly the cells whose centre is within `inflation` of an inside cell's cube
    inside = c[ws.raw]
    flat = c.reshape(-1, 3)
    gap = np.maximum(np.abs(flat[:, None, :] - inside[None, :, :]) - cell / 2, 0.0)
    nearest = np.sqrt((gap**2).sum(axis=-1)).min(axis=1)
    assert (ws.occupied.reshape(-1) == (nearest <= inflation + 1e-9)).all()
    # so, in physical terms: everything within the inflation of the ball is blocked, and
    # nothing beyond it by more than the cubes' overhang (half a cell diagonal)
    assert ws.occupied[d <= r + inflation].all()
    assert not ws.occupied[d > r + inflation + math.sqrt(3) * cell / 2].any()


def test_inflation_by_cubes_on_a_single_cell() -> None:
    ws = Workspace.from_bounds((0, 0, 0), (40, 40, 40), cell_mm=4.0, inflation_mm=5.0)
    solid = np.zeros((1, 1, 1), dtype=bool)
    solid[0, 0, 0] = True
    ws.mark_solid(solid, (5, 5, 5))
    # the cube of cell (5, 5, 5) is 2 mm from axis neighbours' centres, 2.83 mm from face
    # diagonals', 3.46 mm from corner diagonals', 6 mm from two cells away: 5 mm blocks 3^3
    expected = np.zeros(ws.shape, dtype=bool)
    expected[4:7, 4:7, 4:7] = True
    assert (ws.occupied == expected).all()
    assert ws.raw.sum() == 1


def test_implicit_fill_crossing_the_grid_edge() -> None:
    ws = Workspace.from_bounds((0, 0, 0), (40, 40, 40), cell_mm=4.0, inflation_mm=4.0)
    centre = np.array([2.0, 20.0, 20.0])
    ws.mark_implicit(sphere(centre, 10.0), centre - 10, centre + 10)
    c = centres(ws)
    d = np.linalg.norm(c - centre, axis=-1)
    assert (ws.raw == (d <= 10.0)).all()


def ellipsoid_top_samples(
    centre: np.ndarray, axes: np.ndarray, n: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    pts = centre + u * axes
    normals = u / axes
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return pts, normals


def test_point_cloud_columns_fill() -> None:
    centre, axes = np.array([40.0, 40.0, 15.0]), np.array([30.0, 20.0, 15.0])
    ws = Workspace.from_bounds((0, 0, 0), (80, 80, 50), cell_mm=2.0, inflation_mm=0.0)
    pts, _ = ellipsoid_top_samples(centre, axes, 40000, 1)
    top = pts[pts[:, 2] >= centre[2]]  # what cameras above the belt see
    ws.mark_point_cloud(top, fill="columns", name="tuber")
    c = centres(ws)
    q = (c[..., :2] - centre[:2]) / axes[:2]
    rho2 = (q**2).sum(axis=-1)
    height = centre[2] + axes[2] * np.sqrt(np.clip(1 - rho2, 0, None))
    model = (rho2 <= 1) & (c[..., 2] <= height)  # the ellipsoid as a column solid
    assert ws.raw[model].all()  # conservative: nothing of the solid is left out
    # and no more than the highest point of the surface over each column's square
    nearest = np.clip(centre[:2], c[..., :2] - ws.cell_mm / 2, c[..., :2] + ws.cell_mm / 2)
    rho2_max = (((nearest - centre[:2]) / axes[:2]) ** 2).sum(axis=-1)
    height_max = centre[2] + axes[2] * np.sqrt(np.clip(1 - rho2_max, 0, None))
    bound = (rho2_max <= 1) & (c[..., 2] <= height_max + 1e-9)
    assert not (ws.raw & ~bound).any()
    assert ws.blocked_by(ws.cell_tuple(centre)) == "tuber"


def test_point_cloud_columns_fill_sparse_samples_has_no_holes() -> None:
    centre, axes = np.array([40.0, 40.0, 15.0]), np.array([30.0, 20.0, 15.0])
    ws = Workspace.from_bounds((0, 0, 0), (80, 80, 50), cell_mm=2.0)
    pts, _ = ellipsoid_top_samples(centre, axes, 1500, 2)  # fewer samples than columns
    ws.mark_point_cloud(pts[pts[:, 2] >= centre[2]], fill="columns")
    c = centres(ws)
    q = (c[..., :2] - centre[:2]) / axes[:2]
    core = (q**2).sum(axis=-1) <= 0.8**2
    low = c[..., 2] <= 10.0
    assert ws.raw[core & low].all()  # every column inside the footprint is filled


def test_point_cloud_closed_fill_with_normals() -> None:
    centre, axes = np.array([40.3, 39.2, 30.1]), np.array([25.0, 18.0, 14.0])
    ws = Workspace.from_bounds((0, 0, 0), (80, 80, 60), cell_mm=2.0, inflation_mm=3.0)
    pts, normals = ellipsoid_top_samples(centre, axes, 60000, 3)
    ws.mark_point_cloud(pts, normals, fill="closed")
    c = centres(ws)
    rho = np.sqrt((((c - centre) / axes) ** 2).sum(axis=-1))
    truth = rho <= 1.0
    wrong = ws.raw != truth
    assert wrong.mean() < 0.005
    assert not wrong[np.abs(rho - 1.0) > 0.15].any()  # errors only next to the surface
    with pytest.raises(ValueError, match="normals"):
        ws.mark_point_cloud(pts, fill="closed")


def test_owner_names_and_crop() -> None:
    ws = Workspace.from_bounds((0, 0, 0), (100, 40, 40), cell_mm=4.0, inflation_mm=4.0)
    ws.mark_box((10, 10, 0), (20, 20, 20), name="object 1")
    ws.mark_box((22, 10, 0), (30, 20, 20), name="object 2")
    # a cell inside object 2 that object 1's clearance reached first still names object 2
    assert ws.blocked_by(ws.cell_tuple((23, 15, 10))) == "object 2"
    assert ws.blocked_by(ws.cell_tuple((60, 15, 10))) == "free"
    sub, offset = ws.crop_around((2, 2, 2), (8, 4, 3), margin_cells=1)
    assert offset.tolist() == [1, 1, 1]
    assert sub.shape == (9, 5, 4)
    assert np.allclose(sub.centre_mm([0, 0, 0]), ws.centre_mm(offset))
    assert (sub.occupied == ws.occupied[1:10, 1:6, 1:5]).all()


def test_outside_reach_blocks_without_inflation() -> None:
    ws = Workspace.from_bounds((0, 0, 0), (40, 40, 40), cell_mm=4.0, inflation_mm=8.0)
    ws.mark_outside((0, 0, 0), (30, 40, 40))
    c = centres(ws)
    assert (ws.occupied == (c[..., 0] > 30)).all()
    assert (ws.limits == ws.occupied).all() and not ws.raw.any()
