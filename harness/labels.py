"""Labelled capture bundles (real or saved in production) as training data.

Bundles saved by the cell (``cellctl bundles on``) are folders (``drivers.cameras.
bundle``); a labels file says which defects each holds, in one of two formats:

* **per-object JSON** (``"format": "cell-controller-labels/1"``)::

      {"format": "cell-controller-labels/1",
       "objects": {
         "obj_000123": {"defects": [
            {"class": "dark_spot", "centre_mm": [-40.2, 3.1, 41.0], "radius_mm": 4.5}]},
         "obj_000124": {"defects": []}}}

  keys are bundle folder names (relative to ``--bundles``); ``centre_mm`` is the
  defect's centre on the surface in the object's belt frame B (mm, as ``vision
  inspect`` prints centroids), ``radius_mm`` its radius. ``"defects": []`` marks an
  object without defects. A candidate region is labelled with the class of the defect
  whose centre lies within its radius + 2 mm of the region's centroid (or, for bumps,
  of its response peak), else ``none``.

* **COCO JSON** (polygons per camera image, as annotation tools export them)::

      {"images": [{"id": 1, "file_name": "obj_000123/cam0_led.png"}, ...],
       "categories": [{"id": 1, "name": "dark_spot"}, ...],
       "annotations": [{"image_id": 1, "category_id": 1,
                        "segmentation": [[x0, y0, x1, y1, ...]]}, ...]}

  ``file_name`` is ``<bundle folder>/cam<i>_led.png`` (the LED image of a module's
  left camera, pixels of that image); every listed image's bundle is labelled, an
  image without annotations is skin only. A candidate region is labelled with the
  category of the polygon (of its module's left camera) that its centroid, moved to
  where it was at the LED exposure and projected into that image, lies in, else
  ``none``.

Public API: :func:`load_labels` -> {bundle name: :class:`ObjectLabels`},
:func:`capture_dataset`, :class:`LabelError`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from controller.vision.classifier import NONE_CLASS, view_key
from controller.vision.defects import FEATURE_NAMES, Candidate
from controller.vision.pipeline import VisionPipeline
from drivers.cameras.bundle import BundleError, load_bundle
from drivers.cameras.model import Calibration
from harness.training import MATCH_SLACK_MM, Dataset, settings_for, two_exposure

LABELS_FORMAT = "cell-controller-labels/1"
CLASSES = ("dark_spot", "greening", "dent", "bump")


class LabelError(Exception):
    """A labels file is unreadable or malformed; the message names the file and entry."""


@dataclass
class ObjectLabels:
    """One bundle's labels: defects in B (per-object JSON) or polygons per camera."""

    defects: list[tuple[str, NDArray[np.float64], float]] = field(default_factory=list)
    polygons: dict[int, list[tuple[str, NDArray[np.float32]]]] = field(default_factory=dict)
    coco: bool = False


def load_labels(path: str | Path) -> dict[str, ObjectLabels]:
    """The labels of a file in either format (see the module docstring).

    Raises:
        LabelError: naming the file and what is wrong.
    """
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LabelError(f"{p}: not readable JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise LabelError(f"{p}: top level must be an object")
    if "images" in doc and "annotations" in doc:
        return _coco(doc, p)
    if doc.get("format") != LABELS_FORMAT or not isinstance(doc.get("objects"), dict):
        raise LabelError(
            f"{p}: neither COCO (images, annotations) nor {LABELS_FORMAT} (format, objects)"
        )
    out: dict[str, ObjectLabels] = {}
    for name, obj in doc["objects"].items():
        where = f"{p}: objects.{name}"
        if not isinstance(obj, dict) or not isinstance(obj.get("defects"), list):
            raise LabelError(f"{where}: must be an object with a defects list")
        lab = ObjectLabels()
        for k, d in enumerate(obj["defects"]):
            at = f"{where}.defects[{k}]"
            if not isinstance(d, dict):
                raise LabelError(f"{at}: must be an object")
            cls = d.get("class")
            if cls not in CLASSES:
                raise LabelError(f"{at}.class = {cls!r}: must be one of {', '.join(CLASSES)}")
            c = d.get("centre_mm")
            if not (
                isinstance(c, list)
                and len(c) == 3
                and all(isinstance(v, (int, float)) and math.isfinite(v) for v in c)
            ):
                raise LabelError(f"{at}.centre_mm = {c!r}: must be 3 finite numbers (B, mm)")
            r = d.get("radius_mm")
            if not isinstance(r, (int, float)) or not (0 < r < 100):
                raise LabelError(f"{at}.radius_mm = {r!r}: must be a number in (0, 100)")
            lab.defects.append((str(cls), np.asarray(c, np.float64), float(r)))
        out[str(name)] = lab
    return out


def _coco(doc: dict[str, Any], p: Path) -> dict[str, ObjectLabels]:
    cats: dict[int, str] = {}
    for c in doc.get("categories", []):
        name = c.get("name") if isinstance(c, dict) else None
        if name not in CLASSES:
            raise LabelError(f"{p}: categories: {name!r} is not one of {', '.join(CLASSES)}")
        cats[int(c["id"])] = str(name)
    images: dict[int, tuple[str, int]] = {}
    out: dict[str, ObjectLabels] = {}
    for im in doc["images"]:
        fn = str(im.get("file_name", "")) if isinstance(im, dict) else ""
        folder, _, base = fn.rpartition("/")
        if not folder or not (base.startswith("cam") and base.endswith("_led.png")):
            raise LabelError(f"{p}: images: file_name {fn!r} must be BUNDLE/cam<i>_led.png")
        try:
            cam = int(base[3:-8])
        except ValueError:
            raise LabelError(f"{p}: images: file_name {fn!r}: no camera number") from None
        images[int(im["id"])] = (folder, cam)
        out.setdefault(folder, ObjectLabels(coco=True)).polygons.setdefault(cam, [])
    for k, a in enumerate(doc["annotations"]):
        at = f"{p}: annotations[{k}]"
        if not isinstance(a, dict) or a.get("image_id") not in images:
            raise LabelError(f"{at}: image_id not among the images")
        if a.get("category_id") not in cats:
            raise LabelError(f"{at}: category_id {a.get('category_id')!r} not among categories")
        folder, cam = images[a["image_id"]]
        seg = a.get("segmentation")
        if not isinstance(seg, list) or not seg:
            raise LabelError(f"{at}: segmentation must be a list of polygons")
        for poly in seg:
            if not isinstance(poly, list) or len(poly) < 6 or len(poly) % 2:
                raise LabelError(f"{at}: a polygon needs at least 3 x, y pairs")
            pts = np.asarray(poly, np.float32).reshape(-1, 2)
            out[folder].polygons[cam].append((cats[a["category_id"]], pts))
    return out


def label_captured(
    cands: list[Candidate], lab: ObjectLabels, pipe: VisionPipeline, led_travel_mm: float
) -> list[str]:
    """The class of each candidate by the object's labels (see the module docstring)."""
    out = []
    for c in cands:
        best = NONE_CLASS
        if lab.coco:
            mod = pipe.calibration.modules[c.module]
            cam = pipe.calibration.cameras[mod.left]
            for p in (c.centroid_b, c.peak_b):
                if p is None or best != NONE_CLASS:
                    continue
                q = np.asarray(p, np.float64) + np.array([led_travel_mm, 0.0, 0.0])
                uv = cam.project(q[None, :])[0]
                for cls, poly in lab.polygons.get(mod.left, []):
                    inside = cv2.pointPolygonTest(poly, (float(uv[0]), float(uv[1])), False)
                    if inside >= 0:
                        best = cls
                        break
        else:
            dist_best = math.inf
            for p in (c.centroid_b, c.peak_b):
                if p is None:
                    continue
                for cls, centre, r in lab.defects:
                    dist = float(np.linalg.norm(np.asarray(p) - centre))
                    if dist <= r + MATCH_SLACK_MM and dist < dist_best:
                        best, dist_best = cls, dist
                if best != NONE_CLASS:
                    break
        out.append(best)
    return out


def capture_dataset(
    bundles_dir: str | Path, labels_file: str | Path, calibration: str | Path, recipe: str
) -> tuple[Dataset, dict[str, Any]]:
    """Features and labels of every labelled bundle under ``bundles_dir`` (each
    analysed with its relief exposure and, where it has one, without), and a summary
    for the model card.

    Raises:
        LabelError: the labels file is bad, or names a bundle that is not there.
        BundleError: a labelled bundle is unreadable (named).
    """
    labels = load_labels(labels_file)
    calib = Calibration.load(calibration)
    root = Path(bundles_dir)
    pipes: dict[str, VisionPipeline] = {}
    feats: list[NDArray[np.float64]] = []
    ys: list[str] = []
    views: list[str] = []
    skipped: list[str] = []
    for name, lab in sorted(labels.items()):
        folder = root / name
        if not folder.is_dir():
            raise LabelError(f"{labels_file}: bundle {name!r} not found under {root}")
        bundle = load_bundle(folder, calib.cameras[0].size)
        kind = bundle.led_kind(calib.modules[0].left)
        if kind not in pipes:
            from dataclasses import replace

            st = replace(settings_for(recipe), camera_kinds=(kind,) * len(calib.modules))
            pipes[kind] = VisionPipeline(calib, st, None, load_model=False)
        pipe = pipes[kind]
        variants = [(bundle, bundle.meta.has_relief)]
        if bundle.meta.has_relief:
            variants.append((two_exposure(bundle), False))
        for b, relief in variants:
            try:
                an = pipe.analyse(b)
            except (ValueError, BundleError) as exc:
                skipped.append(f"{name}: {exc}")
                break
            feats += [c.features for c in an.candidates]
            ys += label_captured(an.candidates, lab, pipe, b.meta.led_travel_mm)
            views += [view_key(kind, relief)] * len(an.candidates)
    x = np.stack(feats) if feats else np.zeros((0, len(FEATURE_NAMES)))
    summary = {
        "bundles_dir": str(root),
        "labels_file": str(labels_file),
        "labelled_bundles": len(labels),
        "skipped": skipped,
    }
    return Dataset(x, ys, len(labels), -1, views), summary
