"""The field-bus adapter builds the same inputs and commands as the plain constructors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from controller.cell.fieldbus_adapter import CommandBuilder, InputAdapter
from controller.cell.io import AxisCommand, CellFault, CellInputs, CellOutputs, StationOutputs
from controller.configuration.cell import CellConfig, load_cell
from drivers.canopen.cia402 import DriveRequest, DriveState
from drivers.canopen.image import AxisCommand as FieldAxisCommand
from drivers.canopen.image import (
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
from harness.lockstep import LockstepRig

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return load_cell("config/cell-one-gantry.yaml")


def _image(x_state: DriveState, belt_state: DriveState, faults: tuple[Fault, ...]) -> FieldImage:
    def axis(name: str, state: DriveState, pos: float) -> AxisImage:
        enabled = state is DriveState.OPERATION_ENABLED
        return AxisImage(name, 1, state, enabled, False, 0x27, pos, 1.0, pos, 0.0, True, True)

    axes = {
        "x": axis("x", x_state, 10.0),
        "y": axis("y", DriveState.OPERATION_ENABLED, -5.0),
        "z": axis("z", DriveState.OPERATION_ENABLED, 30.0),
    }
    belt = BeltImage(1234, 1234, 12.5, 499.0, True, belt_state, True, 500.0, True)
    io = IoImage(True, True, True, 0b110, True, True)
    health = BusHealth(True, 9, 0, 0, ())
    return FieldImage(2_000_000_000, 17, axes, belt, io, health, faults)


@pytest.mark.parametrize(
    ("x_state", "belt_state", "faults"),
    [
        (DriveState.OPERATION_ENABLED, DriveState.OPERATION_ENABLED, ()),
        (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE, ()),
        (
            DriveState.SWITCHED_ON,
            DriveState.OPERATION_ENABLED,
            (Fault("axis_x", 1, 0x8611, 2.5, "following error", FaultKind.FOLLOWING_ERROR),),
        ),
    ],
)
def test_inputs_equal_the_dataclass_built_by_its_constructor(
    cell: CellConfig, x_state: DriveState, belt_state: DriveState, faults: tuple[Fault, ...]
) -> None:
    adapter = InputAdapter(cell)
    adapter.t0_ns = 1_000_000_000
    img = _image(x_state, belt_state, faults)
    got = adapter(img, ("scan: overrun_watchdog: 3 overruns",))
    off = [cell.axes[n].offset_mm for n in ("x", "y", "z")]
    fault_states = (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE)
    drive_fault = any(a.state in fault_states for a in img.axes.values())
    want = CellInputs(
        cycle=17,
        t_s=1.0,
        belt_s_mm=12.5,
        belt_counts=1234,
        belt_v_mm_s=499.0,
        light_barrier=True,
        estop_ok=bool(0b110 >> cell.io.inputs.estop_ok & 1),
        guard_closed=True,
        tool_m=(10.0 + off[0], -5.0 + off[1], 30.0 + off[2]),
        axes_enabled=img.all_axes_enabled,
        axes_fault=drive_fault,
        belt_enabled=True,
        field_ok=not drive_fault,
        io_online=True,
        belt_fault=belt_state in fault_states,
        faults=tuple(CellFault(f.device, f.node_id, f.code, f.value, f.text) for f in faults),
        scheduler_faults=("scan: overrun_watchdog: 3 overruns",),
        tools_m=((10.0 + off[0], -5.0 + off[1], 30.0 + off[2]),),
    )
    assert got == want
    assert repr(got) == repr(want)
    assert dataclasses.asdict(got) == dataclasses.asdict(want)
    with pytest.raises(dataclasses.FrozenInstanceError):
        got.cycle = 3  # type: ignore[misc]


@pytest.mark.parametrize("command", list(AxisCommand))
def test_command_equals_the_named_tuples_built_by_their_constructors(
    cell: CellConfig, command: AxisCommand
) -> None:
    out = CellOutputs(
        tool_setpoint_m=[100.0, 20.0, 50.0],
        axes=command,
        belt_velocity_mm_s=500.0,
        belt_enable=True,
        camera_trigger=True,
        water_jet=True,
    )
    got = CommandBuilder(cell)(out)
    req = {
        AxisCommand.ENABLE: DriveRequest.ENABLE,
        AxisCommand.HALT: DriveRequest.HALT,
        AxisCommand.QUICK_STOP: DriveRequest.QUICK_STOP,
        AxisCommand.DISABLE: DriveRequest.DISABLE,
        AxisCommand.FAULT_RESET: DriveRequest.FAULT_RESET,
    }[command]
    off = [cell.axes[n].offset_mm for n in ("x", "y", "z")]
    belt_req = DriveRequest.QUICK_STOP if command is AxisCommand.QUICK_STOP else DriveRequest.ENABLE
    want = FieldCommand(
        axes={
            n: FieldAxisCommand(sp - o, req)
            for n, sp, o in zip(("x", "y", "z"), out.tool_setpoint_m, off, strict=True)
        },
        belt=BeltCommand(500.0, belt_req),
        outputs=Outputs(camera_trigger=True, water_jet=True),
    )
    assert got == want
    assert type(got) is FieldCommand
    assert type(got.belt) is BeltCommand and type(got.outputs) is Outputs
    assert all(type(a) is FieldAxisCommand for a in got.axes.values())


@pytest.mark.parametrize(
    ("led", "raking"), [(False, False), (True, False), (False, True), (True, True)]
)
def test_raking_led_is_its_own_output(cell: CellConfig, led: bool, raking: bool) -> None:
    got = CommandBuilder(cell)(CellOutputs(laser=True, led=led, raking_led=raking))
    assert got.outputs == Outputs(laser=True, led=led, raking_led=raking)
    assert type(got.outputs) is Outputs


def test_raking_led_bit_reaches_the_io_module(cell: CellConfig) -> None:
    """CellOutputs -> CommandBuilder -> master -> RPDO -> the I/O module's output byte."""
    rig = LockstepRig(cell)
    rig.start_up()
    build = CommandBuilder(cell)
    outs = cell.io.outputs
    seen: list[tuple[int, bool, bool]] = []
    for out in (
        CellOutputs(raking_led=True),
        CellOutputs(led=True),
        CellOutputs(led=True, raking_led=True),
        CellOutputs(),
    ):
        for _ in range(3):  # the RPDO acts at the next SYNC
            rig.master.read(rig.now_ns)
            rig.master.write(build(out), rig.now_ns)
            rig.advance_cycle()
        seen.append((rig.plant.outputs, rig.plant.led, rig.plant.raking_led))
    rig.close()
    raking, led = 1 << outs.raking_led, 1 << outs.led
    assert seen == [
        (raking, False, True),
        (led, True, False),
        (led | raking, True, True),
        (0, False, False),
    ]


def test_a_cell_with_stations_drives_each_gantry_and_its_heads() -> None:
    """The four-station cell: each station's setpoints go to its own axes (M to axis
    coordinates by that axis's offset), its tool is read from them, and its water jet
    and spindle are the output bits its station names."""
    cell = load_cell(ROOT / "config" / "cell.yaml")
    stations = cell.tool_stations
    assert len(stations) == 4
    out = CellOutputs(tool_setpoint_m=[500.0, 0.0, 80.0], axes=AxisCommand.ENABLE)
    out.water_jet = True
    out.more = [StationOutputs() for _ in stations[1:]]
    out.more[1].setpoint_m = [2000.0, 10.0, 60.0]
    out.more[1].spindle = True
    got = CommandBuilder(cell)(out)
    assert set(got.axes) == set(cell.axes)
    third = stations[2].axes
    for name, want in zip(third.names(), (2000.0, 10.0, 60.0), strict=True):
        assert got.axes[name].target_mm == pytest.approx(want - cell.axes[name].offset_mm)
    first = stations[0].axes
    assert got.axes[first.x].target_mm == pytest.approx(500.0 - cell.axes[first.x].offset_mm)
    assert got.outputs.heads == (1 << stations[0].water_jet) | (1 << stations[2].spindle)
    assert not got.outputs.water_jet and not got.outputs.spindle
    # Inputs: every station's tool in M.
    axes = {
        name: AxisImage(
            name, 1, DriveState.OPERATION_ENABLED, True, False, 0x27, pos, 1.0, pos, 0.0, True, True
        )
        for name, pos in ((n, 10.0 * k) for k, n in enumerate(cell.axes))
    }
    belt = BeltImage(1234, 1234, 12.5, 499.0, True, DriveState.OPERATION_ENABLED, True, 500.0, True)
    io = IoImage(True, True, True, 0b110, True, True)
    img = FieldImage(2_000_000_000, 17, axes, belt, io, BusHealth(True, 9, 0, 0, ()), ())
    inp = InputAdapter(cell)(img)
    assert len(inp.tools_m) == 4 and inp.tools_m[0] == inp.tool_m
    for st, tool in zip(stations, inp.tools_m, strict=True):
        want = tuple(axes[n].position_mm + cell.axes[n].offset_mm for n in st.axes.names())
        assert tool == pytest.approx(want)
