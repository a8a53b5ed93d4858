"""The master's link to the bus: one receive path, one send path, the trace, the faults.

:class:`Link` takes every frame received since its last call in one batch
(:meth:`drivers.bus.FramePort.recv_batch`: a lockstep endpoint's queue, or a
python-can bus polled until empty), records the batch in the trace and hands each
frame to the handler routed for its COB-ID (TPDOs straight into their node's record).
Frames go out in batches too (:meth:`Link.send_batch`: a cycle's SYNC, RPDOs and
heartbeat together), or one by one for SDO and NMT (:meth:`Link.send`). Neither
blocks or raises: a bus failure is a :class:`~drivers.canopen.image.Fault` in
:attr:`Link.faults`, which every part of the master appends to and
:meth:`drivers.canopen.master.CellMaster.read` hands over with the next image.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Final

import can

from drivers.bus import FramePort, TraceRecorder, frame_port
from drivers.canopen.image import Fault, FaultKind
from drivers.canopen.layout import BUS_DEVICE, Node

FAULT_CODE_BUS: Final = 0x8100

Handler = Callable[[Node, bytes], None]
"""What a received frame's data is handed to, with the node it came from."""


class Link:
    """The bus as the master's parts see it.

    Args:
        bus: an open python-can bus; the master is its only user.
        trace: records every frame sent and received, stamped with :attr:`now_ns`.
    """

    def __init__(self, bus: can.BusABC, trace: TraceRecorder | None) -> None:
        self.bus = bus
        self.port: FramePort = frame_port(bus)
        self.trace = trace
        self.now_ns = 0
        """The master's current time (ns): the cycle's, or the start-up's clock."""
        self.faults: list[Fault] = []
        """Faults found since the last image (the parts of the master append here)."""
        self.error_frames_cycle = 0
        self.error_frames_total = 0
        self._dispatch: dict[int, Handler] = {}
        self._dispatch_node: dict[int, Node] = {}
        self._tpdo_nodes: dict[int, Node] = {}

    def route(self, cob: int, node: Node, handler: Handler) -> None:
        """Hand the data of frames with COB-ID ``cob`` to ``handler`` with ``node``."""
        self._dispatch[cob] = handler
        self._dispatch_node[cob] = node

    def route_tpdo(self, cob: int, node: Node) -> None:
        """Frames with COB-ID ``cob`` are ``node``'s TPDO: kept in its record."""
        self.route(cob, node, self._on_tpdo)
        self._tpdo_nodes[cob] = node

    def _on_tpdo(self, node: Node, data: bytes) -> None:
        node.tpdo_data = data
        node.tpdo_fresh = True

    def fault(
        self, device: str, node_id: int, code: int, value: float, text: str, kind: FaultKind
    ) -> None:
        """Report a fault with the next image."""
        self.faults.append(Fault(device, node_id, code, float(value), text, kind))

    # --- receive ----------------------------------------------------------------------

    def pump(self) -> int:
        """Receive and dispatch everything queued; returns the number of frames.

        One batch holds all: the handlers send nothing, so nothing arrives meanwhile.
        """
        frames, error = self.port.recv_batch()
        n = len(frames)
        if n:
            trace = self.trace
            if trace is not None:
                trace.record_frames(frames, self.now_ns, True)
            tpdo_nodes = self._tpdo_nodes
            dispatch = self._dispatch
            nodes = self._dispatch_node
            for _, cob, data, _, full in frames:
                if full is not None:
                    self._dispatch_message(full)
                    continue
                node = tpdo_nodes.get(cob)
                if node is not None:
                    node.tpdo_data = data
                    node.tpdo_fresh = True
                    continue
                handler = dispatch.get(cob)
                if handler is not None:
                    handler(nodes[cob], data)
        if error:
            self.fault(BUS_DEVICE, 0, FAULT_CODE_BUS, 0.0, error, FaultKind.BUS_ERROR)
        return n

    def _dispatch_message(self, msg: can.Message) -> None:
        """A frame that is not a classical 11-bit data frame (error, remote, extended,
        FD, or a length that is not its DLC)."""
        if msg.is_error_frame:
            self.error_frames_cycle += 1
            self.error_frames_total += 1
            return
        if msg.is_extended_id or msg.is_remote_frame:
            return  # not a frame of this cell's CANopen network (11-bit data frames)
        handler = self._dispatch.get(msg.arbitration_id)
        if handler is not None:
            handler(self._dispatch_node[msg.arbitration_id], bytes(msg.data))

    # --- send -------------------------------------------------------------------------

    def send_batch(self, frames: list[tuple[int, bytes]]) -> None:
        """Send ``(cob, data)`` frames in order at :attr:`now_ns`, then trace them."""
        failed = self.port.send_batch(frames)
        trace = self.trace
        if failed:
            bad = set()
            for index, text in failed:
                bad.add(index)
                self.fault(BUS_DEVICE, 0, FAULT_CODE_BUS, 0.0, text, FaultKind.BUS_ERROR)
            frames = [f for i, f in enumerate(frames) if i not in bad]
        if trace is not None and frames:
            trace.record_sent(frames, self.now_ns)

    def send(self, cob: int, data: bytes) -> None:
        """Send one frame now (SDO, NMT)."""
        self.send_batch([(cob, bytes(data))])
