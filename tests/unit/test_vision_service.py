"""The daemon's vision service alone: pairing frames with captures, deadlines, worker
results, cameras that fail, bundles within the quota (fake cameras and workers)."""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.cell.sequencer import CaptureRecord, Exposure
from controller.configuration.cell import load_cell
from controller.configuration.recipe import load_recipe
from controller.goals import InspectionStatus, ObjectInspection
from controller.ops.vision_service import (
    CAMERA_SETTINGS,
    BundleSaver,
    VisionService,
    deadline_s,
    folder_bytes,
    parse_cameras,
)
from drivers.cameras.bundle import CaptureBundle, load_bundle
from drivers.cameras.interface import (
    CameraDisconnectedError,
    CameraNotFoundError,
    FailedFrame,
    PixelFormat,
    RawFrame,
)

ROOT = Path(__file__).resolve().parents[2]
W, H = 752, 582
MS = 1_000_000


class FakeSource:
    def __init__(self, name: str) -> None:
        self.name = name
        self.items: deque[Any] = deque()
        self.seq = 0
        self.dead = ""

    @property
    def camera_id(self) -> str:
        return self.name

    def configure(self, settings: Any) -> Any:
        return settings

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def software_trigger(self) -> None: ...

    def frame(self, value: int = 100, skip: int = 0, shape: tuple[int, ...] = (H, W, 3)) -> None:
        self.seq += 1 + skip
        self.items.append(RawFrame(np.full(shape, value, np.uint8), PixelFormat.BGR8, self.seq, 0))

    def read(self, timeout_s: float) -> Any:
        if self.dead:
            raise CameraDisconnectedError(self.name, self.dead)
        return self.items.popleft() if self.items else None

    def statistics(self) -> dict[str, int]:
        return {}

    def close(self) -> None: ...


class FakeWorker:
    def __init__(self) -> None:
        self.ready = True
        self.restarts = 0
        self.pid = 4242
        self.got: list[tuple[int, CaptureBundle]] = []
        self.results: list[ObjectInspection] = []
        self.crash = False

    @property
    def held(self) -> int:
        return len(self.got)

    def submit(self, oid: int, bundle: CaptureBundle) -> bool:
        self.got.append((oid, bundle))
        return True

    def poll(self) -> list[ObjectInspection]:
        if self.crash:  # as VisionWorker: found dead, restarted, its objects reported
            self.crash = False
            self.restarts += 1
        out, self.results = self.results, []
        for r in out:
            self.got = [g for g in self.got if g[0] != r.object_id]
        return out

    def close(self, timeout_s: float = 1.0) -> None: ...


class Clock:
    def __init__(self) -> None:
        self.ns = 10_000 * MS

    def __call__(self) -> int:
        return self.ns


@pytest.fixture
def rig(tmp_path: Path) -> Any:
    cell = load_cell(ROOT / "config/cell-one-gantry.yaml")
    recipe = load_recipe(ROOT / "config/recipes/potato.yaml")
    sources = [FakeSource(f"cam{i}") for i in range(4)]
    workers: list[FakeWorker] = []
    clock = Clock()

    def factory(_recipe: Any) -> Any:
        workers.append(FakeWorker())
        return workers[-1]

    svc = VisionService(
        cell,
        recipe,
        lambda name: recipe,
        [(lambda s=s: s) for s in sources],
        workers=1,
        bundle_dir=tmp_path / "bundles",
        quota_bytes=30 * 1024 * 1024,
        worker_factory=factory,
        clock=clock,
    )
    svc.open_cameras()
    svc._pool = [factory(recipe)]  # start() without its thread
    for c in svc.cameras:
        assert c.source is not None
    return svc, sources, workers, clock, cell, recipe


def capture(oid: int, t_s: float = 10.0) -> CaptureRecord:
    def e(k: int) -> Exposure:
        return Exposure(100.0 * oid + 50.0 + k * 10, 5000 * oid + 1000 * k, t_s + k * 0.0204)

    return CaptureRecord(oid, 100.0 * oid, 5000 * oid, e(0), e(1), e(2), 500.0, "potato")


def submit(svc: VisionService, clock: Clock, oid: int, deadline_ms: float = 600.0) -> None:
    t = clock.ns
    svc.on_capture(capture(oid), t + int(deadline_ms * MS), (t, t + 20 * MS, t + 40 * MS))


def test_frames_pair_in_order_into_bundles_and_results_come_back(rig: Any) -> None:
    svc, sources, workers, clock, _cell, _recipe = rig
    submit(svc, clock, 1)
    clock.ns += 50 * MS
    for s in sources:
        for v in (10, 20, 30):
            s.frame(v)
    svc.step()
    (w,) = workers
    assert [oid for oid, _ in w.got] == [1]
    b = w.got[0][1]
    assert b.meta.object_id == 1 and b.meta.has_relief and b.meta.pattern_counts == 5000
    assert b.pattern[0].shape == (H, W) and b.led[0].shape == (H, W, 3)
    assert int(b.pattern[0][0, 0]) == 10 and int(b.led[3][0, 0, 0]) == 20
    assert int(b.relief[2][0, 0, 0]) == 30
    w.results.append(ObjectInspection(1, InspectionStatus.OK))
    clock.ns += 100 * MS
    svc.step()
    (res,) = svc.poll()
    assert res.status is InspectionStatus.OK
    assert svc.stats()["capture_to_goals_ms"]["p50"] == pytest.approx(110.0)


def test_a_stale_frame_is_skipped_and_a_counter_gap_is_a_lost_frame(rig: Any) -> None:
    svc, sources, workers, clock, _cell, _recipe = rig
    for s in sources:
        s.frame(1)  # from a sequence whose request never came
    svc.step()
    clock.ns += 1000 * MS
    submit(svc, clock, 2)
    for i, s in enumerate(sources):
        s.frame(10)
        s.frame(20, skip=1 if i == 2 else 0)  # camera 2 lost its LED frame
        s.frame(30)
    svc.step()
    (res,) = svc.poll()
    assert res.status is InspectionStatus.UNINSPECTED
    assert "cam2" in res.reason and "exposure led never arrived" in res.reason, res.reason
    assert svc.stats()["cameras"]["cam0"]["stale"] == 1
    assert workers[0].got == []


def test_late_objects_are_uninspected_with_their_stage_and_late_results_dropped(rig: Any) -> None:
    svc, sources, workers, clock, _cell, _recipe = rig
    submit(svc, clock, 3, deadline_ms=300)
    clock.ns += 301 * MS
    svc.step()
    (res,) = svc.poll()
    assert "deadline passed" in res.reason and "waiting for frames" in res.reason
    # Its frames still come: they are its, not the next object's.
    submit(svc, clock, 4, deadline_ms=300)
    for s in sources:
        for v in (1, 2, 3, 40, 50, 60):
            s.frame(v)
    svc.step()
    (w,) = workers
    assert [oid for oid, _ in w.got] == [4] and int(w.got[0][1].pattern[0][0, 0]) == 40
    clock.ns += 400 * MS
    svc.step()
    (res,) = svc.poll()
    assert "capture, in worker 0 (pid 4242)" in res.reason, res.reason
    w.results.append(ObjectInspection(4, InspectionStatus.OK))
    svc.step()
    assert svc.poll() == [] and svc.stats()["late_results_dropped"] == 1


def test_a_crashed_worker_s_object_is_reported_with_the_reason(rig: Any) -> None:
    svc, sources, workers, clock, _cell, _recipe = rig
    submit(svc, clock, 5)
    for s in sources:
        for v in (1, 2, 3):
            s.frame(v)
    svc.step()
    (w,) = workers
    w.crash = True
    why = "vision worker crashed (exit code -9); restarted"
    w.results.append(ObjectInspection(5, InspectionStatus.UNINSPECTED, reason=why))
    svc.step()
    (res,) = svc.poll()
    assert res.reason == why
    assert svc.stats()["crashed"] == 1 and svc.stats()["uninspected_by"] == {"crashed": 1}


def test_a_malformed_frame_makes_the_object_uninspected_naming_it(rig: Any) -> None:
    svc, sources, _workers, clock, _cell, _recipe = rig
    submit(svc, clock, 6)
    for i, s in enumerate(sources):
        s.frame(1)
        s.frame(2, shape=(100, 100, 3) if i == 1 else (H, W, 3))
        s.frame(3)
    svc.step()
    (res,) = svc.poll()
    assert "malformed frame" in res.reason and "cam1_led.png" in res.reason, res.reason


def test_a_camera_that_stops_is_a_fault_and_its_objects_are_uninspected(rig: Any) -> None:
    svc, sources, _workers, clock, _cell, _recipe = rig
    submit(svc, clock, 7)
    svc.step()  # waiting for its frames
    sources[3].dead = "no byte for 1.0 s"
    svc.step()
    (res,) = svc.poll()
    assert "camera cam3 stopped sending: no byte for 1.0 s" in res.reason
    assert svc.take_faults() == [("cam3", "camera cam3: no byte for 1.0 s")]
    submit(svc, clock, 8)
    svc.step()
    (res,) = svc.poll()
    assert "camera cam3 is down" in res.reason
    assert svc.stats()["cameras"]["cam3"]["up"] is False


def test_the_deadline_is_the_window_entry_less_the_planning_time(rig: Any) -> None:
    _svc, _s, _w, _c, cell, recipe = rig
    cap = capture(1)
    to_window = cap.s0_mm + cell.layout.window_start_x_mm - cap.pattern.s_mm
    want = cap.pattern.t_s + to_window / 500.0 - recipe.planning.timeout_s
    assert deadline_s(cap, cell, recipe) == pytest.approx(want)


def test_bundles_are_saved_within_the_quota(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)  # noise: the PNGs are as large as the pixels
    img = rng.integers(0, 256, (H, W), np.uint8)
    col = rng.integers(0, 256, (H, W, 3), np.uint8)
    from controller.ops.vision_service import bundle_meta

    bundle = CaptureBundle(bundle_meta(capture(1), 100.0, 4), (img,) * 4, (col,) * 4, (col,) * 4)
    one = sum(a.nbytes for a in (*bundle.pattern, *bundle.led, *bundle.relief))
    saver = BundleSaver(tmp_path / "b", quota_bytes=int(2.5 * one))
    for _ in range(4):
        saver._save(bundle)
    assert saver.saved >= 2 and saver.skipped_quota >= 1
    assert folder_bytes(tmp_path / "b") <= 2.5 * one
    for f in (tmp_path / "b").iterdir():
        assert load_bundle(f).meta.object_id == 1


def test_camera_specs(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="sim:DIR"):
        parse_cameras("nothing")
    with pytest.raises(ValueError, match="unknown camera backend"):
        parse_cameras("gige:1")
    (opener, *_rest) = parse_cameras(f"sim:{tmp_path}")
    with pytest.raises(CameraNotFoundError, match=r"cam0\.sock"):
        opener()


def test_failed_frame_is_named(rig: Any) -> None:
    svc, sources, _workers, clock, _cell, _recipe = rig
    submit(svc, clock, 9)
    for i, s in enumerate(sources):
        s.frame(1)
        if i == 0:
            s.seq += 1
            s.items.append(FailedFrame(s.seq, "render late"))
        else:
            s.frame(2)
        s.frame(3)
    svc.step()
    (res,) = svc.poll()
    assert res.reason == "camera cam0: failed: render late", res.reason


def test_mono_module_cameras_are_mono8_and_their_led_images_stay_grey(tmp_path: Path) -> None:
    """``cameras.module_kinds: [mono, colour]``: module 0's cameras (0 and 1) are set to
    Mono8 and their LED and relief images reach the worker grey; module 1's in BGR."""
    import dataclasses

    from controller.configuration.cell import CameraKind
    from drivers.cameras.interface import PixelFormat

    base = load_cell(ROOT / "config/cell.yaml")
    cams = dataclasses.replace(base.cameras, module_kinds=(CameraKind.MONO, CameraKind.COLOUR))
    cell = dataclasses.replace(base, cameras=cams)
    recipe = load_recipe(ROOT / "config/recipes/potato.yaml")
    sources = [FakeSource(f"cam{i}") for i in range(4)]
    workers: list[FakeWorker] = []
    clock = Clock()
    svc = VisionService(
        cell,
        recipe,
        lambda name: recipe,
        [(lambda s=s: s) for s in sources],
        workers=1,
        bundle_dir=tmp_path / "bundles",
        worker_factory=lambda _r: workers.append(FakeWorker()) or workers[-1],
        clock=clock,
    )
    assert svc.camera_kinds == ("mono", "mono", "colour", "colour")
    svc.open_cameras()
    svc._pool = [FakeWorker()]
    submit(svc, clock, 1)
    clock.ns += 50 * MS
    for i, s in enumerate(sources):
        for v in (10, 20, 30):
            s.frame(v, shape=(H, W) if i < 2 else (H, W, 3))
    svc.step()
    ((oid, b),) = svc._pool[0].got
    assert oid == 1
    assert [b.led_kind(i) for i in range(4)] == ["mono", "mono", "colour", "colour"]
    assert b.relief[0].ndim == 2 and b.relief[3].ndim == 3
    # What the daemon's camera openers configure.
    from controller.ops.vision_service import _settings_of

    fmts = [_settings_of(CAMERA_SETTINGS, svc.camera_kinds, i).pixel_format for i in range(4)]
    assert fmts == [PixelFormat.MONO8, PixelFormat.MONO8, PixelFormat.BGR8, PixelFormat.BGR8]
