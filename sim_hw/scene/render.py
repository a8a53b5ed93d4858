"""Rendering of capture bundles: a tuber on the moving belt seen by the rig.

Per exposure and camera every pixel ray is cast against the belt plane (z = 0) and the
tuber (a star-shaped surface, tabulated on a spherical grid of its body frame; first
hits by a coarse march at 1/4 resolution, refined per pixel by a secant search).

* Laser exposure (grey): ambient room light on the albedo plus each projector's 51x51
  dot grid, with the projector's shadows (a shadow map per projector), Lambert
  falloff, the skin's red reflectance.
* LED exposure (BGR): the LEDs (Lambert) plus ambient on the skin and belt albedo.
* Relief exposure (BGR, optional): the same without the raking LED.
* Skin texture (3D noise), colour defects (dark spot, greening, the bruise of a dent),
  3D defects (dents, bumps) from the tuber's own geometry, belt texture moving with
  the belt, optical blur and sensor noise.

The tuber's centre in M during an exposure is ``centre_b + travel * X`` with the travel
from the bundle's encoder counts, so the renderer and the pipeline agree exactly on
where the object was. Ground truth is returned apart from the bundle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from controller.vision.bundle import BundleMeta, CaptureBundle
from controller.vision.surface import RadialSurface, grid_directions, sample_grid
from sim_hw.objects import TuberSpec
from sim_hw.scene.rig import CameraRig, Projector

FloatArray = NDArray[np.float64]

GRID_ROWS = 320
GRID_COLS = 640
SKIN_BGR = np.array([0.40, 0.60, 0.76])
PALETTES: dict[str, NDArray[np.float64]] = {
    "potato": SKIN_BGR,
    "apple": np.array([0.16, 0.24, 0.70]),
}
BELT_GREY = 0.11
DEFECT_COLOURS: dict[str, tuple[tuple[float, float, float], float]] = {
    # class: (target BGR, blend strength)
    "dark_spot": ((0.07, 0.10, 0.15), 0.9),
    "greening": ((0.30, 0.60, 0.40), 0.85),
    "dent": ((0.40, 0.33, 0.44), 0.7),
}
SENSOR_NOISE_DN = 1.5
PSF_SIGMA_PX = 0.7
BELT_TEXEL_MM = 0.5
BELT_TEXTURE_SIZE = 512


@dataclass(frozen=True)
class GtDefect:
    """A true defect in the object's belt frame B.

    Attributes:
        defect_class: class name.
        centre_b: surface point at the defect's centre, B, mm.
        normal_b: outward unit normal there.
        radius_mm: radius of the affected disc on the surface.
        area_mm2: area of that disc on the true surface.
    """

    defect_class: str
    centre_b: tuple[float, float, float]
    normal_b: tuple[float, float, float]
    radius_mm: float
    area_mm2: float


@dataclass(frozen=True)
class GroundTruth:
    """What the scene really was, for scoring only (never given to the pipeline)."""

    object_id: int
    tuber: TuberSpec
    beam_height_mm: float
    centre_b: tuple[float, float, float]
    defects: tuple[GtDefect, ...]
    pattern_travel_mm: float
    led_travel_mm: float

    def surface_distance(self, points_b: FloatArray) -> FloatArray:
        """Unsigned distance (mm) of B points to the true surface.

        Radial distance in the body frame times the cosine between the radial
        direction and the surface normal (first-order distance to the surface).
        """
        p = np.asarray(points_b, np.float64).reshape(-1, 3) - np.asarray(self.centre_b)
        q = p @ self.tuber.rotation
        n = np.linalg.norm(q, axis=1)
        d = q / np.maximum(n, 1e-9)[:, None]
        r = self.tuber.radius_body(d)
        nb = self.tuber.normal_body(d)
        cos = np.abs(np.sum(nb * d, axis=1))
        return np.asarray(np.abs(n - r) * cos, dtype=np.float64)

    def true_surface_points(self, n: int = 4000) -> FloatArray:
        """``n`` points of the true surface in B (mm), evenly over directions."""
        i = np.arange(n) + 0.5
        z = 1.0 - 2.0 * i / n
        rr = np.sqrt(1.0 - z * z)
        phi = math.pi * (1.0 + math.sqrt(5.0)) * i
        d = np.stack([rr * np.cos(phi), rr * np.sin(phi), z], axis=1)
        return np.asarray(
            self.tuber.surface_body(d) @ self.tuber.rotation.T + np.asarray(self.centre_b)
        )


class TuberModel:
    """A tuber tabulated for rendering: radius, normals and albedo on a spherical grid
    of its body frame."""

    def __init__(self, tuber: TuberSpec, beam_height_mm: float, palette: str = "potato") -> None:
        self.tuber = tuber
        self.skin = PALETTES.get(palette, SKIN_BGR)
        self.centre_b = tuber.centre_b(beam_height_mm)
        self.rot = tuber.rotation
        dirs = grid_directions(GRID_ROWS, GRID_COLS)
        flat = dirs.reshape(-1, 3)
        radius = tuber.radius_body(flat).reshape(GRID_ROWS, GRID_COLS)
        self.surface = RadialSurface(radius.astype(np.float32))
        self.normals = self.surface.normals()
        self.albedo, self.labels = self._albedo(flat)

    def _albedo(self, flat: FloatArray) -> tuple[NDArray[np.float32], NDArray[np.int16]]:
        rng = np.random.default_rng(self.tuber.texture_seed)
        pts = flat * self.surface.radius.reshape(-1, 1).astype(np.float64)
        # Mottling: random 3D plane waves, wavelengths 5-30 mm.
        mott = np.zeros(flat.shape[0])
        for _ in range(14):
            k = rng.normal(size=3)
            k /= np.linalg.norm(k)
            lam = rng.uniform(5.0, 30.0)
            mott += np.cos(pts @ k * (2 * math.pi / lam) + rng.uniform(0, 2 * math.pi))
        mott *= 0.055 / math.sqrt(14 / 2)
        grain = rng.normal(0.0, 1.0, (GRID_ROWS, GRID_COLS)).astype(np.float32)
        grain = cv2.GaussianBlur(grain, (0, 0), 0.8).reshape(-1) * 0.06
        tint = rng.normal(0.0, 0.03, 3)
        base = self.skin * (1.0 + tint)
        shade = (1.0 + mott + grain)[:, None]
        albedo = base[None, :] * shade
        labels = np.full(flat.shape[0], -1, np.int16)
        for idx, dfc in enumerate(self.tuber.defects):
            d = np.asarray(dfc.direction)
            nominal = self.tuber._nominal_radius(dfc)
            arc = np.arccos(np.clip(flat @ d, -1.0, 1.0)) * nominal
            w = 1.0 / (1.0 + np.exp((arc - dfc.radius_mm) / 0.3))
            labels[w > 0.5] = idx
            if dfc.defect_class in DEFECT_COLOURS:
                target, strength = DEFECT_COLOURS[dfc.defect_class]
                # A little texture inside the spot too.
                tgt = np.asarray(target)[None, :] * (1.0 + 0.5 * (shade - 1.0))
                a = (w * strength)[:, None]
                albedo = albedo * (1.0 - a) + tgt * a
        return (
            albedo.reshape(GRID_ROWS, GRID_COLS, 3).astype(np.float32),
            labels.reshape(GRID_ROWS, GRID_COLS),
        )

    def ground_truth(
        self, object_id: int, beam_height_mm: float, pattern_mm: float, led_mm: float
    ) -> GroundTruth:
        defects = []
        cell_area = self._cell_areas()
        for idx, (dfc, p, n) in enumerate(self.tuber.defects_in_b(beam_height_mm)):
            area = float(cell_area[self.labels == idx].sum())
            defects.append(
                GtDefect(
                    dfc.defect_class,
                    (float(p[0]), float(p[1]), float(p[2])),
                    (float(n[0]), float(n[1]), float(n[2])),
                    float(dfc.radius_mm),
                    area,
                )
            )
        c = self.centre_b
        return GroundTruth(
            object_id,
            self.tuber,
            beam_height_mm,
            (float(c[0]), float(c[1]), float(c[2])),
            tuple(defects),
            pattern_mm,
            led_mm,
        )

    def _cell_areas(self) -> NDArray[np.float64]:
        p = self.surface.points()
        dth = np.gradient(p, axis=0)
        dph = (np.roll(p, -1, axis=1) - np.roll(p, 1, axis=1)) / 2.0
        return np.asarray(np.linalg.norm(np.cross(dth, dph), axis=2), dtype=np.float64)

    # --- ray casting --------------------------------------------------------------

    def cast(
        self, centre_m: FloatArray, rays: FloatArray, origin: FloatArray, stride: int = 4
    ) -> tuple[NDArray[np.bool_], FloatArray, FloatArray, FloatArray, FloatArray]:
        """Cast a (h, w, 3) block of M rays from ``origin`` against the tuber centred at
        ``centre_m``. Returns (hit mask, hit points M, normals M, albedo BGR, grid
        (col,row)) with the last four as (K, ...) arrays over the hit pixels."""
        h, w, _ = rays.shape
        o_b = (origin - centre_m) @ self.rot  # R^T (o - c)
        d_b = rays.reshape(-1, 3) @ self.rot
        o_all = np.broadcast_to(o_b, d_b.shape)
        # Coarse march at 1/stride resolution.
        lo = rays[::stride, ::stride].reshape(-1, 3) @ self.rot
        t_lo = self.surface.raycast(np.broadcast_to(o_b, lo.shape).copy(), lo, steps=40)
        hl, wl = rays[::stride, ::stride].shape[:2]
        t_lo_img = np.where(np.isfinite(t_lo), t_lo, np.inf).reshape(hl, wl).astype(np.float32)
        t_min = cv2.erode(t_lo_img, np.ones((3, 3), np.uint8), borderValue=np.inf)
        hint = np.repeat(np.repeat(t_min, stride, axis=0), stride, axis=1)[:h, :w]
        hint64 = np.where(np.isfinite(hint), hint, np.nan).astype(np.float64).reshape(-1)
        t = self.surface.raycast(o_all.copy(), d_b, t_hint=hint64)
        hit = np.isfinite(t)
        q = o_all[hit] + d_b[hit] * t[hit, None]
        nq = np.linalg.norm(q, axis=1)
        dq = q / nq[:, None]
        rows, cols = self.surface.shape
        from controller.vision.surface import direction_to_grid

        gc, gr = direction_to_grid(dq, rows, cols)
        nb = sample_grid(self.normals, gc, gr)
        nb /= np.maximum(np.linalg.norm(nb, axis=1), 1e-9)[:, None]
        alb = sample_grid(self.albedo, gc, gr)
        p_m = q @ self.rot.T + centre_m
        n_m = nb @ self.rot.T
        return hit.reshape(h, w), p_m, n_m, alb, np.stack([gc, gr], axis=1)


def _belt_texture(seed: int = 4242) -> NDArray[np.float32]:
    rng = np.random.default_rng(seed)
    n = BELT_TEXTURE_SIZE
    a = rng.normal(0.0, 1.0, (n, n)).astype(np.float32)
    big = np.tile(a, (3, 3))
    fine = cv2.GaussianBlur(big, (0, 0), 0.8)[n : 2 * n, n : 2 * n]
    coarse = cv2.GaussianBlur(big, (0, 0), 6.0)[n : 2 * n, n : 2 * n]
    tex = 1.0 + 0.45 * fine / fine.std() * 0.35 + 0.25 * coarse / coarse.std() * 0.35
    return np.asarray(np.clip(tex, 0.3, 2.0) * BELT_GREY, dtype=np.float32)


_BELT = _belt_texture()


def _dots(proj: Projector, p_m: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Dot intensity (0..1), projector (u, v) coordinates and distance to the projector."""
    x = p_m @ proj.r.T + proj.t
    z = np.maximum(x[:, 2], 1e-6)
    u = x[:, 0] / z
    v = x[:, 1] / z
    iu = np.round(u / proj.pitch)
    iv = np.round(v / proj.pitch)
    du = u - iu * proj.pitch
    dv = v - iv * proj.pitch
    inten = np.exp(-(du * du + dv * dv) / (2.0 * proj.sigma * proj.sigma))
    inten[(np.abs(iu) > proj.half) | (np.abs(iv) > proj.half)] = 0.0
    dist = np.linalg.norm(p_m - proj.centre_m, axis=1)
    return inten, np.stack([u, v], axis=1), dist


class _ShadowMap:
    """Distance from a projector to the tuber over a (u, v) grid of its rays."""

    def __init__(self, model: TuberModel, proj: Projector, centre_m: FloatArray) -> None:
        self.cell = proj.pitch / 8.0
        c = proj.r @ centre_m + proj.t
        span = (model.surface.r_max + 2.0) / max(c[2] - model.surface.r_max, 1.0)
        self.u0 = c[0] / c[2] - span
        self.v0 = c[1] / c[2] - span
        n = math.ceil(2 * span / self.cell) + 1
        us = self.u0 + np.arange(n) * self.cell
        vs = self.v0 + np.arange(n) * self.cell
        uu, vv = np.meshgrid(us, vs)
        rays_p = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
        rays_m = rays_p @ proj.r
        rays_m /= np.linalg.norm(rays_m, axis=-1, keepdims=True)
        hit, p_m, _, _, _ = model.cast(centre_m, rays_m, proj.centre_m, stride=4)
        dist = np.full(hit.shape, np.inf, np.float32)
        dist[hit] = np.linalg.norm(p_m - proj.centre_m, axis=1)
        self.depth = dist
        self.n = n

    def domain(self, uv: FloatArray) -> NDArray[np.bool_]:
        """True where projector coordinates fall inside the map (may be shadowed)."""
        hi = self.u0 + self.n * self.cell, self.v0 + self.n * self.cell
        return np.asarray(
            (uv[:, 0] >= self.u0) & (uv[:, 0] < hi[0]) & (uv[:, 1] >= self.v0) & (uv[:, 1] < hi[1])
        )

    def lit(self, uv: FloatArray, dist: FloatArray, cos_inc: FloatArray) -> NDArray[np.bool_]:
        iu = np.round((uv[:, 0] - self.u0) / self.cell).astype(np.int64)
        iv = np.round((uv[:, 1] - self.v0) / self.cell).astype(np.int64)
        inside = (iu >= 0) & (iu < self.n) & (iv >= 0) & (iv < self.n)
        occ = np.full(uv.shape[0], np.inf)
        occ[inside] = self.depth[iv[inside], iu[inside]]
        bias = 0.8 + 1.2 / np.maximum(cos_inc, 0.15)
        return np.asarray(dist <= occ + bias)


def render_views(
    model: TuberModel,
    rig: CameraRig,
    pattern_travel_mm: float,
    led_travel_mm: float,
    belt_s_pattern_mm: float,
    rng: np.random.Generator,
    relief_travel_mm: float | None = None,
) -> tuple[list[NDArray[np.uint8]], list[NDArray[np.uint8]], list[NDArray[np.uint8]]]:
    """Pattern (grey), LED (BGR) and, with ``relief_travel_mm``, relief (BGR) images
    of all cameras (the relief list is empty without it)."""
    out_imgs: dict[str, list[NDArray[np.uint8]]] = {"pattern": [], "led": [], "relief": []}
    exposures = [("pattern", pattern_travel_mm), ("led", led_travel_mm)]
    if relief_travel_mm is not None:
        exposures.append(("relief", relief_travel_mm))
    centre_pat = model.centre_b + np.array([pattern_travel_mm, 0.0, 0.0])
    shadows = [_ShadowMap(model, pr, centre_pat) for pr in rig.projectors]
    for ci, _cam in enumerate(rig.cameras):
        rays = rig.rays(ci)
        for kind, travel in exposures:
            centre = model.centre_b + np.array([travel, 0.0, 0.0])
            belt_s = belt_s_pattern_mm + (travel - pattern_travel_mm)
            img = _render_one(model, rig, ci, rays, centre, belt_s, kind, shadows)
            blurred = cv2.GaussianBlur(img, (0, 0), PSF_SIGMA_PX)
            noisy = blurred + rng.normal(0.0, SENSOR_NOISE_DN, img.shape).astype(np.float32)
            out_imgs[kind].append(np.clip(np.rint(noisy), 0, 255).astype(np.uint8))
    return out_imgs["pattern"], out_imgs["led"], out_imgs["relief"]


@dataclass
class _BeltCache:
    """Per-camera belt-plane terms that do not change between exposures."""

    tu: NDArray[np.float32]
    tv: NDArray[np.float32]
    led_shade: NDArray[np.float32]
    relief_shade: NDArray[np.float32]
    laser: list[NDArray[np.float32]]
    uv: list[FloatArray]
    dist: list[FloatArray]
    cos_inc: list[FloatArray]


_BELT_CACHE: dict[tuple[int, int], _BeltCache] = {}


def _belt_cache(rig: CameraRig, ci: int, rays: FloatArray) -> _BeltCache:
    key = (id(rig), ci)
    if key in _BELT_CACHE:
        return _BELT_CACHE[key]
    cam = rig.cameras[ci]
    h, w = rays.shape[:2]
    origin = cam.centre_m
    tb = -origin[2] / np.minimum(rays[..., 2], -1e-6)
    pb = (origin[None, None, :] + rays * tb[..., None]).reshape(-1, 3)
    normals = np.zeros_like(pb)
    normals[:, 2] = 1.0
    shade = np.full(pb.shape[0], rig.led_ambient)
    relief_shade = shade.copy()
    for led in rig.leds:
        lvec = led.position_m - pb
        lvec /= np.linalg.norm(lvec, axis=1)[:, None]
        term = led.weight * np.maximum(lvec[:, 2], 0.0)
        shade += term
        if not led.raking:
            relief_shade += term
    lasers, uvs, dists, coss = [], [], [], []
    for pr in rig.projectors:
        inten, puv, pdist = _dots(pr, pb)
        lvec = pr.centre_m - pb
        cos_inc = np.maximum(lvec[:, 2] / np.linalg.norm(lvec, axis=1), 0.0)
        lasers.append((inten * cos_inc).astype(np.float32).reshape(h, w))
        uvs.append(puv)
        dists.append(pdist)
        coss.append(cos_inc)
    cache = _BeltCache(
        (pb[:, 0] / BELT_TEXEL_MM).astype(np.float32).reshape(h, w),
        (pb[:, 1] / BELT_TEXEL_MM).astype(np.float32).reshape(h, w),
        shade.astype(np.float32).reshape(h, w),
        relief_shade.astype(np.float32).reshape(h, w),
        lasers,
        uvs,
        dists,
        coss,
    )
    if len(_BELT_CACHE) > 16:
        _BELT_CACHE.clear()
    _BELT_CACHE[key] = cache
    return cache


def _render_one(
    model: TuberModel,
    rig: CameraRig,
    ci: int,
    rays: FloatArray,
    centre_m: FloatArray,
    belt_s_mm: float,
    kind: str,
    shadows: list[_ShadowMap],
) -> NDArray[np.float32]:
    cam = rig.cameras[ci]
    h, w = rays.shape[:2]
    origin = cam.centre_m
    bc = _belt_cache(rig, ci, rays)
    belt_alb = cv2.remap(
        _BELT,
        bc.tu - np.float32(belt_s_mm / BELT_TEXEL_MM),
        bc.tv,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_WRAP,
    )
    # Window around the tuber.
    uv = cam.project(centre_m[None, :])[0]
    dist = float(np.linalg.norm(centre_m - origin))
    rad = cam.k[0, 0] * (model.surface.r_max + 2.0) / max(dist - model.surface.r_max, 1.0)
    x0 = max(int(uv[0] - rad * 1.1) - 4, 0)
    x1 = min(int(uv[0] + rad * 1.1) + 5, w)
    y0 = max(int(uv[1] - rad * 1.1) - 4, 0)
    y1 = min(int(uv[1] + rad * 1.1) + 5, h)
    hit = np.zeros((0, 0), bool)
    if x1 > x0 and y1 > y0:
        hit, p_m, n_m, alb, _ = model.cast(centre_m, rays[y0:y1, x0:x1], origin)
    if kind == "pattern":
        img = (rig.pattern_ambient * 0.985 * 255.0) * belt_alb
        red = belt_alb * np.float32(0.95 * rig.laser_power * 2.2 * 255.0)
        for k, sh in enumerate(shadows):
            term = red * bc.laser[k]
            m = sh.domain(bc.uv[k])
            if np.any(m):
                lit = sh.lit(bc.uv[k][m], bc.dist[k][m], bc.cos_inc[k][m])
                flat = term.reshape(-1)
                flat[np.flatnonzero(m)[~lit]] = 0.0
            img += term
        if hit.size and np.any(hit):
            grey = alb @ np.array([0.2, 0.3, 0.5])
            val = rig.pattern_ambient * grey
            for pr, sh in zip(rig.projectors, shadows, strict=True):
                inten, puv, pdist = _dots(pr, p_m)
                lvec = pr.centre_m - p_m
                lvec /= np.linalg.norm(lvec, axis=1)[:, None]
                cos_inc = np.maximum(np.sum(n_m * lvec, axis=1), 0.0)
                lit = sh.lit(puv, pdist, cos_inc)
                val += rig.laser_power * alb[:, 2] * cos_inc * inten * lit * 2.2
            win = img[y0:y1, x0:x1]
            win[hit] = (val * 255.0).astype(np.float32)
        return np.asarray(img, dtype=np.float32)
    tint = np.array([1.05, 1.0, 0.95], np.float32) * np.float32(1.25 * 255.0)
    belt_shade = bc.relief_shade if kind == "relief" else bc.led_shade
    img3 = (belt_alb * belt_shade)[..., None] * tint[None, None, :]
    if hit.size and np.any(hit):
        shade = np.full(p_m.shape[0], rig.led_ambient)
        for led in rig.leds:
            if led.raking and kind == "relief":
                continue
            lvec = led.position_m - p_m
            lvec /= np.linalg.norm(lvec, axis=1)[:, None]
            shade += led.weight * np.maximum(np.sum(n_m * lvec, axis=1), 0.0)
        win3 = img3[y0:y1, x0:x1]
        win3[hit] = (alb * shade[:, None] * (1.25 * 255.0)).astype(np.float32)
    return np.asarray(img3, dtype=np.float32)


def render_bundle(
    tuber: TuberSpec,
    object_id: int,
    s0_counts: int,
    pattern_counts: int,
    led_counts: int,
    counts_per_mm: float,
    rig: CameraRig,
    rng: np.random.Generator,
    *,
    beam_height_mm: float = 10.0,
    velocity_mm_s: float = 400.0,
    pattern_t_s: float = 0.0,
    recipe: str = "potato",
    relief_counts: int | None = None,
) -> tuple[CaptureBundle, GroundTruth]:
    """Render one capture bundle and its ground truth.

    Args:
        tuber: the object (its pose in its belt frame B follows from ``centre_b``).
        object_id: id written into meta.json.
        s0_counts: encoder latched at the light barrier.
        pattern_counts, led_counts: encoder at the laser and the LED exposure.
        counts_per_mm: encoder resolution.
        rig: cameras, projectors, lights.
        rng: source of sensor noise.
        beam_height_mm: light-barrier beam height above the belt (defines B's origin).
        velocity_mm_s: belt speed (meta only; the LED time follows from the counts).
        pattern_t_s: time stamp of the laser exposure (s).
        recipe: recipe name written into meta.json; ``apple...`` recipes get an
            apple's red skin, the others a potato's.
        relief_counts: encoder at the relief exposure (raking LED off); None: the
            bundle has no relief exposure.

    Returns:
        The bundle (images + meta) and the ground truth in B.
    """
    model = TuberModel(tuber, beam_height_mm, "apple" if recipe.startswith("apple") else "potato")
    pat_mm = (pattern_counts - s0_counts) / counts_per_mm
    led_mm = (led_counts - s0_counts) / counts_per_mm
    dt = (led_mm - pat_mm) / velocity_mm_s if velocity_mm_s > 0 else 1.0 / 49.0
    relief_mm = None if relief_counts is None else (relief_counts - s0_counts) / counts_per_mm
    relief_t_s = None
    if relief_mm is not None:
        relief_t_s = pattern_t_s + (
            (relief_mm - pat_mm) / velocity_mm_s if velocity_mm_s > 0 else 2.0 / 49.0
        )
    pats, leds, reliefs = render_views(
        model, rig, pat_mm, led_mm, pattern_counts / counts_per_mm, rng, relief_mm
    )
    meta = BundleMeta(
        object_id=object_id,
        recipe=recipe,
        counts_per_mm=counts_per_mm,
        s0_counts=s0_counts,
        pattern_counts=pattern_counts,
        led_counts=led_counts,
        pattern_t_s=pattern_t_s,
        led_t_s=pattern_t_s + dt,
        velocity_mm_s=velocity_mm_s,
        camera_count=len(rig.cameras),
        relief_counts=relief_counts,
        relief_t_s=relief_t_s,
    )
    gt = model.ground_truth(object_id, beam_height_mm, pat_mm, led_mm)
    return CaptureBundle(meta, tuple(pats), tuple(leds), tuple(reliefs)), gt


def render_scene(
    tuber: TuberSpec,
    object_id: int,
    rig: CameraRig,
    rng: np.random.Generator,
    velocity_mm_s: float = 400.0,
    counts_per_mm: float = 20.0,
    x_cam_mm: float = 50.0,
    beam_height_mm: float = 10.0,
    recipe: str = "potato",
    relief: bool = True,
) -> tuple[CaptureBundle, GroundTruth]:
    """Convenience: trigger the exposures when the tuber's centre is under the cameras.

    The laser exposure is at belt travel ``x_cam + half length`` after the latch
    (rounded to counts), the LED exposure 1/49 s later at ``velocity_mm_s``, and
    (``relief``) the relief exposure 1/49 s after that.
    """
    a = tuber.semi_axes_mm[0]
    s0 = int(rng.integers(1000, 10**6))
    pat = s0 + round((x_cam_mm + a + rng.uniform(-5.0, 5.0)) * counts_per_mm)
    step = round(velocity_mm_s / 49.0 * counts_per_mm)
    led = pat + step
    return render_bundle(
        tuber,
        object_id,
        s0,
        pat,
        led,
        counts_per_mm,
        rig,
        rng,
        beam_height_mm=beam_height_mm,
        velocity_mm_s=velocity_mm_s,
        recipe=recipe,
        relief_counts=led + step if relief else None,
    )
