"""The machine: ``config/cell.yaml`` loaded into frozen, typed objects.

Positions are in the machine frame M (mm): X along the belt (downstream
positive), Y across, Z up, origin on the belt surface under the light barrier.
An axis position converts to M by ``machine = axis + offset_mm``.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controller.configuration.schema import RuleError, cross_check, load, rule


class BusInterface(enum.StrEnum):
    SOCKETCAN = "socketcan"
    VIRTUAL = "virtual"
    UDP_MULTICAST = "udp_multicast"
    LOCKSTEP = "lockstep"


class NodeRole(enum.StrEnum):
    AXIS = "axis"
    BELT_DRIVE = "belt_drive"
    ENCODER = "encoder"
    IO = "io"


@dataclass(frozen=True)
class BusConfig:
    """python-can bus: ``interface`` and ``channel`` plus extra keyword ``options``."""

    interface: BusInterface
    channel: str
    bitrate: int = field(default=1_000_000, metadata=rule(gt=0, le=8_000_000))
    fd: bool = False
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RealtimeConfig:
    fifo_priority: int = field(default=80, metadata=rule(ge=0, le=99))
    cpu_affinity: tuple[int, ...] = ()
    mlockall: bool = True
    spin_us: int = field(default=150, metadata=rule(ge=0, le=1000))


@dataclass(frozen=True)
class CycleConfig:
    """The cyclic tasks: the fast field-bus scan and the slow housekeeping."""

    period_us: int = field(default=2000, metadata=rule(ge=250, le=100_000))
    housekeeping_period_us: int = field(default=100_000, metadata=rule(gt=0))
    watchdog_sensitivity: int = field(default=5, metadata=rule(ge=1, le=1000))
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)

    def __post_init__(self) -> None:
        if self.housekeeping_period_us % self.period_us:
            raise RuleError(
                "housekeeping_period_us",
                self.housekeeping_period_us,
                f"must be a whole multiple of cycle.period_us = {self.period_us}",
            )


@dataclass(frozen=True)
class MasterConfig:
    """The CANopen master (this controller) and its supervision times."""

    node_id: int = field(default=127, metadata=rule(ge=1, le=127))
    heartbeat_ms: int = field(default=50, metadata=rule(gt=0, le=65535))
    slave_heartbeat_ms: int = field(default=50, metadata=rule(gt=0, le=65535))
    consumer_factor: float = field(default=3.0, metadata=rule(ge=1.5, le=20.0))
    boot_timeout_s: float = field(default=5.0, metadata=rule(gt=0))
    sdo_timeout_s: float = field(default=0.3, metadata=rule(gt=0))
    tpdo_missing_cycles: int = field(default=3, metadata=rule(ge=1, le=1000))


@dataclass(frozen=True)
class NodeConfig:
    name: str
    node_id: int = field(metadata=rule(ge=1, le=127))
    role: NodeRole
    eds: str


@dataclass(frozen=True)
class AxisConfig:
    """One linear (or tilt) axis driven by a CiA 402 drive in CSP."""

    node: str
    counts_per_mm: float = field(metadata=rule(gt=0))
    min_mm: float
    max_mm: float
    offset_mm: float = 0.0
    max_velocity_mm_s: float = field(default=1000.0, metadata=rule(gt=0))
    max_acceleration_mm_s2: float = field(default=10_000.0, metadata=rule(gt=0))
    max_jerk_mm_s3: float = field(default=500_000.0, metadata=rule(gt=0))
    quick_stop_deceleration_mm_s2: float = field(default=20_000.0, metadata=rule(gt=0))
    following_error_window_mm: float = field(default=2.0, metadata=rule(gt=0))
    park_mm: float = 0.0

    def __post_init__(self) -> None:
        if self.min_mm >= self.max_mm:
            raise RuleError("min_mm", self.min_mm, f"must be < max_mm = {self.max_mm}")
        if not self.min_mm <= self.park_mm <= self.max_mm:
            raise RuleError(
                "park_mm", self.park_mm, f"must lie within [{self.min_mm}, {self.max_mm}]"
            )


@dataclass(frozen=True)
class BeltConfig:
    drive: str
    encoder: str
    encoder_counts_per_mm: float = field(metadata=rule(gt=0))
    drive_counts_per_mm: float = field(metadata=rule(gt=0))
    max_speed_mm_s: float = field(default=600.0, metadata=rule(gt=0))
    acceleration_mm_s2: float = field(default=1000.0, metadata=rule(gt=0))
    max_encoder_step_mm: float = field(default=5.0, metadata=rule(gt=0))
    frozen_cycles: int = field(default=25, metadata=rule(ge=2))
    drive_pdo_every_cycles: int = field(
        default=10,
        metadata=rule(ge=1, le=240, doc="belt drive RPDO/TPDO every n-th SYNC (bus load)"),
    )


@dataclass(frozen=True)
class LayoutConfig:
    """Where things are along the belt, machine frame M, mm."""

    light_barrier_height_mm: float = field(default=10.0, metadata=rule(gt=0))
    camera_x_mm: float = field(default=50.0, metadata=rule(gt=0))
    window_start_x_mm: float = field(default=450.0, metadata=rule(gt=0))
    window_end_x_mm: float = field(default=1050.0, metadata=rule(gt=0))
    belt_width_mm: float = field(default=300.0, metadata=rule(gt=0))
    diverter_x_mm: float | None = field(
        default=None,
        metadata=rule(
            gt=0,
            doc="where the diverter (reject gate) pushes objects off the line; none if absent",
        ),
    )

    def __post_init__(self) -> None:
        if self.window_start_x_mm <= self.camera_x_mm:
            raise RuleError(
                "window_start_x_mm",
                self.window_start_x_mm,
                f"must be > camera_x_mm = {self.camera_x_mm} (downstream of the cameras)",
            )
        if self.window_end_x_mm <= self.window_start_x_mm:
            raise RuleError(
                "window_end_x_mm",
                self.window_end_x_mm,
                f"must be > window_start_x_mm = {self.window_start_x_mm}",
            )
        if self.diverter_x_mm is not None and self.diverter_x_mm <= self.window_end_x_mm:
            raise RuleError(
                "diverter_x_mm",
                self.diverter_x_mm,
                f"must be > window_end_x_mm = {self.window_end_x_mm} (objects are sorted"
                " after treatment)",
            )


@dataclass(frozen=True)
class ToolConfig:
    radius_mm: float = field(default=3.0, metadata=rule(gt=0))
    safety_margin_mm: float = field(default=2.0, metadata=rule(ge=0))
    clearance_z_mm: float = field(default=110.0, metadata=rule(gt=0))


@dataclass(frozen=True)
class IoInputs:
    """Bit numbers of the I/O module's digital inputs (0x6000 sub 1)."""

    light_barrier: int = field(default=0, metadata=rule(ge=0, le=7))
    estop_ok: int = field(default=1, metadata=rule(ge=0, le=7))
    guard_closed: int = field(default=2, metadata=rule(ge=0, le=7))
    light_barrier_active_high: bool = True


@dataclass(frozen=True)
class IoOutputs:
    """Bit numbers of the I/O module's digital outputs (0x6200 sub 1).

    ``led`` switches the camera modules' LEDs, ``raking_led`` the raking LED bar
    upstream of them (on for the LED exposure, off for the relief exposure; see
    :mod:`controller.cell.sequencer`). ``raking_led`` has no default: every cell
    file must say where its raking LED is wired.
    """

    raking_led: int = field(
        metadata=rule(ge=0, le=7, doc="the raking LED bar (separate from the modules' LEDs)")
    )
    camera_trigger: int = field(default=0, metadata=rule(ge=0, le=7))
    laser: int = field(default=1, metadata=rule(ge=0, le=7))
    led: int = field(default=2, metadata=rule(ge=0, le=7, doc="the camera modules' LEDs"))
    water_jet: int = field(default=3, metadata=rule(ge=0, le=7))
    spindle: int = field(default=4, metadata=rule(ge=0, le=7))
    diverter: int | None = field(default=None, metadata=rule(ge=0, le=7))

    def bits(self) -> list[tuple[str, int]]:
        """``(field name, bit)`` of every output in use: trigger, laser, LEDs, raking
        LED, jet, spindle and, if the cell has one, diverter."""
        used = [
            ("camera_trigger", self.camera_trigger),
            ("laser", self.laser),
            ("led", self.led),
            ("raking_led", self.raking_led),
            ("water_jet", self.water_jet),
            ("spindle", self.spindle),
        ]
        if self.diverter is not None:
            used.append(("diverter", self.diverter))
        return used


@dataclass(frozen=True)
class IoConfig:
    node: str
    outputs: IoOutputs
    inputs: IoInputs = field(default_factory=IoInputs)


@dataclass(frozen=True)
class CameraConfig:
    calibration_file: str
    trigger_delay_us: int = field(default=200, metadata=rule(ge=0, le=100_000))


@dataclass(frozen=True)
class VisionConfig:
    """What the machine lets recipes choose for the vision side."""

    allow_models_outside: bool = field(
        default=False,
        metadata=rule(doc="recipes may name model files outside the models folder (config/models)"),
    )


@dataclass(frozen=True)
class OpsConfig:
    """Operations: control socket, records, metrics."""

    socket_path: str = "/run/cell-controller/control.sock"
    socket_group: str = ""
    records_path: str = "/var/lib/cell-controller/production.sqlite"
    records_queue: int = field(default=10_000, metadata=rule(ge=10))
    metrics_port: int = field(default=0, metadata=rule(ge=0, le=65535))
    bundle_dir: str = "/var/lib/cell-controller/bundles"
    request_deadline_s: float = field(
        default=2.0,
        metadata=rule(
            ge=0.1,
            le=60.0,
            doc="control socket: a request line must end this long after its first byte",
        ),
    )


@dataclass(frozen=True)
class CellConfig:
    """The whole machine description (``config/cell.yaml``)."""

    name: str
    bus: BusConfig
    cycle: CycleConfig
    master: MasterConfig
    nodes: tuple[NodeConfig, ...]
    axes: Mapping[str, AxisConfig]
    belt: BeltConfig
    layout: LayoutConfig
    tool: ToolConfig
    io: IoConfig
    cameras: CameraConfig
    ops: OpsConfig = field(default_factory=OpsConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    base_dir: str = field(
        default=".", metadata=rule(doc="directory relative paths resolve to", internal=True)
    )

    def node(self, name: str) -> NodeConfig:
        for n in self.nodes:
            if n.name == name:
                return n
        raise KeyError(name)

    def resolve(self, relative: str) -> Path:
        """A path of this file made absolute (relative to the file's project root)."""
        p = Path(relative)
        return p if p.is_absolute() else Path(self.base_dir) / p

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(self.axes)


AXIS_NAMES_ALLOWED = ("x", "y", "z", "tilt")


def load_cell(path: str | Path, display: str | None = None) -> CellConfig:
    """Load and validate a cell file; raise ConfigError naming file, path, value, rule."""
    p = Path(path)
    name = display or str(path)
    cell = load(CellConfig, p, name)
    base = _project_root(p)
    problems: list[tuple[str, Any, str]] = []
    names = [n.name for n in cell.nodes]
    ids = [n.node_id for n in cell.nodes]
    for i, n in enumerate(cell.nodes):
        if names.count(n.name) > 1:
            problems.append((f"nodes[{i}].name", n.name, "must be unique"))
        if ids.count(n.node_id) > 1:
            problems.append((f"nodes[{i}].node_id", n.node_id, "must be unique"))
        if n.node_id == cell.master.node_id:
            problems.append((f"nodes[{i}].node_id", n.node_id, "must differ from master.node_id"))
        eds = Path(n.eds)  # relative to the project root, never to the working directory
        if not (eds if eds.is_absolute() else base / eds).is_file():
            problems.append((f"nodes[{i}].eds", n.eds, "file not found"))
    roles = {n.name: n.role for n in cell.nodes}
    for axis, a in cell.axes.items():
        if axis not in AXIS_NAMES_ALLOWED:
            problems.append(
                (f"axes.{axis}", axis, "must be one of " + ", ".join(AXIS_NAMES_ALLOWED))
            )
        if roles.get(a.node) != NodeRole.AXIS:
            problems.append((f"axes.{axis}.node", a.node, "must name a node with role axis"))
    for need in ("x", "y", "z"):
        if need not in cell.axes:
            problems.append((f"axes.{need}", None, "missing required axis"))
    if roles.get(cell.belt.drive) != NodeRole.BELT_DRIVE:
        problems.append(("belt.drive", cell.belt.drive, "must name a node with role belt_drive"))
    if roles.get(cell.belt.encoder) != NodeRole.ENCODER:
        problems.append(("belt.encoder", cell.belt.encoder, "must name a node with role encoder"))
    if roles.get(cell.io.node) != NodeRole.IO:
        problems.append(("io.node", cell.io.node, "must name a node with role io"))
    ins = cell.io.inputs
    in_bits = [ins.light_barrier, ins.estop_ok, ins.guard_closed]
    if len(set(in_bits)) != len(in_bits):
        problems.append(("io.inputs", in_bits, "bits must be distinct"))
    outs = cell.io.outputs
    owner: dict[int, str] = {}
    for out_name, bit in outs.bits():
        if bit in owner:
            problems.append(
                (
                    f"io.outputs.{out_name}",
                    bit,
                    f"bit already used by io.outputs.{owner[bit]} (output bits must be distinct)",
                )
            )
        else:
            owner[bit] = out_name
    if (cell.layout.diverter_x_mm is None) != (outs.diverter is None):
        problems.append(
            (
                "io.outputs.diverter",
                outs.diverter,
                "a diverter needs both layout.diverter_x_mm and io.outputs.diverter",
            )
        )
    cross_check(name, problems)
    return _with_base(cell, str(base))


def _with_base(cell: CellConfig, base: str) -> CellConfig:
    import dataclasses

    return dataclasses.replace(cell, base_dir=base)


def _project_root(cell_file: Path) -> Path:
    """Relative paths in config files are relative to the folder holding ``config/``."""
    parent = cell_file.resolve().parent
    for cand in (parent, *parent.parents):
        if cand.name == "config":
            return cand.parent
    return parent


def with_bus(cell: CellConfig, interface: str | None, channel: str | None) -> CellConfig:
    """The cell with its bus interface and/or channel replaced (command-line overrides)."""
    import dataclasses

    if not interface and not channel:
        return cell
    bus = dataclasses.replace(
        cell.bus,
        interface=BusInterface(interface) if interface else cell.bus.interface,
        channel=channel or cell.bus.channel,
    )
    return dataclasses.replace(cell, bus=bus)
