"""The cyclic runtime: clocks, the PLC-style scheduler, statistics and real-time set-up.

* :mod:`controller.runtime.clock` - ``Clock``, ``MonotonicClock``, ``VirtualClock``.
* :mod:`controller.runtime.scheduler` - ``TaskSpec``, ``TaskContext``,
  ``SchedulerConfig``, ``Scheduler``, ``SchedulerFault``.
* :mod:`controller.runtime.stats` - ``Histogram``, ``TaskStats``.
* :mod:`controller.runtime.rtsetup` - SCHED_FIFO, mlockall, affinity, timer slack,
  gc policy; ``controller rt report``.
* :mod:`controller.runtime.housekeeping` - ready-made slow tasks (``gc_task``).
* :mod:`controller.runtime.errors` - ``ConfigError``, ``SchedulerStateError``.
"""

from drivers import native as _native

__path__ = _native.extend(__path__, __name__)  # the compiled build first, when fresh
