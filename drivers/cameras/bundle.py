"""Capture bundles: what one light-barrier trigger produced.

A bundle is a folder with ``cam0_pattern.png``, ``cam0_led.png``, ... ``cam3_led.png``,
optionally ``cam0_relief.png`` ... ``cam3_relief.png``, and ``meta.json``. Pattern
images (laser grid on, LEDs off) are 8-bit grey; LED images (the modules' LEDs and the
raking LED on, laser off) and relief images (the modules' LEDs only: the raking LED
off) are 8-bit BGR from a colour camera or 8-bit grey (Mono8) from a monochrome one;
one camera's LED and relief images are of one kind (:meth:`CaptureBundle.led_kind`).
All are ``width x height`` of the calibration (752 x 582 for the paper's cameras).
The ratio of an LED image to its relief image is the raking LED's
shading alone, the skin's colour cancelled (:mod:`controller.vision.defects`).

``meta.json``::

    {"object_id": 7, "recipe": "potato", "counts_per_mm": 20.0, "s0_counts": 123,
     "velocity_mm_s": 400.0,
     "pattern": {"counts": 2123, "t_s": 12.340},
     "led": {"counts": 2286, "t_s": 12.3604},
     "relief": {"counts": 2449, "t_s": 12.3808},
     "camera_count": 4}

``relief`` is there exactly when the relief images are.

``s0_counts`` is the encoder latched when the object's leading edge crossed the light
barrier; the exposure counts give the belt travel since, so a point ``p`` of the
object's belt frame B was at ``p + (counts - s0_counts) / counts_per_mm * X`` in the
machine frame M during that exposure.

Public API: :class:`CaptureBundle`, :class:`BundleMeta`, :func:`save_bundle`,
:func:`load_bundle`, :class:`BundleError`.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.units import counts_to_mm

IMAGE_SIZE = (752, 582)  # width, height in px
CAMERA_COUNT = 4
META_FILE = "meta.json"
MONO = "mono"
COLOUR = "colour"
CAMERA_KINDS = (COLOUR, MONO)
"""What a camera's LED images are: ``colour`` (BGR8) or ``mono`` (Mono8, grey)."""


class BundleError(Exception):
    """A capture bundle is incomplete or corrupt; the message names the file."""


@dataclass(frozen=True)
class BundleMeta:
    """Encoder and timing data of one capture (see the module docstring)."""

    object_id: int
    recipe: str
    counts_per_mm: float
    s0_counts: int
    pattern_counts: int
    led_counts: int
    pattern_t_s: float
    led_t_s: float
    velocity_mm_s: float
    camera_count: int = CAMERA_COUNT
    relief_counts: int | None = None
    relief_t_s: float | None = None

    @property
    def has_relief(self) -> bool:
        """Whether the bundle holds the relief exposure (raking LED off)."""
        return self.relief_counts is not None

    @property
    def relief_travel_mm(self) -> float:
        """Belt travel (mm) from the light-barrier latch to the relief exposure.

        Raises:
            BundleError: the bundle has no relief exposure.
        """
        if self.relief_counts is None:
            raise BundleError("meta.json: no relief exposure in this bundle")
        return counts_to_mm(self.relief_counts - self.s0_counts, self.counts_per_mm)

    @property
    def pattern_travel_mm(self) -> float:
        """Belt travel (mm) from the light-barrier latch to the pattern exposure."""
        return counts_to_mm(self.pattern_counts - self.s0_counts, self.counts_per_mm)

    @property
    def led_travel_mm(self) -> float:
        """Belt travel (mm) from the light-barrier latch to the LED exposure."""
        return counts_to_mm(self.led_counts - self.s0_counts, self.counts_per_mm)

    def to_json(self) -> dict[str, Any]:
        doc: dict[str, Any] = {
            "object_id": self.object_id,
            "recipe": self.recipe,
            "counts_per_mm": self.counts_per_mm,
            "s0_counts": self.s0_counts,
            "velocity_mm_s": self.velocity_mm_s,
            "pattern": {"counts": self.pattern_counts, "t_s": self.pattern_t_s},
            "led": {"counts": self.led_counts, "t_s": self.led_t_s},
            "camera_count": self.camera_count,
        }
        if self.relief_counts is not None:
            doc["relief"] = {"counts": self.relief_counts, "t_s": self.relief_t_s}
        return doc

    @classmethod
    def from_json(cls, data: Any, source: str = META_FILE) -> BundleMeta:
        """Parse meta.json content.

        Raises:
            BundleError: a field is missing or has a bad value (named).
        """
        if not isinstance(data, dict):
            raise BundleError(f"{source}: top level must be an object")

        def get(path: str, kind: type) -> Any:
            node: Any = data
            for part in path.split("."):
                if not isinstance(node, dict) or part not in node:
                    raise BundleError(f"{source}: field {path} missing")
                node = node[part]
            if kind is float and isinstance(node, int) and not isinstance(node, bool):
                node = float(node)
            if not isinstance(node, kind) or isinstance(node, bool):
                raise BundleError(f"{source}: field {path} = {node!r}: must be {kind.__name__}")
            return node

        cpm = get("counts_per_mm", float)
        if not math.isfinite(cpm) or cpm <= 0:
            raise BundleError(f"{source}: field counts_per_mm = {cpm}: must be > 0")
        vel = get("velocity_mm_s", float)
        if not math.isfinite(vel):
            raise BundleError(f"{source}: field velocity_mm_s = {vel}: must be finite")
        cams = data.get("camera_count", CAMERA_COUNT)
        if not isinstance(cams, int) or cams < 1:
            raise BundleError(f"{source}: field camera_count = {cams!r}: must be an int >= 1")
        meta = cls(
            object_id=get("object_id", int),
            recipe=get("recipe", str),
            counts_per_mm=cpm,
            s0_counts=get("s0_counts", int),
            pattern_counts=get("pattern.counts", int),
            led_counts=get("led.counts", int),
            pattern_t_s=get("pattern.t_s", float),
            led_t_s=get("led.t_s", float),
            velocity_mm_s=vel,
            camera_count=cams,
            relief_counts=get("relief.counts", int) if "relief" in data else None,
            relief_t_s=get("relief.t_s", float) if "relief" in data else None,
        )
        if meta.pattern_counts < meta.s0_counts:
            raise BundleError(
                f"{source}: pattern.counts = {meta.pattern_counts} is before s0_counts = "
                f"{meta.s0_counts}"
            )
        return meta


@dataclass(frozen=True)
class CaptureBundle:
    """Images of one trigger plus their meta data.

    Attributes:
        meta: encoder counts and times (see :class:`BundleMeta`).
        pattern: per camera the grey laser-grid image (H, W) uint8.
        led: per camera the LED image, BGR (H, W, 3) or grey (H, W) uint8.
        relief: per camera the relief image (raking LED off), of the same kind as its
            LED image; empty when the bundle has no relief exposure.
    """

    meta: BundleMeta
    pattern: tuple[NDArray[np.uint8], ...]
    led: tuple[NDArray[np.uint8], ...]
    relief: tuple[NDArray[np.uint8], ...] = ()

    def led_kind(self, cam: int) -> str:
        """``mono`` when camera ``cam``'s LED image is grey (H, W), else ``colour``."""
        return MONO if self.led[cam].ndim == 2 else COLOUR

    def validate(self, size: tuple[int, int] = IMAGE_SIZE) -> None:
        """Check image count, dtype and size.

        Raises:
            BundleError: naming the camera and the problem.
        """
        n = self.meta.camera_count
        if len(self.pattern) != n or len(self.led) != n:
            raise BundleError(
                f"bundle has {len(self.pattern)} pattern and {len(self.led)} LED images, "
                f"meta says {n} cameras"
            )
        want_relief = n if self.meta.has_relief else 0
        if len(self.relief) != want_relief:
            raise BundleError(
                f"bundle has {len(self.relief)} relief images, meta says "
                + (f"{n} cameras with a relief exposure" if want_relief else "no relief exposure")
            )
        w, h = size
        for i in range(n):
            ch_led = 1 if self.led[i].ndim == 2 else 3
            views = [("pattern", self.pattern[i], 1), ("led", self.led[i], ch_led)]
            if want_relief:
                views.append(("relief", self.relief[i], ch_led))
            for kind, img, ch in views:
                name = f"cam{i}_{kind}.png"
                if img.dtype != np.uint8:
                    raise BundleError(f"{name}: dtype {img.dtype}, expected uint8")
                want = (h, w) if ch == 1 else (h, w, 3)
                if img.shape != want:
                    like = f" (as cam{i}_led.png)" if kind == "relief" else ""
                    raise BundleError(f"{name}: shape {img.shape}, expected {want}{like}")


def save_bundle(bundle: CaptureBundle, folder: str | Path) -> Path:
    """Write a bundle folder (created if needed); returns its path."""
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    for i, (pat, led) in enumerate(zip(bundle.pattern, bundle.led, strict=True)):
        views = [(f"cam{i}_pattern.png", pat), (f"cam{i}_led.png", led)]
        if bundle.relief:
            views.append((f"cam{i}_relief.png", bundle.relief[i]))
        for name, img in views:
            if not cv2.imwrite(str(d / name), img, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
                raise BundleError(f"{d / name}: cannot write")
    (d / META_FILE).write_text(json.dumps(bundle.meta.to_json(), indent=2) + "\n")
    return d


def load_bundle(folder: str | Path, size: tuple[int, int] = IMAGE_SIZE) -> CaptureBundle:
    """Read and validate a bundle folder.

    Raises:
        BundleError: the folder, meta.json or an image is missing, unreadable, or of
            the wrong size; the message names the file and the problem.
    """
    d = Path(folder)
    if not d.is_dir():
        raise BundleError(f"{d}: bundle folder not found")
    meta_path = d / META_FILE
    if not meta_path.is_file():
        raise BundleError(f"{meta_path}: missing")
    try:
        data = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{meta_path}: not valid JSON ({exc})") from exc
    meta = BundleMeta.from_json(data, str(meta_path))
    pats: list[NDArray[np.uint8]] = []
    leds: list[NDArray[np.uint8]] = []
    reliefs: list[NDArray[np.uint8]] = []
    # LED and relief images as stored: grey PNGs (a monochrome camera's) stay grey.
    kinds = [("pattern", cv2.IMREAD_GRAYSCALE, pats), ("led", cv2.IMREAD_UNCHANGED, leds)]
    if meta.has_relief:
        kinds.append(("relief", cv2.IMREAD_UNCHANGED, reliefs))
    for i in range(meta.camera_count):
        for kind, flag, out in kinds:
            p = d / f"cam{i}_{kind}.png"
            if not p.is_file():
                raise BundleError(f"{p}: missing (camera {i} {kind} image)")
            img = cv2.imread(str(p), flag)
            if img is None:
                raise BundleError(f"{p}: unreadable PNG")
            if img.dtype != np.uint8:
                raise BundleError(f"{p}: {img.dtype} pixels, expected 8 bit")
            if img.ndim == 3 and img.shape[2] == 4:
                img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
            elif img.ndim == 3 and img.shape[2] != 3:
                raise BundleError(f"{p}: {img.shape[2]} channels, expected 1 or 3")
            out.append(np.asarray(img, dtype=np.uint8))
    bundle = CaptureBundle(meta, tuple(pats), tuple(leds), tuple(reliefs))
    try:
        bundle.validate(size)
    except BundleError as exc:
        raise BundleError(f"{d}/{exc}") from exc
    return bundle


def meta_dict(meta: BundleMeta) -> dict[str, Any]:
    """Flat dict of the meta fields (for reports)."""
    return asdict(meta)
