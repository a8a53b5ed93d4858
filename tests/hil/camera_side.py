"""Camera side of the camera HIL tests: the Aravis backend against a fake camera.

    python tests/hil/camera_side.py --camera 127.0.0.1 --scenario software --frames 10

Runs inside the test's private network namespace, next to ``arv-fake-gv-camera-0.8
-i 127.0.0.1`` (Aravis's simulated GigE Vision camera), so every GVCP/GVSP packet
stays on ``lo``. Prints one JSON object per line (``event`` names it) and ends with
``done``; every wait is bounded. Scenarios:

* ``discover``: the cameras found; opening by id and by address; a missing id and a
  missing address (``not_found``).
* ``configure``: exposure, gain, trigger source and pixel format set and read back;
  refused settings.
* ``software``: N software triggers with trigger records; each frame's record.
* ``line``: armed on Line0 (the fake camera has no input line: it never exposes).
* ``freerun``: free run for ``--seconds``: frames per second, timestamps.
* ``lossy``: software triggers against a camera that drops packets: frames and
  lost frames, Aravis's stream statistics.
* ``disconnect``: free run until the camera process is killed: the error and how
  long after the last frame it came.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


import numpy as np  # noqa: E402

from drivers.cameras import (  # noqa: E402
    Camera,
    CameraConfigError,
    CameraDisconnectedError,
    CameraError,
    CameraNotFoundError,
    CameraSettings,
    CameraTimeoutError,
    FrameLostError,
    PixelFormat,
    TriggerMode,
    TriggerRecord,
)
from drivers.cameras.aravis import AravisSource, discover  # noqa: E402

OPEN_TIMEOUT_S = 5.0


def emit(event: str, **fields: Any) -> None:
    print(json.dumps({"event": event, **fields}), flush=True)


def open_source(camera: str, **kw: Any) -> AravisSource:
    """The camera, once its process answers (it may still be starting)."""
    deadline = time.monotonic() + OPEN_TIMEOUT_S
    while True:
        try:
            return AravisSource(camera, **kw)
        except CameraNotFoundError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def record(i: int, t0: int) -> TriggerRecord:
    return TriggerRecord(
        object_id=100 + i // 3,
        exposure_index=i % 3,
        encoder_count=50_000 + 163 * i,
        t_ns=time.monotonic_ns() - t0,
    )


def frame_doc(frame: Any) -> dict[str, Any]:
    return {
        "object_id": frame.object_id,
        "exposure_index": frame.exposure_index,
        "encoder_count": frame.encoder_count,
        "sequence": frame.sequence,
        "camera_timestamp_ns": frame.camera_timestamp_ns,
        "received_ns": frame.received_ns,
        "shape": list(frame.image.shape),
        "dtype": str(frame.image.dtype),
        "mean": float(np.mean(frame.image)),
    }


def scenario_discover(camera: str) -> None:
    open_source(camera).close()
    found = discover()
    emit("found", cameras=[c.__dict__ for c in found])
    for cid in (found[0].device_id, found[0].address):
        src = AravisSource(cid)
        emit("opened", camera_id=cid, info=src.describe())
        src.close()
    for missing in ("Nobody-NOCAM1", "127.0.0.9"):
        t = time.monotonic()
        try:
            AravisSource(missing)
        except CameraNotFoundError as exc:
            emit("not_found", camera_id=missing, message=str(exc), s=time.monotonic() - t)


def scenario_configure(camera: str) -> None:
    with Camera(open_source(camera)) as cam:
        src = cam.source
        assert isinstance(src, AravisSource)
        applied = cam.configure(
            CameraSettings(exposure_us=2500.0, gain_db=3.5, trigger=TriggerMode.SOFTWARE)
        )
        raw = src._cam
        emit(
            "configured",
            exposure_us=applied.exposure_us,
            gain_db=applied.gain_db,
            camera_exposure_us=raw.get_exposure_time(),
            camera_gain_db=raw.get_gain(),
            trigger_mode=raw.get_device().get_string_feature_value("TriggerMode"),
            trigger_source=raw.get_device().get_string_feature_value("TriggerSource"),
        )
        cam.configure(CameraSettings(exposure_us=800.0, trigger=TriggerMode.LINE, line="Line0"))
        emit(
            "line_configured",
            trigger_mode=raw.get_device().get_string_feature_value("TriggerMode"),
            trigger_source=raw.get_device().get_string_feature_value("TriggerSource"),
        )
        for bad in (
            CameraSettings(exposure_us=1e9),
            CameraSettings(exposure_us=1000.0, gain_db=99.0),
            CameraSettings(exposure_us=1000.0, line="Line7"),
        ):
            try:
                cam.configure(bad)
            except CameraConfigError as exc:
                emit("refused", message=str(exc))
        t0 = time.monotonic_ns()
        for i, fmt in enumerate((PixelFormat.MONO8, PixelFormat.RGB8, PixelFormat.BAYER_RG8)):
            cam.configure(
                CameraSettings(exposure_us=1000.0, trigger=TriggerMode.SOFTWARE, pixel_format=fmt)
            )
            cam.start()
            cam.trigger_software(record(i, t0))
            frame = cam.wait_frame(2.0)
            emit("format", pixel_format=fmt.value, **frame_doc(frame))
            cam.stop()


def scenario_software(camera: str, frames: int) -> None:
    with Camera(open_source(camera), max_latency_s=0.5) as cam:
        cam.configure(CameraSettings(exposure_us=1000.0, trigger=TriggerMode.SOFTWARE))
        cam.start()
        t0 = time.monotonic_ns()
        start = time.monotonic()
        for i in range(frames):
            cam.trigger_software(record(i, t0))
            frame = cam.wait_frame(2.0)
            emit("frame", **frame_doc(frame), trigger_t_ns=frame.trigger.t_ns)
        emit("rate", frames=frames, s=time.monotonic() - start, stats=cam.statistics().backend)


def scenario_line(camera: str) -> None:
    with Camera(open_source(camera), max_latency_s=0.3) as cam:
        cam.configure(CameraSettings(exposure_us=1000.0))
        cam.arm("Line0")
        t = time.monotonic()
        try:
            cam.wait_frame(0.5)
        except CameraTimeoutError as exc:
            emit("timeout", message=str(exc), s=time.monotonic() - t)
        # A trigger the I/O module fired whose frame never comes: lost, then a timeout.
        cam.expect(record(0, time.monotonic_ns()))
        t = time.monotonic()
        try:
            cam.wait_frame(2.0)
        except FrameLostError as exc:
            emit("lost", message=str(exc), reason=exc.reason, s=time.monotonic() - t)
        try:
            cam.wait_frame(0.2)
        except CameraTimeoutError as exc:
            emit("timeout", message=str(exc), s=time.monotonic() - t)


def scenario_freerun(camera: str, seconds: float, rate: float) -> None:
    with Camera(open_source(camera)) as cam:
        applied = cam.configure(
            CameraSettings(exposure_us=500.0, trigger=TriggerMode.FREE_RUN, frame_rate_hz=rate)
        )
        cam.start()
        stamps: list[int] = []
        seqs: list[int] = []
        received: list[int] = []
        start = time.monotonic()
        while time.monotonic() - start < seconds:
            frame = cam.wait_frame(1.0)
            stamps.append(frame.camera_timestamp_ns)
            received.append(frame.received_ns)
            seqs.append(frame.sequence if frame.sequence is not None else -1)
        elapsed = time.monotonic() - start
        emit(
            "freerun",
            frame_rate_hz=applied.frame_rate_hz,
            frames=len(stamps),
            s=elapsed,
            fps=len(stamps) / elapsed,
            monotonic=all(b > a for a, b in itertools.pairwise(stamps)),
            consecutive=all(b == a + 1 for a, b in itertools.pairwise(seqs)),
            first_sequence=seqs[0],
            last_sequence=seqs[-1],
            mean_interval_ms=(stamps[-1] - stamps[0]) / max(1, len(stamps) - 1) / 1e6,
            stats=cam.statistics().backend,
        )


def scenario_lossy(camera: str, frames: int) -> None:
    src = open_source(camera, packet_timeout_ms=5, frame_retention_ms=60)
    with Camera(src, max_latency_s=0.4) as cam:
        cam.configure(CameraSettings(exposure_us=1000.0, trigger=TriggerMode.SOFTWARE))
        cam.start()
        t0 = time.monotonic_ns()
        got = lost = 0
        reasons: dict[str, int] = {}
        for i in range(frames):
            cam.trigger_software(record(i, t0))
            try:
                cam.wait_frame(2.0)
                got += 1
            except FrameLostError as exc:
                lost += 1
                key = exc.reason.split(": ", 1)[-1]
                reasons[key] = reasons.get(key, 0) + 1
        stats = cam.statistics()
        emit(
            "lossy",
            triggers=frames,
            frames=got,
            lost=lost,
            reasons=reasons,
            camera_lost=stats.lost_frames,
            late=stats.late_frames,
            stats=stats.backend,
        )


def scenario_disconnect(camera: str, seconds: float) -> None:
    with Camera(open_source(camera, liveness_s=0.3)) as cam:
        cam.configure(
            CameraSettings(exposure_us=500.0, trigger=TriggerMode.FREE_RUN, frame_rate_hz=50.0)
        )
        cam.start()
        n = 0
        last = time.monotonic()
        deadline = last + seconds
        while time.monotonic() < deadline:
            try:
                cam.wait_frame(0.5)
            except CameraTimeoutError:
                continue
            except CameraDisconnectedError as exc:
                emit("disconnected", message=str(exc), after_last_frame_s=time.monotonic() - last)
                return
            n += 1
            last = time.monotonic()
            if n == 10:
                emit("streaming", frames=n)
        emit("still_connected", frames=n)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--camera", default="127.0.0.1")
    ap.add_argument(
        "--scenario",
        required=True,
        choices=["discover", "configure", "software", "line", "freerun", "lossy", "disconnect"],
    )
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--rate", type=float, default=200.0)
    args = ap.parse_args()
    try:
        if args.scenario == "discover":
            scenario_discover(args.camera)
        elif args.scenario == "configure":
            scenario_configure(args.camera)
        elif args.scenario == "software":
            scenario_software(args.camera, args.frames)
        elif args.scenario == "line":
            scenario_line(args.camera)
        elif args.scenario == "freerun":
            scenario_freerun(args.camera, args.seconds, args.rate)
        elif args.scenario == "lossy":
            scenario_lossy(args.camera, args.frames)
        else:
            scenario_disconnect(args.camera, args.seconds)
    except CameraError as exc:
        emit("error", kind=type(exc).__name__, message=str(exc))
        return 1
    emit("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
