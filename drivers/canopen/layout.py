"""The CANopen network of a cell as the master lays it out, before any frame is sent.

:func:`load_nodes` reads every node's EDS, checks that it has the objects its role
needs (:data:`REQUIRED`, and the CSP or PV bit of 0x6502 where the EDS gives a
default) and lays out the PDOs the master maps (:data:`AXIS_RPDO` ...: at most one
RPDO and one TPDO per node, their codecs from the EDS types). :class:`Node` is one
node's record, shared by the start-up (:mod:`drivers.canopen.startup`), the
supervision (:mod:`drivers.canopen.supervision`), the channels
(:mod:`drivers.canopen.channels`) and the link (:mod:`drivers.canopen.link`).
:func:`estimate_bus_load` gives the worst-case load of the configured cyclic traffic.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Final

from mypy_extensions import mypyc_attr

from drivers.busload import frame_bits_worst
from drivers.canopen import objects as o
from drivers.canopen.eds import Eds, EdsError, ObjectInfo
from drivers.config import FieldbusSettings, NodeRole, NodeSettings, node_bus_index

US_PER_S: Final = 1_000_000
INTERPOLATION_MANTISSA_MAX: Final = 255
DECIMAL: Final = 10
PERIOD_EXPONENT_US: Final = -6
BUS_DEVICE: Final = "bus"
"""The device named by faults of the bus itself."""

AXIS_RPDO: Final = ((o.CONTROLWORD, 0), (o.TARGET_POSITION, 0))
AXIS_TPDO: Final = ((o.STATUSWORD, 0), (o.POSITION_ACTUAL_VALUE, 0))
BELT_RPDO: Final = ((o.CONTROLWORD, 0), (o.TARGET_VELOCITY, 0))
BELT_TPDO: Final = ((o.STATUSWORD, 0), (o.VELOCITY_ACTUAL_VALUE, 0))
ENCODER_TPDO: Final = ((o.ENCODER_POSITION_VALUE, 0),)
IO_TPDO: Final = ((o.DIGITAL_INPUTS_8, o.IO_FIRST_BLOCK),)
IO_RPDO: Final = (
    (o.DIGITAL_OUTPUTS_8, o.IO_FIRST_BLOCK),
    (o.DIGITAL_OUTPUTS_8, o.IO_SECOND_BLOCK),
)
"""Outputs 1-8 (lights, trigger, diverter, the first station's heads) and 9-16 (the
further stations' treatment heads)."""

REQUIRED: Final = {
    NodeRole.AXIS: (
        (o.CONTROLWORD, 0),
        (o.STATUSWORD, 0),
        (o.MODES_OF_OPERATION, 0),
        (o.POSITION_ACTUAL_VALUE, 0),
        (o.TARGET_POSITION, 0),
        (o.SUPPORTED_DRIVE_MODES, 0),
    ),
    NodeRole.BELT_DRIVE: (
        (o.CONTROLWORD, 0),
        (o.STATUSWORD, 0),
        (o.MODES_OF_OPERATION, 0),
        (o.VELOCITY_ACTUAL_VALUE, 0),
        (o.TARGET_VELOCITY, 0),
    ),
    NodeRole.ENCODER: ((o.ENCODER_POSITION_VALUE, 0),),
    NodeRole.IO: (
        (o.DIGITAL_INPUTS_8, o.IO_FIRST_BLOCK),
        (o.DIGITAL_OUTPUTS_8, o.IO_FIRST_BLOCK),
    ),
}
"""Objects a node of each role must have (checked in its EDS before start-up)."""

PDO_LAYOUT: Final[
    dict[NodeRole, tuple[tuple[tuple[int, int], ...] | None, tuple[tuple[int, int], ...] | None]]
] = {
    NodeRole.AXIS: (AXIS_RPDO, AXIS_TPDO),
    NodeRole.BELT_DRIVE: (BELT_RPDO, BELT_TPDO),
    NodeRole.ENCODER: (None, ENCODER_TPDO),
    NodeRole.IO: (IO_RPDO, IO_TPDO),
}
"""(RPDO, TPDO) mapping of each role; None: the role has no such PDO."""


@mypyc_attr(native_class=False)  # compiled: an exception stays a Python class
class StartupError(RuntimeError):
    """Start-up failed; names the node, its id and the object concerned."""

    def __init__(self, node: str, node_id: int, obj: str, reason: str) -> None:
        self.node = node
        self.node_id = node_id
        self.object = obj
        super().__init__(f"node {node} (id {node_id}) object {obj}: {reason}")


@dataclass(frozen=True)
class BusLoadEstimate:
    """Configured cyclic traffic and its worst-case load (bit stuffing, DOMAIN.md)."""

    bits_per_cycle: float
    frames_per_cycle: float
    period_us: int
    bitrate: int

    @property
    def load(self) -> float:
        return self.bits_per_cycle / (self.period_us / US_PER_S * self.bitrate)


@dataclass(slots=True)
class Pdo:
    """A PDO channel the master configures: number 0-3, COB-ID, mapping, period."""

    number: int
    cob_id: int
    entries: tuple[tuple[int, int], ...]
    codec: struct.Struct
    every: int


@dataclass(slots=True)
class Node:
    """One node: its settings and EDS, its PDOs, and what the master knows of it."""

    cfg: NodeSettings
    eds: Eds
    bus: int = 0
    """Its bus: the position in the cell's ``all_buses``."""
    last_hb_ns: int = -1
    nmt_state: int = -1
    booted: bool = False
    hb_lost: bool = False
    sdo_rx: list[bytes] = field(default_factory=list)
    tpdo: Pdo | None = None
    rpdo: Pdo | None = None
    tpdo_seen_cycle: int = 0
    tpdo_data: bytes = b""
    tpdo_fresh: bool = False
    tpdo_missing: bool = False
    tpdo_ok: bool = False
    """A TPDO of the mapped length arrived for the last SYNC (set by the supervision)."""
    tpdo_size: int = 0
    """Length of the mapped TPDO (bytes)."""
    tpdo_limit: int = 0
    """Cycles without the TPDO after which it is missing."""

    @property
    def name(self) -> str:
        return self.cfg.name

    @property
    def node_id(self) -> int:
        return self.cfg.node_id


def obj(index: int, sub: int) -> str:
    """``0xIIII:s``, as messages name an object."""
    return f"0x{index:04X}:{sub}"


def require(eds: Eds, node: NodeSettings, index: int, sub: int) -> ObjectInfo:
    """The EDS entry of ``index:sub``; StartupError if the EDS lacks it."""
    info = eds.info(index, sub)
    if info is None:
        raise StartupError(
            node.name, node.node_id, obj(index, sub), f"missing from the EDS {eds.path}"
        )
    return info


def struct_for(eds: Eds, entries: tuple[tuple[int, int], ...], node: NodeSettings) -> struct.Struct:
    """The codec of a PDO mapping ``entries`` (little endian, EDS types)."""
    codes = "<"
    for index, sub in entries:
        info = require(eds, node, index, sub)
        code = info.struct_code
        if code is None or not info.pdo_mappable:
            raise StartupError(
                node.name, node.node_id, obj(index, sub), "cannot be mapped to a PDO"
            )
        codes += code
    return struct.Struct(codes)


def eds_drive_modes(eds: Eds) -> int | None:
    """The default of 0x6502 (supported drive modes) in ``eds``; None if it has none."""
    info = eds.info(o.SUPPORTED_DRIVE_MODES, 0)
    if info is None or not isinstance(info.default, int):
        return None
    return int(info.default)


def check_mode(node: Node, mode: o.OperationMode, value: int, where: str) -> None:
    """StartupError unless ``value`` (0x6502 from ``where``) has the bit of ``mode``."""
    if not value >> o.SUPPORTED_MODE_BIT[mode] & 1:
        raise StartupError(
            node.name,
            node.node_id,
            obj(o.SUPPORTED_DRIVE_MODES, 0),
            f"{where} does not support {mode.name} (supported drive modes 0x{value:08X},"
            f" bit {o.SUPPORTED_MODE_BIT[mode]} clear)",
        )


def check_eds(nodes: dict[str, Node]) -> None:
    """Every node's EDS has its role's objects and, where it says, its role's mode."""
    for node in nodes.values():
        for index, sub in REQUIRED[node.cfg.role]:
            require(node.eds, node.cfg, index, sub)
        modes = eds_drive_modes(node.eds)
        if modes is None:
            continue  # no default in the EDS: start-up asks the device
        if node.cfg.role is NodeRole.AXIS:
            check_mode(node, o.OperationMode.CYCLIC_SYNC_POSITION, modes, "EDS")
        elif node.cfg.role is NodeRole.BELT_DRIVE:
            check_mode(node, o.OperationMode.PROFILE_VELOCITY, modes, "EDS")


def lay_out_pdos(cell: FieldbusSettings, nodes: dict[str, Node]) -> None:
    """Give every node the PDOs of its role (number 0, default COB-IDs)."""
    for node in nodes.values():
        rx, tx = PDO_LAYOUT[node.cfg.role]
        every = cell.belt.drive_pdo_every_cycles if node.cfg.role is NodeRole.BELT_DRIVE else 1
        nid = node.node_id
        if rx is not None:
            node.rpdo = Pdo(0, o.RPDO_BASES[0] + nid, rx, struct_for(node.eds, rx, node.cfg), every)
        if tx is not None:
            node.tpdo = Pdo(0, o.TPDO_BASES[0] + nid, tx, struct_for(node.eds, tx, node.cfg), every)
            node.tpdo_size = node.tpdo.codec.size
            node.tpdo_limit = cell.master.tpdo_missing_cycles * every


def load_nodes(cell: FieldbusSettings) -> dict[str, Node]:
    """Every node of ``cell`` by name, its EDS read and checked and its PDOs laid out.

    Raises:
        StartupError: an EDS cannot be read or lacks an object its role needs.
    """
    nodes: dict[str, Node] = {}
    for n in cell.nodes:
        try:
            eds = Eds(cell.resolve(n.eds), n.node_id)
        except EdsError as exc:
            raise StartupError(n.name, n.node_id, "EDS", str(exc)) from exc
        nodes[n.name] = Node(n, eds, node_bus_index(cell, n))
    check_eds(nodes)
    lay_out_pdos(cell, nodes)
    return nodes


def interpolation_period(period_us: int) -> tuple[int, int]:
    """0x60C2 (mantissa, exponent of 10) for a period in us: 2000 us -> (2, -3)."""
    mantissa, exponent = period_us, PERIOD_EXPONENT_US
    while mantissa % DECIMAL == 0 and mantissa > 0:
        mantissa //= DECIMAL
        exponent += 1
    if mantissa > INTERPOLATION_MANTISSA_MAX:
        raise ValueError(f"period {period_us} us cannot be written as 0x60C2 mantissa/exponent")
    return mantissa, exponent


def estimate_bus_load(cell: FieldbusSettings, bus: int = 0) -> BusLoadEstimate:
    """Worst-case load of the configured cyclic traffic (SYNC, PDOs, heartbeats) on the
    ``bus``-th bus of ``cell.all_buses``: its nodes' PDOs and heartbeats, its SYNC and
    the master's heartbeat on it, at its bit rate."""
    period_us = cell.cycle.period_us
    nodes = [n for n in cell.nodes if node_bus_index(cell, n) == bus]
    dlc = {
        NodeRole.AXIS: ((6, 1), (6, 1)),
        NodeRole.BELT_DRIVE: (
            (6, cell.belt.drive_pdo_every_cycles),
            (6, cell.belt.drive_pdo_every_cycles),
        ),
        NodeRole.ENCODER: ((4, 1),),
        NodeRole.IO: ((1, 1), (1, 1)),
    }
    bits = float(frame_bits_worst(0))
    frames = 1.0
    for node in nodes:
        for length, every in dlc[node.role]:
            bits += frame_bits_worst(length) / every
            frames += 1.0 / every
    cycles_per_slave_hb = cell.master.slave_heartbeat_ms * 1000 / period_us
    cycles_per_master_hb = cell.master.heartbeat_ms * 1000 / period_us
    hb = frame_bits_worst(1)
    bits += len(nodes) * hb / cycles_per_slave_hb + hb / cycles_per_master_hb
    frames += len(nodes) / cycles_per_slave_hb + 1 / cycles_per_master_hb
    return BusLoadEstimate(bits, frames, period_us, cell.all_buses[bus].bitrate)


def estimate_bus_loads(cell: FieldbusSettings) -> list[BusLoadEstimate]:
    """:func:`estimate_bus_load` of every bus of the cell, in the order of ``all_buses``."""
    return [estimate_bus_load(cell, k) for k in range(len(cell.all_buses))]
