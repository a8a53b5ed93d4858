"""The OEE arithmetic on a constructed state history and objects."""

from __future__ import annotations

import pytest

from controller.ipc.records import PackMLState as S
from controller.ipc.records import UnitMode as M
from controller.ops.oee import OeeCounter

RATED = 500.0


def feed(oee: OeeCounter, history: list[tuple[float, S, M, float]], step_s: float = 0.1) -> None:
    """``(until_s, state, mode, belt mm/s)`` pieces, sampled every ``step_s`` as the
    status block is; the belt travel integrates the speed."""
    t, s = 0.0, 0.0
    for until, state, mode, v in history:
        oee.sample(t, state, mode, s, RATED)  # the state changes at this status
        while t < until - 1e-9:
            t = round(t + step_s, 9)
            s += v * step_s
            oee.sample(t, state, mode, s, RATED)


def test_availability_performance_quality_of_a_constructed_shift() -> None:
    oee = OeeCounter(period_s=3600.0)
    feed(
        oee,
        [
            (10.0, S.STOPPED, M.PRODUCTION, 0.0),  # not planned
            (12.0, S.STARTING, M.PRODUCTION, 250.0),  # planned, not run
            (62.0, S.EXECUTE, M.PRODUCTION, 400.0),  # run 50 s at 400 of 500 mm/s
            (72.0, S.HELD, M.PRODUCTION, 0.0),  # planned downtime... counted down
            (102.0, S.EXECUTE, M.PRODUCTION, 500.0),  # run 30 s at full speed
            (110.0, S.ABORTED, M.PRODUCTION, 0.0),  # a fault: down
            (130.0, S.STOPPED, M.PRODUCTION, 0.0),  # stopped: not planned
            (150.0, S.EXECUTE, M.MAINTENANCE, 0.0),  # maintenance: not planned
        ],
    )
    for i in range(10):
        oee.object_left(20.0 + i, good=i not in (3, 7))  # 8 good of 10
    f = oee.figures()
    # planned: starting 2 + execute 50 + held 10 + execute 30 + aborted 8 = 100 s
    assert f["planned_s"] == pytest.approx(100.0, abs=1e-6)
    assert f["run_s"] == pytest.approx(80.0, abs=1e-6)
    assert f["availability"] == pytest.approx(0.8)
    # (50 x 400 + 30 x 500) / (80 x 500) = 35000 / 40000
    assert f["performance"] == pytest.approx(0.875)
    assert (f["processed"], f["good"]) == (10, 8)
    assert f["quality"] == pytest.approx(0.8)
    assert f["oee"] == pytest.approx(0.8 * 0.875 * 0.8, abs=1e-4)


def test_the_period_slides_and_cuts_a_segment_at_its_start() -> None:
    oee = OeeCounter(period_s=60.0)
    feed(
        oee,
        [
            (100.0, S.HELD, M.PRODUCTION, 0.0),  # 100 s down
            (130.0, S.EXECUTE, M.PRODUCTION, 500.0),  # then 30 s run
        ],
    )
    oee.object_left(10.0, good=False)  # left before the period: not counted
    oee.object_left(120.0, good=True)
    f = oee.figures()
    # the last 60 s: 30 s held, 30 s executing
    assert f["planned_s"] == pytest.approx(60.0, abs=1e-6)
    assert f["availability"] == pytest.approx(0.5)
    assert f["performance"] == pytest.approx(1.0)
    assert (f["processed"], f["good"], f["quality"]) == (1, 1, 1.0)


def test_nothing_to_divide_by_is_none_not_zero() -> None:
    oee = OeeCounter(period_s=60.0)
    feed(oee, [(20.0, S.STOPPED, M.PRODUCTION, 0.0), (30.0, S.IDLE, M.PRODUCTION, 0.0)])
    f = oee.figures()
    assert f["availability"] is None and f["performance"] is None
    assert f["quality"] is None and f["oee"] is None
    assert f["planned_s"] == 0.0 and f["run_s"] == 0.0
    oee.sample(31.0, S.HELD, M.PRODUCTION, 0.0, RATED)
    oee.sample(32.0, S.HELD, M.PRODUCTION, 0.0, RATED)
    assert oee.figures()["availability"] == 0.0  # planned, never run


def test_a_gap_in_the_samples_belongs_to_no_state() -> None:
    oee = OeeCounter(period_s=600.0)
    oee.sample(0.0, S.EXECUTE, M.PRODUCTION, 0.0, RATED)
    oee.sample(1.0, S.EXECUTE, M.PRODUCTION, 500.0, RATED)
    oee.sample(100.0, S.EXECUTE, M.PRODUCTION, 50000.0, RATED)  # 99 s unseen
    oee.sample(101.0, S.EXECUTE, M.PRODUCTION, 50500.0, RATED)
    f = oee.figures()
    assert f["run_s"] == pytest.approx(2.0) and f["performance"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="OEE period must be > 0 s"):
        OeeCounter(0.0)
