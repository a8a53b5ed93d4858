"""Labelled data from the scene renderer, and scoring against its ground truth.

Offline tools only (training, benchmark): they import ``sim_hw.scene`` for scenes and
ground truth, which the running cell never does.

* :func:`recipe_named` - the recipe ``config/recipes/NAME.yaml``.
* :func:`product_for` and :func:`settings_for` - the product size range and the
  vision settings of a recipe, as the running cell takes them (so the scenes and the
  search box of training and benchmark are those of the recipe).
* :func:`render_dataset` - renders seeded objects (with :data:`TRAINING_MIX`, richer
  in relief defects than production; with ``randomise`` their appearance drawn by
  ``sim_hw.scene.appearance.random_appearance``, half of them through monochrome
  cameras: domain randomisation), runs the pipeline without a classifier on each
  bundle with and without its relief exposure and labels each candidate region with
  the class of the true defect it lies on (or ``none``), keyed by its view
  (``controller.vision.classifier.view_key``).
* :func:`fit_model` - one classifier per view of a dataset, as a model file holds them.
* :func:`match_detections` - one-to-one matching of detections to true defects by
  distance in B.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.configuration.recipe import Recipe, load_recipe
from controller.vision.classifier import (
    NONE_CLASS,
    VIEW_KEYS,
    feature_columns,
    make_classifier,
    pinned_sha256,
    view_key,
)
from controller.vision.defects import FEATURE_NAMES, Candidate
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
from sim_hw.scene.appearance import NOMINAL, Appearance, random_appearance

FloatArray = NDArray[np.float64]

MATCH_SLACK_MM = 2.0
MIN_CLASS_SAMPLES = 5
"""A class with fewer samples in a view is left out of that view's classifier."""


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
    recipe: str,
    n: int,
    seed: int,
    rig: CameraRig,
    mix: DefectMix | None = None,
    look: Callable[[int, np.random.Generator], Appearance] | None = None,
) -> Iterator[tuple[TuberSpec, CaptureBundle, GroundTruth]]:
    """``n`` seeded (tuber, bundle, ground truth) triples for ``recipe`` (its product
    size; default defect mix: the production one of ``sim_hw.objects``); ``look(i,
    rng)`` gives object ``i``'s appearance (default: the nominal scene), drawn from its
    own generator (seeded from ``seed`` and ``i``) so that the objects and their noise
    do not depend on it."""
    rng = np.random.default_rng(seed)
    objs = generate_objects(rng, n, product_for(recipe), mix or DefectMix(), (30.0, 60.0))
    for i, obj in enumerate(objs):
        vel = float(rng.uniform(200.0, 500.0))
        ap = NOMINAL if look is None else look(i, np.random.default_rng([seed, i, 77]))
        bundle, gt = render_scene(obj, i, rig, rng, velocity_mm_s=vel, recipe=recipe, appearance=ap)
        yield obj, bundle, gt


def training_look(i: int, rng: np.random.Generator) -> Appearance:
    """Domain randomisation for training: objects alternate colour and mono cameras;
    two in five keep the nominal look, the others :func:`random_appearance`."""
    mono = i % 2 == 1
    if rng.random() < 0.4:
        return Appearance(mono=mono)
    return random_appearance(rng, mono)


def two_exposure(bundle: CaptureBundle) -> CaptureBundle:
    """The bundle without its relief exposure (laser and LED only)."""
    from dataclasses import replace

    meta = replace(bundle.meta, relief_counts=None, relief_t_s=None)
    return CaptureBundle(meta, bundle.pattern, bundle.led, ())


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
    """Candidate features (all of :data:`FEATURE_NAMES`), labels and the view key of
    each (:func:`controller.vision.classifier.view_key`)."""

    features: FloatArray
    labels: list[str]
    objects: int
    seed: int
    views: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.views:
            self.views = [VIEW_KEYS[0]] * len(self.labels)


def pipelines_by_kind(recipe: str, rig: CameraRig) -> dict[str, VisionPipeline]:
    """Pipelines without a classifier for all-colour and all-mono rigs."""
    out = {}
    for kind in ("colour", "mono"):
        st = replace(settings_for(recipe), camera_kinds=(kind,) * len(rig.calibration.modules))
        out[kind] = VisionPipeline(rig.calibration, st, None, load_model=False)
    return out


def render_dataset(
    recipe: str, n: int, seed: int, rig: CameraRig, randomise: bool = False
) -> Dataset:
    """Candidate features and labels from ``n`` rendered objects (the recipe's
    product size and search box), each bundle analysed with and without its relief
    exposure; ``randomise``: appearance by :func:`training_look` (domain
    randomisation, half the objects mono), else the nominal colour scene."""
    pipes = pipelines_by_kind(recipe, rig)
    feats: list[FloatArray] = []
    labels: list[str] = []
    views: list[str] = []
    look = training_look if randomise else None
    for _, bundle, gt in scenes(recipe, n, seed, rig, TRAINING_MIX, look):
        kind = bundle.led_kind(0)
        for b, relief in ((bundle, True), (two_exposure(bundle), False)):
            try:
                an = pipes[kind].analyse(b)
            except ValueError:
                continue
            feats += [c.features for c in an.candidates]
            labels += label_candidates(an.candidates, gt)
            views += [view_key(kind, relief)] * len(an.candidates)
    x = np.stack(feats) if feats else np.zeros((0, len(FEATURE_NAMES)))
    return Dataset(x, labels, n, seed, views)


def fit_model(kind: str, ds: Dataset) -> dict[str, Any]:
    """One ``kind`` (svm or knn) classifier per view of ``ds`` that has samples of at
    least two classes, fitted on that view's features (:func:`feature_columns`)."""
    model: dict[str, Any] = {}
    views = np.array(ds.views)
    y = np.array(ds.labels)
    for key in VIEW_KEYS:
        sel = views == key
        # A class needs a few samples in a view (the SVM's calibration folds).
        counts = collections.Counter(y[sel])
        sel &= np.array([counts[v] >= MIN_CLASS_SAMPLES for v in y], dtype=bool)
        if sel.sum() < 10 or len(set(y[sel])) < 2:
            continue
        clf = make_classifier(kind)
        clf.fit(ds.features[sel][:, feature_columns(key)], list(y[sel]))
        model[key] = clf
    return model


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
