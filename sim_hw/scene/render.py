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

Cost: the rays of all exposures are cast together (a coarse march and a secant
refinement), without the evaluations whose outcome is known (see the notes on ray
casting in :class:`TuberModel`); the skin albedo is computed only where
a camera sees it; belt and grid lookups avoid OpenCV's slow border path and worker
threads, and thin matrix products OpenBLAS's threads. Every value that reaches an
image is computed as by the straightforward code (numpy's orders of summation, remap
and BLAS computing each point and each row on its own), so the bundles are the same
number for number. The sensor noise (12 M normal draws per bundle) is about a third
of what is left.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.cameras.bundle import BundleMeta, CaptureBundle
from drivers.cameras.model import CameraModel
from sim_hw.objects import TuberSpec
from sim_hw.scene.appearance import MONO_WEIGHTS_BGR, NOMINAL, Appearance
from sim_hw.scene.rig import CameraRig, Light, Projector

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
# The bounding ellipsoid of the ray caster lies at least this far outside the surface
# (more than the secant's 2e-3 mm tolerance).
BOUND_MARGIN_MM = 0.05
# Side (nodes) of the tiles in which the albedo grid is computed (GRID_ROWS and
# GRID_COLS are multiples of it), and their numbers.
_TILE = 16
_TILE_ROWS = GRID_ROWS // _TILE
_TILE_COLS = GRID_COLS // _TILE
# Colour defects are blended into the albedo up to this far beyond their disc (mm).
DEFECT_REACH_MM = 20.0
# Slack on the distances where a ray enters and leaves the bounding ellipsoid (mm).
_T_SLACK_MM = 1e-3
# Most points of one grid lookup (below OpenCV remap's limit, SHRT_MAX).
_LOOKUP_WIDTH = 32704
# Largest number of points a march evaluates at once.
_MARCH_BLOCK = 1 << 13
# Rows per BLAS call of a thin matrix product (below OpenBLAS's threading threshold).
_ROW_BLOCK = 16384
# Rays per secant search (a block's arrays stay in the processor's caches).
_SECANT_BLOCK = 1 << 15
# Side (pixels) of the image blocks in which belt pixels under a shadow map are sought.
_BLOCK_PX = 16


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


@dataclass(frozen=True)
class _Texture:
    """Random parameters of a tuber's skin texture.

    Attributes:
        waves: mottling plane waves (unit wave vector, 2 pi / wavelength, phase).
        grain: blurred fine grain of the grid nodes (rows * cols,), scaled.
        base: tinted skin colour (BGR).
        spots: colour defects in order: (blend weight of every grid node, target
            colour BGR, strength).
    """

    waves: tuple[tuple[FloatArray, float, float], ...]
    grain: NDArray[np.float32]
    base: FloatArray
    spots: tuple[tuple[FloatArray, FloatArray, float], ...]
    blotches: tuple[tuple[FloatArray, float, float], ...] = ()
    """The second style's cellular patches: (unit direction, angular radius (rad),
    darkening)."""


class TuberModel:
    """A tuber tabulated for rendering: radius, normals and albedo on a spherical grid
    of its body frame."""

    def __init__(
        self,
        tuber: TuberSpec,
        beam_height_mm: float,
        palette: str = "potato",
        appearance: Appearance = NOMINAL,
    ) -> None:
        self.tuber = tuber
        self.look = appearance
        self.skin = PALETTES.get(palette, SKIN_BGR)
        if appearance.skin_gain != 1.0 or appearance.skin_tint != (1.0, 1.0, 1.0):
            self.skin = self.skin * appearance.skin_gain * np.asarray(appearance.skin_tint)
        self.centre_b = tuber.centre_b(beam_height_mm)
        self.rot = tuber.rotation
        flat = _grid_directions_flat()
        radius = tuber.radius_body(flat).reshape(GRID_ROWS, GRID_COLS)
        self.radius: NDArray[np.float32] = radius.astype(np.float32)
        """Radius (mm) of the surface along each grid node's direction (rows, cols)."""
        self.r_max = float(self.radius.max())
        self.normals = _grid_normals(self.radius)
        self._texture, self.labels = self._draw_texture(flat)
        # The albedo is computed tile by tile where the cameras see the skin
        # (:meth:`albedo_at`); about half of it is never seen.
        self._albedo = np.zeros((GRID_ROWS * GRID_COLS, 3), np.float32)
        self._tile_done = np.zeros(_TILE_ROWS * _TILE_COLS, bool)
        self.bound_axes = self._bound_axes()

    @property
    def albedo(self) -> NDArray[np.float32]:
        """Skin albedo (rows, cols, 3, BGR) at the grid nodes (all of it)."""
        self._fill_tiles(np.flatnonzero(~self._tile_done))
        return self._albedo.reshape(GRID_ROWS, GRID_COLS, 3)

    def albedo_at(self, col: FloatArray, row: FloatArray) -> NDArray[np.float32]:
        """Bilinear albedo samples (N, 3, BGR) at fractional grid (col, row)."""
        # The nodes a sample can use: rows floor(row) .. floor(row) + 2 and the same
        # in col (one more each way than the two neighbours, for the float32
        # rounding of the coordinates): covered by the tiles of the first and last.
        r0 = np.floor(row).astype(np.int64)
        c0 = np.floor(col).astype(np.int64)
        tr = (r0 // _TILE, np.minimum(r0 + 2, GRID_ROWS - 1) // _TILE)
        tc = ((c0 % GRID_COLS) // _TILE, ((c0 + 2) % GRID_COLS) // _TILE)
        need = np.zeros(self._tile_done.shape, bool)
        for a in tr:
            for b in tc:
                need[a * _TILE_COLS + b] = True
        self._fill_tiles(np.flatnonzero(need & ~self._tile_done))
        return _lookup(self._albedo.reshape(GRID_ROWS, GRID_COLS, 3), col, row)

    def _fill_tiles(self, tiles: NDArray[np.int64]) -> None:
        """Compute the albedo of the grid tiles ``tiles`` (indices, row-major)."""
        if tiles.size == 0:
            return
        tr, tc = np.divmod(tiles, _TILE_COLS)
        rows = tr[:, None] * _TILE + np.arange(_TILE)
        cols = tc[:, None] * _TILE + np.arange(_TILE)
        nodes = (rows[:, :, None] * GRID_COLS + cols[:, None, :]).reshape(-1)
        self._albedo[nodes] = self._skin_albedo(nodes)
        self._tile_done[tiles] = True

    def _draw_texture(self, flat: FloatArray) -> tuple[_Texture, NDArray[np.int16]]:
        """The skin texture's random parameters (from the tuber's texture seed) and the
        defect labels of the grid nodes (-1: none)."""
        rng = np.random.default_rng(self.tuber.texture_seed)
        # Mottling: random 3D plane waves, wavelengths 5-30 mm.
        waves = []
        for _ in range(14):
            k = rng.normal(size=3)
            k /= np.linalg.norm(k)
            lam = rng.uniform(5.0, 30.0)
            waves.append((k, 2 * math.pi / lam, float(rng.uniform(0, 2 * math.pi))))
        grain = rng.normal(0.0, 1.0, (GRID_ROWS, GRID_COLS)).astype(np.float32)
        grain = cv2.GaussianBlur(grain, (0, 0), 0.8).reshape(-1) * 0.06
        if self.look.grain != 1.0:
            grain = grain * np.float32(self.look.grain)
        tint = rng.normal(0.0, 0.03, 3)
        # The second style's draws come from their own generator (the nominal draws
        # stay as they were).
        style_rng = np.random.default_rng(self.tuber.texture_seed + 7919)
        labels = np.full(flat.shape[0], -1, np.int16)
        spots = []
        for idx, dfc in enumerate(self.tuber.defects):
            d = np.asarray(dfc.direction)
            nominal = self.tuber._nominal_radius(dfc)
            cos_arc = _rows_at(flat, d)
            # Only the nodes within DEFECT_REACH_MM of the disc's edge: further out the
            # weight w is below 1e-28 and changes neither the label nor the albedo
            # (there it is taken as 0).
            reach = (dfc.radius_mm + DEFECT_REACH_MM) / nominal
            near = (
                np.flatnonzero(cos_arc > math.cos(reach))
                if reach < math.pi
                else np.arange(flat.shape[0])
            )
            arc = np.arccos(np.clip(cos_arc[near], -1.0, 1.0)) * nominal
            edge: float | FloatArray = dfc.radius_mm
            if self.look.spot_shape == "ragged" and dfc.defect_class in DEFECT_COLOURS:
                edge = dfc.radius_mm * _ragged(flat[near], d, style_rng)
            w = 1.0 / (1.0 + np.exp((arc - edge) / 0.3))
            labels[near[w > 0.5]] = idx
            bruise = dfc.defect_class != "dent" or self.look.dent_bruise
            if dfc.defect_class in DEFECT_COLOURS and bruise:
                target, strength = DEFECT_COLOURS[dfc.defect_class]
                if self.look.spot_strength != 1.0:
                    strength = min(strength * self.look.spot_strength, 0.97)
                weight = np.zeros(flat.shape[0])
                weight[near] = w
                spots.append((weight, np.asarray(target), strength))
        blotches = _blotches(style_rng) if self.look.texture == "blotch" else ()
        texture = _Texture(tuple(waves), grain, self.skin * (1.0 + tint), tuple(spots), blotches)
        return texture, labels.reshape(GRID_ROWS, GRID_COLS)

    def _skin_albedo(self, nodes: NDArray[np.int64]) -> FloatArray:
        """Albedo (len(nodes), 3, BGR) of the grid nodes ``nodes`` (flat indices):
        the base colour shaded by the mottling and the grain, the colour defects
        blended in one after the other."""
        tex = self._texture
        pts = _grid_directions_flat()[nodes] * self.radius.reshape(-1)[nodes, None].astype(
            np.float64
        )
        mott = np.zeros(nodes.shape[0])
        if not tex.blotches:
            for k, wavenumber, phase in tex.waves:
                x = _rows_at(pts, k)
                x *= wavenumber
                x += phase
                mott += np.cos(x, out=x)
            mott *= 0.055 / math.sqrt(14 / 2)
        else:
            # Cellular skin: overlapping darker patches with soft edges and lenticels.
            dirs = _grid_directions_flat()[nodes]
            for centre, ang, dark in tex.blotches:
                cosd = np.clip(_rows_at(dirs, centre), -1.0, 1.0)
                a = np.arccos(cosd) / ang
                mott -= dark * np.exp(-(a**4))
        if self.look.mottling != 1.0:
            mott *= self.look.mottling
        shade = (1.0 + mott + tex.grain[nodes])[:, None]
        albedo = tex.base[None, :] * shade
        for weight, target, strength in tex.spots:
            # A little texture inside the spot too.
            tgt = target[None, :] * (1.0 + 0.5 * (shade - 1.0))
            a = (weight[nodes] * strength)[:, None]
            albedo = albedo * (1.0 - a) + tgt * a
        return np.asarray(albedo, dtype=np.float64)

    def ground_truth(
        self, object_id: int, beam_height_mm: float, pattern_mm: float, led_mm: float
    ) -> GroundTruth:
        defects = []
        for idx, (dfc, p, n) in enumerate(self.tuber.defects_in_b(beam_height_mm)):
            area = float(self._cell_areas(self.labels == idx).sum())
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

    def _cell_areas(self, mask: NDArray[np.bool_]) -> FloatArray:
        """Surface areas (mm^2) of the grid cells where ``mask`` (rows, cols) is set, in
        row-major order: ``|dp/dtheta x dp/dphi|`` from central differences (one-sided
        at the first and last row, as np.gradient; wrapping in phi)."""
        dirs = _grid_directions_flat()
        radius = self.radius.reshape(-1)

        def point(i: NDArray[np.intp], j: NDArray[np.intp]) -> FloatArray:
            node = i * GRID_COLS + j % GRID_COLS
            return np.asarray(dirs[node] * radius[node, None].astype(np.float64))

        i, j = np.nonzero(mask)
        diff = point(np.minimum(i + 1, GRID_ROWS - 1), j) - point(np.maximum(i - 1, 0), j)
        dth = np.where(((i > 0) & (i < GRID_ROWS - 1))[:, None], diff / 2.0, diff)
        dph = (point(i, j + 1) - point(i, j - 1)) / 2.0
        return np.asarray(np.linalg.norm(np.cross(dth, dph), axis=1), dtype=np.float64)

    # --- ray casting --------------------------------------------------------------
    #
    # A star-shaped ray cast: a coarse march at 1/4 resolution, a secant search from
    # its hints, a march where the secant does not settle, bisection. The renderer's
    # own code (the vision has its own ray caster for its own surface model); the
    # arithmetic of every value that is used is that of the straightforward method.
    # Rays are held as coordinate rows (3, N) rather than (N, 3) points (numpy is
    # much faster on whole rows), each with its own origin, so that the rays of many
    # views go through one call. What is saved is evaluations
    # whose outcome is known beforehand:
    #
    # * a bounding ellipsoid (``_bound_axes``) holds the tabulated surface with a
    #   margin of at least ``BOUND_MARGIN_MM``: every point outside it is outside the
    #   tuber by more than the secant's tolerance. A ray that misses the ellipsoid
    #   misses the tuber (no secant, no march), a march evaluates only its steps
    #   inside the ellipsoid, and the sign checks after the secant search are known
    #   (outside) there;
    # * a secant search at a fixed point (``tc == tb``) stays there, so its point is
    #   not evaluated again.

    def _bound_axes(self) -> FloatArray:
        """Semi-axes (mm, body frame) of an ellipsoid that holds the tabulated surface.

        The tuber's own ellipsoid ``E(d)`` (semi-axes ``a, b, c``) scaled by the largest
        ratio ``r / E`` over the grid nodes, by the most ``E`` can change between a
        direction and the grid nodes it is interpolated from (at most ``dtheta + dphi``
        away, and ``|grad ln E| <= (a_max / a_min - a_min / a_max) / 2``), and grown by
        ``BOUND_MARGIN_MM``: a bilinear sample is a convex combination of node values.
        """
        axes = np.asarray(self.tuber.semi_axes_mm, dtype=np.float64)
        d = _grid_directions_flat()
        e = 1.0 / np.sqrt(
            (d[:, 0] / axes[0]) ** 2 + (d[:, 1] / axes[1]) ** 2 + (d[:, 2] / axes[2]) ** 2
        )
        rho = float(np.max(self.radius.reshape(-1).astype(np.float64) / e))
        a_max, a_min = float(axes.max()), float(axes.min())
        kappa = 0.5 * (a_max / a_min - a_min / a_max)
        spread = math.pi / (GRID_ROWS - 1) + 2.0 * math.pi / GRID_COLS
        scale = rho * math.exp(kappa * spread) * 1.001 + BOUND_MARGIN_MM / a_min
        return np.asarray(axes * scale, dtype=np.float64)

    def _excess(self, px: FloatArray, py: FloatArray, pz: FloatArray) -> FloatArray:
        """``|p| - r(p / |p|)`` (mm, negative inside) of body points given by their
        coordinates (the bilinear radius from OpenCV remap on float32 maps, see
        :func:`_lookup`)."""
        # np.einsum("ij,ij->i", p, p) sums the squares in this order.
        n = px * px
        tmp = pz * pz
        n += tmp
        np.multiply(py, py, out=tmp)
        n += tmp
        np.sqrt(n, out=n)
        safe = np.maximum(n, 1e-9)
        col, row = _grid_coords(px / safe, py / safe, pz / safe)
        n -= _lookup(self.radius, col, row)
        return n

    def _excess_at(
        self, o: FloatArray, d: FloatArray, t: FloatArray, idx: NDArray[np.intp] | None = None
    ) -> FloatArray:
        """:meth:`_excess` of the points ``o + t d`` of the rays ``idx`` (all rays when
        None) with origins ``o`` and directions ``d`` (3, N)."""
        if idx is not None:
            o, d = o[:, idx], d[:, idx]
        return self._excess(o[0] + d[0] * t, o[1] + d[1] * t, o[2] + d[2] * t)

    def _raycast(
        self, o: FloatArray, d: FloatArray, steps: int, t_hint: FloatArray | None = None
    ) -> FloatArray:
        """The ray cast of the rays with origins ``o`` and unit directions ``d`` (3, N,
        body frame): distance to the first hit, NaN where the ray misses.
        Without ``t_hint`` a march of ``steps`` steps; with it a secant search from
        the hints (NaN: not cast) and the march where that fails."""
        n_rays = d.shape[1]
        out = np.full(n_rays, np.nan)
        if n_rays == 0:
            return out
        ox, oy, oz = o
        dx, dy, dz = d
        # The bounding sphere (einsum's order of summation, as above).
        r_bound = self.r_max + 0.5
        b = (ox * dx + oz * dz) + oy * dy
        c = ((ox * ox + oz * oz) + oy * oy) - r_bound * r_bound
        disc = b * b - c
        sq = np.sqrt(np.maximum(disc, 0.0))
        t_in = np.maximum(-b - sq, 0.0)
        t_out = -b + sq
        # Where the ray's line is inside the bounding ellipsoid (none: it misses).
        s2 = 1.0 / (self.bound_axes * self.bound_axes)
        alpha = dx * dx * s2[0] + dy * dy * s2[1] + dz * dz * s2[2]
        beta = dx * ox * s2[0] + dy * oy * s2[1] + dz * oz * s2[2]
        gamma = ox * ox * s2[0] + oy * oy * s2[1] + oz * oz * s2[2] - 1.0
        disc_e = beta * beta - alpha * gamma
        todo = np.flatnonzero((disc > 0.0) & (disc_e > 0.0))
        sq_e = np.sqrt(np.maximum(disc_e, 0.0))
        te0 = (-beta - sq_e) / alpha - _T_SLACK_MM
        te1 = (-beta + sq_e) / alpha + _T_SLACK_MM
        if t_hint is not None:
            # A NaN hint means "no hit near here": not cast.
            cand = todo[np.isfinite(t_hint[todo])]
            ok = np.zeros(cand.size, bool)
            # In blocks of rays whose arrays stay in the processor's caches.
            for i in range(0, cand.size, _SECANT_BLOCK):
                rays = cand[i : i + _SECANT_BLOCK]
                ok_b, t_ok = self._secant(
                    o[:, rays], d[:, rays], t_hint[rays], te0[rays], te1[rays]
                )
                ok[i : i + rays.size] = ok_b
                out[rays[ok_b]] = t_ok
            todo = cand[~ok]
        if todo.size:
            out[todo] = self._march(
                o[:, todo], d[:, todo], t_in[todo], t_out[todo], steps, te0[todo], te1[todo]
            )
        return out

    def _march(
        self,
        o: FloatArray,
        d: FloatArray,
        t0: FloatArray,
        t1: FloatArray,
        steps: int,
        te0: FloatArray,
        te1: FloatArray,
    ) -> FloatArray:
        """The march: the first of the points ``t0 + k dt`` (``k = 1 ..
        steps``, ``dt = (t1 - t0) / steps``) inside the tuber, refined by 12
        bisections; NaN where there is none. Only the steps within ``[te0, te1]``
        (the bounding ellipsoid) are evaluated: the others are outside."""
        m = d.shape[1]
        res = np.full(m, np.nan)
        dt = (t1 - t0) / steps
        # A ray starting inside (should not happen for cameras): hit at t0. A ray that
        # starts on the bounding sphere (t0 > 0) starts outside.
        inside0 = np.zeros(m, bool)
        started = np.flatnonzero((t0 <= 0.0) & (t0 >= te0) & (t0 <= te1))
        if started.size:
            inside0[started[self._excess_at(o, d, t0[started], started) <= 0.0]] = True
            res[inside0] = t0[inside0]
        # Steps k_first .. k_end cover the ellipsoid (rounded outwards).
        with np.errstate(invalid="ignore", divide="ignore"):
            k_first = np.maximum(np.floor((te0 - t0) / dt), 1.0)
            k_last = np.minimum(np.ceil((te1 - t0) / dt), float(steps))
        k = np.where(np.isfinite(k_first), k_first, 1.0).astype(np.int64)
        k_end = np.where(np.isfinite(k_last), k_last, 0.0).astype(np.int64)
        lo = np.full(m, np.nan)
        hi = np.full(m, np.nan)
        # Several steps at a time for the rays still outside (up to _MARCH_BLOCK
        # points per evaluation); a ray's first crossing ends its march.
        active = np.flatnonzero(~inside0 & (k <= k_end))
        while active.size:
            nk = max(1, _MARCH_BLOCK // active.size)
            nk = min(nk, int(np.max(k_end[active] - k[active])) + 1)
            ks = k[active, None] + np.arange(nk)
            valid = ks <= k_end[active, None]
            ri, ci = np.nonzero(valid)
            rays = active[ri]
            t = t0[rays] + dt[rays] * ks[ri, ci]
            f = np.full(valid.shape, np.inf)
            f[ri, ci] = self._excess_at(o, d, t, rays)
            crossed = f <= 0.0
            hit = crossed.any(axis=1)
            rows = np.flatnonzero(hit)
            k_hit = ks[rows, np.argmax(crossed[rows], axis=1)]
            idx = active[rows]
            hi[idx] = t0[idx] + dt[idx] * k_hit
            lo[idx] = t0[idx] + dt[idx] * (k_hit - 1)
            k[active] += nk
            active = active[~hit & (k[active] <= k_end[active])]
        found = np.flatnonzero(np.isfinite(hi))
        if found.size:
            a, bb = lo[found], hi[found]
            o_found, d_found = o[:, found], d[:, found]
            for _ in range(12):
                mid = 0.5 * (a + bb)
                ins = self._excess_at(o_found, d_found, mid) <= 0.0
                bb = np.where(ins, mid, bb)
                a = np.where(ins, a, mid)
            res[found] = 0.5 * (a + bb)
        return res

    def _secant(
        self, o: FloatArray, d: FloatArray, t_hint: FloatArray, te0: FloatArray, te1: FloatArray
    ) -> tuple[NDArray[np.bool_], FloatArray]:
        """The secant search near ``t_hint``; which rays
        converged on a first crossing, and their t."""
        ta = t_hint - 1.0
        tb = t_hint + 1.0
        lo_c = t_hint - 10.0
        hi_c = t_hint + 10.0
        fa = self._excess_at(o, d, ta)
        fb = self._excess_at(o, d, tb)
        for _ in range(6):
            den = fb - fa
            den = np.where(np.abs(den) < 1e-9, 1e-9, den)
            tc = np.clip(tb - fb * (tb - ta) / den, lo_c, hi_c)
            moved = np.flatnonzero(tc != tb)
            ta, fa = tb, fb
            tb = tc
            # Where tc == tb the point is the last one, with the same f: evaluated
            # again only when that is cheaper than picking out the others.
            if moved.size > 0.75 * tb.size:
                fb = self._excess_at(o, d, tb)
            else:
                fb = fa.copy()
                if moved.size:
                    fb[moved] = self._excess_at(o, d, tb[moved], moved)
        ok = np.abs(fb) < 2e-3
        # Make sure it is the first crossing: just before the hit the ray is outside,
        # and a bit further back too (no thin sliver skipped).
        for back in (0.3, 3.0):
            tq = tb - back
            check = np.flatnonzero(ok & (tq >= te0) & (tq <= te1))
            if check.size:
                ok[check] = self._excess_at(o, d, tq[check], check) > 0.0
        return ok, tb[ok]

    def cast(
        self, centre_m: FloatArray, rays: FloatArray, origin: FloatArray, stride: int = 4
    ) -> _Hits:
        """Cast a (h, w, 3) block of M rays from ``origin`` against the tuber centred at
        ``centre_m``: the hit mask, and the hit points, normals (M) and albedo (BGR)
        as (K, 3) arrays over the hit pixels."""
        return self.cast_views([(centre_m, rays, origin)], stride)[0]

    def cast_views(self, views: list[_View], stride: int = 4) -> list[_Hits]:
        """:meth:`cast` of several (centre, rays, origin) views, cast together."""
        traced = self._trace(views, stride)
        q = np.concatenate([qv for _, qv in traced])
        nq = _norm_rows(q)
        gc, gr = _grid_coords(q[:, 0] / nq, q[:, 1] / nq, q[:, 2] / nq)
        nb = _lookup(self.normals, gc, gr).astype(np.float64)
        nb /= np.maximum(_norm_rows(nb), 1e-9)[:, None]
        n_m = _rows_at(nb, self.rot.T)
        alb = self.albedo_at(gc, gr).astype(np.float64)
        p_b = _rows_at(q, self.rot.T)
        out = []
        first = 0
        for (centre_m, _, _), (hit, qv) in zip(views, traced, strict=True):
            sl = slice(first, first + qv.shape[0])
            first += qv.shape[0]
            out.append(_Hits(hit, p_b[sl] + centre_m, n_m[sl], alb[sl]))
        return out

    def cast_points(
        self, views: list[_View], stride: int = 4
    ) -> list[tuple[NDArray[np.bool_], FloatArray]]:
        """:meth:`cast_views` without the shading: hit masks and hit points (K, 3, M)."""
        return [
            (hit, _rows_at(q, self.rot.T) + centre_m)
            for (centre_m, _, _), (hit, q) in zip(views, self._trace(views, stride), strict=True)
        ]

    def _trace(self, views: list[_View], stride: int) -> list[tuple[NDArray[np.bool_], FloatArray]]:
        """Hit masks (h, w) of blocks of M rays and the hit points (K, 3) in the body
        frame (row-major over the hit pixels). The rays of all views are cast together:
        each is cast as on its own, but numpy's cost per call is paid once."""
        origins = [(origin - centre_m) @ self.rot for centre_m, _, origin in views]  # R^T (o - c)
        # Coarse march at 1/stride resolution.
        coarse = [
            _rows_at(rays[::stride, ::stride].reshape(-1, 3), self.rot) for _, rays, _ in views
        ]
        t_lo = self._raycast(_each_ray(origins, coarse), np.concatenate(coarse).T.copy(), steps=40)
        fine = []
        hints = []
        first = 0
        for (_, rays, _), c in zip(views, coarse, strict=True):
            h, w, _ = rays.shape
            hl, wl = rays[::stride, ::stride].shape[:2]
            t_view = t_lo[first : first + c.shape[0]]
            first += c.shape[0]
            t_img = np.where(np.isfinite(t_view), t_view, np.inf).reshape(hl, wl).astype(np.float32)
            t_min = cv2.erode(t_img, np.ones((3, 3), np.uint8), borderValue=np.inf)
            hint = np.repeat(np.repeat(t_min, stride, axis=0), stride, axis=1)[:h, :w]
            # Only the rays with a hint are cast (without one a ray is taken to miss).
            ys, xs = np.nonzero(np.isfinite(hint))
            fine.append((ys, xs, _rows_at(rays[ys, xs], self.rot)))
            hints.append(hint[ys, xs].astype(np.float64))
        d_fine = [f[2] for f in fine]
        t_all = self._raycast(
            _each_ray(origins, d_fine),
            np.concatenate(d_fine).T.copy(),
            steps=48,
            t_hint=np.concatenate(hints),
        )
        out = []
        first = 0
        for (_, rays, _), o_b, (ys, xs, d_b) in zip(views, origins, fine, strict=True):
            t = t_all[first : first + d_b.shape[0]]
            first += d_b.shape[0]
            found = np.isfinite(t)
            hit = np.zeros(rays.shape[:2], bool)
            hit[ys[found], xs[found]] = True
            d_hit, t_hit = d_b[found], t[found]
            q = np.empty_like(d_hit)
            for k in range(3):
                q[:, k] = o_b[k] + d_hit[:, k] * t_hit
            out.append((hit, q))
        return out


def _each_ray(origins: list[FloatArray], rays: list[FloatArray]) -> FloatArray:
    """Origin rows (3, N) for the rays of several views: view i's origin repeated for
    each of its rays ``rays[i]`` (N_i, 3)."""
    counts = [r.shape[0] for r in rays]
    return np.ascontiguousarray(np.repeat(np.array(origins).reshape(-1, 3), counts, axis=0).T)


_View = tuple[FloatArray, FloatArray, FloatArray]
"""A block of rays to cast: (tuber centre M, rays (h, w, 3) M, their origin M)."""


class _Hits(NamedTuple):
    """Where a block of rays hits the tuber: ``mask`` (h, w) and, for the hit pixels
    in row-major order, the points (K, 3, M), unit normals (K, 3, M) and albedo (K,
    3, BGR)."""

    mask: NDArray[np.bool_]
    points: FloatArray
    normals: FloatArray
    albedo: FloatArray


def _norm_rows(v: FloatArray) -> FloatArray:
    """``np.linalg.norm(v, axis=1)`` of (K, 3) rows: the squares summed in its order."""
    return np.asarray(np.sqrt((v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1]) + v[:, 2] * v[:, 2]))


def _unit_towards(target: FloatArray, p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Components of the unit vectors from the points ``p`` (K, 3) to ``target`` (3,):
    ``v = target - p; v /= np.linalg.norm(v, axis=1)[:, None]``, per coordinate."""
    vx, vy, vz = target[0] - p[:, 0], target[1] - p[:, 1], target[2] - p[:, 2]
    n = np.sqrt((vx * vx + vy * vy) + vz * vz)
    return vx / n, vy / n, vz / n


def _dot_rows(a: FloatArray, bx: FloatArray, by: FloatArray, bz: FloatArray) -> FloatArray:
    """``np.sum(a * b, axis=1)`` of rows ``a`` (K, 3) and ``b`` given by components."""
    return np.asarray((a[:, 0] * bx + a[:, 1] * by) + a[:, 2] * bz)


def _grid_coords(dx: FloatArray, dy: FloatArray, dz: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Fractional (col, row) of the render grid for unit directions given by their
    components."""
    theta = np.arccos(np.clip(dx, -1.0, 1.0))
    col = np.arctan2(dz, dy)
    col += math.pi
    col *= GRID_COLS / (2.0 * math.pi)
    theta *= (GRID_ROWS - 1) / math.pi
    return col, np.minimum(theta, GRID_ROWS - 1.0001, out=theta)


def _rows_at(a: FloatArray, m: FloatArray) -> FloatArray:
    """``a @ m`` for rows ``a`` (N, k), in blocks of ``_ROW_BLOCK`` rows.

    The same numbers as the one product (BLAS computes each row on its own), but
    every block stays under OpenBLAS's threading threshold: a threaded product of
    thin (N, 3) rows costs tens of times the CPU of the blocks on a small machine.
    """
    a = np.ascontiguousarray(a)
    if a.shape[0] <= _ROW_BLOCK:
        return np.asarray(a @ m, dtype=np.float64)
    out = np.empty((a.shape[0], *m.shape[1:]))
    for i in range(0, a.shape[0], _ROW_BLOCK):
        out[i : i + _ROW_BLOCK] = a[i : i + _ROW_BLOCK] @ m
    return out


def _lookup(
    values: NDArray[np.float32], col: NDArray[np.floating], row: NDArray[np.floating]
) -> NDArray[np.float32]:
    """Bilinear samples (N[, ch]) of a (rows, cols[, ch]) float32 grid at fractional
    (col, row) (N,): cv2.remap, INTER_LINEAR, BORDER_WRAP, on the coordinates rounded
    to float32.

    remap computes each point on its own: the same number whatever the map's shape
    and the point's place in it. The maps are single rows (at most ``_LOOKUP_WIDTH``
    points each): remap splits a map of several rows over OpenCV's worker threads,
    which costs more CPU (waking them, their spinning afterwards) than it saves.
    """
    n = col.shape[0]
    ch = values.shape[2:]
    mx = np.asarray(col, np.float32)
    my = np.asarray(row, np.float32)
    out = np.empty((n, *ch), np.float32)
    for i in range(0, n, _LOOKUP_WIDTH):
        k = min(_LOOKUP_WIDTH, n - i)
        dst = out[i : i + k].reshape(1, k, *ch)
        res = cv2.remap(
            values,
            mx[None, i : i + k],
            my[None, i : i + k],
            cv2.INTER_LINEAR,
            dst=dst,
            borderMode=cv2.BORDER_WRAP,
        )
        if res is not dst:  # (OpenCV did not write into the view)
            dst[...] = res.reshape(dst.shape)
    return out


def _grid_normals(radius: NDArray[np.float32]) -> NDArray[np.float32]:
    """Outward unit normals at the grid nodes by finite differences (the ring's
    neighbours across the poles), on coordinate planes instead of (rows, cols, 3)
    vectors."""
    rows, cols = radius.shape
    d = _grid_directions_flat().reshape(rows, cols, 3)
    r64 = radius.astype(np.float64)
    dirs = [np.ascontiguousarray(d[..., k]) for k in range(3)]
    p = [dk * r64 for dk in dirs]
    # np.gradient along theta (one-sided at the ends), np.roll differences along phi.
    dth = []
    dph = []
    for q in p:
        g = np.empty_like(q)
        g[1:-1] = (q[2:] - q[:-2]) / 2.0
        g[0] = q[1] - q[0]
        g[-1] = q[-1] - q[-2]
        dth.append(g)
        h = np.empty_like(q)
        h[:, 1:-1] = q[:, 2:] - q[:, :-2]
        h[:, 0] = q[:, 1] - q[:, -1]
        h[:, -1] = q[:, 0] - q[:, -2]
        dph.append(h)
    # np.cross
    n = [
        dth[1] * dph[2] - dth[2] * dph[1],
        dth[2] * dph[0] - dth[0] * dph[2],
        dth[0] * dph[1] - dth[1] * dph[0],
    ]
    norm = np.sqrt((n[0] * n[0] + n[1] * n[1]) + n[2] * n[2])
    bad = norm < 1e-9
    if np.any(bad):
        for k in range(3):
            n[k][bad] = dirs[k][bad]
        norm = np.sqrt((n[0] * n[0] + n[1] * n[1]) + n[2] * n[2])
    for k in range(3):
        n[k] /= norm
    flip = ((n[0] * dirs[0] + n[1] * dirs[1]) + n[2] * dirs[2]) < 0
    for k in range(3):
        n[k][flip] *= -1.0
    out = np.empty((rows, cols, 3), np.float32)
    for k in range(3):
        out[..., k] = n[k]
    # Poles: the normalised mean of the neighbouring ring (np.mean of its (cols, 3)).
    for pole, ring in ((0, 1), (rows - 1, rows - 2)):
        m = np.stack([n[0][ring], n[1][ring], n[2][ring]], axis=1).mean(axis=0)
        out[pole] = m / max(float(np.linalg.norm(m)), 1e-12)
    return out


@functools.lru_cache(maxsize=1)
def _grid_directions_flat() -> FloatArray:
    """The render grid's unit directions (GRID_ROWS * GRID_COLS, 3), read only."""
    # Polar angle from +X (the body's long axis) in GRID_ROWS steps from pole to
    # pole, azimuth around it from -pi in GRID_COLS steps.
    theta = np.linspace(0.0, math.pi, GRID_ROWS)
    phi = -math.pi + np.arange(GRID_COLS) * (2.0 * math.pi / GRID_COLS)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    st = np.sin(th)
    d = np.stack([np.cos(th), st * np.cos(ph), st * np.sin(ph)], axis=-1).reshape(-1, 3)
    d.flags.writeable = False
    return d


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


def _dots(
    proj: Projector, p_m: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Dot intensity (0..1), projector coordinates u and v, and distance to the
    projector of points (K, 3, M)."""
    x = _rows_at(p_m, proj.r.T)
    z = np.maximum(x[:, 2] + proj.t[2], 1e-6)
    u = (x[:, 0] + proj.t[0]) / z
    v = (x[:, 1] + proj.t[1]) / z
    iu = np.round(u / proj.pitch)
    iv = np.round(v / proj.pitch)
    du = u - iu * proj.pitch
    dv = v - iv * proj.pitch
    inten = np.exp(-(du * du + dv * dv) / (2.0 * proj.sigma * proj.sigma))
    inten[(np.abs(iu) > proj.half) | (np.abs(iv) > proj.half)] = 0.0
    return inten, u, v, _norm_rows(p_m - proj.centre_m)


@dataclass
class _BeltInLight:
    """The belt pixels of one camera as one projector sees them (fixed per camera).

    Attributes:
        laser: dot intensity times the Lambert factor, (h, w).
        u, v: projector coordinates (h * w,) of the pixels' belt points.
        dist: their distance to the projector (h * w,).
        cos_inc: cosine of the incidence on the belt (h * w,).
        blocks: pixel indices of the image's square blocks (blocks, _BLOCK_PX**2; -1
            past the image's edge), for :meth:`_ShadowMap.covers`.
        bounds: the least and greatest u and v in each block (4, blocks).
    """

    laser: NDArray[np.float32]
    u: FloatArray
    v: FloatArray
    dist: FloatArray
    cos_inc: FloatArray
    blocks: NDArray[np.intp]
    bounds: FloatArray

    @staticmethod
    def of(
        laser: NDArray[np.float32],
        u: FloatArray,
        v: FloatArray,
        dist: FloatArray,
        cos_inc: FloatArray,
    ) -> _BeltInLight:
        """The terms of pixels (h, w) = ``laser.shape``, with their blocks."""
        h, w = laser.shape
        b = _BLOCK_PX
        pix = np.full((-(-h // b) * b, -(-w // b) * b), -1, np.intp)
        pix[:h, :w] = np.arange(h * w).reshape(h, w)
        tiles = pix.reshape(pix.shape[0] // b, b, pix.shape[1] // b, b).swapaxes(1, 2)
        blocks = tiles.reshape(-1, b * b)
        inside = blocks >= 0
        bounds = np.stack(
            [
                np.where(inside, u[blocks], np.inf).min(axis=1),
                np.where(inside, u[blocks], -np.inf).max(axis=1),
                np.where(inside, v[blocks], np.inf).min(axis=1),
                np.where(inside, v[blocks], -np.inf).max(axis=1),
            ]
        )
        return _BeltInLight(laser, u, v, dist, cos_inc, blocks, bounds)


class _ShadowMap:
    """Distance from a projector to the tuber over a (u, v) grid of its rays."""

    def __init__(self, proj: Projector, r_max: float, centre_m: FloatArray) -> None:
        self.cell = proj.pitch / 8.0
        c = proj.r @ centre_m + proj.t
        span = (r_max + 2.0) / max(c[2] - r_max, 1.0)
        self.u0 = c[0] / c[2] - span
        self.v0 = c[1] / c[2] - span
        n = math.ceil(2 * span / self.cell) + 1
        us = self.u0 + np.arange(n) * self.cell
        vs = self.v0 + np.arange(n) * self.cell
        uu, vv = np.meshgrid(us, vs)
        rays_p = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
        rays_m = rays_p @ proj.r
        rays_m /= np.linalg.norm(rays_m, axis=-1, keepdims=True)
        self.view: _View = (centre_m, rays_m, proj.centre_m)
        self.depth = np.zeros((0, 0), np.float32)
        self.n = n

    @staticmethod
    def build(model: TuberModel, rig: CameraRig, centre_m: FloatArray) -> list[_ShadowMap]:
        """The shadow maps of all projectors (their rays cast together)."""
        maps = [_ShadowMap(pr, model.r_max, centre_m) for pr in rig.projectors]
        cast = model.cast_points([m.view for m in maps], stride=4)
        for m, pr, (hit, p_m) in zip(maps, rig.projectors, cast, strict=True):
            m.depth = np.full(hit.shape, np.inf, np.float32)
            m.depth[hit] = _norm_rows(p_m - pr.centre_m)
        return maps

    def covers(self, belt: _BeltInLight) -> NDArray[np.intp]:
        """Indices (in no particular order) of the belt pixels whose projector
        coordinates fall inside the map (``u0 <= u < u0 + n cell``, the same in v),
        which may be shadowed; looked for in the image blocks whose bounds meet it."""
        hi_u, hi_v = self.u0 + self.n * self.cell, self.v0 + self.n * self.cell
        u_min, u_max, v_min, v_max = belt.bounds
        near = (u_max >= self.u0) & (u_min < hi_u) & (v_max >= self.v0) & (v_min < hi_v)
        idx = belt.blocks[near].reshape(-1)
        idx = idx[idx >= 0]
        u, v = belt.u[idx], belt.v[idx]
        return idx[(u >= self.u0) & (u < hi_u) & (v >= self.v0) & (v < hi_v)]

    def lit(
        self, u: FloatArray, v: FloatArray, dist: FloatArray, cos_inc: FloatArray
    ) -> NDArray[np.bool_]:
        """True where points at projector coordinates (u, v) and distance ``dist`` are
        not behind the tuber (with a bias growing at grazing incidence)."""
        iu = np.round((u - self.u0) / self.cell).astype(np.int64)
        iv = np.round((v - self.v0) / self.cell).astype(np.int64)
        inside = (iu >= 0) & (iu < self.n) & (iv >= 0) & (iv < self.n)
        occ = np.full(u.shape[0], np.inf)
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
    look: Appearance = NOMINAL,
) -> tuple[list[NDArray[np.uint8]], list[NDArray[np.uint8]], list[NDArray[np.uint8]]]:
    """Pattern (grey), LED (BGR, grey with ``look.mono``) and, with
    ``relief_travel_mm``, relief (as the LED) images of all cameras (the relief list
    is empty without it); ``look``'s sensor knobs (blur, noise on every exposure; gain,
    white balance, gamma and mono on the LED and relief ones)."""
    out_imgs: dict[str, list[NDArray[np.uint8]]] = {"pattern": [], "led": [], "relief": []}
    exposures = [("pattern", pattern_travel_mm), ("led", led_travel_mm)]
    if relief_travel_mm is not None:
        exposures.append(("relief", relief_travel_mm))
    centre_pat = model.centre_b + np.array([pattern_travel_mm, 0.0, 0.0])
    shadows = _ShadowMap.build(model, rig, centre_pat)
    # The tuber in every exposure of every camera, cast together.
    shots = []
    for ci, cam in enumerate(rig.cameras):
        size = rig.rays(ci).shape[:2]
        for kind, travel in exposures:
            centre = model.centre_b + np.array([travel, 0.0, 0.0])
            shots.append((ci, kind, travel, centre, _window(model, cam, centre, size)))
    views = [
        (centre, rig.rays(ci)[y0:y1, x0:x1], rig.cameras[ci].centre_m)
        for ci, _, _, centre, (x0, x1, y0, y1) in shots
        if x1 > x0 and y1 > y0
    ]
    cast = iter(model.cast_views(views))
    # Sensor noise buffers by image shape: draws as rng.normal(0, SENSOR_NOISE_DN)
    # (the same numbers: loc + scale * standard normal), rounded to float32.
    noise: dict[tuple[int, ...], tuple[FloatArray, NDArray[np.float32]]] = {}
    for ci, kind, travel, _, window in shots:
        x0, x1, y0, y1 = window
        hits = next(cast) if x1 > x0 and y1 > y0 else None
        belt_s = belt_s_pattern_mm + (travel - pattern_travel_mm)
        img = _render_one(rig, ci, belt_s, kind, shadows, hits, window, look)
        sensor = kind != "pattern" and not look.sensor_nominal
        if sensor:
            img = _sensor_in(img, look)
        blur = PSF_SIGMA_PX if look.blur_px == PSF_SIGMA_PX else look.blur_px
        blurred = cv2.GaussianBlur(img, (0, 0), blur) if blur > 0 else img.copy()
        if img.shape not in noise:
            noise[img.shape] = (np.empty(img.shape), np.empty(img.shape, np.float32))
        z64, z32 = noise[img.shape]
        rng.standard_normal(out=z64)
        np.multiply(
            z64,
            SENSOR_NOISE_DN if look.noise_dn == SENSOR_NOISE_DN else look.noise_dn,
            out=z32,
            casting="unsafe",
        )
        noisy = np.add(blurred, z32, out=z32)
        if sensor and look.gamma != 1.0:
            np.clip(noisy, 0.0, 255.0, out=noisy)
            noisy = (255.0 * (noisy / 255.0) ** (1.0 / look.gamma)).astype(np.float32)
        np.rint(noisy, out=noisy)
        out_imgs[kind].append(np.clip(noisy, 0, 255, out=noisy).astype(np.uint8))
    return out_imgs["pattern"], out_imgs["led"], out_imgs["relief"]


def _sensor_in(img: NDArray[np.float32], look: Appearance) -> NDArray[np.float32]:
    """The light a colour (BGR) exposure puts on the sensor, through its gain and white
    balance; a monochrome sensor's single channel (before optics blur and noise)."""
    wb = np.asarray(look.white_balance, np.float32) * np.float32(look.gain)
    out = img * wb[None, None, :]
    if look.mono:
        w = np.asarray(MONO_WEIGHTS_BGR, np.float32)
        out = out[..., 0] * w[0] + out[..., 1] * w[1] + out[..., 2] * w[2]
    return np.asarray(out, dtype=np.float32)


def _ragged(dirs: FloatArray, centre: FloatArray, rng: np.random.Generator) -> FloatArray:
    """Edge radius factor (0.6 .. 1.4) of a ragged spot at the directions ``dirs``
    around its ``centre``: a few lobes in the azimuth about it."""
    a = np.cross(centre, [0.0, 0.0, 1.0] if abs(centre[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(centre, a)
    phi = np.arctan2(dirs @ b, dirs @ a)
    f = np.ones(dirs.shape[0])
    for k in (2, 3, 5):
        f += rng.uniform(0.06, 0.16) * np.cos(k * phi + rng.uniform(0, 2 * math.pi))
    return np.asarray(np.clip(f, 0.6, 1.4), dtype=np.float64)


def _blotches(rng: np.random.Generator) -> tuple[tuple[FloatArray, float, float], ...]:
    """The second style's patches: 40 soft darker cells of 3-12 mm (on a ~30 mm
    radius) and 60 lenticels of ~0.8 mm."""
    out = []
    for n, lo, hi, dk in ((40, 0.10, 0.40, (0.04, 0.14)), (60, 0.02, 0.035, (0.10, 0.25))):
        for _ in range(n):
            v = rng.normal(size=3)
            v /= np.linalg.norm(v)
            out.append((v, float(rng.uniform(lo, hi)), float(rng.uniform(*dk))))
    return tuple(out)


@dataclass
class _BeltSampling:
    """Where one camera's pixels sample the belt texture, arranged so that every
    sample takes cv2.remap's fast path (fixed per camera).

    The v coordinates in [-n/2, 0) cannot be moved into the texture exactly by whole
    periods (:func:`_first_period`), but ``v + m`` is exact for the power of two ``m``
    with ``-m < v <= -m/2`` (m >= 1): those pixels sample the texture rolled by ``m``
    rows. (Only the sliver -1/2 < v < 0 keeps its slow samples.)

    Attributes:
        order: the pixel indices, grouped by the texture they sample.
        tu: texel u of the pixels in that order (moved per exposure).
        tv: texel v in that order, moved onto the texture of the pixel's group.
        groups: (run of ``order``, texture) per group.
        inverse: ``argsort(order)``, back to the image.
    """

    order: NDArray[np.intp]
    tu: NDArray[np.float32]
    tv: NDArray[np.float32]
    groups: list[tuple[slice, NDArray[np.float32]]]
    inverse: NDArray[np.intp]

    @staticmethod
    def of(tu: NDArray[np.float32], tv: NDArray[np.float32]) -> _BeltSampling:
        """The sampling of pixels with texel coordinates ``tu``, ``tv`` (N,)."""
        n = BELT_TEXTURE_SIZE
        _, exp = np.frexp(-tv.astype(np.float64))
        roll = np.where((tv <= -0.5) & (tv >= -n / 2), 2.0**exp, 0.0)
        moved = (tv + roll.astype(np.float32)).astype(np.float32)
        # Exact (Sterbenz); checked all the same: where not, a pixel keeps its v.
        exact = moved.astype(np.float64) - roll == tv
        roll[~exact] = 0.0
        tv_moved = np.where(roll > 0, moved, _first_period(tv))
        order = np.argsort(roll, kind="stable")
        keys = roll[order]
        starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
        ends = np.r_[starts[1:], keys.size]
        groups = [
            (slice(int(a), int(b)), _rolled_belt(int(keys[a]) % n))
            for a, b in zip(starts, ends, strict=True)
        ]
        return _BeltSampling(order, tu[order], tv_moved[order], groups, np.argsort(order))

    def albedo(self, belt_s_mm: float, shape: tuple[int, int]) -> NDArray[np.float32]:
        """The belt albedo (h, w) with the belt moved by ``belt_s_mm``: as
        ``cv2.remap(_BELT, tu - s, tv, INTER_LINEAR, borderMode=BORDER_WRAP)``."""
        tu = _first_period(self.tu - np.float32(belt_s_mm / BELT_TEXEL_MM))
        out = np.empty(tu.shape, np.float32)
        for run, texture in self.groups:
            out[run] = _lookup(texture, tu[run], self.tv[run])
        return out[self.inverse].reshape(shape)


@functools.lru_cache(maxsize=16)
def _rolled_belt(rows: int) -> NDArray[np.float32]:
    """The belt texture rolled by ``rows`` rows (row r is the texture's r - rows)."""
    return np.ascontiguousarray(np.roll(_BELT, rows, axis=0))


@dataclass
class _BeltCache:
    """Per-camera belt-plane terms that do not change between exposures."""

    sampling: _BeltSampling
    led_shade: NDArray[np.float32]
    relief_shade: NDArray[np.float32]
    lights: list[_BeltInLight]


_BELT_CACHE: dict[tuple[int, int], _BeltCache] = {}


def _first_period(x: NDArray[np.float32]) -> NDArray[np.float32]:
    """Texel coordinates moved by whole texture periods into [0, BELT_TEXTURE_SIZE)
    wherever the moved float32 value is exact; the others are returned unchanged.

    cv2.remap (BORDER_WRAP) samples a coordinate and one moved by whole periods
    alike (same texels, same fraction ``x - floor(x)``), but those outside the
    texture go through its much slower border path. The move is exact except for
    ``x`` in [-n/2, 0): there ``x + n`` lies in a coarser binade and would round.
    """
    n = np.float32(BELT_TEXTURE_SIZE)
    moved = x / n
    np.floor(moved, out=moved)
    moved *= n
    np.subtract(x, moved, out=moved)
    if float(x.min()) < 0.0 and float(x.max()) >= -n / 2:
        moved = np.where((x < 0) & (x >= -n / 2), x, moved)
    return np.asarray(moved, dtype=np.float32)


def _belt_cache(rig: CameraRig, ci: int, rays: FloatArray) -> _BeltCache:
    key = (id(rig), ci)
    if key in _BELT_CACHE:
        return _BELT_CACHE[key]
    cam = rig.cameras[ci]
    h, w = rays.shape[:2]
    origin = cam.centre_m
    tb = -origin[2] / np.minimum(rays[..., 2], -1e-6)
    pb = (origin[None, None, :] + rays * tb[..., None]).reshape(-1, 3)
    shade = np.full(pb.shape[0], rig.led_ambient)
    relief_shade = shade.copy()
    for led in rig.leds:
        lvec = led.position_m - pb
        lvec /= np.linalg.norm(lvec, axis=1)[:, None]
        term = led.weight * np.maximum(lvec[:, 2], 0.0)
        shade += term
        if not led.raking:
            relief_shade += term
    lights = []
    for pr in rig.projectors:
        inten, pu, pv, pdist = _dots(pr, pb)
        lvec = pr.centre_m - pb
        cos_inc = np.maximum(lvec[:, 2] / np.linalg.norm(lvec, axis=1), 0.0)
        laser = (inten * cos_inc).astype(np.float32).reshape(h, w)
        lights.append(_BeltInLight.of(laser, pu, pv, pdist, cos_inc))
    cache = _BeltCache(
        _BeltSampling.of(
            (pb[:, 0] / BELT_TEXEL_MM).astype(np.float32),
            (pb[:, 1] / BELT_TEXEL_MM).astype(np.float32),
        ),
        shade.astype(np.float32).reshape(h, w),
        relief_shade.astype(np.float32).reshape(h, w),
        lights,
    )
    if len(_BELT_CACHE) > 16:
        _BELT_CACHE.clear()
    _BELT_CACHE[key] = cache
    return cache


def _window(
    model: TuberModel, cam: CameraModel, centre_m: FloatArray, size: tuple[int, int]
) -> tuple[int, int, int, int]:
    """Pixel window (x0, x1, y0, y1) of a camera image (h, w) around the tuber."""
    h, w = size
    uv = cam.project(centre_m[None, :])[0]
    dist = float(np.linalg.norm(centre_m - cam.centre_m))
    rad = cam.k[0, 0] * (model.r_max + 2.0) / max(dist - model.r_max, 1.0)
    x0 = max(int(uv[0] - rad * 1.1) - 4, 0)
    x1 = min(int(uv[0] + rad * 1.1) + 5, w)
    y0 = max(int(uv[1] - rad * 1.1) - 4, 0)
    y1 = min(int(uv[1] + rad * 1.1) + 5, h)
    return x0, x1, y0, y1


def _render_one(
    rig: CameraRig,
    ci: int,
    belt_s_mm: float,
    kind: str,
    shadows: list[_ShadowMap],
    hits: _Hits | None,
    window: tuple[int, int, int, int],
    look: Appearance = NOMINAL,
) -> NDArray[np.float32]:
    """One exposure (``kind``) of camera ``ci`` before blur and noise (DN, float32):
    the belt, and the tuber where ``hits`` (cast in ``window``) hit it."""
    rays = rig.rays(ci)
    h, w = rays.shape[:2]
    bc = _belt_cache(rig, ci, rays)
    belt_alb = bc.sampling.albedo(belt_s_mm, (h, w))
    x0, x1, y0, y1 = window
    if hits is not None and not np.any(hits.mask):
        hits = None
    if kind == "pattern":
        img = (rig.pattern_ambient * 0.985 * 255.0) * belt_alb
        red = belt_alb * np.float32(0.95 * rig.laser_power * 2.2 * 255.0)
        for light, sh in zip(bc.lights, shadows, strict=True):
            term = red * light.laser
            idx = sh.covers(light)
            if idx.size:
                lit = sh.lit(light.u[idx], light.v[idx], light.dist[idx], light.cos_inc[idx])
                term.reshape(-1)[idx[~lit]] = 0.0
            img += term
        if hits is not None:
            img[y0:y1, x0:x1][hits.mask] = _pattern_on_tuber(rig, hits, shadows)
        return np.asarray(img, dtype=np.float32)
    tint = np.array([1.05, 1.0, 0.95], np.float32) * np.float32(1.25 * 255.0)
    belt_shade = bc.relief_shade if kind == "relief" else bc.led_shade
    shaded = belt_alb * belt_shade
    # The channels one by one (the same float32 products as broadcasting over BGR).
    img3 = cv2.merge([shaded * tint[0], shaded * tint[1], shaded * tint[2]])
    if hits is not None:
        img3[y0:y1, x0:x1][hits.mask] = _led_on_tuber(
            rig, hits, kind == "relief", look, rig.cameras[ci].centre_m
        )
    return np.asarray(img3, dtype=np.float32)


def _pattern_on_tuber(
    rig: CameraRig, hits: _Hits, shadows: list[_ShadowMap]
) -> NDArray[np.float32]:
    """Laser exposure (DN) of the hit pixels: ambient light on the grey albedo plus
    the dots (Lambert, skin red reflectance) where the projector is not shadowed."""
    p_m, n_m, alb = hits.points, hits.normals, hits.albedo
    val = rig.pattern_ambient * _rows_at(alb, np.array([0.2, 0.3, 0.5]))
    for pr, sh in zip(rig.projectors, shadows, strict=True):
        inten, pu, pv, pdist = _dots(pr, p_m)
        cos_inc = np.maximum(_dot_rows(n_m, *_unit_towards(pr.centre_m, p_m)), 0.0)
        lit = sh.lit(pu, pv, pdist, cos_inc)
        val += rig.laser_power * alb[:, 2] * cos_inc * inten * lit * 2.2
    return (val * 255.0).astype(np.float32)


def _lights(rig: CameraRig, look: Appearance) -> list[Light]:
    """The rig's LEDs with the appearance's powers and raking LED offset."""
    if look.led_power == 1.0 and look.raking_power == 1.0 and look.raking_offset_mm == (0, 0, 0):
        return list(rig.leds)
    out = []
    for led in rig.leds:
        if led.raking:
            pos = led.position_m + np.asarray(look.raking_offset_mm)
            out.append(Light(pos, led.weight * look.raking_power, True))
        else:
            out.append(Light(led.position_m, led.weight * look.led_power, False))
    return out


def _led_on_tuber(
    rig: CameraRig,
    hits: _Hits,
    relief: bool,
    look: Appearance = NOMINAL,
    camera_m: FloatArray | None = None,
) -> NDArray[np.float32]:
    """LED (or, ``relief``, relief: without the raking LED) exposure (DN, BGR) of the
    hit pixels: ambient plus Lambert shading of the LEDs on the albedo, and with a
    glossy skin (``look.specular``) each LED's white Blinn-Phong highlight."""
    p_m, n_m, alb = hits.points, hits.normals, hits.albedo
    shade = np.full(p_m.shape[0], rig.led_ambient)
    gloss = np.zeros(p_m.shape[0]) if look.specular > 0 and camera_m is not None else None
    if gloss is not None:
        vx, vy, vz = _unit_towards(np.asarray(camera_m), p_m)
    for led in _lights(rig, look):
        if led.raking and relief:
            continue
        lx, ly, lz = _unit_towards(led.position_m, p_m)
        shade += led.weight * np.maximum(_dot_rows(n_m, lx, ly, lz), 0.0)
        if gloss is not None:
            hx, hy, hz = lx + vx, ly + vy, lz + vz
            hn = np.maximum(np.sqrt(hx * hx + hy * hy + hz * hz), 1e-9)
            cos_h = np.maximum(_dot_rows(n_m, hx / hn, hy / hn, hz / hn), 0.0)
            gloss += led.weight * cos_h**look.shininess
    out = np.empty(alb.shape, np.float32)
    for c in range(3):
        out[:, c] = alb[:, c] * shade * (1.25 * 255.0)
    if gloss is not None:
        out += (gloss * look.specular * 4.0 * 255.0).astype(np.float32)[:, None]
    return out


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
    appearance: Appearance = NOMINAL,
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
        appearance: skin, defects, gloss, lights and sensor
            (:class:`~sim_hw.scene.appearance.Appearance`; default the nominal scene).

    Returns:
        The bundle (images + meta) and the ground truth in B.
    """
    palette = "apple" if recipe.startswith("apple") else "potato"
    model = TuberModel(tuber, beam_height_mm, palette, appearance)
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
        model, rig, pat_mm, led_mm, pattern_counts / counts_per_mm, rng, relief_mm, appearance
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
    appearance: Appearance = NOMINAL,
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
        appearance=appearance,
    )
