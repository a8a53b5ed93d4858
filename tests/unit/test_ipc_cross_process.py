"""The shared-memory blocks across processes (multiprocessing, spawn): a producer
and a consumer run at the same time, bounded in records and seconds."""

from __future__ import annotations

import multiprocessing as mp
import struct
import time

import numpy as np
import pytest

from controller.goals import DefectGoal, InspectionStatus, ObjectInspection, Treatment
from controller.ipc.arena import SurfaceReader, SurfaceWriter
from controller.ipc.latest import LatestReader, LatestWriter
from controller.ipc.records import INSPECTION, SCHEMA_VERSION, InspectionMessage, decode
from controller.ipc.ring import RingReader, RingWriter

RECORDS = 20_000
DEADLINE_S = 60.0
_REC = struct.Struct("<QQQQ")
_MASK = (1 << 64) - 1
_CTX = mp.get_context("spawn")


def _record(i: int) -> tuple[int, int, int, int]:
    """Four words that depend on each other: a torn record breaks the relation."""
    return i, (i * 0x9E3779B97F4A7C15) & _MASK, ~i & _MASK, (i ^ 0x5555_5555) & _MASK


def _ring_producer(name: str, n: int) -> None:
    w = RingWriter.attach(name, SCHEMA_VERSION)
    clock = time.perf_counter_ns
    for i in range(n):
        w.put_struct(_REC, *_record(i))  # drops when the reader lags: that is the point
        if i % 16 == 15:  # bursts about as fast as the reader reads, so both happen
            until = clock() + 40_000
            while clock() < until:
                pass
    end = time.monotonic() + DEADLINE_S
    while not w.put_struct(_REC, *_record(n)) and time.monotonic() < end:
        time.sleep(0.0005)  # the last record must arrive, so loss is known exactly
    w.close()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("checksum", [False, True], ids=["plain", "crc"])
def test_ring_producer_and_consumer_in_two_processes(checksum: bool) -> None:
    r = RingReader.create(None, 64, _REC.size, SCHEMA_VERSION, checksum=checksum)
    proc = _CTX.Process(target=_ring_producer, args=(r.name, RECORDS))
    try:
        proc.start()
        got: list[int] = []
        buf = bytearray(_REC.size)
        end = time.monotonic() + DEADLINE_S
        while time.monotonic() < end:
            if r.poll_into(buf) < 0:
                if not proc.is_alive() and r.pending() == 0:
                    break
                continue
            rec = _REC.unpack(buf)
            assert rec == _record(rec[0]), "torn or corrupt record"
            # every attempt gets a number: record i is attempt i, the last one comes
            # after its failed attempts
            assert r.seq == rec[0] or rec[0] == RECORDS
            got.append(rec[0])
        proc.join(10)
        assert proc.exitcode == 0
        assert got[-1] == RECORDS
        assert got == sorted(got) and len(set(got)) == len(got)  # in order, no repeats
        assert len(got) + r.dropped == r.seq + 1  # every attempt published or dropped
        assert r.lost == r.dropped
        assert r.corrupt == 0
        # The two really ran at the same time: records other than the producer's last
        # one arrived (how many depends on the machine's load, not on the ring).
        assert len(got) > 1
    finally:
        if proc.is_alive():
            proc.kill()
        r.close()
        r.unlink()


_LATEST = 256


def _latest_writer(name: str, seconds: float) -> None:
    w = LatestWriter.attach(name, SCHEMA_VERSION)
    payload = bytearray(_LATEST)
    end = time.monotonic() + seconds
    i = 0
    while time.monotonic() < end:
        i += 1
        struct.pack_into("<Q", payload, 0, i)
        payload[8:] = bytes([i & 0xFF]) * (_LATEST - 8)
        w.publish(payload)
    w.close()


@pytest.mark.timeout(120)
def test_latest_block_is_never_read_torn_under_concurrent_writes() -> None:
    w = LatestWriter.create(None, _LATEST, SCHEMA_VERSION)
    r = LatestReader.attach(w.name, SCHEMA_VERSION)
    proc = _CTX.Process(target=_latest_writer, args=(w.name, 1.5))
    try:
        proc.start()
        buf = bytearray(_LATEST)
        seen: set[int] = set()
        last = 0
        reads = 0
        end = time.monotonic() + DEADLINE_S
        while (proc.is_alive() or proc.exitcode is None) and time.monotonic() < end:
            n = r.read_into(buf)
            if n < 0:
                continue
            reads += 1
            i = struct.unpack_from("<Q", buf)[0]
            assert buf[8:n] == bytes([i & 0xFF]) * (_LATEST - 8), "torn copy"
            assert i >= last
            last = i
            seen.add(i)
        proc.join(10)
        assert proc.exitcode == 0
        assert reads > 100 and len(seen) > 10  # the two really ran at the same time
    finally:
        if proc.is_alive():
            proc.kill()
        r.close()
        w.close()
        w.unlink()


INSPECTIONS = 40


def _points(oid: int) -> np.ndarray:
    return np.random.default_rng(oid).normal(0.0, 30.0, (4140, 3))


def _goal(oid: int, k: int) -> DefectGoal:
    f = float(oid * 10 + k)
    return DefectGoal(
        k, "dark_spot", Treatment.WATER_JET, (f, 1.0, 2.0), (0.0, 0.0, 1.0), (f, 1.0, 12.0),
        (0.0, 0.0, -1.0), 3.0, 28.3, 0.9,
    )  # fmt: skip


def _vision_worker(ring: str, arena: str) -> None:
    w = RingWriter.attach(ring, SCHEMA_VERSION)
    surf = SurfaceWriter.attach(arena, SCHEMA_VERSION)
    for oid in range(1, INSPECTIONS + 1):
        insp = ObjectInspection(
            oid, InspectionStatus.OK, tuple(_goal(oid, k) for k in range(oid % 5)),
            latency_ms=oid / 10,
        )  # fmt: skip
        msg = InspectionMessage(insp, surf.put(_points(oid)))
        end = time.monotonic() + DEADLINE_S
        while not w.put_record(INSPECTION, msg) and time.monotonic() < end:
            time.sleep(0.001)
        time.sleep(0.002)
    surf.close()
    w.close()


@pytest.mark.timeout(120)
def test_inspections_with_surfaces_from_a_vision_process() -> None:
    r = RingReader.create(None, 8, INSPECTION.size, SCHEMA_VERSION)
    arena = SurfaceWriter.create(None, SCHEMA_VERSION, slabs=16)  # > ring capacity
    reader = SurfaceReader.attach(arena.name, SCHEMA_VERSION)
    proc = _CTX.Process(target=_vision_worker, args=(r.name, arena.name))
    try:
        proc.start()
        got: list[int] = []
        end = time.monotonic() + DEADLINE_S
        while len(got) < INSPECTIONS and time.monotonic() < end:
            raw = r.poll()
            if raw is None:
                time.sleep(0.0005)
                continue
            msg = decode(raw)
            assert isinstance(msg, InspectionMessage) and msg.surface is not None
            oid = msg.inspection.object_id
            assert msg.inspection.goals == tuple(_goal(oid, k) for k in range(oid % 5))
            pts = reader.get(msg.surface)
            assert pts is not None
            np.testing.assert_array_equal(pts, _points(oid))
            got.append(oid)
        proc.join(10)
        assert proc.exitcode == 0
        assert got == list(range(1, INSPECTIONS + 1))
        assert reader.overwritten == 0
    finally:
        if proc.is_alive():
            proc.kill()
        reader.close()
        arena.close()
        arena.unlink()
        r.close()
        r.unlink()
