"""The cell logic's process image: what it reads each scan and what it writes.

The field-bus adapter fills :class:`CellInputs` from the drives, encoder and I/O
module (positions already in the machine frame M, mm) and turns
:class:`CellOutputs` back into CiA 402 / CiA 401 commands. The cell logic sees
nothing else of the bus, so the same logic runs on real hardware, on sim_hw across
processes, and in lockstep.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field


class AxisCommand(enum.StrEnum):
    """What the cell asks of every axis drive this scan."""

    ENABLE = "enable"
    HALT = "halt"
    QUICK_STOP = "quick_stop"
    DISABLE = "disable"
    FAULT_RESET = "fault_reset"


@dataclass(frozen=True)
class CellFault:
    """A fault as the cell sees it: which device, node, code and value, and text."""

    device: str
    node_id: int
    code: int
    value: float
    text: str

    def __str__(self) -> str:
        return (
            f"{self.device} (node {self.node_id}): {self.text}"
            f" [code 0x{self.code:04X}, value {self.value:g}]"
        )


@dataclass(frozen=True)
class CellInputs:
    """One scan's inputs (units: s, mm, mm/s; positions in M)."""

    cycle: int
    t_s: float
    belt_s_mm: float
    belt_counts: int
    belt_v_mm_s: float
    light_barrier: bool
    estop_ok: bool
    guard_closed: bool
    tool_m: tuple[float, float, float]
    axes_enabled: bool
    axes_fault: bool
    belt_enabled: bool
    field_ok: bool
    io_online: bool = True
    belt_fault: bool = False
    faults: tuple[CellFault, ...] = ()
    scheduler_faults: tuple[str, ...] = ()
    start_button: bool = False
    stop_button: bool = False
    downstream_blocked: bool = False
    tools_m: tuple[tuple[float, float, float], ...] = ()
    """Every tool station's tool (M), upstream first; the first is ``tool_m``."""


@dataclass
class StationOutputs:
    """What one further tool station (after the first) is given this scan."""

    setpoint_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    velocity_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    water_jet: bool = False
    spindle: bool = False


@dataclass
class CellOutputs:
    """One scan's outputs; the adapter converts M to axis coordinates."""

    tool_setpoint_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    tool_velocity_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    axes: AxisCommand = AxisCommand.DISABLE
    belt_velocity_mm_s: float = 0.0
    belt_enable: bool = False
    belt_fault_reset: bool = False
    camera_trigger: bool = False
    laser: bool = False
    led: bool = False
    """The camera modules' LEDs."""
    raking_led: bool = False
    """The raking LED bar upstream of the modules (on for the LED exposure only)."""
    water_jet: bool = False
    spindle: bool = False
    diverter: bool = False
    more: list[StationOutputs] = field(default_factory=list)
    """The stations after the first (whose tool is ``tool_setpoint_m``, its heads
    ``water_jet`` and ``spindle``); every station takes the same ``axes`` command."""
