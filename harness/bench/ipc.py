"""``controller bench ipc``: the cost of the shared-memory transport, per call.

One process, one run. Each figure is the median over ``--repeats`` batches of
the nanoseconds per call in a batch of ``--batch`` calls (the ring has as many
slots, so a write batch fills it and a read batch empties it):

* ring: ``put_struct`` and ``poll_into`` of a 32-byte record, with and without
  CRC-32 slots; ``put`` into a full ring (the drop path); the cell's records
  through their codecs (an event packed from a ``CellEvent``-shaped object and
  decoded, a status record published into the latest block and read back);
* baselines measured in the same run: a 32-byte ``bytearray`` slice copy,
  ``struct.pack_into`` into a local ``bytearray``, and ``multiprocessing.Queue``
  ``put`` and ``get`` of the same 32 bytes (pickled, fed by its thread);
* bulk: a 4140-point surface into and out of the arena, and the recipe record's
  decode (fast and fully validated).

``--json`` prints JSON; otherwise one line per figure.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import platform
import statistics
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from controller.ipc.arena import SurfaceReader, SurfaceWriter
from controller.ipc.latest import LatestReader, LatestWriter
from controller.ipc.recipe import decode_recipe, encode_recipe
from controller.ipc.records import (
    EVENT,
    SCHEMA_VERSION,
    STATUS,
    STATUS_COUNTERS,
    PackMLState,
    StatusRecord,
    UnitMode,
    decode,
)
from controller.ipc.ring import WEAK_MEMORY_ORDER, RingReader, RingWriter

SMALL = struct.Struct("<IIdQQ")  # 32 bytes: kind, object, t, two counts
DEFAULT_RECIPE = Path("config/recipes/potato.yaml")


@dataclass(frozen=True)
class _Event:  # the shape of controller.cell.controller.CellEvent
    kind: str
    t_s: float
    s_mm: float
    object_id: int
    defect_id: int
    text: str
    data: tuple[tuple[str, Any], ...]


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--batch", type=int, default=1024, help="calls per batch (ring slots)")
    parser.add_argument("--repeats", type=int, default=30, help="batches per figure")
    parser.add_argument("--recipe", type=Path, default=DEFAULT_RECIPE, help="recipe to decode")
    parser.add_argument("--json", action="store_true", help="print JSON")


def _median_ns(batch: int, repeats: int, body: Callable[[int], None]) -> float:
    """Median over ``repeats`` runs of ``body(batch)`` of the ns per call."""
    clock = time.perf_counter_ns
    per_call = []
    for _ in range(repeats):
        t0 = clock()
        body(batch)
        per_call.append((clock() - t0) / batch)
    return round(statistics.median(per_call), 1)


def _ring_figures(batch: int, repeats: int, checksum: bool) -> dict[str, float]:
    w = RingWriter.create(None, batch, 64, SCHEMA_VERSION, checksum=checksum)
    r = RingReader.attach(w.name, SCHEMA_VERSION)
    buf = bytearray(64)
    values = (7, 41, 12.5, 123456, 654321)
    write_ns: list[float] = []
    read_ns: list[float] = []
    clock = time.perf_counter_ns
    try:
        for _ in range(repeats):
            t0 = clock()
            for _ in range(batch):
                w.put_struct(SMALL, *values)
            t1 = clock()
            for _ in range(batch):
                r.poll_into(buf)
            t2 = clock()
            write_ns.append((t1 - t0) / batch)
            read_ns.append((t2 - t1) / batch)
        for _ in range(batch):
            w.put_struct(SMALL, *values)
        payload = bytes(SMALL.size)

        def full(n: int) -> None:
            for _ in range(n):
                w.put(payload)

        drop = _median_ns(batch, repeats, full)
        assert w.dropped == batch * repeats
    finally:
        r.close()
        w.close()
        w.unlink()
    return {
        "write_ns": round(statistics.median(write_ns), 1),
        "read_ns": round(statistics.median(read_ns), 1),
        "write_full_ring_ns": drop,
    }


def _record_figures(batch: int, repeats: int) -> dict[str, float]:
    ev = _Event(
        "left_window",
        12.5,
        4567.25,
        41,
        -1,
        "",
        (("missed", 0), ("recipe", "potato"), ("s0_mm", 1234.5), ("treated", 3)),
    )
    w = RingWriter.create(None, batch, EVENT.size, SCHEMA_VERSION)
    r = RingReader.attach(w.name, SCHEMA_VERSION)
    status = StatusRecord(
        state=PackMLState.EXECUTE,
        mode=UnitMode.PRODUCTION,
        substate="WAIT",
        cycle=123456,
        recipe="potato",
        counters={n: 5 for n in STATUS_COUNTERS},
    )
    lw = LatestWriter.create(None, STATUS.size, SCHEMA_VERSION)
    lr = LatestReader.attach(lw.name, SCHEMA_VERSION)
    sbuf = bytearray(STATUS.size)
    out: dict[str, float] = {}
    clock = time.perf_counter_ns
    put_ns: list[float] = []
    get_ns: list[float] = []
    try:
        for _ in range(repeats):
            t0 = clock()
            for _ in range(batch):
                w.put_record(EVENT, ev)
            t1 = clock()
            for _ in range(batch):
                decode(r.poll() or b"")
            t2 = clock()
            put_ns.append((t1 - t0) / batch)
            get_ns.append((t2 - t1) / batch)
        out["event_put_ns"] = round(statistics.median(put_ns), 1)
        out["event_poll_decode_ns"] = round(statistics.median(get_ns), 1)

        def publish(n: int) -> None:
            for _ in range(n):
                lw.publish_record(STATUS, status)

        def read(n: int) -> None:
            for _ in range(n):
                lr.read_into(sbuf)

        def read_decode(n: int) -> None:
            for _ in range(n):
                STATUS.unpack(lr.read() or b"")

        out["status_publish_ns"] = _median_ns(batch, repeats, publish)
        out["status_read_ns"] = _median_ns(batch, repeats, read)
        out["status_read_decode_ns"] = _median_ns(batch, repeats, read_decode)
    finally:
        lr.close()
        lw.close()
        lw.unlink()
        r.close()
        w.close()
        w.unlink()
    return out


def _baseline_figures(batch: int, repeats: int) -> dict[str, float]:
    src = bytes(range(SMALL.size))
    dst = bytearray(64)
    values = (7, 41, 12.5, 123456, 654321)

    def copy(n: int) -> None:
        for _ in range(n):
            dst[0:32] = src

    def pack(n: int) -> None:
        for _ in range(n):
            SMALL.pack_into(dst, 0, *values)

    out = {
        "bytearray_copy_ns": _median_ns(batch, repeats, copy),
        "struct_pack_into_ns": _median_ns(batch, repeats, pack),
    }
    q: Any = mp.get_context("spawn").Queue(maxsize=batch)
    clock = time.perf_counter_ns
    put_ns: list[float] = []
    get_ns: list[float] = []
    try:
        for _ in range(repeats):
            t0 = clock()
            for _ in range(batch):
                q.put(src)
            t1 = clock()
            for _ in range(batch):
                q.get()
            t2 = clock()
            put_ns.append((t1 - t0) / batch)
            get_ns.append((t2 - t1) / batch)
    finally:
        q.close()
        q.join_thread()
    out["mp_queue_put_ns"] = round(statistics.median(put_ns), 1)
    out["mp_queue_get_ns"] = round(statistics.median(get_ns), 1)
    return out


def _bulk_figures(recipe_path: Path, repeats: int) -> dict[str, float]:
    from controller.configuration.recipe import load_recipe

    out: dict[str, float] = {}
    w = SurfaceWriter.create(None, SCHEMA_VERSION)
    r = SurfaceReader.attach(w.name, SCHEMA_VERSION)
    pts = np.random.default_rng(1).normal(0.0, 30.0, (4140, 3))
    clock = time.perf_counter_ns
    put_us: list[float] = []
    get_us: list[float] = []
    try:
        for _ in range(repeats):
            t0 = clock()
            ref = w.put(pts)
            t1 = clock()
            got = r.get(ref) if ref is not None else None
            t2 = clock()
            assert got is not None
            put_us.append((t1 - t0) / 1000)
            get_us.append((t2 - t1) / 1000)
    finally:
        r.close()
        w.close()
        w.unlink()
    out["surface_4140_put_us"] = round(statistics.median(put_us), 1)
    out["surface_4140_get_us"] = round(statistics.median(get_us), 1)
    raw = encode_recipe(load_recipe(recipe_path), 1)
    for validate, key in ((False, "recipe_decode_us"), (True, "recipe_decode_validated_us")):
        times = []
        for _ in range(repeats):
            t0 = clock()
            decode_recipe(raw, validate=validate)
            times.append((clock() - t0) / 1000)
        out[key] = round(statistics.median(times), 1)
    out["recipe_record_bytes"] = len(raw)
    return out


def run_bench(batch: int, repeats: int, recipe: Path) -> dict[str, object]:
    """All figures, JSON-ready."""
    return {
        "machine": platform.machine(),
        "python": platform.python_version(),
        "weak_memory_order": WEAK_MEMORY_ORDER,
        "batch": batch,
        "repeats": repeats,
        "small_record_bytes": SMALL.size,
        "ring": _ring_figures(batch, repeats, checksum=False),
        "ring_crc": _ring_figures(batch, repeats, checksum=True),
        "records": _record_figures(batch, repeats),
        "baseline": _baseline_figures(batch, repeats),
        "bulk": _bulk_figures(recipe, repeats),
    }


def run(args: argparse.Namespace) -> int:
    if args.batch < 2 or args.batch & (args.batch - 1) or args.repeats < 1:
        print("bench ipc: --batch must be a power of two >= 2 and --repeats >= 1")
        return 2
    result = run_bench(args.batch, args.repeats, args.recipe)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for group, figures in result.items():
            if isinstance(figures, dict):
                for key, value in figures.items():
                    print(f"{group}.{key} = {value}")
            else:
                print(f"{group} = {figures}")
    return 0
