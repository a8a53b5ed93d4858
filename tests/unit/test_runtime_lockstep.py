"""The scheduler on the virtual clock: order, periods, overruns, watchdog, faults, repeatability."""

from __future__ import annotations

import json
import random
from collections.abc import Callable

import pytest

from controller.runtime.clock import VirtualClock
from controller.runtime.housekeeping import gc_task
from controller.runtime.scheduler import (
    FaultKind,
    Scheduler,
    SchedulerConfig,
    TaskContext,
    TaskSpec,
)

US = 1_000  # ns per microsecond
MS = 1_000_000  # ns per millisecond

Event = tuple[int, str, int]


def lockstep(**overrides: object) -> tuple[Scheduler, VirtualClock]:
    clock = VirtualClock()
    config = SchedulerConfig(**overrides)  # type: ignore[arg-type]
    return Scheduler(config, clock), clock


def recorder(log: list[Event], name: str) -> Callable[[TaskContext], None]:
    def body(ctx: TaskContext) -> None:
        log.append((ctx.cycle, name, ctx.now_ns))

    return body


def test_tasks_run_in_priority_order_at_their_periods() -> None:
    sched, _ = lockstep(base_tick_us=1000)
    log: list[Event] = []
    # Added out of priority order on purpose.
    sched.add_task(TaskSpec("slow", 5000, 1, recorder(log, "slow")))
    sched.add_task(TaskSpec("fast", 1000, 10, recorder(log, "fast")))
    sched.add_task(TaskSpec("mid", 2000, 5, recorder(log, "mid")))

    sched.run_ticks(10)

    # All grids start one tick after the clock's start: 1 ms.
    assert [e for e in log if e[1] == "fast"] == [(k, "fast", (1 + k) * MS) for k in range(10)]
    assert [e for e in log if e[1] == "mid"] == [(k, "mid", (1 + 2 * k) * MS) for k in range(5)]
    assert [e for e in log if e[1] == "slow"] == [(0, "slow", 1 * MS), (1, "slow", 6 * MS)]
    # At a common instant the more urgent task runs first.
    at_1ms = [name for _, name, t in log if t == 1 * MS]
    assert at_1ms == ["fast", "mid", "slow"]
    at_5ms = [name for _, name, t in log if t == 5 * MS]
    assert at_5ms == ["fast", "mid"]


def test_equal_priorities_run_in_the_order_added() -> None:
    sched, _ = lockstep(base_tick_us=1000)
    log: list[Event] = []
    sched.add_task(TaskSpec("top", 1000, 20, recorder(log, "top")))
    sched.add_task(TaskSpec("b", 1000, 3, recorder(log, "b")))
    sched.add_task(TaskSpec("a", 1000, 3, recorder(log, "a")))
    sched.step()
    assert [name for _, name, _ in log] == ["top", "b", "a"]


def test_context_carries_nominal_dt_and_grid_time() -> None:
    sched, clock = lockstep(base_tick_us=500)
    seen: list[tuple[float, int, int, int]] = []

    def body(ctx: TaskContext) -> None:
        seen.append((ctx.dt_s, ctx.now_ns, ctx.slot, ctx.cycle))
        assert ctx.task == "scan"

    sched.add_task(TaskSpec("scan", 2000, 10, body))
    sched.run_ticks(8)
    assert seen == [(0.002, 500 * US + k * 2 * MS, k, k) for k in range(2)]
    assert clock.now_ns() == 8 * 500 * US


def test_overrun_skips_to_the_next_slot_without_catch_up() -> None:
    sched, clock = lockstep(base_tick_us=1000, watchdog_sensitivity=3)
    seen: list[tuple[int, int, int, int, float]] = []

    def body(ctx: TaskContext) -> None:
        seen.append((ctx.cycle, ctx.slot, ctx.now_ns, ctx.missed_slots, ctx.dt_s))
        if ctx.cycle == 2:
            clock.advance(2500 * US)  # a slow body: 2.5 periods

    sched.add_task(TaskSpec("scan", 1000, 10, body))
    sched.run_ticks(8)

    # Released at 3 ms, ends at 5.5 ms: slots 4 ms and 5 ms are lost, next is 6 ms.
    assert seen == [
        (0, 0, 1 * MS, 0, 0.001),
        (1, 1, 2 * MS, 0, 0.001),
        (2, 2, 3 * MS, 0, 0.001),
        (3, 5, 6 * MS, 2, 0.001),
        (4, 6, 7 * MS, 0, 0.001),
        (5, 7, 8 * MS, 0, 0.001),
    ]
    snap = sched.task_stats("scan").snapshot()
    assert snap["cycles"] == 6
    assert snap["overruns"] == 1
    assert snap["lost_cycles"] == 2
    assert snap["longest_overrun_streak"] == 1
    assert sched.task_stats("scan").exec.max_ns == 2500 * US
    assert sched.drain_faults() == []  # one overrun is below the watchdog's sensitivity


def test_body_lasting_exactly_one_period_is_not_an_overrun() -> None:
    sched, clock = lockstep(base_tick_us=1000)
    sched.add_task(TaskSpec("scan", 1000, 10, lambda ctx: clock.advance(1000 * US)))
    sched.run_ticks(5)
    stats = sched.task_stats("scan")
    assert stats.cycles == 5
    assert stats.overruns == 0
    assert stats.lost_cycles == 0


def test_a_late_start_caused_by_a_more_urgent_task_counts_for_the_later_task() -> None:
    sched, clock = lockstep(base_tick_us=1000)

    def hog(ctx: TaskContext) -> None:
        if ctx.cycle == 0:
            clock.advance(1500 * US)

    sched.add_task(TaskSpec("hog", 4000, 10, hog))
    sched.add_task(TaskSpec("scan", 1000, 5, lambda ctx: None))
    sched.run_ticks(1)
    stats = sched.task_stats("scan")
    assert stats.lateness.max_ns == 1500 * US
    assert stats.overruns == 1
    assert stats.lost_cycles == 1  # released at 1 ms, ran at 2.5 ms: the 2 ms slot is lost


def test_a_cycle_woken_periods_late_serves_the_latest_slot_not_the_oldest() -> None:
    # Preempted before it starts (as by a hog on its CPU), the scan must run as the
    # slot it actually serves: its outputs carry that slot's time and the lost slots
    # are known to this cycle, so the motion catches up now, not one cycle later.
    sched, clock = lockstep(base_tick_us=1000)
    seen: list[tuple[int, int, int, int]] = []

    def hog(ctx: TaskContext) -> None:
        if ctx.cycle == 1:
            clock.advance(3200 * US)

    sched.add_task(TaskSpec("hog", 4000, 10, hog))
    sched.add_task(
        TaskSpec(
            "scan",
            1000,
            5,
            lambda ctx: seen.append((ctx.cycle, ctx.slot, ctx.now_ns, ctx.missed_slots)),
        )
    )
    sched.run_ticks(12)
    # The hog's second cycle (at 5 ms) holds the CPU until 8.2 ms: the scan released
    # at 5 ms wakes at 8.2 ms and serves the 8 ms slot; 5, 6 and 7 ms are lost.
    assert seen[4:7] == [(4, 7, 8 * MS, 3), (5, 8, 9 * MS, 0), (6, 9, 10 * MS, 0)]
    stats = sched.task_stats("scan")
    assert stats.lost_cycles == 3
    assert stats.lateness.max_ns == 3200 * US


def test_a_cycle_woken_most_of_a_period_late_waits_for_the_next_slot() -> None:
    # Woken 0.7 periods late, the scan would send its SYNC in the next slot: it
    # serves that slot instead, from its start, and the one it was due in is lost.
    sched, clock = lockstep(base_tick_us=1000)
    seen: list[tuple[int, int, int, int]] = []

    def hog(ctx: TaskContext) -> None:
        if ctx.cycle == 1:
            clock.advance(700 * US)

    def scan(ctx: TaskContext) -> None:
        seen.append((ctx.slot, ctx.now_ns, clock.now_ns(), ctx.missed_slots))

    sched.add_task(TaskSpec("hog", 4000, 10, hog))
    sched.add_task(TaskSpec("scan", 1000, 5, scan))
    sched.run_ticks(8)
    assert seen[4:6] == [(5, 6 * MS, 6 * MS, 1), (6, 7 * MS, 7 * MS, 0)]
    assert sched.task_stats("scan").lost_cycles == 1


def overrun_pattern(pattern: str, sensitivity: int) -> Scheduler:
    """One task; cycle k overruns (by one slot) when pattern[k] == 'x'."""
    sched, clock = lockstep(base_tick_us=1000, watchdog_sensitivity=sensitivity)

    def body(ctx: TaskContext) -> None:
        if ctx.cycle < len(pattern) and pattern[ctx.cycle] == "x":
            clock.advance(1500 * US)

    sched.add_task(TaskSpec("scan", 1000, 10, body))
    sched.run_ticks(4 * len(pattern))
    return sched


def test_watchdog_trips_once_per_streak_at_its_sensitivity() -> None:
    sched = overrun_pattern("xx.xxxxx.xxx..", sensitivity=3)
    faults = sched.drain_faults()
    assert [f.kind for f in faults] == [FaultKind.OVERRUN_WATCHDOG] * 2
    assert all(f.task == "scan" for f in faults)
    # Third overrun of the streak starting at cycle 3, and of the one starting at cycle 9.
    assert [f.cycle for f in faults] == [5, 11]
    stats = sched.task_stats("scan")
    assert stats.watchdog_faults == 2
    assert stats.overruns == 10
    assert stats.longest_overrun_streak == 5
    assert sched.drain_faults() == []


def test_watchdog_sensitivity_is_configurable() -> None:
    assert len(overrun_pattern("xx.xx.", sensitivity=2).drain_faults()) == 2
    assert len(overrun_pattern("xx.xx.", sensitivity=3).drain_faults()) == 0
    assert len(overrun_pattern("x.x.x.", sensitivity=1).drain_faults()) == 3


def test_health_follows_the_watchdog_streak() -> None:
    sched, clock = lockstep(base_tick_us=1000, watchdog_sensitivity=2)
    slow = {"on": False}

    def body(ctx: TaskContext) -> None:
        if slow["on"]:
            clock.advance(1500 * US)

    sched.add_task(TaskSpec("scan", 1000, 10, body))
    assert not sched.healthy()  # not stepped yet
    sched.run_ticks(3)
    assert sched.healthy()
    assert sched.last_cycle_ns == 3 * MS
    slow["on"] = True
    sched.run_ticks(6)
    assert not sched.healthy()
    slow["on"] = False
    sched.run_ticks(3)
    assert sched.healthy()


def test_a_raising_body_becomes_a_fault_and_the_task_keeps_running() -> None:
    sched, _ = lockstep(base_tick_us=1000)
    calls: list[int] = []
    other: list[int] = []

    def failing_scan(ctx: TaskContext) -> None:
        calls.append(ctx.cycle)
        if ctx.cycle == 2:
            raise ValueError("encoder count out of range")

    sched.add_task(TaskSpec("scan", 1000, 10, failing_scan))
    sched.add_task(TaskSpec("other", 1000, 1, lambda ctx: other.append(ctx.cycle)))
    sched.run_ticks(5)

    assert calls == [0, 1, 2, 3, 4]
    assert other == [0, 1, 2, 3, 4]
    (fault,) = sched.drain_faults()
    assert fault.task == "scan"
    assert fault.kind is FaultKind.TASK_EXCEPTION
    assert fault.cycle == 2
    assert fault.time_ns == 3 * MS
    assert "ValueError: encoder count out of range" in fault.detail
    assert "Traceback" in fault.traceback
    assert "failing_scan" in fault.traceback
    assert sched.task_stats("scan").exceptions == 1
    json.dumps(fault.to_dict())


def test_fault_queue_keeps_the_newest_and_counts_the_dropped() -> None:
    sched, _ = lockstep(base_tick_us=1000, max_faults=3)

    def boom(ctx: TaskContext) -> None:
        raise RuntimeError(f"cycle {ctx.cycle}")

    sched.add_task(TaskSpec("scan", 1000, 10, boom))
    sched.run_ticks(5)
    assert [f.cycle for f in sched.drain_faults()] == [2, 3, 4]
    assert sched.faults_total == 5
    assert sched.faults_dropped == 2


def scenario(seed: int) -> tuple[list[Event], str]:
    """Three tasks, random slow bodies and exceptions from a seeded generator."""
    sched, clock = lockstep(base_tick_us=500, watchdog_sensitivity=2)
    rng = random.Random(seed)
    log: list[Event] = []

    def scan(ctx: TaskContext) -> None:
        log.append((ctx.cycle, "scan", ctx.now_ns))
        clock.advance(rng.randrange(50 * US, 400 * US))
        if rng.random() < 0.02:
            clock.advance(rng.randrange(1 * MS, 5 * MS))

    def planner(ctx: TaskContext) -> None:
        log.append((ctx.cycle, "planner", ctx.now_ns))
        clock.advance(rng.randrange(0, 3 * MS))
        if rng.random() < 0.05:
            raise RuntimeError("no path")

    sched.add_task(TaskSpec("scan", 1000, 20, scan))
    sched.add_task(TaskSpec("planner", 10_000, 5, planner))
    sched.add_task(gc_task(period_us=50_000, priority=1))
    sched.run_ticks(4000)
    faults = [(f.task, f.kind.value, f.cycle, f.slot, f.time_ns) for f in sched.drain_faults()]
    stats = json.dumps({"stats": sched.stats(), "faults": faults}, sort_keys=True)
    return log, stats


def test_lockstep_runs_are_bit_for_bit_repeatable() -> None:
    log_a, stats_a = scenario(seed=7)
    log_b, stats_b = scenario(seed=7)
    assert len(log_a) > 1000
    assert log_a == log_b
    assert stats_a == stats_b
    log_c, _ = scenario(seed=8)
    assert log_c != log_a  # the seed matters, so the comparison above is not vacuous


def test_stats_snapshot_is_json_ready_with_documented_keys() -> None:
    sched, clock = lockstep(base_tick_us=1000)
    sched.add_task(TaskSpec("scan", 1000, 10, lambda ctx: clock.advance(100 * US)))
    sched.run_ticks(100)
    stats = sched.stats()
    text = json.dumps(stats)
    assert json.loads(text)["mode"] == "lockstep"
    task = stats["tasks"]["scan"]  # type: ignore[index]
    assert task["cycles"] == 100
    assert task["thread"] == "lockstep"
    assert task["period_us"] == 1000
    for key in ("min", "mean", "max", "p50", "p99", "p99_9"):
        assert task["exec_us"][key] == pytest.approx(100.0)
        assert task["lateness_us"][key] == 0.0
    assert stats["rt"] is None
    assert stats["ticks"] == 100


def test_replace_body_runs_the_new_body_and_hands_back_the_old_one() -> None:
    sched, _clock = lockstep(base_tick_us=1000)
    log: list[Event] = []
    first = recorder(log, "first")
    sched.add_task(TaskSpec("scan", 1000, 10, first))
    sched.run_ticks(2)

    def wrapped(ctx: TaskContext) -> None:
        old(ctx)
        log.append((ctx.cycle, "wrapped", ctx.now_ns))

    old = sched.replace_body("scan", wrapped)
    assert old is first
    sched.run_ticks(1)
    assert [name for _, name, _ in log] == ["first", "first", "first", "wrapped"]
    with pytest.raises(KeyError):
        sched.replace_body("nope", wrapped)
