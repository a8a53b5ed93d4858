"""Ready-made slow tasks for the scheduler.

:func:`gc_task` is the controlled garbage collection that goes with the
scheduler's default ``gc_policy = "freeze_disable"``: automatic collection is off
while the scheduler runs, and this task collects at a quiet moment of the slow
thread instead (it starts only outside the fast task's busy window).
"""

from __future__ import annotations

from controller.runtime.rtsetup import collect_garbage
from controller.runtime.scheduler import PRIORITY_MIN, TaskContext, TaskSpec

DEFAULT_GC_PERIOD_US = 100_000
"""Default collection period, us (10 Hz)."""
DEFAULT_GC_GENERATION = 0
DEFAULT_FULL_EVERY = 0


class GcCollector:
    """Task body: ``gc.collect(generation)`` each cycle, a full one every ``full_every``.

    Attributes:
        last_ns: duration of the last collection, ns.
        max_ns: longest collection so far, ns.
        collections: collections done.
    """

    def __init__(self, generation: int = DEFAULT_GC_GENERATION, full_every: int = 0) -> None:
        """Collect ``generation`` (0..2) each cycle; every ``full_every`` cycles (0 = never)
        collect all generations instead.

        Raises:
            ValueError: ``generation`` outside 0..2 or ``full_every`` negative.
        """
        if generation not in (0, 1, 2):
            raise ValueError(f"generation = {generation}: must be 0, 1 or 2")
        if full_every < 0:
            raise ValueError(f"full_every = {full_every}: must be >= 0")
        self.generation = generation
        self.full_every = full_every
        self.last_ns = 0
        self.max_ns = 0
        self.collections = 0

    def __call__(self, ctx: TaskContext) -> None:
        """Collect once (see the class docstring)."""
        self.collections += 1
        full = self.full_every > 0 and self.collections % self.full_every == 0
        self.last_ns = collect_garbage(2 if full else self.generation)
        if self.last_ns > self.max_ns:
            self.max_ns = self.last_ns


def gc_task(
    name: str = "gc",
    period_us: int = DEFAULT_GC_PERIOD_US,
    priority: int = PRIORITY_MIN,
    generation: int = DEFAULT_GC_GENERATION,
    full_every: int = DEFAULT_FULL_EVERY,
) -> TaskSpec:
    """A housekeeping task that runs a :class:`GcCollector` every ``period_us`` (us).

    Give it a priority below the fast task so that it runs in the slow thread.
    """
    return TaskSpec(name, period_us, priority, GcCollector(generation, full_every))
