"""sim_hw: the plant's objects, light barrier, control commands, SDO server, third-party EDS."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from controller.configuration.cell import CellConfig, NodeRole, load_cell
from drivers.canopen import objects as o
from drivers.canopen.image import AxisCommand, BeltCommand, FieldCommand, Outputs
from drivers.canopen.sdo import parse_response, upload_request
from drivers.lockstep import LockstepHub
from harness.lockstep import LockstepRig
from sim_hw.__main__ import third_party_eds_path
from sim_hw.cameras import TruthCameraWriter
from sim_hw.control import apply_command
from sim_hw.objects import DefectMix, ProductRange, generate_objects
from sim_hw.plant import SimPlant, place_objects

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def cell() -> CellConfig:
    return load_cell(ROOT / "config/cell-one-gantry.yaml")


def test_objects_placed_by_gap() -> None:
    objs = generate_objects(np.random.default_rng(1), 4, ProductRange(), DefectMix(), (30.0, 80.0))
    placed = place_objects(objs, 10.0)
    assert placed[0].d_mm >= objs[0].gap_before_mm
    for a, b, spec in zip(placed, placed[1:], objs[1:], strict=False):
        lo_a, _ = a.spec.extent_body_in_b()
        _, hi_b = b.spec.extent_body_in_b()
        trail_a = a.centre_b[0] + lo_a[0] - a.d_mm  # in M at belt travel 0
        lead_b = b.centre_b[0] + hi_b[0] - b.d_mm
        assert trail_a - lead_b == pytest.approx(spec.gap_before_mm, abs=1e-6)
        assert b.beam_length_mm > 0


def test_light_barrier_follows_belt_travel(cell: CellConfig) -> None:
    objs = generate_objects(np.random.default_rng(2), 2, ProductRange(), DefectMix(), (30.0, 80.0))
    plant = SimPlant(cell, LockstepHub().connect("p"), objects=objs)
    p0 = plant.placed[0]
    plant.travel_mm = p0.d_mm - 0.5
    assert not plant.light_barrier_blocked
    plant.travel_mm = p0.d_mm + 0.5 * p0.beam_length_mm
    assert plant.light_barrier_blocked
    assert plant.object_centre_m(0)[0] == pytest.approx(p0.centre_b[0] + 0.5 * p0.beam_length_mm)
    inside = plant.points_inside_objects_m(np.array([plant.object_centre_m(0)]))
    assert inside.tolist() == [True]
    plant.travel_mm = p0.d_mm + p0.beam_length_mm + 0.5
    assert not plant.light_barrier_blocked
    plant.stick_light_barrier(True)
    assert plant._barrier_reported()


def test_control_commands(cell: CellConfig) -> None:
    plant = SimPlant(cell, LockstepHub().connect("p"))
    assert apply_command(plant, "status")["ok"]
    assert apply_command(plant, "silence axis_x on")["ok"] and plant.nodes["axis_x"].silent
    assert apply_command(plant, "drop io 3")["ok"] and plant.nodes["io"].drop_tpdos == 3
    assert apply_command(plant, "estop open")["ok"] and not plant.estop_ok
    assert apply_command(plant, "encoder jump 500")["ok"]
    assert apply_command(plant, "barrier chatter 4")["ok"]
    bad = apply_command(plant, "trip nowhere")
    assert not bad["ok"] and "unknown node" in bad["error"]
    assert not apply_command(plant, "frobnicate")["ok"]
    assert not apply_command(plant, "drop io")["ok"]


def test_sdo_server_aborts_unknown_objects(cell: CellConfig) -> None:
    hub = LockstepHub()
    plant = SimPlant(cell, hub.connect("p"))
    client = hub.connect("c")
    plant.step(0)
    client.send_data(o.SDO_RX_BASE + 1, upload_request(0x5555, 0))
    plant.step(1_000_000)
    frames = [m for m in iter(lambda: client.recv(0), None) if m.arbitration_id == 0x581]
    resp = parse_response(frames[0].data)
    assert resp is not None and resp.kind == "abort" and resp.abort_code == o.SdoAbort.NO_OBJECT


def test_third_party_eds_drive_configured_and_driven(cell: CellConfig) -> None:
    eds = third_party_eds_path(ROOT)
    if not eds.is_file():
        pytest.skip(f"{eds} absent (../shared not mounted)")
    overrides = {n.name: eds for n in cell.nodes if n.role is NodeRole.AXIS}
    rig = LockstepRig(cell, axis_eds=overrides)
    assert rig.plant.axes["x"].eds.path == eds
    report = rig.start_up()
    assert any("0x1006" in w for w in report.warnings)  # absent there: tolerated
    target = 0.0
    for k in range(700):
        img = rig.master.read(rig.now_ns)
        assert not img.faults, img.faults
        if img.all_axes_enabled:
            target = min(target + 0.2, 80.0)
        cmd = FieldCommand(
            {
                n: AxisCommand(cell.axes[n].park_mm + (target if n == "x" else 0.0))
                for n in img.axes
            },
            BeltCommand(200.0),
        )
        rig.master.write(cmd, rig.now_ns)
        rig.advance_cycle()
        del k
    assert rig.plant.axis_position_mm("x") == pytest.approx(cell.axes["x"].park_mm + 80.0, abs=0.01)
    rig.close()


def test_exposures_record_the_lights_they_were_taken_with(cell: CellConfig, tmp_path: Path) -> None:
    """Every combination of laser, modules' LEDs and raking LED shows in the exposure
    event and in the camera file, so an exposure with the wrong lights is visible."""
    rig = LockstepRig(cell)
    rig.start_up()
    writer = TruthCameraWriter(rig.plant, tmp_path, cell.layout.camera_x_mm)
    combos = list(itertools.product((False, True), repeat=3))

    def cycle(outputs: Outputs) -> None:
        img = rig.master.read(rig.now_ns)
        axes = {n: AxisCommand(a.position_mm) for n, a in img.axes.items()}
        rig.master.write(FieldCommand(axes, BeltCommand(0.0), outputs), rig.now_ns)
        rig.advance_cycle()

    for laser, led, raking in combos:
        lights = Outputs(laser=laser, led=led, raking_led=raking)
        cycle(lights)  # lights first, the trigger one cycle later
        cycle(lights._replace(camera_trigger=True))
        cycle(lights)
        cycle(Outputs())
    rig.close()
    writer.close()
    events = rig.plant.exposures
    assert [(e.laser, e.led, e.raking) for e in events] == combos
    assert writer.written == len(combos)
    docs = [json.loads(p.read_text()) for p in sorted(tmp_path.glob("exp_*.json"))]
    assert [(d["laser"], d["led"], d["raking"]) for d in docs] == combos
