"""Ground-truth objects of the simulated plant: tubers with their defects.

A tuber is a star-shaped deformed ellipsoid. In its body frame (origin at the
centre, mm) the surface along the unit direction ``d`` is at radius

    R(d) = R_ell(d) * (1 + delta(d)) + sum_i h_i * exp(-(arc_i(d))^2 / (2 sigma_i^2))

where ``R_ell(d) = 1 / sqrt((dx/a)^2 + (dy/b)^2 + (dz/c)^2)`` is the ellipsoid
radius, ``delta`` a smooth low-order deformation (a few %), and each 3D defect
(dent ``h < 0``, bump ``h > 0``) a Gaussian of height ``h_i`` whose width follows
its radius (``arc_i`` is the arc length on the surface from the defect centre, mm).
A point ``q`` is inside iff ``|q| <= R(q / |q|)``.

The body frame is turned by ``yaw_deg`` about Z and placed with its centre at
``centre_b_mm`` in the object's belt frame B, resting on the belt (lowest point at
z = 0). Ground truth lives here and in the scoring of a simulation run only: the
controller never imports this module's data, it sees CAN frames and images.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

Vec3 = tuple[float, float, float]
FloatArray = NDArray[np.float64]

COLOUR_CLASSES = ("dark_spot", "greening")
SHAPE_CLASSES = ("dent", "bump")


@dataclass(frozen=True)
class DefectSpec:
    """A defect in the tuber's body frame.

    Attributes:
        defect_class: ``dark_spot`` / ``greening`` (colour only) or ``dent`` /
            ``bump`` (3D, with colour change too for a dent).
        direction: unit vector from the body centre to the defect centre.
        radius_mm: radius of the affected disc on the surface (diameter 2-15 mm).
        height_mm: radial height of the 3D change (dent < 0, bump > 0, 0 for colour).
    """

    defect_class: str
    direction: Vec3
    radius_mm: float
    height_mm: float = 0.0

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        # Pickled by its constructor: the compiled build's frozen dataclasses cannot
        # be restored field by field (the camera renderer's workers get specs).
        return (DefectSpec, (self.defect_class, self.direction, self.radius_mm, self.height_mm))


@dataclass(frozen=True)
class TuberSpec:
    """One object on the belt with its ground truth.

    Attributes:
        object_index: order of the object on the belt (0, 1, ...).
        semi_axes_mm: (a, b, c) before deformation, a along the length.
        deform: coefficients of the low-order deformation ``delta``.
        yaw_deg: rotation of the body about Z.
        y_mm: lateral position of the centre on the belt (M frame Y).
        gap_before_mm: free belt between this object's leading edge and the
            previous object's trailing edge (the first: from the light barrier).
        defects: the defects.
        texture_seed: seed of the skin texture of the renderer.
    """

    object_index: int
    semi_axes_mm: Vec3
    deform: tuple[float, ...]
    yaw_deg: float
    y_mm: float
    gap_before_mm: float
    defects: tuple[DefectSpec, ...]
    texture_seed: int
    _cache: dict[Any, Any] = field(
        default_factory=dict, init=False, repr=False, compare=False, hash=False
    )

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        # Pickled by its constructor (see DefectSpec.__reduce__); the cache is rebuilt.
        return (
            TuberSpec,
            (
                self.object_index,
                self.semi_axes_mm,
                self.deform,
                self.yaw_deg,
                self.y_mm,
                self.gap_before_mm,
                self.defects,
                self.texture_seed,
            ),
        )

    """The dense surface samplings below, computed once per object (see there)."""

    # --- geometry in the body frame -------------------------------------------------

    def radius_body(self, directions: FloatArray) -> FloatArray:
        """Surface radius (mm) along unit ``directions`` (N, 3) of the body frame."""
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        a, b, c = self.semi_axes_mm
        r_ell = 1.0 / np.sqrt((d[:, 0] / a) ** 2 + (d[:, 1] / b) ** 2 + (d[:, 2] / c) ** 2)
        k = self.deform
        phi = np.arctan2(d[:, 1], d[:, 0])
        delta = (
            k[0] * d[:, 0] * d[:, 2]
            + k[1] * d[:, 0] ** 3
            + k[2] * np.cos(3.0 * phi + k[3]) * (1.0 - d[:, 2] ** 2)
            + k[4] * d[:, 1] * d[:, 2]
        )
        r = r_ell * (1.0 + delta)
        for dfc in self.defects:
            if dfc.height_mm == 0.0:
                continue
            cosang = np.clip(d @ np.asarray(dfc.direction), -1.0, 1.0)
            arc = np.arccos(cosang) * self._nominal_radius(dfc)
            sigma = dfc.radius_mm / 2.0
            r = r + dfc.height_mm * np.exp(-(arc**2) / (2.0 * sigma**2))
        return np.asarray(r, dtype=np.float64)

    def _nominal_radius(self, dfc: DefectSpec) -> float:
        d = np.asarray(dfc.direction)
        a, b, c = self.semi_axes_mm
        return float(1.0 / math.sqrt((d[0] / a) ** 2 + (d[1] / b) ** 2 + (d[2] / c) ** 2))

    def inside_body(self, points: FloatArray) -> NDArray[np.bool_]:
        """True where body-frame points (N, 3, mm) are inside the tuber."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = np.linalg.norm(p, axis=1)
        safe = np.where(n > 1e-9, n, 1.0)
        d = p / safe[:, None]
        d[n <= 1e-9] = (0.0, 0.0, 1.0)
        return np.asarray(n <= self.radius_body(d))

    def surface_body(self, directions: FloatArray) -> FloatArray:
        """Surface points (N, 3, mm, body frame) along unit ``directions``."""
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        return d * self.radius_body(d)[:, None]

    def normal_body(self, directions: FloatArray, eps: float = 1e-3) -> FloatArray:
        """Outward unit normals of the surface at ``directions`` (numerical gradient)."""
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        p = self.surface_body(d)
        # Two tangents from perturbing the direction.
        ref = np.where(np.abs(d[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
        t1 = np.cross(d, ref)
        t1 /= np.linalg.norm(t1, axis=1)[:, None]
        t2 = np.cross(d, t1)

        def surf(dd: FloatArray) -> FloatArray:
            dd = dd / np.linalg.norm(dd, axis=1)[:, None]
            return self.surface_body(dd)

        du = surf(d + eps * t1) - p
        dv = surf(d + eps * t2) - p
        n = np.cross(du, dv)
        n /= np.linalg.norm(n, axis=1)[:, None]
        flip = np.sum(n * d, axis=1) < 0
        n[flip] *= -1.0
        return n

    # --- placement in the object's belt frame B ------------------------------------

    @property
    def rotation(self) -> FloatArray:
        """Rotation body -> belt frame (about Z by ``yaw_deg``)."""
        t = math.radians(self.yaw_deg)
        c, s = math.cos(t), math.sin(t)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    # The spec is immutable, so the dense surface samplings below are computed once per
    # object and kept in ``_cache`` (the plant, the oracle and the scoring all ask
    # again); callers get copies. The field is left out of equality and hashing. (A
    # ``functools.cached_property`` would need an instance dict, which the compiled
    # class of :mod:`drivers.native` has not: it recomputed on every call there.)

    def extent_body_in_b(self) -> tuple[FloatArray, FloatArray]:
        """(min, max) corners (mm) of the rotated body about its centre."""
        cached = self._cache.get("extent")
        if cached is None:
            pts = self.surface_body(sphere_directions(2000)) @ self.rotation.T
            cached = self._cache["extent"] = (pts.min(axis=0), pts.max(axis=0))
        return cached[0].copy(), cached[1].copy()

    def centre_b(self, beam_height_mm: float) -> FloatArray:
        """Centre of the tuber in its belt frame B.

        B's origin is where the leading edge met the light barrier, a horizontal beam
        across the belt at ``beam_height_mm`` above it: the frontmost surface point at
        that height is at x = 0.
        """
        key = ("centre", beam_height_mm)
        cached = self._cache.get(key)
        if cached is None:
            z_c = self.resting_height()
            front = self.front_at_height(beam_height_mm - z_c)
            cached = self._cache[key] = np.array([-front, self.y_mm, z_c])
        return np.array(cached)

    def resting_height(self) -> float:
        """Height (mm) of the centre above the belt when the lowest point touches it."""
        lo, _ = self.extent_body_in_b()
        return float(-lo[2])

    def front_at_height(self, z_rel_mm: float) -> float:
        """Largest x (mm, rotated body about its centre) of the slice at height z_rel."""
        pts = self.surface_body(sphere_directions(6000)) @ self.rotation.T
        band = np.abs(pts[:, 2] - z_rel_mm) < 1.5
        if not np.any(band):
            return float(pts[:, 0].max())
        return float(pts[band, 0].max())

    def length_at_height(self, z_rel_mm: float) -> float:
        """Length (mm) along X of the slice at ``z_rel_mm`` above the centre."""
        pts = self.surface_body(sphere_directions(6000)) @ self.rotation.T
        band = np.abs(pts[:, 2] - z_rel_mm) < 1.5
        sel = pts[band] if np.any(band) else pts
        return float(sel[:, 0].max() - sel[:, 0].min())

    def defects_in_b(
        self, beam_height_mm: float
    ) -> list[tuple[DefectSpec, FloatArray, FloatArray]]:
        """Each defect with its surface centre and outward normal in B (mm)."""
        key = ("defects", beam_height_mm)
        cached: list[tuple[DefectSpec, FloatArray, FloatArray]] | None = self._cache.get(key)
        if cached is None:
            centre = self.centre_b(beam_height_mm)
            rot = self.rotation
            cached = []
            for dfc in self.defects:
                d = np.asarray([dfc.direction])
                p = self.surface_body(d)[0] @ rot.T + centre
                n = self.normal_body(d)[0] @ rot.T
                cached.append((dfc, p, n))
            self._cache[key] = cached
        return [(dfc, p.copy(), n.copy()) for dfc, p, n in cached]

    def inside_b(self, points_b: FloatArray, beam_height_mm: float) -> NDArray[np.bool_]:
        """True where points in B (N, 3, mm) are inside the tuber."""
        centre = self.centre_b(beam_height_mm)
        body = (np.asarray(points_b, dtype=np.float64).reshape(-1, 3) - centre) @ self.rotation
        return self.inside_body(body)


@functools.lru_cache(maxsize=8)
def sphere_directions(n: int) -> FloatArray:
    """``n`` unit vectors spread evenly over the sphere (Fibonacci lattice).

    Cached and read-only: the same few sizes are asked for again and again.
    """
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = math.pi * (1.0 + math.sqrt(5.0)) * i
    dirs = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    dirs.flags.writeable = False
    return dirs


@dataclass(frozen=True)
class ProductRange:
    """Size range of a product (from the recipe), mm."""

    length_mm: tuple[float, float] = (55.0, 90.0)
    width_mm: tuple[float, float] = (40.0, 60.0)
    height_mm: tuple[float, float] = (35.0, 50.0)


@dataclass(frozen=True)
class DefectMix:
    """How many defects of which kind a generated object carries."""

    mean_count: float = 1.5
    max_count: int = 4
    diameter_mm: tuple[float, float] = (3.0, 15.0)
    class_weights: tuple[tuple[str, float], ...] = (
        ("dark_spot", 0.35),
        ("greening", 0.2),
        ("dent", 0.3),
        ("bump", 0.15),
    )
    defect_free_fraction: float = 0.2


def generate_objects(
    rng: np.random.Generator,
    n: int,
    product: ProductRange,
    mix: DefectMix,
    gap_mm: tuple[float, float],
    lane_halfwidth_mm: float = 20.0,
) -> list[TuberSpec]:
    """``n`` seeded tubers in belt order with random sizes, shapes and defects.

    Defects are placed on the upper, camera-visible part of the surface (direction
    z component > 0.1) and kept apart so that no two overlap.
    """
    objects: list[TuberSpec] = []
    for i in range(n):
        a = rng.uniform(*product.length_mm) / 2.0
        b = rng.uniform(*product.width_mm) / 2.0
        c = min(rng.uniform(*product.height_mm) / 2.0, b)
        deform = (
            rng.uniform(-0.06, 0.06),
            rng.uniform(-0.04, 0.04),
            rng.uniform(-0.03, 0.03),
            rng.uniform(0.0, 2.0 * math.pi),
            rng.uniform(-0.04, 0.04),
        )
        defects: list[DefectSpec] = []
        if rng.uniform() >= mix.defect_free_fraction:
            count = int(min(mix.max_count, max(1, rng.poisson(mix.mean_count))))
            names = [name for name, _ in mix.class_weights]
            weights = np.array([w for _, w in mix.class_weights])
            weights = weights / weights.sum()
            tries = 0
            while len(defects) < count and tries < 200:
                tries += 1
                v = rng.normal(size=3)
                v /= np.linalg.norm(v)
                if v[2] < 0.1:
                    continue
                dia = rng.uniform(*mix.diameter_mm)
                radius = dia / 2.0
                rough = min(a, b, c)
                if any(
                    math.acos(float(np.clip(np.dot(v, o.direction), -1, 1))) * rough
                    < radius + o.radius_mm + 4.0
                    for o in defects
                ):
                    continue
                cls = str(rng.choice(names, p=weights))
                if cls == "dent":
                    height = -rng.uniform(0.25, 0.45) * radius
                elif cls == "bump":
                    height = rng.uniform(0.25, 0.45) * radius
                else:
                    height = 0.0
                defects.append(
                    DefectSpec(
                        cls, (float(v[0]), float(v[1]), float(v[2])), float(radius), float(height)
                    )
                )
        objects.append(
            TuberSpec(
                object_index=i,
                semi_axes_mm=(float(a), float(b), float(c)),
                deform=tuple(float(x) for x in deform),
                yaw_deg=float(rng.uniform(-25.0, 25.0)),
                y_mm=float(rng.uniform(-lane_halfwidth_mm, lane_halfwidth_mm)),
                gap_before_mm=float(rng.uniform(*gap_mm)),
                defects=tuple(defects),
                texture_seed=int(rng.integers(0, 2**31 - 1)),
            )
        )
    return objects
