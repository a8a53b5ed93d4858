"""Corrupt capture bundles: the loader gives a bundle or a BundleError, never another
exception; the vision worker reports a corrupt bundle's object uninspected.

Bundles here are small (64 x 48 px) so that hypothesis can write hundreds of them;
the loader takes the expected size as an argument.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.cameras.bundle import (
    META_FILE,
    BundleError,
    BundleMeta,
    CaptureBundle,
    load_bundle,
    save_bundle,
)

ROOT = Path(__file__).resolve().parents[2]
SIZE = (64, 48)  # width, height
CAMERAS = 2
META = BundleMeta(
    object_id=7,
    recipe="potato",
    counts_per_mm=100.0,
    s0_counts=1000,
    pattern_counts=6000,
    led_counts=7000,
    pattern_t_s=0.1,
    led_t_s=0.12,
    velocity_mm_s=500.0,
    camera_count=CAMERAS,
)
FIELDS = [
    "object_id",
    "recipe",
    "counts_per_mm",
    "s0_counts",
    "velocity_mm_s",
    "pattern",
    "pattern.counts",
    "pattern.t_s",
    "led",
    "led.counts",
    "led.t_s",
    "camera_count",
]
IMAGES = [f"cam{i}_{k}.png" for i in range(CAMERAS) for k in ("pattern", "led")]


def good_bundle(folder: Path) -> Path:
    rng = np.random.default_rng(3)
    w, h = SIZE
    pats = tuple(rng.integers(0, 256, (h, w), dtype=np.uint8) for _ in range(CAMERAS))
    leds = tuple(rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(CAMERAS))
    return save_bundle(CaptureBundle(META, pats, leds), folder)


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner),
    max_leaves=6,
)


@st.composite
def meta_mutation(draw: st.DrawFn) -> Any:
    kind = draw(st.sampled_from(["set", "delete", "bytes", "document"]))
    if kind == "bytes":
        return ("bytes", draw(st.binary(max_size=64)))
    if kind == "document":
        return ("document", draw(json_values))
    return (kind, draw(st.sampled_from(FIELDS)), draw(json_values))


@st.composite
def image_mutation(draw: st.DrawFn) -> Any:
    name = draw(st.sampled_from(IMAGES))
    kind = draw(st.sampled_from(["delete", "truncate", "flip", "garbage", "size", "deep"]))
    return (kind, name, draw(st.integers(0, 10_000)), draw(st.binary(min_size=1, max_size=32)))


def mutate_meta(folder: Path, m: Any) -> None:
    path = folder / META_FILE
    if m[0] == "bytes":
        path.write_bytes(m[1])
        return
    if m[0] == "document":
        path.write_text(json.dumps(m[1]))
        return
    data = json.loads(path.read_text())
    *parents, last = m[1].split(".")
    node = data
    for p in parents:
        node = node[p]
    if m[0] == "delete":
        node.pop(last, None)
    else:
        node[last] = m[2]
    path.write_text(json.dumps(data))


def mutate_image(folder: Path, m: Any) -> None:
    kind, name, n, junk = m
    path = folder / name
    raw = path.read_bytes() or b"\0"
    if kind == "delete":
        path.unlink()
    elif kind == "truncate":
        path.write_bytes(raw[: n % len(raw)])
    elif kind == "flip":
        b = bytearray(raw)
        for k, x in enumerate(junk):
            b[(n + 37 * k) % len(b)] ^= x or 0xFF
        path.write_bytes(bytes(b))
    elif kind == "garbage":
        path.write_bytes(junk)
    elif kind == "size":
        w, h = SIZE
        cv2.imwrite(str(path), np.zeros((h + 1 + n % 5, w, 3), np.uint8))
    else:  # 16-bit samples
        w, h = SIZE
        cv2.imwrite(str(path), np.full((h, w), n, np.uint16))


@pytest.fixture(scope="module")
def template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return good_bundle(tmp_path_factory.mktemp("bundle") / "good")


def test_the_template_bundle_loads(template: Path) -> None:
    b = load_bundle(template, SIZE)
    assert b.meta == META


@settings(
    max_examples=250,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(
    metas=st.lists(meta_mutation(), max_size=2),
    images=st.lists(image_mutation(), max_size=3),
)
def test_corrupt_bundle_loads_or_raises_bundle_error(
    template: Path, tmp_path: Path, metas: list[Any], images: list[Any]
) -> None:
    folder = tmp_path / "b"
    shutil.rmtree(folder, ignore_errors=True)
    shutil.copytree(template, folder)
    for m in metas:
        # An earlier mutation may already have broken the document.
        with contextlib.suppress(
            KeyError, TypeError, json.JSONDecodeError, UnicodeDecodeError, AttributeError
        ):
            mutate_meta(folder, m)
    for m in images:
        if (folder / m[1]).exists():
            mutate_image(folder, m)
    try:
        b = load_bundle(folder, SIZE)
    except BundleError as exc:
        assert str(exc)  # names the file and the problem
        return
    b.validate(SIZE)  # what loads is a valid bundle
    assert b.meta.camera_count == len(b.pattern) == len(b.led)


def test_vision_worker_reports_corrupt_bundles_uninspected(tmp_path: Path) -> None:
    worker_mod = pytest.importorskip("controller.vision.worker")
    pipeline = pytest.importorskip("controller.vision.pipeline")
    calib = ROOT / "config" / "calibration" / "sim_rig.yaml"
    if not calib.is_file():
        pytest.skip(f"{calib} missing")
    folders = []
    for k, m in enumerate(
        [
            ("bytes", b"{not json"),
            ("delete", "led.counts", None),
            ("set", "counts_per_mm", -1.0),
        ]
    ):
        f = good_bundle(tmp_path / f"b{k}")
        mutate_meta(f, m)
        folders.append(f)
    broken = good_bundle(tmp_path / "png")
    mutate_image(broken, ("truncate", "cam1_led.png", 40, b"x"))
    folders.append(broken)
    settings = getattr(pipeline, "default_settings", pipeline.VisionSettings)()
    with worker_mod.VisionWorker(calib, settings, timeout_s=60.0, kill_after_s=60.0) as w:
        for oid, f in enumerate(folders, start=1):
            assert w.submit(oid, f)
        got: dict[int, Any] = {}
        deadline = time.monotonic() + 90.0  # a bound on the test, not a timing check
        while len(got) < len(folders) and time.monotonic() < deadline:
            for res in w.poll():
                got[res.object_id] = res
            if w.error:
                pytest.skip(f"vision worker cannot start here: {w.error}")
            time.sleep(0.05)
    assert sorted(got) == [1, 2, 3, 4]
    for res in got.values():
        assert str(res.status) == "uninspected"
        assert res.reason.startswith("bad bundle:"), res.reason
