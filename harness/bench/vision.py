"""``controller bench vision``: accuracy and latency of the vision pipeline, SVM vs KNN.

Renders ``--objects`` seeded scenes (``sim_hw.scene``; the seed must not be one the
shipped models were trained on, see ``config/models/*.json``), runs the pipeline on
each bundle once per classifier, and scores against the renderer's ground truth:

The scenes have the recipe's product size (``product_size``) and the pipeline its
search box (``vision.max_object_height_mm``, length from the product size), as the
running cell sets them (``harness.training.settings_for``).

* surface reconstruction error (mm; distance of points to the true surface): the
  triangulated stereo points, the closed surface where it was observed, and the whole
  closed surface including the filled-in unseen parts;
* defects of diameter >= 3 mm: recall, precision, class accuracy, centroid error
  (B, mm) - a detection matches a true defect within its radius + 2 mm;
* per-object latency of ``VisionPipeline.inspect`` on one core (OpenCV and BLAS single
  threaded), p50 / p99, as process CPU time (what one core spends; other processes'
  load does not count in it). Scenes are rendered ``BENCH_CHUNK`` at a time and then
  inspected back to back, as the vision worker (which does nothing else) inspects
  them, in ``--repeats`` passes over the chunk (default 3, the classifiers alternating
  on each bundle); ``latency_*`` takes each object's fastest run: the object's
  own cost, without the slow-downs a shared virtual machine adds at random (the same
  bundle can take half as long again on one run as on the next). The first run's
  figures are there too, as they came: ``latency_first_*`` (CPU) and
  ``latency_wall_*`` (elapsed), with ``latency_spread_median`` (median over objects
  of slowest / fastest run) and the garbage collections that ran during timed
  inspections (``gc_collections_timed``; the repeats would hide a pause that a single
  run meets, so they are counted). Every repeat must give the same goals as the first,
  or the bench fails;
* the pipeline's SGBM settings on the Middlebury "motorcycle" pair shipped by
  scikit-image (mean absolute disparity error, share of pixels off by > 2 px, valid
  share).

Prints one JSON document (``--json``) or a short table; ``--out FILE`` also writes it.
"""

from __future__ import annotations

import argparse
import gc
import itertools
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

# One core: BLAS threads are fixed before numpy loads (OpenCV is set in run_bench).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

TARGETS = {
    "surface_median_mm": 0.7,
    "surface_p90_mm": 2.0,
    "recall": 0.97,
    "precision": 0.95,
    "class_accuracy": 0.95,
    "centroid_p90_mm": 1.5,
    "latency_p99_ms": 150.0,
}
TRAINING_SEEDS = range(1000, 1100)
# Scenes rendered, then timed, at a time (about 7 MB of images each).
BENCH_CHUNK = 40


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--objects", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--recipe", default="potato")
    parser.add_argument("--calib", type=Path, default=None, help="calibration file")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    parser.add_argument("--skip-middlebury", action="store_true")
    parser.add_argument(
        "--repeats", type=int, default=3, help="timed inspections per object (fastest kept)"
    )


def _pct(v: list[float] | np.ndarray, q: float) -> float:
    a = np.asarray(v, dtype=np.float64)
    return float(np.percentile(a, q)) if a.size else float("nan")


def middlebury() -> dict[str, float]:
    """SGBM (the pipeline's block size, penalties and filters) on skimage's pair."""
    import cv2
    import skimage.data

    from controller.vision import stereo

    left, right, gt = skimage.data.stereo_motorcycle()
    gl = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    bs = stereo.BLOCK_SIZE
    sgbm = cv2.StereoSGBM.create(
        minDisparity=0,
        numDisparities=64,
        blockSize=bs,
        P1=8 * bs * bs,
        P2=32 * bs * bs,
        disp12MaxDiff=1,
        uniquenessRatio=8,
        speckleWindowSize=60,
        speckleRange=2,
        mode=cv2.StereoSGBM_MODE_SGBM_3WAY,
    )
    t = time.perf_counter()
    raw = sgbm.compute(gl, gr)
    ms = (time.perf_counter() - t) * 1e3
    disp = raw.astype(np.float32) / 16.0
    valid_est = raw > 0
    valid_gt = np.isfinite(gt)
    both = valid_est & valid_gt
    err = np.abs(disp[both] - gt[both])
    return {
        "mean_abs_error_px": float(err.mean()),
        "median_abs_error_px": float(np.median(err)),
        "bad_2px_percent": float(100.0 * (err > 2.0).mean()),
        "valid_percent": float(100.0 * both.sum() / valid_gt.sum()),
        "sgbm_ms": ms,
        "num_disparities": 64,
    }


def run_bench(args: argparse.Namespace) -> dict[str, Any]:
    import cv2

    from controller.goals import ObjectInspection
    from controller.runtime._libc import keep_heap
    from controller.vision.classifier import load_classifier
    from controller.vision.pipeline import REPO_ROOT, VisionPipeline
    from controller.vision.worker import freeze_startup_heap
    from drivers.cameras.bundle import CaptureBundle
    from drivers.cameras.model import Calibration
    from harness.training import match_detections, recipe_named, scenes, settings_for
    from sim_hw.scene import CameraRig

    cv2.setNumThreads(1)
    keep_heap()  # as the vision worker does (controller.vision.worker)
    calib_path = args.calib or REPO_ROOT / "config/calibration/sim_rig.yaml"
    calib = Calibration.load(calib_path)
    rig = CameraRig.default()
    recipe = recipe_named(args.recipe)
    pipes = {}
    for kind in ("svm", "knn"):
        # The recipe's search box and sizes; every class treated (goals do not change
        # the detections, and a defect-free object then has no goal only if it has no
        # detection at all).
        st = settings_for(recipe, kind, treat_all=True)
        clf = load_classifier(st.model_path(), st.model_sha256)
        pipes[kind] = VisionPipeline(calib, st, clf)
    freeze_startup_heap()  # as the vision worker does once its pipeline is built
    raw_err: list[np.ndarray] = []
    obs_err: list[np.ndarray] = []
    all_err: list[np.ndarray] = []
    per: dict[str, dict[str, Any]] = {
        k: {
            "lat": [],
            "cpu": [],
            "cpu_first": [],
            "spread": [],
            "true": 0,
            "det": 0,
            "match": 0,
            "correct": 0,
            "cerr": [],
            "conf": {},
        }
        for k in pipes
    }
    uninspected = {k: 0 for k in pipes}
    defect_free_with_goals = {k: 0 for k in pipes}
    defect_free = 0
    repeats = max(1, int(args.repeats))
    collections: dict[int, int] = {}
    timing = [False]

    def _count_gc(phase: str, info: dict[str, Any]) -> None:
        if phase == "start" and timing[0]:
            gen = int(info["generation"])
            collections[gen] = collections.get(gen, 0) + 1

    def _timed(k: str, bundle: CaptureBundle) -> tuple[ObjectInspection, float, float]:
        timing[0] = True
        t = time.perf_counter()
        c = time.process_time()
        got = pipes[k].inspect(bundle)
        cpu_ms = (time.process_time() - c) * 1e3
        wall_ms = (time.perf_counter() - t) * 1e3
        timing[0] = False
        return got, cpu_ms, wall_ms

    t0 = time.perf_counter()
    gc.callbacks.append(_count_gc)
    try:
        source = scenes(recipe.name, args.objects, args.seed, rig)
        while True:
            # A chunk of scenes is rendered, then timed in ``repeats`` passes over it: the
            # runs of one object lie seconds apart, so one slow spell of the machine does
            # not slow them all.
            chunk = [(b, g) for _, b, g in itertools.islice(source, BENCH_CHUNK)]
            if not chunk:
                break
            runs: list[dict[str, list[float]]] = [{k: [] for k in pipes} for _ in chunk]
            first: list[dict[str, ObjectInspection]] = [{} for _ in chunk]
            for _rep in range(repeats):
                for i, (bundle, _gt) in enumerate(chunk):
                    for k in pipes:
                        got, cpu_ms, wall_ms = _timed(k, bundle)
                        runs[i][k].append(cpu_ms)
                        if k not in first[i]:
                            first[i][k] = got
                            per[k]["lat"].append(wall_ms)
                        elif got.goals != first[i][k].goals or got.status != first[i][k].status:
                            raise RuntimeError(
                                f"bench vision: object {got.object_id} ({k}): a repeated "
                                "inspection gave other goals than the first"
                            )
            for i, (bundle, gt) in enumerate(chunk):
                if not gt.defects:
                    defect_free += 1
                for k, ins in first[i].items():
                    per[k]["cpu"].append(min(runs[i][k]))
                    per[k]["cpu_first"].append(runs[i][k][0])
                    per[k]["spread"].append(max(runs[i][k]) / max(min(runs[i][k]), 1e-9))
                    if ins.status != "ok":
                        uninspected[k] += 1
                    if not gt.defects and ins.goals:
                        defect_free_with_goals[k] += 1
                # Scores need the intermediate data: analyse once more (not timed).
                an = pipes["svm"].analyse(bundle)
                raw_err.append(gt.surface_distance(an.points_b))
                obs_err.append(gt.surface_distance(an.model.sample_points(True)))
                all_err.append(gt.surface_distance(an.model.sample_points(False)))
                for k, pipe in pipes.items():
                    an.detections = pipe._classify_and_merge(an.candidates, an.model)
                    m = match_detections(an, gt)
                    p = per[k]
                    p["true"] += m.true_total
                    p["det"] += m.detected
                    p["match"] += m.matched
                    p["correct"] += m.class_correct
                    p["cerr"] += m.centroid_errors_mm
                    for tc, row in m.confusion.items():
                        for pc, n in row.items():
                            p["conf"].setdefault(tc, {}).setdefault(pc, 0)
                            p["conf"][tc][pc] += n
    finally:
        gc.callbacks.remove(_count_gc)
    wall = time.perf_counter() - t0
    raw = np.concatenate(raw_err)
    obs = np.concatenate(obs_err)
    full = np.concatenate(all_err)
    out: dict[str, Any] = {
        "objects": args.objects,
        "seed": args.seed,
        "recipe": args.recipe,
        "product_height_mm": list(recipe.product_size.height_mm),
        "max_object_height_mm": pipes["svm"].settings.max_object_height_mm,
        "calibration": str(calib_path),
        "defect_free_objects": defect_free,
        "surface": {
            "points_median_mm": float(np.median(raw)),
            "points_p90_mm": _pct(raw, 90),
            "observed_surface_median_mm": float(np.median(obs)),
            "observed_surface_p90_mm": _pct(obs, 90),
            "closed_surface_median_mm": float(np.median(full)),
            "closed_surface_p90_mm": _pct(full, 90),
        },
        "classifiers": {},
        "targets": TARGETS,
        "wall_s": wall,
        "threads": "OpenCV 1 thread; BLAS threads as set in the environment",
        "latency_repeats": repeats,
        "gc_collections_timed": {f"gen{g}": n for g, n in sorted(collections.items())},
    }
    for k, p in per.items():
        out["classifiers"][k] = {
            "recall": p["match"] / max(p["true"], 1),
            "precision": p["match"] / max(p["det"], 1),
            "class_accuracy": p["correct"] / max(p["match"], 1),
            "true_defects": p["true"],
            "detections": p["det"],
            "matched": p["match"],
            "centroid_median_mm": _pct(p["cerr"], 50),
            "centroid_p90_mm": _pct(p["cerr"], 90),
            "latency_p50_ms": _pct(p["cpu"], 50),
            "latency_p99_ms": _pct(p["cpu"], 99),
            "latency_first_p50_ms": _pct(p["cpu_first"], 50),
            "latency_first_p99_ms": _pct(p["cpu_first"], 99),
            "latency_spread_median": _pct(p["spread"], 50),
            "latency_wall_p50_ms": _pct(p["lat"], 50),
            "latency_wall_p99_ms": _pct(p["lat"], 99),
            "uninspected": uninspected[k],
            "defect_free_objects_with_goals": defect_free_with_goals[k],
            "confusion": p["conf"],
        }
    if not args.skip_middlebury:
        out["middlebury_motorcycle"] = middlebury()
    return out


def run(args: argparse.Namespace) -> int:
    if args.seed in TRAINING_SEEDS:
        print(f"bench vision: seed {args.seed} is a training seed; pick another", file=sys.stderr)
        return 2
    res = run_bench(args)
    text = json.dumps(res, indent=2)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    if args.json:
        print(text)
    else:
        s = res["surface"]
        print(
            f"surface (observed) median {s['observed_surface_median_mm']:.2f} mm, "
            f"p90 {s['observed_surface_p90_mm']:.2f} mm; points median "
            f"{s['points_median_mm']:.2f} mm"
        )
        for k, c in res["classifiers"].items():
            print(
                f"{k}: recall {c['recall']:.3f} precision {c['precision']:.3f} class acc "
                f"{c['class_accuracy']:.3f} centroid p90 {c['centroid_p90_mm']:.2f} mm "
                f"latency p50 {c['latency_p50_ms']:.0f} ms p99 {c['latency_p99_ms']:.0f} ms "
                f"(fastest of {res['latency_repeats']} runs; first run p99 "
                f"{c['latency_first_p99_ms']:.0f} ms)"
            )
        if "middlebury_motorcycle" in res:
            m = res["middlebury_motorcycle"]
            print(
                f"middlebury motorcycle: mean error {m['mean_abs_error_px']:.2f} px, "
                f"bad>2px {m['bad_2px_percent']:.1f} %, valid {m['valid_percent']:.1f} %"
            )
    return 0
