"""Shared-memory transport between the scan process and the others.

The 2 ms scan runs alone in its process; the operations process (control
socket, metrics, records, recipe parsing), the vision workers and the camera
side meet it only through the blocks of this package. None of them blocks the
scan or pickles on its side.

* :mod:`controller.ipc.ring` - ``RingWriter`` / ``RingReader``: a lock-free
  single-producer single-consumer ring of fixed-size slots; a full ring drops and
  counts, sequence numbers show the reader what was lost.
* :mod:`controller.ipc.latest` - ``LatestWriter`` / ``LatestReader``: a
  latest-value block under a seqlock, for the status snapshot.
* :mod:`controller.ipc.arena` - ``SurfaceWriter`` / ``SurfaceReader``: slabs for
  an inspection's surface points, referenced from the inspection record.
* :mod:`controller.ipc.records` - struct codecs: status, commands and replies,
  cell events, capture requests, inspections.
* :mod:`controller.ipc.recipe` - the validated recipe as a bounded msgpack record.
* :mod:`controller.ipc.shm` - named blocks with a checked header (create, attach,
  unlink).

A cell uses one ring per direction and peer (each has one writer and one
reader): commands and recipes into the scan from operations, events and replies
out to operations, capture requests out to the camera/vision side, inspections
in from each vision worker (with that worker's surface arena), and the status
block. Sizes that fit the records: see :data:`RING_SLOTS`.
"""

from __future__ import annotations

from typing import Final

from controller.ipc.arena import SurfaceReader, SurfaceRef, SurfaceWriter
from controller.ipc.errors import IpcError, LayoutMismatchError, RecordError
from controller.ipc.latest import LatestReader, LatestWriter
from controller.ipc.records import SCHEMA_VERSION
from controller.ipc.ring import RingReader, RingWriter

RING_SLOTS: Final[dict[str, tuple[int, int]]] = {
    "commands": (64, 64),
    "recipes": (4, 16 * 1024),
    "events": (1024, 320),
    "captures": (64, 192),
    "inspections": (8, 2560),
}
"""Suggested (capacity, slot bytes) per ring; every record of the ring fits a slot.
An inspection ring's capacity stays below its surface arena's slabs (16)."""

__all__ = [
    "RING_SLOTS",
    "SCHEMA_VERSION",
    "IpcError",
    "LatestReader",
    "LatestWriter",
    "LayoutMismatchError",
    "RecordError",
    "RingReader",
    "RingWriter",
    "SurfaceReader",
    "SurfaceRef",
    "SurfaceWriter",
]
