"""The scheduler's configuration records, :class:`TaskSpec` and :class:`SchedulerConfig`,
and their checks.

They are kept apart from :mod:`controller.runtime.scheduler` because that module may
run compiled (:mod:`drivers.native`), where a field of the wrong type would be refused
by a bare ``TypeError``; checked here, in Python, a wrong value always gets the
:class:`~controller.runtime.errors.ConfigError` that names the field and the rule.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from controller.runtime import rtsetup
from controller.runtime.errors import ConfigError
from controller.runtime.stats import DEFAULT_RANGE_US

if TYPE_CHECKING:
    from controller.runtime.scheduler import TaskContext

PRIORITY_MIN = 0
"""Least urgent task priority."""
PRIORITY_MAX = 31
"""Most urgent task priority."""

DEFAULT_BASE_TICK_US = 1_000
DEFAULT_SPIN_US = 150
DEFAULT_WATCHDOG_SENSITIVITY = 3
DEFAULT_MAX_FAULTS = 1_024
DEFAULT_SLOW_FIFO_PRIORITY = 1
"""SCHED_FIFO priority of the slow thread: above every normal process, below the fast task."""
DEFAULT_BUSY_SWITCH_INTERVAL_US = 5_000
"""CPython's own default switch interval, us; used while the fast task is busy."""

TaskBody = Callable[["TaskContext"], None]


@dataclass(frozen=True)
class TaskSpec:
    """A cyclic task.

    Attributes:
        name: unique, non-empty.
        period_us: period, microseconds; a whole multiple of the base tick.
        priority: ``PRIORITY_MIN``..``PRIORITY_MAX``, higher = more urgent; ties
            run in the order the tasks were added.
        body: called once per cycle with the task's :class:`TaskContext`.

    Values are checked by :meth:`Scheduler.add_task`, which knows the task's
    index and the base tick, so that errors name ``tasks[i].field``.
    """

    name: str
    period_us: int
    priority: int
    body: TaskBody


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _need_int(name: str, value: object, minimum: int) -> None:
    if not _is_int(value):
        raise ConfigError(name, value, "must be an integer")
    assert isinstance(value, int)
    if value < minimum:
        raise ConfigError(name, value, f"must be >= {minimum}")


@dataclass(frozen=True)
class SchedulerConfig:
    """Scheduler settings, checked on construction.

    Attributes:
        base_tick_us: grid of all periods, us (> 0); one lockstep step.
        spin_us: busy-wait tail before each fast-task deadline, us (>= 0, 0 = off).
        watchdog_sensitivity: overruns in a row that raise a fault (>= 1).
        fifo_priority: SCHED_FIFO priority of the fast thread (1..99), None = SCHED_OTHER.
        slow_fifo_priority: SCHED_FIFO priority of the slow thread (1..99, below
            ``fifo_priority``), None = SCHED_OTHER; not applied when ``fifo_priority``
            is None. A normal process must not preempt
            the slow thread while it holds the interpreter lock: the fast task would
            wait for the lock until the slow thread gets a CPU again (milliseconds on
            a loaded machine). Keep slow bodies light: they run above normal processes.
        cpu_affinity: CPUs the fast thread is pinned to; empty = not pinned.
        mlockall: lock the process's memory at start.
        gc_policy: ``"freeze_disable"``: collect, ``gc.freeze()``, ``gc.disable()`` at
            start, re-enable at stop (add a housekeeping task that calls
            :func:`~controller.runtime.rtsetup.collect_garbage`); ``"default"``:
            leave the collector alone.
        switch_interval_us: interpreter switch interval while the fast task sleeps, us;
            below ``spin_us``, so that a slow thread holding the interpreter lock hands
            it to the waking fast task within the spin tail (0 = leave the interval
            alone, also during cycles).
        busy_switch_interval_us: switch interval from the fast task's wake-up to the
            end of its cycle, us; longer than a cycle, so that a thread waking
            meanwhile waits instead of forcing a hand-over (which would wait for that
            thread to get a CPU: a priority inversion of milliseconds under load).
        timer_slack_ns: timer slack of the fast thread, ns (None = kernel default).
        histogram_range_us: range of the statistics histograms, us (1 us bins).
        max_faults: faults kept until drained; older ones are dropped (counted).

    Raises:
        ConfigError: naming the field, the value and the rule.
    """

    base_tick_us: int = DEFAULT_BASE_TICK_US
    spin_us: int = DEFAULT_SPIN_US
    watchdog_sensitivity: int = DEFAULT_WATCHDOG_SENSITIVITY
    fifo_priority: int | None = rtsetup.DEFAULT_FIFO_PRIORITY
    slow_fifo_priority: int | None = DEFAULT_SLOW_FIFO_PRIORITY
    cpu_affinity: tuple[int, ...] = ()
    mlockall: bool = True
    gc_policy: rtsetup.GcPolicy = "freeze_disable"
    switch_interval_us: int = rtsetup.DEFAULT_SWITCH_INTERVAL_US
    busy_switch_interval_us: int = DEFAULT_BUSY_SWITCH_INTERVAL_US
    timer_slack_ns: int | None = rtsetup.DEFAULT_TIMER_SLACK_NS
    histogram_range_us: int = DEFAULT_RANGE_US
    max_faults: int = DEFAULT_MAX_FAULTS

    def __post_init__(self) -> None:
        need_int = _need_int
        need_int("base_tick_us", self.base_tick_us, 1)
        need_int("spin_us", self.spin_us, 0)
        need_int("watchdog_sensitivity", self.watchdog_sensitivity, 1)
        if self.fifo_priority is not None:
            need_int("fifo_priority", self.fifo_priority, rtsetup.FIFO_PRIORITY_MIN)
            if self.fifo_priority > rtsetup.FIFO_PRIORITY_MAX:
                raise ConfigError(
                    "fifo_priority",
                    self.fifo_priority,
                    f"must be from {rtsetup.FIFO_PRIORITY_MIN} to {rtsetup.FIFO_PRIORITY_MAX}",
                )
        if self.slow_fifo_priority is not None:
            need_int("slow_fifo_priority", self.slow_fifo_priority, rtsetup.FIFO_PRIORITY_MIN)
            top = rtsetup.FIFO_PRIORITY_MAX if self.fifo_priority is None else self.fifo_priority
            if self.slow_fifo_priority > top or (
                self.fifo_priority is not None and self.slow_fifo_priority >= self.fifo_priority
            ):
                raise ConfigError(
                    "slow_fifo_priority",
                    self.slow_fifo_priority,
                    f"must be from {rtsetup.FIFO_PRIORITY_MIN} to below fifo_priority = "
                    f"{self.fifo_priority}",
                )
        if not isinstance(self.cpu_affinity, tuple):
            raise ConfigError("cpu_affinity", self.cpu_affinity, "must be a tuple of CPU numbers")
        for i, cpu in enumerate(self.cpu_affinity):
            need_int(f"cpu_affinity[{i}]", cpu, 0)
        if len(set(self.cpu_affinity)) != len(self.cpu_affinity):
            raise ConfigError("cpu_affinity", self.cpu_affinity, "lists a CPU twice")
        if not isinstance(self.mlockall, bool):
            raise ConfigError("mlockall", self.mlockall, "must be true or false")
        if self.gc_policy not in rtsetup.GC_POLICIES:
            raise ConfigError(
                "gc_policy", self.gc_policy, f"must be one of {', '.join(rtsetup.GC_POLICIES)}"
            )
        need_int("switch_interval_us", self.switch_interval_us, 0)
        if self.spin_us > 0 and self.switch_interval_us >= self.spin_us:
            raise ConfigError(
                "switch_interval_us",
                self.switch_interval_us,
                f"must be below spin_us = {self.spin_us}, so that the fast task takes the "
                "interpreter lock back before its deadline",
            )
        need_int("busy_switch_interval_us", self.busy_switch_interval_us, 1)
        if self.switch_interval_us > 0 and self.busy_switch_interval_us <= self.switch_interval_us:
            raise ConfigError(
                "busy_switch_interval_us",
                self.busy_switch_interval_us,
                f"must be above switch_interval_us = {self.switch_interval_us}",
            )
        if self.timer_slack_ns is not None:
            need_int("timer_slack_ns", self.timer_slack_ns, 1)
        need_int("histogram_range_us", self.histogram_range_us, 1)
        need_int("max_faults", self.max_faults, 1)


def check_task(spec: TaskSpec, index: int, tick_us: int, taken: Sequence[str]) -> None:
    """Check ``spec`` as task ``index`` of a scheduler with base tick ``tick_us`` whose
    tasks so far are named ``taken``.

    Raises:
        ConfigError: naming ``tasks[index].field``, the value and the rule.
    """
    where = f"tasks[{index}]"

    def bad(fld: str, value: object, rule: str) -> ConfigError:
        name = spec.name if isinstance(spec.name, str) and spec.name else "?"
        return ConfigError(f"{where}.{fld}", value, f"{rule} (task '{name}')")

    if not isinstance(spec.name, str) or not spec.name:
        raise bad("name", spec.name, "must be a non-empty string")
    for j, other in enumerate(taken):
        if other == spec.name:
            raise bad("name", spec.name, f"already used by tasks[{j}]")
    if not _is_int(spec.period_us):
        raise bad("period_us", spec.period_us, "must be an integer number of microseconds")
    if spec.period_us <= 0:
        raise bad("period_us", spec.period_us, "must be > 0")
    if spec.period_us % tick_us:
        raise bad(
            "period_us", spec.period_us, f"must be a whole multiple of base_tick_us = {tick_us}"
        )
    if not _is_int(spec.priority) or not PRIORITY_MIN <= spec.priority <= PRIORITY_MAX:
        raise bad(
            "priority",
            spec.priority,
            f"unknown priority: must be an integer from {PRIORITY_MIN} (least urgent) "
            f"to {PRIORITY_MAX} (most urgent)",
        )
    if not callable(spec.body):
        raise bad("body", spec.body, "must be callable as body(ctx)")
