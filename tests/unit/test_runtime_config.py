"""Bad scheduler configuration is refused with an error that names the field."""

from __future__ import annotations

import pytest

from controller.runtime.clock import MonotonicClock, VirtualClock
from controller.runtime.errors import ConfigError, SchedulerStateError
from controller.runtime.scheduler import (
    PRIORITY_MAX,
    Scheduler,
    SchedulerConfig,
    TaskContext,
    TaskSpec,
)


def noop(ctx: TaskContext) -> None:
    return None


def scheduler_with_scan(base_tick_us: int = 2000) -> Scheduler:
    sched = Scheduler(SchedulerConfig(base_tick_us=base_tick_us), VirtualClock())
    sched.add_task(TaskSpec("scan", 2000, 10, noop))
    return sched


def test_period_not_a_multiple_of_the_tick_names_the_task_field() -> None:
    sched = scheduler_with_scan()
    with pytest.raises(ConfigError) as info:
        sched.add_task(TaskSpec("housekeeping", 3000, 1, noop))
    assert str(info.value) == (
        "tasks[1].period_us = 3000: must be a whole multiple of base_tick_us = 2000 "
        "(task 'housekeeping')"
    )
    assert info.value.field == "tasks[1].period_us"
    assert info.value.value == 3000
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("period_us", [0, -2000])
def test_zero_or_negative_period(period_us: int) -> None:
    sched = scheduler_with_scan()
    with pytest.raises(ConfigError, match=rf"^tasks\[1\]\.period_us = {period_us}: must be > 0"):
        sched.add_task(TaskSpec("hk", period_us, 1, noop))


def test_period_must_be_an_integer() -> None:
    sched = scheduler_with_scan()
    with pytest.raises(ConfigError, match=r"tasks\[1\]\.period_us = 2000\.0: must be an integer"):
        sched.add_task(TaskSpec("hk", 2000.0, 1, noop))  # type: ignore[arg-type]


@pytest.mark.parametrize("priority", [-1, PRIORITY_MAX + 1, "high", True, 2.0])
def test_unknown_priority(priority: object) -> None:
    sched = scheduler_with_scan()
    with pytest.raises(ConfigError, match=r"^tasks\[1\]\.priority = .*: unknown priority") as info:
        sched.add_task(TaskSpec("hk", 4000, priority, noop))  # type: ignore[arg-type]
    assert info.value.field == "tasks[1].priority"


def test_duplicate_or_empty_name_and_bad_body() -> None:
    sched = scheduler_with_scan()
    with pytest.raises(ConfigError, match=r"tasks\[1\]\.name = 'scan': already used by tasks\[0\]"):
        sched.add_task(TaskSpec("scan", 4000, 1, noop))
    with pytest.raises(ConfigError, match=r"tasks\[1\]\.name = '': must be a non-empty string"):
        sched.add_task(TaskSpec("", 4000, 1, noop))
    with pytest.raises(ConfigError, match=r"tasks\[1\]\.body = 42: must be callable"):
        sched.add_task(TaskSpec("hk", 4000, 1, 42))  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("field", "value", "rule"),
    [
        ("base_tick_us", 0, "must be >= 1"),
        ("base_tick_us", 1.5, "must be an integer"),
        ("spin_us", -1, "must be >= 0"),
        ("watchdog_sensitivity", 0, "must be >= 1"),
        ("fifo_priority", 0, "must be >= 1"),
        ("fifo_priority", 100, "must be from 1 to 99"),
        ("slow_fifo_priority", 80, "must be from 1 to below fifo_priority = 80"),
        ("busy_switch_interval_us", 50, "must be above switch_interval_us = 50"),
        ("cpu_affinity", [1], "must be a tuple"),
        ("cpu_affinity", (1, 1), "lists a CPU twice"),
        ("gc_policy", "sometimes", "must be one of freeze_disable, default"),
        ("switch_interval_us", 150, "must be below spin_us = 150"),
        ("mlockall", "yes", "must be true or false"),
        ("max_faults", 0, "must be >= 1"),
    ],
)
def test_bad_config_fields(field: str, value: object, rule: str) -> None:
    with pytest.raises(ConfigError) as info:
        SchedulerConfig(**{field: value})  # type: ignore[arg-type]
    assert str(info.value).startswith(f"{field} = {value!r}: {rule}")
    assert info.value.field == field


def test_cpu_list_error_names_the_entry() -> None:
    with pytest.raises(ConfigError, match=r"^cpu_affinity\[1\] = -1: must be >= 0"):
        SchedulerConfig(cpu_affinity=(0, -1))


def test_spin_of_half_the_fast_period_or_more_is_refused() -> None:
    sched = Scheduler(SchedulerConfig(base_tick_us=500, spin_us=600), VirtualClock())
    sched.add_task(TaskSpec("scan", 1000, 10, noop))
    with pytest.raises(ConfigError, match=r"^spin_us = 600: must be below half the fast task"):
        sched.step()


def test_wrong_clock_or_order_is_a_state_error() -> None:
    real = Scheduler(SchedulerConfig(), MonotonicClock())
    real.add_task(TaskSpec("scan", 2000, 10, noop))
    with pytest.raises(SchedulerStateError, match="VirtualClock"):
        real.step()

    virtual = scheduler_with_scan()
    with pytest.raises(SchedulerStateError, match="real clock"):
        virtual.start()
    virtual.step()
    with pytest.raises(SchedulerStateError, match="add_task"):
        virtual.add_task(TaskSpec("late", 4000, 1, noop))

    empty = Scheduler(SchedulerConfig(), VirtualClock())
    with pytest.raises(SchedulerStateError, match="no tasks"):
        empty.step()


def test_monotonic_clock_rejects_a_negative_spin() -> None:
    with pytest.raises(ConfigError, match=r"^spin_us = -5"):
        MonotonicClock(spin_us=-5)


def test_timer_slack_none_leaves_the_kernel_default_and_zero_is_refused() -> None:
    assert SchedulerConfig(timer_slack_ns=None).timer_slack_ns is None
    with pytest.raises(ConfigError, match=r"^timer_slack_ns = 0: must be >= 1"):
        SchedulerConfig(timer_slack_ns=0)
    with pytest.raises(ConfigError, match=r"^busy_switch_interval_us = 0: must be >= 1"):
        SchedulerConfig(busy_switch_interval_us=0, switch_interval_us=0)
