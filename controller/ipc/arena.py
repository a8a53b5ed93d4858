"""The surface arena: large point arrays beside the inspection ring.

An inspection's optional surface (an (N, 3) float64 array of points in the
object's belt frame B, mm; the pipeline sends 46 x 90 = 4140 points, 97 KiB) is
too large for a ring slot. The vision worker writes it into one of the arena's
``slabs`` fixed-size slabs, round robin, and puts a :class:`SurfaceRef` (slab,
point count, the slab's sequence word) into the inspection record it then
publishes on the ring. The reader copies the points out when it takes the
inspection.

Each slab is a small seqlock: the writer makes the slab's sequence word odd,
writes the points and their CRC-32, and makes it even again; the reference
carries that even value. :meth:`SurfaceReader.get` copies the slab and accepts
the copy only when the sequence word before and after the copy equals the
reference's and the CRC matches, so it never returns a slab the writer has reused
(it returns ``None`` and counts ``overwritten`` instead) nor a torn one. One
writer, one reader per arena, like the ring it goes with.

Sizing: give the arena more slabs than its ring has slots. A producer that
writes a surface, then the record (waiting for room or dropping it), reuses a
slab only after at least ``slabs - 1`` later records were offered; with ``slabs >
capacity`` the record that referenced it has left the ring by then, and a reader
that takes the surface right after polling the record gets it.

Layout (native byte order)::

    0    magic b"CELLSURF" u64 | layout_version u32 | schema u32
    16   slabs u32 | max_points u32 | slab_stride u32
    64   slab[i] at 128 + i * slab_stride:
           0  seq u64 | 8 points u32 | 12 crc u32 | 64 points (max_points x 3 x float64)
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controller.ipc.errors import LayoutMismatchError
from controller.ipc.shm import ShmBlock, align, magic_of

SURF_MAGIC = magic_of(b"CELLSURF")
SURF_LAYOUT_VERSION = 1
HEADER_BYTES = 128
SLAB_HEADER_BYTES = 64
POINT_BYTES = 3 * 8
DEFAULT_MAX_POINTS = 8192
"""Points per slab by default: the pipeline's 4140 and the oracle's 1500 fit."""
DEFAULT_SLABS = 16
"""Slabs by default: more than the inspection ring's capacity (see the module doc)."""

_GEOMETRY = struct.Struct("=III")  # at byte 16
_POINTS_CRC = struct.Struct("=II")  # at slab byte 8


@dataclass(frozen=True)
class SurfaceRef:
    """Where an inspection's surface lies in the arena.

    Attributes:
        slab: slab index.
        points: number of points (rows of the (N, 3) array).
        seq: the slab's sequence word after the write (even, > 0).
    """

    slab: int
    points: int
    seq: int


class _ArenaBase:
    def __init__(self, block: ShmBlock) -> None:
        self._block = block
        self.name = block.name
        self._buf = block.buf
        slabs, max_points, stride = _GEOMETRY.unpack_from(block.buf, 16)
        self.slabs: int = slabs
        self.max_points: int = max_points
        self._stride: int = stride
        # a u64 view over the whole arena, for the slabs' sequence words
        self._words = block.buf[: HEADER_BYTES + slabs * stride].cast("Q")

    def _slab(self, i: int) -> int:
        return HEADER_BYTES + i * self._stride

    def _points_view(self, i: int, n: int) -> NDArray[np.float64]:
        start = self._slab(i) + SLAB_HEADER_BYTES
        return np.frombuffer(self._buf, np.float64, n * 3, start).reshape(n, 3)

    def close(self) -> None:
        """Unmap the arena in this process."""
        self._words.release()
        self._block.close()

    def unlink(self) -> None:
        """Remove the arena's name (creator only)."""
        self._block.unlink()


class SurfaceWriter(_ArenaBase):
    """The vision worker's end of an arena."""

    def __init__(self, block: ShmBlock) -> None:
        super().__init__(block)
        self._next = 0
        self.too_large = 0
        """Surfaces refused because they had more than ``max_points`` points."""

    @classmethod
    def create(
        cls,
        name: str | None,
        schema: int,
        slabs: int = DEFAULT_SLABS,
        max_points: int = DEFAULT_MAX_POINTS,
        replace: bool = False,
    ) -> SurfaceWriter:
        """Create an arena of ``slabs`` slabs of ``max_points`` points and be its writer.

        Raises:
            ValueError: slabs not in [1, 1024] or max_points not in [1, 2**20].
        """
        if not 1 <= slabs <= 1024:
            raise ValueError(f"surface arena {name!r}: slabs = {slabs}: must be in [1, 1024]")
        if not 1 <= max_points <= 1 << 20:
            raise ValueError(
                f"surface arena {name!r}: max_points = {max_points}: must be in [1, 2**20]"
            )
        stride = align(SLAB_HEADER_BYTES + max_points * POINT_BYTES)
        block = ShmBlock.create(name, HEADER_BYTES + slabs * stride, HEADER_BYTES, replace)
        _GEOMETRY.pack_into(block.buf, 16, slabs, max_points, stride)
        block.write_preamble(SURF_MAGIC, SURF_LAYOUT_VERSION, schema)
        return cls(block)

    @classmethod
    def attach(cls, name: str, schema: int) -> SurfaceWriter:
        """Attach as the writer to an arena another process created."""
        return cls(attach_arena(name, schema))

    def put(self, points: NDArray[np.floating] | None) -> SurfaceRef | None:
        """Copy an (N, 3) array into the next slab; ``None`` for no points, for
        ``None``, or when N exceeds ``max_points`` (counted in ``too_large``).

        Raises:
            ValueError: ``points`` is not of shape (N, 3).
        """
        if points is None:
            return None
        arr = np.asarray(points)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ValueError(
                f"surface arena {self.name!r}: points of shape {arr.shape}, not (N, 3)"
            )
        n = int(arr.shape[0])
        if n == 0:
            return None
        if n > self.max_points:
            self.too_large += 1
            return None
        i = self._next
        self._next = (i + 1) % self.slabs
        word = self._slab(i) // 8
        seq: int = self._words[word] + 1  # odd: being written
        self._words[word] = seq
        view = self._points_view(i, n)
        view[...] = arr
        _POINTS_CRC.pack_into(self._buf, self._slab(i) + 8, n, zlib.crc32(view.data))
        seq += 1
        self._words[word] = seq  # even: done
        return SurfaceRef(i, n, seq)


def attach_arena(name: str, schema: int) -> ShmBlock:
    """Open a surface arena by name and check its versions.

    Raises:
        FileNotFoundError: no arena of that name.
        LayoutMismatchError: another layout version or record schema.
    """
    block = ShmBlock.attach(name, "surface arena", SURF_MAGIC, HEADER_BYTES)
    try:
        block.check_versions("surface arena", SURF_LAYOUT_VERSION, schema)
        slabs, max_points, stride = _GEOMETRY.unpack_from(block.buf, 16)
        if stride < SLAB_HEADER_BYTES + max_points * POINT_BYTES or (
            HEADER_BYTES + slabs * stride > len(block.buf)
        ):
            raise LayoutMismatchError(
                f"surface arena {name!r}: {slabs} slabs of {stride} bytes do not fit"
                f" {len(block.buf)} bytes"
            )
    except BaseException:
        block.close()
        raise
    return block


class SurfaceReader(_ArenaBase):
    """The scan process's end of an arena."""

    def __init__(self, block: ShmBlock) -> None:
        super().__init__(block)
        self.overwritten = 0
        """References whose slab had been reused (or torn) when they were read."""

    @classmethod
    def attach(cls, name: str, schema: int) -> SurfaceReader:
        """Attach to an arena by name (see :func:`attach_arena`)."""
        return cls(attach_arena(name, schema))

    def get(self, ref: SurfaceRef) -> NDArray[np.float64] | None:
        """A read-only copy of the referenced (N, 3) points, or ``None`` if the slab no
        longer holds them (counted in ``overwritten``)."""
        if not (0 <= ref.slab < self.slabs and 0 < ref.points <= self.max_points):
            self.overwritten += 1
            return None
        word = self._slab(ref.slab) // 8
        if self._words[word] != ref.seq:
            self.overwritten += 1
            return None
        n, crc = _POINTS_CRC.unpack_from(self._buf, self._slab(ref.slab) + 8)
        out = self._points_view(ref.slab, ref.points).copy()
        if self._words[word] != ref.seq or n != ref.points or zlib.crc32(out.data) != crc:
            self.overwritten += 1
            return None
        out.flags.writeable = False
        return out
