"""The scheduler on the real clock: behaviour only, never timing figures.

The machine is shared and noisy, so these tests check that the loop runs, stops
cleanly, fills its statistics and restores the process, not how fast it is.
"""

from __future__ import annotations

import gc
import json
import sys
import threading
import time

from controller.runtime.clock import MonotonicClock
from controller.runtime.housekeeping import GcCollector
from controller.runtime.scheduler import (
    FaultKind,
    Scheduler,
    SchedulerConfig,
    TaskContext,
    TaskSpec,
)

RUN_S = 0.3
STOP_TIMEOUT_S = 5.0


def test_real_clock_loop_runs_stops_cleanly_and_fills_statistics() -> None:
    config = SchedulerConfig(base_tick_us=1000, mlockall=False)
    sched = Scheduler(config, MonotonicClock())
    threads_seen: dict[str, set[str]] = {"scan": set(), "hk": set()}
    dts: set[float] = set()
    collector = GcCollector()

    def scan(ctx: TaskContext) -> None:
        threads_seen["scan"].add(threading.current_thread().name)
        dts.add(ctx.dt_s)

    def housekeeping(ctx: TaskContext) -> None:
        threads_seen["hk"].add(threading.current_thread().name)
        collector(ctx)
        if ctx.cycle == 1:
            raise KeyError("recipe")

    sched.add_task(TaskSpec("scan", 2000, 20, scan))
    sched.add_task(TaskSpec("hk", 20_000, 1, housekeeping))
    switch_before = sys.getswitchinterval()
    gc_before = gc.isenabled()

    sched.start()
    try:
        assert sched.running
        assert not gc.isenabled()  # gc_policy "freeze_disable"
        time.sleep(RUN_S)
    finally:
        stopped = sched.stop(timeout_s=STOP_TIMEOUT_S)

    assert stopped
    assert not sched.running
    assert not sched.healthy()
    assert not any(t.name.startswith("rt-") and t.is_alive() for t in threading.enumerate())
    assert gc.isenabled() == gc_before
    assert sys.getswitchinterval() == switch_before

    assert threads_seen["scan"] == {"rt-scan"}
    assert threads_seen["hk"] == {"rt-slow"}
    assert dts == {0.002}
    assert collector.collections >= 2

    stats = sched.stats()
    json.dumps(stats)
    assert stats["mode"] == "realtime"
    tasks = stats["tasks"]
    assert isinstance(tasks, dict)
    for name, thread in (("scan", "fast"), ("hk", "slow")):
        snap = tasks[name]
        assert snap["thread"] == thread
        assert snap["cycles"] > 0
        for hist in ("exec_us", "lateness_us"):
            h = snap[hist]
            assert h["count"] == snap["cycles"]
            assert h["min"] <= h["mean"] <= h["max"]
            assert h["min"] <= h["p50"] <= h["p99"] <= h["p99_9"] <= h["max"]
    assert sched.last_cycle_ns > 0

    faults = sched.drain_faults()
    raised = [f for f in faults if f.kind is FaultKind.TASK_EXCEPTION]
    assert [(f.task, f.cycle) for f in raised] == [("hk", 1)]
    assert "KeyError: 'recipe'" in raised[0].detail
    # Overrun faults may appear on a loaded machine; nothing else may.
    assert {f.kind for f in faults} <= {FaultKind.TASK_EXCEPTION, FaultKind.OVERRUN_WATCHDOG}

    report = sched.rt_report()
    assert report is not None
    names = {s.name for s in report.steps}
    assert names == {
        "sched_fifo",
        "cpu_affinity",
        "timer_slack",
        "slow_sched_fifo",
        "slow_timer_slack",
        "mlockall",
        "gc",
        "switch_interval",
    }
    gc_step = report.step("gc")
    assert gc_step is not None and gc_step.applied
    # The fast thread reports SCHED_FIFO as applied or says why not: never silent.
    fifo = report.step("sched_fifo")
    assert fifo is not None and fifo.requested and fifo.detail


def test_slow_thread_is_never_made_real_time_above_a_normal_fast_thread() -> None:
    config = SchedulerConfig(base_tick_us=1000, mlockall=False, fifo_priority=None)
    sched = Scheduler(config, MonotonicClock())
    sched.add_task(TaskSpec("scan", 2000, 20, lambda ctx: None))
    sched.add_task(TaskSpec("hk", 20_000, 1, lambda ctx: None))
    sched.start()
    try:
        time.sleep(0.05)
    finally:
        assert sched.stop(timeout_s=STOP_TIMEOUT_S)
    report = sched.rt_report()
    assert report is not None
    for name in ("sched_fifo", "slow_sched_fifo"):
        step = report.step(name)
        assert step is not None and not step.requested


def test_stop_before_start_and_twice_is_harmless() -> None:
    sched = Scheduler(SchedulerConfig(mlockall=False), MonotonicClock())
    assert sched.stop() is True
    sched.add_task(TaskSpec("scan", 2000, 20, lambda ctx: None))
    sched.start()
    assert sched.stop(timeout_s=STOP_TIMEOUT_S)
    assert sched.stop()


def test_monotonic_clock_never_returns_before_the_deadline() -> None:
    for spin_us in (0, 150):
        clock = MonotonicClock(spin_us=spin_us)
        for _ in range(20):
            deadline = clock.now_ns() + 300_000
            clock.sleep_until(deadline)
            assert clock.now_ns() >= deadline
        past = clock.now_ns() - 1_000_000
        clock.sleep_until(past)  # returns at once
