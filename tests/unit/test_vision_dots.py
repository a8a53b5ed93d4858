"""Laser dots one by one: subpixel centres, left-right matching on the grid's period,
and the relief of a raised dot against its neighbours."""

from __future__ import annotations

import math

import numpy as np

from controller.vision.dots import (
    detect_dots,
    dot_relief,
    match_dots,
    relief_images,
)
from controller.vision.model3d import fit_surface
from controller.vision.pipeline import VisionPipeline, default_settings
from sim_hw.objects import DefectSpec, TuberSpec
from sim_hw.scene import CameraRig, render_scene

PITCH_PX = 15.0
SIGMA_PX = 2.4


def _dot_image(xs: np.ndarray, ys: np.ndarray, shape: tuple[int, int], seed: int = 0) -> np.ndarray:
    """Grey image of Gaussian dots (saturating at their cores) plus sensor noise."""
    h, w = shape
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.full((h, w), 40.0)
    for x, y in zip(xs, ys, strict=True):
        img += 300.0 * np.exp(-((gx - x) ** 2 + (gy - y) ** 2) / (2.0 * SIGMA_PX**2))
    img += np.random.default_rng(seed).normal(0.0, 1.5, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _grid(
    shift_x: float, shift_y: float, n: int = 6, jitter_px: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    i, j = np.meshgrid(np.arange(n), np.arange(n))
    rng = np.random.default_rng(7)
    jitter = rng.uniform(-jitter_px, jitter_px, (2, n, n))
    xs = 20.0 + i * PITCH_PX + shift_x + jitter[0]
    ys = 20.0 + j * PITCH_PX + shift_y + jitter[1]
    return xs.ravel(), ys.ravel()


def test_dot_centres_are_found_to_a_tenth_of_a_pixel() -> None:
    xs, ys = _grid(0.37, 0.81)
    img = _dot_image(xs, ys, (130, 130))
    cx, cy = detect_dots(img)
    assert cx.size == xs.size
    # Each true dot has a detection within 0.1 px.
    d = np.hypot(cx[None, :] - xs[:, None], cy[None, :] - ys[:, None]).min(axis=1)
    assert d.max() < 0.1, d.max()


def test_matching_takes_the_period_the_prior_points_to() -> None:
    xs, ys = _grid(0.0, 0.0, jitter_px=0.0)
    disp_true = 40.3
    lx, ly = xs + disp_true, ys
    rx, ry = xs, ys
    # The prior (SGBM's smoothed disparity) is off by 3 px: still the right period; a
    # prior one period off picks the neighbouring dot, as it must.
    d = match_dots(lx, ly, rx, ry, np.full(lx.size, disp_true - 3.0))
    assert np.allclose(d, disp_true)
    d_off = match_dots(lx, ly, rx, ry, np.full(lx.size, disp_true + PITCH_PX))
    assert np.all(np.isnan(d_off) | np.isclose(d_off, disp_true + PITCH_PX))
    # A right dot on another row is no match.
    d_row = match_dots(lx, ly, rx, ry + 2.0, np.full(lx.size, disp_true))
    assert np.all(np.isnan(d_row))


def _sphere_dots(radius: float, raise_mm: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Dots 7.5 mm apart on the top of a sphere resting on the belt, one raised."""
    c = np.array([-40.0, 0.0, radius])
    g = np.arange(-3, 4) * 7.5
    gx, gy = np.meshgrid(g, g)
    gx, gy = gx.ravel(), gy.ravel()
    top = np.stack([gx, gy, np.sqrt(radius**2 - gx**2 - gy**2)], axis=1)
    pts = c + top
    centre = int(np.argmin(gx**2 + gy**2))
    pts[centre] += raise_mm * top[centre] / np.linalg.norm(top[centre])
    # The closed surface (for the normals) from a dense cloud of the same sphere.
    rng = np.random.default_rng(3)
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    d = d[d[:, 2] > -0.2]
    cloud = c + radius * d
    return pts, cloud, centre


def test_a_raised_dot_stands_out_from_its_neighbours() -> None:
    pts, cloud, centre = _sphere_dots(35.0, 1.2)
    model = fit_surface(cloud)
    # Pixel positions only order the dots; they are not used for the relief.
    lx, ly = (pts[:, 0] + 100.0) * 2.0, (pts[:, 1] + 50.0) * 2.0
    rel = dot_relief(lx, ly, np.full(len(pts), 50.0), pts, model)
    assert math.isclose(float(rel.relief_mm[centre]), 1.2, abs_tol=0.1)
    others = np.delete(rel.relief_mm, centre)
    others = others[np.isfinite(others)]
    assert others.size >= 8
    # The sphere's own curvature is fitted, not relief (the raised dot is outweighed
    # in its neighbours' fits).
    assert np.abs(others).max() < 0.35
    # Spread onto the window: the relief peaks at the dot, and only there.
    mm, z, cover = relief_images(rel, (200, 240))
    iy, ix = round(float(ly[centre])), round(float(lx[centre]))
    assert math.isclose(float(mm[iy, ix]), float(rel.relief_mm[centre]), abs_tol=0.05)
    assert np.unravel_index(int(np.argmax(z)), z.shape) == (iy, ix)
    assert float(z[iy, ix]) > 3.0
    far = np.hypot(*np.mgrid[0:200, 0:240] - np.array([iy, ix])[:, None, None]) > 12.0
    assert float(np.abs(mm[far]).max()) < 0.05
    # Every dot with a relief covers its own pixel; far from all dots nothing does.
    fin = np.isfinite(rel.relief_mm)
    dy = np.rint(ly[fin]).astype(int)
    dx = np.rint(lx[fin]).astype(int)
    assert np.allclose(cover[dy, dx], 1.0, atol=0.02)
    assert float(cover[5, 5]) < 0.01


def test_rendered_dots_are_finer_than_stereo_and_show_a_bump() -> None:
    # A rendered tuber with one large bump on top: the dots triangulated one by one lie
    # far closer to the true surface than the SGBM points, and the dot on the bump
    # stands out from the skin's dots by its relief.
    rig = CameraRig.default()
    # On top, placed so that a dot of each module falls ~2 mm from its centre.
    bump = DefectSpec("bump", (0.15, -0.1, float(np.sqrt(1 - 0.15**2 - 0.1**2))), 6.5, 2.6)
    tuber = TuberSpec(
        object_index=0,
        semi_axes_mm=(38.0, 28.0, 21.0),
        deform=(0.02, 0.0, 0.01, 0.5, 0.0),
        yaw_deg=8.0,
        y_mm=-3.0,
        gap_before_mm=40.0,
        defects=(bump,),
        texture_seed=21,
    )
    bundle, gt = render_scene(tuber, 1, rig, np.random.default_rng(21))
    pipe = VisionPipeline(rig.calibration, default_settings("svm"), None, load_model=False)
    an = pipe.analyse(bundle)
    assert len(an.dots) == 2
    dot_err = np.concatenate([gt.surface_distance(d.points_b) for d in an.dots])
    stereo_err = gt.surface_distance(an.points_b)
    assert dot_err.size > 100
    assert float(np.median(dot_err)) < 0.15
    assert float(np.median(dot_err)) < 0.5 * float(np.median(stereo_err))
    centre = np.asarray(gt.defects[0].centre_b)
    for d in an.dots:
        fin = np.isfinite(d.relief_mm)
        dist = np.linalg.norm(d.points_b - centre, axis=1)
        on_bump = fin & (dist < 3.0)
        skin = fin & (dist > 12.0)
        assert np.any(on_bump)
        # The bump's dot rises above the skin's relief spread several times over (its
        # true height there is ~2.1 mm).
        assert float(d.relief_mm[on_bump].max()) > 1.2
        assert float(d.relief_mm[on_bump].max()) > 4.0 * d.spread_mm
        assert float(d.relief_mm[on_bump].max()) > np.percentile(d.relief_mm[skin], 99)
