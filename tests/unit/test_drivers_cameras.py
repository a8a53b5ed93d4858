"""The camera interface: pairing frames with trigger records, losses, pixel formats."""

from __future__ import annotations

import subprocess
import sys
from collections import deque

import cv2
import numpy as np
import pytest

from drivers.cameras import (
    Camera,
    CameraConfigError,
    CameraDisconnectedError,
    CameraSettings,
    CameraTimeoutError,
    FailedFrame,
    FrameLostError,
    FrameSource,
    PixelFormat,
    RawFrame,
    TriggerMode,
    TriggerRecord,
    to_image,
)


class Clock:
    """A virtual ns clock that :meth:`ScriptedSource.read` advances."""

    def __init__(self) -> None:
        self.ns = 0

    def __call__(self) -> int:
        return self.ns


class ScriptedSource:
    """Delivers scripted items at scripted times on a virtual clock."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self.script: deque[tuple[int, RawFrame | FailedFrame | str]] = deque()
        self.started = 0
        self.triggers = 0

    @property
    def camera_id(self) -> str:
        return "scripted"

    def at(self, t_ms: float, item: RawFrame | FailedFrame | str) -> None:
        self.script.append((int(t_ms * 1e6), item))

    def configure(self, settings: CameraSettings) -> CameraSettings:
        return settings

    def start(self) -> None:
        self.started += 1

    def stop(self) -> None:
        pass

    def software_trigger(self) -> None:
        self.triggers += 1

    def read(self, timeout_s: float) -> RawFrame | FailedFrame | None:
        until = self.clock.ns + int(timeout_s * 1e9)
        if self.script and self.script[0][0] <= until:
            t, item = self.script.popleft()
            self.clock.ns = max(self.clock.ns, t)
            if isinstance(item, str):
                raise CameraDisconnectedError(self.camera_id, item)
            return item
        self.clock.ns = until
        return None

    def statistics(self) -> dict[str, int]:
        return {"scripted": len(self.script)}

    def close(self) -> None:
        pass


def raw(seq: int | None, value: int = 0) -> RawFrame:
    return RawFrame(np.full((4, 6), value, np.uint8), PixelFormat.MONO8, seq, seq or 0)


def rec(i: int) -> TriggerRecord:
    return TriggerRecord(object_id=i // 3, exposure_index=i % 3, encoder_count=1000 + i, t_ns=i)


@pytest.fixture
def rig() -> tuple[Camera, ScriptedSource, Clock]:
    clock = Clock()
    src = ScriptedSource(clock)
    cam = Camera(src, max_latency_s=0.1, clock=clock)
    cam.configure(CameraSettings(exposure_us=500.0, trigger=TriggerMode.SOFTWARE))
    cam.start()
    return cam, src, clock


def test_scripted_source_is_a_frame_source() -> None:
    assert isinstance(ScriptedSource(Clock()), FrameSource)


def test_frames_carry_their_trigger_in_order(rig: tuple[Camera, ScriptedSource, Clock]) -> None:
    cam, src, _ = rig
    for i in range(3):
        cam.trigger_software(rec(i))
        src.at(5 + 20 * i, raw(65534 + i, value=i))
    got = [cam.wait_frame(1.0) for _ in range(3)]
    assert [f.encoder_count for f in got] == [1000, 1001, 1002]
    assert [f.exposure_index for f in got] == [0, 1, 2]
    assert [int(f.image[0, 0]) for f in got] == [0, 1, 2]
    assert [f.received_ns for f in got] == [5_000_000, 25_000_000, 45_000_000]
    assert src.triggers == 3 and cam.stats.frames == 3 and cam.pending == 0


def test_a_gap_in_the_frame_counter_loses_that_trigger(
    rig: tuple[Camera, ScriptedSource, Clock],
) -> None:
    cam, src, _ = rig
    for i in range(4):
        cam.expect(rec(i))
    src.at(5, raw(10))
    src.at(45, raw(12))  # 11 never came
    src.at(65, raw(13))
    assert cam.wait_frame(1.0).encoder_count == 1000
    with pytest.raises(FrameLostError) as lost:
        cam.wait_frame(1.0)
    assert lost.value.trigger == rec(1) and "frame 11 never arrived" in str(lost.value)
    assert "object 0 exposure 1 (encoder 1001)" in str(lost.value)
    assert [cam.wait_frame(1.0).encoder_count for _ in range(2)] == [1002, 1003]
    assert cam.stats.lost_frames == 1


def test_a_failed_frame_is_lost_with_its_reason(
    rig: tuple[Camera, ScriptedSource, Clock],
) -> None:
    cam, src, _ = rig
    cam.expect(rec(0))
    cam.expect(rec(1))
    src.at(5, FailedFrame(7, "missing-packets"))
    src.at(25, raw(8))
    with pytest.raises(FrameLostError, match="frame 7: missing-packets"):
        cam.wait_frame(1.0)
    assert cam.wait_frame(1.0).trigger == rec(1)


def test_a_late_frame_is_lost_and_not_paired_with_the_next_trigger(
    rig: tuple[Camera, ScriptedSource, Clock],
) -> None:
    cam, src, clock = rig
    cam.expect(rec(0))
    src.at(5, raw(1))
    assert cam.wait_frame(1.0).trigger == rec(0)
    cam.expect(rec(1))  # expected by 105 ms
    clock.ns = 50_000_000
    cam.expect(rec(2))  # expected by 150 ms
    src.at(120, raw(2))  # rec(1)'s frame, too late
    src.at(130, raw(3))  # rec(2)'s frame, in time
    with pytest.raises(FrameLostError, match="no frame within 100 ms"):
        cam.wait_frame(1.0)
    assert clock.ns == 105_000_000
    frame = cam.wait_frame(1.0)
    assert frame.trigger == rec(2) and frame.sequence == 3
    assert cam.stats.late_frames == 1 and cam.stats.lost_frames == 1


def test_timeout_without_trigger(rig: tuple[Camera, ScriptedSource, Clock]) -> None:
    cam, _, clock = rig
    with pytest.raises(CameraTimeoutError, match=r"no frame within 0\.250 s \(0 trigger"):
        cam.wait_frame(0.25)
    assert clock.ns == 250_000_000


def test_a_frame_without_trigger_is_counted_and_dropped(
    rig: tuple[Camera, ScriptedSource, Clock],
) -> None:
    cam, src, _ = rig
    src.at(1, raw(1))
    src.at(2, raw(2))
    cam.expect(rec(0))
    # The first frame synchronises the counter to the oldest record.
    assert cam.wait_frame(1.0).sequence == 1
    with pytest.raises(CameraTimeoutError):
        cam.wait_frame(0.05)
    assert cam.stats.unexpected_frames == 1 and cam.pending == 0


def test_disconnect_names_the_pending_triggers(
    rig: tuple[Camera, ScriptedSource, Clock],
) -> None:
    cam, src, _ = rig
    cam.expect(rec(0))
    cam.expect(rec(1))
    src.at(5, raw(1))
    src.at(10, "no answer from 127.0.0.1")
    assert cam.wait_frame(1.0).trigger == rec(0)
    with pytest.raises(CameraDisconnectedError) as gone:
        cam.wait_frame(1.0)
    assert gone.value.pending == (rec(1),)
    assert "camera scripted: disconnected: no answer from 127.0.0.1" in str(gone.value)


def test_free_run_frames_have_no_trigger() -> None:
    clock = Clock()
    src = ScriptedSource(clock)
    cam = Camera(src, clock=clock)
    cam.configure(CameraSettings(exposure_us=100.0, trigger=TriggerMode.FREE_RUN))
    cam.start()
    src.at(1, raw(5))
    src.at(2, raw(7))
    assert [cam.wait_frame(1.0).trigger for _ in range(2)] == [None, None]
    assert cam.statistics().backend == {"scripted": 0}


def test_start_needs_settings() -> None:
    cam = Camera(ScriptedSource(Clock()))
    with pytest.raises(CameraConfigError, match="configure"):
        cam.start()


def test_arm_switches_to_the_line_and_starts() -> None:
    src = ScriptedSource(Clock())
    cam = Camera(src)
    cam.configure(CameraSettings(exposure_us=300.0, gain_db=2.0, trigger=TriggerMode.SOFTWARE))
    cam.arm("Line1")
    assert cam.settings == CameraSettings(
        exposure_us=300.0, gain_db=2.0, trigger=TriggerMode.LINE, line="Line1"
    )
    assert src.started == 1


def test_pixel_formats() -> None:
    h, w = 4, 6
    mono = to_image(bytes(range(24)), w, h, PixelFormat.MONO8)
    assert mono.shape == (4, 6) and mono[1, 0] == 6
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = 200  # red
    bgr = to_image(rgb.tobytes(), w, h, PixelFormat.RGB8)
    assert bgr.shape == (4, 6, 3) and bgr[0, 0].tolist() == [0, 0, 200]
    assert to_image(rgb.tobytes(), w, h, PixelFormat.BGR8)[0, 0].tolist() == [200, 0, 0]
    # A red scene seen through each Bayer mosaic comes out red.
    for fmt, red_at in (
        (PixelFormat.BAYER_RG8, (0, 0)),
        (PixelFormat.BAYER_GR8, (0, 1)),
        (PixelFormat.BAYER_GB8, (1, 0)),
        (PixelFormat.BAYER_BG8, (1, 1)),
    ):
        mosaic = np.zeros((8, 8), np.uint8)
        mosaic[red_at[0] :: 2, red_at[1] :: 2] = 240
        img = to_image(mosaic.tobytes(), 8, 8, fmt)
        b, g, r = (float(img[2:6, 2:6, c].mean()) for c in range(3))
        assert r > 200 and g < 40 and b < 40, fmt
    with pytest.raises(ValueError, match="need 24"):
        to_image(b"\0" * 10, w, h, PixelFormat.MONO8)
    assert cv2.COLOR_BayerRGGB2BGR == cv2.COLOR_BayerBG2BGR  # OpenCV's naming is shifted


def test_aravis_backend_is_imported_lazily_and_says_what_to_install() -> None:
    code = (
        "import sys\n"
        "import drivers.cameras.aravis as arv\n"
        "assert 'gi' not in sys.modules, 'gi imported at module load'\n"
        "sys.modules['gi'] = None  # as if PyGObject were not installed\n"
        "try:\n"
        "    arv.AravisSource('127.0.0.1')\n"
        "except arv.BackendUnavailableError as exc:\n"
        "    print(exc)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert "camera aravis: the Aravis backend needs PyGObject" in out.stdout
    assert "gir1.2-aravis-0.8" in out.stdout and "pip install -e '.[cameras]'" in out.stdout
