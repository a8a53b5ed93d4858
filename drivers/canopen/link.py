"""The master's link to the buses: one receive path, one send path, the trace, the faults.

:class:`Link` takes every frame received since its last call in one batch per bus
(:meth:`drivers.bus.FramePort.recv_batch`: a lockstep endpoint's queue, or a
python-can bus polled until empty), records the batch in the trace and hands each
frame to the handler routed for its COB-ID (TPDOs straight into their node's record);
a frame counts only on the bus its node is on. Frames go out in batches too
(:meth:`Link.send_batch`: a cycle's SYNC, RPDOs and heartbeat together), or one by one
for SDO and NMT (:meth:`Link.send`). Neither blocks or raises: a bus failure is a
:class:`~drivers.canopen.image.Fault` in :attr:`Link.faults`, which every part of the
master appends to and :meth:`drivers.canopen.master.CellMaster.read` hands over with
the next image.

A cell of several buses (one python-can bus each) has one link over all of them. A
frame addressed to a node (its RPDO, SDO request, NMT command to its id) goes on the
node's bus; every other frame (SYNC, the master's heartbeat, NMT to all) goes on every
bus. A batch goes out in two rounds: each bus's frames up to its SYNC, bus after bus
(the SYNCs back to back), then the rest. With several buses each trace line names its
bus in the channel column (:meth:`drivers.bus.TraceRecorder.record_sent`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Final

import can

from drivers.bus import FramePort, TraceRecorder, frame_port
from drivers.canopen import objects as o
from drivers.canopen.image import Fault, FaultKind
from drivers.canopen.layout import BUS_DEVICE, Node

FAULT_CODE_BUS: Final = 0x8100

Handler = Callable[[Node, bytes], None]
"""What a received frame's data is handed to, with the node it came from."""


class Link:
    """The buses as the master's parts see them.

    Args:
        buses: the open python-can buses, in the order of the cell's ``all_buses``;
            the master is their only user.
        trace: records every frame sent and received, stamped with :attr:`now_ns`.
        names: how faults and the trace name each bus (with one bus: the trace's own
            channel, and faults name no bus).
    """

    def __init__(
        self,
        buses: Sequence[can.BusABC],
        trace: TraceRecorder | None,
        names: Sequence[str] = (),
    ) -> None:
        if not buses:
            raise ValueError("a link needs at least one bus")
        self.buses = list(buses)
        self.bus = self.buses[0]
        self.ports: list[FramePort] = [frame_port(b) for b in self.buses]
        self.port: FramePort = self.ports[0]
        self.n_buses = len(self.ports)
        self.names = [str(n) for n in names] or [f"bus{k}" for k in range(self.n_buses)]
        if len(self.names) != self.n_buses:
            raise ValueError(f"{self.n_buses} buses but {len(self.names)} names")
        self.trace_channels: list[str | None] = (
            [None] if self.n_buses == 1 else [n for n in self.names]
        )
        """The channel each bus's trace lines carry (None: the trace's own)."""
        self.on_bus: list[str] = [""] if self.n_buses == 1 else [f" on bus {n}" for n in self.names]
        """What fault texts add to name the bus (nothing with one bus)."""
        self.trace = trace
        self.now_ns = 0
        """The master's current time (ns): the cycle's, or the start-up's clock."""
        self.faults: list[Fault] = []
        """Faults found since the last image (the parts of the master append here)."""
        self.error_frames_cycle = 0
        self.error_frames_total = 0
        self.received: list[int] = [0] * self.n_buses
        """Frames received on each bus by the last :meth:`pump`."""
        self.error_frames_bus: list[int] = [0] * self.n_buses
        """Error frames on each bus this cycle."""
        self._dispatch: dict[int, Handler] = {}
        self._dispatch_node: dict[int, Node] = {}
        self._tpdo_nodes: dict[int, Node] = {}
        self._tx_bus: dict[int, int] = {}
        """COB-ID -> bus of the frames addressed to one node (RPDOs, SDO requests)."""
        self._node_bus: dict[int, int] = {}
        """Node id -> its bus (NMT commands to it)."""
        self._pre: list[list[tuple[int, bytes]]] = [[] for _ in self.ports]
        """Per bus, the frames of a batch up to and including its SYNC."""
        self._post: list[list[tuple[int, bytes]]] = [[] for _ in self.ports]
        """Per bus, the frames of a batch after its SYNC."""
        self._synced: list[bool] = [False] * self.n_buses

    def place(self, node: Node) -> None:
        """``node`` is on bus ``node.bus``: the frames addressed to it go there."""
        k = node.bus
        if not 0 <= k < self.n_buses:
            raise ValueError(f"node {node.name}: bus {k} of {self.n_buses}")
        nid = node.node_id
        self._node_bus[nid] = k
        self._tx_bus[o.SDO_RX_BASE + nid] = k
        for base in o.RPDO_BASES:
            self._tx_bus[base + nid] = k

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
        """Receive and dispatch everything queued on every bus; returns the number of
        frames (per bus in :attr:`received`).

        One batch per bus holds all: the handlers send nothing, so nothing arrives
        meanwhile.
        """
        if self.n_buses == 1:
            n = self._pump(0)
            self.received[0] = n
            return n
        total = 0
        for k in range(self.n_buses):
            n = self._pump(k)
            self.received[k] = n
            total += n
        return total

    def _pump(self, k: int) -> int:
        frames, error = self.ports[k].recv_batch()
        n = len(frames)
        if n:
            trace = self.trace
            if trace is not None:
                trace.record_frames(frames, self.now_ns, True, self.trace_channels[k])
            tpdo_nodes = self._tpdo_nodes
            dispatch = self._dispatch
            nodes = self._dispatch_node
            for _, cob, data, _, full in frames:
                if full is not None:
                    self._dispatch_message(full, k)
                    continue
                node = tpdo_nodes.get(cob)
                if node is not None:
                    if node.bus == k:
                        node.tpdo_data = data
                        node.tpdo_fresh = True
                    continue
                handler = dispatch.get(cob)
                if handler is not None:
                    owner = nodes[cob]
                    if owner.bus == k:
                        handler(owner, data)
        if error:
            self.fault(
                BUS_DEVICE, 0, FAULT_CODE_BUS, 0.0, error + self.on_bus[k], FaultKind.BUS_ERROR
            )
        return n

    def _dispatch_message(self, msg: can.Message, k: int) -> None:
        """A frame that is not a classical 11-bit data frame (error, remote, extended,
        FD, or a length that is not its DLC) on bus ``k``."""
        if msg.is_error_frame:
            self.error_frames_cycle += 1
            self.error_frames_total += 1
            self.error_frames_bus[k] += 1
            return
        if msg.is_extended_id or msg.is_remote_frame:
            return  # not a frame of this cell's CANopen network (11-bit data frames)
        handler = self._dispatch.get(msg.arbitration_id)
        if handler is not None:
            owner = self._dispatch_node[msg.arbitration_id]
            if owner.bus == k:
                handler(owner, bytes(msg.data))

    # --- send -------------------------------------------------------------------------

    def send_batch(self, frames: list[tuple[int, bytes]]) -> None:
        """Send ``(cob, data)`` frames in order at :attr:`now_ns`, then trace them; with
        several buses each on its bus (or on every bus), the SYNCs first."""
        if self.n_buses == 1:
            self._send_port(0, frames)
            return
        pre, post = self._pre, self._post
        synced = self._synced
        tx_bus = self._tx_bus
        n_buses = self.n_buses
        for frame in frames:
            cob = frame[0]
            k = tx_bus.get(cob, -1)
            if k < 0 and cob == o.NMT_COB_ID and len(frame[1]) > 1 and frame[1][1]:
                k = self._node_bus.get(frame[1][1], -1)
            if k >= 0:
                (post[k] if synced[k] else pre[k]).append(frame)
                continue
            for j in range(n_buses):
                (post[j] if synced[j] else pre[j]).append(frame)
                if cob == o.SYNC_COB_ID:
                    synced[j] = True
        # Each bus up to its SYNC, bus after bus (the SYNCs back to back), then the rest.
        for j in range(n_buses):
            if pre[j]:
                self._send_port(j, pre[j])
                pre[j].clear()
        for j in range(n_buses):
            if post[j]:
                self._send_port(j, post[j])
                post[j].clear()
            synced[j] = False

    def _send_port(self, k: int, frames: list[tuple[int, bytes]]) -> None:
        failed = self.ports[k].send_batch(frames)
        trace = self.trace
        if failed:
            bad = set()
            for index, text in failed:
                bad.add(index)
                self.fault(
                    BUS_DEVICE, 0, FAULT_CODE_BUS, 0.0, text + self.on_bus[k], FaultKind.BUS_ERROR
                )
            frames = [f for i, f in enumerate(frames) if i not in bad]
        if trace is not None and frames:
            trace.record_sent(frames, self.now_ns, self.trace_channels[k])

    def send(self, cob: int, data: bytes) -> None:
        """Send one frame now (SDO, NMT)."""
        self.send_batch([(cob, bytes(data))])
