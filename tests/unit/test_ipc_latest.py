"""The latest-value block (seqlock + CRC) in one process."""

from __future__ import annotations

import struct
from collections.abc import Iterator

import pytest

from controller.ipc import latest as latest_mod
from controller.ipc.errors import IpcError, LayoutMismatchError, RecordError
from controller.ipc.latest import HEADER_BYTES, LatestReader, LatestWriter

SCHEMA = 5


@pytest.fixture
def block() -> Iterator[tuple[LatestWriter, LatestReader]]:
    w = LatestWriter.create(None, 64, SCHEMA)
    r = LatestReader.attach(w.name, SCHEMA)
    yield w, r
    r.close()
    w.close()
    w.unlink()


def test_nothing_then_the_newest(block: tuple[LatestWriter, LatestReader]) -> None:
    w, r = block
    assert r.read() is None
    assert r.read_into(bytearray(64)) == -1
    for i in range(5):
        w.publish(bytes([i]) * (i + 1))
    assert r.read() == bytes([4]) * 5
    assert r.read() == bytes([4]) * 5  # reading does not consume
    assert w.publishes == r.publishes == 5
    st = struct.Struct("<Id")

    class _Codec:
        size = st.size

        def pack_into(self, buf: memoryview, offset: int, rec: tuple[int, float]) -> int:
            st.pack_into(buf, offset, *rec)
            return st.size

    w.publish_record(_Codec(), (9, 2.5))
    assert st.unpack(r.read() or b"") == (9, 2.5)


def test_a_block_being_written_is_not_read(block: tuple[LatestWriter, LatestReader]) -> None:
    w, r = block
    w.publish(b"old")
    w._begin()  # the writer is in the middle of a publish
    w._buf[HEADER_BYTES] = ord("n")
    assert r.read_into(bytearray(64), attempts=50) == -2
    assert r.retries == 50
    w._end(3)
    assert r.read() == b"nld"


def test_a_torn_copy_fails_the_checksum(block: tuple[LatestWriter, LatestReader]) -> None:
    w, r = block
    w.publish(b"abcdef")
    w._buf[HEADER_BYTES + 2] ^= 0x01  # a payload store seen out of order, seq already even
    assert r.read(attempts=3) is None and r.retries == 3
    w._buf[HEADER_BYTES + 2] ^= 0x01
    assert r.read() == b"abcdef"


def test_sizes_are_checked(block: tuple[LatestWriter, LatestReader]) -> None:
    w, r = block
    with pytest.raises(RecordError, match="65 bytes > capacity 64"):
        w.publish(bytes(65))
    with pytest.raises(IpcError, match="buffer of 8 bytes < capacity 64"):
        r.read_into(bytearray(8))
    with pytest.raises(ValueError, match="capacity = 0"):
        LatestWriter.create(None, 0, SCHEMA)


def test_other_versions_are_refused(block: tuple[LatestWriter, LatestReader]) -> None:
    w, _r = block
    with pytest.raises(LayoutMismatchError, match="record schema 5, this build expects schema 6"):
        LatestReader.attach(w.name, SCHEMA + 1)
    struct.pack_into("=I", w._buf, 8, latest_mod.LATEST_LAYOUT_VERSION + 1)
    with pytest.raises(LayoutMismatchError, match=r"latest block .*: layout version 2"):
        LatestReader.attach(w.name, SCHEMA)
