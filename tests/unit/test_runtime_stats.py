"""Histograms and counters of the cycle statistics, and the virtual clock."""

from __future__ import annotations

import json

import pytest

from controller.runtime.clock import VirtualClock
from controller.runtime.stats import Histogram, TaskStats

US = 1_000


def test_empty_histogram_reports_none() -> None:
    snap = Histogram().snapshot()
    assert snap["count"] == 0
    for key in ("min", "mean", "max", "p50", "p99", "p99_9"):
        assert snap[key] is None
    json.dumps(snap)


def test_percentiles_are_bin_upper_edges_clipped_to_min_and_max() -> None:
    h = Histogram(range_us=1000)
    for v_us in range(1, 1001):  # 1..1000 us, one sample each
        h.add(v_us * US - 1)  # just below each whole microsecond
    snap = h.snapshot()
    assert snap["count"] == 1000
    assert snap["min"] == pytest.approx(0.999)
    assert snap["max"] == pytest.approx(999.999)
    assert snap["mean"] == pytest.approx(500.499)
    assert snap["p50"] == 500.0
    assert snap["p99"] == 990.0
    assert snap["p99_9"] == pytest.approx(999.0)
    assert snap["overflow"] == 0


def test_overflow_counts_and_reports_the_max() -> None:
    h = Histogram(range_us=100)
    for _ in range(98):
        h.add(10 * US)
    h.add(5_000 * US)
    h.add(7_000 * US)
    snap = h.snapshot()
    assert snap["overflow"] == 2
    assert snap["max"] == 7000.0
    assert snap["p99"] == 7000.0  # rank 99 of 100 lies in the overflow bin
    assert snap["p50"] == 11.0  # 10 us lies in the bin [10, 11) us: rounded up to its edge


def test_count_at_least() -> None:
    h = Histogram(range_us=100)
    for v_us in (1, 5, 50, 99, 500):
        h.add(v_us * US)
    assert h.count_at_least_us(50) == 3
    assert h.count_at_least_us(0) == 5
    assert h.count_at_least_us(1_000) == 1  # beyond the range: the overflow bin


def test_negative_samples_land_in_the_first_bin() -> None:
    h = Histogram(range_us=100)
    h.add(-3 * US)
    assert h.snapshot()["min"] == -3.0
    assert h.percentile_us(0.5) == -3.0


def test_merge_adds_samples() -> None:
    a, b = Histogram(range_us=100), Histogram(range_us=100)
    a.add(1 * US)
    b.add(50 * US)
    a.merge(b)
    assert a.count == 2
    assert a.max_ns == 50 * US
    assert a.min_ns == 1 * US
    with pytest.raises(ValueError, match="different bins"):
        a.merge(Histogram(range_us=200))


def test_bad_histogram_sizes() -> None:
    with pytest.raises(ValueError, match="bin_us must divide range_us"):
        Histogram(range_us=10, bin_us=3)


def test_task_stats_streaks_and_lost_cycles() -> None:
    s = TaskStats(range_us=100)
    assert s.record(0, 10 * US, 0) == 0
    assert s.record(0, 10 * US, 2) == 1
    assert s.record(0, 10 * US, 1) == 2
    assert s.record(0, 10 * US, 0) == 0
    assert s.record(0, 10 * US, 1) == 1
    snap = s.snapshot()
    assert snap["cycles"] == 5
    assert snap["overruns"] == 3
    assert snap["lost_cycles"] == 4
    assert snap["longest_overrun_streak"] == 2
    assert snap["overrun_streak"] == 1
    other = TaskStats(range_us=100)
    other.record(5 * US, 1 * US, 0)
    s.merge(other)
    assert s.cycles == 6
    assert s.overrun_streak == 0
    json.dumps(s.snapshot())


def test_virtual_clock_only_moves_forward_when_told() -> None:
    clock = VirtualClock(start_ns=100)
    assert clock.now_ns() == 100
    clock.sleep_until(50)
    assert clock.now_ns() == 100
    clock.sleep_until(1_000)
    assert clock.now_ns() == 1_000
    clock.advance(5)
    assert clock.now_ns() == 1_005
    with pytest.raises(ValueError, match="never runs backwards"):
        clock.advance(-1)
