"""A single-producer single-consumer ring of fixed-size slots in shared memory.

One process writes, one other process reads; neither ever waits for the other.
Each slot holds one record of up to ``slot_size`` payload bytes with its length,
so records of different sizes share a ring (the codecs in
:mod:`controller.ipc.records` have fixed sizes; the recipe ring carries
variable-length records up to its slot size). A fixed slot per record keeps
wrap-around trivial: a record never straddles the end of the buffer.

Layout (native byte order; offsets in bytes)::

    0    magic b"CELLRING" u64 | layout_version u32 | schema u32
    16   capacity u32 (slots, a power of two) | slot_size u32 (payload bytes)
    24   slot_stride u32 | flags u32 (bit 0: slots carry a CRC-32)
    64   write_index u64   records published so far        (writer's cache line)
    72   dropped u64       records dropped because the ring was full
    128  read_index u64    records consumed so far         (reader's cache line)
    136  corrupt u64       slots skipped for a bad checksum
    192  slot[0], slot[1], ... each ``slot_stride`` bytes (a multiple of 64):
           0  crc u32      CRC-32 of bytes 4 .. 16 + length (0 without checksums)
           4  length u32   payload bytes
           8  seq u64      the record's sequence number
           16 payload

Indices grow without bound (u64); a slot is ``index & (capacity - 1)``. The ring
is empty when ``read_index == write_index`` and full when ``write_index -
read_index == capacity``. Only the writer stores ``write_index`` and ``dropped``;
only the reader stores ``read_index`` and ``corrupt``.

Sequence numbers: every record the writer is given gets the next number, whether
it is published or dropped, so ``seq == write_index + dropped`` at the time of the
write. A reader that sees ``seq`` jump by more than one knows how many records
were lost (:attr:`RingReader.lost`).

Memory ordering. The writer stores the slot (payload, length, seq, crc) and only
then the new ``write_index``; the reader loads ``write_index`` and only then the
slot; the reader stores the new ``read_index`` only after it has copied the slot,
and the writer loads ``read_index`` before it touches a slot.

* x86-64 (TSO): stores become visible to other cores in program order and loads
  are not reordered with older loads, so a reader that sees an index sees the
  slot written before it. CPython performs each of these steps in a separate C
  call (``struct.pack_into``, a memoryview item store) on memory reached through
  a pointer the compiler cannot see through, so the compiler keeps their order
  too. Index words are aligned 8-byte stores (see :mod:`controller.ipc.shm`).
  Checksums are not needed and are off by default.
* aarch64 (and other weakly ordered machines): a store may become visible before
  an older one, and CPython issues no barriers, so a reader could see the new
  ``write_index`` before the slot. There the ring is created with CRC-32 slots
  (the default off x86-64): the reader recomputes the CRC over what it sees and,
  on a mismatch, treats the slot as not yet published and tries again at its next
  poll; stores drain in nanoseconds. The reader's ``read_index`` store depends on
  the outcome of that check (a control dependency on the loaded data), so it
  cannot overtake the loads of the slot, and the writer's slot stores depend on its
  load of ``read_index`` in the same way. A slot that keeps failing for
  ``CORRUPT_AFTER_POLLS`` polls is skipped and counted in ``corrupt``.

A write never blocks and allocates little: :meth:`RingWriter.put_record` packs a
codec's record straight into the slot with ``struct.pack_into``.
"""

from __future__ import annotations

import platform
import struct
import zlib
from typing import Any, Protocol

from controller.ipc.errors import IpcError, LayoutMismatchError, RecordError
from controller.ipc.shm import CACHE_LINE, ShmBlock, align, magic_of

RING_MAGIC = magic_of(b"CELLRING")
RING_LAYOUT_VERSION = 1
HEADER_BYTES = 192
SLOT_HEADER_BYTES = 16
FLAG_CHECKSUM = 1
CORRUPT_AFTER_POLLS = 10_000
"""Polls of the same slot with a bad checksum before the reader skips it."""
MAX_CAPACITY = 1 << 20
MAX_SLOT_SIZE = 1 << 24

# u64 word indices in the header
_W_WRITE = 8  # byte 64
_W_DROPPED = 9  # byte 72
_W_READ = 16  # byte 128
_W_CORRUPT = 17  # byte 136
_GEOMETRY = struct.Struct("=IIII")  # at byte 16: capacity, slot_size, slot_stride, flags
_SLOT_HEAD = struct.Struct("=IIQ")  # crc, length, seq
_LEN_SEQ = struct.Struct("=IQ")  # at slot byte 4
_CRC = struct.Struct("=I")  # at slot byte 0

WEAK_MEMORY_ORDER = platform.machine().lower() not in ("x86_64", "amd64", "i386", "i686")
"""True where stores can become visible out of order (checksummed slots by default)."""


class Codec(Protocol):
    """What :meth:`RingWriter.put_record` needs from a record codec."""

    size: int

    def pack_into(self, buf: Any, offset: int, record: Any) -> int:
        """Pack ``record`` at ``buf[offset:]``; return the bytes written (<= ``size``)."""
        ...


class _RingBase:
    kind = "ring"

    def __init__(self, block: ShmBlock) -> None:
        self._block = block
        self.name = block.name
        self._buf = block.buf
        self._raw = block.raw  # for struct calls (see ShmBlock.raw)
        self._words = block.words
        capacity, slot_size, stride, flags = _GEOMETRY.unpack_from(block.buf, 16)
        self.capacity: int = capacity
        self.slot_size: int = slot_size
        self._stride: int = stride
        self._mask = capacity - 1
        self.checksum: bool = bool(flags & FLAG_CHECKSUM)

    @property
    def dropped(self) -> int:
        """Records the writer dropped because the ring was full (both sides see it)."""
        value: int = self._words[_W_DROPPED]
        return value

    @property
    def corrupt(self) -> int:
        """Slots the reader skipped after their checksum kept failing."""
        value: int = self._words[_W_CORRUPT]
        return value

    def pending(self) -> int:
        """Records published and not yet consumed (a snapshot; either side)."""
        w: int = self._words[_W_WRITE]
        r: int = self._words[_W_READ]
        return w - r

    def close(self) -> None:
        """Unmap the ring in this process (the creator also calls :meth:`unlink`)."""
        self._block.close()

    def unlink(self) -> None:
        """Remove the ring's name (creator only; see :class:`ShmBlock`)."""
        self._block.unlink()


def create_ring(
    name: str | None,
    capacity: int,
    slot_size: int,
    schema: int,
    checksum: bool | None = None,
    replace: bool = False,
) -> ShmBlock:
    """Create and initialise a ring's block; open it with :class:`RingWriter` or
    :class:`RingReader` (``RingWriter.create`` / ``RingReader.create`` do both).

    Args:
        name: the shared-memory name (``None``: a free one, see ``block.name``).
        capacity: slots, a power of two in [2, 2**20].
        slot_size: payload bytes per slot, in [1, 2**24].
        schema: the record schema the two sides agree on (``records.SCHEMA_VERSION``).
        checksum: CRC-32 per slot; ``None``: on where the memory order is weak.
        replace: remove a stale block of the same name first.

    Raises:
        ValueError: capacity or slot size out of range.
        FileExistsError: the name is taken and ``replace`` is false.
    """
    if capacity < 2 or capacity > MAX_CAPACITY or capacity & (capacity - 1):
        raise ValueError(
            f"ring {name!r}: capacity = {capacity}: must be a power of two in [2, 2**20]"
        )
    if not 0 < slot_size <= MAX_SLOT_SIZE:
        raise ValueError(f"ring {name!r}: slot_size = {slot_size}: must be in [1, 2**24]")
    use_crc = WEAK_MEMORY_ORDER if checksum is None else checksum
    stride = align(SLOT_HEADER_BYTES + slot_size, CACHE_LINE)
    block = ShmBlock.create(name, HEADER_BYTES + capacity * stride, HEADER_BYTES, replace)
    _GEOMETRY.pack_into(block.buf, 16, capacity, slot_size, stride, FLAG_CHECKSUM if use_crc else 0)
    block.write_preamble(RING_MAGIC, RING_LAYOUT_VERSION, schema)
    return block


def _attach(name: str, schema: int) -> ShmBlock:
    block = ShmBlock.attach(name, "ring", RING_MAGIC, HEADER_BYTES)
    try:
        block.check_versions("ring", RING_LAYOUT_VERSION, schema)
        capacity, slot_size, stride, _flags = _GEOMETRY.unpack_from(block.buf, 16)
        if (
            capacity < 2
            or capacity & (capacity - 1)
            or stride < SLOT_HEADER_BYTES + slot_size
            or HEADER_BYTES + capacity * stride > len(block.buf)
        ):
            raise LayoutMismatchError(
                f"ring {name!r}: geometry capacity={capacity} slot_size={slot_size}"
                f" stride={stride} does not fit its {len(block.buf)} bytes"
            )
    except BaseException:
        block.close()
        raise
    return block


class RingWriter(_RingBase):
    """The producing end of a ring. Exactly one process writes a given ring.

    Every ``put*`` call returns ``True`` when the record was published and
    ``False`` when the ring was full (the record is dropped and counted); it never
    waits and never raises for a full ring.
    """

    def __init__(self, block: ShmBlock) -> None:
        super().__init__(block)
        self._w: int = self._words[_W_WRITE]
        self._dropped: int = self._words[_W_DROPPED]

    @classmethod
    def create(
        cls,
        name: str | None,
        capacity: int,
        slot_size: int,
        schema: int,
        checksum: bool | None = None,
        replace: bool = False,
    ) -> RingWriter:
        """Create a ring (see :func:`create_ring`) and be its writer."""
        return cls(create_ring(name, capacity, slot_size, schema, checksum, replace))

    @classmethod
    def attach(cls, name: str, schema: int) -> RingWriter:
        """Attach to a ring another process created and be its writer.

        Raises:
            FileNotFoundError: no ring of that name.
            LayoutMismatchError: another layout version or record schema.
        """
        return cls(_attach(name, schema))

    @property
    def next_seq(self) -> int:
        """The sequence number the next record will get."""
        return self._w + self._dropped

    # The three put methods repeat the same few lines instead of calling helpers:
    # a Python call costs about as much as the rest of a small write.

    def put(self, payload: bytes | bytearray | memoryview) -> bool:
        """Copy ``payload`` (at most ``slot_size`` bytes) into the next slot.

        Raises:
            RecordError: the payload is longer than a slot (a programming error,
                independent of the ring's state).
        """
        n = len(payload)
        if n > self.slot_size:
            raise RecordError(f"ring {self.name!r}: record of {n} bytes > slot of {self.slot_size}")
        words, w = self._words, self._w
        if w - words[_W_READ] >= self.capacity:
            self._dropped += 1
            words[_W_DROPPED] = self._dropped
            return False
        buf, raw = self._buf, self._raw
        offset = HEADER_BYTES + (w & self._mask) * self._stride
        start = offset + SLOT_HEADER_BYTES
        buf[start : start + n] = payload
        _LEN_SEQ.pack_into(raw, offset + 4, n, w + self._dropped)
        if self.checksum:
            _CRC.pack_into(raw, offset, zlib.crc32(buf[offset + 4 : start + n]))
        self._w = w = w + 1
        words[_W_WRITE] = w  # publish: one aligned 8-byte store, after the slot
        return True

    def put_struct(self, st: struct.Struct, *values: Any) -> bool:
        """Pack ``values`` with ``st`` straight into the next slot.

        Raises:
            RecordError: ``st.size`` is larger than a slot.
            struct.error: the values do not fit ``st``.
        """
        n = st.size
        if n > self.slot_size:
            raise RecordError(f"ring {self.name!r}: struct of {n} bytes > slot of {self.slot_size}")
        words, w = self._words, self._w
        if w - words[_W_READ] >= self.capacity:
            self._dropped += 1
            words[_W_DROPPED] = self._dropped
            return False
        raw = self._raw
        offset = HEADER_BYTES + (w & self._mask) * self._stride
        st.pack_into(raw, offset + SLOT_HEADER_BYTES, *values)
        _LEN_SEQ.pack_into(raw, offset + 4, n, w + self._dropped)
        if self.checksum:
            buf = self._buf
            _CRC.pack_into(
                buf, offset, zlib.crc32(buf[offset + 4 : offset + SLOT_HEADER_BYTES + n])
            )
        self._w = w = w + 1
        words[_W_WRITE] = w  # publish: one aligned 8-byte store, after the slot
        return True

    def put_record(self, codec: Codec, record: Any) -> bool:
        """Pack ``record`` with ``codec`` straight into the next slot.

        Raises:
            RecordError: the codec's records are larger than a slot.
        """
        if codec.size > self.slot_size:
            raise RecordError(
                f"ring {self.name!r}: {type(codec).__name__} records of {codec.size} bytes"
                f" > slot of {self.slot_size}"
            )
        words, w = self._words, self._w
        if w - words[_W_READ] >= self.capacity:
            self._dropped += 1
            words[_W_DROPPED] = self._dropped
            return False
        raw = self._raw
        offset = HEADER_BYTES + (w & self._mask) * self._stride
        n = codec.pack_into(raw, offset + SLOT_HEADER_BYTES, record)
        _LEN_SEQ.pack_into(raw, offset + 4, n, w + self._dropped)
        if self.checksum:
            buf = self._buf
            _CRC.pack_into(
                buf, offset, zlib.crc32(buf[offset + 4 : offset + SLOT_HEADER_BYTES + n])
            )
        self._w = w = w + 1
        words[_W_WRITE] = w  # publish: one aligned 8-byte store, after the slot
        return True


class RingReader(_RingBase):
    """The consuming end of a ring. Exactly one process reads a given ring.

    :meth:`poll` and :meth:`poll_into` return at once: the oldest unread record,
    or nothing. Attributes after a successful poll: ``seq`` (its sequence number);
    always: ``lost`` (records missing from the sequence since this reader
    attached, i.e. dropped by the writer), ``torn`` (polls that found a slot whose
    checksum did not match yet).
    """

    def __init__(self, block: ShmBlock) -> None:
        super().__init__(block)
        self._r: int = self._words[_W_READ]
        self._expected: int | None = 0 if self._r == 0 else None
        self._bad_polls = 0
        self.seq = -1
        self.lost = 0
        self.torn = 0

    @classmethod
    def create(
        cls,
        name: str | None,
        capacity: int,
        slot_size: int,
        schema: int,
        checksum: bool | None = None,
        replace: bool = False,
    ) -> RingReader:
        """Create a ring (see :func:`create_ring`) and be its reader."""
        return cls(create_ring(name, capacity, slot_size, schema, checksum, replace))

    @classmethod
    def attach(cls, name: str, schema: int) -> RingReader:
        """Attach to a ring another process created and be its reader.

        Raises:
            FileNotFoundError: no ring of that name.
            LayoutMismatchError: another layout version or record schema.
        """
        return cls(_attach(name, schema))

    def _next_slot(self) -> tuple[int, int]:
        """(slot offset, payload length) of the oldest unread record, or (-1, 0)."""
        r = self._r
        if self._words[_W_WRITE] == r:
            return -1, 0
        offset = HEADER_BYTES + (r & self._mask) * self._stride
        crc, length, seq = _SLOT_HEAD.unpack_from(self._raw, offset)
        good = length <= self.slot_size
        if good and self.checksum:
            good = zlib.crc32(self._buf[offset + 4 : offset + SLOT_HEADER_BYTES + length]) == crc
        if not good:
            self.torn += 1
            self._bad_polls += 1
            if self._bad_polls < CORRUPT_AFTER_POLLS:
                return -1, 0
            self._bad_polls = 0
            self._words[_W_CORRUPT] = self._words[_W_CORRUPT] + 1
            self._advance()
            self._expected = None
            return -1, 0
        self._bad_polls = 0
        if self._expected is not None and seq > self._expected:
            self.lost += seq - self._expected
        self._expected = seq + 1
        self.seq = seq
        return offset, length

    def _advance(self) -> None:
        self._r += 1
        self._words[_W_READ] = self._r  # release the slot: one aligned 8-byte store

    def poll(self) -> bytes | None:
        """The oldest unread record's payload (a copy), or ``None`` if there is none."""
        offset, length = self._next_slot()
        if offset < 0:
            return None
        start = offset + SLOT_HEADER_BYTES
        data = bytes(self._buf[start : start + length])
        self._r += 1
        self._words[_W_READ] = self._r  # release the slot, after the copy
        return data

    def poll_into(self, dst: bytearray | memoryview) -> int:
        """Copy the oldest unread record's payload into ``dst[:n]``; return ``n``, or
        -1 if there is none.

        Raises:
            IpcError: ``dst`` is shorter than the record (the record stays unread).
        """
        offset, length = self._next_slot()
        if offset < 0:
            return -1
        if length > len(dst):
            raise IpcError(f"ring {self.name!r}: record of {length} bytes > buffer of {len(dst)}")
        start = offset + SLOT_HEADER_BYTES
        dst[:length] = self._buf[start : start + length]
        self._r += 1
        self._words[_W_READ] = self._r  # release the slot, after the copy
        return length

    def drain(self, limit: int) -> list[bytes]:
        """Up to ``limit`` records (copies), oldest first; fewer when the ring empties."""
        out: list[bytes] = []
        while len(out) < limit:
            rec = self.poll()
            if rec is None:
                break
            out.append(rec)
        return out
