"""The sim camera link: wire format, and SimCameraSource against a fake camera server."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.cameras import (
    Camera,
    CameraConfigError,
    CameraDisconnectedError,
    CameraError,
    CameraNotFoundError,
    CameraSettings,
    FrameLostError,
    PixelFormat,
    TriggerMode,
    TriggerRecord,
    simlink,
)
from drivers.cameras.simcam import SimCameraSource, find_endpoints
from drivers.cameras.simlink import FrameHeader, LinkError, MsgType

TIMEOUT_S = 5.0


# -- wire format ---------------------------------------------------------------------------


def test_frame_round_trip_through_a_split_stream() -> None:
    img = np.arange(6 * 4 * 3, dtype=np.uint8).reshape(4, 6, 3)
    head = FrameHeader("cam2", 7, 123_456_789, 800.0, 6, 4, PixelFormat.BGR8)
    fixed, pixels = simlink.frame_message(head, img.data)
    stream = fixed + bytes(pixels) + simlink.message(MsgType.HEARTBEAT, simlink.HEARTBEAT.pack(5))
    reader = simlink.MessageReader()
    got = []
    for i in range(0, len(stream), 7):  # arbitrary chunks
        reader.feed(stream[i : i + 7])
        while (m := reader.next()) is not None:
            got.append(m)
    assert [k for k, _ in got] == [MsgType.FRAME, MsgType.HEARTBEAT]
    parsed, px = simlink.parse_frame(got[0][1])
    assert parsed == head
    assert bytes(px) == img.tobytes()
    assert simlink.HEARTBEAT.unpack(got[1][1]) == (5,)
    assert simlink.HEADER.size == 12 and simlink.FRAME_HEADER.size == 80


def test_wire_format_rejects_bad_input() -> None:
    head = FrameHeader("cam0", 1, 0, 1000.0, 4, 4, PixelFormat.MONO8)
    with pytest.raises(LinkError, match="need 16"):
        simlink.frame_message(head, b"\0" * 15)
    reader = simlink.MessageReader()
    reader.feed(b"XXXX" + bytes(8))
    with pytest.raises(LinkError, match="magic"):
        reader.next()
    reader = simlink.MessageReader()
    reader.feed(simlink.HEADER.pack(simlink.MAGIC, 9, 0x20, 0, 0))
    with pytest.raises(LinkError, match="version 9"):
        reader.next()
    reader = simlink.MessageReader()
    reader.feed(simlink.HEADER.pack(simlink.MAGIC, 1, 0x20, 0, simlink.MAX_PAYLOAD + 1))
    with pytest.raises(LinkError, match="at most"):
        reader.next()
    fixed, px = simlink.frame_message(head, b"\0" * 16)
    bad = bytearray(fixed[simlink.HEADER.size :] + bytes(px))
    bad[64:68] = (0x12345678).to_bytes(4, "little")
    with pytest.raises(LinkError, match="unknown pixel format"):
        simlink.parse_frame(memoryview(bytes(bad)))
    assert simlink.format_of_code(simlink.PFNC[PixelFormat.BAYER_RG8]) is PixelFormat.BAYER_RG8


# -- a fake camera -------------------------------------------------------------------------


class FakeCamera:
    """One camera socket served by a thread; the test scripts what it sends."""

    def __init__(self, path: Path, heartbeat: bool = True) -> None:
        self.path = path
        self.heartbeat = heartbeat
        self.listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.listener.bind(str(path))
        self.listener.listen(2)
        self.listener.settimeout(TIMEOUT_S)
        self.conn: socket.socket | None = None
        self.requests: list[tuple[MsgType, dict[str, Any]]] = []
        self.on_request: Callable[[MsgType, dict[str, Any]], dict[str, Any]] = lambda kind, doc: (
            {"ok": True, "applied": doc} if doc else {"ok": True}
        )
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        try:
            conn, _ = self.listener.accept()
        except OSError:
            return
        self.conn = conn
        self.send(simlink.json_message(MsgType.HELLO, {"camera": "cam0", "width": 8, "height": 4}))
        reader = simlink.MessageReader()
        conn.settimeout(0.05)
        last_beat = 0.0
        while not self.stop.is_set():
            if self.heartbeat and time.monotonic() - last_beat > simlink.HEARTBEAT_S:
                last_beat = time.monotonic()
                self.send(simlink.message(MsgType.HEARTBEAT, simlink.HEARTBEAT.pack(0)))
            try:
                data = conn.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            reader.feed(data)
            while (m := reader.next()) is not None:
                kind, payload = m
                doc = simlink.parse_json(payload) if payload.nbytes else {}
                self.requests.append((kind, doc))
                self.send(simlink.json_message(MsgType.REPLY, self.on_request(kind, doc)))

    def send(self, data: bytes | memoryview) -> None:
        assert self.conn is not None
        with self.lock, contextlib.suppress(OSError):
            self.conn.sendall(data)

    def frame(self, counter: int, value: int = 0, fmt: PixelFormat = PixelFormat.MONO8) -> None:
        shape = (4, 8) if fmt is PixelFormat.MONO8 else (4, 8, 3)
        img = np.full(shape, value, np.uint8)
        fixed, px = simlink.frame_message(
            FrameHeader("cam0", counter, counter * 1000, 1000.0, 8, 4, fmt), img.data
        )
        self.send(fixed + bytes(px))

    def failed(self, counter: int, reason: str) -> None:
        self.send(simlink.failed_message("cam0", counter, 0, reason))

    def close(self) -> None:
        self.stop.set()
        for s in (self.conn, self.listener):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
                with contextlib.suppress(OSError):
                    s.close()
        self.thread.join(timeout=TIMEOUT_S)


@pytest.fixture
def fake(tmp_path: Path) -> Iterator[FakeCamera]:
    cam = FakeCamera(tmp_path / "cam0.sock")
    yield cam
    cam.close()


def rec(i: int) -> TriggerRecord:
    return TriggerRecord(object_id=i // 3, exposure_index=i % 3, encoder_count=1000 * i, t_ns=i)


def started(fake: FakeCamera, **kw: Any) -> Camera:
    cam = Camera(SimCameraSource(fake.path, liveness_s=0.6), max_latency_s=2.0)
    cam.configure(CameraSettings(exposure_us=1000.0, **kw))
    cam.start()
    return cam


def test_configure_start_and_frames_paired_with_triggers(fake: FakeCamera) -> None:
    cam = started(fake, pixel_format=PixelFormat.BGR8, trigger=TriggerMode.LINE)
    kinds = [k for k, _ in fake.requests]
    assert kinds == [MsgType.CONFIGURE, MsgType.START]
    assert fake.requests[0][1] == {
        "exposure_us": 1000.0,
        "gain_db": 0.0,
        "trigger": "line",
        "line": "Line0",
        "pixel_format": "BGR8",
    }
    for i in range(3):
        cam.expect(rec(i))
    fake.frame(1, 10, PixelFormat.BGR8)
    fake.frame(2, 20, PixelFormat.BGR8)
    fake.frame(3, 30, PixelFormat.BGR8)
    frames = [cam.wait_frame(TIMEOUT_S) for _ in range(3)]
    assert [f.exposure_index for f in frames] == [0, 1, 2]
    assert [f.encoder_count for f in frames] == [0, 1000, 2000]
    assert [int(f.image[0, 0, 0]) for f in frames] == [10, 20, 30]
    assert frames[0].image.shape == (4, 8, 3)
    assert [f.camera_timestamp_ns for f in frames] == [1000, 2000, 3000]
    stats = cam.statistics()
    assert stats.frames == 3 and stats.backend["frames"] == 3
    assert isinstance(cam.source, SimCameraSource) and cam.source.name == "cam0"
    cam.close()
    assert [k for k, _ in fake.requests][-1] is MsgType.STOP


def test_counter_gap_and_failed_frame_are_lost_frames(fake: FakeCamera) -> None:
    cam = started(fake)
    for i in range(4):
        cam.expect(rec(i))
    fake.frame(1)
    fake.frame(3)  # 2 never came (the camera dropped it)
    fake.failed(4, "render failed: boom")
    assert cam.wait_frame(TIMEOUT_S).exposure_index == 0
    with pytest.raises(FrameLostError, match="frame 2 never arrived") as lost:
        cam.wait_frame(TIMEOUT_S)
    assert lost.value.trigger == rec(1)
    assert cam.wait_frame(TIMEOUT_S).exposure_index == 2
    with pytest.raises(FrameLostError, match="boom"):
        cam.wait_frame(TIMEOUT_S)
    assert cam.source.statistics()["counter_gaps"] == 1
    cam.close()


def test_refused_setting_is_a_config_error(fake: FakeCamera) -> None:
    fake.on_request = lambda kind, doc: {"ok": False, "error": "free run not supported"}
    src = SimCameraSource(fake.path)
    with pytest.raises(CameraConfigError, match="free run not supported"):
        src.configure(CameraSettings(exposure_us=1000.0, trigger=TriggerMode.FREE_RUN))
    src.close()


def test_software_trigger_is_a_request(fake: FakeCamera) -> None:
    cam = started(fake, trigger=TriggerMode.SOFTWARE)
    cam.trigger_software(rec(0))
    fake.frame(1, 5)
    assert cam.wait_frame(TIMEOUT_S).trigger == rec(0)
    assert MsgType.TRIGGER in [k for k, _ in fake.requests]
    cam.close()


def test_camera_gone_is_disconnected_with_the_pending_records(fake: FakeCamera) -> None:
    cam = started(fake)
    cam.expect(rec(0))
    cam.expect(rec(1))
    fake.close()
    t0 = time.monotonic()
    with pytest.raises(CameraDisconnectedError, match="closed the connection") as gone:
        cam.wait_frame(TIMEOUT_S)
    assert time.monotonic() - t0 < 1.0
    assert gone.value.pending == (rec(0), rec(1))
    cam.close()


def test_silent_camera_is_disconnected_after_liveness(tmp_path: Path) -> None:
    fake = FakeCamera(tmp_path / "cam0.sock", heartbeat=False)
    try:
        cam = started(fake)
        cam.expect(rec(0))
        t0 = time.monotonic()
        with pytest.raises(CameraDisconnectedError, match="not even a heartbeat"):
            cam.wait_frame(TIMEOUT_S)
        assert 0.3 < time.monotonic() - t0 < 2.0
        cam.close()
    finally:
        fake.close()


def test_heartbeats_keep_an_idle_camera_alive(fake: FakeCamera) -> None:
    cam = started(fake)
    time.sleep(0.8)  # longer than liveness_s without reading: the heartbeats wait
    with pytest.raises(Exception, match="no frame within"):
        cam.wait_frame(0.9)
    assert cam.source.statistics()["heartbeats"] >= 3
    cam.close()


def test_missing_camera_names_the_endpoint(tmp_path: Path) -> None:
    other = FakeCamera(tmp_path / "cam1.sock")
    try:
        with pytest.raises(CameraNotFoundError) as nf:
            SimCameraSource(tmp_path / "cam0.sock")
        assert str(tmp_path / "cam0.sock") in str(nf.value)
        assert nf.value.found == (str(tmp_path / "cam1.sock"),)
        assert find_endpoints(tmp_path) == [str(tmp_path / "cam1.sock")]
    finally:
        other.close()


def test_camera_in_use_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "cam0.sock"
    lst = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    lst.bind(str(path))
    lst.listen(1)

    def refuse() -> None:
        conn, _ = lst.accept()
        conn.sendall(simlink.json_message(MsgType.ERROR, {"error": "cam0 is in use"}))
        conn.close()

    t = threading.Thread(target=refuse, daemon=True)
    t.start()
    try:
        with pytest.raises(CameraError, match="in use"):
            SimCameraSource(path)
    finally:
        t.join(timeout=TIMEOUT_S)
        lst.close()
