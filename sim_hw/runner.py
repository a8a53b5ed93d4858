"""Real-time operation of the plant: frames as they arrive, physics every millisecond.

:func:`run_realtime` is the loop of ``python -m sim_hw``; tests also run it in a
thread (``stop`` event) against a python-can ``virtual`` bus.
"""

from __future__ import annotations

import select
import threading
import time
from collections.abc import Callable, Sequence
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
POLL_NS: Final = 200_000
"""With several buses of which one has no file descriptor: how long the loop waits
between two looks at the buses."""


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


def _fileno(bus: can.BusABC) -> int:
    """The bus's file descriptor, or -1 if it has none."""
    try:
        fd = bus.fileno()
    except (NotImplementedError, AttributeError, OSError, ValueError):
        return -1
    return fd if isinstance(fd, int) and fd >= 0 else -1


def run_realtime(
    plant: SimPlant,
    bus: can.BusABC | Sequence[can.BusABC],
    *,
    control: ControlServer | None = None,
    stop: threading.Event | None = None,
    duration_s: float | None = None,
    stalls: Stalls | None = None,
    on_tick: Callable[[], None] | None = None,
) -> None:
    """Serve the bus (or every bus of a list, in the order of the cell's ``all_buses``)
    in real time until ``stop`` is set or ``duration_s`` has passed.

    The plant's time line is ``time.monotonic_ns()`` minus the start time. A frame is
    processed at the time the kernel received it (its receive timestamp), so a stall
    of this process delays the answers but not the physics.
    """
    one: can.BusABC
    if isinstance(bus, (list, tuple)):
        buses = list(bus)
        if len(buses) > 1:
            _run_buses(plant, buses, control, stop, duration_s, stalls, on_tick)
            return
        one = buses[0]
    else:
        one = bus  # type: ignore[assignment]  # a bus, or anything with its recv()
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
        msg = one.recv(timeout_ns / NS_PER_S)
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
            msg = one.recv(0.0) if backlog < MAX_BACKLOG else None
        now = time.monotonic_ns()
        parts[1] = now - t_woke
        next_tick = _tick(plant, now, t0, next_tick, on_tick, control)
        parts[2] = time.monotonic_ns() - now


def _run_buses(
    plant: SimPlant,
    buses: list[can.BusABC],
    control: ControlServer | None,
    stop: threading.Event | None,
    duration_s: float | None,
    stalls: Stalls | None,
    on_tick: Callable[[], None] | None,
) -> None:
    """:func:`run_realtime` over several buses."""
    fds = [_fileno(b) for b in buses]
    selectable = all(fd >= 0 for fd in fds)
    t0 = time.monotonic_ns()
    end = t0 + int(duration_s * NS_PER_S) if duration_s is not None else None
    next_tick = t0
    plant.advance_to(0)
    last = t0
    ready: list[tuple[int, int, can.Message]] = []
    while stop is None or not stop.is_set():
        now = time.monotonic_ns()
        if stalls is not None:
            if now - last > TICK_NS + STALL_NS:
                stalls.note(now - last - TICK_NS, now - t0)
            last = now
        if end is not None and now >= end:
            break
        wait_ns = max(0, next_tick - now)
        if selectable:
            readable, _, _ = select.select(fds, [], [], wait_ns / NS_PER_S)
            looks = [k for k, fd in enumerate(fds) if fd in readable]
        else:
            looks = list(range(len(buses)))
        # Every frame every bus holds, oldest first across the buses (each at its own
        # receive time, as one bus's backlog is: see run_realtime).
        for k in looks:
            b = buses[k]
            msg = b.recv(0.0)
            while msg is not None and len(ready) < MAX_BACKLOG:
                now = time.monotonic_ns()
                ready.append((now - t0 - frame_age_ns(msg), k, msg))
                msg = b.recv(0.0) if len(ready) < MAX_BACKLOG else None
        if ready:
            ready.sort(key=_received_at)
            for t_rx, k, msg in ready:
                t = max(t_rx, plant.t_ns)
                plant.advance_to(t)
                plant.handle_frame(msg, t, k)
            ready.clear()
        elif not selectable:
            time.sleep(min(wait_ns, POLL_NS) / NS_PER_S)
        now = time.monotonic_ns()
        next_tick = _tick(plant, now, t0, next_tick, on_tick, control)


def _tick(
    plant: SimPlant,
    now: int,
    t0: int,
    next_tick: int,
    on_tick: Callable[[], None] | None,
    control: ControlServer | None,
) -> int:
    """When the tick is due: the plant on to ``now`` and the tick's work. Returns the
    next tick's time (never in the past: ticks a stall skipped are not made up)."""
    if now < next_tick:
        return next_tick
    plant.advance_to(max(now - t0, plant.t_ns))
    next_tick += TICK_NS
    if next_tick <= now:
        next_tick = now + TICK_NS
    if on_tick is not None:
        on_tick()
    if control is not None:
        control.poll()
    return next_tick


def _received_at(item: tuple[int, int, can.Message]) -> tuple[int, int]:
    return item[0], item[1]
