"""sim_hw's camera server in this process: settings, exposures rendered ahead or again,
images equal to render_capture's for the same counts, dark frames, a server gone."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.cameras import (
    Camera,
    CameraConfigError,
    CameraDisconnectedError,
    CameraError,
    CameraSettings,
    PixelFormat,
    TriggerMode,
    TriggerRecord,
)
from drivers.cameras.bundle import CaptureBundle
from drivers.cameras.simcam import SimCameraSource
from drivers.lockstep import LockstepHub
from sim_hw.cameras import render_object
from sim_hw.camserver import SimCameraServer, serve_cameras
from sim_hw.machine import load_machine
from sim_hw.objects import DefectMix, ProductRange, generate_objects
from sim_hw.plant import ExposureEvent, SimPlant
from sim_hw.scene.rig import CameraRig

ROOT = Path(__file__).resolve().parents[2]
CALIBRATION = str(ROOT / "config/calibration/sim_rig.yaml")
SEED = 5
WAIT_S = 30.0
"""Bound on any wait for the render workers (a render takes ~0.5-1 s here)."""


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[SimPlant, SimCameraServer]]:
    cell = load_machine(ROOT / "config/cell-one-gantry.yaml")
    objs = generate_objects(np.random.default_rng(SEED), 3, ProductRange(), DefectMix(), (150, 350))
    plant = SimPlant(cell, LockstepHub().connect("plant"), objects=objs)
    server = serve_cameras(
        plant,
        tmp_path_factory.mktemp("cams"),
        calibration=CALIBRATION,
        workers=1,
        seed=SEED,
        tolerance_counts=0,
    )
    deadline = time.monotonic() + WAIT_S
    while not server.renderer.ready:
        assert time.monotonic() < deadline, "render worker did not warm up"
        time.sleep(0.05)
    assert server.renderer.failure is None
    yield plant, server
    server.close()


@pytest.fixture(scope="module")
def rig() -> CameraRig:
    return CameraRig.from_calibration(CALIBRATION)


def cameras(server: SimCameraServer, fmt: PixelFormat) -> list[Camera]:
    cams = [Camera(SimCameraSource(c.path), max_latency_s=WAIT_S) for c in server.cams]
    for cam in cams:
        cam.configure(CameraSettings(exposure_us=1000.0, pixel_format=fmt))
        cam.start()
    return cams


def expose(
    plant: SimPlant,
    server: SimCameraServer,
    cams: list[Camera],
    index: int,
    counts: int,
    lights: tuple[bool, bool, bool],
) -> list[np.ndarray]:
    cpm = plant.cell.belt.encoder_counts_per_mm
    travel = plant.placed[index].d_mm + counts / cpm
    plant.travel_mm = travel
    ev = ExposureEvent(0, 1_000, *lights, travel, round(travel * cpm))
    for cam in cams:
        cam.expect(TriggerRecord(index, 0, ev.encoder_count, 0))
    server._on_exposure(ev)
    return [cam.wait_frame(WAIT_S).image for cam in cams]


def bundle(plant: SimPlant, rig: CameraRig, index: int, counts: tuple[int, int, int]) -> Any:
    b = render_object(
        plant.placed[index].spec,
        index,
        *counts,
        plant.cell.belt.encoder_counts_per_mm,
        rig,
        SEED,
        beam_height_mm=plant.cell.layout.light_barrier_height_mm,
    )
    assert isinstance(b, CaptureBundle)
    return b


def test_settings_the_camera_refuses(served: tuple[SimPlant, SimCameraServer]) -> None:
    _, server = served
    src = SimCameraSource(server.cams[0].path)
    try:
        assert src.info["width"] == 752 and src.info["height"] == 582
        for settings, why in (
            (CameraSettings(exposure_us=5.0), "exposure 5.0 us outside"),
            (CameraSettings(exposure_us=1000.0, gain_db=30.0), "gain 30.0 dB outside"),
            (CameraSettings(exposure_us=1000.0, line="Line3"), "'Line3' not among"),
            (CameraSettings(exposure_us=1000.0, trigger=TriggerMode.FREE_RUN), "free run"),
            (
                CameraSettings(exposure_us=1000.0, pixel_format=PixelFormat.BAYER_RG8),
                "BayerRG8 not among",
            ),
        ):
            with pytest.raises(CameraConfigError, match=why):
                src.configure(settings)
        with pytest.raises(CameraError, match="in use"):
            SimCameraSource(server.cams[0].path)
    finally:
        src.close()


def test_frames_equal_render_capture_at_the_true_counts(
    served: tuple[SimPlant, SimCameraServer], rig: CameraRig
) -> None:
    """Tolerance 0: each exposure is rendered at its true counts; the pattern frame
    (Mono8) and the LED frame (BGR8) are render_capture's images, bit for bit."""
    plant, server = served
    server.renderer.tolerance_counts = 0
    mono = cameras(server, PixelFormat.MONO8)
    pattern = expose(plant, server, mono, 0, 5_031, (True, False, False))
    for cam in mono:
        cam.close()
    bgr = cameras(server, PixelFormat.BGR8)
    led = expose(plant, server, bgr, 0, 6_047, (False, True, True))
    relief = expose(plant, server, bgr, 0, 7_066, (False, True, False))
    dark = expose(plant, server, bgr, 0, 8_000, (False, False, False))
    for cam in bgr:
        cam.close()
    want = bundle(plant, rig, 0, (5_031, 6_047, 7_066))
    for i in range(4):
        assert np.array_equal(pattern[i], want.pattern[i])
        assert np.array_equal(led[i], want.led[i])
        assert np.array_equal(relief[i], want.relief[i])
        assert not dark[i].any()
    # Different lights, different pictures: the LED and relief images differ where the
    # raking LED lights the object; the pattern is grey.
    assert np.abs(led[0].astype(int) - relief[0]).mean() > 1.0


def test_render_ahead_delivered_within_tolerance(
    served: tuple[SimPlant, SimCameraServer], rig: CameraRig
) -> None:
    """With the belt moving, object 1 is rendered before its trigger; a trigger 30
    counts from the prediction gets those images (no new render), within a few DN of
    render_capture's at the true counts."""
    plant, server = served
    server.renderer.tolerance_counts = 50
    assert plant.belt_drive is not None
    plant.belt_drive.velocity = 500.0 * plant.cell.belt.drive_counts_per_mm
    plant.travel_mm = plant.placed[1].d_mm - 200.0
    stats = server.renderer.stats
    before = (stats.speculated, stats.rerendered, stats.hits)
    predicted = server.renderer.predicted(500.0)
    deadline = time.monotonic() + WAIT_S
    while 1 not in server.renderer._objects or not server.renderer._objects[1].future.done():
        assert time.monotonic() < deadline, "object 1 was not rendered ahead"
        time.sleep(0.05)
    assert server.renderer._objects[1].counts == predicted
    cams = cameras(server, PixelFormat.MONO8)
    t0 = time.monotonic()
    got = expose(plant, server, cams, 1, predicted[0] + 30, (True, False, False))
    latency = time.monotonic() - t0
    for cam in cams:
        cam.close()
    assert stats.speculated >= before[0] + 1  # objects 1 and 2 are within the look-ahead
    assert stats.rerendered == before[1]
    assert stats.hits == before[2] + 1
    assert latency < 0.5, f"a frame rendered ahead took {latency:.3f} s"
    ahead = bundle(plant, rig, 1, predicted)
    true = bundle(plant, rig, 1, (predicted[0] + 30, predicted[1] + 30, predicted[2] + 30))
    for i in range(4):
        assert np.array_equal(got[i], ahead.pattern[i])
        assert np.abs(got[i].astype(int) - true.pattern[i]).mean() < 1.5
    plant.belt_drive.velocity = 0.0


def test_server_gone_is_a_clear_disconnect(tmp_path: Path) -> None:
    cell = load_machine(ROOT / "config/cell-one-gantry.yaml")
    plant = SimPlant(cell, LockstepHub().connect("plant"))
    renderer_server = serve_cameras(
        plant, tmp_path, calibration=CALIBRATION, workers=1, seed=0, tolerance_counts=0
    )
    cam = Camera(SimCameraSource(renderer_server.cams[2].path))
    cam.configure(CameraSettings(exposure_us=1000.0))
    cam.start()
    cam.expect(TriggerRecord(0, 0, 0, 0))
    renderer_server.close()
    with pytest.raises(CameraDisconnectedError, match="closed the connection") as gone:
        cam.wait_frame(5.0)
    assert len(gone.value.pending) == 1
    cam.close()


def test_object_specs_cross_to_the_render_workers_compiled_or_not() -> None:
    """The workers get the tuber specs by pickle; the compiled build's frozen
    dataclasses are rebuilt by their constructors, field for field the same."""
    import pickle

    import numpy as np

    from sim_hw.objects import DefectMix, ProductRange, generate_objects

    specs = generate_objects(np.random.default_rng(3), 4, ProductRange(), DefectMix(), (60, 200))
    back = pickle.loads(pickle.dumps(specs))
    assert back == specs
    assert [d.defect_class for s in back for d in s.defects] == [
        d.defect_class for s in specs for d in s.defects
    ]
