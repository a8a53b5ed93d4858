"""Supervision of the nodes and the bus: heartbeats, EMCY, TPDOs, silence, error frames.

:class:`Supervision` handles the heartbeat and EMCY frames of every node (routed to it
by the master's :class:`~drivers.canopen.link.Link`), and each cycle checks what
arrived: a heartbeat older than the consumer time, a TPDO missing for
``tpdo_missing_cycles`` of its periods, a bus silent for as long, error frames. Each
becomes a :class:`~drivers.canopen.image.Fault` once (until it clears). Every bus of a
cell of several is supervised on its own, and the faults name it. A boot-up while
the cell is operational is a NODE_RESET fault and is handed to :attr:`on_reset` (the
start-up configures the node again).
"""

from __future__ import annotations

from collections.abc import Callable, Container
from typing import Final

from drivers.canopen import objects as o
from drivers.canopen.emcy import decode_emcy
from drivers.canopen.image import FaultKind
from drivers.canopen.layout import BUS_DEVICE, Node
from drivers.canopen.link import FAULT_CODE_BUS, Link
from drivers.config import FieldbusSettings
from drivers.units import NS_PER_MS

FAULT_CODE_PDO_TIMEOUT: Final = 0x8250
FAULT_CODE_NODE_RESET: Final = 0x8140


def _ignore_reset(node: Node) -> None:
    pass


class Supervision:
    """Node and bus supervision of one master.

    Args:
        cell: the machine (the master's supervision times).
        link: where faults go and whose frames are routed here.
        nodes: every node of the cell.
    """

    def __init__(self, cell: FieldbusSettings, link: Link, nodes: list[Node]) -> None:
        self.link = link
        self.nodes = nodes
        self.tpdo_missing_cycles = cell.master.tpdo_missing_cycles
        self.consumer_ns = int(
            cell.master.consumer_factor * cell.master.slave_heartbeat_ms * NS_PER_MS
        )
        self.operational = False
        """In the cyclic phase: a boot-up is a node reset."""
        self.on_reset: Callable[[Node], None] = _ignore_reset
        """Called with a node that sent a boot-up while operational."""
        self.silent_cycles = 0
        """Cycles in a row with nothing received, on the bus silent the longest."""
        n_buses = link.n_buses
        self.bus_silent_cycles: list[int] = [0] * n_buses
        """The same per bus."""
        self._silent_reported: list[bool] = [False] * n_buses
        for node in nodes:
            nid = node.node_id
            link.route(o.HEARTBEAT_BASE + nid, node, self.on_heartbeat)
            link.route(o.EMCY_BASE + nid, node, self.on_emcy)

    # --- frames -----------------------------------------------------------------------

    def on_heartbeat(self, node: Node, data: bytes) -> None:
        if not data:
            return
        state = data[0] & o.NMT_STATE_TOGGLE_MASK
        node.last_hb_ns = self.link.now_ns
        if state == o.NmtState.BOOT_UP:
            node.booted = True
            if self.operational:
                self.link.fault(
                    node.name,
                    node.node_id,
                    FAULT_CODE_NODE_RESET,
                    0.0,
                    "unexpected boot-up: the node reset and lost its configuration"
                    + self.link.on_bus[node.bus],
                    FaultKind.NODE_RESET,
                )
                self.on_reset(node)
        node.nmt_state = state
        if node.hb_lost:
            node.hb_lost = False

    def on_emcy(self, node: Node, data: bytes) -> None:
        e = decode_emcy(node.node_id, data)
        if e.code == o.EMCY_ERROR_RESET:
            return
        self.link.fault(
            node.name,
            node.node_id,
            e.code,
            float(e.register),
            f"EMCY {e.text} (error register 0x{e.register:02X})",
            FaultKind.EMCY,
        )

    # --- the cyclic phase -------------------------------------------------------------

    def start(self, cycle: int, now_ns: int) -> None:
        """The cyclic phase begins: every node supervised from now on."""
        self.operational = True
        for node in self.nodes:
            node.tpdo_seen_cycle = cycle
            node.tpdo_fresh = False
            node.tpdo_missing = False
            node.hb_lost = False
            node.last_hb_ns = max(node.last_hb_ns, now_ns)
        self.silent_cycles = 0
        for k in range(len(self.bus_silent_cycles)):
            self.bus_silent_cycles[k] = 0
            self._silent_reported[k] = False

    def restart(self, node: Node, cycle: int) -> None:
        """``node`` was configured again: its TPDO is supervised from scratch."""
        node.tpdo_seen_cycle = cycle
        node.tpdo_fresh = False

    def check_bus(self, received: list[int]) -> None:
        """This cycle's frames: ``received[k]`` of them on bus k, and the error frames
        counted on each."""
        link = self.link
        silent = self.bus_silent_cycles
        reported = self._silent_reported
        errors_bus = link.error_frames_bus
        longest = 0
        for k in range(len(silent)):
            if received[k] == 0:
                cycles = silent[k] = silent[k] + 1
                if cycles >= self.tpdo_missing_cycles and not reported[k]:
                    reported[k] = True
                    link.fault(
                        BUS_DEVICE,
                        0,
                        FAULT_CODE_BUS,
                        float(cycles),
                        f"bus silent for {cycles} cycles{link.on_bus[k]}",
                        FaultKind.BUS_SILENT,
                    )
                if cycles > longest:
                    longest = cycles
            else:
                silent[k] = 0
                reported[k] = False
            errors = errors_bus[k]
            if errors:
                link.fault(
                    BUS_DEVICE,
                    0,
                    FAULT_CODE_BUS,
                    float(errors),
                    f"{errors} error frame(s) on the bus"
                    + (f" {link.names[k]}" if link.n_buses > 1 else ""),
                    FaultKind.BUS_ERROR,
                )
        self.silent_cycles = longest

    def check_nodes(self, cycle: int, now_ns: int, reconfiguring: Container[str]) -> list[str]:
        """Heartbeats and TPDOs of every node this cycle; the nodes lost (no heartbeat,
        TPDO missing, or being configured again)."""
        lost: list[str] = []
        consumer_ns = self.consumer_ns
        for node in self.nodes:
            # supervise() inlined for the common case (nothing lost, TPDO fresh).
            last_hb = node.last_hb_ns
            if last_hb >= 0 and not node.hb_lost and now_ns - last_hb > consumer_ns:
                self.supervise(node, cycle, now_ns)
            elif node.tpdo is not None:
                if node.tpdo_fresh and len(node.tpdo_data) >= node.tpdo_size:
                    node.tpdo_ok = True
                    node.tpdo_seen_cycle = cycle
                    node.tpdo_missing = False
                else:
                    self.supervise(node, cycle, now_ns)
            if node.hb_lost or node.tpdo_missing or node.cfg.name in reconfiguring:
                lost.append(node.cfg.name)
        return lost

    def supervise(self, node: Node, cycle: int, now_ns: int) -> None:
        if (
            node.last_hb_ns >= 0
            and not node.hb_lost
            and now_ns - node.last_hb_ns > self.consumer_ns
        ):
            node.hb_lost = True
            self.link.fault(
                node.name,
                node.node_id,
                o.EMCY_HEARTBEAT_ERROR,
                (now_ns - node.last_hb_ns) / NS_PER_MS,
                f"heartbeat lost (none for more than {self.consumer_ns / NS_PER_MS:.0f} ms)"
                + self.link.on_bus[node.bus],
                FaultKind.HEARTBEAT_LOST,
            )
        pdo = node.tpdo
        if pdo is None:
            return
        if node.tpdo_fresh and len(node.tpdo_data) >= pdo.codec.size:
            # A frame shorter than the mapping (or a remote frame) is not the TPDO.
            node.tpdo_ok = True
            node.tpdo_seen_cycle = cycle
            node.tpdo_missing = False
        else:
            node.tpdo_ok = False
            missed = cycle - node.tpdo_seen_cycle
            if missed >= self.tpdo_missing_cycles * pdo.every and not node.tpdo_missing:
                node.tpdo_missing = True
                self.link.fault(
                    node.name,
                    node.node_id,
                    FAULT_CODE_PDO_TIMEOUT,
                    float(missed),
                    f"TPDO 0x{pdo.cob_id:03X} missing for {missed} cycles"
                    + self.link.on_bus[node.bus],
                    FaultKind.TPDO_MISSING,
                )
