"""The machine-pause probe: gaps seen on every CPU at once are the machine's."""

from __future__ import annotations

from pathlib import Path

from harness.bench.pauses import Pause, PauseProbe, at_pause, machine_pauses

MS = 1_000_000
T = 1_800_000_000 * 1_000_000_000  # a Unix time in ns


def gap(start_ms: float, length_ms: float) -> tuple[int, int]:
    """(end, length) in ns, as a probe records it."""
    return (T + int((start_ms + length_ms) * MS), int(length_ms * MS))


def test_a_gap_on_every_cpu_at_once_is_a_machine_pause() -> None:
    cpu0 = [gap(100, 20), gap(500, 8)]  # the second: cpu0's own real-time work
    cpu1 = [gap(105, 24), gap(900, 6)]
    pauses = machine_pauses([cpu0, cpu1])
    assert len(pauses) == 1
    # the overlap of the two gaps: from 105 ms to 120 ms
    assert abs(pauses[0].start_s - (T / 1e9 + 0.105)) < 1e-6
    assert abs(pauses[0].ms - 15.0) < 1e-6


def test_gaps_that_do_not_overlap_are_no_pause() -> None:
    assert machine_pauses([[gap(100, 10)], [gap(110, 10)]]) == []
    assert machine_pauses([[gap(100, 10)], []]) == []


def test_three_cpus_need_all_three() -> None:
    a, b = [gap(0, 30)], [gap(10, 30)]
    assert len(machine_pauses([a, b, [gap(15, 10)]])) == 1
    assert machine_pauses([a, b, [gap(50, 10)]]) == []


def test_a_fault_raised_just_after_a_pause_came_at_it() -> None:
    p = Pause(1000.0, 24.0)
    assert at_pause(1000.06, [p]) == p  # detected on the scan's first cycles after
    assert at_pause(1000.5, [p]) is None  # long after: something else
    assert at_pause(999.0, [p]) is None  # before it


def test_the_probe_runs_on_every_cpu_and_stops(tmp_path: Path) -> None:
    import time

    with PauseProbe(tmp_path) as probe:
        time.sleep(0.3)
    rep = probe.report()
    assert len(probe.per_cpu) == len(probe.cpus) == len(rep["gaps_per_cpu"])
    assert rep["machine"]["count"] == len(probe.pauses)
    assert not probe.procs
