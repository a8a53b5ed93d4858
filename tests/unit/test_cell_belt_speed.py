"""The adaptive belt speed's decisions (``belt.adaptive``): slow for work the stations
cannot finish at speed, back up when they can, never faster than the operator's
setpoint, no hunting within ``hold_s``."""

from __future__ import annotations

from controller.cell.belt_speed import BeltSpeedPolicy
from controller.cell.capacity import Defect, StationWindow, serve
from controller.configuration.recipe import AdaptiveSpeedSettings

WINDOWS = (StationWindow(1000.0, 1300.0, 0.1),)
MARGIN_S = 0.05


def policy(**kw: float) -> BeltSpeedPolicy:
    settings = AdaptiveSpeedSettings(min_mm_s=200.0, max_mm_s=500.0, **kw)
    return BeltSpeedPolicy(settings, WINDOWS, MARGIN_S, period_s=0.004)


def heavy() -> list[Defect]:
    """Three defects of 0.4 s on one object just upstream of the window: the station
    does one of them at 500 mm/s (0.6 s in the window), all three at 200 mm/s."""
    return [Defect(900.0 + 5.0 * i, 0.4) for i in range(3)]


def test_nothing_known_runs_at_the_fastest_speed() -> None:
    p = policy()
    assert p.decide(0.0, [], [0.0], 500.0) == 500.0
    assert p.changes == 0
    assert p.every_scans == 25  # every 0.1 s at 4 ms


def test_slows_for_work_it_cannot_finish_at_speed_and_no_slower_than_needed() -> None:
    p = policy()
    d = heavy()
    assert serve(d, WINDOWS, 500.0, MARGIN_S).count == 1
    assert serve(d, WINDOWS, 200.0, MARGIN_S).count == 3
    v = p.decide(0.0, d, [0.0], 500.0)
    assert 200.0 <= v < 500.0
    # As much done as at the slowest speed, and one step faster would lose some.
    assert serve(d, WINDOWS, v, MARGIN_S).count == 3
    assert serve(d, WINDOWS, v + 25.0, MARGIN_S).count < 3
    assert p.changes == 1 and p.slowest_mm_s == v


def test_a_busy_station_counts() -> None:
    """The same single defect fits at speed with the tool free, not behind a long
    treatment under way."""
    d = [Defect(950.0, 0.3)]
    assert policy().decide(0.0, d, [0.0], 500.0) == 500.0
    assert policy().decide(0.0, d, [0.5], 500.0) < 500.0


def test_speeds_up_again_only_after_hold() -> None:
    p = policy(hold_s=1.0)
    slow = p.decide(0.0, heavy(), [0.0], 500.0)
    assert slow < 500.0
    # The work is done: nothing known, but within hold_s of the change it stays.
    assert p.decide(0.5, [], [0.0], 500.0) == slow
    assert p.decide(1.01, [], [0.0], 500.0) == 500.0
    assert p.changes == 2
    # Slowing down is never held back.
    assert p.decide(1.2, heavy(), [0.0], 500.0) < 500.0


def test_never_faster_than_the_operator_setpoint() -> None:
    p = policy()
    assert p.decide(0.0, [], [0.0], 350.0) == 350.0
    assert max(p.grid(350.0)) == 350.0
    assert p.grid(500.0)[:3] == [200.0, 225.0, 250.0]
    # An operator setpoint below the policy's range: the policy's slowest.
    assert p.grid(100.0) == [200.0]


def test_work_that_no_speed_saves_does_not_slow_the_belt() -> None:
    """A defect that is already past what any speed can save (it is leaving the window)
    leaves the belt at speed."""
    late = [Defect(1290.0, 0.4)]
    assert serve(late, WINDOWS, 200.0, MARGIN_S).count == 0
    assert policy().decide(0.0, late, [0.0], 500.0) == 500.0
