"""Clocks for the cyclic runtime: the real monotonic clock and a virtual one.

All times are integer nanoseconds on the clock's own time line (for
:class:`MonotonicClock` that is ``CLOCK_MONOTONIC``, not wall time). Task logic
never reads a clock: it steps on the nominal period it is given. Only the
scheduler reads and sleeps on a clock, so the same task code runs in real time
(:class:`MonotonicClock`) and in lockstep simulation (:class:`VirtualClock`).
"""

from __future__ import annotations

import ctypes
import errno
import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable

from controller.runtime import _libc
from controller.runtime.errors import ConfigError
from drivers.units import NS_PER_S, NS_PER_US

DEFAULT_SPIN_US = 150
"""Default spin tail: sleep to ``deadline - 150 us``, then busy-wait (DOMAIN.md)."""

_EINTR = errno.EINTR


@runtime_checkable
class Clock(Protocol):
    """What the scheduler needs from a clock."""

    def now_ns(self) -> int:
        """Current time in nanoseconds on this clock's time line."""
        ...

    def sleep_until(self, deadline_ns: int) -> None:
        """Return at or after ``deadline_ns`` (ns); return at once if it has passed."""
        ...


class MonotonicClock:
    """``CLOCK_MONOTONIC``, slept on with an absolute deadline and a short spin tail.

    ``sleep_until(d)`` sleeps with ``clock_nanosleep(CLOCK_MONOTONIC,
    TIMER_ABSTIME)`` (through ctypes, the interpreter lock is released) until
    ``d - spin_us``, then busy-waits until ``d``. The spin is bounded by
    ``spin_us``: the clock never spins a whole period, which under SCHED_FIFO
    would run into the kernel's RT throttling. ``spin_us = 0`` turns the spin
    off. Without ``clock_nanosleep`` in libc it falls back to ``time.sleep`` of
    the remaining time (``sleep_method`` says which one is in use).

    ``on_wake``, if given, is called between the sleep and the spin (also when
    no sleep was needed): the scheduler uses it to lengthen the interpreter's
    switch interval for the busy part of a cycle.

    One instance holds a preallocated ``timespec``: use one instance per thread
    (:meth:`with_spin` makes a copy).
    """

    def __init__(
        self, spin_us: int = DEFAULT_SPIN_US, on_wake: Callable[[], None] | None = None
    ) -> None:
        """Create the clock.

        Args:
            spin_us: busy-wait tail before each deadline, microseconds (>= 0).
            on_wake: called after the sleep, before the spin (None = nothing).

        Raises:
            ConfigError: ``spin_us`` is negative or not an integer.
        """
        if isinstance(spin_us, bool) or not isinstance(spin_us, int) or spin_us < 0:
            raise ConfigError("spin_us", spin_us, "must be an integer >= 0")
        self.spin_us = spin_us
        self._spin_ns = spin_us * NS_PER_US
        self._on_wake = on_wake
        self._ts = _libc.Timespec()
        self._ts_ptr = ctypes.pointer(self._ts)
        self._nanosleep = _libc.clock_nanosleep()
        self.sleep_method = (
            "clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)"
            if self._nanosleep is not None
            else "time.sleep (no clock_nanosleep in libc)"
        )

    def with_spin(self, spin_us: int, on_wake: Callable[[], None] | None = None) -> MonotonicClock:
        """A new clock on the same time line with another spin tail (us) and wake hook."""
        return MonotonicClock(spin_us, on_wake)

    def now_ns(self) -> int:
        """``CLOCK_MONOTONIC`` in nanoseconds."""
        return time.monotonic_ns()

    def sleep_until(self, deadline_ns: int) -> None:
        """Sleep to ``deadline_ns - spin``, then spin to ``deadline_ns`` (ns)."""
        now = time.monotonic_ns
        wake_ns = deadline_ns - self._spin_ns
        if now() < wake_ns:
            fn = self._nanosleep
            if fn is None:
                time.sleep((wake_ns - now()) / NS_PER_S)
            else:
                ts = self._ts
                ts.tv_sec = wake_ns // NS_PER_S
                ts.tv_nsec = wake_ns % NS_PER_S
                while fn(_libc.CLOCK_MONOTONIC, _libc.TIMER_ABSTIME, self._ts_ptr, None) == _EINTR:
                    pass
        if self._on_wake is not None:
            self._on_wake()
        while now() < deadline_ns:
            pass


class VirtualClock:
    """A clock whose time moves only when it is told to.

    ``sleep_until(d)`` sets the time to ``d`` at once (never backwards), so a
    lockstep run goes as fast as the CPU allows and is bit-for-bit repeatable.
    Tests call :meth:`advance` inside a task body to model a slow body. The
    clock is not meant to be shared by several threads.
    """

    def __init__(self, start_ns: int = 0) -> None:
        """Start the time line at ``start_ns`` (ns)."""
        self._now_ns = start_ns

    def now_ns(self) -> int:
        """The virtual time, nanoseconds."""
        return self._now_ns

    def sleep_until(self, deadline_ns: int) -> None:
        """Jump to ``deadline_ns`` (ns) if it lies ahead; otherwise do nothing."""
        if deadline_ns > self._now_ns:
            self._now_ns = deadline_ns

    def advance(self, delta_ns: int) -> None:
        """Move the time forward by ``delta_ns`` (ns, >= 0).

        Raises:
            ValueError: ``delta_ns`` is negative (time never runs backwards).
        """
        if delta_ns < 0:
            raise ValueError(f"delta_ns = {delta_ns}: a clock never runs backwards")
        self._now_ns += delta_ns
