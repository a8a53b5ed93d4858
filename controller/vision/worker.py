"""The vision worker: the pipeline in its own process, fed and drained through queues.

The cyclic task must never block, so :meth:`VisionWorker.submit` and
:meth:`VisionWorker.poll` only touch non-blocking queue operations and in-memory
bookkeeping. Pass bundle folders (a path pickles in microseconds; the worker reads
the PNGs) rather than arrays when calling from the cyclic task; arrays work too (the
queue's feeder thread pickles them, not the caller).

Guarantees: every submitted object comes back from :meth:`poll` exactly once, as an
:class:`ObjectInspection`:

* ``ok`` with goals, or ``uninspected`` from the pipeline (bad bundle, no object);
* ``uninspected`` with reason ``timeout ...`` when its result is not back within
  ``timeout_s`` of the later of its submission and the worker being ready (a late
  result is then dropped);
* ``uninspected`` with reason ``vision worker crashed ...`` when the process died
  while holding it, or ``vision worker hung ...`` when it was killed for exceeding
  ``kill_after_s`` on one object. Either way a new worker process is started, and the
  next objects are inspected normally.

The worker process fixes glibc's heap thresholds (``keep_heap``) and freezes its
start-up objects out of the garbage collector (:func:`freeze_startup_heap`) before the
first object, so neither page faults nor full collections land on the objects.

Public API: ``VisionWorker(calibration_path, settings, *, max_pending=8,
timeout_s=0.5, kill_after_s=2.0, context="spawn", clock=time.monotonic)``,
``VisionWorker.for_recipe(calibration_path, recipe, **options)`` (the recipe's vision
settings, its ``vision.timeout_s`` as the per-object timeout),
``submit(object_id, bundle) -> bool``, ``poll() -> list[ObjectInspection]``,
``close()``, ``pid``, ``restarts``, ``timeout_s``; :func:`freeze_startup_heap`.
"""

from __future__ import annotations

import contextlib
import gc
import multiprocessing as mp
import queue
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from controller.goals import InspectionStatus, ObjectInspection
from controller.vision.pipeline import VisionSettings
from drivers.cameras.bundle import BundleError, CaptureBundle

if TYPE_CHECKING:
    from controller.configuration.recipe import Recipe

_STOP = "stop"
WORKER_NICE = -10
"""The workers' nice value (SCHED_OTHER; needs CAP_SYS_NICE, else they keep 0)."""


def freeze_startup_heap() -> int:
    """Collect once, then move every object alive now (the libraries, the loaded model)
    to the garbage collector's permanent generation; returns how many were frozen.

    A vision process holds ~120,000 tracked objects after start-up. Every full
    collection that the per-object allocations set off would scan them all again
    (40-140 ms of CPU each on the reference VM, on about one object in sixteen: that
    set the latency p99); once frozen, a full collection scans only what was made
    since (well under a millisecond). Call it after the pipeline is built, before the
    first object.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def _worker_main(
    calibration_path: str, settings: VisionSettings, inq: Any, outq: Any
) -> None:  # pragma: no cover - runs in the child process
    import os

    # Never above the scan or the plant, whatever the parent's policy was; ahead of
    # ordinary work on its CPUs (an object's goals have a deadline), where allowed.
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, WORKER_NICE)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    from controller.runtime._libc import keep_heap

    keep_heap()  # no page-fault warm-up on the first objects (see there)

    from controller.vision.pipeline import VisionPipeline
    from drivers.cameras.bundle import load_bundle
    from drivers.cameras.model import Calibration

    cv2.setNumThreads(1)
    try:
        pipe = VisionPipeline(Calibration.load(calibration_path), settings)
    except Exception as exc:
        outq.put(("fatal", f"{type(exc).__name__}: {exc}"))
        return
    freeze_startup_heap()
    outq.put(("ready", os.getpid()))
    while True:
        msg = inq.get()
        if msg == _STOP:
            return
        oid, payload = msg
        outq.put(("taken", oid))
        try:
            bundle = payload if isinstance(payload, CaptureBundle) else load_bundle(payload)
        except BundleError as exc:
            outq.put(
                (
                    "result",
                    ObjectInspection(
                        oid, InspectionStatus.UNINSPECTED, reason=f"bad bundle: {exc}"
                    ),
                )
            )
            continue
        res = pipe.inspect(bundle)
        if res.object_id != oid:
            res = ObjectInspection(
                oid,
                res.status,
                res.goals,
                res.reason,
                res.source,
                res.latency_ms,
                res.centroid_mm,
                res.size_mm,
                res.surface_mm,
            )
        outq.put(("result", res))


@dataclass
class _Held:
    submitted: float
    taken: float | None = None


class VisionWorker:
    """Runs :class:`~controller.vision.pipeline.VisionPipeline` in a child process.

    Args:
        calibration_path: calibration file the child loads.
        settings: recipe vision settings (the child loads the pinned model).
        max_pending: objects held at most (submit returns False beyond).
        timeout_s: per-object deadline (s) after which it is reported uninspected.
        kill_after_s: time (s) on one object after which the child is killed and
            restarted.
        context: multiprocessing start method (``spawn`` or ``forkserver``).
        clock: monotonic time source (s).
    """

    def __init__(
        self,
        calibration_path: str | Path,
        settings: VisionSettings,
        *,
        max_pending: int = 8,
        timeout_s: float = 0.5,
        kill_after_s: float = 2.0,
        context: str = "spawn",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if context not in ("spawn", "forkserver"):
            raise ValueError(f"context {context!r}: must be spawn or forkserver")
        self._ctx: Any = mp.get_context(context)
        self._calib = str(calibration_path)
        self._settings = settings
        self._max = max_pending
        self._timeout = timeout_s
        self._kill_after = kill_after_s
        self._clock = clock
        self._held: dict[int, _Held] = {}
        self._ready_at: float | None = None
        self._out: list[ObjectInspection] = []
        self._fatal: str | None = None
        self.restarts = 0
        self._proc: Any = None
        self._inq: Any = None
        self._outq: Any = None
        self._start()

    # --- process management ----------------------------------------------------------

    def _start(self) -> None:
        # Room for objects already given up on (timed out) that the child has not
        # taken yet; the limit callers see is max_pending held objects.
        self._inq = self._ctx.Queue(maxsize=4 * self._max)
        self._outq = self._ctx.Queue()
        self._proc = self._ctx.Process(
            target=_worker_main,
            args=(self._calib, self._settings, self._inq, self._outq),
            name="vision-worker",
            daemon=True,
        )
        self._proc.start()
        self._ready_at = None

    def _restart(self, reason: str) -> None:
        for oid in list(self._held):
            self._out.append(ObjectInspection(oid, InspectionStatus.UNINSPECTED, reason=reason))
        self._held.clear()
        with contextlib.suppress(Exception):
            self._proc.kill()
        with contextlib.suppress(Exception):
            self._proc.join(timeout=0.0)
        for q in (self._inq, self._outq):
            with contextlib.suppress(Exception):
                q.cancel_join_thread()
                q.close()
        self.restarts += 1
        self._start()

    @classmethod
    def for_recipe(
        cls, calibration_path: str | Path, recipe: Recipe, **options: Any
    ) -> VisionWorker:
        """A worker with the recipe's vision settings (:meth:`VisionSettings.from_recipe`)
        and its ``vision.timeout_s`` as the per-object timeout; ``options`` as for the
        constructor (``timeout_s`` among them overrides the recipe's)."""
        options.setdefault("timeout_s", recipe.vision.timeout_s)
        return cls(calibration_path, VisionSettings.from_recipe(recipe), **options)

    @property
    def timeout_s(self) -> float:
        """The per-object deadline (s) after which an object is reported uninspected."""
        return self._timeout

    @property
    def pid(self) -> int | None:
        """Process id of the current child (None before it started)."""
        return int(self._proc.pid) if self._proc is not None and self._proc.pid else None

    # --- the non-blocking interface -------------------------------------------------

    def submit(self, object_id: int, bundle: CaptureBundle | str | Path) -> bool:
        """Queue one bundle (object or folder path); False when full. Never blocks."""
        if self._fatal is not None or len(self._held) >= self._max or object_id in self._held:
            return False
        payload: Any = str(bundle) if isinstance(bundle, Path) else bundle
        try:
            self._inq.put_nowait((object_id, payload))
        except queue.Full:
            return False
        self._held[object_id] = _Held(self._clock())
        return True

    def poll(self) -> list[ObjectInspection]:
        """Results that arrived, plus objects given up on; never blocks."""
        now = self._clock()
        while True:
            try:
                msg = self._outq.get_nowait()
            except (queue.Empty, OSError, ValueError):
                break
            kind = msg[0]
            if kind == "ready":
                self._ready_at = now
            elif kind == "taken":
                h = self._held.get(msg[1])
                if h is not None:
                    h.taken = now
            elif kind == "result":
                res: ObjectInspection = msg[1]
                if self._held.pop(res.object_id, None) is not None:
                    self._out.append(res)
            elif kind == "fatal":
                self._fatal = str(msg[1])
        if self._fatal is not None:
            for oid in list(self._held):
                self._out.append(
                    ObjectInspection(
                        oid,
                        InspectionStatus.UNINSPECTED,
                        reason=f"vision worker cannot start: {self._fatal}",
                    )
                )
            self._held.clear()
        elif not self._proc.is_alive():
            code = self._proc.exitcode
            self._restart(f"vision worker crashed (exit code {code}); restarted")
        else:
            hung = [
                oid
                for oid, h in self._held.items()
                if h.taken is not None and now - h.taken > self._kill_after
            ]
            if not hung and self._ready_at is not None:
                # A ready worker takes its next object at once; one that does not
                # (stopped, stuck in a call) is hung as well.
                hung = [
                    oid
                    for oid, h in self._held.items()
                    if h.taken is None and now - max(h.submitted, self._ready_at) > self._kill_after
                ]
            if hung:
                self._restart(
                    f"vision worker hung more than {self._kill_after:.2f} s on object "
                    f"{hung[0]}; restarted"
                )
            elif self._ready_at is not None:
                for oid, h in list(self._held.items()):
                    start = max(h.submitted, self._ready_at)
                    if now - start > self._timeout:
                        # Report it now; a late result from the worker is dropped.
                        self._out.append(
                            ObjectInspection(
                                oid,
                                InspectionStatus.UNINSPECTED,
                                reason=f"timeout after {self._timeout:.3f} s",
                            )
                        )
                        self._held.pop(oid)
        out, self._out = self._out, []
        return out

    @property
    def held(self) -> int:
        """Objects submitted and not yet reported."""
        return len(self._held)

    @property
    def ready(self) -> bool:
        """True once the current child has loaded its pipeline."""
        return self._ready_at is not None

    @property
    def error(self) -> str | None:
        """Why the child cannot start (e.g. the model checksum), else None."""
        return self._fatal

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the child (politely, then by force). Held objects are dropped."""
        if self._proc is None:
            return
        with contextlib.suppress(Exception):
            self._inq.put_nowait(_STOP)
        self._proc.join(timeout=timeout_s)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=1.0)
        for q in (self._inq, self._outq):
            with contextlib.suppress(Exception):
                q.cancel_join_thread()
                q.close()
        self._proc = None

    def __enter__(self) -> VisionWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
