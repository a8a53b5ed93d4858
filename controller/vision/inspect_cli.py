"""``controller vision inspect``: run the pipeline offline on a saved capture bundle.

Usage::

    controller vision inspect --calib FILE --bundle DIR [--json]
        [--classifier svm|knn] [--model FILE --sha256 HEX]

Without ``--model`` the shipped model of the bundle's recipe (``config/models/
<recipe>_<classifier>.skops``, pinned by its ``.sha256`` file) is used. Prints the
object (centroid and size, mm) and each defect (class, score, centroid_mm, normal,
area_mm2, goal, treatment, approach direction), all in the object's belt frame B.
Every class is reported with the default treatments (``dark_spot`` water jet, others
milling). Exit codes: 0 inspected, 1 bad bundle / calibration / model, 3 uninspected.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--calib", type=Path, required=True, help="calibration file")
    parser.add_argument("--bundle", type=Path, required=True, help="bundle folder")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--classifier", choices=("svm", "knn"), default="svm")
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--sha256", default=None, help="pinned digest of --model")


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from controller.vision.classifier import ClassifierError
    from controller.vision.pipeline import VisionPipeline, default_settings
    from drivers.cameras.bundle import BundleError, load_bundle
    from drivers.cameras.model import Calibration, CalibrationError

    try:
        calib = Calibration.load(args.calib)
        bundle = load_bundle(args.bundle, calib.cameras[0].size)
        st = default_settings(args.classifier, bundle.meta.recipe.split("_")[0] or "potato")
        if args.model is not None:
            st = replace(st, model_file=str(args.model.resolve()), model_sha256=args.sha256 or "")
        pipe = VisionPipeline(calib, st)
    except (BundleError, CalibrationError, ClassifierError) as exc:
        print(f"inspect: {exc}", file=sys.stderr)
        return 1
    res = pipe.inspect(bundle)
    out: dict[str, Any] = {
        "object_id": res.object_id,
        "status": str(res.status),
        "reason": res.reason,
        "latency_ms": round(res.latency_ms, 1),
        "object": {"centroid_mm": _r(res.centroid_mm), "size_mm": _r(res.size_mm)},
        "defects": [
            {
                "class": g.defect_class,
                "score": round(g.score, 3),
                "centroid_mm": _r(g.surface_mm),
                "normal": _r(g.normal, 3),
                "area_mm2": round(g.area_mm2, 1),
                "goal": _r(g.goal_mm),
                "treatment": str(g.treatment),
                "approach_dir": _r(g.approach_dir, 3),
            }
            for g in res.goals
        ],
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        o = out["object"]
        print(f"object {res.object_id}: {res.status} {res.reason}".rstrip())
        print(f"  centroid {o['centroid_mm']} mm, size {o['size_mm']} mm (B)")
        for d in out["defects"]:
            print(
                f"  {d['class']:<10} score {d['score']:.2f} centroid {d['centroid_mm']} "
                f"normal {d['normal']} area {d['area_mm2']} mm2 -> {d['treatment']} "
                f"goal {d['goal']}"
            )
    return 0 if res.status == "ok" else 3


def _r(v: tuple[float, ...], nd: int = 2) -> list[float]:
    return [round(float(x), nd) for x in v]
