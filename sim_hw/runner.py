"""Real-time operation of the plant: frames as they arrive, physics every millisecond.

:func:`run_realtime` is the loop of ``python -m sim_hw``; tests also run it in a
thread (``stop`` event) against a python-can ``virtual`` bus.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Final

import can

from drivers.units import NS_PER_S
from sim_hw.control import ControlServer
from sim_hw.plant import SimPlant

TICK_NS: Final = 1_000_000
STALL_NS: Final = 5_000_000
"""A loop turn longer than this is a stall of the field devices (recorded)."""
MAX_BACKLOG: Final = 2000
"""Frames processed in one go before the plant ticks (a flood cannot starve it)."""
MAX_FRAME_AGE_NS: Final = 1_000_000_000
"""Receive timestamps older than this are not trusted (clock steps)."""


def frame_age_ns(msg: can.Message) -> int:
    """How long ago the kernel received ``msg`` (its wall-clock receive timestamp)."""
    if not msg.timestamp:
        return 0
    age = time.time_ns() - round(msg.timestamp * NS_PER_S)
    return age if 0 <= age < MAX_FRAME_AGE_NS else 0


class Stalls:
    """Loop turns of the real-time loop longer than :data:`STALL_NS`: the time the field
    devices sent nothing (a loaded machine, or another thread of sim_hw holding the
    interpreter lock)."""

    PARTS: Final = ("wait", "frames", "tick")
    """Where a long turn spent its time: ``wait``, waking from the bus's receive later
    than its timeout (the process was not scheduled, or another thread held the
    interpreter lock); ``frames``, handling the frames that had arrived; ``tick``, the
    physics and the control server."""

    def __init__(self) -> None:
        self.count = 0
        self.max_ms = 0.0
        self.by_part: dict[str, int] = dict.fromkeys(self.PARTS, 0)
        """Long turns by the part that took most of them."""
        self.worst: list[tuple[float, float, str, str]] = []
        """The 5 longest: (ms, s since start, UTC time, part)."""
        self.last_long: list[tuple[float, float, str, str]] = []
        """The last 20 stalls of 10 ms or more, oldest first."""

    def note(self, gap_ns: int, t_ns: int, part: str = "wait") -> None:
        self.count += 1
        self.by_part[part] = self.by_part.get(part, 0) + 1
        ms = gap_ns / 1e6
        self.max_ms = max(self.max_ms, ms)
        now = time.time()
        wall = time.strftime("%H:%M:%S", time.gmtime(now)) + f"{now % 1:.3f}"[1:]
        entry = (round(ms, 1), round(t_ns / NS_PER_S, 3), wall, part)
        self.worst.append(entry)
        self.worst.sort(reverse=True)
        del self.worst[5:]
        if ms >= 10.0:  # long enough for the cell to see the bus silent
            self.last_long.append(entry)
            del self.last_long[:-20]

    def summary(self) -> dict[str, object]:
        return {
            "over_ms": STALL_NS / 1e6,
            "count": self.count,
            "max_ms": round(self.max_ms, 1),
            "by_part": dict(self.by_part),
            "worst_ms_at_s_utc": self.worst,
            "last_over_10_ms": self.last_long,
        }


def run_realtime(
    plant: SimPlant,
    bus: can.BusABC,
    *,
    control: ControlServer | None = None,
    stop: threading.Event | None = None,
    duration_s: float | None = None,
    stalls: Stalls | None = None,
    on_tick: Callable[[], None] | None = None,
) -> None:
    """Serve the bus in real time until ``stop`` is set or ``duration_s`` has passed.

    The plant's time line is ``time.monotonic_ns()`` minus the start time. A frame is
    processed at the time the kernel received it (its receive timestamp), so a stall
    of this process delays the answers but not the physics.
    """
    t0 = time.monotonic_ns()
    end = t0 + int(duration_s * NS_PER_S) if duration_s is not None else None
    next_tick = t0
    plant.advance_to(0)
    last = t0
    parts = [0, 0, 0]  # this turn's ns in: waiting past the timeout, frames, tick
    while stop is None or not stop.is_set():
        now = time.monotonic_ns()
        if stalls is not None:
            # a turn waits at most one tick in recv; beyond that the loop did not run
            if now - last > TICK_NS + STALL_NS:
                stalls.note(now - last - TICK_NS, now - t0, Stalls.PARTS[parts.index(max(parts))])
            last = now
        if end is not None and now >= end:
            break
        timeout_ns = max(0, next_tick - now)
        msg = bus.recv(timeout_ns / NS_PER_S)
        t_woke = time.monotonic_ns()
        parts[0] = t_woke - now - (timeout_ns if msg is None else 0)
        backlog = 0
        while msg is not None:
            # Every frame that waited (this process was held up) is processed at its
            # own receive time, in order, before the plant ticks on to now: a tick
            # first would put the rest of the backlog at one instant (SYNCs bunched,
            # the drives' references stepping).
            now = time.monotonic_ns()
            t_rx = max(now - t0 - frame_age_ns(msg), plant.t_ns)
            plant.advance_to(t_rx)
            plant.handle_frame(msg, t_rx)
            backlog += 1
            msg = bus.recv(0.0) if backlog < MAX_BACKLOG else None
        now = time.monotonic_ns()
        parts[1] = now - t_woke
        t = max(now - t0, plant.t_ns)
        if now >= next_tick:
            plant.advance_to(t)
            next_tick += TICK_NS
            if next_tick <= now:
                next_tick = now + TICK_NS
            if on_tick is not None:
                on_tick()
            if control is not None:
                control.poll()
        parts[2] = time.monotonic_ns() - now
