"""The plant's own reading of the machine drawing (``config/cell.yaml``).

Real field devices are set up from the machine's drawing, not from the controller's
configuration: the drives know their node ids, the I/O module its wiring, the belt
its encoder. sim_hw does the same. It reads the keys of the cell file that describe
the plant (the bus or buses, the nodes and their EDS files and buses, the axes' scaling and offsets,
the belt's scaling, the I/O wiring, where the light barrier, the cameras and the
diverter are) with its own code, into its own objects, and ignores the rest (the
controller checks the whole file strictly). A missing or malformed key is an error
that names the file and the key.

:class:`PlantSettings` is what :class:`~sim_hw.plant.SimPlant` needs; the objects
:func:`load_machine` returns satisfy it, and so do the controller's typed cell
objects, which the lockstep harness hands over as they are.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import yaml

from drivers.config import (
    BusInterface,
    BusSettings,
    IoSettings,
    NodeRole,
    NodeSettings,
    bus_channels,
)


class MachineFileError(ValueError):
    """The cell file lacks a key the plant needs, or holds a value of the wrong kind."""


class PlantAxis(Protocol):
    @property
    def node(self) -> str: ...
    @property
    def counts_per_mm(self) -> float: ...
    @property
    def offset_mm(self) -> float: ...
    @property
    def max_velocity_mm_s(self) -> float: ...
    @property
    def max_acceleration_mm_s2(self) -> float: ...
    @property
    def park_mm(self) -> float: ...


class PlantBelt(Protocol):
    @property
    def encoder_counts_per_mm(self) -> float: ...
    @property
    def drive_counts_per_mm(self) -> float: ...


class PlantLayout(Protocol):
    @property
    def light_barrier_height_mm(self) -> float: ...
    @property
    def camera_x_mm(self) -> float: ...
    @property
    def diverter_x_mm(self) -> float | None: ...


class PlantStationAxes(Protocol):
    @property
    def x(self) -> str: ...
    @property
    def y(self) -> str: ...
    @property
    def z(self) -> str: ...


class PlantStation(Protocol):
    """A tool station: the names of its gantry's axes and its heads' output bits."""

    @property
    def name(self) -> str: ...
    @property
    def axes(self) -> PlantStationAxes: ...
    @property
    def water_jet(self) -> int: ...
    @property
    def spindle(self) -> int: ...


class PlantCameras(Protocol):
    @property
    def trigger_delay_us(self) -> int: ...


class PlantSettings(Protocol):
    """What the simulated plant needs of the machine."""

    @property
    def all_buses(self) -> Sequence[BusSettings]: ...
    @property
    def nodes(self) -> Sequence[NodeSettings]: ...
    @property
    def axes(self) -> Mapping[str, PlantAxis]: ...
    @property
    def belt(self) -> PlantBelt: ...
    @property
    def io(self) -> IoSettings: ...
    @property
    def layout(self) -> PlantLayout: ...
    @property
    def cameras(self) -> PlantCameras: ...
    @property
    def tool_stations(self) -> Sequence[PlantStation]: ...

    def resolve(self, relative: str) -> Path: ...


@dataclass(frozen=True)
class Bus:
    interface: BusInterface
    channel: str
    bitrate: int = 1_000_000
    fd: bool = False
    options: Mapping[str, Any] = field(default_factory=dict)
    name: str = ""


@dataclass(frozen=True)
class Node:
    name: str
    node_id: int
    role: NodeRole
    eds: str
    bus: str = ""
    """The name of its bus (empty: the first)."""


@dataclass(frozen=True)
class Axis:
    node: str
    counts_per_mm: float
    offset_mm: float = 0.0
    max_velocity_mm_s: float = 1000.0
    max_acceleration_mm_s2: float = 10_000.0
    park_mm: float = 0.0


@dataclass(frozen=True)
class Belt:
    encoder_counts_per_mm: float
    drive_counts_per_mm: float


@dataclass(frozen=True)
class Layout:
    light_barrier_height_mm: float = 10.0
    camera_x_mm: float = 50.0
    diverter_x_mm: float | None = None


@dataclass(frozen=True)
class Cameras:
    trigger_delay_us: int = 200
    calibration_file: str = "config/calibration/sim_rig.yaml"
    """The rig's cameras (relative to the cell file's project root, as :meth:`resolve`)."""


@dataclass(frozen=True)
class Inputs:
    light_barrier: int = 0
    estop_ok: int = 1
    guard_closed: int = 2
    light_barrier_active_high: bool = True


@dataclass(frozen=True)
class Outputs:
    raking_led: int
    camera_trigger: int = 0
    laser: int = 1
    led: int = 2
    water_jet: int = 3
    spindle: int = 4
    diverter: int | None = None


@dataclass(frozen=True)
class StationAxes:
    x: str
    y: str
    z: str


@dataclass(frozen=True)
class Station:
    name: str
    axes: StationAxes
    water_jet: int
    spindle: int


@dataclass(frozen=True)
class Io:
    node: str
    outputs: Outputs
    inputs: Inputs = field(default_factory=Inputs)


@dataclass(frozen=True)
class Machine:
    """The plant as the cell file draws it."""

    buses: tuple[Bus, ...]
    """Every bus (the one ``bus`` of a cell of one bus)."""
    nodes: tuple[Node, ...]
    axes: Mapping[str, Axis]
    belt: Belt
    io: Io
    layout: Layout
    cameras: Cameras
    base_dir: str
    stations: tuple[Station, ...] = ()

    def resolve(self, relative: str) -> Path:
        p = Path(relative)
        return p if p.is_absolute() else Path(self.base_dir) / p

    @property
    def bus(self) -> Bus:
        """The first bus."""
        return self.buses[0]

    @property
    def all_buses(self) -> tuple[Bus, ...]:
        return self.buses

    @property
    def tool_stations(self) -> tuple[Station, ...]:
        """The tool stations, upstream first (without ``stations``: one gantry on the
        axes x, y, z with io.outputs.water_jet and spindle)."""
        if self.stations:
            return self.stations
        outs = self.io.outputs
        return (Station("gantry", StationAxes("x", "y", "z"), outs.water_jet, outs.spindle),)


def project_root(cell_file: Path) -> Path:
    """Relative paths in the cell file are relative to the folder holding ``config/``."""
    parent = cell_file.resolve().parent
    for cand in (parent, *parent.parents):
        if cand.name == "config":
            return cand.parent
    return parent


class _Reader:
    def __init__(self, name: str) -> None:
        self.name = name

    def section(self, doc: Mapping[str, Any], key: str, where: str) -> Mapping[str, Any]:
        v = doc.get(key, {})
        if not isinstance(v, Mapping):
            raise MachineFileError(f"{self.name}: {where}{key} must be a mapping")
        return v

    def value(
        self, doc: Mapping[str, Any], key: str, where: str, kind: type, default: Any = ...
    ) -> Any:
        if key not in doc:
            if default is ...:
                raise MachineFileError(f"{self.name}: {where}{key} is missing (the plant needs it)")
            return default
        v = doc[key]
        if v is None and default is None:
            return None
        ok = isinstance(v, kind) and not (kind is not bool and isinstance(v, bool))
        if kind is float and isinstance(v, int) and not isinstance(v, bool):
            return float(v)
        if not ok:
            raise MachineFileError(f"{self.name}: {where}{key} = {v!r}: must be a {kind.__name__}")
        return v

    def fill(self, cls: type, doc: Mapping[str, Any], where: str) -> Any:
        """An instance of the dataclass ``cls`` from the keys of ``doc`` it has."""
        kinds = {"int": int, "float": float, "str": str, "bool": bool}
        args: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            type_name = str(f.type).split(" |")[0]
            kind = kinds.get(type_name)
            if kind is None:
                continue
            default: Any = ...
            if f.default is not dataclasses.MISSING:
                default = f.default
            args[f.name] = self.value(doc, f.name, where, kind, default)
        return cls(**args)


def load_machine(path: str | Path) -> Machine:
    """Read the plant's part of a cell file; raise :class:`MachineFileError` naming the key."""
    p = Path(path)
    r = _Reader(str(path))
    try:
        doc = yaml.safe_load(p.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise MachineFileError(f"{path}: cannot read: {exc}") from exc
    if not isinstance(doc, Mapping):
        raise MachineFileError(f"{path}: must be a mapping")
    buses_doc = doc.get("buses")
    if buses_doc is not None:
        if not isinstance(buses_doc, list) or not buses_doc:
            raise MachineFileError(f"{path}: buses must be a non-empty list")
        buses = []
        for b_i, bd in enumerate(buses_doc):
            if not isinstance(bd, Mapping):
                raise MachineFileError(f"{path}: buses[{b_i}] must be a mapping")
            buses.append(_bus(r, path, bd, f"buses[{b_i}]."))
    else:
        buses = [_bus(r, path, r.section(doc, "bus", ""), "bus.")]
    nodes_doc = doc.get("nodes")
    if not isinstance(nodes_doc, list) or not nodes_doc:
        raise MachineFileError(f"{path}: nodes must be a non-empty list")
    nodes = []
    for i, nd in enumerate(nodes_doc):
        where = f"nodes[{i}]."
        if not isinstance(nd, Mapping):
            raise MachineFileError(f"{path}: nodes[{i}] must be a mapping")
        try:
            role = NodeRole(r.value(nd, "role", where, str))
        except ValueError as exc:
            raise MachineFileError(f"{path}: {where}role: {exc}") from exc
        nodes.append(
            Node(
                r.value(nd, "name", where, str),
                r.value(nd, "node_id", where, int),
                role,
                r.value(nd, "eds", where, str),
                r.value(nd, "bus", where, str, ""),
            )
        )
    bus_names = [b.name for b in buses]
    for j, nd_read in enumerate(nodes):
        if nd_read.bus and nd_read.bus not in bus_names:
            raise MachineFileError(
                f"{path}: nodes[{j}].bus = {nd_read.bus!r}: not a bus of the cell"
            )
    axes_doc = r.section(doc, "axes", "")
    axes = {
        str(name): r.fill(Axis, r.section(axes_doc, name, "axes."), f"axes.{name}.")
        for name in axes_doc
    }
    io_doc = r.section(doc, "io", "")
    io = Io(
        r.value(io_doc, "node", "io.", str),
        r.fill(Outputs, r.section(io_doc, "outputs", "io."), "io.outputs."),
        r.fill(Inputs, r.section(io_doc, "inputs", "io."), "io.inputs."),
    )
    stations_doc = doc.get("stations", [])
    if not isinstance(stations_doc, list):
        raise MachineFileError(f"{path}: stations must be a list")
    stations = []
    for i, sd in enumerate(stations_doc):
        where = f"stations[{i}]."
        if not isinstance(sd, Mapping):
            raise MachineFileError(f"{path}: stations[{i}] must be a mapping")
        ax = r.section(sd, "axes", where)
        names = [r.value(ax, k, f"{where}axes.", str) for k in ("x", "y", "z")]
        for k, n in zip(("x", "y", "z"), names, strict=True):
            if n not in axes:
                raise MachineFileError(f"{path}: {where}axes.{k} = {n!r}: not an axis of axes")
        stations.append(
            Station(
                r.value(sd, "name", where, str),
                StationAxes(*names),
                r.value(sd, "water_jet", where, int),
                r.value(sd, "spindle", where, int),
            )
        )
    return Machine(
        stations=tuple(stations),
        buses=tuple(buses),
        nodes=tuple(nodes),
        axes=axes,
        belt=r.fill(Belt, r.section(doc, "belt", ""), "belt."),
        io=io,
        layout=r.fill(Layout, r.section(doc, "layout", ""), "layout."),
        cameras=r.fill(Cameras, r.section(doc, "cameras", ""), "cameras."),
        base_dir=str(project_root(p)),
    )


def _bus(r: _Reader, path: str | Path, bus_doc: Mapping[str, Any], where: str) -> Bus:
    try:
        interface = BusInterface(r.value(bus_doc, "interface", where, str))
    except ValueError as exc:
        raise MachineFileError(f"{path}: {where}interface: {exc}") from exc
    opts = r.section(bus_doc, "options", where)
    return Bus(
        interface,
        r.value(bus_doc, "channel", where, str),
        r.value(bus_doc, "bitrate", where, int, 1_000_000),
        r.value(bus_doc, "fd", where, bool, False),
        dict(opts),
        r.value(bus_doc, "name", where, str, ""),
    )


def with_bus(machine: Machine, interface: str | None, channel: str | None) -> Machine:
    """The machine with its buses' interface and/or channels replaced (command line;
    several buses: :func:`drivers.config.bus_channels`).

    Raises:
        ValueError: ``channel`` does not give a channel for every bus.
    """
    if not interface and not channel:
        return machine
    channels = bus_channels(channel, len(machine.buses))
    buses = tuple(
        dataclasses.replace(
            b,
            interface=BusInterface(interface) if interface else b.interface,
            channel=ch or b.channel,
        )
        for b, ch in zip(machine.buses, channels, strict=True)
    )
    return dataclasses.replace(machine, buses=buses)
