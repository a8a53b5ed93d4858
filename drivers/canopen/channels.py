"""The per-role channels of the master: what a node's TPDO means and what its RPDO says.

One channel per role of :class:`~drivers.config.NodeRole`, each decoding its nodes'
TPDO into its part of the :class:`~drivers.canopen.image.FieldImage` and encoding its
part of the :class:`~drivers.canopen.image.FieldCommand` into the RPDO:

* :class:`AxisChannel` (CiA 402, cyclic synchronous position): statusword and
  position; the following error against the demand sent :data:`CSP_DEAD_CYCLES`
  earlier; controlword and target, clamped to the software limits.
* :class:`BeltChannel` (the belt drive, CiA 402 profile velocity, and the CiA 406
  encoder): the encoder's unwrapped count, its jumps and freezes, the belt velocity
  over :data:`BELT_VELOCITY_WINDOW` samples; controlword and velocity.
* :class:`IoChannel` (CiA 401): the input byte; the output byte.

A channel reports what it finds as faults through the master's
:class:`~drivers.canopen.link.Link` and emits its RPDO as ``(cob, data)``.

Timing of CSP: the RPDO sent in cycle n is actuated by the drive at SYNC n+1 and
reached at SYNC n+2; its TPDO is read in cycle n+3. The following error compares the
actual position with the demand sent :data:`CSP_DEAD_CYCLES` cycles earlier (the
smallest of the errors against the demands one cycle either side, so a TPDO that
arrives one cycle early or late does not count as an error).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from typing import Final

from drivers.canopen import objects as o
from drivers.canopen.cia402 import DriveRequest, DriveState, decode_statusword, next_controlword
from drivers.canopen.image import (
    AxisCommand,
    AxisImage,
    BeltCommand,
    BeltImage,
    FaultKind,
    IoImage,
    Outputs,
)
from drivers.canopen.layout import Node, Pdo
from drivers.canopen.link import Link
from drivers.config import AxisSettings, FieldbusSettings
from drivers.units import NS_PER_S, counts_to_mm, mm_to_counts

CSP_DEAD_CYCLES: Final = 3
"""Cycles from writing a CSP setpoint to reading the position that reached it."""
DEMAND_RING: Final = 16
BELT_VELOCITY_WINDOW: Final = 8
"""Cycles the belt velocity is averaged over."""
MAX_LATE_TPDO_CYCLES: Final = 4
"""How many cycles late a TPDO may be and still be compared with its own demand."""

Emit = Callable[[tuple[int, bytes]], None]
"""Where a channel puts its RPDO ``(cob, data)`` (the master's frames of the cycle)."""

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
_SW_FOLLOWING_ERROR: Final = int(o.Statusword.FOLLOWING_ERROR)


def _pdo(node: Node, pdo: Pdo | None) -> Pdo:
    if pdo is None:
        raise ValueError(f"node {node.name}: its role maps no such PDO")
    return pdo


def _soft_limit(link: Link, node: Node, value: float, text: str) -> None:
    """A setpoint of ``node`` beyond its limit (``value`` as requested) was clamped."""
    link.fault(node.name, node.node_id, o.EMCY_SOFTWARE_LIMIT, value, text, FaultKind.SOFT_LIMIT)


def _codecs(node: Node) -> tuple[struct.Struct, struct.Struct, int]:
    """The node's TPDO codec, its RPDO codec and the RPDO's COB-ID."""
    rpdo = _pdo(node, node.rpdo)
    return _pdo(node, node.tpdo).codec, rpdo.codec, rpdo.cob_id


class AxisChannel:
    """One CSP axis drive.

    Args:
        name: the axis (``x``, ``y``, ``z``).
        cfg: its settings (counts per mm, limits, following-error window).
        node: its node (the TPDO and RPDO of :data:`~drivers.canopen.layout.AXIS_TPDO`,
            :data:`~drivers.canopen.layout.AXIS_RPDO`).
        link: where faults go.
        period_ns: the cycle period.
        dead_cycles: cycles from a setpoint written to the position read that reached it.
    """

    def __init__(
        self,
        name: str,
        cfg: AxisSettings,
        node: Node,
        link: Link,
        period_ns: int,
        dead_cycles: int,
    ) -> None:
        self.name = name
        self.cfg = cfg
        self.node = node
        self.link = link
        self.period_ns = period_ns
        self.dead_cycles = dead_cycles
        self.tpdo, self.rpdo, self.cob_id = _codecs(node)
        cpm = cfg.counts_per_mm
        self.min_counts = mm_to_counts(cfg.min_mm, cpm)
        self.max_counts = mm_to_counts(cfg.max_mm, cpm)
        self.fe_window_counts = cfg.following_error_window_mm * cpm
        self.statusword = 0
        self.state = DriveState.UNKNOWN
        self.position = 0
        self.prev_cycle = 0
        self.have_position = False
        self.velocity_mm_s = 0.0
        self.controlword = 0
        self.command = AxisCommand(0.0, DriveRequest.DISABLE)
        self.demand = [0] * DEMAND_RING
        self.last_target: int | None = None
        """The target (counts) of the last RPDO sent in operation enabled (None: none)."""
        self.enabled_cycles = 0
        self.fe_active = False
        self.limit_active = False
        self.fault_seen = False
        self.decoded_sw = -1
        """The statusword ``state`` was decoded from (-1: none yet)."""
        self.cw_memo: tuple[DriveState, DriveRequest, int, int] | None = None
        """Last (state, request, previous controlword) -> controlword of the axis."""

    def restart(self) -> None:
        """The cyclic phase begins again (start-up, or the drive configured again)."""
        self.have_position = False
        self.enabled_cycles = 0
        self.command = AxisCommand(0.0, DriveRequest.DISABLE)
        self.fault_seen = False

    def image(self, cycle: int) -> AxisImage:
        """This cycle's image of the axis, from its TPDO if one arrived."""
        node = self.node
        cpm = self.cfg.counts_per_mm
        fresh = node.tpdo_ok
        late = 0
        if fresh:
            sw, pos = self.tpdo.unpack_from(node.tpdo_data)
            if self.have_position:
                # Reads without a fresh TPDO before this one: it may answer any SYNC
                # since the last one seen, so as many more demands are candidates.
                late = cycle - self.prev_cycle - 1
                if late > MAX_LATE_TPDO_CYCLES:
                    late = MAX_LATE_TPDO_CYCLES
            self.statusword = sw
            if sw != self.decoded_sw:
                self.state = decode_statusword(sw)
                self.decoded_sw = sw
            if self.have_position:
                gap = cycle - self.prev_cycle
                if gap < 1:
                    gap = 1
                self.velocity_mm_s = counts_to_mm(pos - self.position, cpm) / (
                    gap * self.period_ns / NS_PER_S
                )
            self.position = pos
            self.prev_cycle = cycle
            self.have_position = True
        state = self.state
        enabled = state is _OPERATION_ENABLED
        faulted = state is _FAULT or state is _FAULT_REACTION_ACTIVE
        if faulted and not self.fault_seen:
            self.link.fault(
                node.name,
                node.node_id,
                0,
                float(self.statusword),
                f"drive state {state.value} (statusword 0x{self.statusword:04X})",
                FaultKind.DRIVE_FAULT,
            )
        self.fault_seen = faulted
        if enabled:
            if fresh:
                self.enabled_cycles += 1
        else:
            self.enabled_cycles = 0
        ring = self.demand
        dead = self.dead_cycles
        demand = ring[(cycle - dead) % DEMAND_RING]
        error_counts = 0.0
        if enabled and self.enabled_cycles > dead + 1 and fresh:
            position = self.position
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
            over = abs(error_counts) > self.fe_window_counts
            # The drive's own window (0x6065, set from the cell file) sees the
            # instantaneous error, whatever the bus timing.
            by_drive = not over and self.statusword & _SW_FOLLOWING_ERROR != 0
            over = over or by_drive
            if over and not self.fe_active:
                window_mm = self.cfg.following_error_window_mm
                self.link.fault(
                    node.name,
                    node.node_id,
                    o.EMCY_FOLLOWING_ERROR,
                    # The drive says beyond its window; the master's estimate lags.
                    math.copysign(window_mm, error_counts)
                    if by_drive
                    else counts_to_mm(error_counts, cpm),
                    f"following error beyond {window_mm} mm reported by"
                    f" the drive (statusword 0x{self.statusword:04X}; demand - actual"
                    f" {counts_to_mm(error_counts, cpm):.3f} mm)"
                    if by_drive
                    else f"following error {counts_to_mm(error_counts, cpm):.3f} mm beyond"
                    f" {window_mm} mm",
                    FaultKind.FOLLOWING_ERROR,
                )
            self.fe_active = over
        elif not enabled:
            self.fe_active = False
        online = not (node.hb_lost or node.tpdo_missing)
        return _new_tuple(
            AxisImage,
            (
                self.name,
                node.cfg.node_id,
                state,
                enabled,
                faulted,
                self.statusword,
                counts_to_mm(self.position, cpm),
                self.velocity_mm_s,
                counts_to_mm(demand, cpm),
                counts_to_mm(error_counts, cpm),
                fresh,
                online,
            ),
        )

    def write(self, cycle: int, emit: Emit) -> None:
        """Emit the RPDO for :attr:`command` (controlword and target)."""
        c = self.command
        state = self.state
        request = c.request
        # next_controlword() is a pure function: reuse its last answer for the same inputs.
        memo = self.cw_memo
        if (
            memo is not None
            and memo[0] is state
            and memo[1] is request
            and memo[2] == self.controlword
        ):
            cw = memo[3]
        else:
            cw = next_controlword(state, request, self.controlword)
            self.cw_memo = (state, request, self.controlword, cw)
        self.controlword = cw
        if state is _OPERATION_ENABLED and (request is _ENABLE or request is _HALT):
            # Enabled, or halting along the cell's braking setpoints: the cell's target
            # (never the actual position, which lags the demand by the bus dead time:
            # sent as a target it would be a step back).
            finite = math.isfinite(c.target_mm)
            # A setpoint that is not a number never reaches the drive: it holds.
            target = mm_to_counts(c.target_mm, self.cfg.counts_per_mm) if finite else self.position
            clamped = target  # min(max(target, min_counts), max_counts) written out
            if clamped < self.min_counts:
                clamped = self.min_counts
            if clamped > self.max_counts:
                clamped = self.max_counts
            if clamped != target or not finite:
                if not self.limit_active:
                    self.limit_active = True
                    _soft_limit(
                        self.link,
                        self.node,
                        c.target_mm,
                        f"axis {self.name} target {c.target_mm:.3f} mm outside"
                        f" [{self.cfg.min_mm}, {self.cfg.max_mm}] mm: "
                        + ("clamped" if finite else "holding"),
                    )
            else:
                self.limit_active = False
            target = clamped
            self.last_target = target
        else:
            target = self.position
            self.last_target = None
        self.demand[cycle % DEMAND_RING] = target
        emit((self.cob_id, self.rpdo.pack(cw, target)))

    def bridge(self, slots: int, emit: Emit) -> None:
        """Before the first SYNC after ``slots`` slots without one: the target the drive
        should take at that SYNC, one slot's step short of this cycle's.

        Without it the drive takes the target still pending from before the gap (sent
        for the slot after it): behind where the drive went on along its last step, so
        its reference steps back, then forward by the whole gap in one period. Nothing
        is emitted unless the axis is enabled, its command is a finite target and a
        target was sent before the gap.
        """
        last = self.last_target
        c = self.command
        request = c.request
        if (
            last is None
            or slots < 2
            or self.state is not _OPERATION_ENABLED
            or not (request is _ENABLE or request is _HALT)
            or not math.isfinite(c.target_mm)
        ):
            return
        target = mm_to_counts(c.target_mm, self.cfg.counts_per_mm)
        if target < self.min_counts:
            target = self.min_counts
        if target > self.max_counts:
            target = self.max_counts
        pre = target - round((target - last) / slots)
        emit((self.cob_id, self.rpdo.pack(self.controlword, pre)))

    def write_skipped(self) -> None:
        """No RPDO went out this cycle (its outputs were stale): the demands the drive
        follows are not the ring's, so the following-error check waits until the
        setpoint pipeline has refilled, as after a gap."""
        self.enabled_cycles = 0


class BeltChannel:
    """The belt: its drive (profile velocity) and its encoder (CiA 406).

    Args:
        cell: the machine (the belt section: counts per mm, limits, divider).
        drive: the belt drive's node.
        encoder: the encoder's node.
        link: where faults go.
        period_ns: the cycle period.
    """

    def __init__(
        self, cell: FieldbusSettings, drive: Node, encoder: Node, link: Link, period_ns: int
    ) -> None:
        self.bcfg = cell.belt
        self.drive = drive
        self.encoder = encoder
        self.link = link
        self.period_ns = period_ns
        self.drive_tpdo, self.drive_rpdo, self.cob_id = _codecs(drive)
        self.encoder_tpdo = _pdo(encoder, encoder.tpdo).codec
        self.controlword = 0
        self.command = BeltCommand(0.0, DriveRequest.DISABLE)
        self.state = DriveState.UNKNOWN
        self.statusword = 0
        self.velocity_mm_s = 0.0
        """The drive's actual velocity."""
        self.limit_active = False
        self.fault_seen = False
        self.enc_raw = 0
        self.enc_unwrapped = 0
        self.enc_origin: int | None = None
        self.enc_resync = False
        """The encoder reset: take its next count as the same position."""
        self.enc_sync_ns = 0
        self.sync_sent_ns = 0
        self.sync_due_ns = 0
        """The slot of the last SYNC sent, or of one that was due but not sent."""
        """Time of the last SYNC sent: the TPDOs read next answer it (ns)."""
        self.enc_history = [0] * _ENC_HISTORY
        self.enc_history_ns = [0] * _ENC_HISTORY
        self.enc_samples = 0
        self.enc_still_cycles = 0
        self.enc_frozen_active = False

    def restart(self) -> None:
        """The cyclic phase begins (start-up): the encoder's origin is its next count."""
        self.enc_origin = None
        self.enc_samples = 0
        self.fault_seen = False

    def image(self) -> BeltImage:
        """This cycle's image of the belt, from the TPDOs that arrived."""
        bcfg = self.bcfg
        dnode = self.drive
        link = self.link
        if dnode.tpdo_ok:
            sw, vel = self.drive_tpdo.unpack_from(dnode.tpdo_data)
            self.statusword = sw
            self.state = decode_statusword(sw)
            self.velocity_mm_s = counts_to_mm(vel, bcfg.drive_counts_per_mm)
        faulted = self.state is _FAULT or self.state is _FAULT_REACTION_ACTIVE
        if faulted and not self.fault_seen:
            link.fault(
                dnode.name,
                dnode.node_id,
                0,
                float(self.statusword),
                f"drive state {self.state.value} (statusword 0x{self.statusword:04X})",
                FaultKind.DRIVE_FAULT,
            )
        self.fault_seen = faulted
        enode = self.encoder
        fresh = enode.tpdo_ok
        cpm = bcfg.encoder_counts_per_mm
        if fresh:
            (raw,) = self.encoder_tpdo.unpack_from(enode.tpdo_data)
            raw &= _ENC_MASK
            if self.enc_origin is None:
                self.enc_unwrapped = raw
                self.enc_origin = raw
                delta = 0
            elif self.enc_resync:
                # The encoder reset and counts from its default again: go on from
                # here (the travel while it was down is unknown, and was a fault).
                self.enc_resync = False
                delta = 0
            else:
                delta = ((raw - self.enc_raw + _ENC_HALF) % _ENC_MODULUS) - _ENC_HALF
                self.enc_unwrapped += delta
                # Cycles between the SYNCs the two samples answer (a late or lost cycle
                # of the controller spreads the same travel over more time).
                gap = (self.sync_sent_ns - self.enc_sync_ns) / self.period_ns
                if gap < 1.0:
                    gap = 1.0
                step_mm = counts_to_mm(abs(delta), cpm) / gap
                if step_mm > bcfg.max_encoder_step_mm:
                    link.fault(
                        enode.name,
                        enode.node_id,
                        o.EMCY_POSITION_SENSOR,
                        step_mm,
                        f"encoder jump of {step_mm:.1f} mm in one cycle",
                        FaultKind.ENCODER_JUMP,
                    )
                moving = abs(self.velocity_mm_s) * self.period_ns / NS_PER_S * cpm >= 1.0
                if delta == 0 and moving:
                    self.enc_still_cycles += 1
                    if self.enc_still_cycles >= bcfg.frozen_cycles and not self.enc_frozen_active:
                        self.enc_frozen_active = True
                        link.fault(
                            enode.name,
                            enode.node_id,
                            o.EMCY_POSITION_SENSOR,
                            float(self.enc_still_cycles),
                            f"encoder frozen for {self.enc_still_cycles} cycles while the belt"
                            " drive moves",
                            FaultKind.ENCODER_FROZEN,
                        )
                else:
                    self.enc_still_cycles = 0
                    self.enc_frozen_active = False
            self.enc_raw = raw
            sync_ns = self.enc_sync_ns = self.sync_sent_ns
            slot = self.enc_samples % _ENC_HISTORY
            self.enc_history[slot] = self.enc_unwrapped
            self.enc_history_ns[slot] = sync_ns
            self.enc_samples += 1
        velocity = 0.0
        samples = self.enc_samples
        k = samples - 1  # min(samples - 1, BELT_VELOCITY_WINDOW) written out
        if k > BELT_VELOCITY_WINDOW:
            k = BELT_VELOCITY_WINDOW
        if k > 0:
            hist, when = self.enc_history, self.enc_history_ns
            i_new = (samples - 1) % _ENC_HISTORY
            i_old = (samples - 1 - k) % _ENC_HISTORY
            span_ns = when[i_new] - when[i_old]  # at least one period
            if span_ns < self.period_ns:
                span_ns = self.period_ns
            velocity = counts_to_mm(hist[i_new] - hist[i_old], cpm) / (span_ns / NS_PER_S)
        origin = self.enc_origin if self.enc_origin is not None else self.enc_unwrapped
        online = not (enode.hb_lost or enode.tpdo_missing or dnode.hb_lost or dnode.tpdo_missing)
        position = counts_to_mm(self.enc_unwrapped - origin, cpm)
        if not fresh and samples > 1:
            # No sample answered the last SYNC (the encoder's TPDO is late): the belt
            # went on meanwhile. Held, the travel would step back by a cycle's worth
            # and forward again, and the belt-compensated setpoints with it.
            age = (self.sync_due_ns - self.enc_sync_ns) / self.period_ns
            if age > MAX_LATE_TPDO_CYCLES:
                age = float(MAX_LATE_TPDO_CYCLES)
            if age > 0.0:
                position += velocity * age * self.period_ns / NS_PER_S
        return _new_tuple(
            BeltImage,
            (
                self.enc_unwrapped,
                self.enc_raw,
                position,
                velocity,
                fresh,
                self.state,
                self.state is _OPERATION_ENABLED,
                self.velocity_mm_s,
                online,
            ),
        )

    def write(self, emit: Emit) -> None:
        """Emit the drive's RPDO for :attr:`command` (controlword and velocity)."""
        bcfg = self.bcfg
        c = self.command
        cw = next_controlword(self.state, c.request, self.controlword)
        self.controlword = cw
        v = c.velocity_mm_s
        limited = min(max(v, -bcfg.max_speed_mm_s), bcfg.max_speed_mm_s)
        if limited != v:
            if not self.limit_active:
                self.limit_active = True
                _soft_limit(
                    self.link,
                    self.drive,
                    v,
                    f"belt velocity {v:.1f} mm/s beyond {bcfg.max_speed_mm_s} mm/s: clamped",
                )
        else:
            self.limit_active = False
        if c.request is not DriveRequest.ENABLE:
            limited = 0.0
        counts = mm_to_counts(limited, bcfg.drive_counts_per_mm)
        emit((self.cob_id, self.drive_rpdo.pack(cw, counts)))


class IoChannel:
    """The CiA 401 I/O module: one input byte, two output bytes.

    Args:
        cell: the machine (the I/O section: which bit is which).
        node: the module's node.
    """

    def __init__(self, cell: FieldbusSettings, node: Node) -> None:
        self.node = node
        self.ins = cell.io.inputs
        self.tpdo, self.rpdo, self.cob_id = _codecs(node)
        self.inputs = 0
        out = cell.io.outputs
        self.out_bits = (
            1 << out.camera_trigger,
            1 << out.laser,
            1 << out.led,
            1 << out.raking_led,
            1 << out.water_jet,
            1 << out.spindle,
            1 << out.diverter if out.diverter is not None else 0,
        )

    def image(self) -> IoImage:
        """This cycle's inputs (the last ones received if no TPDO came)."""
        node = self.node
        fresh = node.tpdo_ok
        if fresh:
            (self.inputs,) = self.tpdo.unpack_from(node.tpdo_data)
        ins = self.ins
        raw = self.inputs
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

    def write(self, out: Outputs, emit: Emit) -> None:
        """Emit the RPDO of the outputs."""
        b = self.out_bits
        value = (
            (b[0] if out.camera_trigger else 0)
            | (b[1] if out.laser else 0)
            | (b[2] if out.led else 0)
            | (b[3] if out.raking_led else 0)
            | (b[4] if out.water_jet else 0)
            | (b[5] if out.spindle else 0)
            | (b[6] if out.diverter else 0)
            | out.heads
        )
        emit((self.cob_id, self.rpdo.pack(value & 0xFF, value >> 8 & 0xFF)))
