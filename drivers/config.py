"""What the bus and the CANopen master need to know of the machine.

The drivers take their settings through these read-only protocols, never through
the controller's configuration classes: the cell file's typed objects
(:mod:`controller.configuration.cell`) satisfy them as they are, and so does any
other description of the same field bus (sim_hw's plant, a test's stand-in). The
two enumerations are the drivers' own; the configuration uses them.
"""

from __future__ import annotations

import enum
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol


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


class BusSettings(Protocol):
    """A python-can bus: ``interface`` and ``channel`` plus extra keyword ``options``;
    ``name`` is how the nodes, faults and the trace name it (empty: its channel)."""

    @property
    def name(self) -> str: ...
    @property
    def interface(self) -> BusInterface: ...
    @property
    def channel(self) -> str: ...
    @property
    def bitrate(self) -> int: ...
    @property
    def fd(self) -> bool: ...
    @property
    def options(self) -> Mapping[str, Any]: ...


class CycleSettings(Protocol):
    @property
    def period_us(self) -> int: ...


class MasterSettings(Protocol):
    """The CANopen master (this controller) and its supervision times."""

    @property
    def node_id(self) -> int: ...
    @property
    def heartbeat_ms(self) -> int: ...
    @property
    def slave_heartbeat_ms(self) -> int: ...
    @property
    def consumer_factor(self) -> float: ...
    @property
    def boot_timeout_s(self) -> float: ...
    @property
    def sdo_timeout_s(self) -> float: ...
    @property
    def tpdo_missing_cycles(self) -> int: ...


class NodeSettings(Protocol):
    @property
    def name(self) -> str: ...
    @property
    def node_id(self) -> int: ...
    @property
    def role(self) -> NodeRole: ...
    @property
    def eds(self) -> str: ...
    @property
    def bus(self) -> str:
        """The name of the bus the node is on (empty: the first bus)."""
        ...


class AxisSettings(Protocol):
    """One linear (or tilt) axis on a CiA 402 drive in CSP; positions in axis mm."""

    @property
    def node(self) -> str: ...
    @property
    def counts_per_mm(self) -> float: ...
    @property
    def min_mm(self) -> float: ...
    @property
    def max_mm(self) -> float: ...
    @property
    def max_velocity_mm_s(self) -> float: ...
    @property
    def max_acceleration_mm_s2(self) -> float: ...
    @property
    def quick_stop_deceleration_mm_s2(self) -> float: ...
    @property
    def following_error_window_mm(self) -> float: ...


class BeltSettings(Protocol):
    @property
    def drive(self) -> str: ...
    @property
    def encoder(self) -> str: ...
    @property
    def encoder_counts_per_mm(self) -> float: ...
    @property
    def drive_counts_per_mm(self) -> float: ...
    @property
    def max_speed_mm_s(self) -> float: ...
    @property
    def acceleration_mm_s2(self) -> float: ...
    @property
    def max_encoder_step_mm(self) -> float: ...
    @property
    def frozen_cycles(self) -> int: ...
    @property
    def drive_pdo_every_cycles(self) -> int: ...


class IoInputSettings(Protocol):
    """Bit numbers of the I/O module's digital inputs (0x6000 sub 1)."""

    @property
    def light_barrier(self) -> int: ...
    @property
    def estop_ok(self) -> int: ...
    @property
    def guard_closed(self) -> int: ...
    @property
    def light_barrier_active_high(self) -> bool: ...


class IoOutputSettings(Protocol):
    """Bit numbers of the I/O module's digital outputs (0x6200 sub 1)."""

    @property
    def raking_led(self) -> int: ...
    @property
    def camera_trigger(self) -> int: ...
    @property
    def laser(self) -> int: ...
    @property
    def led(self) -> int: ...
    @property
    def water_jet(self) -> int: ...
    @property
    def spindle(self) -> int: ...
    @property
    def diverter(self) -> int | None: ...


class IoSettings(Protocol):
    @property
    def node(self) -> str: ...
    @property
    def outputs(self) -> IoOutputSettings: ...
    @property
    def inputs(self) -> IoInputSettings: ...


class FieldbusSettings(Protocol):
    """The whole field bus of a cell: its buses, the cycle, the master and the nodes.

    ``all_buses`` lists every bus (one for a cell of one bus), ``bus`` is the first."""

    @property
    def bus(self) -> BusSettings: ...
    @property
    def all_buses(self) -> Sequence[BusSettings]: ...
    @property
    def cycle(self) -> CycleSettings: ...
    @property
    def master(self) -> MasterSettings: ...
    @property
    def nodes(self) -> Sequence[NodeSettings]: ...
    @property
    def axes(self) -> Mapping[str, AxisSettings]: ...
    @property
    def belt(self) -> BeltSettings: ...
    @property
    def io(self) -> IoSettings: ...

    def resolve(self, relative: str) -> Path:
        """A path of the description made absolute (EDS files)."""
        ...


def bus_label(bus: BusSettings) -> str:
    """How faults and the trace name a bus: its name, or its channel if it has none."""
    return bus.name or bus.channel


def node_bus_index(cell: FieldbusSettings, node: NodeSettings) -> int:
    """The position in ``cell.all_buses`` of the bus ``node`` is on (an empty or unknown
    name: the first bus; the cell file's check refuses unknown names)."""
    if node.bus:
        for k, b in enumerate(cell.all_buses):
            if b.name == node.bus:
                return k
    return 0


def bus_channels(channel: str | None, count: int) -> list[str | None]:
    """A command line's ``--bus-channel`` for a cell of ``count`` buses: a comma-separated
    list of one channel per bus, in the order of ``buses``; or one channel for the first
    bus, the others' following it (the last number of a udp_multicast group or a
    ``vcan0``-style name counting up: 239.74.163.2 -> 239.74.163.3, vcan0 -> vcan1).

    Raises:
        ValueError: a list of another length, or a channel without a number to count on.
    """
    if not channel:
        return [None] * count
    parts = [c.strip() for c in channel.split(",")]
    if len(parts) > 1:
        if len(parts) != count:
            raise ValueError(
                f"--bus-channel {channel}: {len(parts)} channels for a cell of {count} buses"
            )
        return list(parts)
    m = re.fullmatch(r"(.*?)(\d+)", channel)
    if count > 1 and m is None:
        raise ValueError(
            f"--bus-channel {channel}: the cell has {count} buses: give one channel per bus"
            " (comma-separated) or one ending in a number"
        )
    if m is None:
        return [channel]
    head, number = m.group(1), int(m.group(2))
    if head.endswith(".") and number + count - 1 > 255:
        raise ValueError(f"--bus-channel {channel}: {count} groups from it pass .255")
    return [f"{head}{number + k}" for k in range(count)]
