"""The vision worker process: results, crash restart, timeouts, bad bundles."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from controller.goals import InspectionStatus, ObjectInspection
from controller.vision.pipeline import default_settings
from controller.vision.worker import VisionWorker
from drivers.cameras.bundle import save_bundle
from sim_hw.objects import DefectMix, ProductRange, generate_objects
from sim_hw.scene import CameraRig, render_scene

CALIB = Path(__file__).resolve().parents[2] / "config" / "calibration" / "sim_rig.yaml"
WAIT_S = 120.0  # generous: the machine may be busy; nothing here asserts a duration


def _wait(cond: Callable[[], bool]) -> None:
    end = time.monotonic() + WAIT_S
    while not cond():
        if time.monotonic() > end:
            raise AssertionError("condition not reached")
        time.sleep(0.01)


def _collect(w: VisionWorker, n: int) -> list[ObjectInspection]:
    got: list[ObjectInspection] = []

    def enough() -> bool:
        got.extend(w.poll())
        return len(got) >= n

    _wait(enough)
    return got


@pytest.fixture(scope="module")
def bundles(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    rig = CameraRig.default()
    rng = np.random.default_rng(21)
    objs = generate_objects(rng, 2, ProductRange(), DefectMix(), (30, 60))
    root = tmp_path_factory.mktemp("bundles")
    out = []
    for i, o in enumerate(objs):
        b, _ = render_scene(o, i, rig, rng)
        out.append(save_bundle(b, root / f"b{i}"))
    return out


class _Clock:
    """A clock the test moves by hand (timeouts fire only when it is advanced)."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture(scope="module")
def worker() -> Iterator[tuple[VisionWorker, _Clock]]:
    clock = _Clock()
    w = VisionWorker(
        CALIB,
        default_settings("svm"),
        max_pending=2,
        timeout_s=5.0,
        kill_after_s=1e9,
        clock=clock,
    )
    try:
        _wait(lambda: bool(w.poll() or True) and w.ready)
        yield w, clock
    finally:
        w.close()


def test_restart_after_crash(worker: tuple[VisionWorker, _Clock], bundles: list[Path]) -> None:
    w, _ = worker
    assert w.submit(10, bundles[0])
    ok = _collect(w, 1)
    assert [r.object_id for r in ok] == [10]
    assert ok[0].status is InspectionStatus.OK
    # Kill the child while it holds an object.
    assert w.submit(11, bundles[1])
    pid = w.pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    lost = _collect(w, 1)
    assert [(r.object_id, r.status) for r in lost] == [(11, InspectionStatus.UNINSPECTED)]
    assert "crash" in lost[0].reason
    assert w.restarts == 1
    assert w.pid != pid
    # The next object is inspected by the new worker.
    _wait(lambda: bool(w.poll() or True) and w.ready)
    assert w.submit(12, bundles[1])
    nxt = _collect(w, 1)
    assert [(r.object_id, r.status) for r in nxt] == [(12, InspectionStatus.OK)]
    # A missing bundle folder makes its object uninspected, not the worker fail.
    assert w.submit(13, bundles[0].parent / "absent")
    bad = _collect(w, 1)
    assert bad[0].status is InspectionStatus.UNINSPECTED
    assert "bundle folder not found" in bad[0].reason


def test_timeout_and_full_queue(worker: tuple[VisionWorker, _Clock], bundles: list[Path]) -> None:
    w, clock = worker
    assert w.submit(1, bundles[0])
    assert w.submit(2, bundles[1])
    assert not w.submit(3, bundles[1])  # full: refused at once
    clock.now += 6.0  # past the deadline before any result could be read
    res = w.poll()
    assert {r.object_id for r in res} == {1, 2}
    assert all(r.status is InspectionStatus.UNINSPECTED for r in res)
    assert all("timeout" in r.reason for r in res)
    # Late results are dropped; the worker takes new objects.
    assert w.submit(4, bundles[0])
    got = _collect(w, 1)
    assert [r.object_id for r in got] == [4]


_FREEZE_PROBE = """
import gc
from controller.vision.worker import freeze_startup_heap
startup = [[i] for i in range(100_000)]  # long-lived objects, as libraries and a model
tracked = len(gc.get_objects())
frozen = freeze_startup_heap()
garbage = [[i] for i in range(1_000)]  # what the first object leaves
print(tracked, frozen, len(gc.get_objects()))
"""


def test_freeze_startup_heap_leaves_full_collections_only_new_objects() -> None:
    """After the freeze a full collection scans what was made since, not the
    start-up objects (in a fresh process, as the worker calls it)."""
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _FREEZE_PROBE],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
        env={**os.environ, "CELL_NATIVE": "0"},
    )
    tracked, frozen, scanned = map(int, out.stdout.split())
    assert tracked > 100_000
    assert frozen >= 100_000
    assert scanned < 5_000


def test_for_recipe_takes_the_recipes_vision_settings_and_timeout() -> None:
    from controller.configuration.recipe import load_recipe
    from controller.vision.pipeline import VisionSettings

    recipe = load_recipe(CALIB.parents[1] / "recipes" / "potato.yaml")
    w = VisionWorker.for_recipe(CALIB, recipe, max_pending=1)
    try:
        assert w.timeout_s == recipe.vision.timeout_s
    finally:
        w.close()
    st = VisionSettings.from_recipe(recipe)
    assert st.max_object_length_mm == recipe.product_size.length_mm[1] + 20.0
    assert st.l_offset_mm == recipe.treatment.l_offset_mm
    assert {c: st.treatment_of(c) for c in recipe.defects} == {
        c: recipe.treatment_of(c) for c in recipe.defects
    }
