"""What the cyclic task exchanges with the field bus: the input image and the command.

:class:`FieldImage` is an immutable snapshot built by :meth:`CellMaster.read` every
cycle; :class:`FieldCommand` is what :meth:`CellMaster.write` sends. Named tuples
keep both cheap to build in the 2 ms cycle.

Units: positions mm, velocities mm/s, times ns. Axis values are in AXIS coordinates
(machine = axis + ``offset_mm`` of the axis in ``config/cell.yaml``).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from typing import NamedTuple

from drivers.canopen.cia402 import DriveRequest, DriveState


class FaultKind(enum.Enum):
    """Where a :class:`Fault` comes from."""

    EMCY = "emcy"
    """An EMCY frame from a node; ``code`` is its error code."""
    HEARTBEAT_LOST = "heartbeat_lost"
    """No heartbeat within the consumer time (factor x producer time); value = ms since."""
    TPDO_MISSING = "tpdo_missing"
    """A cyclic TPDO missed ``tpdo_missing_cycles`` SYNCs in a row; value = cycles."""
    FOLLOWING_ERROR = "following_error"
    """|actual - delayed demand| beyond ``following_error_window_mm``; value = error mm."""
    SOFT_LIMIT = "soft_limit"
    """A setpoint outside the software limits (or the belt speed limit) was clamped;
    value = the requested value (mm or mm/s)."""
    DRIVE_FAULT = "drive_fault"
    """A drive's statusword entered FAULT / FAULT REACTION ACTIVE; value = statusword."""
    NODE_RESET = "node_reset"
    """A node sent a boot-up message while in operation (it lost its configuration)."""
    BUS_ERROR = "bus_error"
    """Error frames on the bus; value = error frames this cycle."""
    BUS_SILENT = "bus_silent"
    """Nothing received for ``tpdo_missing_cycles`` cycles; value = cycles."""
    ENCODER_JUMP = "encoder_jump"
    """One cycle's belt travel beyond ``belt.max_encoder_step_mm``; value = step mm."""
    ENCODER_FROZEN = "encoder_frozen"
    """The belt drive moves but the encoder count did not change for
    ``belt.frozen_cycles``; value = cycles."""


class Fault(NamedTuple):
    """One fault detected this cycle.

    Attributes:
        device: node name from the cell file (``axis_x``, ``belt_encoder``, ...) or
            ``bus``.
        node_id: CANopen node id (0 for the bus).
        code: CiA 301 style error code (the EMCY code, or 0x8130 heartbeat, 0x8250
            PDO timeout, 0x8611 following error, 0xFF01 software limit, ...).
        value: the measured value that tripped it (unit per :class:`FaultKind`).
        text: readable description.
        kind: the source of the fault.
    """

    device: str
    node_id: int
    code: int
    value: float
    text: str
    kind: FaultKind


class AxisImage(NamedTuple):
    """One CSP axis as read this cycle (axis coordinates, mm)."""

    name: str
    node_id: int
    state: DriveState
    operation_enabled: bool
    fault: bool
    statusword: int
    position_mm: float
    """Position actual 0x6064 at the last SYNC."""
    velocity_mm_s: float
    """From the position difference between the last two SYNCs."""
    demand_mm: float
    """The setpoint the actual position is compared with (sent 3 cycles ago)."""
    following_error_mm: float
    """demand_mm - position_mm (0 while the axis is not following)."""
    fresh: bool
    """A TPDO arrived for the last SYNC."""
    online: bool
    """Heartbeat within the consumer time and TPDOs not missing."""


class BeltImage(NamedTuple):
    """The belt: encoder (CiA 406) and the belt drive (CiA 402, PV)."""

    encoder_counts: int
    """Unwrapped count (int, no 32-bit wrap)."""
    encoder_raw: int
    """The 32-bit count 0x6004 as received."""
    position_mm: float
    """Belt travel since the first encoder sample (mm) at the last SYNC sent: without a
    sample this cycle, the last one extrapolated along the velocity (at most 4 cycles)."""
    velocity_mm_s: float
    """Belt velocity from the encoder (mean over the last 8 cycles)."""
    encoder_fresh: bool
    drive_state: DriveState
    drive_operation_enabled: bool
    drive_velocity_mm_s: float
    """Velocity actual 0x606C of the belt drive, mm/s of belt."""
    online: bool


class IoImage(NamedTuple):
    """Digital inputs of the I/O module (CiA 401 0x6000), decoded by the cell file."""

    light_barrier: bool
    """True while an object interrupts the beam (active-high setting honoured)."""
    estop_ok: bool
    """True while the e-stop chain is closed (False as well when the input is stale)."""
    guard_closed: bool
    inputs_raw: int
    fresh: bool
    online: bool


class BusHealth(NamedTuple):
    """The bus as seen this cycle."""

    ok: bool
    """No node lost, no error frame this cycle, not silent."""
    rx_frames: int
    """Frames received since the last read."""
    error_frames_total: int
    silent_cycles: int
    """Cycles in a row with nothing received."""
    nodes_lost: tuple[str, ...]
    """Nodes with heartbeat lost or TPDOs missing."""


class FieldImage(NamedTuple):
    """Everything the cyclic task reads from the bus in one cycle (immutable)."""

    t_ns: int
    cycle: int
    axes: Mapping[str, AxisImage]
    """By axis name (``x``, ``y``, ``z``, ``tilt``)."""
    belt: BeltImage
    io: IoImage
    bus: BusHealth
    faults: tuple[Fault, ...]
    """Faults that appeared this cycle (each reported once, on its rising edge)."""

    @property
    def all_axes_enabled(self) -> bool:
        return all(a.operation_enabled for a in self.axes.values())


class AxisCommand(NamedTuple):
    """Setpoint and state request of one axis (axis coordinates, mm)."""

    target_mm: float
    request: DriveRequest = DriveRequest.ENABLE


class BeltCommand(NamedTuple):
    """Belt drive: target velocity (mm/s of belt) and state request."""

    velocity_mm_s: float
    request: DriveRequest = DriveRequest.ENABLE


class Outputs(NamedTuple):
    """Digital outputs of the I/O module (bits from the cell file)."""

    camera_trigger: bool = False
    laser: bool = False
    led: bool = False
    raking_led: bool = False
    water_jet: bool = False
    spindle: bool = False
    diverter: bool = False
    heads: int = 0
    """Further output bits (0-15) already in place: the treatment heads of a cell with
    several tool stations."""


class FieldCommand(NamedTuple):
    """What :meth:`CellMaster.write` sends this cycle.

    An axis missing from ``axes`` keeps its previous command (initially: hold the
    actual position, DISABLE).
    """

    axes: Mapping[str, AxisCommand]
    belt: BeltCommand = BeltCommand(0.0, DriveRequest.DISABLE)
    outputs: Outputs = Outputs()
