"""``controller vision train``: train a defect classifier from labelled bundles.

Usage::

    controller vision train --out config/models/potato_svm.skops [--classifier svm|knn]
        [--recipe potato] [--objects 300] [--seed 1000] [--dataset FILE.npz]
        [--nominal] [--bundles DIR --labels FILE [--calib FILE]]
        [--base MODEL --base-sha256 HEX]

Synthetic scenes come from ``sim_hw.scene`` with seeds ``seed``... (development
seeds: from 1000 up; the benchmarks refuse them), their appearance randomised
(domain randomisation: skin, defects, gloss, lights, sensor, half of them through
monochrome cameras; ``--nominal``: the nominal colour scene only); the renderer's
ground truth labels each candidate region (``none`` for skin). ``--bundles DIR
--labels FILE`` adds captured bundles labelled in a per-object JSON or COCO polygons
(:mod:`harness.labels`); with ``--objects 0`` they are the only data. ``--dataset``
caches the synthetic features: when the file exists it is read instead of rendering,
so the SVM and the KNN can be trained from one pass; given more than once, the
existing files are read and joined (feature sets of several seeds).

``--base MODEL --base-sha256 HEX`` keeps the classifiers of an existing (pinned) model
file for the views it has and trains the other views only (a classifier tuned for one
view stays as it was); the model card names the base and the views kept.

One classifier per view (colour / mono cameras, with / without the relief exposure)
that has data. Writes the skops model, ``<out>.sha256`` (the digest a recipe pins)
and ``<out>.json`` (the model card: what it was trained on, per view and class), and
prints the digest. Exit codes: 0 written, 1 too little data or bad input (the
message says which).
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--classifier", choices=("svm", "knn"), default="svm")
    parser.add_argument("--recipe", default="potato")
    parser.add_argument("--objects", type=int, default=300, help="synthetic scenes (0: none)")
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument(
        "--dataset", type=Path, action="append", default=None, help="feature cache (.npz)"
    )
    parser.add_argument("--base", type=Path, default=None, help="model file whose views are kept")
    parser.add_argument("--base-sha256", default="", help="pinned digest of --base")
    parser.add_argument(
        "--nominal", action="store_true", help="synthetic scenes without randomisation"
    )
    parser.add_argument("--bundles", type=Path, default=None, help="folder of labelled bundles")
    parser.add_argument("--labels", type=Path, default=None, help="labels file (JSON or COCO)")
    parser.add_argument(
        "--calib",
        type=Path,
        default=None,
        help="calibration of the captured bundles (default the cell's sim rig)",
    )


def run(args: argparse.Namespace) -> int:
    from controller.vision.classifier import save_classifier
    from controller.vision.defects import FEATURE_NAMES
    from controller.vision.pipeline import REPO_ROOT
    from harness.training import Dataset, fit_model

    if (args.bundles is None) != (args.labels is None):
        print("train: --bundles and --labels go together", file=sys.stderr)
        return 1
    parts: list[Dataset] = []
    card: dict[str, Any] = {"recipe": args.recipe, "trained_on": {}}
    if args.objects > 0:
        synth, meta = _synthetic(args)
        parts.append(synth)
        card["trained_on"]["synthetic"] = meta
    if args.bundles is not None:
        from drivers.cameras.bundle import BundleError
        from drivers.cameras.model import CalibrationError
        from harness.labels import LabelError, capture_dataset

        calib = args.calib or REPO_ROOT / "config" / "calibration" / "sim_rig.yaml"
        try:
            cap, summary = capture_dataset(args.bundles, args.labels, calib, args.recipe)
        except (LabelError, BundleError, CalibrationError) as exc:
            print(f"train: {exc}", file=sys.stderr)
            return 1
        parts.append(cap)
        card["trained_on"]["captures"] = {
            **summary,
            "samples": len(cap.labels),
            "per_class": dict(collections.Counter(cap.labels)),
        }
    if not parts:
        print("train: no data (--objects 0 and no --bundles)", file=sys.stderr)
        return 1
    ds = Dataset(
        np.concatenate([p.features for p in parts], axis=0),
        [y for p in parts for y in p.labels],
        sum(p.objects for p in parts),
        args.seed,
        [v for p in parts for v in p.views],
    )
    if ds.features.shape[0] < 10 or len(set(ds.labels)) < 2:
        print(
            f"train: only {ds.features.shape[0]} samples of {len(set(ds.labels))} classes",
            file=sys.stderr,
        )
        return 1
    base: dict[str, Any] = {}
    if getattr(args, "base", None) is not None:
        from controller.vision.classifier import VIEW_KEYS, ClassifierError, load_classifier

        try:
            loaded = load_classifier(args.base, args.base_sha256)
        except ClassifierError as exc:
            print(f"train: {exc}", file=sys.stderr)
            return 1
        base = dict(loaded) if isinstance(loaded, dict) else {VIEW_KEYS[0]: loaded}
        keep = set(base)
        ds = Dataset(
            ds.features[[v not in keep for v in ds.views]],
            [y for y, v in zip(ds.labels, ds.views, strict=True) if v not in keep],
            ds.objects,
            ds.seed,
            [v for v in ds.views if v not in keep],
        )
        card["base"] = {
            "file": str(args.base),
            "sha256": args.base_sha256,
            "views_kept": sorted(keep),
        }
    model = {**fit_model(args.classifier, ds), **base}
    if not model:
        print("train: no view has samples of two classes", file=sys.stderr)
        return 1
    digest = save_classifier(model, args.out)
    views: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
    for v, y in zip(ds.views, ds.labels, strict=True):
        views[v][y] += 1
    card.update(
        {
            "classifier": args.classifier,
            "samples": int(ds.features.shape[0]),
            "per_class": dict(collections.Counter(ds.labels)),
            "views": {k: dict(views[k]) for k in model if k not in base},
            "features": list(FEATURE_NAMES),
            "held_out": {},
            "sha256": digest,
        }
    )
    Path(str(args.out) + ".json").write_text(json.dumps(card, indent=2) + "\n")
    print(f"{args.out}: sha256 {digest}")
    print(json.dumps(card["views"]))
    return 0


def _synthetic(args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    from harness.training import Dataset, render_dataset

    meta = {
        "objects": args.objects,
        "seeds": f"development {args.seed}",
        "appearance": "nominal colour"
        if args.nominal
        else "domain randomisation (harness.training.training_look): half mono, "
        "two in five nominal, the rest sim_hw.scene.appearance.random_appearance",
    }
    files = list(args.dataset or [])
    have = [f for f in files if f.is_file()]
    if have:
        parts, metas = [], []
        for f in have:
            data = np.load(f, allow_pickle=False)
            parts.append(
                Dataset(
                    np.asarray(data["features"], dtype=np.float64),
                    [str(v) for v in data["labels"]],
                    args.objects,
                    args.seed,
                    [str(v) for v in data["views"]],
                )
            )
            metas.append({"file": f.name, **json.loads(str(data["meta"]))})
        ds = Dataset(
            np.concatenate([p.features for p in parts], axis=0),
            [y for p in parts for y in p.labels],
            sum(int(m.get("objects", 0)) for m in metas),
            args.seed,
            [v for p in parts for v in p.views],
        )
        seeds = ", ".join(str(m.get("seed", "?")) for m in metas)
        meta = {**meta, "objects": ds.objects, "seeds": f"development {seeds}", "datasets": metas}
        return ds, meta
    from sim_hw.scene import CameraRig

    ds = render_dataset(
        args.recipe, args.objects, args.seed, CameraRig.default(), randomise=not args.nominal
    )
    if files:
        files[0].parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            files[0],
            features=ds.features,
            labels=np.array(ds.labels),
            views=np.array(ds.views),
            meta=np.array(json.dumps(meta)),
        )
    return ds, meta
