"""``controller vision train``: train a defect classifier from rendered, labelled bundles.

Usage::

    controller vision train --out config/models/potato_svm.skops [--classifier svm|knn]
        [--recipe potato] [--objects 300] [--seed 1000] [--dataset FILE.npz]

Scenes come from ``sim_hw.scene`` with seeds ``seed``...; the renderer's ground truth
labels each candidate region (``none`` for skin). Use seeds from 1000 up (the
benchmark refuses them). ``--dataset`` caches the features: when the file exists it
is read instead of rendering, so the SVM and the KNN can be trained from one pass.
Writes the skops model, ``<out>.sha256`` (the digest a recipe pins) and ``<out>.json``
(training data summary), and prints the digest.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--classifier", choices=("svm", "knn"), default="svm")
    parser.add_argument("--recipe", default="potato")
    parser.add_argument("--objects", type=int, default=300)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--dataset", type=Path, default=None, help="feature cache (.npz)")


def run(args: argparse.Namespace) -> int:
    from controller.vision.classifier import make_classifier, save_classifier
    from controller.vision.defects import FEATURE_NAMES

    if args.dataset is not None and args.dataset.is_file():
        data = np.load(args.dataset, allow_pickle=False)
        x = np.asarray(data["features"], dtype=np.float64)
        y = [str(v) for v in data["labels"]]
        meta = json.loads(str(data["meta"]))
    else:
        from harness.training import render_dataset
        from sim_hw.scene import CameraRig

        ds = render_dataset(args.recipe, args.objects, args.seed, CameraRig.default())
        x, y = ds.features, ds.labels
        meta = {"recipe": args.recipe, "objects": args.objects, "seed": args.seed}
        if args.dataset is not None:
            args.dataset.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(
                args.dataset, features=x, labels=np.array(y), meta=np.array(json.dumps(meta))
            )
    if x.shape[0] < 10 or len(set(y)) < 2:
        print(f"train: only {x.shape[0]} samples of {len(set(y))} classes", file=sys.stderr)
        return 1
    model = make_classifier(args.classifier)
    model.fit(x, y)
    digest = save_classifier(model, args.out)
    summary = {
        **meta,
        "classifier": args.classifier,
        "samples": int(x.shape[0]),
        "per_class": dict(collections.Counter(y)),
        "features": list(FEATURE_NAMES),
        "sha256": digest,
    }
    Path(str(args.out) + ".json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"{args.out}: sha256 {digest}")
    print(json.dumps(summary["per_class"]))
    return 0
