"""The shared-memory SPSC ring in one process: order, wrap-around, a full ring,
sequence gaps, torn slots, layout checks, clean unlink."""

from __future__ import annotations

import struct
import time
from collections.abc import Iterator

import pytest

from controller.ipc import ring as ring_mod
from controller.ipc.errors import IpcError, LayoutMismatchError, RecordError
from controller.ipc.ring import HEADER_BYTES, SLOT_HEADER_BYTES, RingReader, RingWriter
from controller.ipc.shm import ShmBlock

SCHEMA = 41


@pytest.fixture(params=[False, True], ids=["plain", "crc"])
def pair(request: pytest.FixtureRequest) -> Iterator[tuple[RingWriter, RingReader]]:
    w = RingWriter.create(None, 8, 24, SCHEMA, checksum=request.param)
    r = RingReader.attach(w.name, SCHEMA)
    yield w, r
    r.close()
    w.close()
    w.unlink()


def _rec(i: int) -> bytes:
    return struct.pack("<Q", i) + bytes([i % 251]) * (i % 17)


def test_order_and_wrap_around(pair: tuple[RingWriter, RingReader]) -> None:
    w, r = pair
    sent = got = 0
    batches = [1, 3, 8, 5, 7, 2, 8, 8, 1, 6] * 5  # wraps the 8 slots many times
    for b in batches:
        for _ in range(b):
            assert w.put(_rec(sent))
            sent += 1
        assert r.pending() == b
        for _ in range(b):
            data = r.poll()
            assert data == _rec(got)
            assert r.seq == got
            got += 1
        assert r.poll() is None
    assert got == sent == sum(batches)
    assert r.lost == 0 and w.dropped == 0


def test_full_ring_drops_counts_and_never_blocks(pair: tuple[RingWriter, RingReader]) -> None:
    w, r = pair
    for i in range(w.capacity):
        assert w.put(_rec(i))
    n = 20_000
    payload = _rec(99)
    t0 = time.perf_counter_ns()
    for _ in range(n):
        assert not w.put(payload)
    per_write_ns = (time.perf_counter_ns() - t0) / n
    # no waiting: a dropped write is a few hundred ns; 50 us would mean it blocked
    assert per_write_ns < 50_000, per_write_ns
    assert w.dropped == r.dropped == n  # both sides see the counter
    assert [r.poll() for _ in range(w.capacity)] == [_rec(i) for i in range(w.capacity)]
    assert r.lost == 0
    assert w.put(_rec(5))
    assert r.poll() == _rec(5)
    assert r.seq == w.capacity + n
    assert r.lost == n


def test_struct_and_record_writes(pair: tuple[RingWriter, RingReader]) -> None:
    w, r = pair
    st = struct.Struct("<IdQ")
    assert w.put_struct(st, 7, 1.5, 2**63)
    buf = bytearray(64)
    n = r.poll_into(buf)
    assert n == st.size
    assert st.unpack_from(buf) == (7, 1.5, 2**63)
    assert r.poll_into(buf) == -1
    with pytest.raises(RecordError, match="struct of 32 bytes > slot of 24"):
        w.put_struct(struct.Struct("<4Q"), 1, 2, 3, 4)
    with pytest.raises(RecordError, match="record of 25 bytes"):
        w.put(bytes(25))
    assert w.put(b"")  # an empty record is a record
    assert r.poll() == b""


def test_poll_into_a_short_buffer_keeps_the_record(pair: tuple[RingWriter, RingReader]) -> None:
    w, r = pair
    w.put(bytes(20))
    with pytest.raises(IpcError, match="record of 20 bytes > buffer of 4"):
        r.poll_into(bytearray(4))
    assert r.poll() == bytes(20)


def test_sequence_gap_detection() -> None:
    w = RingWriter.create(None, 4, 8, SCHEMA)
    r = RingReader.attach(w.name, SCHEMA)
    try:
        seqs = []
        lost = []
        for burst in (2, 6, 1, 9, 4):  # bursts beyond 4 slots drop the rest
            for i in range(burst):
                w.put(struct.pack("<Q", i))
            while r.poll() is not None:
                seqs.append(r.seq)
            lost.append(r.lost)
        assert seqs == [0, 1, 2, 3, 4, 5, 8, 9, 10, 11, 12, 18, 19, 20, 21]
        # a gap shows when the first record after it is read; `dropped` at once
        assert lost == [0, 0, 2, 2, 7]
        assert r.lost == w.dropped == 7
        assert w.next_seq == 22
    finally:
        r.close()
        w.close()
        w.unlink()


def test_a_writer_that_attaches_again_continues_the_sequence() -> None:
    w = RingWriter.create(None, 4, 8, SCHEMA)
    r = RingReader.attach(w.name, SCHEMA)
    try:
        for i in range(6):
            w.put(bytes([i]))
        w2 = RingWriter.attach(w.name, SCHEMA)  # e.g. a restarted vision worker
        assert w2.next_seq == 6
        assert r.drain(10) == [bytes([i]) for i in range(4)]
        w2.put(b"x")
        assert r.poll() == b"x" and r.seq == 6 and r.lost == 2
        w2.close()
    finally:
        r.close()
        w.close()
        w.unlink()


def test_torn_slot_is_not_returned_with_checksums(monkeypatch: pytest.MonkeyPatch) -> None:
    w = RingWriter.create(None, 4, 16, SCHEMA, checksum=True)
    r = RingReader.attach(w.name, SCHEMA)
    try:
        w.put(b"A" * 16)
        w.put(b"B" * 16)
        # what a weakly ordered machine may show: the index before the payload
        payload_at = HEADER_BYTES + SLOT_HEADER_BYTES
        w._buf[payload_at + 3] ^= 0xFF
        assert r.poll() is None and r.torn == 1
        w._buf[payload_at + 3] ^= 0xFF  # the store arrives
        assert r.poll() == b"A" * 16
        # a slot that never becomes right is skipped after a bound, and counted
        monkeypatch.setattr(ring_mod, "CORRUPT_AFTER_POLLS", 3)
        w._buf[HEADER_BYTES + w._stride + SLOT_HEADER_BYTES] ^= 0xFF
        assert [r.poll() for _ in range(3)] == [None, None, None]
        assert r.corrupt == w.corrupt == 1
        w.put(b"C")
        assert r.poll() == b"C"
    finally:
        r.close()
        w.close()
        w.unlink()


def test_capacity_and_slot_rules() -> None:
    with pytest.raises(ValueError, match="capacity = 6: must be a power of two"):
        RingWriter.create(None, 6, 8, SCHEMA)
    with pytest.raises(ValueError, match="slot_size = 0"):
        RingWriter.create(None, 8, 0, SCHEMA)


def test_layout_version_and_schema_mismatch_are_refused() -> None:
    w = RingWriter.create(None, 4, 8, SCHEMA)
    try:
        with pytest.raises(LayoutMismatchError, match="record schema 41, this build expects"):
            RingReader.attach(w.name, SCHEMA + 1)
        struct.pack_into("=I", w._buf, 8, ring_mod.RING_LAYOUT_VERSION + 1)
        with pytest.raises(LayoutMismatchError, match=r"layout version 2, this build reads"):
            RingReader.attach(w.name, SCHEMA)
    finally:
        w.close()
        w.unlink()


def test_a_foreign_block_is_refused() -> None:
    other = ShmBlock.create(None, 4096, 64)  # zeroed: no magic
    try:
        with pytest.raises(LayoutMismatchError, match="is not a ring's"):
            RingReader.attach(other.name, SCHEMA)
    finally:
        other.close()
        other.unlink()


def test_create_attach_unlink() -> None:
    name = f"cell-test-ring-{time.monotonic_ns()}"
    w = RingWriter.create(name, 4, 8, SCHEMA)
    with pytest.raises(FileExistsError):
        RingWriter.create(name, 4, 8, SCHEMA)
    r = RingReader.attach(name, SCHEMA)
    with pytest.raises(IpcError, match="only its creator"):
        r.unlink()
    w.put(b"1")
    r.close()
    w.close()
    w.unlink()
    with pytest.raises(FileNotFoundError):
        RingReader.attach(name, SCHEMA)
    # a stale block of the name (creator crashed) is replaced on request
    stale = RingWriter.create(name, 4, 8, SCHEMA)
    stale.close()
    fresh = RingWriter.create(name, 8, 8, SCHEMA, replace=True)
    assert fresh.capacity == 8
    fresh.close()
    fresh.unlink()
