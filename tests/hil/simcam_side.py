"""Controller side of the sim camera HIL test: the master fires the I/O module's camera
trigger as the cell does, four ``Camera`` + ``SimCameraSource`` receive the frames.

    python tests/hil/simcam_side.py --bus-interface udp_multicast --bus-channel 239.74.163.2 \\
        --camera-socket DIR --seconds 10 --images DIR

The belt runs at ``--belt-mm-s``; each light-barrier edge becomes an object for the
cell's own :class:`~controller.cell.sequencer.CameraSequencer` (pattern, LED, relief
exposures), whose trigger and lights go out through the I/O module. Each trigger's
record (object, exposure index, encoder count at the trigger scan, the scan's time) is
handed to every camera; a receiver thread owns the cameras. Prints one JSON object per
line: ``startup``, ``frame`` (camera, record, image shape and mean, latency from the
trigger scan to the frame received), ``lost``, ``summary``. With ``--images DIR`` the
frames of the first ``--save-objects`` objects are saved as ``.npy``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import queue
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from controller.cell.sequencer import (  # noqa: E402
    CameraSequencer,
    CaptureRecord,
    SequencerSettings,
)
from controller.configuration.cell import BusConfig, BusInterface, load_cell  # noqa: E402
from drivers.bus import open_bus  # noqa: E402
from drivers.cameras import (  # noqa: E402
    Camera,
    CameraError,
    CameraSettings,
    CameraTimeoutError,
    FrameLostError,
    PixelFormat,
    TriggerRecord,
)
from drivers.cameras.simcam import SimCameraSource  # noqa: E402
from drivers.canopen.image import AxisCommand, BeltCommand, FieldCommand, Outputs  # noqa: E402
from drivers.canopen.master import CellMaster, StartupError  # noqa: E402

FRAME_INTERVAL_S = 0.020408163


def emit(event: str, **fields: object) -> None:
    print(json.dumps({"event": event, **fields}), flush=True)


def receive(
    cams: list[Camera],
    records: queue.SimpleQueue[TriggerRecord | None],
    stop: threading.Event,
    images: Path | None,
    save_objects: int,
    stats: dict[str, int],
) -> None:
    """Hand each record to every camera and report every frame (this thread owns them)."""
    done = False
    while not (done and all(c.pending == 0 for c in cams)):
        while True:
            try:
                rec = records.get_nowait()
            except queue.Empty:
                break
            if rec is None:
                done = True
                continue
            for cam in cams:
                cam.expect(rec)
        for ci, cam in enumerate(cams):
            if cam.pending == 0:
                continue
            try:
                frame = cam.wait_frame(0.002)
            except CameraTimeoutError:
                continue
            except FrameLostError as exc:
                stats["lost"] += 1
                emit("lost", camera=ci, object_id=exc.trigger.object_id, reason=exc.reason)
                continue
            except CameraError as exc:
                emit("camera_error", camera=ci, error=str(exc))
                return
            assert frame.trigger is not None
            stats["frames"] += 1
            latency_ms = (frame.received_ns - frame.trigger.t_ns) / 1e6
            emit(
                "frame",
                camera=ci,
                object_id=frame.trigger.object_id,
                exposure_index=frame.trigger.exposure_index,
                encoder_count=frame.trigger.encoder_count,
                sequence=frame.sequence,
                camera_timestamp_ns=frame.camera_timestamp_ns,
                shape=list(frame.image.shape),
                mean=float(frame.image.mean()),
                latency_ms=round(latency_ms, 2),
                received_ns=frame.received_ns,
            )
            if images is not None and frame.trigger.object_id < save_objects:
                name = f"o{frame.trigger.object_id}_e{frame.trigger.exposure_index}_c{ci}.npy"
                np.save(images / name, frame.image)
        if not any(c.pending for c in cams):
            time.sleep(0.001)


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--cell", default=str(ROOT / "config/cell-one-gantry.yaml"))
    p.add_argument("--bus-interface", required=True)
    p.add_argument("--bus-channel", required=True)
    p.add_argument("--camera-socket", required=True)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--belt-mm-s", type=float, default=500.0)
    p.add_argument("--images")
    p.add_argument("--save-objects", type=int, default=2)
    p.add_argument("--max-latency-s", type=float, default=1.0, help="Camera(max_latency_s=...)")
    args = p.parse_args()
    cell = load_cell(args.cell)
    cell = dataclasses.replace(
        cell, bus=BusConfig(BusInterface(args.bus_interface), args.bus_channel, cell.bus.bitrate)
    )
    sock_dir = Path(args.camera_socket)
    cams = [
        Camera(SimCameraSource(sock_dir / f"cam{i}.sock"), max_latency_s=args.max_latency_s)
        for i in range(4)
    ]
    for cam in cams:
        cam.configure(CameraSettings(exposure_us=1000.0, pixel_format=PixelFormat.BGR8))
        cam.start()
    bus = open_bus(cell.bus)
    master = CellMaster(cell, bus)
    try:
        master.start_up(time.monotonic_ns, time.sleep)
    except StartupError as exc:
        emit("startup_failed", error=str(exc))
        bus.shutdown()
        return 3
    emit("startup")
    period_ns = cell.cycle.period_us * 1000
    captures: list[CaptureRecord] = []
    skipped: list[int] = []
    seq = CameraSequencer(
        SequencerSettings(
            camera_x_mm=cell.layout.camera_x_mm,
            trigger_offset_mm=0.0,
            frame_interval_s=FRAME_INTERVAL_S,
            pulse_cycles=1,
            idle_laser=False,
            idle_led=False,
            dead_time_s=2.0 * period_ns / 1e9,
            trigger_delay_s=cell.cameras.trigger_delay_us / 1e6,
            counts_per_mm=cell.belt.encoder_counts_per_mm,
        ),
        period_ns / 1e9,
        captures.append,
        lambda oid, why: skipped.append(oid),
    )
    records: queue.SimpleQueue[TriggerRecord | None] = queue.SimpleQueue()
    stop = threading.Event()
    stats = {"frames": 0, "lost": 0}
    images = Path(args.images) if args.images else None
    if images is not None:
        images.mkdir(parents=True, exist_ok=True)
    rx = threading.Thread(
        target=receive, args=(cams, records, stop, images, args.save_objects, stats), daemon=True
    )
    rx.start()
    t0 = time.monotonic_ns()
    end = t0 + int(args.seconds * 1e9)
    deadline = t0
    was_blocked = was_trigger = False
    objects = triggers = late = 0
    exposure = 0
    first_trigger_ns = last_trigger_ns = 0
    while True:
        now = time.monotonic_ns()
        if now >= end:
            break
        img = master.read(now)
        blocked = img.io.light_barrier
        if blocked and not was_blocked and img.belt.velocity_mm_s > 10.0:
            seq.add(objects, img.belt.position_mm, img.belt.encoder_counts, "potato")
            objects += 1
        was_blocked = blocked
        lights = seq.scan(
            (now - t0) / 1e9,
            img.belt.position_mm,
            img.belt.encoder_counts,
            img.belt.velocity_mm_s,
        )
        out = Outputs(
            camera_trigger=lights.trigger,
            laser=lights.laser,
            led=lights.led,
            raking_led=lights.raking,
        )
        axes = {n: AxisCommand(a.position_mm) for n, a in img.axes.items()}
        master.write(FieldCommand(axes, BeltCommand(args.belt_mm_s), out), now)
        if lights.trigger and not was_trigger:
            # The object whose sequence is running: the pattern exposure starts it.
            exposure = 0 if lights.laser else exposure + 1
            oid = len(captures) if exposure < 2 else len(captures) - 1
            records.put(TriggerRecord(oid, exposure, img.belt.encoder_counts, now))
            triggers += 1
            first_trigger_ns = first_trigger_ns or now
            last_trigger_ns = now
        was_trigger = lights.trigger
        deadline += period_ns
        now = time.monotonic_ns()
        if now > deadline + period_ns:
            late += 1
            deadline = now
        else:
            time.sleep(max(0.0, (deadline - now) / 1e9))
    master.write(FieldCommand({}, BeltCommand(0.0), Outputs()), time.monotonic_ns())
    records.put(None)
    rx.join(timeout=args.max_latency_s + 5.0)
    stop.set()
    span_s = (last_trigger_ns - first_trigger_ns) / 1e9
    emit(
        "summary",
        objects=objects,
        captures=len(captures),
        skipped=len(skipped),
        triggers=triggers,
        frames=stats["frames"],
        lost=stats["lost"],
        late_cycles=late,
        trigger_span_s=round(span_s, 3),
        camera_stats=[dataclasses.asdict(c.statistics()) for c in cams],
    )
    for cam in cams:
        cam.close()
    bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
