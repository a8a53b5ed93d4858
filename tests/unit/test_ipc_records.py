"""Record codecs: round trips at the limits, truncation of over-long text, bad
records, and the surface arena."""

from __future__ import annotations

import contextlib
import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.goals import DefectGoal, InspectionStatus, ObjectInspection, Treatment
from controller.ipc import records as rec
from controller.ipc.arena import SurfaceReader, SurfaceRef, SurfaceWriter
from controller.ipc.errors import LayoutMismatchError, RecordError
from controller.ipc.records import (
    CAPTURE,
    COMMAND,
    EVENT,
    INSPECTION,
    REPLY,
    STATUS,
    CommandCode,
    CommandRecord,
    CommandReply,
    EventRecord,
    InspectionMessage,
    PackMLState,
    ReplyResult,
    StatusRecord,
    UnitMode,
    decode,
    fit_text,
)
from controller.ipc.ring import RingReader, RingWriter


def _roundtrip(codec: rec.StatusCodec | rec.CommandCodec | rec.ReplyCodec, r: object) -> object:
    buf = bytearray(codec.size + 8)
    n = codec.pack_into(buf, 8, r)  # type: ignore[arg-type]
    assert n == codec.size
    return decode(bytes(buf[8 : 8 + n]))


@given(st.text(max_size=60), st.integers(min_value=0, max_value=40))
def test_fit_text_cuts_at_a_character_boundary(text: str, size: int) -> None:
    raw, cut = fit_text(text, size)
    assert len(raw) <= size
    decoded = raw.decode("utf-8")  # never a broken character
    if cut:
        assert decoded.endswith("…") or size < 3
        assert text.startswith(decoded.removesuffix("…"))
    else:
        assert decoded == text


def test_status_round_trip_at_the_limits() -> None:
    r = StatusRecord(
        state=PackMLState.EXECUTE,
        mode=UnitMode.MAINTENANCE,
        substate="APPROACH",
        cycle=2**62,
        t_s=1e9,
        published_ns=2**63 - 1,
        belt_mm_s=-350.25,
        belt_s_mm=1.0e7,
        period_us=2000,
        lost_cycles=3,
        overruns=2**40,
        exec_mean_us=123.5,
        exec_max_us=math.inf,
        lateness_mean_us=4.25,
        lateness_p99_us=40.0,
        lateness_max_us=812.0,
        healthy=True,
        bundles=True,
        objects_in_cell=7,
        pending_defects=12,
        active_object=2**40,
        active_defect=-1,
        recipe="p" * 32,
        pending_recipe="apple",
        recipe_generation=2**32 - 1,
        last_request_id=99,
        fault_code=0x8130,
        fault_text="drive 3: following error",
        counters={name: i * 1000 for i, name in enumerate(rec.STATUS_COUNTERS)},
        stations=tuple(
            rec.StationStatus(500.0 + i, -120.5 * i, 80.25, i % 2 == 1)
            for i in range(rec.MAX_STATIONS)
        ),
    )
    assert _roundtrip(STATUS, r) == r
    one = StatusRecord(stations=(rec.StationStatus(612.5, -3.0, 41.0, True),))
    back = _roundtrip(STATUS, one)
    assert isinstance(back, StatusRecord) and back.stations == one.stations
    none = _roundtrip(STATUS, StatusRecord())
    assert isinstance(none, StatusRecord) and none.stations == ()


def test_status_refuses_more_stations_than_its_layout_holds() -> None:
    r = StatusRecord(stations=(rec.StationStatus(),) * (rec.MAX_STATIONS + 1))
    with pytest.raises(ValueError, match="5 stations, at most 4 fit"):
        STATUS.pack_into(bytearray(STATUS.size), 0, r)
    buf = bytearray(STATUS.size)
    STATUS.pack_into(buf, 0, StatusRecord())
    buf[STATUS.size - 1 - 25 * rec.MAX_STATIONS] = rec.MAX_STATIONS + 1  # the count
    with pytest.raises(RecordError, match="5 stations, at most 4"):
        STATUS.unpack(bytes(buf))


def test_status_cuts_an_over_long_fault_text_and_drops_unknown_counters() -> None:
    r = StatusRecord(fault_text="Ä" * 200, substate="X" * 40, counters={"nope": 3, "objects": 4})
    back = _roundtrip(STATUS, r)
    assert isinstance(back, StatusRecord)
    assert back.text_truncated
    assert back.fault_text.endswith("…") and len(back.fault_text.encode()) <= 96
    assert back.fault_text.startswith("ÄÄÄ")
    assert back.substate == "X" * 13 + "…"
    assert back.counters["objects"] == 4 and "nope" not in back.counters


def test_commands_and_replies() -> None:
    for code in CommandCode:
        c = CommandRecord(code, request_id=2**32 - 1, arg=UnitMode.MANUAL)
        assert _roundtrip(COMMAND, c) == c
    c = CommandRecord(CommandCode.RECIPE, 17, recipe="a" * 32, recipe_generation=4)
    assert _roundtrip(COMMAND, c) == c
    with pytest.raises(ValueError, match="33 bytes, at most 32"):
        COMMAND.pack_into(bytearray(64), 0, CommandRecord(CommandCode.RECIPE, 1, recipe="a" * 33))
    unknown = _roundtrip(COMMAND, CommandRecord(999, 5))  # decodes; the scan refuses it
    assert isinstance(unknown, CommandRecord) and unknown.code == 999
    reply = CommandReply(17, CommandCode.START, ReplyResult.REFUSED, PackMLState.HELD, "held")
    assert _roundtrip(REPLY, reply) == reply
    long = _roundtrip(REPLY, CommandReply(1, 2, 1, text="why " * 40))
    assert isinstance(long, CommandReply) and long.text_truncated and long.text.endswith("…")


@dataclasses.dataclass(frozen=True)
class _Event:  # the shape of controller.cell.controller.CellEvent
    kind: str
    t_s: float
    s_mm: float
    object_id: int = 0
    defect_id: int = -1
    text: str = ""
    data: tuple[tuple[str, object], ...] = ()


def _event_back(ev: _Event) -> EventRecord:
    buf = bytearray(EVENT.size)
    EVENT.pack_into(buf, 0, ev)
    back = decode(bytes(buf))
    assert isinstance(back, EventRecord)
    return back


def test_the_largest_cell_event_crosses_whole() -> None:
    ev = _Event(  # left_window: 7 numbers and 3 strings, the most the cell emits
        "left_window", 12.5, 4567.25, 2**40, -1, "vision timed out",
        tuple(sorted({
            "recipe": "potato", "s0_mm": 1234.5, "s0_counts": 2**52, "length_mm": -1.0,
            "flags": "too_close", "seen": 5, "status": "uninspected", "treated": 3,
            "missed": 1, "ignored": 1,
        }.items())),
    )  # fmt: skip
    back = _event_back(ev)
    assert not back.text_truncated and not back.fields_dropped
    assert (back.kind, back.t_s, back.s_mm, back.object_id, back.defect_id, back.text) == (
        ev.kind, ev.t_s, ev.s_mm, ev.object_id, ev.defect_id, ev.text,
    )  # fmt: skip
    assert back.data == ev.data
    assert all(type(v) is type(w) for (_, v), (_, w) in zip(back.data, ev.data, strict=True))


def test_an_event_beyond_the_layout_is_cut_and_flagged() -> None:
    data = tuple((k, float(i)) for i, k in enumerate(rec.EVENT_KEYS[1:12]))  # 11 numbers
    ev = _Event(
        "fault", 1.0, 2.0, 3, 4, "x" * 200, (*data, ("unknown_key", 1), ("flags", "é" * 40))
    )
    back = _event_back(ev)
    assert back.text_truncated and back.fields_dropped
    assert back.text == "x" * 77 + "…"
    assert len([k for k, v in back.data if isinstance(v, float)]) == rec.EVENT_NUMBERS
    assert dict(back.data)["flags"] == "é" * 14 + "…"


def test_a_cell_events_reason_code_crosses_the_ring() -> None:
    from controller.cell.events import CellEvent, EventKind, MissReason, UninspectedReason

    ev = CellEvent(
        EventKind.DEFECT_MISSED, 1.0, 2.0, 3, 0, "infeasible: needs 1016 ms, 474 ms left",
        reason=MissReason.INFEASIBLE,
    )  # fmt: skip
    back = _event_back(ev)  # type: ignore[arg-type]
    assert (back.kind, back.reason) == ("defect_missed", "infeasible")
    assert _event_back(_Event("transition", 0.0, 0.0)).reason == ""
    # every code the cell can give has its place in the append-only table
    for code in (*MissReason, *UninspectedReason):
        assert code.value in rec.REASON_CODES, code
    assert len(set(rec.REASON_CODES)) == len(rec.REASON_CODES)


def test_an_event_kind_outside_the_table_keeps_its_name() -> None:
    back = _event_back(_Event("new_kind", 0.0, 0.0, text="hello"))
    assert (back.kind, back.text) == ("new_kind", "hello")
    assert _event_back(_Event("transition", 0.0, 0.0, text="a: b")).text == "a: b"


@dataclasses.dataclass(frozen=True)
class _Exposure:
    s_mm: float
    counts: int
    t_s: float


@dataclasses.dataclass(frozen=True)
class _Capture:  # the shape of controller.cell.sequencer.CaptureRecord
    object_id: int
    s0_mm: float
    s0_counts: int
    pattern: _Exposure
    led: _Exposure
    relief: _Exposure
    belt_velocity_mm_s: float
    recipe: str


def test_capture_request_round_trip() -> None:
    cap = _Capture(
        41, 1000.5, -(2**62), _Exposure(1050.0, 123456, 3.5), _Exposure(1060.2, 123600, 3.52),
        _Exposure(1070.4, 123744, 3.54), 500.0, "potato",
    )  # fmt: skip
    buf = bytearray(CAPTURE.size)
    CAPTURE.pack_into(buf, 0, cap)
    back = decode(bytes(buf))
    assert isinstance(back, rec.CaptureRequest)
    assert dataclasses.astuple(back)[:-1] == dataclasses.astuple(cap)
    assert not back.text_truncated


def _goal(k: int, cls: str = "dark_spot") -> DefectGoal:
    return DefectGoal(
        k, cls, Treatment.MILL if k % 2 else Treatment.WATER_JET, (1.0 / 3, k, -2.5),
        (0.0, math.sqrt(0.5), math.sqrt(0.5)), (1.1, 2.2, 3.3), (0.0, -math.sqrt(0.5), -0.7),
        2.5 + k, 19.6, 0.875, 0.25 * k,
    )  # fmt: skip


def test_inspection_round_trip_with_the_most_goals() -> None:
    insp = ObjectInspection(
        2**40, InspectionStatus.OK, tuple(_goal(k) for k in range(rec.MAX_GOALS)),
        reason="", source="oracle", latency_ms=312.25, centroid_mm=(0.1, 0.2, 0.3),
        size_mm=(80.0, 60.0, 50.0),
    )  # fmt: skip
    ref = SurfaceRef(3, 4140, 18)
    buf = bytearray(INSPECTION.size)
    n = INSPECTION.pack_into(buf, 0, InspectionMessage(insp, ref))
    assert n == INSPECTION.size
    back = decode(bytes(buf))
    assert back == InspectionMessage(insp, ref, 0, False)
    # goals beyond the maximum are counted, the rest crosses
    more = dataclasses.replace(insp, goals=tuple(_goal(k) for k in range(rec.MAX_GOALS + 3)))
    INSPECTION.pack_into(buf, 0, InspectionMessage(more))
    back = decode(bytes(buf))
    assert back.goals_dropped == 3 and back.inspection.goals == insp.goals
    assert back.surface is None


def test_an_uninspected_object_is_short_and_cut_text_is_flagged() -> None:
    insp = ObjectInspection(7, InspectionStatus.UNINSPECTED, reason="r" * 100)
    buf = bytearray(INSPECTION.size)
    n = INSPECTION.pack_into(buf, 0, InspectionMessage(insp))
    assert n < 200  # no goals, no goal bytes in the slot
    back = decode(bytes(buf[:n]))
    assert back.text_truncated and back.inspection.reason == "r" * 61 + "…"
    assert back.inspection.status is InspectionStatus.UNINSPECTED
    g = dataclasses.replace(insp, goals=(_goal(0, "a_very_long_class_name"),))
    INSPECTION.pack_into(buf, 0, InspectionMessage(g))
    assert decode(bytes(buf)).inspection.goals[0].defect_class == "a_very_long_c…"


def test_bad_records_raise_record_error() -> None:
    with pytest.raises(RecordError, match="empty record"):
        decode(b"")
    with pytest.raises(RecordError, match="tag 99 is not known"):
        decode(b"\x63" + bytes(40))
    with pytest.raises(RecordError, match="status record: 10 bytes"):
        decode(b"\x01" + bytes(9))
    buf = bytearray(INSPECTION.size)
    INSPECTION.pack_into(buf, 0, InspectionMessage(ObjectInspection(1, InspectionStatus.OK)))
    buf[3] = 5  # claims five goals it does not hold
    with pytest.raises(RecordError, match="5 goals do not fit"):
        decode(bytes(buf[:200]))


def test_records_through_a_ring_slot_sized_for_them() -> None:
    w = RingWriter.create(None, 4, max(EVENT.size, REPLY.size), rec.SCHEMA_VERSION)
    r = RingReader.attach(w.name, rec.SCHEMA_VERSION)
    try:
        assert w.put_record(EVENT, _Event("chatter", 1.0, 2.0, text="barrier"))
        assert w.put_record(REPLY, CommandReply(3, CommandCode.STOP, ReplyResult.OK))
        with pytest.raises(RecordError, match="StatusCodec records of 553 bytes"):
            w.put_record(STATUS, StatusRecord())
        first, second = decode(r.poll()), decode(r.poll())
        assert isinstance(first, EventRecord) and first.kind == "chatter"
        assert isinstance(second, CommandReply) and second.request_id == 3
    finally:
        r.close()
        w.close()
        w.unlink()


# ---------------------------------------------------------------------------- arena


def test_surface_arena_round_trip_reuse_and_limits() -> None:
    w = SurfaceWriter.create(None, rec.SCHEMA_VERSION, slabs=2, max_points=5000)
    r = SurfaceReader.attach(w.name, rec.SCHEMA_VERSION)
    try:
        pts = np.random.default_rng(1).normal(size=(4140, 3))
        ref = w.put(pts)
        assert ref is not None and ref.points == 4140 and ref.seq % 2 == 0
        got = r.get(ref)
        assert got is not None and not got.flags.writeable
        np.testing.assert_array_equal(got, pts)
        assert w.put(None) is None and w.put(np.zeros((0, 3))) is None
        assert w.put(np.zeros((5001, 3))) is None and w.too_large == 1
        with pytest.raises(ValueError, match=r"shape \(4, 2\)"):
            w.put(np.zeros((4, 2)))
        w.put(pts[:10])
        w.put(pts[:20])  # slab 0 again: the first reference is stale now
        assert r.get(ref) is None and r.overwritten == 1
        with pytest.raises(LayoutMismatchError, match="record schema"):
            SurfaceReader.attach(w.name, rec.SCHEMA_VERSION + 1)
    finally:
        r.close()
        w.close()
        w.unlink()


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600))
def test_any_bytes_decode_or_raise_record_error(data: bytes) -> None:
    for blob in (data, bytes([rec.TAG_EVENT]) + data, bytes([rec.TAG_INSPECTION]) + data):
        with contextlib.suppress(RecordError):
            decode(blob)
