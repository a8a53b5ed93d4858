"""Errors raised by the cyclic runtime.

The runtime raises only at set-up time (bad configuration, wrong call order).
Once a scheduler runs, nothing is raised into the cycle: task errors and
watchdog trips become :class:`~controller.runtime.scheduler.SchedulerFault`
records that the cell polls.
"""

from __future__ import annotations


class RuntimeSetupError(Exception):
    """Base class of the errors the runtime raises at set-up time."""


class ConfigError(RuntimeSetupError, ValueError):
    """A configuration value breaks a rule.

    The message names the field (as a path such as ``tasks[1].period_us``), the
    value and the rule, e.g. ``tasks[1].period_us = 3000: must be a whole
    multiple of base_tick_us = 2000``. The parts stay available as attributes so
    that a loader can prefix the file name and YAML path.

    Attributes:
        field: dotted path of the offending field.
        value: the value that was given.
        rule: what the value must satisfy.
    """

    def __init__(self, field: str, value: object, rule: str) -> None:
        self.field = field
        self.value = value
        self.rule = rule
        super().__init__(f"{field} = {value!r}: {rule}")


class SchedulerStateError(RuntimeSetupError, RuntimeError):
    """A scheduler method was called in a state that does not allow it.

    Examples: ``add_task()`` after ``start()``, ``step()`` on a real clock,
    ``start()`` twice.
    """
