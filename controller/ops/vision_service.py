"""The vision service of the daemon: frames -> capture bundles -> worker pool -> goals.

It runs in the operations process (``controller run --vision pipeline``), never in
the scan process. The scan sends a capture request for every object it imaged (its
three exposures: pattern, LED, relief, with their encoder counts and scan times) on
the capture ring; the operations loop hands each to :meth:`VisionService.on_capture`
with the object's **deadline**, and puts what :meth:`VisionService.poll` returns on
the inspection ring.

One thread (``cell-vision``) owns the cameras (:class:`~drivers.cameras.interface.
FrameSource`: the ``sim`` or ``aravis`` backend) and the pool:

* **Pairing.** Every camera's frames come in trigger order, numbered by the camera's
  frame counter; the captures come in the same order, three exposures each. The next
  capture takes the next three frames of every camera. A frame received before the
  capture's first trigger (less :data:`STALE_SLACK_NS`) belongs to a sequence whose
  request never came (a ring drop, a sequence cut short by a stop) and is discarded;
  a gap in the counter is a lost frame.
* **Bundles.** The three frames of the four cameras and the capture's record become a
  :class:`~drivers.cameras.bundle.CaptureBundle` (pattern images grey, LED and relief
  BGR), checked against the calibration's size.
* **Pool.** ``workers`` :class:`~controller.vision.worker.VisionWorker` processes
  (SCHED_OTHER, off the scan's CPU since the operations process is). A bundle goes to
  the ready worker holding the fewest objects; a crashed worker (its object comes back
  uninspected, "vision worker crashed") or one busy on one object for longer than
  ``hang_s`` ("vision worker hung") is killed and started again.
* **Deadlines.** An object's goals must reach the cell before the object reaches the
  working window, less the planning time (:func:`deadline_s`). An object without a
  result by then is reported uninspected with the stage it was in (waiting for frames,
  queued for a worker, inside a worker); a result after it is dropped. The cell
  diverts uninspected objects where the recipe says (``sorting.divert``).
* **Cameras that fail.** A camera that stops sending (the backend's
  :class:`~drivers.cameras.interface.CameraDisconnectedError`) is reported as a fault
  (:meth:`take_faults`: the operations process records it and stops the cell), its
  pending objects become uninspected naming the camera, and it is reopened every
  :data:`REOPEN_S` until it answers again.
* **The last object.** :attr:`VisionService.last` keeps the LED images and the
  inspection of the last object inspected in time (for the web HMI, which asks for
  them drawn: :mod:`controller.ops.inspection_images`).
* **Bundles on disk.** With :meth:`set_bundles` on, every bundle is written to
  ``bundle_dir`` (one folder per object) by a saver thread, while the folder holds
  less than ``quota_bytes``; beyond it bundles are skipped and counted.

Nothing of the plant's truth passes here: only pixels, frame counters and the scan's
own capture records.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import queue
import shutil
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import cv2
import numpy as np

from controller.cell.sequencer import CaptureRecord
from controller.configuration.cell import CellConfig
from controller.configuration.recipe import Recipe
from controller.goals import InspectionStatus, ObjectInspection
from controller.ops.inspection_images import LastInspection
from controller.ops.logs import log_event
from controller.vision.pipeline import VisionSettings
from controller.vision.worker import WORKER_NICE, VisionWorker
from drivers.cameras.bundle import (
    CAMERA_COUNT,
    BundleError,
    BundleMeta,
    CaptureBundle,
    save_bundle,
)
from drivers.cameras.interface import (
    CameraDisconnectedError,
    CameraError,
    CameraSettings,
    FailedFrame,
    FrameSource,
    PixelFormat,
    RawFrame,
    TriggerMode,
)
from drivers.units import NS_PER_S

log = logging.getLogger("controller.vision")

EXPOSURES: Final = ("pattern", "led", "relief")
STALE_SLACK_NS: Final = 15_000_000
"""A frame received this much before its capture's first trigger is not its frame
(the clocks of scan and operations process agree to a few ms)."""
REOPEN_S: Final = 2.0
LOOP_IDLE_S: Final = 0.002
MAX_FRAMES_KEPT: Final = 64
"""Frames kept per camera while no capture claims them."""
MAX_BELT_WAIT_S: Final = 10.0
"""Deadline of an object captured while the belt barely moves."""
MIN_BELT_MM_S: Final = 1.0
SAVE_QUEUE: Final = 8
GIVE_UP_FRAMES_NS: Final = 5_000_000_000
"""A capture reported late stops waiting for its frames this long after its deadline."""
MAX_PER_WORKER: Final = 2
"""Objects given to one worker at a time (more wait here, where their stage shows)."""
LATENCY_KEPT: Final = 4096
EXPOSURE_US: Final = 1000.0


def deadline_s(cap: CaptureRecord, cell: CellConfig, recipe: Recipe) -> float:
    """Scan time (s) by which ``cap``'s goals must be in the cell: when the object's
    leading edge reaches the working window at the captured belt speed, less the
    recipe's planning time."""
    v = cap.belt_velocity_mm_s
    if v < MIN_BELT_MM_S:
        return cap.relief.t_s + MAX_BELT_WAIT_S
    to_window_mm = cap.s0_mm + cell.layout.window_start_x_mm - cap.pattern.s_mm
    return cap.pattern.t_s + to_window_mm / v - recipe.planning.timeout_s


def bundle_meta(cap: CaptureRecord, counts_per_mm: float, cameras: int) -> BundleMeta:
    """The bundle's meta.json from the scan's capture record."""
    return BundleMeta(
        object_id=cap.object_id,
        recipe=cap.recipe,
        counts_per_mm=counts_per_mm,
        s0_counts=cap.s0_counts,
        pattern_counts=cap.pattern.counts,
        led_counts=cap.led.counts,
        pattern_t_s=cap.pattern.t_s,
        led_t_s=cap.led.t_s,
        velocity_mm_s=cap.belt_velocity_mm_s,
        camera_count=cameras,
        relief_counts=cap.relief.counts,
        relief_t_s=cap.relief.t_s,
    )


def _ordinary_thread(nice: int = 0) -> None:
    """Run the calling thread under SCHED_OTHER (Linux sets it per thread), whatever
    the process's policy: camera, bundle and disk work never preempts real-time work;
    at ``nice`` where allowed (CAP_SYS_NICE)."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    if nice:
        with contextlib.suppress(OSError, AttributeError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)


def folder_bytes(folder: Path) -> int:
    """Bytes of the regular files under ``folder`` (0 if it does not exist)."""
    total = 0
    for root, _dirs, files in os.walk(folder):
        for name in files:
            with contextlib.suppress(OSError):
                total += os.lstat(os.path.join(root, name)).st_size
    return total


BUNDLE_NAMES = 1024
"""How many objects' bundle names the service remembers (for the records)."""


class BundleSaver:
    """Writes bundles to ``folder`` in a thread, within ``quota_bytes`` (non-blocking
    :meth:`offer`; a full queue or a full quota skips the bundle and counts it)."""

    def __init__(self, folder: str | Path, quota_bytes: int) -> None:
        self.folder = Path(folder)
        self.quota_bytes = quota_bytes
        self.used_bytes = -1
        self.saved = 0
        self.skipped_quota = 0
        self.skipped_busy = 0
        self.failed = 0
        self.last_error = ""
        self._q: queue.Queue[tuple[CaptureBundle, str] | None] = queue.Queue(maxsize=SAVE_QUEUE)
        self._thread: threading.Thread | None = None

    @staticmethod
    def name_of(bundle: CaptureBundle) -> str:
        """The folder name a bundle is saved as: ``UTCSTAMP-oOBJECT-RECIPE``."""
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        return f"{stamp}-o{bundle.meta.object_id:06d}-{bundle.meta.recipe}"

    def offer(self, bundle: CaptureBundle, name: str = "") -> bool:
        """Queue ``bundle`` to be saved as ``name`` (default :meth:`name_of`)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="bundle-saver", daemon=True)
            self._thread.start()
        try:
            self._q.put_nowait((bundle, name or self.name_of(bundle)))
        except queue.Full:
            self.skipped_busy += 1
            return False
        return True

    def _run(self) -> None:
        _ordinary_thread()
        while True:
            item = self._q.get()
            if item is None:
                return
            self._save(*item)

    def _save(self, bundle: CaptureBundle, name: str = "") -> None:
        if self.used_bytes < 0:
            self.used_bytes = folder_bytes(self.folder)
        # A bundle's PNGs are about the size of its raw pixels at compression 1.
        estimate = sum(a.nbytes for a in (*bundle.pattern, *bundle.led, *bundle.relief))
        if self.used_bytes + estimate > self.quota_bytes:
            self.skipped_quota += 1
            return
        path = self.folder / (name or self.name_of(bundle))
        try:
            save_bundle(bundle, path)
        except (BundleError, OSError) as exc:
            self.failed += 1
            self.last_error = str(exc)
            shutil.rmtree(path, ignore_errors=True)
            return
        self.used_bytes += folder_bytes(path)
        self.saved += 1

    def close(self, timeout_s: float = 2.0) -> None:
        if self._thread is None:
            return
        with contextlib.suppress(queue.Full):
            self._q.put(None, timeout=timeout_s)
        self._thread.join(timeout_s)

    def stats(self) -> dict[str, Any]:
        return {
            "saved": self.saved,
            "skipped_quota": self.skipped_quota,
            "skipped_busy": self.skipped_busy,
            "failed": self.failed,
            "used_bytes": max(self.used_bytes, 0),
            "quota_bytes": self.quota_bytes,
            "last_error": self.last_error,
        }


@dataclass
class _Frame:
    sequence: int | None
    image: Any
    """The image, or a :class:`FailedFrame`'s reason (str)."""
    received_ns: int


@dataclass
class _CameraLink:
    name: str
    opener: Callable[[], FrameSource]
    source: FrameSource | None = None
    frames: deque[_Frame] = field(default_factory=deque)
    next_sequence: int | None = None
    down: str = ""
    """Why the camera is down ("": it delivers)."""
    next_open: float = 0.0
    stale: int = 0
    lost: int = 0
    received: int = 0


@dataclass
class _Job:
    cap: CaptureRecord
    deadline_ns: int
    """``time.monotonic_ns`` of the deadline."""
    trigger_ns: tuple[int, int, int]
    captured_ns: int
    """``time.monotonic_ns`` of the relief trigger (the end of the capture)."""
    frames: list[list[Any]] = field(default_factory=list)
    """Per camera, the images taken so far."""
    stage: str = "waiting for frames"
    bundle: CaptureBundle | None = None
    kept: tuple[BundleMeta, tuple[Any, ...]] | None = None
    """The bundle's meta and LED images, kept for :attr:`VisionService.last`."""
    worker: int = -1
    bundled_ns: int = 0
    submitted_ns: int = 0
    given_up: bool = False
    """Reported already (late, or a camera down): it still takes its frames, so that
    the next capture gets its own."""


CAMERA_SETTINGS: Final = CameraSettings(
    exposure_us=EXPOSURE_US, trigger=TriggerMode.LINE, line="Line0", pixel_format=PixelFormat.BGR8
)


def camera_kinds(cell: CellConfig) -> tuple[str, ...]:
    """Per camera of the cell's calibration, ``colour`` or ``mono``: its module's
    ``cameras.module_kinds`` entry (colour where none is given); empty when every
    module is colour."""
    from drivers.cameras.model import Calibration

    if all(str(k) == "colour" for k in cell.cameras.module_kinds):
        return ()
    calib = Calibration.load(cell.resolve(cell.cameras.calibration_file))
    kinds = ["colour"] * len(calib.cameras)
    for m, mod in enumerate(calib.modules):
        for cam in (mod.left, mod.right):
            kinds[cam] = str(cell.cameras.kind_of_module(m))
    return tuple(kinds)


def parse_cameras(
    spec: str, settings: CameraSettings = CAMERA_SETTINGS, kinds: Sequence[str] = ()
) -> list[Opener]:
    """``sim:DIR`` (sim_hw's ``DIR/cam0.sock`` ... one per camera of the calibration)
    or ``aravis:ID,ID,...`` (camera 0 first) as one opener per camera; each opener
    opens and configures its camera (a :class:`CameraError` names it): BGR8, or Mono8
    for a camera whose entry in ``kinds`` (per camera, :func:`camera_kinds`) is
    ``mono``.

    Raises:
        ValueError: the spec is malformed.
    """
    kind, _, rest = spec.partition(":")
    if not rest:
        raise ValueError("expected sim:DIR or aravis:ID,ID,...")
    if kind == "sim":
        from drivers.cameras.simcam import SimCameraSource

        folder = Path(rest)
        names = sorted(p.stem for p in folder.glob("cam*.sock")) if folder.is_dir() else []
        count = max(len(names), CAMERA_COUNT)

        def sim(i: int) -> FrameSource:
            src = SimCameraSource(folder / f"cam{i}.sock")
            return _configured(src, _settings_of(settings, kinds, i))

        return [_bind(sim, i) for i in range(count)]
    if kind == "aravis":
        ids = [x for x in rest.split(",") if x]
        if not ids:
            raise ValueError("aravis: no camera ids")

        def aravis(i: int) -> FrameSource:
            from drivers.cameras.aravis import AravisSource

            return _configured(AravisSource(ids[i]), _settings_of(settings, kinds, i))

        return [_bind(aravis, i) for i in range(len(ids))]
    raise ValueError(f"unknown camera backend {kind!r} (sim or aravis)")


Opener = Callable[[], FrameSource]


def _settings_of(settings: CameraSettings, kinds: Sequence[str], i: int) -> CameraSettings:
    mono = i < len(kinds) and kinds[i] == "mono"
    return dataclasses.replace(settings, pixel_format=PixelFormat.MONO8) if mono else settings


def _bind(fn: Callable[[int], FrameSource], i: int) -> Opener:
    return lambda: fn(i)


def _configured(src: FrameSource, settings: CameraSettings) -> FrameSource:
    try:
        src.configure(settings)
    except CameraError:
        with contextlib.suppress(Exception):
            src.close()
        raise
    return src


class VisionService:
    """See the module docstring. ``openers[i]()`` opens camera ``i`` (a configured,
    not started :class:`FrameSource`); ``recipes(name)`` gives a recipe by name."""

    def __init__(
        self,
        cell: CellConfig,
        recipe: Recipe,
        recipes: Callable[[str], Recipe],
        openers: Sequence[Opener],
        *,
        workers: int = 1,
        hang_s: float = 2.0,
        bundle_dir: str | Path = "",
        quota_bytes: int = 0,
        image_size: tuple[int, int] = (752, 582),
        worker_factory: Callable[[Recipe], VisionWorker] | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.cell = cell
        self.recipes = recipes
        self.calibration = str(cell.resolve(cell.cameras.calibration_file))
        self.camera_kinds = camera_kinds(cell)
        """Per camera ``colour`` or ``mono`` (empty: all colour)."""
        self.hang_s = hang_s
        self.image_size = image_size
        self.clock = clock
        self.pool_size = max(1, workers)
        self._factory = worker_factory or self._new_worker
        self.cameras = [_CameraLink(f"cam{i}", op) for i, op in enumerate(openers)]
        self.saver = BundleSaver(bundle_dir or cell.ops.bundle_dir, quota_bytes)
        self.bundles_on = False
        self.last = LastInspection(self.calibration)
        """The last object inspected in time: its LED images and its inspection."""
        self._in: deque[tuple[CaptureRecord, int, tuple[int, int, int], int]] = deque()
        self._out: deque[ObjectInspection] = deque()
        self._bundle_names: dict[int, str] = {}
        """Object id -> the folder its bundle was queued to be saved as (the latest
        BUNDLE_NAMES objects)."""
        self._faults: deque[tuple[str, str]] = deque()
        self._jobs: deque[_Job] = deque()
        """Captures waiting for their frames, in trigger order."""
        self._queued: deque[_Job] = deque()
        """Bundles waiting for a worker."""
        self._held: dict[int, _Job] = {}
        """Objects inside a worker, by object id."""
        self._recipe = recipe
        self._pool: list[VisionWorker] = []
        self._retiring: list[VisionWorker] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.latency_ms: deque[float] = deque(maxlen=LATENCY_KEPT)
        self.stages_ms: dict[str, deque[float]] = {
            k: deque(maxlen=LATENCY_KEPT) for k in ("frames", "queued", "worker", "pipeline")
        }
        """Per inspected or late object: capture -> bundle (its frames), bundle -> worker,
        worker -> result, and the pipeline's own time (ms)."""
        self.counts: dict[str, int] = {
            "captures": 0,
            "inspected": 0,
            "uninspected": 0,
            "late": 0,
            "crashed": 0,
            "hung": 0,
            "late_results_dropped": 0,
            "camera_faults": 0,
        }
        self.uninspected_by: dict[str, int] = {}

    # -- the operations loop's side ------------------------------------------------------

    def on_capture(
        self, cap: CaptureRecord, deadline_ns: int, trigger_ns: tuple[int, int, int]
    ) -> None:
        """A capture request from the scan, with its deadline and its three trigger
        times on this process's ``time.monotonic_ns``."""
        self._in.append((cap, deadline_ns, trigger_ns, self.clock()))

    def bundle_name(self, object_id: int) -> str:
        """The folder the object's bundle was queued to be saved as (``""``: none)."""
        return self._bundle_names.get(object_id, "")

    def poll(self) -> list[ObjectInspection]:
        out: list[ObjectInspection] = []
        while self._out:
            out.append(self._out.popleft())
        return out

    def take_faults(self) -> list[tuple[str, str]]:
        """(camera, text) for every camera that failed since the last call."""
        out: list[tuple[str, str]] = []
        while self._faults:
            out.append(self._faults.popleft())
        return out

    def set_bundles(self, on: bool) -> None:
        self.bundles_on = on

    @property
    def depth(self) -> int:
        return len(self._in) + len(self._jobs) + len(self._queued) + len(self._held)

    def worker_pids(self) -> list[int]:
        return [p for p in (w.pid for w in self._pool) if p is not None]

    def stats(self) -> dict[str, Any]:
        lat = sorted(self.latency_ms)

        def pct(q: float) -> float | None:
            return round(lat[min(len(lat) - 1, int(q * len(lat)))], 1) if lat else None

        return {
            **self.counts,
            "uninspected_by": dict(self.uninspected_by),
            "pending": self.depth,
            "in_workers": len(self._held),
            "workers": len(self._pool),
            "worker_pids": self.worker_pids(),
            "restarts": sum(w.restarts for w in self._pool),
            "ready_workers": sum(1 for w in self._pool if w.ready),
            "capture_to_goals_ms": {"p50": pct(0.5), "p99": pct(0.99), "n": len(lat)},
            "stages_ms": {k: _pcts(v) for k, v in self.stages_ms.items()},
            "cameras": {
                c.name: {
                    "up": not c.down,
                    "down": c.down,
                    "frames": c.received,
                    "stale": c.stale,
                    "lost": c.lost,
                }
                for c in self.cameras
            },
            "bundles": {"on": self.bundles_on, **self.saver.stats()},
        }

    # -- life cycle ----------------------------------------------------------------------

    def open_cameras(self) -> None:
        """Open and configure every camera (a start-up check: raises the first
        :class:`CameraError`, naming the camera, and closes those opened)."""
        try:
            for cam in self.cameras:
                cam.source = cam.opener()
        except CameraError:
            for cam in self.cameras:
                if cam.source is not None:
                    with contextlib.suppress(Exception):
                        cam.source.close()
                    cam.source = None
            raise

    def start(self) -> None:
        """Start acquisition, the pool and the thread (after :meth:`open_cameras`)."""
        for cam in self.cameras:
            if cam.source is None:
                cam.source = cam.opener()
            cam.source.start()
        self._pool = [self._factory(self._recipe) for _ in range(self.pool_size)]
        self._thread = threading.Thread(target=self._run, name="cell-vision", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(3.0)
        for w in (*self._pool, *self._retiring):
            with contextlib.suppress(Exception):
                w.close(1.0)
        for cam in self.cameras:
            if cam.source is not None:
                with contextlib.suppress(Exception):
                    cam.source.close()
        self.saver.close()

    def _new_worker(self, recipe: Recipe) -> VisionWorker:
        return VisionWorker(
            self.calibration,
            VisionSettings.from_recipe(
                recipe, camera_kinds=tuple(str(k) for k in self.cell.cameras.module_kinds)
            ),
            max_pending=4,
            timeout_s=3600.0,  # the deadlines are this service's
            kill_after_s=self.hang_s,
        )

    # -- the thread ----------------------------------------------------------------------

    def _run(self) -> None:
        _ordinary_thread(WORKER_NICE)  # the frames of an object with a deadline
        while not self._stop.is_set():
            try:
                busy = self.step()
            except Exception as exc:  # report it, never die silently
                log_event(log, logging.ERROR, "vision_error", text=f"{type(exc).__name__}: {exc}")
                busy = False
            if not busy:
                time.sleep(LOOP_IDLE_S)

    def step(self) -> bool:
        """One round: frames in, captures paired, bundles out, results, deadlines."""
        now = self.clock()
        got = self._read_frames(now)
        while self._in:
            cap, deadline, trig, _t = self._in.popleft()
            self.counts["captures"] += 1
            job = _Job(cap, deadline, trig, trig[2], [[] for _ in self.cameras])
            down = [c for c in self.cameras if c.down]
            if down:
                self._give_up(job, f"camera {down[0].name} is down: {down[0].down}")
                continue
            self._jobs.append(job)
        self._pair(now)
        self._dispatch()
        self._collect(self.clock())
        self._expire(self.clock())
        return got

    def _read_frames(self, now: int) -> bool:
        got = False
        for cam in self.cameras:
            if cam.down:
                self._reopen(cam, now)
                continue
            src = cam.source
            if src is None:
                continue
            for _ in range(8):
                try:
                    item = src.read(0.0)
                except CameraDisconnectedError as exc:
                    self._camera_down(cam, exc.detail, now)
                    break
                except CameraError as exc:
                    self._camera_down(cam, str(exc), now)
                    break
                if item is None:
                    break
                got = True
                t = self.clock()
                if isinstance(item, FailedFrame):
                    cam.frames.append(_Frame(item.sequence, f"failed: {item.reason}", t))
                else:
                    assert isinstance(item, RawFrame)
                    cam.received += 1
                    cam.frames.append(_Frame(item.sequence, item.image, t))
                while len(cam.frames) > MAX_FRAMES_KEPT:
                    cam.frames.popleft()
                    cam.stale += 1
        return got

    def _camera_down(self, cam: _CameraLink, detail: str, now: int) -> None:
        cam.down = detail or "disconnected"
        cam.next_open = now / NS_PER_S + REOPEN_S
        cam.frames.clear()
        cam.next_sequence = None
        if cam.source is not None:
            with contextlib.suppress(Exception):
                cam.source.close()
        cam.source = None
        self.counts["camera_faults"] += 1
        text = f"camera {cam.name}: {cam.down}"
        self._faults.append((cam.name, text))
        for job in list(self._jobs):
            self._jobs.remove(job)
            if not job.given_up:
                self._give_up(job, f"camera {cam.name} stopped sending: {cam.down}")

    def _reopen(self, cam: _CameraLink, now: int) -> None:
        if now / NS_PER_S < cam.next_open:
            return
        cam.next_open = now / NS_PER_S + REOPEN_S
        try:
            src = cam.opener()
            src.start()
        except CameraError as exc:
            cam.down = str(exc)
            return
        cam.source = src
        was, cam.down = cam.down, ""
        log_event(log, logging.WARNING, "camera_restored", camera=cam.name, was=was)

    def _pair(self, now: int) -> None:
        while self._jobs:
            job = self._jobs[0]
            complete = True
            for ci, cam in enumerate(self.cameras):
                taken = job.frames[ci]
                while len(taken) < 3 and cam.frames:
                    fr = cam.frames[0]
                    if not taken and fr.received_ns < job.trigger_ns[0] - STALE_SLACK_NS:
                        cam.frames.popleft()  # from a sequence whose request never came
                        cam.stale += 1
                        continue
                    cam.frames.popleft()
                    k = len(taken)
                    if (
                        fr.sequence is not None
                        and cam.next_sequence is not None
                        and fr.sequence > cam.next_sequence
                        and k < 3
                    ):
                        missing = fr.sequence - cam.next_sequence
                        cam.lost += missing
                        taken.append(
                            f"frame {cam.next_sequence} of exposure {EXPOSURES[k]} never arrived"
                        )
                        cam.frames.appendleft(fr)
                        cam.next_sequence = fr.sequence
                        continue
                    if fr.sequence is not None:
                        cam.next_sequence = fr.sequence + 1
                    taken.append(fr.image)
                if len(taken) < 3:
                    complete = False
            if not complete:
                if job.given_up and self.clock() - job.deadline_ns > GIVE_UP_FRAMES_NS:
                    self._jobs.popleft()  # its frames are not coming; the next may
                    continue
                return
            self._jobs.popleft()
            if not job.given_up:
                self._assemble(job)

    def _assemble(self, job: _Job) -> None:
        problems = [
            f"camera {self.cameras[ci].name}: {img}"
            for ci, imgs in enumerate(job.frames)
            for img in imgs
            if isinstance(img, str)
        ]
        if problems:
            self._give_up(job, problems[0])
            return
        try:
            pats = tuple(_grey(imgs[0]) for imgs in job.frames)
            # A monochrome camera's LED images stay grey (the pipeline checks them
            # against the cell's camera kinds).
            mono = [
                ci < len(self.camera_kinds) and self.camera_kinds[ci] == "mono"
                for ci in range(len(job.frames))
            ]
            leds = tuple(
                _grey(imgs[1]) if mono[ci] else _colour(imgs[1])
                for ci, imgs in enumerate(job.frames)
            )
            reliefs = tuple(
                _grey(imgs[2]) if mono[ci] else _colour(imgs[2])
                for ci, imgs in enumerate(job.frames)
            )
            meta = bundle_meta(job.cap, self.cell.belt.encoder_counts_per_mm, len(self.cameras))
            bundle = CaptureBundle(meta, pats, leds, reliefs)
            bundle.validate(self.image_size)
        except (BundleError, ValueError, cv2.error) as exc:
            self._give_up(job, f"malformed frame: {exc}")
            return
        job.frames = []
        job.bundle = bundle
        job.kept = (meta, leds)
        job.bundled_ns = self.clock()
        job.stage = "queued for a worker"
        if self.bundles_on:
            name = self.saver.name_of(bundle)
            if self.saver.offer(bundle, name):
                self._bundle_names[job.cap.object_id] = name
                while len(self._bundle_names) > BUNDLE_NAMES:
                    del self._bundle_names[next(iter(self._bundle_names))]
        self._queued.append(job)

    def _workers_for(self, recipe_name: str) -> list[VisionWorker]:
        if recipe_name != self._recipe.name:
            # A recipe change: a new pool with its settings; the old one finishes.
            self._recipe = self.recipes(recipe_name)
            self._retiring.extend(self._pool)
            self._pool = [self._factory(self._recipe) for _ in range(self.pool_size)]
        return self._pool

    def _dispatch(self) -> None:
        while self._queued:
            job = self._queued[0]
            pool = self._workers_for(job.cap.recipe)
            ready = [i for i, w in enumerate(pool) if w.ready]
            if not ready:
                for w in pool:
                    w.poll()  # lets a starting worker report itself ready
                return
            i = min(ready, key=lambda k: pool[k].held)
            if pool[i].held >= MAX_PER_WORKER:
                return
            assert job.bundle is not None
            if not pool[i].submit(job.cap.object_id, job.bundle):
                return
            self._queued.popleft()
            job.submitted_ns = self.clock()
            job.worker = i
            job.stage = f"in worker {i} (pid {pool[i].pid})"
            job.bundle = None
            self._held[job.cap.object_id] = job

    def _collect(self, now: int) -> None:
        for w in self._retiring[:]:
            self._results(w, now)
            if not w.held:
                w.close(0.5)
                self._retiring.remove(w)
        for w in self._pool:
            self._results(w, now)

    def _results(self, w: VisionWorker, now: int) -> None:
        restarts = w.restarts
        results = w.poll()
        if w.restarts > restarts:
            why = next((r.reason for r in results), "") or "vision worker restarted"
            key = "hung" if "hung" in why else "crashed"
            self.counts[key] += 1
            log_event(log, logging.WARNING, "vision_worker_restarted", text=why, pid=w.pid)
        for res in results:
            job = self._held.pop(res.object_id, None)
            if job is None:
                continue
            self._time(job, res, now)
            if job.given_up:
                self.counts["late_results_dropped"] += 1
                continue
            self._deliver(job, res, now)

    def _expire(self, now: int) -> None:
        for job in self._jobs:
            if not job.given_up and now > job.deadline_ns:
                self._late(job, now)
        for job in [j for j in self._queued if now > j.deadline_ns]:
            self._queued.remove(job)
            self._late(job, now)
        for job in self._held.values():
            if not job.given_up and now > job.deadline_ns:
                self._late(job, now)  # its result, if it comes, is only timed

    def _late(self, job: _Job, now: int) -> None:
        self.counts["late"] += 1
        self._give_up(
            job,
            # The records keep 77 bytes of it: the stage must fit.
            f"vision deadline passed {(now - job.captured_ns) / 1e6:.0f} ms after the"
            f" capture, {job.stage}",
            key="late",
        )

    def _give_up(self, job: _Job, reason: str, key: str = "") -> None:
        job.given_up = True
        key = key or reason.split(":", 1)[0].split(" (", 1)[0]
        self.uninspected_by[key] = self.uninspected_by.get(key, 0) + 1
        self.counts["uninspected"] += 1
        self._out.append(
            ObjectInspection(job.cap.object_id, InspectionStatus.UNINSPECTED, reason=reason)
        )

    def _time(self, job: _Job, res: ObjectInspection, now: int) -> None:
        if job.bundled_ns and job.submitted_ns:
            st = self.stages_ms
            st["frames"].append((job.bundled_ns - job.captured_ns) / 1e6)
            st["queued"].append((job.submitted_ns - job.bundled_ns) / 1e6)
            st["worker"].append((now - job.submitted_ns) / 1e6)
            st["pipeline"].append(res.latency_ms)

    def _deliver(self, job: _Job, res: ObjectInspection, now: int) -> None:
        if now > job.deadline_ns:
            job.stage = f"in a worker (pipeline {res.latency_ms:.0f} ms)"
            self._late(job, now)
            return
        if res.status is InspectionStatus.OK:
            self.counts["inspected"] += 1
            self.latency_ms.append((now - job.captured_ns) / 1e6)
            self._out.append(res)
            if job.kept is not None:
                self.last.set(job.kept[0], job.kept[1], res)
            job.kept = None
            return
        self._give_up(job, res.reason or "vision gave no result", key=_key(res.reason))


def _pcts(values: deque[float]) -> dict[str, float | None]:
    v = sorted(values)
    if not v:
        return {"p50": None, "p99": None}
    return {
        "p50": round(v[len(v) // 2], 1),
        "p99": round(v[min(len(v) - 1, int(0.99 * len(v)))], 1),
    }


def _key(reason: str) -> str:
    for word in ("crashed", "hung", "bad bundle", "no object", "timeout"):
        if word in reason:
            return word
    return "pipeline"


def _grey(img: Any) -> Any:
    a = np.asarray(img)
    if a.ndim == 3:
        return np.ascontiguousarray(cv2.cvtColor(a, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
    return a


def _colour(img: Any) -> Any:
    a = np.asarray(img)
    if a.ndim == 2:
        return np.ascontiguousarray(cv2.cvtColor(a, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
    return a
