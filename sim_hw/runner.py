"""Real-time operation of the plant: frames as they arrive, physics every millisecond.

:func:`run_realtime` is the loop of ``python -m sim_hw``; tests also run it in a
thread (``stop`` event) against a python-can ``virtual`` bus.
"""

from __future__ import annotations

import threading
import time
from typing import Final

import can

from drivers.units import NS_PER_S
from sim_hw.control import ControlServer
from sim_hw.plant import SimPlant

TICK_NS: Final = 1_000_000
MAX_FRAME_AGE_NS: Final = 1_000_000_000
"""Receive timestamps older than this are not trusted (clock steps)."""


def frame_age_ns(msg: can.Message) -> int:
    """How long ago the kernel received ``msg`` (its wall-clock receive timestamp)."""
    if not msg.timestamp:
        return 0
    age = time.time_ns() - round(msg.timestamp * NS_PER_S)
    return age if 0 <= age < MAX_FRAME_AGE_NS else 0


def run_realtime(
    plant: SimPlant,
    bus: can.BusABC,
    *,
    control: ControlServer | None = None,
    stop: threading.Event | None = None,
    duration_s: float | None = None,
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
    while stop is None or not stop.is_set():
        now = time.monotonic_ns()
        if end is not None and now >= end:
            break
        timeout = max(0.0, (next_tick - now) / NS_PER_S)
        msg = bus.recv(timeout)
        now = time.monotonic_ns()
        t = max(now - t0, plant.t_ns)
        if msg is not None:
            t_rx = max(now - t0 - frame_age_ns(msg), plant.t_ns)
            plant.advance_to(t_rx)
            plant.handle_frame(msg, t_rx)
        if now >= next_tick:
            plant.advance_to(t)
            next_tick += TICK_NS
            if next_tick <= now:
                next_tick = now + TICK_NS
            if control is not None:
                control.poll()
