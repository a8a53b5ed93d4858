"""A "latest value" block: one writer overwrites a record, readers copy the newest.

The scan publishes its status snapshot here every N scans; the operations
process (control socket, metrics) reads it whenever it likes. The writer never
waits: it bumps a sequence word to an odd value, writes the record and its
CRC-32, and bumps the word to the next even value (a seqlock). A reader copies
the record between two loads of the sequence word and keeps the copy only when
both loads are the same even value and the CRC of the copy matches; otherwise it
tries again (the writer holds the block for about a microsecond every few
milliseconds, so a retry is rare and a second one rarer).

The CRC makes the block safe where the memory order is weak (aarch64: CPython
issues no barriers, so the sequence word and the record could become visible out
of order); on x86-64 the sequence word alone suffices (see
:mod:`controller.ipc.ring` for the argument) and the CRC costs the writer a few
hundred nanoseconds per publish. Several readers may read at once; they never
write the block.

Layout (native byte order)::

    0    magic b"CELLLATE" u64 | layout_version u32 | schema u32
    16   capacity u32 (record bytes)
    64   seq u64       even: stable; odd: being written; 0: nothing published yet
    72   length u32 | crc u32     of the record in the payload area
    128  payload (capacity bytes)
"""

from __future__ import annotations

import struct
import zlib
from typing import Any

from controller.ipc.errors import IpcError, LayoutMismatchError, RecordError
from controller.ipc.ring import Codec
from controller.ipc.shm import ShmBlock, magic_of

LATEST_MAGIC = magic_of(b"CELLLATE")
LATEST_LAYOUT_VERSION = 1
HEADER_BYTES = 128
READ_ATTEMPTS = 1000
"""Copies a reader tries before :meth:`LatestReader.read_into` gives up (returns -2)."""

_W_SEQ = 8  # byte 64
_CAPACITY = struct.Struct("=I")  # at byte 16
_LEN_CRC = struct.Struct("=II")  # at byte 72
_OFF_LEN_CRC = 72


class _LatestBase:
    def __init__(self, block: ShmBlock) -> None:
        self._block = block
        self.name = block.name
        self._buf = block.buf
        self._raw = block.raw  # for struct calls (see ShmBlock.raw)
        self._words = block.words
        self.capacity: int = _CAPACITY.unpack_from(block.buf, 16)[0]

    @property
    def publishes(self) -> int:
        """Records published so far."""
        seq: int = self._words[_W_SEQ]
        return seq // 2

    def close(self) -> None:
        """Unmap the block in this process."""
        self._block.close()

    def unlink(self) -> None:
        """Remove the block's name (creator only)."""
        self._block.unlink()


class LatestWriter(_LatestBase):
    """The one process that publishes into a latest-value block."""

    def __init__(self, block: ShmBlock) -> None:
        super().__init__(block)
        self._seq: int = self._words[_W_SEQ] & ~1

    @classmethod
    def create(
        cls, name: str | None, capacity: int, schema: int, replace: bool = False
    ) -> LatestWriter:
        """Create a block for records of up to ``capacity`` bytes and be its writer.

        Raises:
            ValueError: capacity not in [1, 2**24].
            FileExistsError: the name is taken and ``replace`` is false.
        """
        if not 0 < capacity <= 1 << 24:
            raise ValueError(f"latest block {name!r}: capacity = {capacity}: must be in [1, 2**24]")
        block = ShmBlock.create(name, HEADER_BYTES + capacity, HEADER_BYTES, replace)
        _CAPACITY.pack_into(block.buf, 16, capacity)
        block.write_preamble(LATEST_MAGIC, LATEST_LAYOUT_VERSION, schema)
        return cls(block)

    @classmethod
    def attach(cls, name: str, schema: int) -> LatestWriter:
        """Attach as the writer to a block another process created (see :func:`attach_latest`)."""
        return cls(attach_latest(name, schema))

    def _begin(self) -> None:
        self._seq += 1
        self._words[_W_SEQ] = self._seq  # odd: readers keep off

    def _end(self, length: int) -> None:
        buf = self._buf
        crc = zlib.crc32(buf[HEADER_BYTES : HEADER_BYTES + length])
        _LEN_CRC.pack_into(self._raw, _OFF_LEN_CRC, length, crc)
        self._seq += 1
        self._words[_W_SEQ] = self._seq  # even: stable again

    def publish(self, payload: bytes | bytearray | memoryview) -> None:
        """Overwrite the record with ``payload``.

        Raises:
            RecordError: the payload is longer than the block's capacity.
        """
        n = len(payload)
        if n > self.capacity:
            raise RecordError(f"latest block {self.name!r}: {n} bytes > capacity {self.capacity}")
        self._begin()
        self._buf[HEADER_BYTES : HEADER_BYTES + n] = payload
        self._end(n)

    def publish_record(self, codec: Codec, record: Any) -> None:
        """Pack ``record`` with ``codec`` straight into the block.

        Raises:
            RecordError: the codec's records are larger than the block.
        """
        if codec.size > self.capacity:
            raise RecordError(
                f"latest block {self.name!r}: {type(codec).__name__} records of {codec.size}"
                f" bytes > capacity {self.capacity}"
            )
        self._begin()
        n = codec.pack_into(self._raw, HEADER_BYTES, record)
        self._end(n)


def attach_latest(name: str, schema: int) -> ShmBlock:
    """Open a latest-value block by name and check its versions.

    Raises:
        FileNotFoundError: no block of that name.
        LayoutMismatchError: another layout version or record schema.
    """
    block = ShmBlock.attach(name, "latest block", LATEST_MAGIC, HEADER_BYTES)
    try:
        block.check_versions("latest block", LATEST_LAYOUT_VERSION, schema)
        capacity = _CAPACITY.unpack_from(block.buf, 16)[0]
        if HEADER_BYTES + capacity > len(block.buf):
            raise LayoutMismatchError(
                f"latest block {name!r}: capacity {capacity} does not fit {len(block.buf)} bytes"
            )
    except BaseException:
        block.close()
        raise
    return block


class LatestReader(_LatestBase):
    """A process that reads a latest-value block (any number of them may)."""

    def __init__(self, block: ShmBlock) -> None:
        super().__init__(block)
        self._scratch = bytearray(self.capacity)
        self.retries = 0
        """Copies thrown away because the writer was busy or the CRC did not match."""
        self.seq = 0
        """Sequence word of the last good copy (publishes = seq // 2)."""

    @classmethod
    def attach(cls, name: str, schema: int) -> LatestReader:
        """Attach to a block by name (see :func:`attach_latest`)."""
        return cls(attach_latest(name, schema))

    def read_into(self, dst: bytearray | memoryview, attempts: int = READ_ATTEMPTS) -> int:
        """Copy the newest record into ``dst[:n]`` and return ``n``; -1 if nothing has
        been published yet, -2 if no consistent copy was had in ``attempts`` tries.

        Raises:
            IpcError: ``dst`` is shorter than the block's capacity.
        """
        if len(dst) < self.capacity:
            raise IpcError(
                f"latest block {self.name!r}: buffer of {len(dst)} bytes < capacity {self.capacity}"
            )
        words, buf, raw = self._words, self._buf, self._raw
        for _ in range(attempts):
            s1: int = words[_W_SEQ]
            if s1 == 0:
                return -1
            if s1 & 1:
                self.retries += 1
                continue
            n, crc = _LEN_CRC.unpack_from(raw, _OFF_LEN_CRC)
            if n > self.capacity:
                self.retries += 1
                continue
            dst[:n] = buf[HEADER_BYTES : HEADER_BYTES + n]
            s2: int = words[_W_SEQ]
            if s1 != s2 or zlib.crc32(memoryview(dst)[:n]) != crc:
                self.retries += 1
                continue
            self.seq = s1
            return n
        return -2

    def read(self, attempts: int = READ_ATTEMPTS) -> bytes | None:
        """The newest record (a copy), or ``None`` if there is none or no consistent
        copy was had in ``attempts`` tries."""
        n = self.read_into(self._scratch, attempts)
        if n < 0:
            return None
        return bytes(self._scratch[:n])
