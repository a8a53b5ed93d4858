"""sim_hw's exposure files: written by a process of their own, never by the loop."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np

from controller.configuration.cell import load_cell
from harness.lockstep import LockstepRig
from sim_hw.cameras import TruthCameraWriter
from sim_hw.objects import DefectMix, ProductRange, generate_objects
from sim_hw.plant import ExposureEvent
from sim_hw.truth import PlacedScene, truth_in_view

ROOT = Path(__file__).resolve().parents[2]


def _rig() -> LockstepRig:
    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    objects = generate_objects(np.random.default_rng(4), 3, ProductRange(), DefectMix(), (40, 60))
    return LockstepRig(cell, objects=objects)


def _event(index: int, travel_mm: float) -> ExposureEvent:
    return ExposureEvent(index, 1000 * index, True, False, False, travel_mm, 7 * index)


def test_the_files_hold_the_truth_the_plant_has(tmp_path: Path) -> None:
    """What the writer process puts in a file is what the plant itself would say."""
    rig = _rig()
    plant = rig.plant
    cam_x = plant.cell.layout.camera_x_mm
    writer = TruthCameraWriter(plant, tmp_path, cam_x)
    assert writer._proc.pid != os.getpid()
    # the first object right in front of the cameras, then nothing in view
    in_view = _event(0, plant.placed[0].d_mm + cam_x + 3.0)
    empty = _event(1, plant.placed[0].d_mm - 500.0)
    for ev in (in_view, empty):
        for hook in plant.on_exposure:
            hook(ev)
    assert writer.close() is None
    rig.close()
    docs = [json.loads(p.read_text()) for p in sorted(tmp_path.glob("exp_*.json"))]
    assert [d["exposure_index"] for d in docs] == [0, 1]
    want = truth_in_view(plant, in_view, cam_x)
    assert want is not None
    assert docs[0]["truth"] == json.loads(json.dumps(want))
    assert docs[0]["truth"]["object_index"] == 0
    assert docs[1]["truth"] is None
    assert (writer.sent, writer.dropped, writer.written) == (2, 0, 2)


def test_a_writer_behind_never_holds_up_the_loop(tmp_path: Path) -> None:
    """With the writer process stopped, the loop's hook still returns at once; what
    the full pipe could not take is counted, and everything sent is written later."""
    rig = _rig()
    plant = rig.plant
    writer = TruthCameraWriter(plant, tmp_path, plant.cell.layout.camera_x_mm)
    pid = writer._proc.pid
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)
    try:
        n = 4000  # 140 kB: more than a pipe holds (64 kB by default)
        t0 = time.monotonic()
        for k in range(n):
            for hook in plant.on_exposure:
                hook(_event(k, -1000.0))
        spent = time.monotonic() - t0
    finally:
        os.kill(pid, signal.SIGCONT)
    assert writer.close() is None
    rig.close()
    assert writer.dropped > 0
    assert writer.sent + writer.dropped == n
    assert writer.written == writer.sent
    # a blocked write would have waited for the stopped process forever
    assert spent < 30.0


def test_a_scene_without_the_plant_gives_the_same_truth() -> None:
    rig = _rig()
    plant = rig.plant
    scene = PlacedScene(list(plant.placed), plant.beam_height_mm)
    cam_x = plant.cell.layout.camera_x_mm
    ev = _event(3, plant.placed[1].d_mm + cam_x - 5.0)
    a, b = truth_in_view(plant, ev, cam_x), truth_in_view(scene, ev, cam_x)
    rig.close()
    assert a is not None and a == b
    assert a["object_index"] == 1


def test_a_writer_that_died_is_reported_at_close(tmp_path: Path) -> None:
    rig = _rig()
    writer = TruthCameraWriter(rig.plant, tmp_path, rig.plant.cell.layout.camera_x_mm)
    pid = writer._proc.pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    writer._proc.join(10.0)
    for hook in rig.plant.on_exposure:
        hook(_event(0, -1000.0))  # the loop goes on: nobody reads the pipe any more
    problem = writer.close()
    rig.close()
    assert problem == "the exposure-file writer exited with code -9"
