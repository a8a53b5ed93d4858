"""sim_hw's real-time loop: frames that waited while the process was held up keep
their own receive times (the field devices' physics does not bunch them)."""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import can

from sim_hw.runner import Stalls, run_realtime

PERIOD_S = 0.002


class HeldUpBus:
    """Nothing for ``quiet_s``; then the reader is held up for 12 ms, and gets in one go
    the SYNCs that arrived every 2 ms meanwhile."""

    def __init__(self, quiet_s: float) -> None:
        self.until = time.monotonic() + quiet_s
        self.backlog: deque[can.Message] | None = None

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if time.monotonic() < self.until:
            time.sleep(min(timeout or 0.0, 0.001))
            return None
        if self.backlog is None:
            time.sleep(0.012)  # the process is held up; the frames queue meanwhile
            now = time.time()
            self.backlog = deque(
                can.Message(arbitration_id=0x80, data=b"", timestamp=now - 0.010 + i * PERIOD_S)
                for i in range(5)
            )
        if self.backlog:
            return self.backlog.popleft()
        time.sleep(min(timeout or 0.0, 0.001))
        return None


class RecordingPlant:
    def __init__(self) -> None:
        self.t_ns = 0
        self.frames: list[int] = []

    def advance_to(self, t_ns: int) -> None:
        self.t_ns = max(self.t_ns, t_ns)

    def handle_frame(self, msg: Any, t_ns: int) -> None:
        self.frames.append(t_ns)


def test_a_backlog_of_frames_is_processed_at_their_own_receive_times() -> None:
    plant = RecordingPlant()
    stop = threading.Event()
    stalls = Stalls()
    run_realtime(plant, HeldUpBus(0.05), stop=stop, duration_s=0.12, stalls=stalls)  # type: ignore[arg-type]
    assert len(plant.frames) == 5
    gaps_ms = [(b - a) / 1e6 for a, b in zip(plant.frames, plant.frames[1:], strict=False)]
    # 2 ms apart, as they arrived (bunched, three or four of them would be 0 ms apart);
    # one may be off by a preemption between the two clocks each frame reads
    assert sum(not 1.0 < g < 3.0 for g in gaps_ms) <= 1, gaps_ms
    # and the loop reports that it was held up, waking late from its receive
    # (a loaded machine may add stalls of its own)
    assert stalls.count >= 1 and stalls.max_ms >= 10.0, stalls.summary()
    assert stalls.worst[0][3] == "wait" and stalls.by_part["wait"] >= 1, stalls.summary()


class SlowFramePlant(RecordingPlant):
    """Handling one frame takes 15 ms (a device model that computes too long)."""

    def handle_frame(self, msg: Any, t_ns: int) -> None:
        super().handle_frame(msg, t_ns)
        if len(self.frames) == 3:
            time.sleep(0.015)


class SteadyBus:
    """A SYNC every 2 ms, on time."""

    def __init__(self) -> None:
        self.next = time.monotonic() + PERIOD_S

    def recv(self, timeout: float | None = None) -> can.Message | None:
        wait = self.next - time.monotonic()
        if wait > (timeout or 0.0):
            time.sleep(timeout or 0.0)
            return None
        time.sleep(max(wait, 0.0))
        self.next += PERIOD_S
        return can.Message(arbitration_id=0x80, data=b"", timestamp=time.time())


def test_a_long_turn_is_put_down_to_the_part_that_took_it() -> None:
    stalls = Stalls()
    plant = SlowFramePlant()
    run_realtime(plant, SteadyBus(), duration_s=0.1, stalls=stalls)  # type: ignore[arg-type]
    assert stalls.max_ms >= 10.0, stalls.summary()
    # the longest turn was spent handling frames, not waiting for the bus
    assert stalls.worst[0][3] == "frames", stalls.summary()
