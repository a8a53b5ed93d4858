"""Start-up of the nodes by SDO, their re-configuration after a reset, and shut-down.

:class:`Startup` brings every node of the cell up (boot-up, identity, PDO mapping and
supervision times configured by SDO from the node's EDS, CSP/PV modes, NMT start).
Each node's configuration is one sequence of SDO exchanges (:data:`SdoSteps`, a
generator that yields each request and is sent its answer): at start-up the sequence
runs blocking, through the ``now_ns_fn`` and ``wait_fn`` it is given (in lockstep they
step the virtual clock and the plant, in real time they sleep; no thread is left
behind); after a node reset in the cyclic phase the same sequence runs one exchange
per cycle (:meth:`Startup.advance` in the read, :meth:`Startup.send_pending` in the
write), then the node is started again.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Final, TypeVar, cast

from drivers.busload import LOAD_REFUSE, LOAD_WARN
from drivers.canopen import objects as o
from drivers.canopen.eds import EdsError
from drivers.canopen.image import FaultKind
from drivers.canopen.layout import (
    BUS_DEVICE,
    BusLoadEstimate,
    Node,
    StartupError,
    check_mode,
    eds_drive_modes,
    estimate_bus_load,
    interpolation_period,
    obj,
    require,
)
from drivers.canopen.link import Link
from drivers.canopen.sdo import (
    SdoError,
    abort_text,
    download_request,
    parse_response,
    segment_upload_request,
    upload_request,
)
from drivers.canopen.supervision import FAULT_CODE_NODE_RESET, Supervision
from drivers.config import FieldbusSettings, NodeRole, bus_label
from drivers.units import NS_PER_S, mm_to_counts

BOOT_LISTEN_S: Final = 0.1
"""Listen this long for boot-up messages before resetting silent nodes' communication."""
SDO_POLL_S: Final = 0.0005
MODE_DISPLAY_TIMEOUT_S: Final = 0.5
"""How long start-up waits for 0x6061 (modes of operation display) to show the mode
written to 0x6060 (drives switch modes within a few cycles)."""
INT8_SIGN: Final = 0x80
INT8_RANGE: Final = 0x100
OPTIONAL_ABSENT: Final = frozenset({o.SdoAbort.NO_OBJECT, o.SdoAbort.NO_SUBINDEX})
"""SDO aborts that say an optional object is not in the device."""

NowFn = Callable[[], int]
WaitFn = Callable[[float], None]

log = logging.getLogger("drivers.canopen.master")

_T = TypeVar("_T")
SdoSteps = Generator[bytes, "bytes | None", _T]
"""A sequence of SDO exchanges: yields each request, is sent its answer (None: timed
out), returns its result. Run blocking at start-up, one exchange per cycle later."""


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
class StartupReport:
    """Result of :meth:`~drivers.canopen.master.CellMaster.start_up`."""

    nodes: tuple[NodeReport, ...]
    bus_load: BusLoadEstimate
    """The estimate of the most loaded bus."""
    warnings: tuple[str, ...]
    started_ns: int
    finished_ns: int
    sdo_transfers: int
    bus_loads: tuple[BusLoadEstimate, ...] = ()
    """The estimate of every bus, in the order of the cell's ``all_buses``."""


@dataclass
class Reconfig:
    """The re-configuration of one node that reset, one SDO exchange per cycle."""

    node: Node
    steps: Generator[bytes, bytes | None, NodeReport]
    request: bytes | None = None
    """The next request, sent by the next write."""
    sent_cycle: int = -1
    """Cycle the outstanding request went out (-1: none outstanding)."""
    warnings: list[str] = field(default_factory=list)


def _ignore_node(node: Node) -> None:
    pass


def _nothing() -> None:
    pass


class Startup:
    """Start-up, re-configuration and shut-down of the nodes of one master.

    Args:
        cell: the machine.
        link: the master's link (sends, receives, the current time, faults).
        nodes: every node by name.
        supervision: the master's supervision (its SDO answers are routed here).
        period_ns: the cycle period (the re-configuration's SDO timeout in cycles).
    """

    def __init__(
        self,
        cell: FieldbusSettings,
        link: Link,
        nodes: dict[str, Node],
        supervision: Supervision,
        period_ns: int,
    ) -> None:
        self.cell = cell
        self.link = link
        self.nodes = nodes
        self.supervision = supervision
        self.period_ns = period_ns
        self.sdo_count = 0
        self.pending: dict[str, Reconfig] = {}
        """Nodes being configured again, by name."""
        self.nmt_start: list[int] = []
        """Node ids to start with the next write (configured again)."""
        self.start_cyclic: Callable[[], None] = _nothing
        """Called when start-up is done: the cyclic phase begins."""
        self.restart_cyclic: Callable[[Node], None] = _ignore_node
        """Called with a node configured again after its reset."""
        for node in nodes.values():
            link.route(o.SDO_TX_BASE + node.node_id, node, self._on_sdo)

    def _on_sdo(self, node: Node, data: bytes) -> None:
        node.sdo_rx.append(bytes(data))

    # --- start-up ---------------------------------------------------------------------

    def start_up(self, now_ns_fn: NowFn, wait_fn: WaitFn) -> StartupReport:
        """Boot, identify, configure and start every node (blocking); see
        :meth:`drivers.canopen.master.CellMaster.start_up`."""
        started = now_ns_fn()
        self.supervision.operational = False
        warnings: list[str] = []
        buses = self.cell.all_buses
        estimates = tuple(estimate_bus_load(self.cell, k) for k in range(len(buses)))
        for b, est in zip(buses, estimates, strict=True):
            # One bus: the messages as they always read; several: each names its bus.
            on = f" on bus {bus_label(b)}" if len(buses) > 1 else ""
            if est.load > LOAD_REFUSE:
                raise StartupError(
                    BUS_DEVICE,
                    0,
                    "bus",
                    f"estimated worst-case bus load{on} {est.load:.0%} exceeds"
                    f" {LOAD_REFUSE:.0%} ({est.bits_per_cycle:.0f} bits per {est.period_us} us"
                    f" at {est.bitrate} bit/s)",
                )
            if est.load > LOAD_WARN:
                warnings.append(
                    f"estimated worst-case bus load{on} {est.load:.0%} above {LOAD_WARN:.0%}"
                )
        estimate = max(estimates, key=lambda e: e.load)
        self._wait_boot(now_ns_fn, wait_fn)
        reports = []
        for node in self.nodes.values():
            reports.append(
                self.run_blocking(node, self._configure_g(node, warnings), now_ns_fn, wait_fn)
            )
        for node in self.nodes.values():
            self._nmt(o.NmtCommand.START, node.node_id, now_ns_fn)
        deadline = now_ns_fn() + int(self.cell.master.boot_timeout_s * NS_PER_S)
        link = self.link
        while True:
            link.now_ns = now_ns_fn()
            link.pump()
            pending = [n for n in self.nodes.values() if n.nmt_state != o.NmtState.OPERATIONAL]
            if not pending:
                break
            if link.now_ns > deadline:
                n = pending[0]
                raise StartupError(
                    n.name,
                    n.node_id,
                    f"heartbeat 0x{o.HEARTBEAT_BASE + n.node_id:03X}",
                    "no OPERATIONAL heartbeat after NMT start",
                )
            wait_fn(SDO_POLL_S)
        self.start_cyclic()
        return StartupReport(
            tuple(reports),
            estimate,
            tuple(warnings),
            started,
            now_ns_fn(),
            self.sdo_count,
            estimates,
        )

    def _nmt(self, cmd: o.NmtCommand, node_id: int, now_ns_fn: NowFn) -> None:
        self.link.now_ns = now_ns_fn()
        self.link.send(o.NMT_COB_ID, bytes([cmd, node_id]))

    def _wait_boot(self, now_ns_fn: NowFn, wait_fn: WaitFn) -> None:
        for node in self.nodes.values():
            node.booted = False
            node.nmt_state = -1
        link = self.link
        t0 = now_ns_fn()
        listen_end = t0 + int(BOOT_LISTEN_S * NS_PER_S)
        deadline = t0 + int(self.cell.master.boot_timeout_s * NS_PER_S)
        reset_sent = False
        while True:
            link.now_ns = now_ns_fn()
            link.pump()
            pending = [n for n in self.nodes.values() if not n.booted]
            if not pending:
                return
            if not reset_sent and link.now_ns >= listen_end:
                for n in pending:
                    self._nmt(o.NmtCommand.RESET_COMMUNICATION, n.node_id, now_ns_fn)
                reset_sent = True
            if link.now_ns > deadline:
                n = pending[0]
                raise StartupError(
                    n.name,
                    n.node_id,
                    f"boot-up 0x{o.HEARTBEAT_BASE + n.node_id:03X}",
                    f"no boot-up within {self.cell.master.boot_timeout_s} s (node not answering)",
                )
            wait_fn(SDO_POLL_S)

    def _sdo_exchange(
        self, node: Node, request: bytes, now_ns_fn: NowFn, wait_fn: WaitFn
    ) -> bytes | None:
        """Send one SDO request and wait for the answer (blocking); None on timeout."""
        link = self.link
        node.sdo_rx.clear()
        link.now_ns = now_ns_fn()
        link.send(o.SDO_RX_BASE + node.node_id, request)
        self.sdo_count += 1
        deadline = link.now_ns + int(self.cell.master.sdo_timeout_s * NS_PER_S)
        while True:
            link.now_ns = now_ns_fn()
            link.pump()
            if node.sdo_rx:
                return node.sdo_rx.pop(0)
            if link.now_ns > deadline:
                return None
            wait_fn(SDO_POLL_S)

    def run_blocking(
        self, node: Node, steps: SdoSteps[_T], now_ns_fn: NowFn, wait_fn: WaitFn
    ) -> _T:
        """Run a sequence of SDO exchanges to its end, blocking on each answer."""
        try:
            request = next(steps)
            while True:
                request = steps.send(self._sdo_exchange(node, request, now_ns_fn, wait_fn))
        except StopIteration as done:
            return cast("_T", done.value)

    def sdo_read(self, name: str, index: int, sub: int, now_ns_fn: NowFn, wait_fn: WaitFn) -> bytes:
        """Upload ``index:sub`` from node ``name`` (blocking)."""
        node = self.nodes[name]
        return self.run_blocking(node, self.sdo_read_g(node, index, sub), now_ns_fn, wait_fn)

    def sdo_write(
        self, name: str, index: int, sub: int, value: int, now_ns_fn: NowFn, wait_fn: WaitFn
    ) -> None:
        """Download an integer to ``index:sub``, encoded by the node's EDS type (blocking)."""
        node = self.nodes[name]
        self.run_blocking(node, self.sdo_write_g(node, index, sub, value), now_ns_fn, wait_fn)

    # --- SDO sequences ----------------------------------------------------------------

    def _exchange_g(self, node: Node, request: bytes, index: int, sub: int) -> SdoSteps[bytes]:
        """One SDO exchange as a step of a sequence: yields the request, gets the answer."""
        answer = yield request
        if answer is None:
            raise StartupError(
                node.name,
                node.node_id,
                obj(index, sub),
                f"no SDO response within {self.cell.master.sdo_timeout_s} s",
            )
        return answer

    def sdo_read_g(self, node: Node, index: int, sub: int) -> SdoSteps[bytes]:
        """Upload ``index:sub`` (expedited or segmented)."""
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

    def sdo_write_g(self, node: Node, index: int, sub: int, value: int) -> SdoSteps[None]:
        """Download integer ``value`` to ``index:sub`` in the object's EDS type."""
        info = require(node.eds, node.cfg, index, sub)
        code = info.struct_code
        if code is None:
            raise StartupError(node.name, node.node_id, obj(index, sub), "not a numeric object")
        if code.islower() and code != "f" and value >= 1 << (info.bits - 1):
            value -= 1 << info.bits
        data = struct.pack("<" + code, value)
        resp = parse_response(
            (yield from self._exchange_g(node, download_request(index, sub, data), index, sub))
        )
        if resp is None or resp.kind != "download":
            abort = resp.abort_code if resp is not None else 0
            raise SdoError(node.node_id, index, sub, abort, abort_text(abort))

    def _read_u32_g(self, node: Node, index: int, sub: int) -> SdoSteps[int]:
        try:
            data = yield from self.sdo_read_g(node, index, sub)
        except SdoError as exc:
            raise StartupError(node.name, node.node_id, obj(index, sub), str(exc)) from exc
        return int.from_bytes(data[:4].ljust(4, b"\0"), "little")

    def _write_g(
        self,
        node: Node,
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
            yield from self.sdo_write_g(node, index, sub, value)
        except SdoError as exc:
            if warnings is not None and exc.code in OPTIONAL_ABSENT:
                warnings.append(f"{node.name}: optional {obj(index, sub)} absent in the device")
                return
            raise StartupError(node.name, node.node_id, obj(index, sub), str(exc)) from exc

    def _skipped(self, node: Node, index: int, sub: int, warnings: list[str]) -> None:
        """Say that optional ``index:sub`` is not in the node's EDS and is left alone."""
        text = (
            f"{node.name} (id {node.node_id}): optional {obj(index, sub)} not in the EDS"
            f" {node.eds.path.name}: skipped"
        )
        warnings.append(text)
        log.warning("%s", text)

    def _configure_g(self, node: Node, warnings: list[str]) -> SdoSteps[NodeReport]:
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
            check_mode(node, o.OperationMode.CYCLIC_SYNC_POSITION, modes, "device")
        elif (
            role is NodeRole.BELT_DRIVE
            and node.eds.has(o.SUPPORTED_DRIVE_MODES)
            and eds_drive_modes(node.eds) is None
        ):
            modes = yield from self._read_u32_g(node, o.SUPPORTED_DRIVE_MODES, 0)
            check_mode(node, o.OperationMode.PROFILE_VELOCITY, modes, "device")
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
                    info = require(node.eds, node.cfg, index, sub)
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
        elif role is NodeRole.AXIS or role is NodeRole.BELT_DRIVE:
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

    def _check_display_g(self, node: Node, mode: o.OperationMode) -> SdoSteps[None]:
        """Wait (bounded) until 0x6061 shows the mode written to 0x6060: a drive may take
        a few cycles to switch."""
        if not node.eds.has(o.MODES_OF_OPERATION_DISPLAY):
            return
        link = self.link
        start = link.now_ns
        timeout_ns = int(MODE_DISPLAY_TIMEOUT_S * NS_PER_S)
        reads = 0
        while True:
            raw = (yield from self._read_u32_g(node, o.MODES_OF_OPERATION_DISPLAY, 0)) & 0xFF
            reads += 1
            shown = raw - INT8_RANGE if raw >= INT8_SIGN else raw
            if shown == mode:
                return
            if link.now_ns - start > timeout_ns:
                raise StartupError(
                    node.name,
                    node.node_id,
                    obj(o.MODES_OF_OPERATION_DISPLAY, 0),
                    f"modes of operation display 0x6061 is {shown}, not the {int(mode)}"
                    f" ({mode.name}) written to 0x6060, after {MODE_DISPLAY_TIMEOUT_S} s"
                    f" ({reads} reads)",
                )

    # --- re-configuration of a node that reset (while cyclic) --------------------------

    def begin_reconfig(self, node: Node) -> None:
        """Configure ``node`` again as at start-up, one SDO exchange per cycle, then
        start it (the boot-slave process of a CANopen manager). Nothing moves
        meanwhile: the node's TPDOs are missing, so the cell is in FAULT."""
        warnings: list[str] = []
        rec = Reconfig(node, self._configure_g(node, warnings), warnings=warnings)
        self.pending[node.name] = rec
        log.warning("node %s (%d) reset: configuring it again", node.name, node.node_id)
        self._step(rec, None, first=True)

    def _step(self, rec: Reconfig, answer: bytes | None, first: bool = False) -> None:
        node = rec.node
        rec.sent_cycle = -1
        try:
            rec.request = next(rec.steps) if first else rec.steps.send(answer)
        except StopIteration:
            del self.pending[node.name]
            self.nmt_start.append(node.node_id)
            self.restart_cyclic(node)
            log.warning(
                "node %s (%d) configured again%s",
                node.name,
                node.node_id,
                f" ({'; '.join(rec.warnings)})" if rec.warnings else "",
            )
        except (StartupError, SdoError, EdsError) as exc:
            del self.pending[node.name]
            self.link.fault(
                node.name,
                node.node_id,
                FAULT_CODE_NODE_RESET,
                0.0,
                f"configuring the node again after its reset failed: {exc}",
                FaultKind.NODE_RESET,
            )

    def advance(self, cycle: int) -> None:
        """Feed each outstanding answer (or its timeout) to its sequence (in read)."""
        timeout = max(1, round(self.cell.master.sdo_timeout_s * NS_PER_S / self.period_ns))
        for rec in list(self.pending.values()):
            if rec.sent_cycle < 0:
                continue
            node = rec.node
            if node.sdo_rx:
                self._step(rec, node.sdo_rx.pop(0))
            elif cycle - rec.sent_cycle > timeout:
                self._step(rec, None)

    def send_pending(self, cycle: int) -> None:
        """Send each sequence's next request and the NMT starts due (in write, after
        the cyclic frames)."""
        link = self.link
        for rec in self.pending.values():
            if rec.request is not None and rec.sent_cycle < 0:
                rec.node.sdo_rx.clear()
                link.send(o.SDO_RX_BASE + rec.node.node_id, rec.request)
                self.sdo_count += 1
                rec.request = None
                rec.sent_cycle = cycle
        while self.nmt_start:
            link.send(o.NMT_COB_ID, bytes([o.NmtCommand.START, self.nmt_start.pop(0)]))

    # --- shut-down --------------------------------------------------------------------

    def shut_down(
        self, now_ns_fn: NowFn, wait_fn: WaitFn, heartbeat: tuple[int, bytes]
    ) -> tuple[str, ...]:
        """See :meth:`drivers.canopen.master.CellMaster.shut_down`; ``heartbeat`` is the
        master's heartbeat frame, sent before each node is disarmed."""
        problems: list[str] = []
        link = self.link
        self.supervision.operational = False
        for node in self.nodes.values():
            link.now_ns = now_ns_fn()
            link.send(heartbeat[0], heartbeat[1])
            if not node.eds.has(o.CONSUMER_HEARTBEAT_TIME, 1):
                continue
            try:
                self.run_blocking(
                    node,
                    self.sdo_write_g(node, o.CONSUMER_HEARTBEAT_TIME, 1, 0),
                    now_ns_fn,
                    wait_fn,
                )
            except (StartupError, SdoError) as exc:
                problems.append(f"{node.name}: heartbeat consumer not disarmed: {exc}")
        link.now_ns = now_ns_fn()
        link.send(o.NMT_COB_ID, bytes([o.NmtCommand.PRE_OPERATIONAL, 0]))
        return tuple(problems)
