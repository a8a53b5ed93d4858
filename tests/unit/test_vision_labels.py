"""Training from labelled captures: the per-object JSON and COCO polygon formats, and
``controller vision train --bundles DIR --labels FILE``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from controller.vision.classifier import load_classifier, view_key
from drivers.cameras.bundle import save_bundle
from harness.labels import LABELS_FORMAT, LabelError, capture_dataset, load_labels
from harness.train_cli import run as train
from harness.training import TRAINING_MIX, scenes
from sim_hw.scene import CameraRig, GroundTruth

ROOT = Path(__file__).resolve().parents[2]
CALIB = ROOT / "config" / "calibration" / "sim_rig.yaml"


@pytest.fixture(scope="module")
def captured(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[GroundTruth]]:
    root = tmp_path_factory.mktemp("captures")
    rig = CameraRig.default()
    truths = []
    for i, (_, bundle, gt) in enumerate(scenes("potato", 6, 321, rig, TRAINING_MIX)):
        save_bundle(bundle, root / f"obj_{i:03d}")
        truths.append(gt)
    return root, truths


def _object_json(truths: list[GroundTruth]) -> dict[str, object]:
    return {
        "format": LABELS_FORMAT,
        "objects": {
            f"obj_{i:03d}": {
                "defects": [
                    {
                        "class": d.defect_class,
                        "centre_mm": list(d.centre_b),
                        "radius_mm": d.radius_mm,
                    }
                    for d in gt.defects
                ]
            }
            for i, gt in enumerate(truths)
        },
    }


def _coco(truths: list[GroundTruth]) -> dict[str, object]:
    """Each true defect's disc outline projected into the module's left LED images, as
    an annotation tool would export a polygon drawn around it."""
    rig = CameraRig.default()
    cats = {"dark_spot": 1, "greening": 2, "dent": 3, "bump": 4}
    images, anns = [], []
    for i, gt in enumerate(truths):
        for mod in rig.calibration.modules:
            img_id = len(images) + 1
            images.append({"id": img_id, "file_name": f"obj_{i:03d}/cam{mod.left}_led.png"})
            cam = rig.calibration.cameras[mod.left]
            for d in gt.defects:
                c, n = np.asarray(d.centre_b), np.asarray(d.normal_b)
                a = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
                a /= np.linalg.norm(a)
                b = np.cross(n, a)
                t = np.linspace(0, 2 * np.pi, 16, endpoint=False)
                ring = c + d.radius_mm * (np.cos(t)[:, None] * a + np.sin(t)[:, None] * b)
                ring[:, 0] += gt.led_travel_mm
                uv = cam.project(ring)
                anns.append(
                    {
                        "image_id": img_id,
                        "category_id": cats[d.defect_class],
                        "segmentation": [[float(v) for v in uv[:, :2].reshape(-1)]],
                    }
                )
    return {
        "images": images,
        "annotations": anns,
        "categories": [{"id": v, "name": k} for k, v in cats.items()],
    }


@pytest.mark.parametrize("fmt", ["object_json", "coco"])
def test_labelled_captures_give_labelled_candidates(
    captured: tuple[Path, list[GroundTruth]], tmp_path: Path, fmt: str
) -> None:
    root, truths = captured
    doc = _object_json(truths) if fmt == "object_json" else _coco(truths)
    labels = tmp_path / "labels.json"
    labels.write_text(json.dumps(doc))
    ds, summary = capture_dataset(root, labels, CALIB, "potato")
    assert summary["labelled_bundles"] == 6 and not summary["skipped"]
    assert set(ds.views) == {view_key("colour", True), view_key("colour", False)}
    n_true = sum(len(gt.defects) for gt in truths)
    found = {y for y in ds.labels if y != "none"}
    assert n_true >= 6 and len(found) >= 3
    # Every true defect of the relief view is labelled on some candidate.
    relief = [y for y, v in zip(ds.labels, ds.views, strict=True) if v.endswith("/relief")]
    assert sum(y != "none" for y in relief) >= 0.8 * n_true


def test_train_from_captures_alone(
    captured: tuple[Path, list[GroundTruth]], tmp_path: Path
) -> None:
    root, truths = captured
    labels = tmp_path / "labels.json"
    labels.write_text(json.dumps(_object_json(truths)))
    out = tmp_path / "m.skops"
    args = argparse.Namespace(
        out=out,
        classifier="knn",
        recipe="potato",
        objects=0,
        seed=1000,
        dataset=None,
        nominal=False,
        bundles=root,
        labels=labels,
        calib=CALIB,
    )
    assert train(args) == 0
    card = json.loads(Path(str(out) + ".json").read_text())
    assert "synthetic" not in card["trained_on"]
    cap = card["trained_on"]["captures"]
    assert cap["labelled_bundles"] == 6 and cap["labels_file"] == str(labels)
    assert "colour/relief" in card["views"]
    sha = Path(str(out) + ".sha256").read_text().split()[0]
    model = load_classifier(out, sha)
    assert set(model) <= {"colour/relief", "colour/no_relief"}


def test_bad_labels_are_named(tmp_path: Path) -> None:
    p = tmp_path / "l.json"
    p.write_text(json.dumps({"format": LABELS_FORMAT, "objects": {"a": {"defects": [{}]}}}))
    with pytest.raises(LabelError, match=r"objects.a.defects\[0\].class"):
        load_labels(p)
    p.write_text(json.dumps({"images": [{"id": 1, "file_name": "x.png"}], "annotations": []}))
    with pytest.raises(LabelError, match=r"BUNDLE/cam<i>_led\.png"):
        load_labels(p)
    p.write_text("[")
    with pytest.raises(LabelError, match="not readable JSON"):
        load_labels(p)
