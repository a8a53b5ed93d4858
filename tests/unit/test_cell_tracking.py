"""Object tracking: light-barrier edges, debounce in belt millimetres, flags."""

from __future__ import annotations

from controller.cell.tracking import ObjectTracker, TrackedObject, TrackEvent, TrackingSettings

SETTINGS = TrackingSettings(
    min_length_mm=20.0, min_gap_mm=5.0, min_spacing_mm=30.0, stuck_length_mm=270.0
)
STEP_MM = 1.0  # belt travel per scan (0.5 m/s at 2 ms)


def run(
    profile: list[tuple[float, float]], total_mm: float
) -> tuple[list[tuple[TrackEvent, TrackedObject | None, float]], ObjectTracker]:
    """``profile``: blocked intervals [start, end) in belt mm; scans every STEP_MM."""
    events: list[tuple[TrackEvent, TrackedObject | None, float]] = []
    tr = ObjectTracker(SETTINGS, lambda ev, obj, s, _t: events.append((ev, obj, s)))
    s = 0.0
    while s <= total_mm:
        blocked = any(a <= s < b for a, b in profile)
        tr.scan(blocked, s, round(s * 100))
        s += STEP_MM
    return events, tr


def kinds(events: list[tuple[TrackEvent, TrackedObject | None, float]]) -> list[TrackEvent]:
    return [e[0] for e in events]


def test_leading_edge_latches_position_and_trailing_edge_gives_length() -> None:
    events, _ = run([(100.0, 160.0)], 300.0)
    assert kinds(events) == [TrackEvent.TRIGGERED, TrackEvent.LENGTH]
    obj = events[0][1]
    assert obj is not None
    assert obj.object_id == 1
    assert obj.s0_mm == 100.0
    assert obj.s0_counts == 10000
    assert obj.length_mm == 60.0
    assert not obj.flags


def test_short_pulse_is_chatter_not_an_object() -> None:
    events, tr = run([(100.0, 104.0)], 300.0)
    assert kinds(events) == [TrackEvent.CHATTER]
    assert tr.chatter_count == 1


def test_short_gap_inside_an_object_does_not_split_it() -> None:
    events, _ = run([(100.0, 130.0), (133.0, 170.0)], 300.0)
    assert kinds(events) == [TrackEvent.TRIGGERED, TrackEvent.LENGTH]
    obj = events[0][1]
    assert obj is not None and obj.length_mm == 70.0


def test_two_objects_get_two_ids_and_close_one_is_flagged_not_merged() -> None:
    # Second leading edge 27 mm after the first one's (< min_spacing 30), gap 6 mm (> min_gap).
    events, _ = run([(100.0, 121.0), (127.0, 160.0)], 300.0)
    trig = [e[1] for e in events if e[0] is TrackEvent.TRIGGERED]
    assert [o.object_id for o in trig if o] == [1, 2]
    assert trig[1] is not None and "too_close" in trig[1].flags
    assert trig[0] is not None and "too_close" not in trig[0].flags


def test_stuck_barrier_is_reported_once_and_release_reported() -> None:
    events, tr = run([(100.0, 500.0)], 600.0)
    ks = kinds(events)
    assert ks.count(TrackEvent.STUCK) == 1
    assert TrackEvent.RELEASED in ks
    assert not tr.stuck


def test_chattering_barrier_makes_no_ghosts_and_keeps_real_objects() -> None:
    # Real objects at 100-160 and 300-350, with 2 mm flickers in between.
    flicker = [(200.0 + 10 * k, 202.0 + 10 * k) for k in range(8)]
    events, tr = run([(100.0, 160.0), *flicker, (300.0, 350.0)], 500.0)
    trig = [e[1] for e in events if e[0] is TrackEvent.TRIGGERED]
    assert [o.s0_mm for o in trig if o] == [100.0, 300.0]
    assert tr.chatter_count == 8
