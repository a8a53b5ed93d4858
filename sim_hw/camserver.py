"""sim_hw's cameras on Unix sockets: the ``sim`` camera backend's far side.

``python -m sim_hw --cameras sim --camera-socket DIR`` serves the rig's four cameras
at ``DIR/cam0.sock`` ... ``DIR/cam3.sock`` (camera ``camN`` is camera N of the
calibration file) in the wire format of :mod:`drivers.cameras.simlink`. Every
camera's ``Line0`` is wired to the I/O module's camera trigger output: each rising
edge the plant records (an :class:`~sim_hw.plant.ExposureEvent`) is an exposure of
every camera that is started with trigger ``line``; ``software`` cameras expose on
their host's ``TRIGGER`` instead, with the lights and belt position of that instant.
The images come from :class:`sim_hw.camrender.ExposureRenderer` (rendered ahead,
corrected with the trigger's true position); frames go out in counter order, only
pixels and the camera's header, no ground truth.

Camera model: 752 x 582 (the calibration's size), ``Mono8`` / ``BGR8`` / ``RGB8``
(pattern images are grey, LED and relief images colour; each is converted to the
format set), exposure 10-100000 us, gain 0-24 dB. At the nominal exposure
(:data:`NOMINAL_EXPOSURE_US`) and 0 dB the pixels are the renderer's; otherwise they
are scaled by ``exposure / nominal x 10^(gain / 20)`` and saturate at 255.
``free_run`` is refused. A host that reads too slowly loses frames (at most
:data:`MAX_QUEUED_FRAMES` wait per camera), which the frame counter shows.

The server runs in its own thread; the plant's thread only queues its exposures.
"""

from __future__ import annotations

import contextlib
import os
import queue
import selectors
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.cameras import simlink
from drivers.cameras.interface import PixelFormat, TriggerMode
from drivers.cameras.simlink import FrameHeader, LinkError, MsgType
from sim_hw.camrender import ExposureJob, ExposureRenderer
from sim_hw.plant import ExposureEvent, SimPlant

NOMINAL_EXPOSURE_US: Final = 1000.0
EXPOSURE_RANGE_US: Final = (10.0, 100_000.0)
GAIN_RANGE_DB: Final = (0.0, 24.0)
LINES: Final = ("Line0",)
FORMATS: Final = (PixelFormat.MONO8, PixelFormat.BGR8, PixelFormat.RGB8)
MAX_QUEUED_FRAMES: Final = 32
POLL_S: Final = 0.005


@dataclass
class _Pending:
    counter: int
    job: ExposureJob
    exposed_ns: int
    """Wall clock (``time.monotonic_ns``) when the plant recorded the exposure."""


@dataclass
class _Cam:
    name: str
    index: int
    path: Path
    listener: socket.socket
    client: socket.socket | None = None
    reader: simlink.MessageReader = field(default_factory=simlink.MessageReader)
    outbox: deque[tuple[memoryview, bool]] = field(default_factory=deque)
    """Bytes to send; True marks the last piece of a frame."""
    queued_frames: int = 0
    exposure_us: float = NOMINAL_EXPOSURE_US
    gain_db: float = 0.0
    trigger: TriggerMode = TriggerMode.LINE
    pixel_format: PixelFormat = PixelFormat.MONO8
    configured: bool = False
    started: bool = False
    counter: int = 0
    pending: deque[_Pending] = field(default_factory=deque)
    last_heartbeat: float = 0.0
    muted: bool = False
    """Fault injection: the camera sends nothing (frames, replies, heartbeats)."""
    stats: dict[str, int] = field(
        default_factory=lambda: {
            "frames": 0,
            "failed": 0,
            "dropped": 0,
            "connections": 0,
            "render_late": 0,
        }
    )
    latency_ms: list[float] = field(default_factory=list)
    """Plant exposure to frame handed to the socket (wall clock), per frame."""


class SimCameraServer:
    """The rig's cameras on Unix sockets in ``socket_dir`` (see the module docstring).

    Raises:
        OSError: a socket cannot be created (e.g. the folder is not writable).
    """

    def __init__(
        self,
        plant: SimPlant,
        socket_dir: str | Path,
        renderer: ExposureRenderer,
        *,
        camera_count: int = 4,
        image_size: tuple[int, int] = (752, 582),
        max_delay_ms: float = 0.0,
    ) -> None:
        self.plant = plant
        self.max_delay_ns = int(max_delay_ms * 1e6)
        """An exposure whose images are not rendered this long after it is sent as a
        failed frame (``render late``) so that later frames are not held up (0: wait)."""
        self.dir = Path(socket_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.renderer = renderer
        self.image_size = image_size
        self._events: queue.SimpleQueue[tuple[ExposureEvent, int]] = queue.SimpleQueue()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        renderer.wake = self._wake
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.cams: list[_Cam] = []
        for i in range(camera_count):
            name = f"cam{i}"
            path = simlink.endpoint_path(self.dir, name)
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            lst = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            lst.bind(str(path))
            lst.listen(2)
            lst.setblocking(False)
            self.cams.append(_Cam(name, i, path, lst))
        plant.on_exposure.append(self._on_exposure)

    # -- the plant's thread -----------------------------------------------------------------

    def _on_exposure(self, ev: ExposureEvent) -> None:
        self._events.put((ev, time.monotonic_ns()))
        self._wake()

    def _wake(self) -> None:
        with contextlib.suppress(BlockingIOError, OSError):
            self._wake_w.send(b"\0")

    # -- life cycle -------------------------------------------------------------------------

    def start(self) -> None:
        self.renderer.start()
        self._thread = threading.Thread(target=self._run, name="sim-cameras", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for cam in self.cams:
            for s in (cam.client, cam.listener):
                if s is not None:
                    with contextlib.suppress(OSError):
                        s.close()
            with contextlib.suppress(OSError):
                cam.path.unlink()
        self.renderer.close()
        for s in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                s.close()

    def summary(self) -> dict[str, Any]:
        lat = sorted(x for c in self.cams for x in c.latency_ms)

        def pct(q: float) -> float | None:
            return round(lat[min(len(lat) - 1, int(q * len(lat)))], 1) if lat else None

        return {
            "cameras": {c.name: dict(c.stats) for c in self.cams},
            "render": self.renderer.stats.summary(),
            "queue_latency_ms": {"p50": pct(0.5), "p95": pct(0.95), "max": pct(1.0)},
        }

    # -- the server thread ------------------------------------------------------------------

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._wake_r, selectors.EVENT_READ, None)
        for cam in self.cams:
            sel.register(cam.listener, selectors.EVENT_READ, ("accept", cam))
        was_ready = False
        announced = False
        t_start = time.monotonic()
        try:
            while not self._stop.is_set():
                for key, mask in sel.select(POLL_S):
                    if key.data is None:
                        with contextlib.suppress(BlockingIOError, OSError):
                            self._wake_r.recv(4096)
                        continue
                    what, cam = key.data
                    if what == "accept":
                        self._accept(sel, cam)
                        continue
                    if mask & selectors.EVENT_READ:
                        self._receive(sel, cam)
                    if mask & selectors.EVENT_WRITE and cam.client is not None:
                        self._flush(sel, cam)
                while True:
                    try:
                        ev, wall_ns = self._events.get_nowait()
                    except queue.Empty:
                        break
                    line = [c for c in self.cams if c.trigger is TriggerMode.LINE]
                    self._expose(ev, line, wall_ns)
                self.renderer.poll()
                if not was_ready and self.renderer.ready:
                    was_ready = True
                    failure = self.renderer.failure
                    if failure is None:
                        print(f"sim_hw: cameras ready at {self.dir}", flush=True)
                    else:
                        print(f"sim_hw: camera renderer failed: {failure}", flush=True)
                if not announced and self.renderer.prerendered:
                    announced = True
                    print(
                        f"sim_hw: cameras prerendered {self.renderer.stats.speculated} objects"
                        f" in {time.monotonic() - t_start:.1f} s",
                        flush=True,
                    )
                now = time.monotonic()
                for cam in self.cams:
                    if cam.client is None:
                        continue
                    self._deliver(cam)
                    if now - cam.last_heartbeat >= simlink.HEARTBEAT_S:
                        cam.last_heartbeat = now
                        beat = simlink.HEARTBEAT.pack(time.monotonic_ns())
                        self._send(cam, simlink.message(MsgType.HEARTBEAT, beat))
                    self._watch_writable(sel, cam)
        finally:
            sel.close()

    def _accept(self, sel: selectors.BaseSelector, cam: _Cam) -> None:
        try:
            conn, _ = cam.listener.accept()
        except (BlockingIOError, OSError):
            return
        if cam.client is not None:
            with contextlib.suppress(OSError):
                conn.sendall(
                    simlink.json_message(MsgType.ERROR, {"error": f"{cam.name} is in use"})
                )
            conn.close()
            return
        conn.setblocking(False)
        cam.client = conn
        cam.reader = simlink.MessageReader()
        cam.outbox.clear()
        cam.queued_frames = 0
        cam.started = False
        cam.configured = False
        cam.pending.clear()
        cam.stats["connections"] += 1
        sel.register(conn, selectors.EVENT_READ, ("client", cam))
        w, h = self.image_size
        self._send(
            cam,
            simlink.json_message(
                MsgType.HELLO,
                {
                    "camera": cam.name,
                    "width": w,
                    "height": h,
                    "lines": list(LINES),
                    "pixel_formats": [f.value for f in FORMATS],
                    "exposure_us": list(EXPOSURE_RANGE_US),
                    "gain_db": list(GAIN_RANGE_DB),
                    "nominal_exposure_us": NOMINAL_EXPOSURE_US,
                },
            ),
        )
        cam.last_heartbeat = time.monotonic()

    def _drop_client(self, sel: selectors.BaseSelector, cam: _Cam) -> None:
        if cam.client is not None:
            with contextlib.suppress(KeyError, ValueError):
                sel.unregister(cam.client)
            with contextlib.suppress(OSError):
                cam.client.close()
        cam.client = None
        cam.started = False
        cam.pending.clear()
        cam.outbox.clear()
        cam.queued_frames = 0

    def _receive(self, sel: selectors.BaseSelector, cam: _Cam) -> None:
        assert cam.client is not None
        try:
            data = cam.client.recv(65536)
        except BlockingIOError:
            return
        except OSError:
            self._drop_client(sel, cam)
            return
        if not data:
            self._drop_client(sel, cam)
            return
        cam.reader.feed(data)
        try:
            while (got := cam.reader.next()) is not None:
                self._command(cam, got[0], got[1])
        except LinkError as exc:
            with contextlib.suppress(OSError):
                cam.client.sendall(simlink.json_message(MsgType.ERROR, {"error": str(exc)}))
            self._drop_client(sel, cam)

    def _reply(self, cam: _Cam, doc: dict[str, Any]) -> None:
        self._send(cam, simlink.json_message(MsgType.REPLY, doc))

    def _command(self, cam: _Cam, kind: MsgType, payload: memoryview) -> None:
        if kind is MsgType.CONFIGURE:
            self._reply(cam, self._configure(cam, simlink.parse_json(payload)))
        elif kind is MsgType.START:
            if not cam.configured:
                self._reply(cam, {"ok": False, "error": "configure before start"})
                return
            cam.started = True
            cam.counter = 0
            cam.pending.clear()
            self._reply(cam, {"ok": True})
        elif kind is MsgType.STOP:
            cam.started = False
            cam.pending.clear()
            self._reply(cam, {"ok": True})
        elif kind is MsgType.TRIGGER:
            if not cam.started or cam.trigger is not TriggerMode.SOFTWARE:
                self._reply(
                    cam,
                    {"ok": False, "error": "software trigger needs trigger software, started"},
                )
                return
            self._reply(cam, {"ok": True})
            self._expose(self._now_event(), [cam], time.monotonic_ns())
        else:
            raise LinkError(f"{kind.name} is not a request")

    def _configure(self, cam: _Cam, doc: dict[str, Any]) -> dict[str, Any]:
        if cam.started:
            return {"ok": False, "error": "stop acquisition before configuring"}
        try:
            exposure = float(doc["exposure_us"])
            gain = float(doc.get("gain_db", 0.0))
            trigger = TriggerMode(doc.get("trigger", "line"))
            line = str(doc.get("line", "Line0"))
            fmt = PixelFormat(doc.get("pixel_format", "Mono8"))
        except (KeyError, TypeError, ValueError) as exc:
            return {"ok": False, "error": f"bad settings: {exc}"}
        lo, hi = EXPOSURE_RANGE_US
        if not lo <= exposure <= hi:
            return {"ok": False, "error": f"exposure {exposure} us outside [{lo}, {hi}] us"}
        lo, hi = GAIN_RANGE_DB
        if not lo <= gain <= hi:
            return {"ok": False, "error": f"gain {gain} dB outside [{lo}, {hi}] dB"}
        if trigger is TriggerMode.FREE_RUN:
            return {"ok": False, "error": "free run not supported (trigger line or software)"}
        if trigger is TriggerMode.LINE and line not in LINES:
            return {"ok": False, "error": f"trigger source {line!r} not among {list(LINES)}"}
        if fmt not in FORMATS:
            return {
                "ok": False,
                "error": f"pixel format {fmt.value} not among {[f.value for f in FORMATS]}",
            }
        cam.exposure_us, cam.gain_db, cam.trigger, cam.pixel_format = exposure, gain, trigger, fmt
        cam.configured = True
        return {
            "ok": True,
            "applied": {
                "exposure_us": exposure,
                "gain_db": gain,
                "trigger": trigger.value,
                "line": line,
                "pixel_format": fmt.value,
            },
        }

    def _now_event(self) -> ExposureEvent:
        p = self.plant
        return ExposureEvent(-1, p.t_ns, p.laser, p.led, p.raking_led, p.travel_mm, p.encoder_count)

    def _expose(self, ev: ExposureEvent, cams: list[_Cam], wall_ns: int) -> None:
        takers = [c for c in cams if c.client is not None and c.started]
        if not takers:
            return
        job = self.renderer.exposure(ev)
        for cam in takers:
            cam.counter += 1
            cam.pending.append(_Pending(cam.counter, job, wall_ns))

    def _deliver(self, cam: _Cam) -> None:
        now = time.monotonic_ns()
        while cam.pending:
            item = cam.pending[0]
            job = item.job
            if not job.done:
                if not self.max_delay_ns or now - item.exposed_ns < self.max_delay_ns:
                    return
                cam.pending.popleft()
                cam.stats["failed"] += 1
                cam.stats["render_late"] += 1
                self._send(
                    cam,
                    simlink.failed_message(
                        cam.name,
                        item.counter,
                        job.event.t_ns,
                        f"render late (not rendered {self.max_delay_ns / 1e6:.0f} ms after"
                        " the exposure)",
                    ),
                )
                continue
            cam.pending.popleft()
            if cam.queued_frames >= MAX_QUEUED_FRAMES:
                cam.stats["dropped"] += 1
                continue
            if job.images is None:
                cam.stats["failed"] += 1
                self._send(
                    cam,
                    simlink.failed_message(
                        cam.name, item.counter, job.event.t_ns, job.error or "render failed"
                    ),
                )
                continue
            img = self._convert(cam, job.images[cam.index])
            h, w = img.shape[:2]
            head = FrameHeader(
                cam.name, item.counter, job.event.t_ns, cam.exposure_us, w, h, cam.pixel_format
            )
            fixed, pixels = simlink.frame_message(head, np.ascontiguousarray(img).data)
            self._send(cam, fixed)
            self._send(cam, pixels, frame=True)
            cam.stats["frames"] += 1
            cam.latency_ms.append((time.monotonic_ns() - item.exposed_ns) / 1e6)

    def _convert(self, cam: _Cam, img: NDArray[np.uint8]) -> NDArray[np.uint8]:
        fmt = cam.pixel_format
        out: Any = img
        if fmt is PixelFormat.MONO8 and img.ndim == 3:
            out = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif fmt is not PixelFormat.MONO8 and img.ndim == 2:
            out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if fmt is PixelFormat.RGB8:
            out = np.ascontiguousarray(out[:, :, ::-1])
        scale = cam.exposure_us / NOMINAL_EXPOSURE_US * 10.0 ** (cam.gain_db / 20.0)
        if scale != 1.0:
            out = cv2.convertScaleAbs(out, alpha=scale)
        return np.ascontiguousarray(out, dtype=np.uint8)

    def command(self, args: list[str]) -> dict[str, Any]:
        """``CAM mute|unmute`` (sim_hw's control socket, command ``camera``).

        Raises:
            ValueError: an unknown camera or word.
        """
        if len(args) != 2 or args[1] not in ("mute", "unmute"):
            raise ValueError("usage: camera CAM mute|unmute")
        cam = next((c for c in self.cams if c.name == args[0]), None)
        if cam is None:
            raise ValueError(f"CAM {args[0]!r}: not among {[c.name for c in self.cams]}")
        cam.muted = args[1] == "mute"
        return {"ok": True, "camera": cam.name, "muted": cam.muted}

    def _send(self, cam: _Cam, data: bytes | memoryview, frame: bool = False) -> None:
        if cam.client is None:
            return
        if cam.muted:
            if frame:
                cam.stats["dropped"] += 1
            return
        cam.outbox.append((memoryview(data).cast("B"), frame))
        if frame:
            cam.queued_frames += 1
        self._try_send(cam)

    def _try_send(self, cam: _Cam) -> None:
        sock = cam.client
        while sock is not None and cam.outbox:
            head, frame_end = cam.outbox[0]
            try:
                n = sock.send(head)
            except BlockingIOError:
                return
            except OSError:
                cam.outbox.clear()
                cam.queued_frames = 0
                return
            if n < head.nbytes:
                cam.outbox[0] = (head[n:], frame_end)
                return
            cam.outbox.popleft()
            if frame_end:
                cam.queued_frames -= 1

    def _flush(self, sel: selectors.BaseSelector, cam: _Cam) -> None:
        self._try_send(cam)
        self._watch_writable(sel, cam)

    def _watch_writable(self, sel: selectors.BaseSelector, cam: _Cam) -> None:
        if cam.client is None:
            return
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if cam.outbox else 0)
        with contextlib.suppress(KeyError, ValueError):
            if sel.get_key(cam.client).events != events:
                sel.modify(cam.client, events, ("client", cam))


def serve_cameras(
    plant: SimPlant,
    socket_dir: str | Path,
    *,
    calibration: str,
    workers: int,
    seed: int,
    recipe: str = "potato",
    trigger_offset_mm: float = 0.0,
    tolerance_counts: int = 50,
    lookahead_s: float = 3.0,
    prerender_mm_s: float | None = None,
    max_delay_ms: float = 0.0,
) -> SimCameraServer:
    """Start the rig's cameras on ``socket_dir`` with a pool of ``workers`` renderers."""
    from sim_hw.scene.rig import CameraRig

    rig = CameraRig.from_calibration(calibration)
    w, h = rig.cameras[0].size
    renderer = ExposureRenderer(
        plant,
        calibration,
        workers=workers,
        seed=seed,
        recipe=recipe,
        trigger_offset_mm=trigger_offset_mm,
        tolerance_counts=tolerance_counts,
        lookahead_s=lookahead_s,
        prerender_mm_s=prerender_mm_s,
        image_size=(w, h),
        camera_count=len(rig.cameras),
    )
    server = SimCameraServer(
        plant,
        socket_dir,
        renderer,
        camera_count=len(rig.cameras),
        image_size=(w, h),
        max_delay_ms=max_delay_ms,
    )
    os.chmod(server.dir, 0o755)
    server.start()
    return server
