"""Labelled data from the scene renderer, and scoring against its ground truth.

Offline tools only (training, benchmark): they import ``sim_hw.scene`` for scenes and
ground truth, which the running cell never does.

* :func:`recipe_named` - the recipe ``config/recipes/NAME.yaml``.
* :func:`product_for` and :func:`settings_for` - the product size range and the
  vision settings of a recipe, as the running cell takes them (so the scenes and the
  search box of training and benchmark are those of the recipe).
* :func:`render_dataset` - renders seeded objects (with :data:`TRAINING_MIX`, richer
  in relief defects than production), runs the pipeline without a classifier and
  labels each candidate region with the class of the true defect it lies on (or
  ``none``).
* :func:`match_detections` - one-to-one matching of detections to true defects by
  distance in B.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controller.configuration.recipe import Recipe, load_recipe
from controller.vision.classifier import NONE_CLASS, pinned_sha256
from controller.vision.defects import Candidate
from controller.vision.pipeline import (
    DEFAULT_TREATMENTS,
    REPO_ROOT,
    Analysis,
    VisionPipeline,
    VisionSettings,
)
from drivers.cameras.bundle import CaptureBundle
from sim_hw.objects import DefectMix, ProductRange, TuberSpec, generate_objects
from sim_hw.scene import CameraRig, GroundTruth, render_scene

FloatArray = NDArray[np.float64]

MATCH_SLACK_MM = 2.0


def recipe_named(recipe: str | Recipe) -> Recipe:
    """The recipe ``config/recipes/<recipe>.yaml`` of the repository (a loaded
    recipe is returned as it is)."""
    if isinstance(recipe, Recipe):
        return recipe
    return load_recipe(REPO_ROOT / "config" / "recipes" / f"{recipe}.yaml")


def product_for(recipe: str | Recipe) -> ProductRange:
    """Size range of the product of a recipe (its ``product_size``)."""
    ps = recipe_named(recipe).product_size
    return ProductRange(ps.length_mm, ps.width_mm, ps.height_mm)


def settings_for(
    recipe: str | Recipe, classifier: str | None = None, treat_all: bool = False
) -> VisionSettings:
    """Vision settings of a recipe as the running cell builds them: classifier and
    model, smallest defect, search box (height from ``vision``, length from the
    product size), goal standoff, voxel and treatments. ``classifier`` picks the
    shipped model ``config/models/<recipe>_<classifier>.skops`` (pinned by its
    sidecar checksum) instead of the recipe's own; ``treat_all`` gives every class a
    treatment (a benchmark then counts goals for every detection)."""
    r = recipe_named(recipe)
    v = r.vision
    if classifier is None and v.model_file:
        kind, model, sha = v.classifier.value, v.model_file, v.model_sha256
    else:
        classifier = classifier or v.classifier.value
        kind, model = classifier, f"config/models/{r.name}_{classifier}.skops"
        sha = pinned_sha256(REPO_ROOT / model)
    return VisionSettings.from_recipe(
        r,
        classifier=kind,
        model_file=model,
        model_sha256=sha,
        treatments=dict(DEFAULT_TREATMENTS) if treat_all else None,
    )


# Training sees relief defects (faint in the LED images) more often than production.
TRAINING_MIX = DefectMix(
    mean_count=2.0,
    class_weights=(("dark_spot", 0.25), ("greening", 0.2), ("dent", 0.25), ("bump", 0.3)),
)


def scenes(
    recipe: str, n: int, seed: int, rig: CameraRig, mix: DefectMix | None = None
) -> Iterator[tuple[TuberSpec, CaptureBundle, GroundTruth]]:
    """``n`` seeded (tuber, bundle, ground truth) triples for ``recipe`` (its product
    size; default defect mix: the production one of ``sim_hw.objects``)."""
    rng = np.random.default_rng(seed)
    objs = generate_objects(rng, n, product_for(recipe), mix or DefectMix(), (30.0, 60.0))
    for i, obj in enumerate(objs):
        vel = float(rng.uniform(200.0, 500.0))
        bundle, gt = render_scene(obj, i, rig, rng, velocity_mm_s=vel, recipe=recipe)
        yield obj, bundle, gt


def label_candidates(cands: list[Candidate], gt: GroundTruth) -> list[str]:
    """Class of the true defect each candidate's centroid lies on; else ``bump`` where
    its bump response peaks on a true bump (the pipeline locates a bump detection at
    that peak, see ``pipeline.PEAK_CENTROID``: a region holding one flank of a bump,
    its centroid off the bump, still finds the bump's top); else ``none``."""
    labels = []
    for c in cands:
        best = NONE_CLASS
        best_d = math.inf
        for d in gt.defects:
            dist = float(np.linalg.norm(c.centroid_b - np.asarray(d.centre_b)))
            if dist <= d.radius_mm + MATCH_SLACK_MM and dist < best_d:
                best, best_d = d.defect_class, dist
        if best == NONE_CLASS and c.peak_b is not None:
            for d in gt.defects:
                dist = float(np.linalg.norm(c.peak_b - np.asarray(d.centre_b)))
                if d.defect_class == "bump" and dist <= d.radius_mm + MATCH_SLACK_MM:
                    best = d.defect_class
                    break
        labels.append(best)
    return labels


@dataclass
class Dataset:
    features: FloatArray
    labels: list[str]
    objects: int
    seed: int


def render_dataset(recipe: str, n: int, seed: int, rig: CameraRig) -> Dataset:
    """Candidate features and labels from ``n`` rendered objects (the recipe's
    product size and search box)."""
    pipe = VisionPipeline(rig.calibration, settings_for(recipe), None, load_model=False)
    feats: list[FloatArray] = []
    labels: list[str] = []
    for _, bundle, gt in scenes(recipe, n, seed, rig, TRAINING_MIX):
        try:
            an = pipe.analyse(bundle)
        except ValueError:
            continue
        feats += [c.features for c in an.candidates]
        labels += label_candidates(an.candidates, gt)
    x = np.stack(feats) if feats else np.zeros((0, 1))
    return Dataset(x, labels, n, seed)


@dataclass
class MatchResult:
    true_total: int
    detected: int
    matched: int
    class_correct: int
    centroid_errors_mm: list[float]
    confusion: dict[str, dict[str, int]]


def match_detections(an: Analysis, gt: GroundTruth, min_diameter_mm: float = 3.0) -> MatchResult:
    """Greedy one-to-one matching (nearest first) of detections to true defects of
    diameter >= ``min_diameter_mm``; a pair matches within radius + 2 mm."""
    truths = [d for d in gt.defects if 2.0 * d.radius_mm >= min_diameter_mm]
    pairs = []
    for i, det in enumerate(an.detections):
        for j, d in enumerate(truths):
            dist = float(np.linalg.norm(det.centroid_b - np.asarray(d.centre_b)))
            if dist <= d.radius_mm + MATCH_SLACK_MM:
                pairs.append((dist, i, j))
    pairs.sort()
    used_d: set[int] = set()
    used_t: set[int] = set()
    errs: list[float] = []
    correct = 0
    confusion: dict[str, dict[str, int]] = {}
    for dist, i, j in pairs:
        if i in used_d or j in used_t:
            continue
        used_d.add(i)
        used_t.add(j)
        errs.append(dist)
        t_cls = truths[j].defect_class
        p_cls = an.detections[i].defect_class
        confusion.setdefault(t_cls, {}).setdefault(p_cls, 0)
        confusion[t_cls][p_cls] += 1
        correct += int(t_cls == p_cls)
    for j, d in enumerate(truths):
        if j not in used_t:
            confusion.setdefault(d.defect_class, {}).setdefault("missed", 0)
            confusion[d.defect_class]["missed"] += 1
    return MatchResult(len(truths), len(an.detections), len(used_d), correct, errs, confusion)
