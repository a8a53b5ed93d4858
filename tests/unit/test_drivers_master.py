"""CellMaster against the simulated plant on the lockstep hub, in one process."""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np
import pytest
from ruckig import InputParameter, OutputParameter, Result, Ruckig

from controller.configuration.cell import BusConfig, BusInterface, CellConfig, load_cell
from drivers.bus import BusOpenError, in_private_netns, open_bus
from drivers.canopen import objects as o
from drivers.canopen.cia402 import DriveRequest, DriveState
from drivers.canopen.image import (
    AxisCommand,
    BeltCommand,
    FaultKind,
    FieldCommand,
    FieldImage,
    Outputs,
)
from drivers.canopen.master import CellMaster, StartupError
from drivers.units import NS_PER_S
from harness.lockstep import LockstepRig
from sim_hw.objects import DefectMix, ProductRange, generate_objects

ROOT = Path(__file__).resolve().parents[2]
BELT_MM_S = 300.0


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return load_cell(ROOT / "config/cell-one-gantry.yaml")


def enable_command(image: FieldImage, belt_mm_s: float = BELT_MM_S) -> FieldCommand:
    return FieldCommand(
        {n: AxisCommand(a.position_mm, DriveRequest.ENABLE) for n, a in image.axes.items()},
        BeltCommand(belt_mm_s, DriveRequest.ENABLE),
        Outputs(),
    )


def run(
    rig: LockstepRig,
    cycles: int,
    command: Callable[[FieldImage], FieldCommand] = enable_command,
) -> list[FieldImage]:
    images = []
    for _ in range(cycles):
        img = rig.master.read(rig.now_ns)
        images.append(img)
        rig.master.write(command(img), rig.now_ns)
        rig.advance_cycle()
    return images


def started(cell: CellConfig, **kwargs: object) -> LockstepRig:
    rig = LockstepRig(cell, **kwargs)  # type: ignore[arg-type]
    rig.start_up()
    run(rig, 600)
    return rig


def all_faults(images: list[FieldImage]) -> list[object]:
    return [f for img in images for f in img.faults]


def test_start_up_reaches_csp_and_belt_speed_within_2s(cell: CellConfig) -> None:
    rig = LockstepRig(cell)
    report = rig.start_up()
    assert {n.name for n in report.nodes} == {n.name for n in cell.nodes}
    assert report.bus_load.load < 0.6 and not report.warnings
    axis_report = next(n for n in report.nodes if n.name == "axis_x")
    assert axis_report.vendor_id == 0xCE1
    t_enabled = t_speed = None
    for img in run(rig, 1000):
        if t_enabled is None and img.all_axes_enabled:
            t_enabled = img.t_ns
        if t_speed is None and abs(img.belt.velocity_mm_s - BELT_MM_S) < 1.0:
            t_speed = img.t_ns
        assert not img.faults, img.faults
    assert t_enabled is not None and t_enabled < 2 * NS_PER_S
    assert t_speed is not None and t_speed < 2 * NS_PER_S
    for name in ("x", "y", "z"):
        assert rig.plant.axes[name].mode == o.OperationMode.CYCLIC_SYNC_POSITION
        assert rig.plant.axis_state(name) is DriveState.OPERATION_ENABLED
    assert rig.plant.belt_velocity_mm_s == pytest.approx(BELT_MM_S)
    rig.close()


def test_jerk_limited_move_follows_and_every_sync_carries_every_rpdo(
    cell: CellConfig, tmp_path: Path
) -> None:
    trace = tmp_path / "trace.log"
    rig = started(cell, trace_path=trace)
    period = cell.cycle.period_us / 1e6
    names = ("x", "y", "z")
    otg = Ruckig(3, period)
    inp, out = InputParameter(3), OutputParameter(3)
    img = rig.master.read(rig.now_ns)
    inp.current_position = [img.axes[n].position_mm for n in names]
    inp.max_velocity = [cell.axes[n].max_velocity_mm_s for n in names]
    inp.max_acceleration = [cell.axes[n].max_acceleration_mm_s2 for n in names]
    inp.max_jerk = [cell.axes[n].max_jerk_mm_s3 for n in names]
    goals = [[500.0, 40.0, 20.0], [100.0, 260.0, 180.0]]
    setpoint = list(inp.current_position)
    goal_index = 0
    inp.target_position = goals[0]

    def command(image: FieldImage) -> FieldCommand:
        nonlocal goal_index, setpoint
        result = otg.update(inp, out)
        setpoint = list(out.new_position)
        out.pass_to_input(inp)
        if result == Result.Finished and goal_index + 1 < len(goals):
            goal_index += 1
            inp.target_position = goals[goal_index]
        return FieldCommand(
            {n: AxisCommand(setpoint[i], DriveRequest.ENABLE) for i, n in enumerate(names)},
            BeltCommand(BELT_MM_S),
        )

    rig.master.write(command(img), rig.now_ns)
    rig.advance_cycle()
    images = run(rig, 1500, command)
    assert not all_faults(images)
    worst = max(abs(a.following_error_mm) for img in images for a in img.axes.values())
    assert worst < 0.5 * cell.axes["x"].following_error_window_mm
    final = images[-1]
    for i, n in enumerate(names):
        assert final.axes[n].position_mm == pytest.approx(goals[1][i], abs=0.01)
    rig.close()
    # From the trace: between consecutive SYNCs every axis and I/O RPDO exactly once.
    rpdos = [o.RPDO_BASES[0] + n.node_id for n in cell.nodes if n.role.value in ("axis", "io")]
    belt_rpdo = o.RPDO_BASES[0] + cell.node(cell.belt.drive).node_id
    intervals: list[list[int]] = []
    for msg in can.LogReader(str(trace)):
        if msg.is_rx:
            continue
        if msg.arbitration_id == o.SYNC_COB_ID:
            intervals.append([])
        elif intervals:
            intervals[-1].append(msg.arbitration_id)
    cyclic = intervals[-1500:-1]
    assert len(cyclic) == 1499
    for ids in cyclic:
        for cob in rpdos:
            assert ids.count(cob) == 1
    belt_counts = [ids.count(belt_rpdo) for ids in cyclic]
    assert sum(belt_counts) == pytest.approx(1499 / cell.belt.drive_pdo_every_cycles, abs=1)


def test_two_runs_give_identical_traces(cell: CellConfig, tmp_path: Path) -> None:
    objs = generate_objects(np.random.default_rng(7), 3, ProductRange(), DefectMix(), (20.0, 60.0))
    paths = []
    for k in range(2):
        p = tmp_path / f"t{k}.log"
        rig = LockstepRig(cell, objects=objs, trace_path=p)
        rig.start_up()
        run(rig, 400)
        rig.close()
        paths.append(p)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert len(paths[0].read_bytes()) > 10_000


def faults_after(rig: LockstepRig, inject: Callable[[], None], cycles: int = 60) -> list:
    inject()
    return all_faults(run(rig, cycles))


def test_monitored_faults(cell: CellConfig) -> None:
    rig = started(cell)
    # EMCY from a drive fault.
    f = faults_after(rig, lambda: rig.plant.trip_drive_fault("axis_y", o.EMCY_OVERCURRENT_OUTPUT))
    emcy = [x for x in f if x.kind is FaultKind.EMCY]
    assert emcy and emcy[0].device == "axis_y" and emcy[0].code == 0x2310
    assert "over-current" in emcy[0].text
    assert any(x.kind is FaultKind.DRIVE_FAULT and x.device == "axis_y" for x in f)

    def reset(img: FieldImage) -> FieldCommand:
        cmd = enable_command(img)
        axes = dict(cmd.axes)
        axes["y"] = AxisCommand(img.axes["y"].position_mm, DriveRequest.FAULT_RESET)
        return cmd._replace(axes=axes)

    run(rig, 10, reset)
    images = run(rig, 20)
    assert images[-1].axes["y"].operation_enabled
    # Missing TPDOs.
    f = faults_after(rig, lambda: rig.plant.drop_tpdos("axis_z", 5), 20)
    assert [x.device for x in f if x.kind is FaultKind.TPDO_MISSING] == ["axis_z"]
    # Heartbeat loss (silenced node).
    rig.plant.silence_node("belt_encoder")
    f = all_faults(run(rig, 200))
    kinds = {(x.kind, x.device) for x in f}
    assert (FaultKind.HEARTBEAT_LOST, "belt_encoder") in kinds
    assert (FaultKind.TPDO_MISSING, "belt_encoder") in kinds
    rig.plant.silence_node("belt_encoder", False)
    run(rig, 50)
    # Error frames.
    f = faults_after(rig, lambda: rig.plant.send_error_frames(3), 3)
    assert [x.value for x in f if x.kind is FaultKind.BUS_ERROR] == [3.0]
    # Encoder jump.
    f = faults_after(rig, lambda: rig.plant.jump_encoder(10_000), 5)
    assert [x.kind for x in f] == [FaultKind.ENCODER_JUMP]
    # Encoder frozen while the belt runs.
    f = faults_after(rig, lambda: rig.plant.freeze_encoder(True), cell.belt.frozen_cycles + 5)
    assert [x.kind for x in f] == [FaultKind.ENCODER_FROZEN]
    rig.plant.freeze_encoder(False)
    run(rig, 5)
    # Node reset (power cycle of the I/O module).
    f = faults_after(rig, lambda: rig.plant.power_cycle_node("io"), 10)
    assert any(x.kind is FaultKind.NODE_RESET and x.device == "io" for x in f)
    rig.close()


def test_following_error_and_soft_limit(cell: CellConfig) -> None:
    rig = started(cell)

    def jump(img: FieldImage) -> FieldCommand:
        cmd = enable_command(img)
        axes = dict(cmd.axes)
        axes["x"] = AxisCommand(img.axes["x"].demand_mm + 40.0)
        return cmd._replace(axes=axes)

    f = all_faults(run(rig, 5, jump))
    fe = [x for x in f if x.kind is FaultKind.FOLLOWING_ERROR]
    assert fe and fe[0].device == "axis_x" and abs(fe[0].value) > 2.0

    def beyond(img: FieldImage) -> FieldCommand:
        cmd = enable_command(img)
        axes = dict(cmd.axes)
        axes["z"] = AxisCommand(cell.axes["z"].max_mm + 5.0)
        return cmd._replace(axes=axes)

    images = run(rig, 150, beyond)
    limit = [x for x in all_faults(images) if x.kind is FaultKind.SOFT_LIMIT]
    assert (
        len(limit) == 1 and limit[0].device == "axis_z" and limit[0].value == pytest.approx(205.0)
    )
    assert max(img.axes["z"].demand_mm for img in images) <= cell.axes["z"].max_mm
    assert rig.plant.axis_position_mm("z") == pytest.approx(cell.axes["z"].max_mm, abs=0.01)
    rig.close()


def test_silent_bus(cell: CellConfig) -> None:
    rig = started(cell)
    for node in cell.nodes:
        rig.plant.silence_node(node.name)
    f = all_faults(run(rig, 10))
    assert any(x.kind is FaultKind.BUS_SILENT for x in f)
    rig.close()


def test_drive_watchdog_quick_stops_when_master_heartbeat_stops(cell: CellConfig) -> None:
    rig = started(cell)
    assert rig.plant.axis_state("x") is DriveState.OPERATION_ENABLED
    rig.plant.on_outputs_changed.append(lambda t, v: None)
    rig.plant.axes["x"].velocity = 50_000.0  # moving at 50 mm/s when the master dies
    # The master stops: no more SYNC, RPDO or heartbeat. Only the plant runs on.
    for _ in range(200):
        rig.advance_cycle()
    for name in ("x", "y", "z"):
        assert rig.plant.axis_state(name) is DriveState.FAULT
        assert rig.plant.axes[name].velocity == 0.0
    assert rig.plant.belt_drive is not None and rig.plant.belt_drive.sm.state is DriveState.FAULT
    rig.close()


def test_node_not_answering_fails_start_up(cell: CellConfig) -> None:
    rig = LockstepRig(cell)
    rig.plant.silence_node("axis_z")
    with pytest.raises(StartupError) as err:
        rig.start_up()
    assert err.value.node == "axis_z" and err.value.node_id == 3
    assert "axis_z" in str(err.value) and "0x703" in str(err.value)


def _eds_variant(tmp_path: Path, replace: tuple[str, str]) -> Path:
    text = (ROOT / "config/eds/sim_axis.eds").read_text()
    assert replace[0] in text
    p = tmp_path / "variant.eds"
    p.write_text(text.replace(*replace))
    return p


def _with_axis_eds(cell: CellConfig, eds: Path) -> CellConfig:
    nodes = tuple(
        dataclasses.replace(n, eds=str(eds)) if n.name == "axis_y" else n for n in cell.nodes
    )
    return dataclasses.replace(cell, nodes=nodes)


def test_eds_without_csp_fails_naming_node_and_object(cell: CellConfig, tmp_path: Path) -> None:
    eds = _eds_variant(
        tmp_path,
        (
            "ParameterName=Supported drive modes\nObjectType=0x7\nDataType=0x0007\n"
            "AccessType=ro\nDefaultValue=0x00000080",
            "ParameterName=Supported drive modes\nObjectType=0x7\nDataType=0x0007\n"
            "AccessType=ro\nDefaultValue=0x00000004",
        ),
    )
    with pytest.raises(StartupError) as err:
        LockstepRig(_with_axis_eds(cell, eds))
    assert err.value.node == "axis_y" and "0x6502" in str(err.value)
    assert "CYCLIC_SYNC_POSITION" in str(err.value)


def test_eds_without_target_position_fails(cell: CellConfig, tmp_path: Path) -> None:
    eds = _eds_variant(tmp_path, ("[607A]", "[5FFF]"))
    with pytest.raises(StartupError) as err:
        LockstepRig(_with_axis_eds(cell, eds))
    assert err.value.node == "axis_y" and err.value.object == "0x607A:0"


def test_encoder_wrap_is_unwrapped(cell: CellConfig) -> None:
    start = (1 << 32) - 2_000  # 20 mm before the 32-bit wrap at 100 counts/mm
    rig = LockstepRig(cell, encoder_initial_count=start)
    rig.start_up()
    images = run(rig, 800)
    counts = [img.belt.encoder_counts for img in images if img.belt.encoder_fresh]
    assert all(b >= a for a, b in itertools.pairwise(counts))
    assert counts[-1] > 1 << 32
    assert images[-1].belt.encoder_raw < start
    assert images[-1].belt.position_mm == pytest.approx(rig.plant.belt_travel_mm, abs=5.0)
    assert not all_faults(images)


def test_belt_travel_goes_on_through_a_missing_encoder_sample(cell: CellConfig) -> None:
    """A late encoder TPDO must not make the belt travel step back and forth: the
    belt-compensated setpoints would jerk by a cycle's worth of belt each time."""
    rig = started(cell)
    step = BELT_MM_S * cell.cycle.period_us / 1e6
    for drops in (1, 2):
        rig.plant.drop_tpdos("belt_encoder", drops)
        images = run(rig, 12)
        assert sum(not img.belt.encoder_fresh for img in images) == drops
        steps = [b.belt.position_mm - a.belt.position_mm for a, b in itertools.pairwise(images)]
        assert max(abs(d - step) for d in steps) < 0.05 * step, steps
    assert not all_faults(images)


def _drive_reference_through_a_gap(
    cell: CellConfig, lost: int, skipped_write: bool
) -> tuple[list[float], list[FieldImage]]:
    """Axis x moving at a constant 300 mm/s; ``lost`` slots without a scan (and with
    ``skipped_write`` one more scan that read but sent nothing) in the middle. Returns
    the drive's reference at every slot and the master's images."""
    rig = started(cell)
    period = cell.cycle.period_us / 1e6
    img = rig.master.read(rig.now_ns)
    x0 = img.axes["x"].position_mm
    slot = 0

    def command(image: FieldImage) -> FieldCommand:
        cmd = enable_command(image)
        axes = dict(cmd.axes)
        axes["x"] = AxisCommand(x0 + 300.0 * period * slot, DriveRequest.ENABLE)
        return FieldCommand(axes, cmd.belt, cmd.outputs)

    rig.master.write(command(img), rig.now_ns)
    drive = rig.plant.axes["x"]
    reference: list[float] = []
    images: list[FieldImage] = []
    for k in range(1, 120):
        rig.advance_cycle()
        slot = k
        reference.append(drive.reference)
        if 60 <= k < 60 + lost:
            continue  # a lost slot: no read, no SYNC
        img = rig.master.read(rig.now_ns)
        images.append(img)
        if skipped_write and k == 60 + lost:
            rig.master.skip_write(rig.now_ns)
            continue
        rig.master.write(command(img), rig.now_ns)
    return reference, images


@pytest.mark.parametrize(("lost", "skipped_write"), [(4, False), (1, False), (0, True), (3, True)])
def test_the_drive_never_steps_back_after_a_gap(
    cell: CellConfig, lost: int, skipped_write: bool
) -> None:
    """After slots without a SYNC the drive must not take the target that was pending
    from before the gap (it went on along its last step meanwhile): its reference goes
    on forward, within a slot's step of the steady motion."""
    reference, images = _drive_reference_through_a_gap(cell, lost, skipped_write)
    steps = [b - a for a, b in itertools.pairwise(reference[5:])]
    step = 300.0 * cell.cycle.period_us / 1e6 * cell.axes["x"].counts_per_mm
    assert min(steps) > 0.0, steps[50:70]
    assert max(steps) < 1.6 * step, steps[50:70]
    assert not [f for f in all_faults(images) if f.kind is FaultKind.FOLLOWING_ERROR]


def test_light_barrier_and_exposures(cell: CellConfig) -> None:
    objs = generate_objects(np.random.default_rng(3), 2, ProductRange(), DefectMix(), (30.0, 40.0))
    rig = LockstepRig(cell, objects=objs)
    rig.start_up()
    seen: list[bool] = []
    trigger = {"on": False}

    def command(img: FieldImage) -> FieldCommand:
        seen.append(img.io.light_barrier)
        trigger["on"] = img.io.light_barrier and not trigger["on"]
        return enable_command(img)._replace(
            outputs=Outputs(camera_trigger=trigger["on"], laser=True)
        )

    run(rig, 1500, command)
    edges = sum(1 for a, b in itertools.pairwise(seen) if b and not a)
    assert edges == 2
    assert len(rig.plant.exposures) >= 2
    ev = rig.plant.exposures[0]
    assert ev.laser and not ev.led
    assert ev.belt_travel_mm == pytest.approx(rig.plant.placed[0].d_mm, abs=5.0)


def test_udp_multicast_refused_outside_private_namespace() -> None:
    if in_private_netns():
        pytest.skip("this process runs in a private network namespace")
    with pytest.raises(BusOpenError, match="private network namespace"):
        open_bus(BusConfig(BusInterface.UDP_MULTICAST, "239.74.163.2"))


def test_lockstep_needs_hub() -> None:
    with pytest.raises(BusOpenError, match="hub"):
        open_bus(BusConfig(BusInterface.LOCKSTEP, "x"))


def test_master_on_python_can_virtual_bus(cell: CellConfig) -> None:
    # The master also runs on python-can's virtual bus (the plant steps in lockstep).
    v_cell = dataclasses.replace(cell, bus=BusConfig(BusInterface.VIRTUAL, "fb-virtual"))
    mbus = open_bus(v_cell.bus)
    pbus = open_bus(v_cell.bus)
    from sim_hw.plant import SimPlant

    plant = SimPlant(v_cell, pbus)
    now = [0]

    def wait(s: float) -> None:
        now[0] += round(s * NS_PER_S)
        plant.step(now[0])

    master = CellMaster(v_cell, mbus)
    try:
        master.start_up(lambda: now[0], wait)
        for _ in range(50):
            img = master.read(now[0])
            master.write(enable_command(img), now[0])
            wait(cell.cycle.period_us / 1e6)
        assert img.all_axes_enabled
    finally:
        mbus.shutdown()
        pbus.shutdown()


# --- start-up checks with vendor EDS files ----------------------------------------------------

SUPPORTED_MODES_WITH_DEFAULT = (
    "ParameterName=Supported drive modes\nObjectType=0x7\nDataType=0x0007\n"
    "AccessType=ro\nDefaultValue=0x00000080\n"
)
SUPPORTED_MODES_WITHOUT_DEFAULT = (
    "ParameterName=Supported drive modes\nObjectType=0x7\nDataType=0x0007\nAccessType=ro\n"
)


def test_eds_without_supported_modes_default_asks_the_device(
    cell: CellConfig, tmp_path: Path
) -> None:
    eds = _eds_variant(tmp_path, (SUPPORTED_MODES_WITH_DEFAULT, SUPPORTED_MODES_WITHOUT_DEFAULT))
    rig = LockstepRig(_with_axis_eds(cell, eds))
    # sim_hw's drive with that EDS reports the modes it has (CSP) when asked.
    assert rig.plant.axes["y"].get_int(o.SUPPORTED_DRIVE_MODES) == 0x80
    rig.start_up()
    images = run(rig, 300)
    assert images[-1].all_axes_enabled
    rig.close()


def test_device_without_csp_fails_when_the_eds_has_no_default(
    cell: CellConfig, tmp_path: Path
) -> None:
    eds = _eds_variant(tmp_path, (SUPPORTED_MODES_WITH_DEFAULT, SUPPORTED_MODES_WITHOUT_DEFAULT))
    rig = LockstepRig(_with_axis_eds(cell, eds))
    rig.plant.axes["y"].live[(o.SUPPORTED_DRIVE_MODES, 0)] = lambda: 0x04  # PV only
    with pytest.raises(StartupError) as err:
        rig.start_up()
    assert err.value.node == "axis_y" and err.value.object == "0x6502:0"
    assert "device does not support CYCLIC_SYNC_POSITION" in str(err.value)


def test_start_up_waits_for_the_mode_display_to_follow(cell: CellConfig) -> None:
    rig = LockstepRig(cell)
    drive = rig.plant.axes["y"]
    reads = [0]

    def lagging_display() -> int:
        # The drive shows the new mode only from the fourth read on.
        reads[0] += 1
        return drive.mode if reads[0] > 3 else 0

    drive.live[(o.MODES_OF_OPERATION_DISPLAY, 0)] = lagging_display
    rig.start_up()
    assert reads[0] == 4
    rig.close()


def test_mode_display_that_never_follows_fails_naming_node_and_values(cell: CellConfig) -> None:
    rig = LockstepRig(cell)
    rig.plant.axes["z"].live[(o.MODES_OF_OPERATION_DISPLAY, 0)] = lambda: 0
    with pytest.raises(StartupError) as err:
        rig.start_up()
    assert err.value.node == "axis_z" and err.value.object == "0x6061:0"
    text = str(err.value)
    assert "0x6061 is 0" in text and "8 (CYCLIC_SYNC_POSITION) written to 0x6060" in text
    assert rig.now_ns < 3 * NS_PER_S  # bounded: 0.5 s of waiting, not forever


def test_optional_objects_missing_from_the_eds_are_named(cell: CellConfig, tmp_path: Path) -> None:
    eds = _eds_variant(tmp_path, ("[1006]", "[5FFE]"))
    rig = LockstepRig(_with_axis_eds(cell, eds))
    report = rig.start_up()
    skipped = [w for w in report.warnings if "0x1006" in w]
    assert skipped == [f"axis_y (id 2): optional 0x1006:0 not in the EDS {eds.name}: skipped"]
    rig.close()
