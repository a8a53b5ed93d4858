"""The cyclic scheduler: PLC-style tasks on a grid of absolute deadlines.

Tasks
    A :class:`TaskSpec` has a name, a period (a whole multiple of the base
    tick), a priority (higher = more urgent) and a body called once per cycle
    with a :class:`TaskContext`. Cycle ``k`` of a task is released at
    ``t_first + k * period`` (``next += period``); every task's grid starts at
    the same ``t_first``, so at a common instant tasks run in priority order.

Two ways to run the same task code
    * Real time, :meth:`Scheduler.start`: the most urgent task (the motion /
      field-bus scan) runs alone in a "fast" thread with the real-time set-up of
      :mod:`controller.runtime.rtsetup` (SCHED_FIFO, affinity, timer slack) and
      sleeps on :class:`~controller.runtime.clock.MonotonicClock` with the spin
      tail ``spin_us``. All other tasks run, in priority order, in one "slow"
      thread at normal priority without a spin.

      Both threads share the interpreter lock, so the slow thread keeps out of
      the fast task's way in three steps. (1) It never wakes up or starts a
      body inside the fast task's busy window (from ``spin_us + SLOW_GUARD_US``
      before a fast release to the end of that cycle): when its next due time
      falls there, it blocks on an eventfd that the fast task signals at the
      end of its cycle, so slow work starts right after a fast cycle. (2) While
      the fast task sleeps, the switch interval is short (``switch_interval_us``,
      below ``spin_us``): a slow body still running when the fast task wakes
      hands the lock over within the spin tail. (3) While the fast task is busy
      the interval is long (``busy_switch_interval_us``): a thread that wakes
      meanwhile waits for the cycle to end instead of forcing a hand-over.
      (4) The slow thread runs under SCHED_FIFO at a low priority
      (``slow_fifo_priority``), so that no normal process preempts it while it
      holds the lock. A slow body must not sit in one long C call that keeps
      the lock, and other threads of the process should block rather than poll:
      any thread that holds the lock when the OS preempts it delays the fast task.
    * Lockstep, :meth:`Scheduler.step`: each call advances a
      :class:`~controller.runtime.clock.VirtualClock` by one base tick and runs
      every due task in priority order, in the caller's thread. Runs are
      bit-for-bit repeatable.

Overrun policy (a PLC watchdog)
    A cycle released at slot ``r`` must end by the next slot ``r + period``.
    If it ends later it is an overrun: the slots whose start passed before it
    ended are lost (counted, never run), and the next release is the first slot
    at or after its end. There is no burst of catch-up cycles, and the context
    of the next cycle still carries the nominal ``dt_s``: logic does not jump.
    A cycle whose thread wakes more than half a period after its release
    (preempted before it began) runs as the slot nearest to its wake-up, with that
    slot's time (waiting for it if it has not begun); the slots before it are
    lost the same way.
    ``watchdog_sensitivity`` overruns in a row raise one
    ``overrun_watchdog`` fault per streak. A body that raises becomes a
    ``task_exception`` fault with the task name and traceback; the task is
    called again next cycle (the cell decides what to do).

Nothing raises into a running cycle. Faults are queued (thread-safe) for the
cell to poll with :meth:`Scheduler.drain_faults`.
"""

from __future__ import annotations

import contextlib
import enum
import os
import select
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from controller.runtime import rtsetup
from controller.runtime.clock import Clock, MonotonicClock, VirtualClock
from controller.runtime.errors import ConfigError, SchedulerStateError
from controller.runtime.specs import PRIORITY_MAX as PRIORITY_MAX
from controller.runtime.specs import PRIORITY_MIN as PRIORITY_MIN
from controller.runtime.specs import SchedulerConfig as SchedulerConfig
from controller.runtime.specs import TaskSpec as TaskSpec
from controller.runtime.specs import check_task
from controller.runtime.stats import TaskStats
from drivers.units import NS_PER_MS, NS_PER_S, NS_PER_US

US_PER_S = 1_000_000

SLOW_GUARD_US = 100
"""Extra margin before the fast thread's wake-up inside which no slow body starts, us."""
START_MARGIN_US = 5_000
"""Delay from ``start()`` to the first release, us (threads are ready by then)."""
GAP_TIMEOUT_PERIODS = 2
"""Fast periods the slow thread waits beyond a due time for the fast task's signal."""
HEALTH_GRACE_PERIODS = 1
"""Periods of the fast task allowed beyond the watchdog sensitivity before unhealthy."""
SCHEDULER_FAULT_TASK = "<scheduler>"
"""Task name of a fault raised by the runtime itself outside any task."""
SPIN_PERIOD_DIVISOR = 2
"""The spin tail must stay below ``period / 2`` of the fast task."""


class FaultKind(enum.StrEnum):
    """What went wrong in a cycle."""

    OVERRUN_WATCHDOG = "overrun_watchdog"
    TASK_EXCEPTION = "task_exception"
    SCHEDULER_ERROR = "scheduler_error"


@dataclass(frozen=True)
class SchedulerFault:
    """One fault, queued for the cell.

    Attributes:
        task: name of the task (``"<scheduler>"`` for an internal error).
        kind: see :class:`FaultKind`.
        detail: one-line description (the exception, or the overrun streak).
        traceback: formatted traceback for exceptions, ``""`` otherwise.
        cycle: the task's cycle count when it happened (0-based).
        slot: the task's grid slot index of that cycle.
        time_ns: clock time when the fault was raised, ns.
    """

    task: str
    kind: FaultKind
    detail: str
    traceback: str
    cycle: int
    slot: int
    time_ns: int

    def to_dict(self) -> dict[str, object]:
        """JSON-ready form (``kind`` as its string value)."""
        return {
            "task": self.task,
            "kind": self.kind.value,
            "detail": self.detail,
            "traceback": self.traceback,
            "cycle": self.cycle,
            "slot": self.slot,
            "time_ns": self.time_ns,
        }


@dataclass(slots=True)
class TaskContext:
    """What a task body is given each cycle.

    The scheduler reuses one context per task and updates it in place before
    each call (no allocation in the cycle): copy fields if you keep them.

    Attributes:
        task: the task's name.
        now_ns: nominal release time of this cycle on the grid, ns on the
            scheduler's clock. Logic must step on ``dt_s``, not on this.
        dt_s: the task's nominal period, seconds (constant, even after lost slots).
        cycle: cycles run before this one (0 for the first call).
        slot: grid slot index of this cycle since start (``cycle`` plus lost slots).
        missed_slots: slots lost just before this cycle (0 when on time).
    """

    task: str
    now_ns: int
    dt_s: float
    cycle: int = 0
    slot: int = 0
    missed_slots: int = 0


TaskBody = Callable[[TaskContext], None]


class _TaskRunner:
    """One task's grid, context, statistics and overrun bookkeeping.

    Shared by the real-time threads and by lockstep, so both run the same
    cycle code.
    """

    __slots__ = (
        "body",
        "ctx",
        "cycle",
        "last_end_ns",
        "name",
        "next_release_ns",
        "period_ns",
        "priority",
        "sched",
        "sensitivity",
        "slot",
        "spec",
        "stats",
    )

    def __init__(self, spec: TaskSpec, sched: Scheduler, range_us: int) -> None:
        self.spec = spec
        self.name = spec.name
        self.body = spec.body
        self.priority = spec.priority
        self.period_ns = spec.period_us * NS_PER_US
        self.sched = sched
        self.stats = TaskStats(range_us)
        self.ctx = TaskContext(spec.name, 0, spec.period_us / US_PER_S)
        self.sensitivity = sched.config.watchdog_sensitivity
        self.next_release_ns = 0
        self.slot = 0
        self.cycle = 0
        self.last_end_ns = 0

    def reset(self, first_release_ns: int) -> None:
        self.next_release_ns = first_release_ns
        self.slot = 0
        self.cycle = 0

    def run_cycle(self, clock: Clock, start: int) -> None:
        """Run the cycle released at ``next_release_ns`` and move to the next slot.

        ``start`` is the clock time the thread woke up for this cycle (ns): lateness
        is measured to it, execution time from it, so dispatch counts as execution.
        """
        release = self.next_release_ns
        cycle = self.cycle
        slot = self.slot
        period = self.period_ns
        ctx = self.ctx
        # Woken more than half a period after the release (preempted, or kept from
        # the interpreter lock, not an overrun of the last body): the slots whose
        # start has passed are lost, and the cycle runs as the slot nearest to its
        # wake-up, with that slot's time (waiting for it when it is about to begin),
        # so the SYNC it sends goes out in the slot it serves. Run as the oldest, it
        # would send the late slot's outputs in a later slot and leave the
        # catch-up to the cycle after.
        late = (start - release + period // 2 - 1) // period
        if late > 0:
            release += late * period
            slot += late
            ctx.missed_slots += late
            if release > start:
                clock.sleep_until(release)
        else:
            late = 0
        begin = clock.now_ns() if late else start
        ctx.now_ns = release
        ctx.cycle = cycle
        ctx.slot = slot
        try:
            self.body(ctx)
        except Exception as err:
            self.stats.exceptions += 1
            self.sched._fault(
                self.name,
                FaultKind.TASK_EXCEPTION,
                f"{type(err).__name__}: {err}",
                traceback.format_exc(),
                cycle,
                slot,
                clock.now_ns(),
            )
        end = clock.now_ns()
        # First slot at or after the end of this cycle; at least the next one.
        advance = (end - release + period - 1) // period
        if advance < 1:
            advance = 1
        lost = advance - 1
        # Lateness to the release it was woken for; the slots skipped at the start
        # count as lost with those the body overran.
        streak = self.stats.record(start - self.next_release_ns, end - begin, late + lost)
        if streak == self.sensitivity:
            self.stats.watchdog_faults += 1
            self.sched._fault(
                self.name,
                FaultKind.OVERRUN_WATCHDOG,
                f"{streak} overruns in a row (watchdog_sensitivity = {streak}), "
                f"{self.stats.lost_cycles} slots lost so far",
                "",
                cycle,
                slot,
                end,
            )
        ctx.missed_slots = lost
        self.last_end_ns = end
        self.slot = slot + advance
        self.cycle = cycle + 1
        # Published last: the slow thread reads it to know the fast cycle is done.
        self.next_release_ns = release + advance * period


class Scheduler:
    """Runs cyclic tasks in real time (:meth:`start`) or in lockstep (:meth:`step`).

    A scheduler is used in one mode for its whole life: start/stop once, or
    step on a :class:`VirtualClock` as often as wanted.
    """

    def __init__(self, config: SchedulerConfig, clock: Clock) -> None:
        """Create an empty scheduler.

        Args:
            config: checked settings.
            clock: a :class:`MonotonicClock` for :meth:`start`, a
                :class:`VirtualClock` for :meth:`step`.
        """
        self.config = config
        self._clock = clock
        self._runners: list[_TaskRunner] = []
        self._ordered: list[_TaskRunner] = []
        self._faults: deque[SchedulerFault] = deque(maxlen=config.max_faults)
        self._faults_total = 0
        self._faults_dropped = 0
        self._fault_lock = threading.Lock()
        self._mode: str | None = None
        self._running = False
        self._stop_requested = False
        self._threads: list[threading.Thread] = []
        self._process_rt = rtsetup.ProcessRt()
        self._rt_steps: list[rtsetup.RtStep] = []
        self._thread_rt_steps: list[rtsetup.RtStep] = []
        self._slow_rt_steps: list[rtsetup.RtStep] = []
        self._system_facts: dict[str, object] = {}
        self._origin_ns = 0
        self._tick = 0
        self._wake_fd = -1
        self._poller = select.poll()
        self._slow_waiting = False
        self._slow_due_ns = 0
        self._guard_ns = (config.spin_us + SLOW_GUARD_US) * NS_PER_US
        self._fast: _TaskRunner | None = None
        self._ready = threading.Barrier(1)
        self._go = threading.Event()

    # ----------------------------------------------------------------- set-up

    def add_task(self, spec: TaskSpec) -> None:
        """Add a task before the first :meth:`start` or :meth:`step`.

        Raises:
            ConfigError: a field of ``spec`` breaks a rule; the message names
                ``tasks[i].field`` (``i`` = number of tasks added before).
            SchedulerStateError: the scheduler already runs or stepped.
        """
        if self._mode is not None:
            raise SchedulerStateError("add_task() after start() or step(): add all tasks first")
        taken = [r.name for r in self._runners]
        check_task(spec, len(self._runners), self.config.base_tick_us, taken)
        runner = _TaskRunner(spec, self, self.config.histogram_range_us)
        self._runners.append(runner)
        # Stable sort: equal priorities keep the order they were added in.
        self._ordered = sorted(self._runners, key=lambda r: -r.priority)

    def replace_body(self, name: str, body: TaskBody) -> TaskBody:
        """Run ``body`` as task ``name`` from its next release on; returns the body it
        replaces (a wrapper may call it). For test rigs and fault injection.

        Raises:
            KeyError: no such task.
        """
        for r in self._runners:
            if r.name == name:
                old = r.body
                r.body = body
                return old
        raise KeyError(name)

    @property
    def tasks(self) -> tuple[TaskSpec, ...]:
        """The tasks in the order they were added."""
        return tuple(r.spec for r in self._runners)

    def _check_ready(self) -> None:
        if not self._runners:
            raise SchedulerStateError("no tasks: add_task() first")
        fast = self._ordered[0]
        spin = self.config.spin_us
        limit = fast.spec.period_us // SPIN_PERIOD_DIVISOR
        if spin >= limit:
            raise ConfigError(
                "spin_us",
                spin,
                f"must be below half the fast task's period ({limit} us, task '{fast.name}'): "
                "never spin a whole period",
            )

    # ----------------------------------------------------------------- faults

    def _fault(
        self,
        task: str,
        kind: FaultKind,
        detail: str,
        tb: str,
        cycle: int,
        slot: int,
        time_ns: int,
    ) -> None:
        fault = SchedulerFault(task, kind, detail, tb, cycle, slot, time_ns)
        with self._fault_lock:
            if len(self._faults) == self._faults.maxlen:
                self._faults_dropped += 1
            self._faults.append(fault)
            self._faults_total += 1

    def drain_faults(self) -> list[SchedulerFault]:
        """Remove and return the queued faults, oldest first (thread-safe)."""
        if not self._faults:
            # Nothing queued (the usual case): no lock needed. A fault queued right now
            # by another thread is returned by the next call, as if it came just after.
            return []
        with self._fault_lock:
            out = list(self._faults)
            self._faults.clear()
        return out

    @property
    def faults_total(self) -> int:
        """Faults raised since creation, including drained and dropped ones."""
        return self._faults_total

    @property
    def faults_dropped(self) -> int:
        """Faults dropped because ``max_faults`` were queued and not drained."""
        return self._faults_dropped

    # --------------------------------------------------------------- lockstep

    def step(self) -> int:
        """Lockstep: advance the virtual clock one base tick, run due tasks.

        The first call puts every task's first release one tick after the
        clock's current time. Due tasks run in priority order in the caller's
        thread. If a body moved the clock past later ticks, those ticks still
        come one per call; tasks then start late and the overrun policy applies.

        Returns:
            The number of task cycles run at this tick.

        Raises:
            SchedulerStateError: the clock is not a :class:`VirtualClock`, or the
                scheduler was started in real time.
            ConfigError: see :meth:`start` (spin check).
        """
        clock = self._clock
        if not isinstance(clock, VirtualClock):
            raise SchedulerStateError("step() needs a VirtualClock; use start() on a real clock")
        if self._mode is None:
            self._check_ready()
            self._mode = "lockstep"
            self._origin_ns = clock.now_ns()
            first = self._origin_ns + self.config.base_tick_us * NS_PER_US
            for r in self._runners:
                r.reset(first)
                r.last_end_ns = self._origin_ns
            self._fast = self._ordered[0]
        elif self._mode != "lockstep":
            raise SchedulerStateError("step() on a scheduler started in real time")
        self._tick += 1
        tick_ns = self._origin_ns + self._tick * self.config.base_tick_us * NS_PER_US
        clock.sleep_until(tick_ns)
        ran = 0
        for r in self._ordered:
            if r.next_release_ns <= tick_ns:
                r.run_cycle(clock, clock.now_ns())
                ran += 1
        return ran

    def run_ticks(self, ticks: int) -> None:
        """Lockstep: call :meth:`step` ``ticks`` times."""
        for _ in range(ticks):
            self.step()

    # -------------------------------------------------------------- real time

    def start(self) -> None:
        """Start the fast thread (most urgent task) and the slow thread (the others).

        Applies the process-wide set-up (mlockall, gc policy, switch interval);
        the fast thread applies affinity, timer slack and SCHED_FIFO to itself.
        Each step is best effort; :meth:`rt_report` tells what is in force.
        Returns once both threads are ready; the first release is
        ``START_MARGIN_US`` later.

        Raises:
            SchedulerStateError: already started or stepped, or the clock is virtual.
            ConfigError: ``spin_us`` not below half the fast task's period.
        """
        if self._mode is not None:
            raise SchedulerStateError("start() called twice, or after step()")
        if isinstance(self._clock, VirtualClock):
            raise SchedulerStateError("start() needs a real clock; use step() on a VirtualClock")
        self._check_ready()
        self._mode = "realtime"
        cfg = self.config
        fast = self._ordered[0]
        slow = self._ordered[1:]
        self._fast = fast
        self._rt_steps = self._process_rt.apply(cfg.mlockall, cfg.gc_policy, cfg.switch_interval_us)
        self._wake_fd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        self._stop_requested = False
        self._go = threading.Event()
        self._threads = [
            threading.Thread(target=self._fast_main, args=(fast,), name=f"rt-{fast.name}")
        ]
        if slow:
            self._threads.append(
                threading.Thread(target=self._slow_main, args=(fast, slow), name="rt-slow")
            )
        self._ready = threading.Barrier(len(self._threads) + 1)  # the threads and this one
        for t in self._threads:
            t.daemon = True
            t.start()
        self._ready.wait()
        self._system_facts = rtsetup.system_facts()
        now = self._clock.now_ns()
        first = now + START_MARGIN_US * NS_PER_US
        self._origin_ns = now
        for r in self._runners:
            r.reset(first)
            r.last_end_ns = now
        self._running = True
        self._go.set()

    def _fast_main(self, runner: _TaskRunner) -> None:
        cfg = self.config
        short_s = cfg.switch_interval_us / US_PER_S
        busy_s = cfg.busy_switch_interval_us / US_PER_S
        flip = cfg.switch_interval_us > 0
        setswitch = sys.setswitchinterval

        def on_wake() -> None:
            setswitch(busy_s)

        base = self._clock
        clock: Clock = base
        if isinstance(base, MonotonicClock):
            clock = base.with_spin(cfg.spin_us, on_wake if flip else None)
        self._thread_rt_steps = rtsetup.apply_thread_rt(
            cfg.fifo_priority, cfg.cpu_affinity, cfg.timer_slack_ns
        )
        self._ready.wait()
        self._go.wait()
        wake_fd = self._wake_fd
        guard_ns = self._guard_ns
        # The same time line; calling it directly saves a method call on the hot path.
        now_ns = time.monotonic_ns if isinstance(base, MonotonicClock) else clock.now_ns
        try:
            while not self._stop_requested:
                clock.sleep_until(runner.next_release_ns)
                woke = now_ns()
                if self._stop_requested:
                    break
                runner.run_cycle(clock, woke)
                if flip:
                    setswitch(short_s)
                if self._slow_waiting and self._slow_due_ns < runner.next_release_ns - guard_ns:
                    os.eventfd_write(wake_fd, 1)
        except Exception as err:  # a bug in the runtime itself, not in a task body
            tb = traceback.format_exc()
            self._fault(
                runner.name,
                FaultKind.SCHEDULER_ERROR,
                repr(err),
                tb,
                runner.cycle,
                runner.slot,
                clock.now_ns(),
            )

    def _in_gap(self, fast: _TaskRunner, now_ns: int, due_ns: int) -> bool:
        """Whether ``now`` and ``due`` both lie in the gap before the fast task's next wake."""
        limit = fast.next_release_ns - self._guard_ns
        return now_ns < limit and due_ns < limit

    def _wait_for_gap(self, fast: _TaskRunner, clock: Clock, due_ns: int) -> None:
        """Block, without the interpreter lock, until the fast task opens the gap holding
        ``due_ns`` (or a fallback timeout passes, or stop is requested)."""
        self._drain_wake_fd()
        self._slow_due_ns = due_ns
        self._slow_waiting = True
        try:
            now = clock.now_ns()
            if not self._in_gap(fast, now, due_ns) and not self._stop_requested:
                # The fast task's signal, or stop(), ends the wait; the timeout only
                # covers a fast thread that died.
                wait_ns = max(due_ns - now, 0) + GAP_TIMEOUT_PERIODS * fast.period_ns
                timeout_ms = max(1, wait_ns // NS_PER_MS)
                self._poller.poll(timeout_ms)
        finally:
            self._slow_waiting = False
        self._drain_wake_fd()

    def _drain_wake_fd(self) -> None:
        with contextlib.suppress(BlockingIOError):
            os.eventfd_read(self._wake_fd)

    def _slow_main(self, fast: _TaskRunner, runners: list[_TaskRunner]) -> None:
        base = self._clock
        clock = base.with_spin(0) if isinstance(base, MonotonicClock) else base
        cfg = self.config
        # Never above the fast thread: without SCHED_FIFO there, none here either.
        slow_priority = None if cfg.fifo_priority is None else cfg.slow_fifo_priority
        self._slow_rt_steps = [
            rtsetup.set_timer_slack(cfg.timer_slack_ns, "slow_timer_slack"),
            rtsetup.set_fifo(slow_priority, "slow_sched_fifo"),
        ]
        self._poller = select.poll()
        self._poller.register(self._wake_fd, select.POLLIN)
        self._ready.wait()
        self._go.wait()
        current: _TaskRunner | None = None
        try:
            while not self._stop_requested:
                due = min(r.next_release_ns for r in runners)
                now = clock.now_ns()
                if not self._in_gap(fast, now, due):
                    # Never wake or start a body inside the fast task's busy window:
                    # let the fast task signal the end of its cycle instead.
                    self._wait_for_gap(fast, clock, max(due, now))
                    continue
                if due > now:
                    clock.sleep_until(due)  # within the current gap
                    continue
                for r in runners:
                    if self._stop_requested:
                        break
                    now = clock.now_ns()
                    if r.next_release_ns <= now:
                        if not self._in_gap(fast, now, now):
                            self._wait_for_gap(fast, clock, now)
                        current = r
                        r.run_cycle(clock, clock.now_ns())
        except Exception as err:  # a bug in the runtime itself, not in a task body
            tb = traceback.format_exc()
            name = current.name if current is not None else SCHEDULER_FAULT_TASK
            self._fault(name, FaultKind.SCHEDULER_ERROR, repr(err), tb, 0, 0, clock.now_ns())

    def stop(self, timeout_s: float = 2.0) -> bool:
        """Stop the threads and undo the process-wide set-up.

        Each thread finishes its current cycle. Returns ``True`` if all threads
        ended within ``timeout_s`` (s); otherwise they stay daemon threads and the
        process-wide set-up is left in force. Calling it when not running does
        nothing and returns ``True``.
        """
        if self._mode != "realtime" or not self._running:
            return True
        self._stop_requested = True
        if self._wake_fd >= 0:
            os.eventfd_write(self._wake_fd, 1)
        deadline = self._clock.now_ns() + int(timeout_s * NS_PER_S)
        for t in self._threads:
            left_s = max(0.0, (deadline - self._clock.now_ns()) / NS_PER_S)
            t.join(left_s)
        if any(t.is_alive() for t in self._threads):
            return False
        self._running = False
        self._process_rt.restore()
        os.close(self._wake_fd)
        self._wake_fd = -1
        return True

    # ------------------------------------------------------------- monitoring

    @property
    def running(self) -> bool:
        """True between :meth:`start` and a successful :meth:`stop`."""
        return self._running

    @property
    def last_cycle_ns(self) -> int:
        """Clock time the fast task's last cycle ended, ns (its start time before the first)."""
        fast = self._fast
        return fast.last_end_ns if fast is not None else 0

    def healthy(self) -> bool:
        """Whether a service watchdog (e.g. systemd's) may be pinged.

        True when the scheduler is running (or has stepped), its threads are
        alive, the fast task ended a cycle within ``watchdog_sensitivity + 1``
        of its periods, and no task is in an overrun streak at the watchdog's
        sensitivity.
        """
        fast = self._fast
        if fast is None or self._mode is None:
            return False
        if self._mode == "realtime" and (
            not self._running or not all(t.is_alive() for t in self._threads)
        ):
            return False
        sensitivity = self.config.watchdog_sensitivity
        stale_ns = (sensitivity + HEALTH_GRACE_PERIODS) * fast.period_ns
        if self._clock.now_ns() - fast.last_end_ns > stale_ns:
            return False
        return all(r.stats.overrun_streak < sensitivity for r in self._runners)

    def task_stats(self, name: str) -> TaskStats:
        """The live statistics object of task ``name``.

        Raises:
            KeyError: no such task.
        """
        for r in self._runners:
            if r.name == name:
                return r.stats
        raise KeyError(name)

    def rt_report(self) -> rtsetup.RtReport | None:
        """The real-time steps in force since :meth:`start` (None in lockstep or before).

        Its system facts were read at start, with the set-up in force.
        """
        if self._mode != "realtime":
            return None
        return rtsetup.RtReport(
            tuple(self._thread_rt_steps + self._slow_rt_steps + self._rt_steps),
            self._system_facts,
        )

    def stats(self) -> dict[str, object]:
        """JSON-ready state of the scheduler and every task.

        Keys: ``mode`` (``"realtime"``, ``"lockstep"`` or None), ``base_tick_us``,
        ``ticks`` (lockstep steps), ``healthy``, ``faults_total``, ``faults_dropped``, ``rt`` (the
        :meth:`rt_report` dict or None) and ``tasks``: name -> the
        :meth:`~controller.runtime.stats.TaskStats.snapshot` plus ``period_us``,
        ``priority`` and ``thread`` (``"fast"``, ``"slow"`` or ``"lockstep"``).
        Times in microseconds.
        """
        tasks: dict[str, object] = {}
        for r in self._runners:
            snap = r.stats.snapshot()
            snap["period_us"] = r.spec.period_us
            snap["priority"] = r.priority
            if self._mode == "lockstep":
                snap["thread"] = "lockstep"
            else:
                snap["thread"] = "fast" if r is self._ordered[0] else "slow"
            tasks[r.name] = snap
        report = self.rt_report()
        return {
            "mode": self._mode,
            "base_tick_us": self.config.base_tick_us,
            "ticks": self._tick,
            "healthy": self.healthy(),
            "faults_total": self._faults_total,
            "faults_dropped": self._faults_dropped,
            "rt": report.to_dict() if report is not None else None,
            "tasks": tasks,
        }
