"""The cell's CANopen master: start-up by SDO, then a non-blocking cyclic read/write.

:class:`CellMaster` owns the bus. :meth:`CellMaster.start_up` brings every node of
``config/cell.yaml`` up (boot-up, identity, PDO mapping and supervision times
configured by SDO from the node's EDS, CSP/PV modes, NMT start). It blocks, but only
through the ``now_ns_fn`` and ``wait_fn`` it is given, so in lockstep it steps the
virtual clock and the plant, and in real time it sleeps; it leaves no thread behind.

Every cycle then:

    image = master.read(now_ns)      # TPDOs of the last SYNC, EMCY, heartbeats
    ...                              # cell logic
    master.write(command, now_ns)    # SYNC, then every RPDO; master heartbeat
                                     # (or master.skip_write(now_ns): nothing)

Neither call blocks, raises or performs SDO: every problem becomes a
:class:`~drivers.canopen.image.Fault` in the next image.

The master is thin; its parts are:

* :mod:`drivers.canopen.layout`: the nodes, their EDS checks and PDO layout (before
  any frame is sent), the bus-load estimate;
* :mod:`drivers.canopen.startup`: start-up and shut-down by SDO, and the
  re-configuration of a node that reset, one SDO exchange per cycle;
* :mod:`drivers.canopen.supervision`: heartbeats, EMCY, TPDOs missing, bus silence
  and error frames;
* :mod:`drivers.canopen.channels`: decoding and encoding per node role (axes, belt
  drive and encoder, I/O module);
* :mod:`drivers.canopen.link`: the one receive path (a batch receive on the bus) and
  the send path, with the trace.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Final

import can

from drivers.bus import TraceRecorder
from drivers.canopen import objects as o
from drivers.canopen.channels import (
    BELT_VELOCITY_WINDOW,
    CSP_DEAD_CYCLES,
    DEMAND_RING,
    MAX_LATE_TPDO_CYCLES,
    AxisChannel,
    BeltChannel,
    IoChannel,
)
from drivers.canopen.cia402 import DriveRequest
from drivers.canopen.emcy import emcy_text
from drivers.canopen.image import (
    AxisCommand,
    BusHealth,
    FieldCommand,
    FieldImage,
    Outputs,
)
from drivers.canopen.layout import (
    AXIS_RPDO,
    AXIS_TPDO,
    BELT_RPDO,
    BELT_TPDO,
    BUS_DEVICE,
    ENCODER_TPDO,
    IO_RPDO,
    IO_TPDO,
    REQUIRED,
    BusLoadEstimate,
    Node,
    StartupError,
    estimate_bus_load,
    interpolation_period,
    load_nodes,
)
from drivers.canopen.link import FAULT_CODE_BUS, Link
from drivers.canopen.startup import NodeReport, NowFn, Startup, StartupReport, WaitFn
from drivers.canopen.supervision import (
    FAULT_CODE_NODE_RESET,
    FAULT_CODE_PDO_TIMEOUT,
    Supervision,
)
from drivers.config import FieldbusSettings, bus_label
from drivers.units import NS_PER_MS, NS_PER_US

__all__ = [
    "AXIS_RPDO",
    "AXIS_TPDO",
    "BELT_RPDO",
    "BELT_TPDO",
    "BELT_VELOCITY_WINDOW",
    "BUS_DEVICE",
    "CSP_DEAD_CYCLES",
    "DEMAND_RING",
    "ENCODER_TPDO",
    "FAULT_CODE_BUS",
    "FAULT_CODE_NODE_RESET",
    "FAULT_CODE_PDO_TIMEOUT",
    "IO_RPDO",
    "IO_TPDO",
    "LOST_CYCLE_GAP",
    "MAX_LATE_TPDO_CYCLES",
    "REQUIRED",
    "BusLoadEstimate",
    "CellMaster",
    "NodeReport",
    "NowFn",
    "StartupError",
    "StartupReport",
    "WaitFn",
    "axes_targets",
    "estimate_bus_load",
    "interpolation_period",
]

LOST_CYCLE_GAP: Final = 1.5
"""Time between two reads, in periods, beyond which cycles count as lost."""
_new_tuple = tuple.__new__
"""Builds the cyclic image's named tuples without their Python-level ``__new__``."""


class CellMaster:
    """CANopen master of one cell.

    Args:
        cell: the machine (``config/cell.yaml``).
        bus: an open python-can bus (see :func:`drivers.bus.open_bus`), or one per bus
            of the cell in the order of its ``all_buses``; the master is their only
            user from construction on. Every cycle reads every bus, sends one SYNC on
            each (back to back) and each node's RPDO on its own bus.
        trace: records every frame sent and received, timestamped with the times
            given to the master.
        dead_cycles: cycles from a CSP setpoint written to the position read that
            reached it (:data:`CSP_DEAD_CYCLES`).

    Raises:
        StartupError: an EDS lacks an object its role needs (e.g. no 0x607A, or a
            default of 0x6502 without the CSP bit for an axis); the message names node
            and object. An EDS whose 0x6502 has no default is accepted: start-up asks
            the device (SDO upload of 0x6502).
    """

    def __init__(
        self,
        cell: FieldbusSettings,
        bus: can.BusABC | Sequence[can.BusABC],
        *,
        trace: TraceRecorder | None = None,
        dead_cycles: int = CSP_DEAD_CYCLES,
    ) -> None:
        self.cell = cell
        buses = [bus] if isinstance(bus, can.BusABC) else list(bus)
        if len(buses) != len(cell.all_buses):
            raise ValueError(
                f"the cell has {len(cell.all_buses)} buses, the master was given {len(buses)}"
            )
        self.buses = buses
        self.bus = buses[0]
        self.trace = trace
        self.dead_cycles = dead_cycles
        self.period_ns = cell.cycle.period_us * NS_PER_US
        self.cycle = 0
        self.nodes: dict[str, Node] = load_nodes(cell)
        """Every node by name: settings, EDS, PDOs and supervision state."""
        self._node_list = list(self.nodes.values())
        link = self.link = Link(buses, trace, [bus_label(b) for b in cell.all_buses])
        for node in self._node_list:
            link.place(node)
        self.supervision = Supervision(cell, link, self._node_list)
        self.startup = Startup(cell, link, self.nodes, self.supervision, self.period_ns)
        self.supervision.on_reset = self.startup.begin_reconfig
        self.startup.start_cyclic = self._start_cyclic
        self.startup.restart_cyclic = self._restart_cyclic
        for node in self._node_list:
            if node.tpdo is not None:
                link.route_tpdo(node.tpdo.cob_id, node)
        self.axes: dict[str, AxisChannel] = {
            name: AxisChannel(name, acfg, self.nodes[acfg.node], link, self.period_ns, dead_cycles)
            for name, acfg in cell.axes.items()
        }
        self._axis_list = list(self.axes.items())
        self.belt = BeltChannel(
            cell, self.nodes[cell.belt.drive], self.nodes[cell.belt.encoder], link, self.period_ns
        )
        self.io = IoChannel(cell, self.nodes[cell.io.node])
        self._belt_every = cell.belt.drive_pdo_every_cycles
        self._hb_period_ns = cell.master.heartbeat_ms * NS_PER_MS
        self._last_hb_tx_ns = -(1 << 62)
        self._hb = (o.HEARTBEAT_BASE + cell.master.node_id, bytes([o.NmtState.OPERATIONAL]))
        self._tx: list[tuple[int, bytes]] = []
        """The frames of this :meth:`write`, sent (and traced) together at its end."""

    # --- start-up, service, shut-down ---------------------------------------------------

    def start_up(self, now_ns_fn: NowFn, wait_fn: WaitFn) -> StartupReport:
        """Boot, identify, configure and start every node (blocking).

        Args:
            now_ns_fn: current time (ns) on the controller's clock.
            wait_fn: wait ``seconds``; in lockstep it advances the virtual clock and
                steps the plant, in real time it sleeps.

        Returns:
            What was found and configured, the estimated bus load and warnings.

        Raises:
            StartupError: a node did not boot or answer, an SDO was aborted, a
                required object is missing or the bus load exceeds 80 %. The
                message names node, node id and object.
        """
        return self.startup.start_up(now_ns_fn, wait_fn)

    def _start_cyclic(self) -> None:
        """The cyclic phase begins: supervision and channels from scratch."""
        self.link.faults.clear()
        self.supervision.start(self.cycle, self.link.now_ns)
        for ax in self.axes.values():
            ax.restart()
        self.belt.restart()

    def _restart_cyclic(self, node: Node) -> None:
        """``node`` is configured again (and started with the next write): supervise it
        and its channel from scratch."""
        self.supervision.restart(node, self.cycle)
        for ax in self.axes.values():
            if ax.node is node:
                ax.restart()
        if node is self.belt.encoder:
            self.belt.enc_resync = True

    def sdo_read(self, name: str, index: int, sub: int, now_ns_fn: NowFn, wait_fn: WaitFn) -> bytes:
        """Upload ``index:sub`` from node ``name`` (blocking; start-up/service only).

        Raises:
            StartupError: timeout; SdoError: abort.
        """
        return self.startup.sdo_read(name, index, sub, now_ns_fn, wait_fn)

    def sdo_write(
        self, name: str, index: int, sub: int, value: int, now_ns_fn: NowFn, wait_fn: WaitFn
    ) -> None:
        """Download an integer to ``index:sub``, encoded by the node's EDS type (blocking).

        Raises:
            StartupError: object not in the EDS or timeout; SdoError: abort.
        """
        self.startup.sdo_write(name, index, sub, value, now_ns_fn, wait_fn)

    def shut_down(self, now_ns_fn: NowFn, wait_fn: WaitFn) -> tuple[str, ...]:
        """Leave every node in a defined state after a controlled stop (blocking; the
        cyclic task must have stopped, with the drives disabled).

        Each node's heartbeat consumer is disarmed (0x1016:1 = 0), so it does not go to
        FAULT when the master's heartbeat ends, then all nodes go pre-operational (no
        PDOs: the drives keep their disabled state). The master keeps sending its
        heartbeat while it works, so no consumer fires before it is disarmed. The next
        start-up configures everything again. Returns what could not be done, per node
        (a node that does not answer is left to its own watchdog).
        """
        return self.startup.shut_down(now_ns_fn, wait_fn, self._hb)

    @property
    def reconfiguring(self) -> tuple[str, ...]:
        """Nodes being configured again after they reset (their TPDOs are missing)."""
        return tuple(self.startup.pending)

    # --- cyclic ---------------------------------------------------------------------------

    def read(self, now_ns: int) -> FieldImage:
        """Everything received since the last cycle, decoded and checked (never blocks).

        Args:
            now_ns: the cycle's time (ns) on the controller's clock.
        """
        link = self.link
        if self.cycle and now_ns - link.now_ns > LOST_CYCLE_GAP * self.period_ns:
            # Cycles were lost (no SYNC went out): the demands sent before the gap are
            # not what the drives followed across it, so the following-error check
            # waits until the setpoint pipeline has refilled, as after enabling.
            for ax in self.axes.values():
                ax.enabled_cycles = 0
        link.now_ns = now_ns
        self.cycle += 1
        cycle = self.cycle
        link.error_frames_cycle = 0
        errors_bus = link.error_frames_bus
        for k in range(link.n_buses):
            errors_bus[k] = 0
        n = link.pump()
        startup = self.startup
        pending = startup.pending
        if pending:
            startup.advance(cycle)
        supervision = self.supervision
        supervision.check_bus(link.received)
        lost = supervision.check_nodes(cycle, now_ns, pending)
        axes = {}
        for name, ax in self._axis_list:
            axes[name] = ax.image(cycle)
        belt = self.belt.image()
        io = self.io.image()
        faults = tuple(link.faults)
        link.faults.clear()
        for node in self._node_list:
            node.tpdo_fresh = False
        error_frames = link.error_frames_cycle
        silent = supervision.silent_cycles
        health = _new_tuple(
            BusHealth,
            (
                not lost and not error_frames and silent == 0,
                n,
                link.error_frames_total,
                silent,
                tuple(lost),
            ),
        )
        return _new_tuple(FieldImage, (now_ns, cycle, axes, belt, io, health, faults))

    def write(self, cmd: FieldCommand, now_ns: int) -> None:
        """Send SYNC, then every RPDO (axes, I/O, belt drive on its divider), and the
        master heartbeat when due. Never blocks or raises.

        The first SYNC after slots without one (lost scans, or a skipped write) is
        preceded by each enabled axis's target for that SYNC (:meth:`AxisChannel.bridge`),
        so the drives do not take the target that was pending from before the gap.

        Axis targets are mm in axis coordinates; a target outside [min_mm, max_mm] is
        clamped and reported as a SOFT_LIMIT fault (once per excursion). While an axis
        is not operation enabled (or HALT is requested) its actual position is sent.
        """
        link = self.link
        link.now_ns = now_ns
        cycle = self.cycle
        belt = self.belt
        last_sync_ns = belt.sync_sent_ns
        belt.sync_sent_ns = now_ns
        belt.sync_due_ns = now_ns
        tx = self._tx
        emit = tx.append
        commands = cmd.axes
        for name, ax in self._axis_list:
            c = commands.get(name)
            if c is not None:
                ax.command = c
        if last_sync_ns:
            slots = (now_ns - last_sync_ns + self.period_ns // 2) // self.period_ns
            if slots >= 2:
                # The first SYNC after a gap: each axis's target for it goes first.
                for _name, ax in self._axis_list:
                    ax.bridge(slots, emit)
        emit((o.SYNC_COB_ID, b""))
        for _name, ax in self._axis_list:
            ax.write(cycle, emit)
        self.io.write(cmd.outputs, emit)
        if cmd.belt is not None:
            belt.command = cmd.belt
        if cycle % self._belt_every == 0:
            belt.write(emit)
        if now_ns - self._last_hb_tx_ns >= self._hb_period_ns:
            self._last_hb_tx_ns = now_ns
            emit(self._hb)
        link.send_batch(tx)
        tx.clear()
        startup = self.startup
        if startup.pending or startup.nmt_start:
            startup.send_pending(cycle)

    def skip_write(self, now_ns: int) -> None:
        """This cycle sends nothing: its outputs were computed for a slot that has
        passed (the scan was held up between its read and its write). Sent now, the
        drives would take setpoints behind where they went on along their last step;
        the next cycle counts the slots lost and bridges them (:meth:`write`). The belt
        image goes on from this slot, whose SYNC was due."""
        self.belt.sync_due_ns = now_ns
        for _name, ax in self._axis_list:
            ax.write_skipped()

    # --- helpers for the cell --------------------------------------------------------------

    def hold_command(
        self, image: FieldImage, request: DriveRequest = DriveRequest.ENABLE
    ) -> FieldCommand:
        """A command that keeps every axis where it is (its actual position)."""
        return FieldCommand(
            {n: AxisCommand(a.position_mm, request) for n, a in image.axes.items()},
            self.belt.command,
            Outputs(),
        )

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(self.axes)

    def emcy_text(self, code: int) -> str:
        """Readable text of an EMCY error code."""
        return emcy_text(code)


def axes_targets(image: FieldImage) -> Mapping[str, float]:
    """Actual axis positions of an image (mm, axis coordinates) by axis name."""
    return {n: a.position_mm for n, a in image.axes.items()}
