"""Rendering the sim cameras' exposures ahead of time, in a pool of worker processes.

One object's three exposures for the four cameras cost about 0.5 s of CPU
(:func:`sim_hw.cameras.render_object`), far longer than the 20 ms between its
exposures. So :class:`ExposureRenderer` renders each object before it reaches the
cameras, from the plant's truth: once the belt moves and object ``i`` is less than
``lookahead_s`` of belt travel from its first exposure, a worker renders its
pattern, LED and relief exposures at the predicted belt positions:

* pattern: ``camera_x_mm + trigger_offset_mm`` past the object's light-barrier
  instant, plus the bias the triggers of earlier objects showed (the controller
  latches the barrier and fires on its scan grid, so a trigger comes late by about
  half a 2 ms scan twice: ``initial_lag_s`` of belt travel until triggers were seen);
* LED and relief: one frame interval (the belt's travel in ``frame_interval_s``)
  after the previous exposure, or, once objects were imaged, the median spacing
  their triggers showed (the controller fires on the scan nearest to the interval).

When the trigger comes, the exposure's true belt position (the plant's
:class:`~sim_hw.plant.ExposureEvent`) is compared with the prediction. Within
``tolerance_counts`` the prepared images are delivered: the object drawn that many
counts (at most) from where it truly was, a consistent picture (the laser grid stays
fixed in the machine while object and belt move, so a rendered view cannot be
shifted exactly). Beyond it, the object is rendered again at the true count (the
later exposures moved by the same difference, as they follow on the same scan grid);
with ``tolerance_counts=0`` every frame is exactly what :func:`render_capture` gives
for the same counts. :attr:`ExposureRenderer.stats` counts hits and re-renders.

Workers run under ``SCHED_OTHER`` whatever the parent's real-time policy, so that
they never preempt a plant or controller that runs under ``SCHED_FIFO``; at nice 0,
because a render pool starved by other load (nice 19 gets ~1.5 % of a busy core)
falls behind the belt.
"""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import multiprocessing
import os
import statistics
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from sim_hw.plant import ExposureEvent, SimPlant

Images = tuple[NDArray[np.uint8], ...]
KINDS: Final = ("pattern", "led", "relief")
LEARN_OBJECTS: Final = 8
"""Prediction biases are the median over this many of the last objects."""
WORKER_NICE: Final = 0
MIN_VELOCITY_MM_S: Final = 1.0


def exposure_kind(laser: bool, led: bool, raking: bool) -> str | None:
    """The image an exposure gives under these lights: ``pattern`` (laser grid),
    ``led`` (the modules' LEDs with the raking LED, or the raking LED alone),
    ``relief`` (the modules' LEDs alone), ``None`` (all off: a black frame)."""
    if laser:
        return "pattern"
    if raking:
        return "led"
    if led:
        return "relief"
    return None


# -- the workers ----------------------------------------------------------------------------

_rig: Any = None


def _init_worker(calibration: str) -> None:
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.nice(WORKER_NICE)
    global _rig
    from sim_hw.scene.rig import CameraRig

    _rig = CameraRig.from_calibration(calibration)


@dataclass(frozen=True)
class RenderTask:
    """What one worker renders: object ``index`` (``spec``) at these lead counts."""

    spec: Any
    index: int
    counts: tuple[int, int, int]
    counts_per_mm: float
    seed: int
    beam_height_mm: float
    recipe: str


def _render(task: RenderTask) -> tuple[Images, Images, Images, float]:
    from drivers.cameras.bundle import CaptureBundle
    from sim_hw.cameras import render_object

    t0 = time.perf_counter()
    p, led, relief = task.counts
    bundle = render_object(
        task.spec,
        task.index,
        p,
        led,
        relief,
        task.counts_per_mm,
        _rig,
        task.seed,
        beam_height_mm=task.beam_height_mm,
        recipe=task.recipe,
    )
    assert isinstance(bundle, CaptureBundle)
    return bundle.pattern, bundle.led, bundle.relief, time.perf_counter() - t0


def _warm_up(task: RenderTask) -> float:
    """Fill a worker's caches (pixel rays, belt terms: ~1.5 s the first time)."""
    return _render(task)[3]


# -- the main process's side ----------------------------------------------------------------


@dataclass
class _Object:
    index: int
    counts: tuple[int, int, int]
    future: Future[tuple[Images, Images, Images, float]]
    seen: dict[str, int] = field(default_factory=dict)
    renders: int = 1
    timed: bool = False


@dataclass
class ExposureJob:
    """The images of one exposure for every camera, once :attr:`images` is set (or
    :attr:`error`)."""

    event: ExposureEvent
    kind: str | None
    index: int
    """The object in view (``-1``: none)."""
    counts: int
    """The exposure's lead counts past the object's light-barrier instant."""
    images: Images | None = None
    error: str | None = None
    delta_counts: int = 0
    """True minus predicted lead counts of the delivered images."""
    rerendered: bool = False
    created_ns: int = field(default_factory=time.monotonic_ns)
    resolved_ns: int = 0

    @property
    def done(self) -> bool:
        return self.images is not None or self.error is not None


@dataclass
class RendererStats:
    speculated: int = 0
    """Objects rendered ahead at predicted positions."""
    rerendered: int = 0
    """Renders at a true position (prediction off by more than the tolerance, or none)."""
    delivered: int = 0
    hits: int = 0
    """Exposures delivered from the render ahead."""
    misses: int = 0
    dark: int = 0
    failed: int = 0
    render_s: list[float] = field(default_factory=list)
    deltas: list[int] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        d = self.deltas
        r = self.render_s
        return {
            "speculated": self.speculated,
            "rerendered": self.rerendered,
            "delivered": self.delivered,
            "hits": self.hits,
            "misses": self.misses,
            "dark": self.dark,
            "failed": self.failed,
            "render_s_median": round(statistics.median(r), 3) if r else None,
            "render_s_max": round(max(r), 3) if r else None,
            "delta_counts_abs_max": max((abs(x) for x in d), default=None),
            "delta_counts_abs_median": statistics.median(abs(x) for x in d) if d else None,
        }


class ExposureRenderer:
    """Renders the plant's exposures ahead of time (see the module docstring).

    Called from one thread only (sim_hw's camera server): :meth:`exposure` for each
    trigger, :meth:`poll` often (it speculates and resolves jobs); ``wake`` is called
    from the pool's thread when a render finished.
    """

    def __init__(
        self,
        plant: SimPlant,
        calibration: str,
        *,
        workers: int = 2,
        seed: int = 0,
        recipe: str = "potato",
        trigger_offset_mm: float = 0.0,
        frame_interval_s: float = 1.0 / 49.0,
        initial_lag_s: float = 0.001,
        lookahead_s: float = 3.0,
        tolerance_counts: int = 50,
        image_size: tuple[int, int] = (752, 582),
        camera_count: int = 4,
        wake: Callable[[], None] | None = None,
        prerender_mm_s: float | None = None,
    ) -> None:
        if workers < 1:
            raise ValueError(f"workers = {workers}: at least 1")
        if tolerance_counts < 0:
            raise ValueError(f"tolerance_counts = {tolerance_counts}: must be >= 0")
        self.plant = plant
        self.calibration = calibration
        self.workers = workers
        self.seed = seed
        self.recipe = recipe
        self.cpm = plant.cell.belt.encoder_counts_per_mm
        self.beam_height_mm = plant.cell.layout.light_barrier_height_mm
        self.nominal_counts = round((plant.cell.layout.camera_x_mm + trigger_offset_mm) * self.cpm)
        self.frame_interval_s = frame_interval_s
        self.initial_lag_s = initial_lag_s
        self.lookahead_s = lookahead_s
        self.tolerance_counts = tolerance_counts
        self.image_size = image_size
        self.camera_count = camera_count
        self.max_outstanding = 2 * workers
        self.wake = wake or (lambda: None)
        self.prerender_mm_s = prerender_mm_s
        """Render every object ahead, from the start and while the belt stands, at the
        positions predicted for this belt speed (``None``: ``lookahead_s`` only)."""
        self.stats = RendererStats()
        self._d = [p.d_mm for p in plant.placed]
        self._objects: dict[int, _Object] = {}
        self._next = 0
        self._jobs: deque[ExposureJob] = deque()
        self._bias: deque[int] = deque(maxlen=LEARN_OBJECTS)
        self._spacing: dict[str, deque[int]] = {
            "led": deque(maxlen=LEARN_OBJECTS),
            "relief": deque(maxlen=LEARN_OBJECTS),
        }
        self._pool: ProcessPoolExecutor | None = None
        self._warm: list[Future[float]] = []

    # -- life cycle -------------------------------------------------------------------------

    def start(self) -> None:
        """Start the workers and warm each up (returns at once; see :attr:`ready`)."""
        self._pool = ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(self.calibration,),
        )
        if self.plant.placed:
            spec, index = self.plant.placed[0].spec, 0
        else:
            spec, index = _spare_object(), 0
        counts = self.predicted(500.0)
        for _ in range(self.workers):
            fut = self._pool.submit(_warm_up, self._task(spec, index, counts))
            fut.add_done_callback(lambda _f: self.wake())
            self._warm.append(fut)

    @property
    def ready(self) -> bool:
        """Every worker rendered its warm-up exposures (or failed: :attr:`failure`)."""
        return bool(self._warm) and all(f.done() for f in self._warm)

    @property
    def failure(self) -> str | None:
        """Why a worker's warm-up failed, if one did."""
        for f in self._warm:
            if f.done() and f.exception() is not None:
                return repr(f.exception())
        return None

    def close(self) -> None:
        """Stop the workers (those rendering are terminated) within a bounded time."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        procs = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            with contextlib.suppress(OSError, ValueError):
                proc.terminate()
        for proc in procs:
            with contextlib.suppress(OSError, ValueError, AssertionError):
                proc.join(timeout=2.0)
        pool.shutdown(wait=True)

    # -- prediction -------------------------------------------------------------------------

    def _median(self, values: deque[int], default: int) -> int:
        return round(statistics.median(values)) if values else default

    def predicted(self, velocity_mm_s: float) -> tuple[int, int, int]:
        """Lead counts of the next object's three exposures as predicted now."""
        step = round(max(velocity_mm_s, 0.0) * self.frame_interval_s * self.cpm)
        lag = round(max(velocity_mm_s, 0.0) * self.initial_lag_s * self.cpm)
        p = self.nominal_counts + self._median(self._bias, lag)
        led = p + self._median(self._spacing["led"], step)
        return p, led, led + self._median(self._spacing["relief"], step)

    def _task(self, spec: Any, index: int, counts: tuple[int, int, int]) -> RenderTask:
        return RenderTask(
            dataclasses.replace(spec),  # a fresh copy: without the plant's caches
            index,
            counts,
            self.cpm,
            self.seed,
            self.beam_height_mm,
            self.recipe,
        )

    def _submit(self, index: int, counts: tuple[int, int, int]) -> _Object:
        spec = self.plant.placed[index].spec
        fut: Future[tuple[Images, Images, Images, float]]
        try:
            if self._pool is None:
                raise RuntimeError("the render pool is closed")
            fut = self._pool.submit(_render, self._task(spec, index, counts))
        except RuntimeError as exc:  # shut down, or broken (a worker died)
            fut = Future()
            fut.set_exception(exc)
        fut.add_done_callback(lambda _f: self.wake())
        old = self._objects.get(index)
        obj = _Object(index, counts, fut)
        if old is not None:
            obj.seen = old.seen
            obj.renders = old.renders + 1
        self._objects[index] = obj
        return obj

    def _outstanding(self) -> int:
        return sum(1 for o in self._objects.values() if not o.future.done())

    def poll(self) -> None:
        """Speculate on the coming objects; resolve the jobs whose images are ready."""
        if self._pool is None:
            return
        travel = self.plant.travel_mm
        v = self.plant.belt_velocity_mm_s
        ahead = self.prerender_mm_s is not None
        if ahead and v < MIN_VELOCITY_MM_S:
            v = float(self.prerender_mm_s or 0.0)
        while self._next < len(self._d) and v >= MIN_VELOCITY_MM_S:
            if self._next in self._objects:
                self._next += 1
                continue
            counts = self.predicted(v)
            first = self._d[self._next] + counts[0] / self.cpm
            if not ahead and first - travel > v * self.lookahead_s:
                break
            if self._outstanding() >= self.max_outstanding:
                break
            if first + (counts[2] - counts[0]) / self.cpm < travel:
                self._next += 1  # passed the cameras already
                continue
            self._submit(self._next, counts)
            self.stats.speculated += 1
            self._next += 1
        while self._jobs and self._jobs[0].done:
            self._jobs.popleft()
        for job in self._jobs:
            if not job.done:
                self._resolve(job)
        self._forget(travel)

    @property
    def prerendered(self) -> bool:
        """Every object of the plant has been rendered ahead (with ``prerender_mm_s``)."""
        return (
            self.prerender_mm_s is not None
            and self._next >= len(self._d)
            and all(o.future.done() for o in self._objects.values())
        )

    def _forget(self, travel: float) -> None:
        """Drop the images of objects well past the cameras."""
        for index in [i for i in self._objects if self._d[i] + 1000.0 < travel]:
            if not any(j.index == index and not j.done for j in self._jobs):
                del self._objects[index]

    # -- exposures --------------------------------------------------------------------------

    def object_in_view(self, ev: ExposureEvent, kind: str) -> int:
        """The object whose predicted exposure of ``kind`` is nearest to ``ev``'s belt
        position (``-1``: the belt carries none)."""
        if not self._d:
            return -1
        expected = self.predicted(self.plant.belt_velocity_mm_s)[KINDS.index(kind)] / self.cpm
        target = ev.belt_travel_mm - expected
        k = bisect.bisect_left(self._d, target)
        near = [i for i in (k - 1, k) if 0 <= i < len(self._d)]
        return min(near, key=lambda i: abs(self._d[i] - target))

    def exposure(self, ev: ExposureEvent) -> ExposureJob:
        """The job that gives ``ev``'s images (resolved by :meth:`poll`)."""
        kind = exposure_kind(ev.laser, ev.led, ev.raking)
        if kind is None or not self._d:
            w, h = self.image_size
            black = tuple(np.zeros((h, w), np.uint8) for _ in range(self.camera_count))
            job = ExposureJob(ev, kind, -1, 0, images=black)
            job.resolved_ns = job.created_ns
            self.stats.dark += 1
            return job
        index = self.object_in_view(ev, kind)
        counts = round((ev.belt_travel_mm - self._d[index]) * self.cpm)
        job = ExposureJob(ev, kind, index, counts)
        obj = self._objects.get(index)
        if obj is None:
            pred = list(self.predicted(self.plant.belt_velocity_mm_s))
            k = KINDS.index(kind)
            delta = counts - pred[k]
            pred = [c + delta if j >= k else c for j, c in enumerate(pred)]
            obj = self._submit(index, (pred[0], pred[1], pred[2]))
            self.stats.rerendered += 1
        obj.seen[kind] = counts
        self._learn(obj)
        self._jobs.append(job)
        self._resolve(job)
        return job

    def _learn(self, obj: _Object) -> None:
        seen = obj.seen
        if "pattern" in seen and len(seen) == 1:
            self._bias.append(seen["pattern"] - self.nominal_counts)
        if "led" in seen and "pattern" in seen and len(seen) == 2:
            self._spacing["led"].append(seen["led"] - seen["pattern"])
        if "relief" in seen and "led" in seen and len(seen) == 3:
            self._spacing["relief"].append(seen["relief"] - seen["led"])

    def _resolve(self, job: ExposureJob) -> None:
        obj = self._objects.get(job.index)
        if obj is None or job.kind is None:
            job.error = "no render of this exposure"
            self.stats.failed += 1
            return
        if not obj.future.done():
            return
        exc = obj.future.exception()
        if exc is not None:
            job.error = f"render failed: {exc!r}"
            job.resolved_ns = time.monotonic_ns()
            self.stats.failed += 1
            return
        pats, leds, reliefs, render_s = obj.future.result()
        k = KINDS.index(job.kind)
        delta = job.counts - obj.counts[k]
        if abs(delta) > self.tolerance_counts:
            self.stats.misses += 1
            self.stats.rerendered += 1
            fixed = [
                obj.seen.get(kind, c + delta if j > k else c)
                for j, kind, c in zip(range(3), KINDS, obj.counts, strict=True)
            ]
            fixed[k] = job.counts
            self._submit(job.index, (fixed[0], fixed[1], fixed[2]))
            job.rerendered = True
            return
        if not obj.timed:
            obj.timed = True
            self.stats.render_s.append(render_s)
        self.stats.delivered += 1
        if obj.renders == 1:
            self.stats.hits += 1
        self.stats.deltas.append(delta)
        job.delta_counts = delta
        job.images = (pats, leds, reliefs)[k]
        job.resolved_ns = time.monotonic_ns()


def _spare_object() -> Any:
    """An object for the warm-up when the belt carries none."""
    from sim_hw.objects import DefectMix, ProductRange, generate_objects

    return generate_objects(np.random.default_rng(0), 1, ProductRange(), DefectMix(), (50, 50))[0]
