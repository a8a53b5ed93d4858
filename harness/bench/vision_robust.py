"""``controller bench vision-robust``: the vision pipeline on scenes whose look varies.

Renders seeded scenes with sim_hw's renderer (``sim_hw.scene``) under appearance
families (:mod:`sim_hw.scene.appearance`) and scores the pipeline against the
renderer's ground truth, family by family:

* ``nominal`` / ``nominal_mono``: the nominal scene through colour / monochrome cameras;
* one family per variant of each axis of :data:`sim_hw.scene.appearance.AXES` (skin
  albedo, texture, spot contrast, dents without bruise, gloss, LEDs, gain, noise,
  blur, gamma, white balance, mono), colour cameras unless the axis is ``mono``;
* ``randomised`` / ``randomised_mono``: every knob drawn as in training (other seeds);
* ``style2`` / ``style2_mono``: the second scene style (cellular skin, ragged spots;
  :func:`sim_hw.scene.appearance.second_style`), never seen in training;
* ``two_exposure``: nominal bundles without the relief exposure.

Per family: recall, precision and class accuracy of defects of diameter >= 3 mm (a
detection matches a true defect within its radius + 2 mm), centroid error p90 (B, mm),
the share of defect-free objects with no detection at all, uninspected objects, and the
CPU time of ``VisionPipeline.inspect`` per object on one core (p50 / p99; OpenCV and
BLAS single threaded; one run each, as it came).

Seeds: reporting (held-out) seeds only; the training seeds (1000 up) are refused.
Objects of family ``f`` come from seed ``seed`` for every family (the same objects
under each look), so families differ by appearance alone.

``--card`` writes the summary (seed, objects, per-family recall / precision / centroid
p90 / defect-free) into the model card (``<model>.json``) as ``held_out``.

Prints a table or one JSON document (``--json``); ``--out FILE`` also writes the JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

TARGETS = {
    "recall": 0.97,
    "precision": 0.95,
    "centroid_p90_mm": 1.5,
    "defect_free_clean": 0.95,
    "latency_p99_ms": 150.0,
}
FIRST_TRAINING_SEED = 1000


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--objects", type=int, default=20, help="objects per family")
    parser.add_argument("--seed", type=int, default=501, help="held-out seed (< 1000)")
    parser.add_argument("--recipe", default="potato")
    parser.add_argument("--classifier", choices=("svm", "knn"), default="svm")
    parser.add_argument(
        "--families", default="all", help="comma-separated family names (default all)"
    )
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    parser.add_argument("--card", action="store_true", help="write held_out into the model card")


def families() -> dict[str, Any]:
    """Family name -> (appearance for object i and its generator, mono, relief)."""
    from sim_hw.scene.appearance import AXES, NOMINAL, Appearance, random_appearance
    from sim_hw.scene.appearance import second_style as style2

    out: dict[str, Any] = {
        "nominal": (lambda i, r: NOMINAL, False, True),
        "nominal_mono": (lambda i, r: Appearance(mono=True), True, True),
        "two_exposure": (lambda i, r: NOMINAL, False, False),
    }
    for axis, variants in AXES.items():
        for k, ap in enumerate(variants):
            name = axis if len(variants) == 1 else f"{axis}_{k + 1}"
            out[name] = (lambda i, r, ap=ap: ap, ap.mono, True)
    out["randomised"] = (lambda i, r: random_appearance(r, False), False, True)
    out["randomised_mono"] = (lambda i, r: random_appearance(r, True), True, True)
    out["style2"] = (lambda i, r: style2(r, False), False, True)
    out["style2_mono"] = (lambda i, r: style2(r, True), True, True)
    return out


def _pct(v: list[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(v), q)) if v else None


def evaluate(
    recipe: str,
    names: list[str],
    objects: int,
    seed: int,
    classifier: str = "svm",
) -> dict[str, Any]:
    """Scores of the pipeline per family (see the module docstring)."""
    import cv2

    from controller.vision.classifier import load_classifier
    from controller.vision.pipeline import VisionPipeline
    from drivers.cameras.bundle import BundleError
    from harness.training import match_detections, scenes, settings_for, two_exposure
    from sim_hw.scene import CameraRig

    if seed >= FIRST_TRAINING_SEED:
        raise ValueError(f"seed {seed}: seeds from {FIRST_TRAINING_SEED} up are training seeds")
    cv2.setNumThreads(1)
    rig = CameraRig.default()
    base = settings_for(recipe, classifier, treat_all=True)
    clf = load_classifier(base.model_path(), base.model_sha256)
    n_mod = len(rig.calibration.modules)
    pipes = {
        kind: VisionPipeline(
            rig.calibration, replace(base, camera_kinds=(kind,) * n_mod), classifier=clf
        )
        for kind in ("colour", "mono")
    }
    fams = families()
    out: dict[str, Any] = {}
    for name in names:
        look, mono, relief = fams[name]
        pipe = pipes["mono" if mono else "colour"]
        true = det = match = correct = clean = free = unins = 0
        errs: list[float] = []
        cpu: list[float] = []
        missed: dict[str, int] = {}
        for _, bundle, gt in scenes(recipe, objects, seed, rig, None, look):
            b = bundle if relief else two_exposure(bundle)
            # What inspect() does, keeping the intermediate results for scoring.
            c0 = time.process_time()
            try:
                an = pipe.analyse(b)
                pipe._result(b.meta.object_id, an)
            except (BundleError, ValueError):
                an = None
            cpu.append((time.process_time() - c0) * 1e3)
            if an is None:
                unins += 1
                true += sum(1 for d in gt.defects if 2 * d.radius_mm >= 3.0)
                continue
            m = match_detections(an, gt, base.min_defect_diameter_mm)
            true += m.true_total
            det += m.detected
            match += m.matched
            correct += m.class_correct
            errs += m.centroid_errors_mm
            for cls, row in m.confusion.items():
                if row.get("missed"):
                    missed[cls] = missed.get(cls, 0) + row["missed"]
            if not gt.defects:
                free += 1
                clean += int(m.detected == 0)
        out[name] = {
            "objects": objects,
            "camera": "mono" if mono else "colour",
            "relief_exposure": relief,
            "true_defects": true,
            "detections": det,
            "recall": match / true if true else None,
            "precision": match / det if det else None,
            "class_accuracy": correct / match if match else None,
            "centroid_p90_mm": _pct(errs, 90),
            "defect_free_objects": free,
            "defect_free_clean": clean / free if free else None,
            "uninspected": unins,
            "missed_by_class": missed,
            "latency_p50_ms": _pct(cpu, 50),
            "latency_p99_ms": _pct(cpu, 99),
        }
    return out


def run(args: argparse.Namespace) -> int:
    all_names = list(families())
    names = all_names if args.families == "all" else args.families.split(",")
    bad = [n for n in names if n not in all_names]
    if bad:
        print(f"vision-robust: unknown family {bad[0]} (known: {', '.join(all_names)})")
        return 2
    try:
        res = evaluate(args.recipe, names, args.objects, args.seed, args.classifier)
    except ValueError as exc:
        print(f"vision-robust: {exc}", file=sys.stderr)
        return 2
    doc = {
        "recipe": args.recipe,
        "classifier": args.classifier,
        "seed": args.seed,
        "seeds": "held-out",
        "objects_per_family": args.objects,
        "targets": TARGETS,
        "families": res,
    }
    text = json.dumps(doc, indent=2)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    if args.card:
        from harness.training import settings_for

        card = Path(str(settings_for(args.recipe, args.classifier).model_path()) + ".json")
        data = json.loads(card.read_text()) if card.is_file() else {}
        data["held_out"] = {
            "seed": args.seed,
            "objects_per_family": args.objects,
            "families": {
                k: {
                    f: v[f] for f in ("recall", "precision", "centroid_p90_mm", "defect_free_clean")
                }
                for k, v in res.items()
            },
        }
        card.write_text(json.dumps(data, indent=2) + "\n")
    if args.json:
        print(text)
        return 0
    print(
        f"{'family':<22}{'recall':>8}{'prec':>8}{'class':>8}{'c_p90':>8}{'clean':>8}"
        f"{'unins':>7}{'p50ms':>8}{'p99ms':>8}"
    )
    for k, v in res.items():

        def f(x: float | None, pct: bool = True) -> str:
            if x is None:
                return "-"
            return f"{100 * x:.1f}" if pct else f"{x:.2f}"

        print(
            f"{k:<22}{f(v['recall']):>8}{f(v['precision']):>8}{f(v['class_accuracy']):>8}"
            f"{f(v['centroid_p90_mm'], False):>8}{f(v['defect_free_clean']):>8}"
            f"{v['uninspected']:>7}{f(v['latency_p50_ms'], False):>8}"
            f"{f(v['latency_p99_ms'], False):>8}"
        )
    return 0
