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

Neither call blocks, raises or performs SDO: every problem becomes a
:class:`~drivers.canopen.image.Fault` in the next image.

Timing of CSP: the RPDO sent in cycle n is actuated by the drive at SYNC n+1 and
reached at SYNC n+2; its TPDO is read in cycle n+3. The following error compares the
actual position with the demand sent :data:`CSP_DEAD_CYCLES` cycles earlier (the
smallest of the errors against the demands one cycle either side, so a TPDO that
arrives one cycle early or late does not count as an error).
"""

from __future__ import annotations

import logging
import math
import struct
from collections import deque
from collections.abc import Callable, Generator, Mapping
from dataclasses import dataclass, field
from typing import Final, TypeVar, cast

import can
from mypy_extensions import mypyc_attr

from drivers.bus import TraceRecorder
from drivers.busload import LOAD_REFUSE, LOAD_WARN, frame_bits_worst
from drivers.canopen import objects as o
from drivers.canopen.cia402 import DriveRequest, DriveState, decode_statusword, next_controlword
from drivers.canopen.eds import Eds, EdsError, ObjectInfo
from drivers.canopen.emcy import decode_emcy, emcy_text
from drivers.canopen.image import (
    AxisCommand,
    AxisImage,
    BeltCommand,
    BeltImage,
    BusHealth,
    Fault,
    FaultKind,
    FieldCommand,
    FieldImage,
    IoImage,
    Outputs,
)
from drivers.canopen.sdo import (
    SdoError,
    abort_text,
    download_request,
    parse_response,
    segment_upload_request,
    upload_request,
)
from drivers.config import AxisSettings, FieldbusSettings, NodeRole, NodeSettings
from drivers.lockstep import Frame, LockstepBus
from drivers.units import NS_PER_MS, NS_PER_S, NS_PER_US, counts_to_mm, mm_to_counts

US_PER_S: Final = 1_000_000
CSP_DEAD_CYCLES: Final = 3
"""Cycles from writing a CSP setpoint to reading the position that reached it."""
DEMAND_RING: Final = 16
BELT_VELOCITY_WINDOW: Final = 8
"""Cycles the belt velocity is averaged over."""
BOOT_LISTEN_S: Final = 0.1
"""Listen this long for boot-up messages before resetting silent nodes' communication."""
SDO_POLL_S: Final = 0.0005
MODE_DISPLAY_TIMEOUT_S: Final = 0.5
"""How long start-up waits for 0x6061 (modes of operation display) to show the mode
written to 0x6060 (drives switch modes within a few cycles)."""
INT8_SIGN: Final = 0x80
INT8_RANGE: Final = 0x100
FAULT_CODE_PDO_TIMEOUT: Final = 0x8250
FAULT_CODE_BUS: Final = 0x8100
FAULT_CODE_NODE_RESET: Final = 0x8140
INTERPOLATION_MANTISSA_MAX: Final = 255
DECIMAL: Final = 10
PERIOD_EXPONENT_US: Final = -6
BUS_DEVICE: Final = "bus"

AXIS_RPDO: Final = ((o.CONTROLWORD, 0), (o.TARGET_POSITION, 0))
AXIS_TPDO: Final = ((o.STATUSWORD, 0), (o.POSITION_ACTUAL_VALUE, 0))
BELT_RPDO: Final = ((o.CONTROLWORD, 0), (o.TARGET_VELOCITY, 0))
BELT_TPDO: Final = ((o.STATUSWORD, 0), (o.VELOCITY_ACTUAL_VALUE, 0))
ENCODER_TPDO: Final = ((o.ENCODER_POSITION_VALUE, 0),)
IO_TPDO: Final = ((o.DIGITAL_INPUTS_8, o.IO_FIRST_BLOCK),)
IO_RPDO: Final = ((o.DIGITAL_OUTPUTS_8, o.IO_FIRST_BLOCK),)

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

NowFn = Callable[[], int]
WaitFn = Callable[[float], None]

_ENC_MODULUS: Final = o.ENCODER_COUNT_MODULUS
_ENC_MASK: Final = o.ENCODER_COUNT_MODULUS - 1
_ENC_HALF: Final = o.ENCODER_COUNT_MODULUS >> 1
_ENC_HISTORY: Final = BELT_VELOCITY_WINDOW + 1
"""Length of the encoder history rings."""
_new_tuple = tuple.__new__
"""Builds the cyclic image's named tuples without their Python-level ``__new__``."""
_OPERATION_ENABLED: Final = DriveState.OPERATION_ENABLED
_FAULT: Final = DriveState.FAULT
_FAULT_REACTION_ACTIVE: Final = DriveState.FAULT_REACTION_ACTIVE
_ENABLE: Final = DriveRequest.ENABLE
_HALT: Final = DriveRequest.HALT


@mypyc_attr(native_class=False)  # compiled: an exception stays a Python class
class StartupError(RuntimeError):
    """Start-up failed; names the node, its id and the object concerned."""

    def __init__(self, node: str, node_id: int, obj: str, reason: str) -> None:
        self.node = node
        self.node_id = node_id
        self.object = obj
        super().__init__(f"node {node} (id {node_id}) object {obj}: {reason}")


@dataclass(frozen=True)
class NodeReport:
    """What start-up learned about one node."""

    name: str
    node_id: int
    role: NodeRole
    eds: str
    vendor_id: int
    product_code: int
    revision: int
    serial: int
    device_type: int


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


@dataclass(frozen=True)
class StartupReport:
    """Result of :meth:`CellMaster.start_up`."""

    nodes: tuple[NodeReport, ...]
    bus_load: BusLoadEstimate
    warnings: tuple[str, ...]
    started_ns: int
    finished_ns: int
    sdo_transfers: int


@dataclass(slots=True)
class _Pdo:
    """A PDO channel the master configures: number 0-3, COB-ID, mapping, period."""

    number: int
    cob_id: int
    entries: tuple[tuple[int, int], ...]
    codec: struct.Struct
    every: int


@dataclass(slots=True)
class _Node:
    cfg: NodeSettings
    eds: Eds
    last_hb_ns: int = -1
    nmt_state: int = -1
    booted: bool = False
    hb_lost: bool = False
    sdo_rx: list[bytes] = field(default_factory=list)
    tpdo: _Pdo | None = None
    rpdo: _Pdo | None = None
    tpdo_seen_cycle: int = 0
    tpdo_data: bytes = b""
    tpdo_fresh: bool = False
    tpdo_missing: bool = False
    tpdo_ok: bool = False
    """A TPDO of the mapped length arrived for the last SYNC (set by :meth:`CellMaster.read`)."""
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


@dataclass(slots=True)
class _Axis:
    name: str
    cfg: AxisSettings
    node: _Node
    msg: can.Message
    min_counts: int
    max_counts: int
    fe_window_counts: float
    statusword: int = 0
    state: DriveState = DriveState.UNKNOWN
    position: int = 0
    prev_position: int = 0
    prev_cycle: int = 0
    have_position: bool = False
    velocity_mm_s: float = 0.0
    controlword: int = 0
    command: AxisCommand = field(default_factory=lambda: AxisCommand(0.0, DriveRequest.DISABLE))
    demand: list[int] = field(default_factory=lambda: [0] * DEMAND_RING)
    enabled_cycles: int = 0
    fe_active: bool = False
    limit_active: bool = False
    fault_seen: bool = False
    following_error_mm: float = 0.0
    demand_mm: float = 0.0
    decoded_sw: int = -1
    """The statusword ``state`` was decoded from (-1: none yet)."""
    cw_memo: tuple[DriveState, DriveRequest, int, int] | None = None
    """Last (state, request, previous controlword) -> controlword of the axis."""


@dataclass
class _Reconfig:
    """The re-configuration of one node that reset, one SDO exchange per cycle."""

    node: _Node
    steps: Generator[bytes, bytes | None, NodeReport]
    request: bytes | None = None
    """The next request, sent by the next :meth:`CellMaster.write`."""
    sent_cycle: int = -1
    """Cycle the outstanding request went out (-1: none outstanding)."""
    warnings: list[str] = field(default_factory=list)


MAX_LATE_TPDO_CYCLES: Final = 4
"""How many cycles late a TPDO may be and still be compared with its own demand."""
_SW_FOLLOWING_ERROR: Final = int(o.Statusword.FOLLOWING_ERROR)
LOST_CYCLE_GAP: Final = 1.5
"""Time between two reads, in periods, beyond which cycles count as lost."""


log = logging.getLogger(__name__)

_T = TypeVar("_T")
SdoSteps = Generator[bytes, "bytes | None", _T]
"""A sequence of SDO exchanges: yields each request, is sent its answer (None: timed
out), returns its result. Run blocking at start-up, one exchange per cycle later."""


def _struct_for(
    eds: Eds, entries: tuple[tuple[int, int], ...], node: NodeSettings
) -> struct.Struct:
    codes = "<"
    for index, sub in entries:
        info = _require(eds, node, index, sub)
        code = info.struct_code
        if code is None or not info.pdo_mappable:
            raise StartupError(
                node.name, node.node_id, _obj(index, sub), "cannot be mapped to a PDO"
            )
        codes += code
    return struct.Struct(codes)


def _eds_drive_modes(eds: Eds) -> int | None:
    """The default of 0x6502 (supported drive modes) in ``eds``; None if it has none."""
    info = eds.info(o.SUPPORTED_DRIVE_MODES, 0)
    if info is None or not isinstance(info.default, int):
        return None
    return int(info.default)


def _obj(index: int, sub: int) -> str:
    return f"0x{index:04X}:{sub}"


def _require(eds: Eds, node: NodeSettings, index: int, sub: int) -> ObjectInfo:
    info = eds.info(index, sub)
    if info is None:
        raise StartupError(
            node.name, node.node_id, _obj(index, sub), f"missing from the EDS {eds.path}"
        )
    return info


def interpolation_period(period_us: int) -> tuple[int, int]:
    """0x60C2 (mantissa, exponent of 10) for a period in us: 2000 us -> (2, -3)."""
    mantissa, exponent = period_us, PERIOD_EXPONENT_US
    while mantissa % DECIMAL == 0 and mantissa > 0:
        mantissa //= DECIMAL
        exponent += 1
    if mantissa > INTERPOLATION_MANTISSA_MAX:
        raise ValueError(f"period {period_us} us cannot be written as 0x60C2 mantissa/exponent")
    return mantissa, exponent


def estimate_bus_load(cell: FieldbusSettings) -> BusLoadEstimate:
    """Worst-case load of the configured cyclic traffic (SYNC, PDOs, heartbeats)."""
    period_us = cell.cycle.period_us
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
    for node in cell.nodes:
        for length, every in dlc[node.role]:
            bits += frame_bits_worst(length) / every
            frames += 1.0 / every
    cycles_per_slave_hb = cell.master.slave_heartbeat_ms * 1000 / period_us
    cycles_per_master_hb = cell.master.heartbeat_ms * 1000 / period_us
    hb = frame_bits_worst(1)
    bits += len(cell.nodes) * hb / cycles_per_slave_hb + hb / cycles_per_master_hb
    frames += len(cell.nodes) / cycles_per_slave_hb + 1 / cycles_per_master_hb
    return BusLoadEstimate(bits, frames, period_us, cell.bus.bitrate)


class CellMaster:
    """CANopen master of one cell.

    Args:
        cell: the machine (``config/cell.yaml``).
        bus: an open python-can bus (see :func:`drivers.bus.open_bus`); the master is
            its only user from construction on.
        trace: records every frame sent and received, timestamped with the times
            given to the master.

    Raises:
        StartupError: an EDS lacks an object its role needs (e.g. no 0x607A, or a
            default of 0x6502 without the CSP bit for an axis); the message names node
            and object. An EDS whose 0x6502 has no default is accepted: start-up asks
            the device (SDO upload of 0x6502).
    """

    def __init__(
        self,
        cell: FieldbusSettings,
        bus: can.BusABC,
        *,
        trace: TraceRecorder | None = None,
        dead_cycles: int = CSP_DEAD_CYCLES,
    ) -> None:
        self.cell = cell
        self.bus = bus
        self.trace = trace
        self.dead_cycles = dead_cycles
        self.period_ns = cell.cycle.period_us * NS_PER_US
        self.cycle = 0
        self._now_ns = 0
        self.nodes: dict[str, _Node] = {}
        self._by_id: dict[int, _Node] = {}
        for n in cell.nodes:
            try:
                eds = Eds(cell.resolve(n.eds), n.node_id)
            except EdsError as exc:
                raise StartupError(n.name, n.node_id, "EDS", str(exc)) from exc
            node = _Node(n, eds)
            self.nodes[n.name] = node
            self._by_id[n.node_id] = node
        self._check_eds()
        self._build_pdos()
        self._node_list = list(self.nodes.values())
        self._axis_list = list(self._axes.items())
        for node in self._node_list:
            if node.tpdo is not None:
                node.tpdo_size = node.tpdo.codec.size
                node.tpdo_limit = cell.master.tpdo_missing_cycles * node.tpdo.every
        self._faults: list[Fault] = []
        self._rx_frames = 0
        self._silent_cycles = 0
        self._silent_reported = False
        self._error_frames_total = 0
        self._error_frames_cycle = 0
        self._operational = False
        self._reconfig: dict[str, _Reconfig] = {}
        self._nmt_start: list[int] = []
        self._enc_resync = False
        self._last_hb_tx_ns = -(1 << 62)
        self._sync = can.Message(arbitration_id=o.SYNC_COB_ID, data=b"", is_extended_id=False)
        self._hb_data = bytes([o.NmtState.OPERATIONAL])
        self._hb = can.Message(
            arbitration_id=o.HEARTBEAT_BASE + cell.master.node_id,
            data=self._hb_data,
            is_extended_id=False,
        )
        self._sdo_count = 0
        self._consumer_ns = int(
            cell.master.consumer_factor * cell.master.slave_heartbeat_ms * NS_PER_MS
        )
        self._dispatch: dict[int, Callable[[_Node, bytes], None]] = {}
        self._dispatch_node: dict[int, _Node] = {}
        for node in self.nodes.values():
            nid = node.node_id
            self._route(o.HEARTBEAT_BASE + nid, node, self._on_heartbeat)
            self._route(o.EMCY_BASE + nid, node, self._on_emcy)
            self._route(o.SDO_TX_BASE + nid, node, self._on_sdo)
            if node.tpdo is not None:
                self._route(node.tpdo.cob_id, node, self._on_tpdo)
        self._tpdo_by_cob = {
            cob: self._dispatch_node[cob]
            for cob, handler in self._dispatch.items()
            if handler == self._on_tpdo
        }
        # In lockstep the master shares the process with the hub: it sends and reads
        # frames as (id, data) without building a can.Message for each.
        self._fast_send: Callable[[int, bytes], None] | None = None
        self._fast_send_all: Callable[[list[tuple[int, bytes]]], None] | None = None
        self._fast_queue: deque[Frame] | None = None
        self._tx: list[tuple[int, bytes]] = []
        """Lockstep: the frames of this :meth:`write`, sent (and traced) at its end."""
        self._cyclic_msgs = {
            m.arbitration_id: m
            for m in (
                self._sync,
                self._hb,
                self._belt_msg,
                self._io_msg,
                *(ax.msg for ax in self._axes.values()),
            )
        }
        self._emit: Callable[[tuple[int, bytes]], None] = self._send_cyclic
        """How :meth:`write` sends ``(cob, data)``: at once, or queued in lockstep."""
        if isinstance(bus, LockstepBus):
            self._fast_send = bus.sender()
            self._fast_send_all = bus.batch_sender()
            self._fast_queue = bus.queue
            self._emit = self._tx.append

    # --- construction ---------------------------------------------------------------------

    def _route(self, cob: int, node: _Node, handler: Callable[[_Node, bytes], None]) -> None:
        self._dispatch[cob] = handler
        self._dispatch_node[cob] = node

    def _check_eds(self) -> None:
        for node in self.nodes.values():
            for index, sub in REQUIRED[node.cfg.role]:
                _require(node.eds, node.cfg, index, sub)
            modes = _eds_drive_modes(node.eds)
            if modes is None:
                continue  # no default in the EDS: start-up asks the device
            if node.cfg.role is NodeRole.AXIS:
                self._check_mode(node, o.OperationMode.CYCLIC_SYNC_POSITION, modes, "EDS")
            elif node.cfg.role is NodeRole.BELT_DRIVE:
                self._check_mode(node, o.OperationMode.PROFILE_VELOCITY, modes, "EDS")

    def _check_mode(self, node: _Node, mode: o.OperationMode, value: int, where: str) -> None:
        if not value >> o.SUPPORTED_MODE_BIT[mode] & 1:
            raise StartupError(
                node.name,
                node.node_id,
                _obj(o.SUPPORTED_DRIVE_MODES, 0),
                f"{where} does not support {mode.name} (supported drive modes 0x{value:08X},"
                f" bit {o.SUPPORTED_MODE_BIT[mode]} clear)",
            )

    def _build_pdos(self) -> None:
        cell = self.cell
        self._axes: dict[str, _Axis] = {}
        roles: dict[NodeRole, tuple[tuple[tuple[int, int], ...] | None, ...]] = {
            NodeRole.AXIS: (AXIS_RPDO, AXIS_TPDO),
            NodeRole.BELT_DRIVE: (BELT_RPDO, BELT_TPDO),
            NodeRole.ENCODER: (None, ENCODER_TPDO),
            NodeRole.IO: (IO_RPDO, IO_TPDO),
        }
        for node in self.nodes.values():
            rx, tx = roles[node.cfg.role]
            every = cell.belt.drive_pdo_every_cycles if node.cfg.role is NodeRole.BELT_DRIVE else 1
            nid = node.node_id
            if rx is not None:
                node.rpdo = _Pdo(
                    0, o.RPDO_BASES[0] + nid, rx, _struct_for(node.eds, rx, node.cfg), every
                )
            if tx is not None:
                node.tpdo = _Pdo(
                    0, o.TPDO_BASES[0] + nid, tx, _struct_for(node.eds, tx, node.cfg), every
                )
        for axis_name, acfg in cell.axes.items():
            node = self.nodes[acfg.node]
            assert node.rpdo is not None
            msg = can.Message(
                arbitration_id=node.rpdo.cob_id,
                data=bytearray(node.rpdo.codec.size),
                is_extended_id=False,
            )
            cpm = acfg.counts_per_mm
            self._axes[axis_name] = _Axis(
                axis_name,
                acfg,
                node,
                msg,
                min_counts=mm_to_counts(acfg.min_mm, cpm),
                max_counts=mm_to_counts(acfg.max_mm, cpm),
                fe_window_counts=acfg.following_error_window_mm * cpm,
            )
        self._belt_node = self.nodes[cell.belt.drive]
        self._enc_node = self.nodes[cell.belt.encoder]
        self._io_node = self.nodes[cell.io.node]
        assert self._belt_node.rpdo is not None and self._io_node.rpdo is not None
        self._belt_msg = can.Message(
            arbitration_id=self._belt_node.rpdo.cob_id,
            data=bytearray(self._belt_node.rpdo.codec.size),
            is_extended_id=False,
        )
        self._io_msg = can.Message(
            arbitration_id=self._io_node.rpdo.cob_id,
            data=bytearray(self._io_node.rpdo.codec.size),
            is_extended_id=False,
        )
        self._belt_cw = 0
        self._belt_cmd = BeltCommand(0.0, DriveRequest.DISABLE)
        self._belt_state = DriveState.UNKNOWN
        self._belt_sw = 0
        self._belt_velocity_mm_s = 0.0
        self._belt_limit_active = False
        self._belt_fault_seen = False
        self._enc_raw = 0
        self._enc_unwrapped = 0
        self._enc_origin: int | None = None
        self._enc_cycle = 0
        self._enc_sync_ns = 0
        self._sync_sent_ns = 0
        """Time of the last SYNC sent: the TPDOs read next answer it (ns)."""
        self._enc_history = [0] * (BELT_VELOCITY_WINDOW + 1)
        self._enc_history_cycle = [0] * (BELT_VELOCITY_WINDOW + 1)
        self._enc_samples = 0
        self._enc_still_cycles = 0
        self._enc_frozen_active = False
        self._inputs = 0
        out = cell.io.outputs
        self._out_bits = (
            1 << out.camera_trigger,
            1 << out.laser,
            1 << out.led,
            1 << out.raking_led,
            1 << out.water_jet,
            1 << out.spindle,
            1 << out.diverter if out.diverter is not None else 0,
        )

    # --- bus primitives -------------------------------------------------------------------

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self._fault(
                BUS_DEVICE, 0, FAULT_CODE_BUS, 0.0, f"send failed: {exc}", FaultKind.BUS_ERROR
            )
            return
        if self.trace is not None:
            self.trace.record(msg, self._now_ns, rx=False)

    def _send_raw(self, cob: int, data: bytes) -> None:
        fast = self._fast_send
        if fast is not None:
            data = bytes(data)
            fast(cob, data)
            if self.trace is not None:
                self.trace.record_data(cob, data, self._now_ns, rx=False)
            return
        self._send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

    def _send_frame(self, msg: can.Message, data: bytes) -> None:
        """Send the preallocated classical frame ``msg`` with ``data`` (its length)."""
        msg.data[:] = data
        self._send(msg)

    def _send_cyclic(self, frame: tuple[int, bytes]) -> None:
        """:attr:`_emit` on a real bus: send ``(cob, data)`` in its preallocated frame."""
        self._send_frame(self._cyclic_msgs[frame[0]], frame[1])

    def _fault(
        self, device: str, node_id: int, code: int, value: float, text: str, kind: FaultKind
    ) -> None:
        self._faults.append(Fault(device, node_id, code, float(value), text, kind))

    def _pump(self) -> int:
        """Receive and dispatch everything queued; returns the number of frames."""
        queue = self._fast_queue
        if queue is None:
            return self._pump_bus()
        n = 0
        trace = self.trace
        tpdo_nodes = self._tpdo_by_cob
        dispatch = self._dispatch
        nodes = self._dispatch_node
        while queue:
            # Take what is queued (handlers send nothing, so nothing arrives meanwhile);
            # the trace records the batch in one call.
            frames = list(queue)
            queue.clear()
            n += len(frames)
            if trace is not None:
                trace.record_frames(frames, self._now_ns, True)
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
        return n

    def _dispatch_message(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._error_frames_cycle += 1
            self._error_frames_total += 1
            return
        if msg.is_extended_id or msg.is_remote_frame:
            return  # not a frame of this cell's CANopen network (11-bit data frames)
        handler = self._dispatch.get(msg.arbitration_id)
        if handler is not None:
            handler(self._dispatch_node[msg.arbitration_id], bytes(msg.data))

    def _pump_bus(self) -> int:
        n = 0
        bus = self.bus
        dispatch = self._dispatch
        nodes = self._dispatch_node
        trace = self.trace
        while True:
            try:
                msg = bus.recv(0.0)
            except (can.CanError, OSError) as exc:
                self._fault(
                    BUS_DEVICE,
                    0,
                    FAULT_CODE_BUS,
                    0.0,
                    f"receive failed: {exc}",
                    FaultKind.BUS_ERROR,
                )
                break
            if msg is None:
                break
            n += 1
            if trace is not None:
                trace.record(msg, self._now_ns, rx=True)
            if msg.is_error_frame:
                self._error_frames_cycle += 1
                self._error_frames_total += 1
                continue
            if msg.is_extended_id or msg.is_remote_frame:
                continue  # not a frame of this cell's CANopen network
            handler = dispatch.get(msg.arbitration_id)
            if handler is not None:
                handler(nodes[msg.arbitration_id], bytes(msg.data))
        return n

    def _on_heartbeat(self, node: _Node, data: bytes) -> None:
        if not data:
            return
        state = data[0] & o.NMT_STATE_TOGGLE_MASK
        node.last_hb_ns = self._now_ns
        if state == o.NmtState.BOOT_UP:
            node.booted = True
            if self._operational:
                self._fault(
                    node.name,
                    node.node_id,
                    FAULT_CODE_NODE_RESET,
                    0.0,
                    "unexpected boot-up: the node reset and lost its configuration",
                    FaultKind.NODE_RESET,
                )
                self._begin_reconfig(node)
        node.nmt_state = state
        if node.hb_lost:
            node.hb_lost = False

    # --- re-configuration of a node that reset (while cyclic) ------------------------------

    @property
    def reconfiguring(self) -> tuple[str, ...]:
        """Nodes being configured again after they reset (their TPDOs are missing)."""
        return tuple(self._reconfig)

    def _begin_reconfig(self, node: _Node) -> None:
        """Configure ``node`` again as at start-up, one SDO exchange per cycle, then
        start it (the boot-slave process of a CANopen manager). Nothing moves
        meanwhile: the node's TPDOs are missing, so the cell is in FAULT."""
        warnings: list[str] = []
        rec = _Reconfig(node, self._configure_g(node, warnings), warnings=warnings)
        self._reconfig[node.name] = rec
        log.warning("node %s (%d) reset: configuring it again", node.name, node.node_id)
        self._step_reconfig(rec, None, first=True)

    def _step_reconfig(self, rec: _Reconfig, answer: bytes | None, first: bool = False) -> None:
        node = rec.node
        rec.sent_cycle = -1
        try:
            rec.request = next(rec.steps) if first else rec.steps.send(answer)
        except StopIteration:
            del self._reconfig[node.name]
            self._restart_cyclic(node)
            log.warning(
                "node %s (%d) configured again%s",
                node.name,
                node.node_id,
                f" ({'; '.join(rec.warnings)})" if rec.warnings else "",
            )
        except (StartupError, SdoError, EdsError) as exc:
            del self._reconfig[node.name]
            self._fault(
                node.name,
                node.node_id,
                FAULT_CODE_NODE_RESET,
                0.0,
                f"configuring the node again after its reset failed: {exc}",
                FaultKind.NODE_RESET,
            )

    def _advance_reconfig(self, cycle: int) -> None:
        """Feed each outstanding answer (or its timeout) to its sequence (in read)."""
        timeout = max(1, round(self.cell.master.sdo_timeout_s * NS_PER_S / self.period_ns))
        for rec in list(self._reconfig.values()):
            if rec.sent_cycle < 0:
                continue
            node = rec.node
            if node.sdo_rx:
                self._step_reconfig(rec, node.sdo_rx.pop(0))
            elif cycle - rec.sent_cycle > timeout:
                self._step_reconfig(rec, None)

    def _send_reconfig(self, cycle: int) -> None:
        """Send each sequence's next request (in write, after the cyclic frames)."""
        for rec in self._reconfig.values():
            if rec.request is not None and rec.sent_cycle < 0:
                rec.node.sdo_rx.clear()
                self._send_raw(o.SDO_RX_BASE + rec.node.node_id, rec.request)
                self._sdo_count += 1
                rec.request = None
                rec.sent_cycle = cycle
        while self._nmt_start:
            self._send_raw(o.NMT_COB_ID, bytes([o.NmtCommand.START, self._nmt_start.pop(0)]))

    def _restart_cyclic(self, node: _Node) -> None:
        """The node is configured: start it and supervise it from scratch."""
        self._nmt_start.append(node.node_id)
        node.tpdo_seen_cycle = self.cycle
        node.tpdo_fresh = False
        for ax in self._axes.values():
            if ax.node is node:
                ax.have_position = False
                ax.enabled_cycles = 0
                ax.fault_seen = False
                ax.command = AxisCommand(0.0, DriveRequest.DISABLE)
        if node is self._enc_node:
            self._enc_resync = True

    def _on_emcy(self, node: _Node, data: bytes) -> None:
        e = decode_emcy(node.node_id, data)
        if e.code == o.EMCY_ERROR_RESET:
            return
        self._fault(
            node.name,
            node.node_id,
            e.code,
            float(e.register),
            f"EMCY {e.text} (error register 0x{e.register:02X})",
            FaultKind.EMCY,
        )

    def _on_sdo(self, node: _Node, data: bytes) -> None:
        node.sdo_rx.append(bytes(data))

    def _on_tpdo(self, node: _Node, data: bytes) -> None:
        node.tpdo_data = data
        node.tpdo_fresh = True

    # --- start-up -------------------------------------------------------------------------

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
        started = now_ns_fn()
        self._operational = False
        warnings: list[str] = []
        estimate = estimate_bus_load(self.cell)
        if estimate.load > LOAD_REFUSE:
            raise StartupError(
                BUS_DEVICE,
                0,
                "bus",
                f"estimated worst-case bus load {estimate.load:.0%} exceeds {LOAD_REFUSE:.0%}"
                f" ({estimate.bits_per_cycle:.0f} bits per {estimate.period_us} us"
                f" at {estimate.bitrate} bit/s)",
            )
        if estimate.load > LOAD_WARN:
            warnings.append(
                f"estimated worst-case bus load {estimate.load:.0%} above {LOAD_WARN:.0%}"
            )
        self._wait_boot(now_ns_fn, wait_fn)
        reports = []
        for node in self.nodes.values():
            reports.append(
                self._run_blocking(node, self._configure_g(node, warnings), now_ns_fn, wait_fn)
            )
        for node in self.nodes.values():
            self._nmt(o.NmtCommand.START, node.node_id, now_ns_fn)
        deadline = now_ns_fn() + int(self.cell.master.boot_timeout_s * NS_PER_S)
        while True:
            self._now_ns = now_ns_fn()
            self._pump()
            pending = [n for n in self.nodes.values() if n.nmt_state != o.NmtState.OPERATIONAL]
            if not pending:
                break
            if self._now_ns > deadline:
                n = pending[0]
                raise StartupError(
                    n.name,
                    n.node_id,
                    f"heartbeat 0x{o.HEARTBEAT_BASE + n.node_id:03X}",
                    "no OPERATIONAL heartbeat after NMT start",
                )
            wait_fn(SDO_POLL_S)
        self._start_cyclic()
        return StartupReport(
            tuple(reports), estimate, tuple(warnings), started, now_ns_fn(), self._sdo_count
        )

    def _start_cyclic(self) -> None:
        self._operational = True
        self._faults.clear()
        now = self._now_ns
        for node in self.nodes.values():
            node.tpdo_seen_cycle = self.cycle
            node.tpdo_fresh = False
            node.tpdo_missing = False
            node.hb_lost = False
            node.last_hb_ns = max(node.last_hb_ns, now)
        self._silent_cycles = 0
        self._silent_reported = False
        for ax in self._axes.values():
            ax.have_position = False
            ax.enabled_cycles = 0
            ax.command = AxisCommand(0.0, DriveRequest.DISABLE)
            ax.fault_seen = False
        self._enc_origin = None
        self._enc_samples = 0
        self._belt_fault_seen = False

    def _nmt(self, cmd: o.NmtCommand, node_id: int, now_ns_fn: NowFn) -> None:
        self._now_ns = now_ns_fn()
        self._send_raw(o.NMT_COB_ID, bytes([cmd, node_id]))

    def _wait_boot(self, now_ns_fn: NowFn, wait_fn: WaitFn) -> None:
        for node in self.nodes.values():
            node.booted = False
            node.nmt_state = -1
        t0 = now_ns_fn()
        listen_end = t0 + int(BOOT_LISTEN_S * NS_PER_S)
        deadline = t0 + int(self.cell.master.boot_timeout_s * NS_PER_S)
        reset_sent = False
        while True:
            self._now_ns = now_ns_fn()
            self._pump()
            pending = [n for n in self.nodes.values() if not n.booted]
            if not pending:
                return
            if not reset_sent and self._now_ns >= listen_end:
                for n in pending:
                    self._nmt(o.NmtCommand.RESET_COMMUNICATION, n.node_id, now_ns_fn)
                reset_sent = True
            if self._now_ns > deadline:
                n = pending[0]
                raise StartupError(
                    n.name,
                    n.node_id,
                    f"boot-up 0x{o.HEARTBEAT_BASE + n.node_id:03X}",
                    f"no boot-up within {self.cell.master.boot_timeout_s} s (node not answering)",
                )
            wait_fn(SDO_POLL_S)

    def _sdo_exchange(
        self, node: _Node, request: bytes, now_ns_fn: NowFn, wait_fn: WaitFn
    ) -> bytes | None:
        """Send one SDO request and wait for the answer (blocking); None on timeout."""
        node.sdo_rx.clear()
        self._now_ns = now_ns_fn()
        self._send_raw(o.SDO_RX_BASE + node.node_id, request)
        self._sdo_count += 1
        deadline = self._now_ns + int(self.cell.master.sdo_timeout_s * NS_PER_S)
        while True:
            self._now_ns = now_ns_fn()
            self._pump()
            if node.sdo_rx:
                return node.sdo_rx.pop(0)
            if self._now_ns > deadline:
                return None
            wait_fn(SDO_POLL_S)

    def _run_blocking(
        self, node: _Node, steps: SdoSteps[_T], now_ns_fn: NowFn, wait_fn: WaitFn
    ) -> _T:
        """Run a sequence of SDO exchanges to its end, blocking on each answer."""
        try:
            request = next(steps)
            while True:
                request = steps.send(self._sdo_exchange(node, request, now_ns_fn, wait_fn))
        except StopIteration as done:
            return cast("_T", done.value)

    def _exchange_g(self, node: _Node, request: bytes, index: int, sub: int) -> SdoSteps[bytes]:
        """One SDO exchange as a step of a sequence: yields the request, gets the answer."""
        answer = yield request
        if answer is None:
            raise StartupError(
                node.name,
                node.node_id,
                _obj(index, sub),
                f"no SDO response within {self.cell.master.sdo_timeout_s} s",
            )
        return answer

    def sdo_read(self, name: str, index: int, sub: int, now_ns_fn: NowFn, wait_fn: WaitFn) -> bytes:
        """Upload ``index:sub`` from node ``name`` (blocking; start-up/service only).

        Raises:
            StartupError: timeout; SdoError: abort.
        """
        node = self.nodes[name]
        return self._run_blocking(node, self._sdo_read_g(node, index, sub), now_ns_fn, wait_fn)

    def sdo_write(
        self, name: str, index: int, sub: int, value: int, now_ns_fn: NowFn, wait_fn: WaitFn
    ) -> None:
        """Download an integer to ``index:sub``, encoded by the node's EDS type (blocking).

        Raises:
            StartupError: object not in the EDS or timeout; SdoError: abort.
        """
        node = self.nodes[name]
        self._run_blocking(node, self._sdo_write_g(node, index, sub, value), now_ns_fn, wait_fn)

    def _sdo_read_g(self, node: _Node, index: int, sub: int) -> SdoSteps[bytes]:
        resp = parse_response(
            (yield from self._exchange_g(node, upload_request(index, sub), index, sub))
        )
        if resp is None:
            raise SdoError(node.node_id, index, sub, 0, "malformed response")
        if resp.kind == "abort":
            raise SdoError(node.node_id, index, sub, resp.abort_code, abort_text(resp.abort_code))
        if resp.kind == "upload":
            return resp.data
        if resp.kind != "upload_segmented":
            raise SdoError(node.node_id, index, sub, 0, f"unexpected response {resp.kind}")
        data = b""
        toggle = 0
        while True:
            seg = parse_response(
                (yield from self._exchange_g(node, segment_upload_request(toggle), index, sub))
            )
            if seg is None or seg.kind == "abort":
                code = seg.abort_code if seg is not None else 0
                raise SdoError(node.node_id, index, sub, code, abort_text(code))
            data += seg.data
            toggle ^= o.SDO_SEGMENT_TOGGLE
            if seg.last:
                return data

    def _sdo_write_g(self, node: _Node, index: int, sub: int, value: int) -> SdoSteps[None]:
        info = _require(node.eds, node.cfg, index, sub)
        code = info.struct_code
        if code is None:
            raise StartupError(node.name, node.node_id, _obj(index, sub), "not a numeric object")
        if code.islower() and code != "f" and value >= 1 << (info.bits - 1):
            value -= 1 << info.bits
        data = struct.pack("<" + code, value)
        resp = parse_response(
            (yield from self._exchange_g(node, download_request(index, sub, data), index, sub))
        )
        if resp is None or resp.kind != "download":
            abort = resp.abort_code if resp is not None else 0
            raise SdoError(node.node_id, index, sub, abort, abort_text(abort))

    def _read_u32_g(self, node: _Node, index: int, sub: int) -> SdoSteps[int]:
        try:
            data = yield from self._sdo_read_g(node, index, sub)
        except SdoError as exc:
            raise StartupError(node.name, node.node_id, _obj(index, sub), str(exc)) from exc
        return int.from_bytes(data[:4].ljust(4, b"\0"), "little")

    def _write_g(
        self,
        node: _Node,
        index: int,
        sub: int,
        value: int,
        warnings: list[str] | None = None,
    ) -> SdoSteps[None]:
        """Write ``value``; with ``warnings`` given the object is optional (absent: skip)."""
        if warnings is not None and not node.eds.has(index, sub):
            self._skipped(node, index, sub, warnings)
            return
        try:
            yield from self._sdo_write_g(node, index, sub, value)
        except SdoError as exc:
            if warnings is not None and exc.code in (o.SdoAbort.NO_OBJECT, o.SdoAbort.NO_SUBINDEX):
                warnings.append(f"{node.name}: optional {_obj(index, sub)} absent in the device")
                return
            raise StartupError(node.name, node.node_id, _obj(index, sub), str(exc)) from exc

    def _skipped(self, node: _Node, index: int, sub: int, warnings: list[str]) -> None:
        """Say that optional ``index:sub`` is not in the node's EDS and is left alone."""
        text = (
            f"{node.name} (id {node.node_id}): optional {_obj(index, sub)} not in the EDS"
            f" {node.eds.path.name}: skipped"
        )
        warnings.append(text)
        log.warning("%s", text)

    def _configure_g(self, node: _Node, warnings: list[str]) -> SdoSteps[NodeReport]:
        """The node's whole SDO configuration, as a sequence of exchanges."""
        ident = []
        for s in (
            o.IDENTITY_VENDOR_ID,
            o.IDENTITY_PRODUCT_CODE,
            o.IDENTITY_REVISION,
            o.IDENTITY_SERIAL,
        ):
            has = node.eds.has(o.IDENTITY, s)
            if not has:
                self._skipped(node, o.IDENTITY, s, warnings)
            ident.append((yield from self._read_u32_g(node, o.IDENTITY, s)) if has else 0)
        device_type = yield from self._read_u32_g(node, o.DEVICE_TYPE, 0)
        expected = {
            NodeRole.AXIS: o.PROFILE_DRIVE,
            NodeRole.BELT_DRIVE: o.PROFILE_DRIVE,
            NodeRole.ENCODER: o.PROFILE_ENCODER,
            NodeRole.IO: o.PROFILE_IO,
        }[node.cfg.role]
        if device_type & o.DEVICE_PROFILE_MASK != expected:
            warnings.append(f"{node.name}: device type 0x{device_type:08X} is not CiA {expected}")
        cell = self.cell
        role = node.cfg.role
        if role is NodeRole.AXIS:
            modes = yield from self._read_u32_g(node, o.SUPPORTED_DRIVE_MODES, 0)
            self._check_mode(node, o.OperationMode.CYCLIC_SYNC_POSITION, modes, "device")
        elif (
            role is NodeRole.BELT_DRIVE
            and node.eds.has(o.SUPPORTED_DRIVE_MODES)
            and _eds_drive_modes(node.eds) is None
        ):
            modes = yield from self._read_u32_g(node, o.SUPPORTED_DRIVE_MODES, 0)
            self._check_mode(node, o.OperationMode.PROFILE_VELOCITY, modes, "device")
        # PDOs: disable all, then map and enable the ones used.
        for base_comm, base_map in (
            (o.RPDO_COMM_BASE, o.RPDO_MAP_BASE),
            (o.TPDO_COMM_BASE, o.TPDO_MAP_BASE),
        ):
            used = node.rpdo if base_comm == o.RPDO_COMM_BASE else node.tpdo
            for n in range(len(o.TPDO_BASES)):
                if not node.eds.has(base_comm + n, o.PDO_COMM_COB_ID):
                    continue
                cob_default = node.eds.default_int(base_comm + n, o.PDO_COMM_COB_ID)
                cob = cob_default & o.COB_ID_MASK_11BIT
                yield from self._write_g(
                    node, base_comm + n, o.PDO_COMM_COB_ID, cob | o.PDO_COB_ID_INVALID
                )
                if used is None or used.number != n:
                    continue
                yield from self._write_g(node, base_map + n, o.PDO_MAP_COUNT, 0)
                for k, (index, sub) in enumerate(used.entries, start=1):
                    info = _require(node.eds, node.cfg, index, sub)
                    yield from self._write_g(
                        node, base_map + n, k, (index << 16) | (sub << 8) | info.bits
                    )
                yield from self._write_g(node, base_map + n, o.PDO_MAP_COUNT, len(used.entries))
                yield from self._write_g(
                    node, base_comm + n, o.PDO_COMM_TRANSMISSION_TYPE, used.every
                )
                if base_comm == o.TPDO_COMM_BASE:
                    yield from self._write_g(
                        node, base_comm + n, o.PDO_COMM_EVENT_TIMER, 0, warnings
                    )
                yield from self._write_g(node, base_comm + n, o.PDO_COMM_COB_ID, used.cob_id)
        # SYNC and supervision.
        yield from self._write_g(node, o.COB_ID_SYNC, 0, o.SYNC_COB_ID, warnings)
        yield from self._write_g(node, o.COMM_CYCLE_PERIOD, 0, cell.cycle.period_us, warnings)
        yield from self._write_g(node, o.PRODUCER_HEARTBEAT_TIME, 0, cell.master.slave_heartbeat_ms)
        consumer_ms = round(cell.master.consumer_factor * cell.master.heartbeat_ms)
        if node.eds.has(o.CONSUMER_HEARTBEAT_TIME, 1):
            yield from self._write_g(
                node,
                o.CONSUMER_HEARTBEAT_TIME,
                1,
                (cell.master.node_id << o.CONSUMER_HEARTBEAT_NODE_SHIFT) | consumer_ms,
            )
        elif role in (NodeRole.AXIS, NodeRole.BELT_DRIVE):
            warnings.append(f"{node.name}: no heartbeat consumer 0x1016: no drive-side watchdog")
        if role is NodeRole.AXIS:
            acfg = next(a for a in cell.axes.values() if a.node == node.name)
            cpm = acfg.counts_per_mm
            mantissa, exponent = interpolation_period(cell.cycle.period_us)
            yield from self._write_g(
                node, o.MODES_OF_OPERATION, 0, o.OperationMode.CYCLIC_SYNC_POSITION
            )
            yield from self._write_g(
                node,
                o.INTERPOLATION_TIME_PERIOD,
                o.INTERPOLATION_PERIOD_MANTISSA,
                mantissa,
            )
            yield from self._write_g(
                node,
                o.INTERPOLATION_TIME_PERIOD,
                o.INTERPOLATION_PERIOD_EXPONENT,
                exponent,
            )
            yield from self._write_g(
                node,
                o.SOFTWARE_POSITION_LIMIT,
                o.SOFTWARE_LIMIT_MIN,
                mm_to_counts(acfg.min_mm, cpm),
                warnings,
            )
            yield from self._write_g(
                node,
                o.SOFTWARE_POSITION_LIMIT,
                o.SOFTWARE_LIMIT_MAX,
                mm_to_counts(acfg.max_mm, cpm),
                warnings,
            )
            yield from self._write_g(
                node,
                o.FOLLOWING_ERROR_WINDOW,
                0,
                mm_to_counts(acfg.following_error_window_mm, cpm),
                warnings,
            )
            yield from self._write_g(
                node,
                o.QUICK_STOP_DECELERATION,
                0,
                mm_to_counts(acfg.quick_stop_deceleration_mm_s2, cpm),
                warnings,
            )
            yield from self._write_g(
                node,
                o.PROFILE_DECELERATION,
                0,
                mm_to_counts(acfg.max_acceleration_mm_s2, cpm),
                warnings,
            )
            yield from self._write_g(
                node,
                o.QUICK_STOP_OPTION_CODE,
                0,
                o.QUICK_STOP_OPTION_RAMP_THEN_DISABLED,
                warnings,
            )
            yield from self._check_display_g(node, o.OperationMode.CYCLIC_SYNC_POSITION)
        elif role is NodeRole.BELT_DRIVE:
            dcpm = cell.belt.drive_counts_per_mm
            yield from self._write_g(
                node, o.MODES_OF_OPERATION, 0, o.OperationMode.PROFILE_VELOCITY
            )
            acc = mm_to_counts(cell.belt.acceleration_mm_s2, dcpm)
            yield from self._write_g(node, o.PROFILE_ACCELERATION, 0, acc, warnings)
            yield from self._write_g(node, o.PROFILE_DECELERATION, 0, acc, warnings)
            yield from self._write_g(node, o.QUICK_STOP_DECELERATION, 0, 2 * acc, warnings)
            yield from self._write_g(
                node,
                o.QUICK_STOP_OPTION_CODE,
                0,
                o.QUICK_STOP_OPTION_RAMP_THEN_DISABLED,
                warnings,
            )
            yield from self._check_display_g(node, o.OperationMode.PROFILE_VELOCITY)
        return NodeReport(
            node.name,
            node.node_id,
            role,
            str(node.eds.path),
            ident[0],
            ident[1],
            ident[2],
            ident[3],
            device_type,
        )

    def _check_display_g(self, node: _Node, mode: o.OperationMode) -> SdoSteps[None]:
        """Wait (bounded) until 0x6061 shows the mode written to 0x6060: a drive may take
        a few cycles to switch."""
        if not node.eds.has(o.MODES_OF_OPERATION_DISPLAY):
            return
        start = self._now_ns
        timeout_ns = int(MODE_DISPLAY_TIMEOUT_S * NS_PER_S)
        reads = 0
        while True:
            raw = (yield from self._read_u32_g(node, o.MODES_OF_OPERATION_DISPLAY, 0)) & 0xFF
            reads += 1
            shown = raw - INT8_RANGE if raw >= INT8_SIGN else raw
            if shown == mode:
                return
            if self._now_ns - start > timeout_ns:
                raise StartupError(
                    node.name,
                    node.node_id,
                    _obj(o.MODES_OF_OPERATION_DISPLAY, 0),
                    f"modes of operation display 0x6061 is {shown}, not the {int(mode)}"
                    f" ({mode.name}) written to 0x6060, after {MODE_DISPLAY_TIMEOUT_S} s"
                    f" ({reads} reads)",
                )

    # --- cyclic ---------------------------------------------------------------------------

    def read(self, now_ns: int) -> FieldImage:
        """Everything received since the last cycle, decoded and checked (never blocks).

        Args:
            now_ns: the cycle's time (ns) on the controller's clock.
        """
        if self.cycle and now_ns - self._now_ns > LOST_CYCLE_GAP * self.period_ns:
            # Cycles were lost (no SYNC went out): the demands sent before the gap are
            # not what the drives followed across it, so the following-error check
            # waits until the setpoint pipeline has refilled, as after enabling.
            for ax in self._axes.values():
                ax.enabled_cycles = 0
        self._now_ns = now_ns
        self.cycle += 1
        cycle = self.cycle
        self._error_frames_cycle = 0
        n = self._pump()
        self._rx_frames = n
        if self._reconfig:
            self._advance_reconfig(cycle)
        mc = self.cell.master
        if n == 0:
            self._silent_cycles += 1
            if self._silent_cycles >= mc.tpdo_missing_cycles and not self._silent_reported:
                self._silent_reported = True
                self._fault(
                    BUS_DEVICE,
                    0,
                    FAULT_CODE_BUS,
                    float(self._silent_cycles),
                    f"bus silent for {self._silent_cycles} cycles",
                    FaultKind.BUS_SILENT,
                )
        else:
            self._silent_cycles = 0
            self._silent_reported = False
        if self._error_frames_cycle:
            self._fault(
                BUS_DEVICE,
                0,
                FAULT_CODE_BUS,
                float(self._error_frames_cycle),
                f"{self._error_frames_cycle} error frame(s) on the bus",
                FaultKind.BUS_ERROR,
            )
        lost: list[str] = []
        consumer_ns = self._consumer_ns
        reconfig = self._reconfig
        for node in self._node_list:
            # _supervise() inlined for the common case (nothing lost, TPDO fresh).
            last_hb = node.last_hb_ns
            if last_hb >= 0 and not node.hb_lost and now_ns - last_hb > consumer_ns:
                self._supervise(node, cycle, now_ns)
            elif node.tpdo is not None:
                if node.tpdo_fresh and len(node.tpdo_data) >= node.tpdo_size:
                    node.tpdo_ok = True
                    node.tpdo_seen_cycle = cycle
                    node.tpdo_missing = False
                else:
                    self._supervise(node, cycle, now_ns)
            if node.hb_lost or node.tpdo_missing or (reconfig and node.cfg.name in reconfig):
                lost.append(node.cfg.name)
        axes = {}
        for name, ax in self._axis_list:
            axes[name] = self._axis_image(ax, cycle)
        belt = self._belt_image(cycle)
        io = self._io_image()
        faults = tuple(self._faults)
        self._faults.clear()
        for node in self._node_list:
            node.tpdo_fresh = False
        health = _new_tuple(
            BusHealth,
            (
                not lost and not self._error_frames_cycle and self._silent_cycles == 0,
                n,
                self._error_frames_total,
                self._silent_cycles,
                tuple(lost),
            ),
        )
        return _new_tuple(FieldImage, (now_ns, cycle, axes, belt, io, health, faults))

    def _supervise(self, node: _Node, cycle: int, now_ns: int) -> None:
        mc = self.cell.master
        if (
            node.last_hb_ns >= 0
            and not node.hb_lost
            and now_ns - node.last_hb_ns > self._consumer_ns
        ):
            node.hb_lost = True
            self._fault(
                node.name,
                node.node_id,
                o.EMCY_HEARTBEAT_ERROR,
                (now_ns - node.last_hb_ns) / NS_PER_MS,
                f"heartbeat lost (none for more than {self._consumer_ns / NS_PER_MS:.0f} ms)",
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
            if missed >= mc.tpdo_missing_cycles * pdo.every and not node.tpdo_missing:
                node.tpdo_missing = True
                self._fault(
                    node.name,
                    node.node_id,
                    FAULT_CODE_PDO_TIMEOUT,
                    float(missed),
                    f"TPDO 0x{pdo.cob_id:03X} missing for {missed} cycles",
                    FaultKind.TPDO_MISSING,
                )

    def _axis_image(self, ax: _Axis, cycle: int) -> AxisImage:
        node = ax.node
        cpm = ax.cfg.counts_per_mm
        fresh = node.tpdo_ok
        late = 0
        if fresh:
            sw, pos = node.tpdo.codec.unpack_from(node.tpdo_data)  # type: ignore[union-attr]
            if ax.have_position:
                # Reads without a fresh TPDO before this one: it may answer any SYNC
                # since the last one seen, so as many more demands are candidates.
                late = cycle - ax.prev_cycle - 1
                if late > MAX_LATE_TPDO_CYCLES:
                    late = MAX_LATE_TPDO_CYCLES
            ax.statusword = sw
            if sw != ax.decoded_sw:
                ax.state = decode_statusword(sw)
                ax.decoded_sw = sw
            if ax.have_position:
                gap = cycle - ax.prev_cycle
                if gap < 1:
                    gap = 1
                ax.velocity_mm_s = counts_to_mm(pos - ax.position, cpm) / (
                    gap * self.period_ns / NS_PER_S
                )
            ax.position = pos
            ax.prev_cycle = cycle
            ax.have_position = True
        state = ax.state
        enabled = state is _OPERATION_ENABLED
        faulted = state is _FAULT or state is _FAULT_REACTION_ACTIVE
        if faulted and not ax.fault_seen:
            self._fault(
                node.name,
                node.node_id,
                0,
                float(ax.statusword),
                f"drive state {state.value} (statusword 0x{ax.statusword:04X})",
                FaultKind.DRIVE_FAULT,
            )
        ax.fault_seen = faulted
        if enabled:
            if fresh:
                ax.enabled_cycles += 1
        else:
            ax.enabled_cycles = 0
        ring = ax.demand
        dead = self.dead_cycles
        demand = ring[(cycle - dead) % DEMAND_RING]
        error_counts = 0.0
        if enabled and ax.enabled_cycles > dead + 1 and fresh:
            position = ax.position
            error_counts = float(demand - position)
            # A TPDO one cycle early or late (bus or process jitter) is not an error:
            # take the smallest error against the neighbouring demands.
            alt = float(ring[(cycle - dead + 1) % DEMAND_RING] - position)
            if abs(alt) < abs(error_counts):
                error_counts = alt
            alt = float(ring[(cycle - dead - 1) % DEMAND_RING] - position)
            if abs(alt) < abs(error_counts):
                error_counts = alt
            if late > 0:
                for k in range(dead + 2, dead + 2 + late):
                    alt = float(ring[(cycle - k) % DEMAND_RING] - position)
                    if abs(alt) < abs(error_counts):
                        error_counts = alt
            over = abs(error_counts) > ax.fe_window_counts
            # The drive's own window (0x6065, set from the cell file) sees the
            # instantaneous error, whatever the bus timing.
            by_drive = not over and ax.statusword & _SW_FOLLOWING_ERROR != 0
            over = over or by_drive
            if over and not ax.fe_active:
                self._fault(
                    node.name,
                    node.node_id,
                    o.EMCY_FOLLOWING_ERROR,
                    # The drive says beyond its window; the master's estimate lags.
                    math.copysign(ax.cfg.following_error_window_mm, error_counts)
                    if by_drive
                    else counts_to_mm(error_counts, cpm),
                    f"following error beyond {ax.cfg.following_error_window_mm} mm reported by"
                    f" the drive (statusword 0x{ax.statusword:04X}; demand - actual"
                    f" {counts_to_mm(error_counts, cpm):.3f} mm)"
                    if by_drive
                    else f"following error {counts_to_mm(error_counts, cpm):.3f} mm beyond"
                    f" {ax.cfg.following_error_window_mm} mm",
                    FaultKind.FOLLOWING_ERROR,
                )
            ax.fe_active = over
        elif not enabled:
            ax.fe_active = False
        online = not (node.hb_lost or node.tpdo_missing)
        return _new_tuple(
            AxisImage,
            (
                ax.name,
                node.cfg.node_id,
                state,
                enabled,
                faulted,
                ax.statusword,
                counts_to_mm(ax.position, cpm),
                ax.velocity_mm_s,
                counts_to_mm(demand, cpm),
                counts_to_mm(error_counts, cpm),
                fresh,
                online,
            ),
        )

    def _belt_image(self, cycle: int) -> BeltImage:
        bcfg = self.cell.belt
        dnode = self._belt_node
        if dnode.tpdo_ok:
            assert dnode.tpdo is not None
            sw, vel = dnode.tpdo.codec.unpack_from(dnode.tpdo_data)
            self._belt_sw = sw
            self._belt_state = decode_statusword(sw)
            self._belt_velocity_mm_s = counts_to_mm(vel, bcfg.drive_counts_per_mm)
        faulted = self._belt_state is _FAULT or self._belt_state is _FAULT_REACTION_ACTIVE
        if faulted and not self._belt_fault_seen:
            self._fault(
                dnode.name,
                dnode.node_id,
                0,
                float(self._belt_sw),
                f"drive state {self._belt_state.value} (statusword 0x{self._belt_sw:04X})",
                FaultKind.DRIVE_FAULT,
            )
        self._belt_fault_seen = faulted
        enode = self._enc_node
        fresh = enode.tpdo_ok
        cpm = bcfg.encoder_counts_per_mm
        if fresh:
            assert enode.tpdo is not None
            (raw,) = enode.tpdo.codec.unpack_from(enode.tpdo_data)
            raw &= _ENC_MASK
            if self._enc_origin is None:
                self._enc_unwrapped = raw
                self._enc_origin = raw
                delta = 0
            elif self._enc_resync:
                # The encoder reset and counts from its default again: go on from
                # here (the travel while it was down is unknown, and was a fault).
                self._enc_resync = False
                delta = 0
            else:
                delta = ((raw - self._enc_raw + _ENC_HALF) % _ENC_MODULUS) - _ENC_HALF
                self._enc_unwrapped += delta
                # Cycles between the SYNCs the two samples answer (a late or lost cycle
                # of the controller spreads the same travel over more time).
                gap = (self._sync_sent_ns - self._enc_sync_ns) / self.period_ns
                if gap < 1.0:
                    gap = 1.0
                step_mm = counts_to_mm(abs(delta), cpm) / gap
                if step_mm > bcfg.max_encoder_step_mm:
                    self._fault(
                        enode.name,
                        enode.node_id,
                        o.EMCY_POSITION_SENSOR,
                        step_mm,
                        f"encoder jump of {step_mm:.1f} mm in one cycle",
                        FaultKind.ENCODER_JUMP,
                    )
                moving = abs(self._belt_velocity_mm_s) * self.period_ns / NS_PER_S * cpm >= 1.0
                if delta == 0 and moving:
                    self._enc_still_cycles += 1
                    if self._enc_still_cycles >= bcfg.frozen_cycles and not self._enc_frozen_active:
                        self._enc_frozen_active = True
                        self._fault(
                            enode.name,
                            enode.node_id,
                            o.EMCY_POSITION_SENSOR,
                            float(self._enc_still_cycles),
                            f"encoder frozen for {self._enc_still_cycles} cycles while the belt"
                            " drive moves",
                            FaultKind.ENCODER_FROZEN,
                        )
                else:
                    self._enc_still_cycles = 0
                    self._enc_frozen_active = False
            self._enc_raw = raw
            self._enc_cycle = cycle
            sync_ns = self._enc_sync_ns = self._sync_sent_ns
            slot = self._enc_samples % _ENC_HISTORY
            self._enc_history[slot] = self._enc_unwrapped
            self._enc_history_cycle[slot] = sync_ns
            self._enc_samples += 1
        velocity = 0.0
        samples = self._enc_samples
        k = samples - 1  # min(samples - 1, BELT_VELOCITY_WINDOW) written out
        if k > BELT_VELOCITY_WINDOW:
            k = BELT_VELOCITY_WINDOW
        if k > 0:
            hist, when = self._enc_history, self._enc_history_cycle
            i_new = (samples - 1) % _ENC_HISTORY
            i_old = (samples - 1 - k) % _ENC_HISTORY
            span_ns = when[i_new] - when[i_old]  # at least one period
            if span_ns < self.period_ns:
                span_ns = self.period_ns
            velocity = counts_to_mm(hist[i_new] - hist[i_old], cpm) / (span_ns / NS_PER_S)
        origin = self._enc_origin if self._enc_origin is not None else self._enc_unwrapped
        online = not (enode.hb_lost or enode.tpdo_missing or dnode.hb_lost or dnode.tpdo_missing)
        return _new_tuple(
            BeltImage,
            (
                self._enc_unwrapped,
                self._enc_raw,
                counts_to_mm(self._enc_unwrapped - origin, cpm),
                velocity,
                fresh,
                self._belt_state,
                self._belt_state is _OPERATION_ENABLED,
                self._belt_velocity_mm_s,
                online,
            ),
        )

    def _io_image(self) -> IoImage:
        node = self._io_node
        fresh = node.tpdo_ok
        if fresh:
            assert node.tpdo is not None
            (self._inputs,) = node.tpdo.codec.unpack_from(node.tpdo_data)
        ins = self.cell.io.inputs
        raw = self._inputs
        online = not (node.hb_lost or node.tpdo_missing)
        beam = bool(raw >> ins.light_barrier & 1)
        return _new_tuple(
            IoImage,
            (
                beam == ins.light_barrier_active_high,
                bool(raw >> ins.estop_ok & 1) and online,
                bool(raw >> ins.guard_closed & 1),
                raw,
                fresh,
                online,
            ),
        )

    def write(self, cmd: FieldCommand, now_ns: int) -> None:
        """Send SYNC, then every RPDO (axes, I/O, belt drive on its divider), and the
        master heartbeat when due. Never blocks or raises.

        Axis targets are mm in axis coordinates; a target outside [min_mm, max_mm] is
        clamped and reported as a SOFT_LIMIT fault (once per excursion). While an axis
        is not operation enabled (or HALT is requested) its actual position is sent.
        """
        self._now_ns = now_ns
        cycle = self.cycle
        self._sync_sent_ns = now_ns
        self._emit((o.SYNC_COB_ID, b""))
        commands = cmd.axes
        for name, ax in self._axis_list:
            c = commands.get(name)
            if c is not None:
                ax.command = c
            self._write_axis(ax, cycle)
        self._write_io(cmd.outputs)
        if cmd.belt is not None:
            self._belt_cmd = cmd.belt
        if cycle % self.cell.belt.drive_pdo_every_cycles == 0:
            self._write_belt()
        if now_ns - self._last_hb_tx_ns >= self.cell.master.heartbeat_ms * NS_PER_MS:
            self._last_hb_tx_ns = now_ns
            self._emit((self._hb.arbitration_id, self._hb_data))
        tx = self._tx
        if tx:
            # Lockstep: send the cycle's frames in order, then trace them in one call.
            assert self._fast_send_all is not None
            self._fast_send_all(tx)
            if self.trace is not None:
                self.trace.record_sent(tx, now_ns)
            tx.clear()
        if self._reconfig or self._nmt_start:
            self._send_reconfig(cycle)

    def _write_axis(self, ax: _Axis, cycle: int) -> None:
        c = ax.command
        state = ax.state
        request = c.request
        # next_controlword() is a pure function: reuse its last answer for the same inputs.
        memo = ax.cw_memo
        if (
            memo is not None
            and memo[0] is state
            and memo[1] is request
            and memo[2] == ax.controlword
        ):
            cw = memo[3]
        else:
            cw = next_controlword(state, request, ax.controlword)
            ax.cw_memo = (state, request, ax.controlword, cw)
        ax.controlword = cw
        if state is _OPERATION_ENABLED and (request is _ENABLE or request is _HALT):
            # Enabled, or halting along the cell's braking setpoints: the cell's target
            # (never the actual position, which lags the demand by the bus dead time:
            # sent as a target it would be a step back).
            finite = math.isfinite(c.target_mm)
            # A setpoint that is not a number never reaches the drive: it holds.
            target = mm_to_counts(c.target_mm, ax.cfg.counts_per_mm) if finite else ax.position
            clamped = target  # min(max(target, min_counts), max_counts) written out
            if clamped < ax.min_counts:
                clamped = ax.min_counts
            if clamped > ax.max_counts:
                clamped = ax.max_counts
            if clamped != target or not finite:
                if not ax.limit_active:
                    ax.limit_active = True
                    node = ax.node
                    self._fault(
                        node.name,
                        node.node_id,
                        o.EMCY_SOFTWARE_LIMIT,
                        c.target_mm,
                        f"axis {ax.name} target {c.target_mm:.3f} mm outside"
                        f" [{ax.cfg.min_mm}, {ax.cfg.max_mm}] mm: "
                        + ("clamped" if finite else "holding"),
                        FaultKind.SOFT_LIMIT,
                    )
            else:
                ax.limit_active = False
            target = clamped
        else:
            target = ax.position
        ax.demand[cycle % DEMAND_RING] = target
        self._emit((ax.msg.arbitration_id, ax.node.rpdo.codec.pack(cw, target)))  # type: ignore[union-attr]

    def _write_io(self, out: Outputs) -> None:
        b = self._out_bits
        value = (
            (b[0] if out.camera_trigger else 0)
            | (b[1] if out.laser else 0)
            | (b[2] if out.led else 0)
            | (b[3] if out.raking_led else 0)
            | (b[4] if out.water_jet else 0)
            | (b[5] if out.spindle else 0)
            | (b[6] if out.diverter else 0)
        )
        self._emit((self._io_msg.arbitration_id, self._io_node.rpdo.codec.pack(value)))  # type: ignore[union-attr]

    def _write_belt(self) -> None:
        bcfg = self.cell.belt
        c = self._belt_cmd
        cw = next_controlword(self._belt_state, c.request, self._belt_cw)
        self._belt_cw = cw
        v = c.velocity_mm_s
        limited = min(max(v, -bcfg.max_speed_mm_s), bcfg.max_speed_mm_s)
        if limited != v:
            if not self._belt_limit_active:
                self._belt_limit_active = True
                node = self._belt_node
                self._fault(
                    node.name,
                    node.node_id,
                    o.EMCY_SOFTWARE_LIMIT,
                    v,
                    f"belt velocity {v:.1f} mm/s beyond {bcfg.max_speed_mm_s} mm/s: clamped",
                    FaultKind.SOFT_LIMIT,
                )
        else:
            self._belt_limit_active = False
        if c.request is not DriveRequest.ENABLE:
            limited = 0.0
        counts = mm_to_counts(limited, bcfg.drive_counts_per_mm)
        self._emit((self._belt_msg.arbitration_id, self._belt_node.rpdo.codec.pack(cw, counts)))  # type: ignore[union-attr]

    # --- helpers for the cell --------------------------------------------------------------

    def hold_command(
        self, image: FieldImage, request: DriveRequest = DriveRequest.ENABLE
    ) -> FieldCommand:
        """A command that keeps every axis where it is (its actual position)."""
        return FieldCommand(
            {n: AxisCommand(a.position_mm, request) for n, a in image.axes.items()},
            self._belt_cmd,
            Outputs(),
        )

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(self._axes)

    def emcy_text(self, code: int) -> str:
        """Readable text of an EMCY error code."""
        return emcy_text(code)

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
        problems: list[str] = []
        self._operational = False
        for node in self.nodes.values():
            self._now_ns = now_ns_fn()
            self._send_frame(self._hb, self._hb_data)
            if not node.eds.has(o.CONSUMER_HEARTBEAT_TIME, 1):
                continue
            try:
                self._run_blocking(
                    node,
                    self._sdo_write_g(node, o.CONSUMER_HEARTBEAT_TIME, 1, 0),
                    now_ns_fn,
                    wait_fn,
                )
            except (StartupError, SdoError) as exc:
                problems.append(f"{node.name}: heartbeat consumer not disarmed: {exc}")
        self._now_ns = now_ns_fn()
        self._send_raw(o.NMT_COB_ID, bytes([o.NmtCommand.PRE_OPERATIONAL, 0]))
        return tuple(problems)


def axes_targets(image: FieldImage) -> Mapping[str, float]:
    """Actual axis positions of an image (mm, axis coordinates) by axis name."""
    return {n: a.position_mm for n, a in image.axes.items()}
