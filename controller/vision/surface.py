"""Star-shaped closed surfaces on a spherical grid, with fast lookup and ray casting.

A star-shaped surface about a centre is ``r(d)``, a radius (mm) for each unit
direction ``d``. It is stored on a (theta, phi) grid whose pole is the local +x axis
(``theta = acos(d_x)``, ``phi = atan2(d_z, d_y)``), so the poles sit on the long ends
of a tuber rather than on its top, where the defects are. Values are interpolated
bilinearly (OpenCV remap, wrapping in phi).

Used both by the scene renderer (``sim_hw.scene``: the true tuber) and by the vision
pipeline (the reconstructed closed surface). All coordinates are in the surface's own
frame (origin at the centre, axes as the caller defines them), mm.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_REMAP_COLS = 1024
# Largest number of points a ray march evaluates at once.
_MARCH_BLOCK = 1 << 13


def row_norm(v: FloatArray) -> FloatArray:
    """Euclidean norms (N,) of the rows of ``v`` (N, 3): ``np.linalg.norm(v, axis=1)``,
    the squares summed in the same order, without a reduction over the short axis."""
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    return np.sqrt(x * x + y * y + z * z)


def row_dot(a: FloatArray, b: FloatArray) -> FloatArray:
    """Dot products (N,) of the rows of ``a`` and ``b`` (N, 3): ``np.sum(a * b, axis=1)``,
    summed in the same order."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def grid_directions(rows: int, cols: int) -> FloatArray:
    """Unit directions (rows, cols, 3) of the grid nodes (a fresh array)."""
    return _grid_directions(rows, cols).copy()


@functools.lru_cache(maxsize=8)
def _grid_directions(rows: int, cols: int) -> FloatArray:
    theta = np.linspace(0.0, math.pi, rows)
    phi = -math.pi + np.arange(cols) * (2.0 * math.pi / cols)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    st = np.sin(th)
    d = np.stack([np.cos(th), st * np.cos(ph), st * np.sin(ph)], axis=-1)
    d.flags.writeable = False
    return d


def direction_to_grid(d: FloatArray, rows: int, cols: int) -> tuple[FloatArray, FloatArray]:
    """Fractional grid coordinates (col, row) of unit directions ``d`` (N, 3)."""
    theta = np.arccos(np.clip(d[:, 0], -1.0, 1.0))
    phi = np.arctan2(d[:, 2], d[:, 1])
    row = theta * ((rows - 1) / math.pi)
    col = (phi + math.pi) * (cols / (2.0 * math.pi))
    return col, np.minimum(row, rows - 1.0001)


def sample_grid(values: NDArray[np.float32], col: FloatArray, row: FloatArray) -> FloatArray:
    """Bilinear samples of a (rows, cols[, ch]) float32 grid at fractional coordinates."""
    n = col.shape[0]
    pad = (-n) % _REMAP_COLS
    mx = np.concatenate([col, np.zeros(pad)]).astype(np.float32).reshape(-1, _REMAP_COLS)
    my = np.concatenate([row, np.zeros(pad)]).astype(np.float32).reshape(-1, _REMAP_COLS)
    out = cv2.remap(values, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    if values.ndim == 3:
        return np.asarray(out.reshape(-1, values.shape[2])[:n], dtype=np.float64)
    return np.asarray(out.reshape(-1)[:n], dtype=np.float64)


@dataclass
class RadialSurface:
    """A star-shaped surface ``r(d)`` on a (theta, phi) grid, in its own frame (mm).

    Attributes:
        radius: (rows, cols) float32 radius in mm.
    """

    radius: NDArray[np.float32]

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.radius.shape[0]), int(self.radius.shape[1]))

    @property
    def r_max(self) -> float:
        return float(self.radius.max())

    def radius_at(self, d: FloatArray) -> FloatArray:
        """Radius (mm) along unit directions ``d`` (N, 3)."""
        rows, cols = self.shape
        c, r = direction_to_grid(d, rows, cols)
        return sample_grid(self.radius, c, r)

    def sample(self, values: NDArray[np.float32], d: FloatArray) -> FloatArray:
        """Bilinear samples of another grid of the same shape along directions ``d``."""
        rows, cols = self.shape
        c, r = direction_to_grid(d, rows, cols)
        return sample_grid(values, c, r)

    def points(self) -> FloatArray:
        """Surface points (rows, cols, 3) of the grid nodes, mm."""
        rows, cols = self.shape
        return grid_directions(rows, cols) * self.radius[..., None].astype(np.float64)

    def normals(self) -> NDArray[np.float32]:
        """Outward unit normals (rows, cols, 3) at the grid nodes (finite differences).

        Near the two poles (first and last rows) the normal of the adjacent ring is
        used through the cross product of the ring's tangents.
        """
        p = self.points()
        dth = np.gradient(p, axis=0)
        dph = np.roll(p, -1, axis=1) - np.roll(p, 1, axis=1)
        n = np.cross(dth, dph)
        norm = np.linalg.norm(n, axis=2)
        rows, _ = self.shape
        d = grid_directions(*self.shape)
        bad = norm < 1e-9
        n[bad] = d[bad]
        norm = np.linalg.norm(n, axis=2)
        n /= norm[..., None]
        flip = np.sum(n * d, axis=2) < 0
        n[flip] *= -1.0
        # Poles: average of the neighbouring ring.
        for pole, ring in ((0, 1), (rows - 1, rows - 2)):
            m = n[ring].mean(axis=0)
            n[pole] = m / max(float(np.linalg.norm(m)), 1e-12)
        return n.astype(np.float32)

    def inside_f(self, p: FloatArray) -> FloatArray:
        """Signed radial distance ``|p| - r(p/|p|)`` (mm; negative inside), ``p`` (N, 3)."""
        n = np.sqrt(np.einsum("ij,ij->i", p, p))
        safe = np.maximum(n, 1e-9)
        return n - self.radius_at(p / safe[:, None])

    def _inside_each(self, a: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
        """:meth:`inside_f` of two point sets (N, 3), in one evaluation when they are
        small (up to ``_MARCH_BLOCK`` points together)."""
        if a.shape[0] + b.shape[0] > _MARCH_BLOCK:
            return self.inside_f(a), self.inside_f(b)
        f = self.inside_f(np.concatenate([a, b]))
        return f[: a.shape[0]], f[a.shape[0] :]

    def raycast(
        self,
        origins: FloatArray,
        dirs: FloatArray,
        steps: int = 48,
        t_hint: FloatArray | None = None,
        march_unhinted: bool = False,
    ) -> FloatArray:
        """Distance (mm) along each ray to its first surface hit; NaN where it misses.

        ``origins`` (N, 3) and unit ``dirs`` (N, 3) in the surface frame. Without a
        hint, the ray is marched in ``steps`` equal steps through the bounding sphere
        and the first crossing refined by bisection; with ``t_hint`` (a nearby hit
        distance, NaN for a ray that misses) a secant search starts there and falls
        back to the march for rays where it does not settle on a first crossing (and,
        with ``march_unhinted``, for the rays without a hint).
        """
        n = origins.shape[0]
        out = np.full(n, np.nan)
        if n == 0:
            return out
        r_bound = self.r_max + 0.5
        b = np.einsum("ij,ij->i", origins, dirs)
        c = np.einsum("ij,ij->i", origins, origins) - r_bound * r_bound
        disc = b * b - c
        hit_sphere = disc > 0.0
        sq = np.sqrt(np.maximum(disc, 0.0))
        t_in = np.maximum(-b - sq, 0.0)
        t_out = -b + sq
        todo = np.flatnonzero(hit_sphere)
        if t_hint is not None:
            # With hints, a NaN hint means "no hit near here": not marched.
            cand = todo[np.isfinite(t_hint[todo])]
            ok_idx, ok_t = self._secant(origins[cand], dirs[cand], t_hint[cand])
            out[cand[ok_idx]] = ok_t
            failed = np.ones(cand.size, bool)
            failed[ok_idx] = False
            if march_unhinted:
                rest = todo[~np.isfinite(t_hint[todo])]
                todo = np.concatenate([cand[failed], rest])
            else:
                todo = cand[failed]
        if todo.size:
            out[todo] = self._march(origins[todo], dirs[todo], t_in[todo], t_out[todo], steps)
        return out

    def _march(
        self, o: FloatArray, d: FloatArray, t0: FloatArray, t1: FloatArray, steps: int
    ) -> FloatArray:
        m = o.shape[0]
        res = np.full(m, np.nan)
        dt = (t1 - t0) / steps
        prev_t = t0.copy()
        lo = np.full(m, np.nan)
        hi = np.full(m, np.nan)
        f_prev = self.inside_f(o + d * t0[:, None])
        inside0 = f_prev <= 0.0
        # A ray starting inside (should not happen for cameras): hit at t0.
        res[inside0] = t0[inside0]
        active = np.flatnonzero(~inside0)
        # Steps k = 1..steps, several at a time for the rays still outside (up to
        # _MARCH_BLOCK points per evaluation); a ray's first crossing ends its march.
        k = 1
        while k <= steps and active.size:
            nk = min(steps + 1 - k, max(1, _MARCH_BLOCK // active.size))
            ks = np.arange(k, k + nk, dtype=np.float64)
            t = t0[active, None] + dt[active, None] * ks
            pts = o[active, None, :] + d[active, None, :] * t[..., None]
            f = self.inside_f(pts.reshape(-1, 3)).reshape(active.size, nk)
            crossed = f <= 0.0
            hit = crossed.any(axis=1)
            rows = np.flatnonzero(hit)
            first = np.argmax(crossed[rows], axis=1)
            idx = active[rows]
            hi[idx] = t[rows, first]
            lo[idx] = np.where(first > 0, t[rows, np.maximum(first - 1, 0)], prev_t[idx])
            prev_t[active] = t[:, -1]
            active = active[~hit]
            k += nk
        found = np.flatnonzero(np.isfinite(hi))
        if found.size:
            a, bb = lo[found], hi[found]
            of, df = o[found], d[found]
            for _ in range(12):
                mid = 0.5 * (a + bb)
                f = self.inside_f(of + df * mid[:, None])
                ins = f <= 0.0
                bb = np.where(ins, mid, bb)
                a = np.where(ins, a, mid)
            res[found] = 0.5 * (a + bb)
        return res

    def _secant(
        self, o: FloatArray, d: FloatArray, t_hint: FloatArray
    ) -> tuple[NDArray[np.intp], FloatArray]:
        """Secant search near ``t_hint``; returns indices that converged and their t."""
        ta = t_hint - 1.0
        tb = t_hint + 1.0
        fa, fb = self._inside_each(o + d * ta[:, None], o + d * tb[:, None])
        for _ in range(6):
            den = fb - fa
            den = np.where(np.abs(den) < 1e-9, 1e-9, den)
            tc = tb - fb * (tb - ta) / den
            tc = np.clip(tc, t_hint - 10.0, t_hint + 10.0)
            ta, fa = tb, fb
            tb = tc
            fb = self.inside_f(o + d * tb[:, None])
        ok = np.abs(fb) < 2e-3
        # Make sure it is the first crossing: just before the hit the ray is outside,
        # and a bit further back too (no thin sliver skipped).
        f_back, f_back2 = self._inside_each(
            o + d * (tb - 0.3)[:, None], o + d * (tb - 3.0)[:, None]
        )
        ok &= (f_back > 0.0) & (f_back2 > 0.0)
        idx = np.flatnonzero(ok)
        return idx, tb[idx]
