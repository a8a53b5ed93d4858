"""The voxel workspace: which cells the tool centre may occupy, in one object's belt frame.

Frames (all millimetres; see docs/ARCHITECTURE.md):

* Machine frame M: X downstream along the belt, Y across, Z up, origin on the belt
  surface under the light barrier.
* Belt frame B of an object: fixed to the belt, equal to M at the instant the object's
  leading edge crossed the light barrier, when the belt encoder read ``s0`` (mm of
  belt travel). A point ``p`` of B is at ``p + (s - s0) * X`` in M when the encoder
  reads ``s``.
* Another object, latched at ``s0_other``, has its own frame B'. A point ``p'`` of B'
  is at ``p' + (s0 - s0_other) * X`` in B (:func:`belt_shift_mm`): an object latched
  later (``s0_other > s0``) lies upstream (negative X) of the treated one.
* Parts fixed in M (guards, the gantry's reach) move upstream through B as the belt
  runs. Over an approach during which the encoder goes from ``s_from`` to ``s_to``,
  a box fixed in M sweeps the box returned by :func:`machine_box_in_belt_frame`.

A :class:`Workspace` is a grid of cubic cells in the belt frame B of the object
being treated. Cell ``(i, j, k)`` is the cube of side ``cell_mm`` centred on
``origin_mm + (i, j, k) * cell_mm``. Objects stand still in B, so the grid is static
during an approach. A cell counts as inside a solid when its centre is inside.

The grid keeps three masks, all indexed ``(x, y, z)``:

* ``raw``: cells whose centre is inside an obstacle (belt, machine parts, objects);
* ``occupied``: what the planner avoids: ``raw`` inflated so that every free cell
  centre is farther than ``inflation_mm`` (tool radius + safety margin) from every
  obstacle (exactly, for the belt and boxes; from the cubes of the inside cells, for
  objects), plus cells outside the tool's reach (``limits``);
* ``limits``: cells the tool centre may not enter for another reason than an
  obstacle (outside the gantry's reach).

About the clearance this buys: a free cell's centre is more than ``inflation_mm``
from the belt, the boxes and the cubes of the objects' inside cells. Those cubes
cover a smooth object up to a fraction of a cell, and a point of a straight move
between free cells stays within half a cell diagonal of a free centre; no hard
bound on the true clearance follows, but ``controller bench plan`` measures it
against the true surfaces (docs/benchmarks.md, Planning: with 4 mm cells and 5 mm
inflation the corner paths kept at least 3.9 mm from every tuber, p1 4.4 mm; measured
to the cube centres instead, it was 2.3 mm).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from controller.frames import BeltFrame
from controller.planning.search import Cell

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
InsideTest = Callable[[FloatArray], npt.ArrayLike]

FREE = 0
"""Owner code of a free cell."""


def belt_shift_mm(s0_mm: float, s0_other_mm: float) -> float:
    """X shift (mm) that takes points of an object latched at ``s0_other_mm`` into the
    belt frame of an object latched at ``s0_mm``: ``p_B = p_B' + shift * X``.

    Both values are belt encoder readings in mm at the light-barrier latch.
    """
    return BeltFrame(float(s0_mm)).shift_from(BeltFrame(float(s0_other_mm)))


def machine_to_belt(points_m_mm: npt.ArrayLike, s_mm: float, s0_mm: float) -> FloatArray:
    """Points given in the machine frame M at encoder reading ``s_mm`` -> belt frame B
    of the object latched at ``s0_mm``. Shape (..., 3), mm."""
    p = np.array(points_m_mm, dtype=np.float64)
    p[..., 0] -= BeltFrame(float(s0_mm)).travel(float(s_mm))
    return p


def belt_to_machine(points_b_mm: npt.ArrayLike, s_mm: float, s0_mm: float) -> FloatArray:
    """Points in the belt frame B (object latched at ``s0_mm``) -> machine frame M at
    encoder reading ``s_mm``. Shape (..., 3), mm."""
    p = np.array(points_b_mm, dtype=np.float64)
    p[..., 0] += BeltFrame(float(s0_mm)).travel(float(s_mm))
    return p


def machine_box_in_belt_frame(
    lo_m_mm: npt.ArrayLike,
    hi_m_mm: npt.ArrayLike,
    s0_mm: float,
    s_from_mm: float,
    s_to_mm: float,
) -> tuple[FloatArray, FloatArray]:
    """Box swept in B by a box fixed in M while the encoder runs from ``s_from_mm`` to
    ``s_to_mm`` (the belt frame is the one of the object latched at ``s0_mm``).

    Returns ``(lo_b_mm, hi_b_mm)``. Mark it as an obstacle to keep the tool clear of
    the part during the whole approach.
    """
    lo = np.array(lo_m_mm, dtype=np.float64)
    hi = np.array(hi_m_mm, dtype=np.float64)
    frame = BeltFrame(float(s0_mm))
    a, b = sorted((frame.travel(float(s_from_mm)), frame.travel(float(s_to_mm))))
    lo[0] -= b
    hi[0] -= a
    return lo, hi


def reach_in_belt_frame(
    lo_m_mm: npt.ArrayLike,
    hi_m_mm: npt.ArrayLike,
    s0_mm: float,
    s_from_mm: float,
    s_to_mm: float,
) -> tuple[FloatArray, FloatArray]:
    """Box of B positions that stay inside the tool's reach ``[lo_m_mm, hi_m_mm]`` (fixed
    in M) for every encoder reading from ``s_from_mm`` to ``s_to_mm``.

    Returns ``(lo_b_mm, hi_b_mm)``; along X it is empty (lo > hi) when the belt runs
    farther than the reach is long. Pass it to :meth:`Workspace.mark_outside`.
    """
    lo = np.array(lo_m_mm, dtype=np.float64)
    hi = np.array(hi_m_mm, dtype=np.float64)
    frame = BeltFrame(float(s0_mm))
    a, b = sorted((frame.travel(float(s_from_mm)), frame.travel(float(s_to_mm))))
    lo[0] -= a
    hi[0] -= b
    return lo, hi


def cube_distance_sq(solid: BoolArray, reach: int) -> FloatArray:
    """Squared distance (in cells) from each cell centre to the nearest cube of a solid cell.

    The cube of cell ``o`` is ``o +- 1/2`` along each axis, so from a centre ``k`` cells
    away along an axis the gap is ``|k| - 1/2`` (0 for k = 0). The squared distance is the
    sum of those per axis, minimised over solid cells: a separable min-plus transform,
    done axis by axis over offsets up to ``reach`` cells (farther cells get inf). The
    array must leave ``reach`` cells of room around the solid.
    """
    out: FloatArray = np.where(solid, 0.0, np.inf)
    for axis in range(3):
        n = out.shape[axis]
        acc = out.copy()
        for d in range(1, min(reach, n - 1) + 1):
            cost = (d - 0.5) ** 2
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[axis], hi[axis] = slice(0, n - d), slice(d, n)
            a, b = tuple(lo), tuple(hi)
            np.minimum(acc[a], out[b] + cost, out=acc[a])
            np.minimum(acc[b], out[a] + cost, out=acc[b])
        out = acc
    return out


class Workspace:
    """Voxel grid in the belt frame B of the object being treated.

    ``origin_mm``: B coordinates (mm) of the centre of cell (0, 0, 0); ``cell_mm``:
    edge of a cell (mm); ``shape``: cells along x, y, z; ``inflation_mm``: tool radius
    plus safety margin (mm) by which obstacles are grown. Build one with
    :meth:`from_bounds`, then mark the belt, machine parts and objects. Raises
    ValueError on a bad cell size, inflation or shape. Plain data: it pickles, so it
    can be sent to a planning worker process.
    """

    def __init__(
        self,
        origin_mm: npt.ArrayLike,
        cell_mm: float,
        shape: Sequence[int],
        inflation_mm: float = 0.0,
    ) -> None:
        self.origin_mm: FloatArray = np.array(origin_mm, dtype=np.float64).reshape(3)
        if not (math.isfinite(cell_mm) and cell_mm > 0):
            raise ValueError(f"cell_mm = {cell_mm}: must be a finite number > 0")
        if not (math.isfinite(inflation_mm) and inflation_mm >= 0):
            raise ValueError(f"inflation_mm = {inflation_mm}: must be a finite number >= 0")
        dims = tuple(int(n) for n in shape)
        if len(dims) != 3 or min(dims) < 1:
            raise ValueError(f"shape = {tuple(shape)}: must be three cell counts >= 1")
        self.shape: tuple[int, int, int] = (dims[0], dims[1], dims[2])
        self.cell_mm = float(cell_mm)
        self.inflation_mm = float(inflation_mm)
        self.raw: BoolArray = np.zeros(self.shape, dtype=np.bool_)
        self.occupied: BoolArray = np.zeros(self.shape, dtype=np.bool_)
        self.limits: BoolArray = np.zeros(self.shape, dtype=np.bool_)
        self.owner: npt.NDArray[np.int16] = np.zeros(self.shape, dtype=np.int16)
        self.names: list[str] = ["free"]

    def __repr__(self) -> str:
        return (
            f"Workspace(origin_mm={self.origin_mm.tolist()}, cell_mm={self.cell_mm}, "
            f"shape={self.shape}, inflation_mm={self.inflation_mm}, "
            f"occupied={int(self.occupied.sum())} cells)"
        )

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_bounds(
        cls,
        lo_mm: npt.ArrayLike,
        hi_mm: npt.ArrayLike,
        cell_mm: float,
        inflation_mm: float = 0.0,
    ) -> Workspace:
        """Grid whose cells tile the box ``[lo_mm, hi_mm]`` of B (mm), starting at ``lo_mm``.

        The last cell along an axis may reach past ``hi_mm`` by less than a cell.
        """
        lo = np.asarray(lo_mm, dtype=np.float64)
        hi = np.asarray(hi_mm, dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
            raise ValueError(f"bounds {list(lo)} .. {list(hi)} mm: need three values, hi > lo")
        if not (math.isfinite(cell_mm) and cell_mm > 0):
            raise ValueError(f"cell_mm = {cell_mm}: must be a finite number > 0")
        n = np.ceil((hi - lo) / cell_mm - 1e-9).astype(int)
        shape = (int(n[0]), int(n[1]), int(n[2]))
        return cls(lo + 0.5 * cell_mm, cell_mm, shape, inflation_mm)

    @property
    def lo_mm(self) -> FloatArray:
        """Lower corner of the grid (mm, B)."""
        out: FloatArray = self.origin_mm - 0.5 * self.cell_mm
        return out

    @property
    def hi_mm(self) -> FloatArray:
        """Upper corner of the grid (mm, B)."""
        out: FloatArray = self.lo_mm + np.array(self.shape) * self.cell_mm
        return out

    def copy(self) -> Workspace:
        """A deep copy (masks and names)."""
        ws = Workspace(self.origin_mm.copy(), self.cell_mm, self.shape, self.inflation_mm)
        ws.raw[...] = self.raw
        ws.occupied[...] = self.occupied
        ws.limits[...] = self.limits
        ws.owner[...] = self.owner
        ws.names = list(self.names)
        return ws

    # ------------------------------------------------------------------ conversions

    def to_cell_coords(self, points_mm: npt.ArrayLike) -> FloatArray:
        """B points (..., 3) mm -> continuous cell coordinates (cell centres are integers)."""
        p = np.asarray(points_mm, dtype=np.float64)
        out: FloatArray = (p - self.origin_mm) / self.cell_mm
        return out

    def cell_of(self, points_mm: npt.ArrayLike) -> IntArray:
        """B points (..., 3) mm -> index of the cell containing each point (may be outside
        the grid; check with :meth:`in_grid`). A point on a face goes to the upper cell."""
        return np.floor(self.to_cell_coords(points_mm) + 0.5).astype(np.int64)

    def centre_mm(self, cells: npt.ArrayLike) -> FloatArray:
        """Cell indices (..., 3) -> B coordinates (mm) of their centres."""
        c = np.asarray(cells, dtype=np.float64)
        out: FloatArray = self.origin_mm + c * self.cell_mm
        return out

    def in_grid(self, cells: npt.ArrayLike) -> BoolArray:
        """Which cell indices (..., 3) lie inside the grid."""
        c = np.asarray(cells)
        out: BoolArray = np.all((c >= 0) & (c < np.array(self.shape)), axis=-1)
        return out

    def cell_tuple(self, point_mm: npt.ArrayLike) -> Cell:
        """The cell containing one B point (mm), as a tuple (may be outside the grid)."""
        c = self.cell_of(np.asarray(point_mm, dtype=np.float64).reshape(3))
        return (int(c[0]), int(c[1]), int(c[2]))

    def _index_box(
        self, lo_mm: FloatArray, hi_mm: FloatArray, pad_mm: float
    ) -> tuple[slice, slice, slice] | None:
        """Index slices of the cells whose centres may lie in [lo - pad, hi + pad]."""
        lo = np.ceil((lo_mm - pad_mm - self.origin_mm) / self.cell_mm - 1e-9).astype(int)
        hi = np.floor((hi_mm + pad_mm - self.origin_mm) / self.cell_mm + 1e-9).astype(int) + 1
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, np.array(self.shape))
        if np.any(hi <= lo):
            return None
        return (
            slice(int(lo[0]), int(hi[0])),
            slice(int(lo[1]), int(hi[1])),
            slice(int(lo[2]), int(hi[2])),
        )

    def _centres(
        self, box: tuple[slice, slice, slice]
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Centre coordinates (mm) of the cells in an index box, as broadcastable axes."""
        axes = [
            self.origin_mm[a] + np.arange(box[a].start, box[a].stop) * self.cell_mm
            for a in range(3)
        ]
        return axes[0][:, None, None], axes[1][None, :, None], axes[2][None, None, :]

    def _register(self, name: str) -> int:
        if len(self.names) >= np.iinfo(np.int16).max:
            raise ValueError(f"too many obstacles in one workspace (adding {name!r})")
        self.names.append(name)
        return len(self.names) - 1

    def _apply(
        self,
        box: tuple[slice, slice, slice],
        raw: BoolArray | None,
        blocked: BoolArray,
        code: int,
    ) -> None:
        owner = self.owner[box]
        occupied = self.occupied[box]
        np.copyto(owner, code, where=blocked & ~occupied)
        if raw is not None:
            # the solid itself names the cell, even if another's clearance got it first
            solid = self.raw[box]
            np.copyto(owner, code, where=raw & ~solid)
            solid |= raw
        occupied |= blocked

    # ------------------------------------------------------------------ marking

    def mark_belt(self, top_mm: float = 0.0, name: str = "belt") -> None:
        """Mark the belt: everything at or below ``z = top_mm`` (B, mm), inflated upwards."""
        code = self._register(name)
        z = self.origin_mm[2] + np.arange(self.shape[2]) * self.cell_mm
        raw = z <= top_mm
        blocked = z <= top_mm + self.inflation_mm
        grids = (self.owner, self.occupied, self.raw)
        if not all(g.flags.c_contiguous for g in grids):
            full = (slice(None), slice(None), slice(None))
            self._apply(
                full, np.broadcast_to(raw, self.shape), np.broadcast_to(blocked, self.shape), code
            )
            return
        # As _apply, one z layer at a time (a layer is all raw, or all blocked, or not).
        nz = self.shape[2]
        owner, occupied, solid = (g.reshape(-1, nz) for g in grids)
        for k in np.flatnonzero(raw | blocked).tolist():
            if blocked[k]:
                np.copyto(owner[:, k], code, where=~occupied[:, k])
            if raw[k]:
                # the solid itself names the cell, even if another's clearance got it first
                np.copyto(owner[:, k], code, where=~solid[:, k])
                solid[:, k] = True
            if blocked[k]:
                occupied[:, k] = True

    def mark_box(self, lo_mm: npt.ArrayLike, hi_mm: npt.ArrayLike, name: str = "box") -> None:
        """Mark an axis-aligned box ``[lo_mm, hi_mm]`` of B (mm) as an obstacle.

        Inflation is exact: a cell is blocked when its centre is within ``inflation_mm``
        of the box. For a part fixed in the machine frame use
        :func:`machine_box_in_belt_frame` first.
        """
        lo = np.asarray(lo_mm, dtype=np.float64)
        hi = np.asarray(hi_mm, dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(hi < lo):
            raise ValueError(f"box {name!r}: {list(lo)} .. {list(hi)} mm: need hi >= lo")
        code = self._register(name)
        box = self._index_box(lo, hi, self.inflation_mm)
        if box is None:
            return
        cx, cy, cz = self._centres(box)
        ex = np.maximum(np.maximum(lo[0] - cx, cx - hi[0]), 0.0)
        ey = np.maximum(np.maximum(lo[1] - cy, cy - hi[1]), 0.0)
        ez = np.maximum(np.maximum(lo[2] - cz, cz - hi[2]), 0.0)
        d2 = ex * ex + ey * ey + ez * ez
        raw = d2 <= 0.0
        blocked = d2 <= self.inflation_mm**2
        self._apply(box, raw, blocked, code)

    def mark_outside(
        self, lo_mm: npt.ArrayLike, hi_mm: npt.ArrayLike, name: str = "outside the tool's reach"
    ) -> None:
        """Block every cell whose centre lies outside the box ``[lo_mm, hi_mm]`` of B (mm).

        For the gantry's reach (see :func:`reach_in_belt_frame`). Not inflated: the
        limit applies to the tool centre itself. Sets ``limits`` and ``occupied``.
        """
        lo = np.asarray(lo_mm, dtype=np.float64)
        hi = np.asarray(hi_mm, dtype=np.float64)
        code = self._register(name)
        full = (slice(0, self.shape[0]), slice(0, self.shape[1]), slice(0, self.shape[2]))
        cx, cy, cz = self._centres(full)
        out = (
            ((cx < lo[0]) | (cx > hi[0]))
            | ((cy < lo[1]) | (cy > hi[1]))
            | ((cz < lo[2]) | (cz > hi[2]))
        )
        out = np.broadcast_to(out, self.shape)
        self.limits |= out
        self._apply(full, None, out, code)

    def mark_solid(self, solid: BoolArray, offset: npt.ArrayLike, name: str = "object") -> None:
        """Mark a solid given as a boolean block of cells whose (0, 0, 0) sits at cell
        index ``offset`` (may reach outside the grid), and inflate it.

        The solid is its cells' cubes (the voxels). A cell is blocked when its centre
        is within ``inflation_mm`` of one of them (not of their centres: that would
        leave the tool up to half a cell diagonal less room than planned). Exact, by a
        separable min-plus transform (see :func:`cube_distance_sq`).
        """
        solid = np.asarray(solid, dtype=np.bool_)
        code = self._register(name)
        if not solid.any():
            return
        reach = math.floor(self.inflation_mm / self.cell_mm + 0.5 + 1e-9)
        off = np.asarray(offset, dtype=np.int64)
        # the solid, padded by the inflation's reach, in its own index frame
        big = np.zeros(tuple(np.array(solid.shape) + 2 * reach), dtype=np.bool_)
        big[
            reach : reach + solid.shape[0],
            reach : reach + solid.shape[1],
            reach : reach + solid.shape[2],
        ] = solid
        if self.inflation_mm > 0:
            d2 = cube_distance_sq(big, reach) * self.cell_mm**2
            blocked = d2 <= self.inflation_mm**2 + 1e-9
        else:
            blocked = big
        start = off - reach
        lo = np.maximum(start, 0)
        hi = np.minimum(start + np.array(big.shape), np.array(self.shape))
        if np.any(hi <= lo):
            return
        src = tuple(slice(int(a - b), int(c - b)) for a, b, c in zip(lo, start, hi, strict=True))
        box = (
            slice(int(lo[0]), int(hi[0])),
            slice(int(lo[1]), int(hi[1])),
            slice(int(lo[2]), int(hi[2])),
        )
        self._apply(box, big[src], blocked[src], code)

    def mark_implicit(
        self,
        inside: InsideTest,
        lo_mm: npt.ArrayLike,
        hi_mm: npt.ArrayLike,
        name: str = "object",
    ) -> None:
        """Mark a solid given by an inside test, within its bounding box ``[lo_mm, hi_mm]``.

        ``inside(points_mm)`` takes an (N, 3) array of B points (mm) and returns N
        booleans (True inside). It is evaluated once, vectorised, at the centres of the
        cells in the bounding box (the solid must lie inside that box).
        """
        lo = np.asarray(lo_mm, dtype=np.float64)
        hi = np.asarray(hi_mm, dtype=np.float64)
        i0 = np.ceil((lo - self.origin_mm) / self.cell_mm - 1e-9).astype(np.int64)
        i1 = np.floor((hi - self.origin_mm) / self.cell_mm + 1e-9).astype(np.int64) + 1
        dims = np.maximum(i1 - i0, 0)
        if np.any(dims == 0):
            self._register(name)
            return
        axes = [self.origin_mm[a] + np.arange(i0[a], i1[a]) * self.cell_mm for a in range(3)]
        gx, gy, gz = np.meshgrid(*axes, indexing="ij")
        pts = np.stack((gx.ravel(), gy.ravel(), gz.ravel()), axis=1)
        result = np.asarray(inside(pts), dtype=np.bool_).reshape(-1)
        if result.size != pts.shape[0]:
            raise ValueError(
                f"inside test of {name!r} returned {result.size} values for {pts.shape[0]} points"
            )
        self.mark_solid(result.reshape(tuple(int(d) for d in dims)), i0, name)

    def mark_point_cloud(
        self,
        points_mm: npt.ArrayLike,
        normals: npt.ArrayLike | None = None,
        fill: str = "columns",
        name: str = "object",
    ) -> None:
        """Mark a solid known by samples of its surface (vision output), in B (mm).

        ``points_mm`` (N, 3); ``normals`` (N, 3) outward unit normals, needed for
        ``fill="closed"``.

        * ``fill="columns"`` (for an object lying on the belt seen from above): each
          column of cells is solid from the belt up to the highest sample in it; columns
          inside the footprint without a sample take the highest of their neighbours,
          and holes in the footprint are filled. Conservative: overhangs become solid.
        * ``fill="closed"`` (for a closed, densely sampled surface): a cell is inside
          when its centre lies behind the nearest sample's tangent plane,
          ``(c - p) . n < 0``, within the samples' bounding box.
        """
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        if pts.shape[0] == 0:
            self._register(name)
            return
        if fill == "columns":
            solid, offset = self._columns(pts)
        elif fill == "closed":
            if normals is None:
                raise ValueError(f"point cloud {name!r}: fill='closed' needs normals")
            nrm = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
            if nrm.shape != pts.shape:
                raise ValueError(
                    f"point cloud {name!r}: {nrm.shape[0]} normals for {pts.shape[0]} points"
                )
            solid, offset = self._closed(pts, nrm)
        else:
            raise ValueError(
                f"point cloud {name!r}: fill = {fill!r}: expected 'columns' or 'closed'"
            )
        self.mark_solid(solid, offset, name)

    def _columns(self, pts: FloatArray) -> tuple[BoolArray, IntArray]:
        ij = np.floor((pts[:, :2] - self.origin_mm[:2]) / self.cell_mm + 0.5).astype(np.int64)
        i0 = ij.min(axis=0) - 1
        dims = ij.max(axis=0) - i0 + 2
        top = np.full((int(dims[0]), int(dims[1])), -np.inf)
        loc = ij - i0
        np.maximum.at(top, (loc[:, 0], loc[:, 1]), pts[:, 2])
        seen = np.isfinite(top)
        footprint = ndimage.binary_fill_holes(ndimage.binary_closing(seen, np.ones((3, 3))) | seen)
        # columns of the footprint without a sample: highest neighbour height, repeated
        missing = footprint & ~seen
        filled = top.copy()
        while missing.any():
            grown = ndimage.grey_dilation(np.where(np.isfinite(filled), filled, -1e30), size=(3, 3))
            take = missing & (grown > -1e29)
            if not take.any():
                break
            filled[take] = grown[take]
            missing &= ~take
        filled[~footprint] = -np.inf
        zc = self.origin_mm[2] + np.arange(self.shape[2]) * self.cell_mm
        solid = zc[None, None, :] <= filled[:, :, None]
        return solid, np.array([i0[0], i0[1], 0], dtype=np.int64)

    def _closed(self, pts: FloatArray, nrm: FloatArray) -> tuple[BoolArray, IntArray]:
        from scipy.spatial import cKDTree

        lo = np.floor((pts.min(axis=0) - self.origin_mm) / self.cell_mm).astype(np.int64)
        hi = np.ceil((pts.max(axis=0) - self.origin_mm) / self.cell_mm).astype(np.int64) + 1
        axes = [self.origin_mm[a] + np.arange(lo[a], hi[a]) * self.cell_mm for a in range(3)]
        gx, gy, gz = np.meshgrid(*axes, indexing="ij")
        centres = np.stack((gx.ravel(), gy.ravel(), gz.ravel()), axis=1)
        _, nearest = cKDTree(pts).query(centres)
        side = np.einsum("ij,ij->i", centres - pts[nearest], nrm[nearest])
        solid = (side < 0.0).reshape(gx.shape)
        return solid, lo

    # ------------------------------------------------------------------ queries

    def blocked_by(self, cell: Sequence[int]) -> str:
        """Name of what blocks a cell ("free" if nothing), for messages."""
        return self.names[int(self.owner[tuple(int(c) for c in cell)])]

    def crop(self, lo_cell: npt.ArrayLike, hi_cell: npt.ArrayLike) -> tuple[Workspace, IntArray]:
        """Sub-workspace of the cells ``lo_cell <= index < hi_cell`` (clipped to the grid).

        Returns it and the index offset to add to its cells to get this grid's cells.
        """
        lo = np.clip(np.asarray(lo_cell, dtype=np.int64), 0, np.array(self.shape))
        hi = np.clip(np.asarray(hi_cell, dtype=np.int64), 0, np.array(self.shape))
        if np.any(hi <= lo):
            raise ValueError(f"empty crop {list(lo)} .. {list(hi)} of a grid of shape {self.shape}")
        box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
        shape = (int(hi[0] - lo[0]), int(hi[1] - lo[1]), int(hi[2] - lo[2]))
        ws = Workspace(self.centre_mm(lo), self.cell_mm, shape, self.inflation_mm)
        ws.raw[...] = self.raw[box]
        ws.occupied[...] = self.occupied[box]
        ws.limits[...] = self.limits[box]
        ws.owner[...] = self.owner[box]
        ws.names = list(self.names)
        return ws, lo

    def crop_around(
        self, start: Sequence[int], goal: Sequence[int], margin_cells: int
    ) -> tuple[Workspace, IntArray]:
        """Crop to the box spanned by two cells plus ``margin_cells`` on every side.

        Note: a path may need to leave such a crop; ``plan_path(..., crop_margin=m)``
        crops with a certificate instead. Returns the crop and its index offset.
        """
        s = np.asarray(start, dtype=np.int64)
        g = np.asarray(goal, dtype=np.int64)
        return self.crop(np.minimum(s, g) - margin_cells, np.maximum(s, g) + margin_cells + 1)
