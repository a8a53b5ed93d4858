"""The machine: ``config/cell.yaml`` loaded into frozen, typed objects.

Positions are in the machine frame M (mm): X along the belt (downstream
positive), Y across, Z up, origin on the belt surface under the light barrier.
An axis position converts to M by ``machine = axis + offset_mm``.
"""

from __future__ import annotations

import enum
import ipaddress
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controller.configuration.schema import (
    RuleError,
    cross_check,
    load,
    path_text,
    rule,
    safe_name,
)
from drivers.busload import LOAD_WARN
from drivers.canopen.layout import estimate_bus_load
from drivers.config import BusInterface, NodeRole, bus_channels, bus_label, node_bus_index

# Physical bounds (docs/operations.md, "Bounds"): generous for a potato or apple line.
MAX_MACHINE_MM = 10_000.0
"""Positions and lengths along the machine (mm)."""
MAX_SPEED_MM_S = 10_000.0
MAX_ACCELERATION_MM_S2 = 1_000_000.0
MAX_COUNTS_PER_MM = 1_000_000.0
SOCKET_PATH_BYTES = 107
"""The longest path a Unix socket can bind to (sun_path, 108 bytes with the NUL)."""


def _channel(value: str) -> str | None:
    if not value or len(value) > 64 or not all(c.isalnum() or c in "._:-/" for c in value):
        return "must be 1-64 letters, digits, '.', '_', ':', '-' or '/'"
    return None


def _bus_name(value: str) -> str | None:
    return None if value == "" else safe_name(value)


def _group(value: str) -> str | None:
    if value == "":
        return None
    ok = len(value) <= 32 and value[0] != "-"
    if not ok or not all(c.isalnum() or c in "._-" for c in value):
        return "must be a group name of 1-32 letters, digits, '.', '_' or '-' (or empty)"
    return None


def _ip_address(value: str) -> str | None:
    try:
        ipaddress.ip_address(value)
    except ValueError:
        return "must be an IPv4 or IPv6 address (127.0.0.1: loopback only)"
    return None


def _cpus(value: tuple[int, ...]) -> str | None:
    if len(value) > 1024 or any(not 0 <= c < 1024 for c in value):
        return "must be CPU numbers 0..1023"
    return None


@dataclass(frozen=True)
class BusConfig:
    """python-can bus: ``interface`` and ``channel`` plus extra keyword ``options``.

    ``name`` is what the nodes' ``bus`` key, the faults and the trace call it (needed
    in ``buses``; empty for the one ``bus``: its channel names it)."""

    interface: BusInterface
    channel: str = field(metadata=rule(check=_channel))
    bitrate: int = field(default=1_000_000, metadata=rule(gt=0, le=8_000_000))
    fd: bool = False
    options: Mapping[str, Any] = field(default_factory=dict)
    name: str = field(
        default="",
        metadata=rule(check=_bus_name, doc="the bus's name (nodes[].bus); empty: its channel"),
    )


_NO_BUS = BusConfig(BusInterface.VIRTUAL, "")
"""``bus`` when the cell file gives ``buses`` instead (replaced by the first of them)."""


@dataclass(frozen=True)
class RealtimeConfig:
    fifo_priority: int = field(default=80, metadata=rule(ge=0, le=99))
    cpu_affinity: tuple[int, ...] = field(default=(), metadata=rule(check=_cpus))
    mlockall: bool = True
    spin_us: int = field(default=150, metadata=rule(ge=0, le=1000))


@dataclass(frozen=True)
class CycleConfig:
    """The cyclic tasks: the fast field-bus scan and the slow housekeeping."""

    period_us: int = field(default=2000, metadata=rule(ge=250, le=100_000))
    housekeeping_period_us: int = field(default=100_000, metadata=rule(gt=0, le=10_000_000))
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
    boot_timeout_s: float = field(default=5.0, metadata=rule(gt=0, le=600))
    sdo_timeout_s: float = field(default=0.3, metadata=rule(gt=0, le=10))
    tpdo_missing_cycles: int = field(default=3, metadata=rule(ge=1, le=1000))


@dataclass(frozen=True)
class NodeConfig:
    name: str = field(metadata=rule(check=safe_name))
    node_id: int = field(metadata=rule(ge=1, le=127))
    role: NodeRole
    eds: str = field(metadata=rule(check=path_text(empty=False)))
    bus: str = field(
        default="",
        metadata=rule(
            check=_bus_name,
            doc="the name of the bus (buses[].name) the node is on; empty: the first bus",
        ),
    )


@dataclass(frozen=True)
class AxisConfig:
    """One linear (or tilt) axis driven by a CiA 402 drive in CSP."""

    node: str = field(metadata=rule(check=safe_name))
    counts_per_mm: float = field(metadata=rule(gt=0, le=MAX_COUNTS_PER_MM))
    min_mm: float = field(metadata=rule(ge=-MAX_MACHINE_MM, le=MAX_MACHINE_MM))
    max_mm: float = field(metadata=rule(ge=-MAX_MACHINE_MM, le=MAX_MACHINE_MM))
    offset_mm: float = field(default=0.0, metadata=rule(ge=-MAX_MACHINE_MM, le=MAX_MACHINE_MM))
    max_velocity_mm_s: float = field(default=1000.0, metadata=rule(gt=0, le=MAX_SPEED_MM_S))
    max_acceleration_mm_s2: float = field(
        default=10_000.0, metadata=rule(gt=0, le=MAX_ACCELERATION_MM_S2)
    )
    max_jerk_mm_s3: float = field(default=500_000.0, metadata=rule(gt=0, le=1e9))
    quick_stop_deceleration_mm_s2: float = field(
        default=20_000.0, metadata=rule(gt=0, le=MAX_ACCELERATION_MM_S2)
    )
    following_error_window_mm: float = field(default=2.0, metadata=rule(gt=0, le=100))
    park_mm: float = field(default=0.0, metadata=rule(ge=-MAX_MACHINE_MM, le=MAX_MACHINE_MM))

    def __post_init__(self) -> None:
        if self.min_mm >= self.max_mm:
            raise RuleError("min_mm", self.min_mm, f"must be < max_mm = {self.max_mm}")
        if not self.min_mm <= self.park_mm <= self.max_mm:
            raise RuleError(
                "park_mm", self.park_mm, f"must lie within [{self.min_mm}, {self.max_mm}]"
            )


@dataclass(frozen=True)
class BeltConfig:
    drive: str = field(metadata=rule(check=safe_name))
    encoder: str = field(metadata=rule(check=safe_name))
    encoder_counts_per_mm: float = field(metadata=rule(gt=0, le=MAX_COUNTS_PER_MM))
    drive_counts_per_mm: float = field(metadata=rule(gt=0, le=MAX_COUNTS_PER_MM))
    max_speed_mm_s: float = field(default=600.0, metadata=rule(gt=0, le=2000))
    acceleration_mm_s2: float = field(default=1000.0, metadata=rule(gt=0, le=20_000))
    max_encoder_step_mm: float = field(default=5.0, metadata=rule(gt=0, le=100))
    frozen_cycles: int = field(default=25, metadata=rule(ge=2, le=100_000))
    drive_pdo_every_cycles: int = field(
        default=10,
        metadata=rule(ge=1, le=240, doc="belt drive RPDO/TPDO every n-th SYNC (bus load)"),
    )


@dataclass(frozen=True)
class LayoutConfig:
    """Where things are along the belt, machine frame M, mm."""

    light_barrier_height_mm: float = field(default=10.0, metadata=rule(gt=0, le=500))
    camera_x_mm: float = field(default=50.0, metadata=rule(gt=0, le=MAX_MACHINE_MM))
    window_start_x_mm: float = field(default=450.0, metadata=rule(gt=0, le=MAX_MACHINE_MM))
    window_end_x_mm: float = field(default=1050.0, metadata=rule(gt=0, le=MAX_MACHINE_MM))
    belt_width_mm: float = field(default=300.0, metadata=rule(gt=0, le=2000))
    diverter_x_mm: float | None = field(
        default=None,
        metadata=rule(
            gt=0,
            le=MAX_MACHINE_MM,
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
    radius_mm: float = field(default=3.0, metadata=rule(gt=0, le=50))
    safety_margin_mm: float = field(default=2.0, metadata=rule(ge=0, le=100))
    clearance_z_mm: float = field(default=110.0, metadata=rule(gt=0, le=2000))


@dataclass(frozen=True)
class StationAxes:
    """The names (keys of ``axes``) of a station's gantry axes."""

    x: str = field(metadata=rule(check=safe_name))
    y: str = field(metadata=rule(check=safe_name))
    z: str = field(metadata=rule(check=safe_name))

    def names(self) -> tuple[str, str, str]:
        return (self.x, self.y, self.z)


@dataclass(frozen=True)
class StationConfig:
    """One tool station along the belt: a 3-axis gantry with its treatment heads and
    its working window (machine frame M, mm). Its X travel reaches neither another
    station's window nor its travel, so its tool never enters a neighbour's window
    (neighbouring windows may touch; a travel beyond the window needs a gap)."""

    name: str = field(metadata=rule(check=safe_name))
    axes: StationAxes
    window_start_x_mm: float = field(metadata=rule(gt=0, le=MAX_MACHINE_MM))
    window_end_x_mm: float = field(metadata=rule(gt=0, le=MAX_MACHINE_MM))
    water_jet: int = field(
        metadata=rule(ge=0, le=15, doc="the I/O module's output bit of its water-jet valve")
    )
    spindle: int = field(
        metadata=rule(ge=0, le=15, doc="the I/O module's output bit of its milling spindle")
    )

    def __post_init__(self) -> None:
        if self.window_end_x_mm <= self.window_start_x_mm:
            raise RuleError(
                "window_end_x_mm",
                self.window_end_x_mm,
                f"must be > window_start_x_mm = {self.window_start_x_mm}",
            )


@dataclass(frozen=True)
class IoInputs:
    """Bit numbers of the I/O module's digital inputs (0x6000 sub 1)."""

    light_barrier: int = field(default=0, metadata=rule(ge=0, le=7))
    estop_ok: int = field(default=1, metadata=rule(ge=0, le=7))
    guard_closed: int = field(default=2, metadata=rule(ge=0, le=7))
    light_barrier_active_high: bool = True
    start_button: int | None = field(
        default=None,
        metadata=rule(ge=0, le=7, doc="push button: Reset when Stopped, Start when Idle"),
    )
    stop_button: int | None = field(
        default=None, metadata=rule(ge=0, le=7, doc="push button: Stop")
    )
    downstream_blocked: int | None = field(
        default=None,
        metadata=rule(
            ge=0, le=7, doc="high while the line downstream takes no product (Suspended)"
        ),
    )

    def bits(self) -> list[tuple[str, int]]:
        """``(field name, bit)`` of every input in use."""
        used = [
            ("light_barrier", self.light_barrier),
            ("estop_ok", self.estop_ok),
            ("guard_closed", self.guard_closed),
        ]
        for name in ("start_button", "stop_button", "downstream_blocked"):
            bit = getattr(self, name)
            if bit is not None:
                used.append((name, bit))
        return used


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
    node: str = field(metadata=rule(check=safe_name))
    outputs: IoOutputs
    inputs: IoInputs = field(default_factory=IoInputs)


class CameraKind(enum.Enum):
    """What a stereo module's cameras deliver in the LED exposures."""

    COLOUR = "colour"
    MONO = "mono"

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class CameraConfig:
    calibration_file: str = field(metadata=rule(check=path_text(empty=False)))
    trigger_delay_us: int = field(default=200, metadata=rule(ge=0, le=100_000))
    module_kinds: tuple[CameraKind, ...] = field(
        default=(),
        metadata=rule(
            check=lambda v: None if len(v) <= 16 else "must list at most 16 modules",
            doc="per stereo module of the calibration, in its order: colour (BGR8) or mono "
            "(Mono8) cameras; empty: every module colour",
        ),
    )

    def kind_of_module(self, module: int) -> CameraKind:
        """The camera kind of stereo module ``module`` (colour where not listed)."""
        return self.module_kinds[module] if module < len(self.module_kinds) else CameraKind.COLOUR


@dataclass(frozen=True)
class ModesConfig:
    """The unit modes besides Production, and when the cell counts as starved."""

    jog_speed_fraction: float = field(
        default=0.1,
        metadata=rule(gt=0, le=0.25, doc="Maintenance: axis speed limit as a fraction of v_max"),
    )
    cleaning_speed_mm_s: float = field(
        default=100.0, metadata=rule(gt=0, le=600, doc="Manual (cleaning): belt speed")
    )
    starved_after_s: float = field(
        default=30.0,
        metadata=rule(gt=0, le=3600, doc="Execute -> Suspended after this long with no object"),
    )


@dataclass(frozen=True)
class VisionConfig:
    """What the machine lets recipes choose for the vision side."""

    allow_models_outside: bool = field(
        default=False,
        metadata=rule(doc="recipes may name model files outside the models folder (config/models)"),
    )
    workers: int = field(
        default=0,
        metadata=rule(
            ge=0, le=64, doc="vision worker processes; 0: the CPUs not reserved for the scan"
        ),
    )
    hang_s: float = field(
        default=5.0,
        metadata=rule(
            gt=0, le=60, doc="a vision worker busy this long on one object is killed and restarted"
        ),
    )


@dataclass(frozen=True)
class OpsConfig:
    """Operations: control socket, records, metrics."""

    socket_path: str = field(
        default="/run/cell-controller/control.sock",
        metadata=rule(check=path_text(SOCKET_PATH_BYTES, empty=False)),
    )
    socket_group: str = field(default="", metadata=rule(check=_group))
    records_path: str = field(
        default="/var/lib/cell-controller/production.sqlite",
        metadata=rule(check=path_text(empty=False)),
    )
    records_queue: int = field(default=10_000, metadata=rule(ge=10, le=10_000_000))
    metrics_port: int = field(default=0, metadata=rule(ge=0, le=65535))
    bundle_dir: str = field(
        default="/var/lib/cell-controller/bundles", metadata=rule(check=path_text(empty=False))
    )
    bundle_quota_mb: float = field(
        default=2048.0,
        metadata=rule(ge=0, le=10_000_000, doc="capture bundles saved at most (MiB of files)"),
    )
    lock_path: str = field(
        default="",
        metadata=rule(
            check=path_text(),
            doc="the one-instance lock file; empty: controller.lock in the socket's folder",
        ),
    )
    request_deadline_s: float = field(
        default=2.0,
        metadata=rule(
            ge=0.1,
            le=60.0,
            doc="control socket: a request line must end this long after its first byte",
        ),
    )
    opcua_port: int = field(
        default=0, metadata=rule(ge=0, le=65535, doc="the OPC UA server's TCP port; 0: off")
    )
    opcua_host: str = field(
        default="127.0.0.1",
        metadata=rule(check=_ip_address, doc="the address the OPC UA server listens on"),
    )
    opcua_users: str = field(
        default="",
        metadata=rule(
            check=path_text(),
            doc="the OPC UA users' file (name:hash lines); empty: no user, read-only",
        ),
    )
    opcua_pki_dir: str = field(
        default="",
        metadata=rule(
            check=path_text(),
            doc="where the OPC UA server keeps its certificate; empty: next to the records",
        ),
    )
    oee_period_s: float = field(
        default=3600.0,
        metadata=rule(
            ge=10,
            le=7 * 24 * 3600,
            doc="the OEE figures (availability, performance, quality) cover the last this long",
        ),
    )


HOST_RE = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9-]{0,62})(\.[A-Za-z0-9]([A-Za-z0-9-]{0,62}))*$")
TOPIC_WORD_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
CLIENT_ID_RE = re.compile(r"^[A-Za-z0-9_.-]{0,64}$")


def _broker_host(value: str) -> str | None:
    if value == "":
        return None
    if len(value) > 253 or not (HOST_RE.match(value) or _ip_address(value) is None):
        return "must be a host name or an IP address (or empty: no broker)"
    return None


def _topic_prefix(value: str) -> str | None:
    words = value.split("/")
    if not value or len(value) > 128 or not all(TOPIC_WORD_RE.match(w) for w in words):
        return (
            "must be 1-128 characters: words of letters, digits, '_', '.' or '-' joined by '/'"
            " (no '+', '#', leading, trailing or double '/')"
        )
    return None


def _lane(value: str) -> str | None:
    if value and not TOPIC_WORD_RE.match(value):
        return "must be 1-64 letters, digits, '_', '.' or '-' (or empty: the cell's name)"
    return None


def _client_id(value: str) -> str | None:
    if not CLIENT_ID_RE.match(value):
        return "must be at most 64 letters, digits, '_', '.' or '-' (empty: cell-LANE)"
    return None


@dataclass(frozen=True)
class MqttConfig:
    """Publishing to a plant broker (``controller.ops.mqtt``): off while ``host`` is empty.

    The operations process publishes per-object messages, state changes and counters
    as JSON (QoS 1) under ``TOPIC_PREFIX/LANE/...``; what the broker has not
    acknowledged waits in a store-and-forward queue on disk (``outbox_path``).
    """

    host: str = field(
        default="", metadata=rule(check=_broker_host, doc="the broker; empty: no MQTT")
    )
    port: int = field(
        default=1883, metadata=rule(ge=1, le=65535, doc="the broker's port (8883 with TLS)")
    )
    client_id: str = field(
        default="",
        metadata=rule(check=_client_id, doc="MQTT client id; empty: cell-LANE"),
    )
    lane: str = field(
        default="",
        metadata=rule(check=_lane, doc="this cell's name in the topics; empty: the cell's name"),
    )
    topic_prefix: str = field(
        default="cells", metadata=rule(check=_topic_prefix, doc="topics are PREFIX/LANE/...")
    )
    credentials_file: str = field(
        default="",
        metadata=rule(
            check=path_text(),
            doc="a file of one line USER:PASSWORD (mode 0600); empty: no login",
        ),
    )
    tls: bool = field(default=False, metadata=rule(doc="TLS to the broker"))
    ca_file: str = field(
        default="",
        metadata=rule(check=path_text(), doc="TLS: the CA certificates; empty: the system's"),
    )
    cert_file: str = field(
        default="", metadata=rule(check=path_text(), doc="TLS: a client certificate (PEM)")
    )
    key_file: str = field(
        default="", metadata=rule(check=path_text(), doc="TLS: its private key (PEM)")
    )
    outbox_path: str = field(
        default="",
        metadata=rule(
            check=path_text(),
            doc="the store-and-forward queue (SQLite); empty: mqtt-outbox.sqlite next to"
            " the records",
        ),
    )
    outbox_max: int = field(
        default=1_000_000,
        metadata=rule(ge=100, le=100_000_000, doc="messages the queue holds at most"),
    )
    keepalive_s: int = field(
        default=30, metadata=rule(ge=5, le=3600, doc="MQTT keep-alive interval")
    )
    counters_period_s: float = field(
        default=10.0,
        metadata=rule(ge=0.5, le=3600, doc="the counters message is published this often"),
    )


@dataclass(frozen=True)
class HmiConfig:
    """The operator's web page (``controller.hmi``), served by a child process of the
    operations process; off while ``port`` is 0."""

    port: int = field(default=0, metadata=rule(ge=0, le=65535, doc="HTTP port; 0: no HMI"))
    address: str = field(
        default="127.0.0.1", metadata=rule(check=_ip_address, doc="the address it listens on")
    )
    users_file: str = field(
        default="",
        metadata=rule(
            check=path_text(),
            doc="who may command the cell from the page (controller hmi passwd); empty: nobody",
        ),
    )
    login_s: float = field(
        default=8 * 3600.0, metadata=rule(ge=60, le=7 * 24 * 3600, doc="a login lasts this long")
    )


@dataclass(frozen=True)
class CellConfig:
    """The whole machine description (``config/cell.yaml``)."""

    name: str = field(metadata=rule(check=safe_name))
    cycle: CycleConfig
    master: MasterConfig
    nodes: tuple[NodeConfig, ...]
    axes: Mapping[str, AxisConfig]
    belt: BeltConfig
    layout: LayoutConfig
    tool: ToolConfig
    io: IoConfig
    cameras: CameraConfig
    modes: ModesConfig = field(default_factory=ModesConfig)
    ops: OpsConfig = field(default_factory=OpsConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    hmi: HmiConfig = field(default_factory=HmiConfig)
    mqtt: MqttConfig = field(default_factory=MqttConfig)
    stations: tuple[StationConfig, ...] = field(
        default=(),
        metadata=rule(
            doc="tool stations along the belt, upstream first; empty: one gantry on axes"
            " x, y, z with the layout's window and io.outputs.water_jet / spindle"
        ),
    )
    bus: BusConfig = field(
        default_factory=lambda: _NO_BUS,
        metadata=rule(doc="the one CAN bus of the cell (or buses: several)"),
    )
    buses: tuple[BusConfig, ...] = field(
        default=(),
        metadata=rule(
            doc="several CAN buses, each with its name, one python-can channel each (instead"
            " of bus); every node names its bus"
        ),
    )
    base_dir: str = field(
        default=".", metadata=rule(doc="directory relative paths resolve to", internal=True)
    )

    def __post_init__(self) -> None:
        # ``bus`` is the first of ``buses`` (load_cell refuses a file that gives both, or
        # neither).
        if self.buses and self.bus is _NO_BUS:
            object.__setattr__(self, "bus", self.buses[0])

    @property
    def all_buses(self) -> tuple[BusConfig, ...]:
        """Every bus of the cell: ``buses``, or the one ``bus``."""
        return self.buses or (self.bus,)

    def nodes_on(self, bus: int) -> tuple[NodeConfig, ...]:
        """The nodes on the ``bus``-th bus of :attr:`all_buses`."""
        return tuple(n for n in self.nodes if node_bus_index(self, n) == bus)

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

    @property
    def tool_stations(self) -> tuple[StationConfig, ...]:
        """The tool stations, upstream first (the one gantry of a cell without
        ``stations``)."""
        if self.stations:
            return self.stations
        lay, outs = self.layout, self.io.outputs
        return (
            StationConfig(
                "gantry",
                StationAxes("x", "y", "z"),
                lay.window_start_x_mm,
                lay.window_end_x_mm,
                outs.water_jet,
                outs.spindle,
            ),
        )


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
    if cell.bus is _NO_BUS:
        problems.append(("bus", None, "missing: bus (one bus) or buses (several)"))
    elif cell.buses and cell.bus != cell.buses[0]:
        problems.append(("buses", None, "give either bus (one bus) or buses, not both"))
    else:
        problems.extend(_bus_problems(cell))
    roles = {n.name: n.role for n in cell.nodes}
    for axis, a in cell.axes.items():
        if not cell.stations and axis not in AXIS_NAMES_ALLOWED:
            problems.append(
                (f"axes.{axis}", axis, "must be one of " + ", ".join(AXIS_NAMES_ALLOWED))
            )
        if roles.get(a.node) != NodeRole.AXIS:
            problems.append((f"axes.{axis}.node", a.node, "must name a node with role axis"))
    if cell.stations:
        problems.extend(_station_problems(cell))
    else:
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
    in_bits = [bit for _name, bit in ins.bits()]
    if len(set(in_bits)) != len(in_bits):
        problems.append(("io.inputs", in_bits, "bits must be distinct"))
    outs = cell.io.outputs
    owner: dict[int, str] = {}
    out_bits = [(f"io.outputs.{n}", b) for n, b in outs.bits()]
    if cell.stations:
        # The stations' heads replace io.outputs.water_jet / spindle.
        out_bits = [(k, b) for k, b in out_bits if not k.endswith((".water_jet", ".spindle"))]
        for i, st in enumerate(cell.stations):
            out_bits.append((f"stations[{i}].water_jet", st.water_jet))
            out_bits.append((f"stations[{i}].spindle", st.spindle))
    for out_name, bit in out_bits:
        if bit in owner:
            problems.append(
                (
                    out_name,
                    bit,
                    f"bit already used by {owner[bit]} (output bits must be distinct)",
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
    mq = cell.mqtt
    if (mq.cert_file == "") != (mq.key_file == ""):
        problems.append(
            ("mqtt.key_file" if mq.cert_file else "mqtt.cert_file", "",
             "a client certificate needs both mqtt.cert_file and mqtt.key_file")
        )  # fmt: skip
    for key in ("ca_file", "cert_file", "key_file"):
        if getattr(mq, key) and not mq.tls:
            problems.append((f"mqtt.{key}", getattr(mq, key), "needs mqtt.tls: true"))
    if not problems:
        based = _with_base(cell, str(base))
        for k, b in enumerate(cell.all_buses):
            bus_load = estimate_bus_load(based, k).load
            if bus_load >= LOAD_WARN:
                problems.append(
                    (
                        "cycle.period_us",
                        cell.cycle.period_us,
                        f"the worst-case load of bus {bus_label(b)} would be {bus_load:.0%}"
                        f" (must stay below {LOAD_WARN:.0%}): a longer cycle, fewer axes on"
                        " it or another bus",
                    )
                )
    cross_check(name, problems)
    return _with_base(cell, str(base))


MAX_BUS_OPTIONS = 16


def _station_problems(cell: CellConfig) -> list[tuple[str, Any, str]]:
    """Stations: distinct names, their own existing axes, windows in belt order that
    never overlap (neighbours may touch) inside the layout's window, and X travels
    that reach neither another station's window nor its travel."""
    problems: list[tuple[str, Any, str]] = []
    lay = cell.layout
    names: set[str] = set()
    owner: dict[str, str] = {}
    prev_end: float | None = None
    for i, st in enumerate(cell.stations):
        where = f"stations[{i}]"
        if st.name in names:
            problems.append((f"{where}.name", st.name, "must be unique"))
        names.add(st.name)
        for key, axis in zip(("x", "y", "z"), st.axes.names(), strict=True):
            if axis not in cell.axes:
                problems.append((f"{where}.axes.{key}", axis, "must name an axis of axes"))
            elif axis in owner:
                problems.append(
                    (f"{where}.axes.{key}", axis, f"axis already used by {owner[axis]}")
                )
            else:
                owner[axis] = f"{where}.axes.{key}"
        if prev_end is not None and st.window_start_x_mm < prev_end:
            problems.append(
                (
                    f"{where}.window_start_x_mm",
                    st.window_start_x_mm,
                    f"overlaps stations[{i - 1}]'s window (ends at {prev_end}): windows are"
                    " listed upstream first and may touch, never overlap",
                )
            )
        prev_end = st.window_end_x_mm
        if st.window_start_x_mm < lay.window_start_x_mm:
            problems.append(
                (
                    f"{where}.window_start_x_mm",
                    st.window_start_x_mm,
                    f"must be >= layout.window_start_x_mm = {lay.window_start_x_mm}",
                )
            )
        if st.window_end_x_mm > lay.window_end_x_mm:
            problems.append(
                (
                    f"{where}.window_end_x_mm",
                    st.window_end_x_mm,
                    f"must be <= layout.window_end_x_mm = {lay.window_end_x_mm}",
                )
            )
    # X travels (M): none reaches into another station's window or another's travel.
    travel: list[tuple[float, float] | None] = []
    for st in cell.stations:
        ax = cell.axes.get(st.axes.x)
        travel.append(None if ax is None else (ax.min_mm + ax.offset_mm, ax.max_mm + ax.offset_mm))
    for i, st in enumerate(cell.stations):
        t = travel[i]
        if t is None:
            continue
        ax = cell.axes[st.axes.x]
        for j, other in enumerate(cell.stations):
            if j == i:
                continue
            hits_window = t[0] < other.window_end_x_mm and t[1] > other.window_start_x_mm
            u = travel[j]
            hits_travel = u is not None and j > i and t[0] < u[1] and t[1] > u[0]
            if hits_window or hits_travel:
                what = "window" if hits_window else "X travel"
                problems.append(
                    (
                        f"axes.{st.axes.x}.max_mm" if j > i else f"axes.{st.axes.x}.min_mm",
                        ax.max_mm if j > i else ax.min_mm,
                        f"the X travel of stations[{i}] ({t[0]:g}..{t[1]:g} mm in M) reaches"
                        f" into stations[{j}]'s {what}: a tool never enters another station's"
                        " window or travel",
                    )
                )
    for axis in cell.axes:
        if axis not in owner:
            problems.append((f"axes.{axis}", axis, "belongs to no station (stations[].axes)"))
    return problems


def _bus_problems(cell: CellConfig) -> list[tuple[str, Any, str]]:
    """The buses: each with its options; with several, each named (names distinct), on a
    channel of its own, and carrying at least one node; every node on a bus that exists."""
    problems: list[tuple[str, Any, str]] = []
    if not cell.buses:
        problems.extend(_option_problems(cell.bus.options, "bus"))
        name = cell.bus.name
        for i, n in enumerate(cell.nodes):
            if n.bus and n.bus != name:
                problems.append(
                    (
                        f"nodes[{i}].bus",
                        n.bus,
                        f"must name the cell's bus ({name or 'unnamed: leave bus out'})",
                    )
                )
        return problems
    names = [b.name for b in cell.buses]
    seen: dict[tuple[str, str], int] = {}
    for k, b in enumerate(cell.buses):
        where = f"buses[{k}]"
        problems.extend(_option_problems(b.options, where))
        if not b.name:
            problems.append((f"{where}.name", None, "must be given (the nodes name their bus)"))
        elif names.count(b.name) > 1:
            problems.append((f"{where}.name", b.name, "must be unique"))
        key = (str(b.interface), b.channel)
        if key in seen:
            problems.append(
                (
                    f"{where}.channel",
                    b.channel,
                    f"already the channel of buses[{seen[key]}] (one python-can channel per bus)",
                )
            )
        else:
            seen[key] = k
    known = ", ".join(n for n in names if n)
    for i, n in enumerate(cell.nodes):
        if not n.bus and len(cell.buses) > 1:
            problems.append((f"nodes[{i}].bus", None, f"missing: one of the buses {known}"))
        elif n.bus and n.bus not in names:
            problems.append((f"nodes[{i}].bus", n.bus, f"unknown bus (buses: {known})"))
    for k, b in enumerate(cell.buses):
        if b.name and not cell.nodes_on(k) and names.count(b.name) == 1:
            problems.append((f"buses[{k}]", b.name, "no node is on this bus (nodes[].bus)"))
    return problems


def _option_problems(options: Mapping[str, Any], where: str) -> list[tuple[str, Any, str]]:
    """``bus.options`` go to python-can as keyword arguments: a few named scalars."""
    problems: list[tuple[str, Any, str]] = []
    if len(options) > MAX_BUS_OPTIONS:
        problems.append((f"{where}.options", None, f"must hold at most {MAX_BUS_OPTIONS} options"))
        return problems
    for key, value in options.items():
        if safe_name(key) is not None:
            problems.append(
                (f"{where}.options", key, "option names must be 1-64 letters, digits, '_'")
            )
        elif isinstance(value, bool) or value is None:
            continue
        elif isinstance(value, (int, float)):
            if not -1e9 <= value <= 1e9:  # also refuses nan
                problems.append((f"{where}.options.{key}", value, "must be within -1e9..1e9"))
        elif isinstance(value, str):
            if len(value) > 256 or not value.isprintable():
                problems.append(
                    (f"{where}.options.{key}", value, "must be at most 256 printable characters")
                )
        else:
            problems.append(
                (f"{where}.options.{key}", value, "must be a string, number, true/false or null")
            )
    return problems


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
    """The cell with its buses' interface and/or channels replaced (command-line
    overrides; several buses: :func:`bus_channels`)."""
    import dataclasses

    if not interface and not channel:
        return cell
    channels = bus_channels(channel, len(cell.all_buses))
    new = tuple(
        dataclasses.replace(
            b,
            interface=BusInterface(interface) if interface else b.interface,
            channel=ch or b.channel,
        )
        for b, ch in zip(cell.all_buses, channels, strict=True)
    )
    if cell.buses:
        return dataclasses.replace(cell, bus=new[0], buses=new)
    return dataclasses.replace(cell, bus=new[0])
