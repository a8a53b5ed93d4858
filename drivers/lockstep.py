"""A fast in-process CAN hub for lockstep simulation: no threads, no wall clock.

Every endpoint of a :class:`LockstepHub` is a small ``can.BusABC``
(:class:`LockstepBus`). A frame sent on one endpoint is copied once (so the sender
may reuse its preallocated frame), stamped with the hub's time and delivered, in
connection order, to every other endpoint: appended to its receive queue, or handed
synchronously to its ``on_frame`` callback. Delivery order is deterministic and
nothing runs in the background, so controller and plant share one thread and a
blocking SDO exchange during start-up works by stepping the plant from the wait
function.

Queued frames are kept as :data:`Frame` tuples; :meth:`LockstepBus.recv` turns them
into ``can.Message`` objects, while the plant, which shares the process, may read
:attr:`LockstepBus.queue` directly and skip that step, and the master takes them in
batches (:meth:`LockstepBus.recv_batch`, :meth:`LockstepBus.send_batch`).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

import can

from drivers.units import NS_PER_S

FrameCallback = Callable[[can.Message], None]
Frame = tuple[int, int, bytes, str, "can.Message | None"]
"""A frame on the hub: ``(t_ns, arbitration_id, data, sender channel, message)``.

``message`` is None for a classical data frame with an 11-bit id (the common case:
the other fields say everything); for error, remote, extended-id or FD frames it is
the full received ``can.Message`` copy."""
Accept = Callable[[Frame], None]


def is_plain(msg: can.Message, data: bytes) -> bool:
    """``msg`` is a classical data frame with an 11-bit id and ``data`` (its payload) as
    long as its DLC: a :data:`Frame` carries it without its message."""
    return not (
        msg.is_extended_id
        or msg.is_remote_frame
        or msg.is_error_frame
        or msg.is_fd
        or msg.dlc != len(data)
    )


def _message(frame: Frame) -> can.Message:
    """The received ``can.Message`` of a queued frame."""
    full = frame[4]
    if full is not None:
        return full
    t_ns, arbitration_id, data, channel, _ = frame
    copy = can.Message.__new__(can.Message)
    copy.timestamp = t_ns / NS_PER_S
    copy.arbitration_id = arbitration_id
    copy.is_extended_id = False
    copy.is_remote_frame = False
    copy.is_error_frame = False
    copy.channel = channel
    copy.dlc = len(data)
    copy.data = data  # type: ignore[assignment]
    copy.is_fd = False
    copy.is_rx = True
    copy.bitrate_switch = False
    copy.error_state_indicator = False
    return copy


class LockstepHub:
    """The shared medium. ``now_ns`` gives the virtual time frames are stamped with.

    Args:
        now_ns: time source (ns, virtual clock in lockstep). Without it the hub's own
            ``time_ns`` attribute is used, which the caller may set.
    """

    def __init__(self, now_ns: Callable[[], int] | None = None) -> None:
        self._endpoints: list[LockstepBus] = []
        self._now_ns: Callable[[], int] = now_ns if now_ns is not None else self._own_time
        self.time_ns = 0
        self.frames = 0
        """Frames sent through the hub so far."""

    def _own_time(self) -> int:
        return self.time_ns

    def now_ns(self) -> int:
        """The hub's current time (ns)."""
        return self._now_ns()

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
        self._rewire()
        return bus

    def _disconnect(self, bus: LockstepBus) -> None:
        if bus in self._endpoints:
            self._endpoints.remove(bus)
            bus._targets.clear()
            self._rewire()

    def _rewire(self) -> None:
        """Recompute, for every endpoint, whom its frames go to (in connection order)."""
        for sender in self._endpoints:
            sender._targets[:] = [
                ep._accept for ep in self._endpoints if ep is not sender or ep.receive_own_messages
            ]

    def _deliver(self, sender: LockstepBus, msg: can.Message) -> None:
        t_ns = self._now_ns()
        data = bytes(msg.data) if msg.data is not None else b""
        if not is_plain(msg, data):
            copy = can.Message.__new__(can.Message)
            copy.timestamp = t_ns / NS_PER_S
            copy.arbitration_id = msg.arbitration_id
            copy.is_extended_id = msg.is_extended_id
            copy.is_remote_frame = msg.is_remote_frame
            copy.is_error_frame = msg.is_error_frame
            copy.channel = sender.channel_info
            copy.dlc = msg.dlc
            copy.data = data  # type: ignore[assignment]
            copy.is_fd = msg.is_fd
            copy.is_rx = True
            copy.bitrate_switch = msg.bitrate_switch
            copy.error_state_indicator = msg.error_state_indicator
            frame: Frame = (t_ns, msg.arbitration_id, data, sender.channel_info, copy)
        else:
            frame = (t_ns, msg.arbitration_id, data, sender.channel_info, None)
        self.frames += 1
        for accept in sender._targets:
            accept(frame)

    def _deliver_data(self, sender: LockstepBus, arbitration_id: int, data: bytes) -> None:
        self.frames += 1
        frame: Frame = (self._now_ns(), arbitration_id, data, sender.channel_info, None)
        for accept in sender._targets:
            accept(frame)


class LockstepBus(can.BusABC):
    """One endpoint of a :class:`LockstepHub` (use :meth:`LockstepHub.connect`).

    ``queue`` holds the received frames as :data:`Frame` tuples, oldest first.
    """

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
        self.queue: deque[Frame] = deque()
        self._targets: list[Accept] = []
        self._on_frame = on_frame
        self._receive_own = receive_own_messages
        self._accept: Accept = self._accept_for(on_frame)
        self.channel_info = channel
        super().__init__(channel=channel, **kwargs)

    def _accept_for(self, on_frame: FrameCallback | None) -> Accept:
        if on_frame is None:
            return self.queue.append
        return lambda frame: on_frame(_message(frame))

    @property
    def on_frame(self) -> FrameCallback | None:
        """Synchronous receiver (None: frames are queued)."""
        return self._on_frame

    @on_frame.setter
    def on_frame(self, fn: FrameCallback | None) -> None:
        self._on_frame = fn
        self._accept = self._accept_for(fn)
        self.hub._rewire()

    @property
    def receive_own_messages(self) -> bool:
        """Frames sent on this endpoint come back to it."""
        return self._receive_own

    @receive_own_messages.setter
    def receive_own_messages(self, value: bool) -> None:
        self._receive_own = value
        self.hub._rewire()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Deliver ``msg`` to every other endpoint now (never blocks)."""
        self.hub._deliver(self, msg)

    def send_data(self, arbitration_id: int, data: bytes) -> None:
        """Fast path: send a classical 11-bit data frame given as id and bytes."""
        self.hub._deliver_data(self, arbitration_id, data)

    def sender(self) -> Callable[[int, bytes], None]:
        """A ``send(arbitration_id, data)`` function bound to this endpoint (fastest path).

        ``data`` must be ``bytes`` (it is delivered as it is, not copied).
        """
        hub = self.hub
        now = hub._now_ns
        targets = self._targets
        channel = self.channel_info

        def send(arbitration_id: int, data: bytes) -> None:
            hub.frames += 1
            frame: Frame = (now(), arbitration_id, data, channel, None)
            for accept in targets:
                accept(frame)

        return send

    def batch_sender(self) -> Callable[[list[tuple[int, bytes]]], None]:
        """Like :meth:`sender`, for a list of ``(arbitration_id, data)`` sent in order at
        one instant (each receiver gets them in that order)."""
        hub = self.hub
        now = hub._now_ns
        targets = self._targets
        channel = self.channel_info

        def send_all(frames: list[tuple[int, bytes]]) -> None:
            hub.frames += len(frames)
            t_ns = now()
            batch = [(t_ns, cob, data, channel, None) for cob, data in frames]
            for frame in batch:
                for accept in targets:
                    accept(frame)

        return send_all

    def recv_batch(self) -> tuple[list[Frame], str]:
        """Every queued frame, oldest first, and why receiving stopped early (never:
        ``""``); the batch receive of :class:`drivers.bus.FramePort`."""
        queue = self.queue
        frames = list(queue)
        queue.clear()
        return frames, ""

    def send_batch(self, frames: list[tuple[int, bytes]]) -> tuple[tuple[int, str], ...]:
        """Send classical data frames ``(arbitration_id, data)`` in order at one instant
        (``data`` as ``bytes``, delivered as it is); the frames that failed (never: ``()``).
        The batch send of :class:`drivers.bus.FramePort`."""
        hub = self.hub
        hub.frames += len(frames)
        t_ns = hub._now_ns()
        channel = self.channel_info
        targets = self._targets
        for cob, data in frames:
            frame: Frame = (t_ns, cob, data, channel, None)
            for accept in targets:
                accept(frame)
        return ()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The oldest queued frame, or None at once (lockstep never waits)."""
        if self.queue:
            return _message(self.queue.popleft())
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
