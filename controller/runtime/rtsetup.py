"""Best-effort real-time set-up, each step reported as applied or not and why.

Per thread (call them in the cycle thread itself):

* :func:`set_fifo` - ``SCHED_FIFO`` with a priority (``os.sched_setscheduler``).
* :func:`set_affinity` - pin to a CPU set (``os.sched_setaffinity``).
* :func:`set_timer_slack` - ``prctl(PR_SET_TIMERSLACK, 1 ns)``; the default slack
  of 50 us delays every wake-up of a non-RT thread.

Per process (:class:`ProcessRt` applies them and undoes them):

* ``mlockall(MCL_CURRENT | MCL_FUTURE)`` through ctypes: no page faults later.
* garbage collection out of the cycle: ``gc.collect()``, ``gc.freeze()`` (the
  start-up objects are never scanned again) and ``gc.disable()`` while the
  scheduler runs. A slow housekeeping task then calls :func:`collect_garbage`
  (see :func:`controller.runtime.housekeeping.gc_task`); ``gc.disable`` is
  process-wide, so without such a task cyclic garbage is never freed.
* the interpreter's switch interval (``sys.setswitchinterval``) shortened below
  the spin tail, so that the cycle thread takes the interpreter lock back from a
  slow thread before its deadline.

Never spin for a whole period under SCHED_FIFO: the kernel's RT throttling
(``kernel.sched_rt_runtime_us``, 950 ms per second by default) then stalls the
thread. The clock spins only for its short tail.

``controller rt report [--json]`` runs the per-thread steps in a throw-away
thread and ``mlockall`` followed by ``munlockall``, and prints what can be
applied on this machine with the reason for each step that cannot.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import os
import platform
import resource
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

from controller.runtime import _libc
from drivers.units import NS_PER_S

US_PER_S = 1_000_000
DEFAULT_FIFO_PRIORITY = 80
FIFO_PRIORITY_MIN = 1
FIFO_PRIORITY_MAX = 99
DEFAULT_TIMER_SLACK_NS = 1
DEFAULT_SWITCH_INTERVAL_US = 50

GcPolicy = Literal["freeze_disable", "default"]
GC_POLICIES: tuple[str, ...] = ("freeze_disable", "default")

_RT_RUNTIME_PATH = "/proc/sys/kernel/sched_rt_runtime_us"
_RT_PERIOD_PATH = "/proc/sys/kernel/sched_rt_period_us"
_ISOLATED_PATH = "/sys/devices/system/cpu/isolated"
_PERMISSION_HINT = "needs root, CAP_SYS_NICE or RLIMIT_RTPRIO"


@dataclass(frozen=True)
class RtStep:
    """The outcome of one set-up step.

    Attributes:
        name: ``sched_fifo``, ``cpu_affinity``, ``timer_slack``, ``mlockall``,
            ``gc`` or ``switch_interval``.
        requested: whether the configuration asked for it.
        applied: whether it is in force.
        detail: what was applied, or why not (e.g. ``EPERM (Operation not permitted)``).
    """

    name: str
    requested: bool
    applied: bool
    detail: str

    def to_dict(self) -> dict[str, object]:
        """JSON-ready form."""
        return {
            "name": self.name,
            "requested": self.requested,
            "applied": self.applied,
            "detail": self.detail,
        }


@dataclass(frozen=True)
class RtReport:
    """Set-up steps and the system facts that explain them."""

    steps: tuple[RtStep, ...]
    system: dict[str, object] = field(default_factory=dict)
    probe: bool = False
    """True for :func:`probe` (what can be applied), False for what is in force."""

    def step(self, name: str) -> RtStep | None:
        """The step called ``name``, if present."""
        for s in self.steps:
            if s.name == name:
                return s
        return None

    def to_dict(self) -> dict[str, object]:
        """JSON-ready form: ``{"probe": bool, "steps": [...], "system": {...}}``."""
        return {
            "probe": self.probe,
            "steps": [s.to_dict() for s in self.steps],
            "system": dict(self.system),
        }

    def format_text(self) -> str:
        """Human-readable lines, one per step, then the system facts."""
        yes, no = ("possible", "NOT possible") if self.probe else ("applied", "NOT applied")
        lines = []
        for s in self.steps:
            if not s.requested:
                state = "skipped"
            elif s.applied:
                state = yes
            else:
                state = no
            lines.append(f"{s.name:<16} {state:<13} {s.detail}")
        lines.append("")
        width = max((len(key) for key in self.system), default=0) + 1
        lines.extend(f"{key:<{width}} {value}" for key, value in self.system.items())
        return "\n".join(lines)


def _os_error_detail(err: OSError) -> str:
    code = err.errno if err.errno is not None else 0
    return _libc.errno_text(code)


def set_fifo(priority: int | None, name: str = "sched_fifo") -> RtStep:
    """Put the calling thread under ``SCHED_FIFO`` at ``priority`` (1..99; None = skip).

    ``name`` is the step's name in the report (the slow thread reports its own).
    """
    if priority is None:
        return RtStep(name, False, False, "not requested (SCHED_OTHER)")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as err:
        return RtStep(name, True, False, f"{_os_error_detail(err)}: {_PERMISSION_HINT}")
    except (AttributeError, ValueError) as err:
        return RtStep(name, True, False, f"not supported here: {err}")
    return RtStep(name, True, True, f"SCHED_FIFO priority {priority}")


def set_affinity(cpus: Sequence[int]) -> RtStep:
    """Pin the calling thread to ``cpus`` (empty = leave as is)."""
    if not cpus:
        return RtStep("cpu_affinity", False, False, "not requested (any CPU)")
    try:
        allowed = os.sched_getaffinity(0)
        missing = sorted(set(cpus) - allowed)
        if missing:
            detail = f"CPU {missing} not in the allowed set {sorted(allowed)}"
            return RtStep("cpu_affinity", True, False, detail)
        os.sched_setaffinity(0, set(cpus))
    except OSError as err:
        return RtStep("cpu_affinity", True, False, _os_error_detail(err))
    except AttributeError as err:
        return RtStep("cpu_affinity", True, False, f"not supported here: {err}")
    return RtStep("cpu_affinity", True, True, f"pinned to CPU {sorted(set(cpus))}")


def set_timer_slack(
    slack_ns: int | None = DEFAULT_TIMER_SLACK_NS, name: str = "timer_slack"
) -> RtStep:
    """Set the calling thread's timer slack to ``slack_ns`` (ns; None = skip).

    ``name`` is the step's name in the report.
    """
    if slack_ns is None:
        return RtStep(name, False, False, "not requested (kernel default, 50 us)")
    lib = _libc.libc()
    if lib is None:
        return RtStep(name, True, False, "no libc")
    ret = lib.prctl(_libc.PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0)
    if ret != 0:
        return RtStep(name, True, False, _libc.errno_text(ctypes.get_errno()))
    now = lib.prctl(_libc.PR_GET_TIMERSLACK, 0, 0, 0, 0)
    return RtStep(name, True, True, f"{now} ns")


def apply_thread_rt(
    fifo_priority: int | None,
    cpus: Sequence[int],
    timer_slack_ns: int | None = DEFAULT_TIMER_SLACK_NS,
) -> list[RtStep]:
    """Apply the per-thread steps to the calling thread, in order; never raises."""
    return [set_affinity(cpus), set_timer_slack(timer_slack_ns), set_fifo(fifo_priority)]


def lock_memory() -> RtStep:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)`` for the whole process."""
    lib = _libc.libc()
    if lib is None:
        return RtStep("mlockall", True, False, "no libc")
    if lib.mlockall(_libc.MCL_CURRENT | _libc.MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return RtStep(
            "mlockall", True, False, f"{_libc.errno_text(err)}: needs root or RLIMIT_MEMLOCK"
        )
    return RtStep("mlockall", True, True, "MCL_CURRENT|MCL_FUTURE")


def unlock_memory() -> None:
    """``munlockall()``; errors are ignored."""
    lib = _libc.libc()
    if lib is not None:
        lib.munlockall()


def collect_garbage(generation: int = 0) -> int:
    """A controlled ``gc.collect(generation)``; returns its duration in ns.

    Call it from a slow task while the scheduler keeps automatic collection off.
    It holds the interpreter lock while it runs, so keep to generation 0 or 1
    routinely (tens of microseconds after ``gc.freeze``); a full collection
    (2) costs in proportion to the objects created since start-up.
    """
    t0 = time.monotonic_ns()
    gc.collect(generation)
    return time.monotonic_ns() - t0


class ProcessRt:
    """Process-wide real-time settings, applied together and undone together."""

    def __init__(self) -> None:
        """Nothing is applied until :meth:`apply`."""
        self.steps: list[RtStep] = []
        self._locked = False
        self._gc_was_enabled: bool | None = None
        self._frozen = False
        self._old_switch_s: float | None = None

    def apply(self, mlockall: bool, gc_policy: GcPolicy, switch_interval_us: int) -> list[RtStep]:
        """Apply the process-wide steps; return their reports.

        Args:
            mlockall: lock all current and future pages.
            gc_policy: ``"freeze_disable"`` (collect, freeze, disable) or
                ``"default"`` (leave the collector alone).
            switch_interval_us: interpreter switch interval, us (0 = leave as is).
        """
        steps: list[RtStep] = []
        if mlockall:
            step = lock_memory()
            self._locked = step.applied
            steps.append(step)
        else:
            steps.append(RtStep("mlockall", False, False, "not requested"))
        if gc_policy == "freeze_disable":
            gc.collect()
            # Unfreeze at restore only if nobody had frozen objects before us.
            self._frozen = gc.get_freeze_count() == 0
            gc.freeze()
            self._gc_was_enabled = gc.isenabled()
            gc.disable()
            steps.append(
                RtStep(
                    "gc",
                    True,
                    True,
                    f"gc.freeze() ({gc.get_freeze_count()} objects), gc.disable(); "
                    "collections only where a task calls collect_garbage()",
                )
            )
        else:
            steps.append(RtStep("gc", False, False, "not requested (automatic collection on)"))
        if switch_interval_us > 0:
            self._old_switch_s = sys.getswitchinterval()
            sys.setswitchinterval(switch_interval_us / US_PER_S)
            steps.append(
                RtStep(
                    "switch_interval",
                    True,
                    True,
                    f"{switch_interval_us} us (was {self._old_switch_s * US_PER_S:.0f} us)",
                )
            )
        else:
            steps.append(RtStep("switch_interval", False, False, "not requested"))
        self.steps = steps
        return steps

    def restore(self) -> None:
        """Undo what :meth:`apply` did (idempotent)."""
        if self._old_switch_s is not None:
            sys.setswitchinterval(self._old_switch_s)
            self._old_switch_s = None
        if self._gc_was_enabled is not None:
            if self._gc_was_enabled:
                gc.enable()
            self._gc_was_enabled = None
        if self._frozen:
            gc.unfreeze()
            self._frozen = False
        if self._locked:
            unlock_memory()
            self._locked = False


def _read_text(path: str) -> str | None:
    try:
        with open(path, encoding="ascii") as fh:
            return fh.read().strip()
    except OSError:
        return None


def _preempt_model(version: str) -> str:
    if "PREEMPT_RT" in version:
        return "PREEMPT_RT"
    if "PREEMPT_DYNAMIC" in version:
        return "PREEMPT_DYNAMIC (stock, not real-time)"
    if "PREEMPT" in version:
        return "PREEMPT (stock, not real-time)"
    return "none reported (stock, not real-time)"


def system_facts() -> dict[str, object]:
    """What the kernel and the process allow, as JSON-ready values."""
    uname = platform.uname()
    rtprio = resource.getrlimit(resource.RLIMIT_RTPRIO)
    memlock = resource.getrlimit(resource.RLIMIT_MEMLOCK)

    def limit(value: int) -> str | int:
        return "unlimited" if value == resource.RLIM_INFINITY else value

    rt_runtime = _read_text(_RT_RUNTIME_PATH)
    return {
        "kernel": f"{uname.release} {uname.version}",
        "preempt_model": _preempt_model(uname.version),
        "cpu_count": os.cpu_count(),
        "allowed_cpus": sorted(os.sched_getaffinity(0)),
        "isolated_cpus": _read_text(_ISOLATED_PATH) or "none",
        "sched_rt_runtime_us": rt_runtime,
        "sched_rt_period_us": _read_text(_RT_PERIOD_PATH),
        "rt_throttling": "off" if rt_runtime == "-1" else "on",
        "rlimit_rtprio": [limit(rtprio[0]), limit(rtprio[1])],
        "rlimit_memlock": [limit(memlock[0]), limit(memlock[1])],
        "euid": os.geteuid(),
        "clock_monotonic_resolution_ns": time.clock_getres(time.CLOCK_MONOTONIC) * NS_PER_S,
        "clock_nanosleep": _libc.clock_nanosleep() is not None,
        "python": platform.python_version(),
        "switch_interval_us": sys.getswitchinterval() * US_PER_S,
        "gc_enabled": gc.isenabled(),
    }


def probe(
    fifo_priority: int | None = DEFAULT_FIFO_PRIORITY,
    cpus: Sequence[int] = (),
    mlockall: bool = True,
) -> RtReport:
    """Find out which steps can be applied here, leaving this process unchanged.

    The per-thread steps run in a throw-away thread; ``mlockall`` is undone at
    once. The gc and switch-interval steps are always possible and reported so.
    """
    results: list[RtStep] = []
    worker = threading.Thread(
        target=lambda: results.extend(apply_thread_rt(fifo_priority, cpus)),
        name="rt-probe",
    )
    worker.start()
    worker.join()
    if mlockall:
        step = lock_memory()
        if step.applied:
            unlock_memory()
        results.append(step)
    else:
        results.append(RtStep("mlockall", False, False, "not requested"))
    results.append(RtStep("gc", True, True, "gc.freeze() + gc.disable() at scheduler start"))
    results.append(
        RtStep(
            "switch_interval",
            True,
            True,
            f"sys.setswitchinterval, default {DEFAULT_SWITCH_INTERVAL_US} us",
        )
    )
    return RtReport(tuple(results), system_facts(), probe=True)


def _parse_cpus(text: str) -> tuple[int, ...]:
    if not text:
        return ()
    try:
        return tuple(int(part) for part in text.split(","))
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"--cpus = {text!r}: must be a comma-separated list of CPU numbers"
        ) from err


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``controller rt report``."""
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument(
        "--fifo-priority",
        type=int,
        default=DEFAULT_FIFO_PRIORITY,
        help=f"SCHED_FIFO priority to try ({FIFO_PRIORITY_MIN}..{FIFO_PRIORITY_MAX}, "
        "default %(default)s)",
    )
    parser.add_argument(
        "--cpus", type=_parse_cpus, default=(), help="CPU list to try pinning to, e.g. 1 or 0,1"
    )
    parser.add_argument("--no-mlockall", action="store_true", help="do not try mlockall")


def run(args: argparse.Namespace) -> int:
    """Print the report; exit code 0 (a step that cannot be applied is not an error)."""
    report = probe(args.fifo_priority, args.cpus, not args.no_mlockall)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print(report.format_text())
    return 0
