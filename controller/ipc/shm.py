"""Named POSIX shared-memory blocks with a checked header, shared by the ring,
the latest-value block and the surface arena.

Every block starts with the same 64-byte preamble (native byte order)::

    0   magic           u64   what the block is (b"CELLRING", b"CELLLATE", b"CELLSURF")
    8   layout_version  u32   the byte layout of this kind of block (LAYOUT_VERSION)
    12  schema          u32   the record schema the producer writes (records.SCHEMA_VERSION)
    16  ...             kind-specific geometry (capacity, slot size, ...)

The creator (the parent process) writes the preamble and geometry last-but-one
and the magic last; :meth:`ShmBlock.attach` refuses a block whose magic, layout
version or schema differs from what the attaching build expects, with
:class:`~controller.ipc.errors.LayoutMismatchError`.

Index words (u64) are read and written through a ``memoryview`` cast to format
``"Q"`` (native unsigned 64-bit). CPython's memoryview packs a native item with one
``memcpy`` of 8 bytes at an 8-aligned address, which the C compiler emits as one
8-byte load or store; aligned 8-byte loads and stores are single-copy atomic on
x86-64 and on aarch64, so an index is never seen half-written. (``struct`` with a
``"<"`` or ``"="`` prefix packs byte by byte and is not used for index words.)

Resource tracking: Python 3.11's ``SharedMemory`` registers every block it opens
with the ``multiprocessing`` resource tracker, which unlinks what is still
registered when the tracker process ends, and children started by
``multiprocessing`` share their parent's tracker. So that a child that exits (or a
process started by systemd that attaches) never unlinks a block the others use,
every block is unregistered right after it is opened, and the name's life is
explicit: the creator calls :meth:`ShmBlock.unlink` when it is done. A block left
behind by a creator that crashed stays in ``/dev/shm``; ``create(..., replace=True)``
removes such a stale block first.
"""

from __future__ import annotations

import _posixshmem
import contextlib
import mmap
import struct
from multiprocessing import resource_tracker, shared_memory

from controller.ipc.errors import IpcError, LayoutMismatchError

CACHE_LINE = 64
"""Bytes; fields written by different processes live on different cache lines."""
PREAMBLE = struct.Struct("=QII")
"""magic, layout version, schema (native byte order, standard sizes, no padding)."""
WORD_MAGIC = 0


def align(n: int, to: int = CACHE_LINE) -> int:
    """``n`` rounded up to a multiple of ``to``."""
    return (n + to - 1) // to * to


def magic_of(tag: bytes) -> int:
    """The u64 magic of an 8-byte ASCII tag (as a native-order word)."""
    if len(tag) != 8:
        raise ValueError(f"a block magic is 8 bytes, got {tag!r}")
    value: int = struct.unpack("=Q", tag)[0]
    return value


class ShmBlock:
    """One named shared-memory block: its buffer, its u64 header words, its owner.

    Use :meth:`create` in the parent and :meth:`attach` in the other processes.
    ``words`` is a ``memoryview`` of format ``"Q"`` over the first ``header_bytes``
    bytes (``words[i]`` is the u64 at byte ``8 * i``); ``buf`` is the whole block.
    """

    def __init__(self, shm: shared_memory.SharedMemory, header_bytes: int, owner: bool) -> None:
        self._shm = shm
        self.name: str = shm.name
        self.owner = owner
        buf = shm.buf
        if buf is None:  # typeshed: None only after close()
            raise IpcError(f"shared block {shm.name!r} is closed")
        self.buf: memoryview = buf
        self.words: memoryview = buf[:header_bytes].cast("Q")
        # struct.pack_into / unpack_from take half the time on the mmap itself as on
        # a memoryview of it (CPython 3.11: 0.11 vs 0.23 us); slices use ``buf``.
        raw = getattr(shm, "_mmap", None)
        self.raw: mmap.mmap | memoryview = raw if isinstance(raw, mmap.mmap) else buf
        self._closed = False

    @classmethod
    def create(
        cls, name: str | None, size: int, header_bytes: int, replace: bool = False
    ) -> ShmBlock:
        """Create a block of ``size`` bytes (zeroed); ``name=None`` picks a free name.

        ``replace=True`` first removes a block of the same name (left by a crash).

        Raises:
            FileExistsError: a block of that name exists and ``replace`` is false.
        """
        if replace and name is not None:
            with contextlib.suppress(FileNotFoundError):
                _posixshmem.shm_unlink("/" + name.lstrip("/"))
        shm = shared_memory.SharedMemory(name=name, create=True, size=align(size, 8))
        _untrack(shm)
        return cls(shm, header_bytes, owner=True)

    @classmethod
    def attach(cls, name: str, kind: str, magic: int, header_bytes: int) -> ShmBlock:
        """Open an existing block by name; check that it is a ``kind`` at all.

        Raises:
            FileNotFoundError: no block of that name.
            LayoutMismatchError: the block is too small or not a ``kind``.
        """
        shm = shared_memory.SharedMemory(name=name, create=False)
        _untrack(shm)
        if shm.size < header_bytes:
            shm.close()
            raise LayoutMismatchError(
                f"{kind} {name!r}: {shm.size} bytes, smaller than its header ({header_bytes})"
            )
        found = PREAMBLE.unpack_from(shm.buf or b"", 0)[0]
        if found != magic:
            shm.close()
            raise LayoutMismatchError(
                f"{kind} {name!r}: magic {found:#018x} is not a {kind}'s ({magic:#018x})"
                " (not made by this project, or not initialised yet)"
            )
        return cls(shm, header_bytes, owner=False)

    def check_versions(self, kind: str, layout_version: int, schema: int) -> None:
        """Raise :class:`LayoutMismatchError` unless the preamble has these versions."""
        _magic, found_layout, found_schema = PREAMBLE.unpack_from(self.buf, 0)
        if found_layout != layout_version:
            raise LayoutMismatchError(
                f"{kind} {self.name!r}: layout version {found_layout},"
                f" this build reads version {layout_version}"
            )
        if found_schema != schema:
            raise LayoutMismatchError(
                f"{kind} {self.name!r}: record schema {found_schema},"
                f" this build expects schema {schema}"
            )

    def write_preamble(self, magic: int, layout_version: int, schema: int) -> None:
        """Creator only, after the geometry: versions first, the magic word last."""
        struct.pack_into("=II", self.buf, 8, layout_version, schema)
        self.words[WORD_MAGIC] = magic

    def close(self) -> None:
        """Release this process's mapping (idempotent); the block stays for the others."""
        if self._closed:
            return
        self._closed = True
        self.words.release()
        self.buf.release()
        try:
            self._shm.close()
        except BufferError as exc:  # a memoryview of the block is still alive somewhere
            raise IpcError(
                f"shared block {self.name!r}: a view of it is still in use, close that first"
            ) from exc

    def unlink(self) -> None:
        """Creator only: remove the name (mappings that are open stay valid)."""
        if not self.owner:
            raise IpcError(f"shared block {self.name!r}: only its creator unlinks it")
        with contextlib.suppress(FileNotFoundError):
            _posixshmem.shm_unlink(self._shm._name)  # type: ignore[attr-defined]


def _untrack(shm: shared_memory.SharedMemory) -> None:
    """Take ``shm`` off the resource tracker's list (see the module doc)."""
    resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
