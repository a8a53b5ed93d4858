"""A planning worker process that the cyclic task can feed and poll without blocking.

The planner runs Python between numpy calls, so in a thread of the controller process
it would hold the GIL for up to the interpreter's switch interval (5 ms) at a time
and delay the 2 ms cyclic task. Run it in another process instead:

    worker = PlanningWorker()            # at start-up, outside the cyclic task
    ticket = worker.submit(job)          # in a cycle: returns at once
    for ticket, outcome in worker.poll():  # in later cycles: never waits
        ...                              # PlanResult or PlanFailure (never raises)
    worker.close()                       # at shut-down

Deadlines are the caller's: it knows its clock; a job whose result comes too late can
be ignored, or cancelled if it has not started (:meth:`PlanningWorker.cancel`).
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import Future, ProcessPoolExecutor

from controller.planning.planner import PlanFailure, PlanJob, PlanResult, run_plan_job


def _warm_up() -> None:
    """Imports the planner in the worker so that the first real job does not pay for it."""
    import controller.planning.planner  # noqa: F401


class PlanningWorker:
    """One (or ``processes``) worker process(es) running :func:`run_plan_job`.

    ``start_method``: multiprocessing start method ("forkserver" by default: the
    worker does not inherit the controller's threads, sockets or real-time settings).
    """

    def __init__(self, processes: int = 1, start_method: str = "forkserver") -> None:
        context = multiprocessing.get_context(start_method)
        self._pool = ProcessPoolExecutor(
            max_workers=processes, mp_context=context, initializer=_warm_up
        )
        self._jobs: dict[int, Future[PlanResult | PlanFailure]] = {}
        self._next = 0

    def submit(self, job: PlanJob) -> int:
        """Queue a job; returns its ticket at once (the job is pickled in the background)."""
        ticket = self._next
        self._next += 1
        self._jobs[ticket] = self._pool.submit(run_plan_job, job)
        return ticket

    def poll(self) -> list[tuple[int, PlanResult | PlanFailure]]:
        """The jobs finished since the last poll, as (ticket, outcome); never waits.

        A job that died with its process comes back as a PlanFailure of kind "error".
        """
        done: list[tuple[int, PlanResult | PlanFailure]] = []
        for ticket, future in list(self._jobs.items()):
            if not future.done():
                continue
            del self._jobs[ticket]
            if future.cancelled():
                continue
            exc = future.exception()
            if exc is not None:
                done.append(
                    (ticket, PlanFailure("?", f"planning worker failed: {exc!r}", "error", 0.0))
                )
            else:
                done.append((ticket, future.result()))
        return done

    def cancel(self, ticket: int) -> bool:
        """Drop a job: True if it had not started (then it never runs)."""
        future = self._jobs.get(ticket)
        if future is None:
            return False
        cancelled = future.cancel()
        if cancelled:
            del self._jobs[ticket]
        return cancelled

    @property
    def pending(self) -> int:
        """Jobs submitted and not yet returned by :meth:`poll`."""
        return len(self._jobs)

    def close(self) -> None:
        """Stop the worker process(es); pending jobs are cancelled."""
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._jobs.clear()
