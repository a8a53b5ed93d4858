"""A fast in-process CAN hub for lockstep simulation: no threads, no wall clock.

Every endpoint of a :class:`LockstepHub` is a small ``can.BusABC``
(:class:`LockstepBus`). A frame sent on one endpoint is copied once (so the sender
may reuse its preallocated frame), stamped with the hub's time and delivered, in
connection order, to every other endpoint: appended to its receive queue, or handed
synchronously to its ``on_frame`` callback. Delivery order is deterministic and
nothing runs in the background, so controller and plant share one thread and a
blocking SDO exchange during start-up works by stepping the plant from the wait
function.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

import can

NS_PER_S = 1_000_000_000

FrameCallback = Callable[[can.Message], None]


class LockstepHub:
    """The shared medium. ``now_ns`` gives the virtual time frames are stamped with.

    Args:
        now_ns: time source (ns, virtual clock in lockstep). Without it the hub's own
            ``time_ns`` attribute is used, which the caller may set.
    """

    def __init__(self, now_ns: Callable[[], int] | None = None) -> None:
        self._endpoints: list[LockstepBus] = []
        self._now_ns = now_ns
        self.time_ns = 0
        self.frames = 0
        """Frames sent through the hub so far."""

    def now_ns(self) -> int:
        """The hub's current time (ns)."""
        return self._now_ns() if self._now_ns is not None else self.time_ns

    def connect(
        self,
        name: str = "lockstep",
        *,
        on_frame: FrameCallback | None = None,
        receive_own_messages: bool = False,
    ) -> LockstepBus:
        """A new endpoint. With ``on_frame`` frames are handed to it synchronously."""
        bus = LockstepBus(self, name, on_frame=on_frame, receive_own_messages=receive_own_messages)
        self._endpoints.append(bus)
        return bus

    def _disconnect(self, bus: LockstepBus) -> None:
        if bus in self._endpoints:
            self._endpoints.remove(bus)

    def _deliver(self, sender: LockstepBus, msg: can.Message) -> None:
        copy = can.Message.__new__(can.Message)
        copy.timestamp = self.now_ns() / NS_PER_S
        copy.arbitration_id = msg.arbitration_id
        copy.is_extended_id = msg.is_extended_id
        copy.is_remote_frame = msg.is_remote_frame
        copy.is_error_frame = msg.is_error_frame
        copy.channel = sender.channel_info
        copy.dlc = msg.dlc
        copy.data = bytes(msg.data) if msg.data is not None else b""  # type: ignore[assignment]
        copy.is_fd = msg.is_fd
        copy.is_rx = True
        copy.bitrate_switch = msg.bitrate_switch
        copy.error_state_indicator = msg.error_state_indicator
        self._fan_out(sender, copy)

    def _deliver_data(self, sender: LockstepBus, arbitration_id: int, data: bytes) -> None:
        copy = can.Message.__new__(can.Message)
        copy.timestamp = self.now_ns() / NS_PER_S
        copy.arbitration_id = arbitration_id
        copy.is_extended_id = False
        copy.is_remote_frame = False
        copy.is_error_frame = False
        copy.channel = sender.channel_info
        copy.dlc = len(data)
        copy.data = data  # type: ignore[assignment]
        copy.is_fd = False
        copy.is_rx = True
        copy.bitrate_switch = False
        copy.error_state_indicator = False
        self.frames += 1
        for ep in self._endpoints:
            if ep is sender and not ep.receive_own_messages:
                continue
            if ep.on_frame is not None:
                ep.on_frame(copy)
            else:
                ep.queue.append(copy)

    def _fan_out(self, sender: LockstepBus, copy: can.Message) -> None:
        self.frames += 1
        for ep in self._endpoints:
            if ep is sender and not ep.receive_own_messages:
                continue
            if ep.on_frame is not None:
                ep.on_frame(copy)
            else:
                ep.queue.append(copy)


class LockstepBus(can.BusABC):
    """One endpoint of a :class:`LockstepHub` (use :meth:`LockstepHub.connect`)."""

    def __init__(
        self,
        hub: LockstepHub,
        channel: str,
        *,
        on_frame: FrameCallback | None = None,
        receive_own_messages: bool = False,
        **kwargs: Any,
    ) -> None:
        self.hub = hub
        self.queue: deque[can.Message] = deque()
        self.on_frame = on_frame
        self.receive_own_messages = receive_own_messages
        self.channel_info = channel
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Deliver ``msg`` to every other endpoint now (never blocks)."""
        self.hub._deliver(self, msg)

    def send_data(self, arbitration_id: int, data: bytes) -> None:
        """Fast path: send a classical 11-bit data frame given as id and bytes."""
        self.hub._deliver_data(self, arbitration_id, data)

    def sender(self) -> Callable[[int, bytes], None]:
        """A ``send(arbitration_id, data)`` function bound to this endpoint (fastest path)."""
        deliver = self.hub._deliver_data
        return lambda arbitration_id, data: deliver(self, arbitration_id, data)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The oldest queued frame, or None at once (lockstep never waits)."""
        if self.queue:
            return self.queue.popleft()
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), False

    def __del__(self) -> None:
        # Nothing to release: an endpoint is plain memory.
        pass

    def shutdown(self) -> None:
        self.hub._disconnect(self)
        self.queue.clear()
        super().shutdown()
