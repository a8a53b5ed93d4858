"""Between the field bus and the cell logic: axis coordinates <-> machine frame.

:func:`to_inputs` turns the master's :class:`~drivers.canopen.image.FieldImage`
(axis coordinates, CiA 402 states, raw faults) into the cell's
:class:`~controller.cell.io.CellInputs` (machine frame M, booleans, readable
faults); :class:`CommandBuilder` turns :class:`~controller.cell.io.CellOutputs`
back into a :class:`~drivers.canopen.image.FieldCommand`. Both are cheap enough
for every scan.
"""

from __future__ import annotations

from controller.cell.io import AxisCommand, CellFault, CellInputs, CellOutputs
from controller.configuration.cell import CellConfig
from drivers.canopen.cia402 import DriveRequest, DriveState
from drivers.canopen.image import AxisCommand as FieldAxisCommand
from drivers.canopen.image import BeltCommand, FieldCommand, FieldImage, Outputs
from drivers.units import NS_PER_S

TOOL_AXES = ("x", "y", "z")
FAULT_STATES = frozenset({DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE})
_FAULT = DriveState.FAULT
_FAULT_REACTION_ACTIVE = DriveState.FAULT_REACTION_ACTIVE
_new_tuple = tuple.__new__
"""Builds the command's named tuples without their Python-level ``__new__``."""

_REQUEST = {
    AxisCommand.ENABLE: DriveRequest.ENABLE,
    AxisCommand.HALT: DriveRequest.HALT,
    AxisCommand.QUICK_STOP: DriveRequest.QUICK_STOP,
    AxisCommand.DISABLE: DriveRequest.DISABLE,
    AxisCommand.FAULT_RESET: DriveRequest.FAULT_RESET,
}
_REQUEST_BY_NAME = {command._name_: request for command, request in _REQUEST.items()}
""":data:`_REQUEST` by member name (a str key hashes in C, an enum member in Python)."""


class InputAdapter:
    """FieldImage -> CellInputs, with the axis offsets of the cell file."""

    def __init__(self, cell: CellConfig) -> None:
        stations = cell.tool_stations
        self.tool_axes = stations[0].axes.names()
        self.offsets = tuple(cell.axes[n].offset_mm for n in self.tool_axes)
        self.more = tuple(
            (st.axes.names(), tuple(cell.axes[n].offset_mm for n in st.axes.names()))
            for st in stations[1:]
        )
        ins = cell.io.inputs
        self.estop_bit = ins.estop_ok
        # Optional inputs: bit -1 (never set) where the cell file wires none.
        self.start_bit = -1 if ins.start_button is None else ins.start_button
        self.stop_bit = -1 if ins.stop_button is None else ins.stop_button
        self.blocked_bit = -1 if ins.downstream_blocked is None else ins.downstream_blocked
        self.t0_ns: int | None = None

    def __call__(self, img: FieldImage, scheduler_faults: tuple[str, ...] = ()) -> CellInputs:
        if self.t0_ns is None:
            self.t0_ns = img.t_ns
        axes = img.axes
        off = self.offsets
        nx, ny, nz = self.tool_axes
        ax, ay, az = axes[nx], axes[ny], axes[nz]
        tool = (ax.position_mm + off[0], ay.position_mm + off[1], az.position_mm + off[2])
        tools: tuple[tuple[float, float, float], ...] = (tool,)
        for (mx, my, mz), o in self.more:
            tools += (
                (
                    axes[mx].position_mm + o[0],
                    axes[my].position_mm + o[1],
                    axes[mz].position_mm + o[2],
                ),
            )
        faults = (
            tuple(CellFault(f.device, f.node_id, f.code, f.value, f.text) for f in img.faults)
            if img.faults
            else ()
        )
        belt = img.belt
        io = img.io
        drive_fault = False
        axes_enabled = True
        for a in axes.values():
            state = a.state
            if state is _FAULT or state is _FAULT_REACTION_ACTIVE:
                drive_fault = True
            if not a.operation_enabled:
                axes_enabled = False
        belt_state = belt.drive_state
        raw = io.inputs_raw
        inputs = CellInputs(
            cycle=img.cycle,
            t_s=(img.t_ns - self.t0_ns) / NS_PER_S,
            belt_s_mm=belt.position_mm,
            belt_counts=belt.encoder_counts,
            belt_v_mm_s=belt.velocity_mm_s,
            light_barrier=io.light_barrier,
            # The e-stop chain as last reported by the I/O module: a module that stops
            # answering is a field-bus fault (FAULT), not an e-stop.
            estop_ok=bool(raw >> self.estop_bit & 1),
            guard_closed=io.guard_closed,
            tool_m=tool,
            axes_enabled=axes_enabled,
            axes_fault=drive_fault,
            belt_enabled=belt.drive_operation_enabled,
            field_ok=img.bus.ok and not drive_fault,
            io_online=io.online and io.fresh,
            belt_fault=belt_state is _FAULT or belt_state is _FAULT_REACTION_ACTIVE,
            faults=faults,
            scheduler_faults=scheduler_faults,
            start_button=self.start_bit >= 0 and bool(raw >> self.start_bit & 1),
            stop_button=self.stop_bit >= 0 and bool(raw >> self.stop_bit & 1),
            downstream_blocked=self.blocked_bit >= 0 and bool(raw >> self.blocked_bit & 1),
            tools_m=tools,
        )
        return inputs


class CommandBuilder:
    """CellOutputs -> FieldCommand (machine frame to axis coordinates)."""

    def __init__(self, cell: CellConfig) -> None:
        stations = cell.tool_stations
        self.tool_axes = stations[0].axes.names()
        self.offsets = tuple(cell.axes[n].offset_mm for n in self.tool_axes)
        self.more = tuple(
            (st.axes.names(), tuple(cell.axes[n].offset_mm for n in st.axes.names()))
            for st in stations[1:]
        )
        self.heads = bool(cell.stations)
        """The stations' heads go out as ``Outputs.heads`` (a cell with ``stations``)."""
        self.head_bits = tuple((1 << st.water_jet, 1 << st.spindle) for st in stations)

    def __call__(self, out: CellOutputs) -> FieldCommand:
        command = out.axes
        req = _REQUEST_BY_NAME[command._name_]
        sp = out.tool_setpoint_m
        off = self.offsets
        nx, ny, nz = self.tool_axes
        axes = {
            nx: _new_tuple(FieldAxisCommand, (sp[0] - off[0], req)),
            ny: _new_tuple(FieldAxisCommand, (sp[1] - off[1], req)),
            nz: _new_tuple(FieldAxisCommand, (sp[2] - off[2], req)),
        }
        heads = 0
        jet, spindle = out.water_jet, out.spindle
        if self.heads:
            bits = self.head_bits
            heads = (bits[0][0] if jet else 0) | (bits[0][1] if spindle else 0)
            jet = spindle = False
            for k, ((mx, my, mz), o) in enumerate(self.more):
                st = out.more[k]
                p = st.setpoint_m
                axes[mx] = _new_tuple(FieldAxisCommand, (p[0] - o[0], req))
                axes[my] = _new_tuple(FieldAxisCommand, (p[1] - o[1], req))
                axes[mz] = _new_tuple(FieldAxisCommand, (p[2] - o[2], req))
                b = bits[k + 1]
                heads |= (b[0] if st.water_jet else 0) | (b[1] if st.spindle else 0)
        if command is AxisCommand.QUICK_STOP:
            belt_req = DriveRequest.QUICK_STOP
        elif out.belt_fault_reset:
            belt_req = DriveRequest.FAULT_RESET
        elif out.belt_enable:
            belt_req = DriveRequest.ENABLE
        else:
            belt_req = DriveRequest.DISABLE
        outputs = _new_tuple(
            Outputs,
            (
                out.camera_trigger,
                out.laser,
                out.led,
                out.raking_led,
                jet,
                spindle,
                out.diverter,
                heads,
            ),
        )
        return _new_tuple(
            FieldCommand,
            (axes, _new_tuple(BeltCommand, (out.belt_velocity_mm_s, belt_req)), outputs),
        )
