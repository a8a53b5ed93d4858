"""The vision pipeline: one capture bundle in, one :class:`ObjectInspection` out.

Everything it reports is in the object's belt frame B (mm): M at the instant the
object's leading edge crossed the light barrier. A bundle's encoder counts give the
belt travel at each exposure, so a B point ``p`` was at ``p + travel * X`` in M then.

Per bundle:

1. Per stereo module: rectify the laser images, SGBM with the disparity range bounded
   by the region of B an object can occupy, per-pixel height bounds, speckle filter
   (:mod:`controller.vision.stereo`); triangulate into B.
2. Colour cameras: the LED and relief images white-balanced by the belt, grey
   (:func:`belt_white_balance`). The object region by contour in the module's LED
   image, brought onto the rectified view (first at a mean height, then point by
   point); stereo points outside it are dropped (the belt's laser grid is
   ambiguous). Colour cameras: by colour saturation (and brightness); monochrome
   ones (``VisionSettings.camera_kinds``, the cell file's ``cameras.module_kinds``):
   by brightness above the belt's. A bundle whose LED images are not of the cell's
   kind is refused.
3. Both modules' points merged in B; closed surface with the unseen parts filled
   and normals (:mod:`controller.vision.model3d`).
4. Dense B points per pixel (holes filled), the LED image re-registered with them;
   the laser dots found to a fraction of a pixel in both rectified views and
   triangulated one by one, each dot's height above a quadric through its neighbours
   (relief, far finer than the SGBM field; :mod:`controller.vision.dots`); the relief
   image (raking LED off) registered the same way, its ratio to the LED image the
   raking LED's shading alone (the bump response); specular highlights masked
   (:func:`controller.vision.defects.highlights`); a colour view's skin brought to
   the nominal skin's chromaticity (:func:`controller.vision.defects.skin_normalised`);
   candidate regions from the LED
   contrast, the dot relief and the bump response, and their features
   (:mod:`controller.vision.defects`); SVM or KNN, the classifier of the view's
   camera kind and exposures (:func:`controller.vision.classifier.view_key`: a
   two-exposure bundle, without the relief image, is classified without the bump
   response's features); the two modules' detections of one defect
   merged; centroid (colour defects on the closed surface, relief defects on the
   measured one - a bump's from its shading, the brightness slope under the raking
   LED, not from its region - then moved along the normal by a share of their size -
   stereo smooths them - and along X - their regions lean to the flank the raking LED
   shades), normal and area in B.
5. Goals for the classes whose treatment is not ``ignore``: milling plunges along
   ``-normal`` (goal = surface + l_offset * normal), the water jet points straight
   down (goal = surface + l_offset * Z).

Public API: :class:`VisionSettings`, :class:`VisionPipeline` (``inspect(bundle) ->
ObjectInspection`` never raises for a bad bundle: it returns an ``uninspected``
result with the reason), ``VisionPipeline.analyse(bundle) -> Analysis`` (the
intermediate data, for training and benchmarks; raises).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from controller.goals import (
    DefectGoal,
    InspectionStatus,
    ObjectInspection,
    Treatment,
    goal_for,
    goal_offset_ok,
    min_goal_offset_mm,
)

if TYPE_CHECKING:
    from controller.configuration.recipe import Recipe

from controller.vision.classifier import (
    NONE_CLASS,
    VIEW_KEYS,
    ClassifierError,
    classifier_for,
    feature_columns,
    load_classifier,
    pinned_sha256,
    predict,
    resolve_model_path,
    view_key,
)
from controller.vision.defects import Candidate, find_candidates
from controller.vision.dots import (
    DotRelief,
    detect_dots,
    dot_relief,
    match_dots,
    relief_images,
)
from controller.vision.model3d import SurfaceModel, fit_surface
from controller.vision.stereo import ModuleResult, SearchBox, StereoModuleRig
from controller.vision.surface import row_dot, row_norm
from drivers.cameras.bundle import CAMERA_KINDS, COLOUR, MONO, BundleError, CaptureBundle
from drivers.cameras.model import Calibration

FloatArray = NDArray[np.float64]

SEARCH_LENGTH_MARGIN_MM = 20.0
"""Room (mm) behind the longest object of the recipe in the B region searched."""

DEFAULT_TREATMENTS: dict[str, str] = {
    "dark_spot": "water_jet",
    "greening": "mill",
    "dent": "mill",
    "bump": "mill",
}
REPO_ROOT = Path(__file__).resolve().parents[2]
MASK_REF_HEIGHT_MM = 25.0
# Grey object mask: the belt's brightness plus this many robust spreads of it.
MONO_BELT_SPREADS = 5.0
# Measured points further than this from the closed surface are not trusted (mm).
MAX_DEVIATION_MM = 3.0
# Points within this radial distance of the closed surface are taken as agreeing with it
# without casting their ray (mm; well inside MAX_DEVIATION_MM at any view angle seen).
CLOSE_MM = 1.0
# The classifiers are trained on scenes richer in relief defects than production
# (harness.training.TRAINING_MIX: 2.0 defects per object, weights dark_spot
# .25, greening .2, dent .25, bump .3) than the production mix of sim_hw.objects
# (1.5 per object; .35, .2, .3, .15). Their probabilities are corrected for that prior
# shift: p(c) * prior_production(c) / prior_training(c), renormalised.
PRIOR_SHIFT: dict[str, float] = {
    "dark_spot": 0.35 * 1.5 / (0.25 * 2.0),
    "greening": 0.20 * 1.5 / (0.20 * 2.0),
    "dent": 0.30 * 1.5 / (0.25 * 2.0),
    "bump": 0.15 * 1.5 / (0.30 * 2.0),
}
# Bumps: the true centre lies this share of the measured radius along the outward
# normal from the measured surface (fitted on 170 training-seed scenes: the measured
# surface is 0.15 r below a bump's top; dents: see DENT_DEPTH_SHARE): on
# development seeds 3 and 7 its point at the bump response's peak - see
# PEAK_CENTROID - lies 0.56-0.72 mm inside the true top, mean radius ~4.5 mm).
RELIEF_OFFSET: dict[str, float] = {"bump": 0.15}
# A dent's bottom lies below the measured surface by what the stereo's smoothing took
# off its depth: a dent is about Gaussian (sigma ~ r / 2, depth a share of r), and a
# smoothing of width w keeps sigma^2 / (sigma^2 + w^2) of it, so the goal goes
# DENT_DEPTH_SHARE x r x w^2 / (sigma^2 + w^2) below the measured surface, with
# w = STEREO_SMOOTHING_MM: a wide dent is measured deep enough, a narrow one not (a
# fixed -0.12 r left the bottom 0.16-0.20 mm above the true one for measured radii of
# 3-4.5 mm and 0.16-0.26 mm below it over 6 mm, alike on development seeds 3-4 and
# 5-6). Fitted on 113 rendered dents of seeds 3-6 (w 2.75-3.75 mm, share 0.19-0.23 on
# each half; the RMS depth error on the other half fell from 0.49 to 0.47 mm and from
# 0.53 to 0.52 mm).
DENT_DEPTH_SHARE = 0.22
STEREO_SMOOTHING_MM = 3.0
# Dents located partly by their shading under the raking LED (upstream, -X): the true
# centre lies this share of the measured radius upstream along the surface of the
# centroid (negative: downstream). A dent's region leans to its dark upstream inner
# wall (same fit). A bump's response peak needs no such shift: it lies on the top,
# the shading's slope towards the light being largest there.
UPSTREAM_SHIFT: dict[str, float] = {"dent": -0.10}
# The LED lights the object from above: on a flank, a dent's inner wall on the up-slope
# side faces away from it and is darker than the one below, and the dent's region
# leans up the slope, the more the steeper the flank. The true centre lies this share
# of the measured radius times sin^2 of the slope down the slope (along the surface)
# from the centroid. On development seeds 3-6 (240 rendered objects, 114 dents) the
# error up the slope was +0.57 mm on average where sin(slope) > 0.8, about 0 under 0.6;
# this share took the dents' lateral error p90 from 1.05 to 1.01 mm, and its RMS from
# 1.23 to 1.20 mm on seeds 3-4 and 1.05 to 0.96 mm on seeds 5-6 fitted apart (0.10-0.16
# did as well on each). Colour defects have no inner wall and show no such lean.
DOWNSLOPE_SHIFT: dict[str, float] = {"dent": 0.12}
# A detection made by one module alone needs at least this score (after the prior
# shift). On development seeds 3 and 7 (120 objects, production mix) all 12 of the
# SVM's false detections were single-view, 10 of them bumps scoring 0.62-0.64; of its
# 85 true single-view detections 1 scored under 0.65.
MIN_SINGLE_VIEW_SCORE = 0.65
# Colour defects are put on the closed surface along their centroid's direction: the
# laser dots are faint on dark and green skin, so their own measured points scatter
# (mostly inwards) more than the surface fitted through all points.
ON_CLOSED_SURFACE = frozenset({"dark_spot", "greening"})
# ... and lifted this far along its normal: at the true centres of colour defects the
# closed surface lies 0.2-0.26 mm inside the true one (development seeds 3, 5, 7:
# dark spot mean -0.26 mm, greening -0.16 mm, median -0.21 mm for both).
CLOSED_SURFACE_LIFT_MM = 0.2
# A bump under the raking LED can come out of one view as two regions, its lit and
# its shaded flank, each classified a bump; candidates of one module whose classes
# (argmax) are both one of these are merged when their centroids are closer than
# SAME_VIEW_MERGE_SHARE x the sum of their equivalent diameters.
SAME_VIEW_MERGE = frozenset({"bump"})
SAME_VIEW_MERGE_SHARE = 0.5
# Bumps are located at the B point where their bump response peaks
# (``Candidate.peak_b``), not by the region's own centroid, which follows whichever
# flank stands out more. Without a peak (no positive response over the region): by the
# shading centroid (``defects.shading_centroid``: the region grown a little, weighted by
# the brightness slope along x of the LED image), then by the region's centroid. On
# development seeds 3 and 7 (the SVM of commit 636deae) the peak took the centroid p90
# of all defects from 1.41 and 1.57 mm (shading centroid, shifted upstream 0.10 r) to
# 1.25 and 1.48 mm.
PEAK_CENTROID = frozenset({"bump"})
# A group of candidates (seen by both modules) can chain a region beside the defect
# to it: the defect's rim or a patch of skin, which its own classifier calls ``none``
# or ``bump`` (probability of the group's class under 0.01) - on development seeds 3-6
# (240 rendered objects) 4 of 114 dent detections held such members, 3.6-5.3 mm off the
# true centre, and the group's centroid ended 1.2-2.8 mm off where the members of the
# class alone were 0.1-1.1 mm off. A detection is located (and sized) by its members
# of at least this share of its best member's probability of its class, each weighted
# by that probability.
MEMBER_SUPPORT = 0.2
# A dent's downstream rim faces the raking LED and its bump response can look like a
# bump's. A bump detection seen by a module that also sees a dent detection scoring at
# least as high, closer to it than DENT_RIM_SHARE x the sum of their equivalent radii,
# is that dent's rim and is dropped (shipped SVM, trained with the peak labels of
# ``training.label_candidates``: 7 of its 15 false detections on development seed 3,
# 1 of 6 on seed 7, no true defect lost on either).
DENT_RIM_SHARE = 1.0
# How far a detection's located centre may be from the true one, per class, as
# (share of its measured radius, mm): the goal's ``uncertainty_mm`` (a recipe's milling
# pocket covers it, ``treatment.mill.pocket``). On development seeds 3-6 (240 rendered
# objects, 111 dent detections) the located dent centre was 0.2-2.98 mm from the true
# one, more the larger the dent (over 1 mm for 24 dents, all of them larger than 3 mm
# in radius); 0.35 r + 0.1 mm bounds all but 6 of the 111, and all but 3 of the 24
# that are more than the tolerance of 1 mm off. Classes without an entry: 0.
LOCATION_UNCERTAINTY: dict[str, tuple[float, float]] = {"dent": (0.35, 0.1)}
# A spot or greening seen by one module only, and by it at a grazing angle (the best
# member's view_cos under GRAZING_VIEW_COS), has no second view to hold its place and
# a foreshortened region: on development seeds 3 and 5 (120 objects, 93 detections of
# true spots and greening) the 19 of this kind were 0.07-6.2 mm off the true centre (8
# over 1.5 mm, 3 over 4 mm), the other 74 at most 2.1 mm (2 over 1.5 mm).
# Their uncertainty is GRAZING_UNCERTAINTY_MM (a recipe's `water_jet.cover_uncertainty`
# widens the jet's spiral by it, less the tolerance).
GRAZING_VIEW_COS = 0.8
GRAZING_UNCERTAINTY_MM = 4.0
GRAZING_CLASSES = frozenset({"dark_spot", "greening"})
# The belt is the colour cameras' white reference: its colour (B, G, R over G, the
# median of the darker half of nominal LED images, which is belt) is what a colour
# LED or relief image is brought back to, channel by channel, before anything else
# (white balance; the object mask thresholds colour saturation, and a tinted belt is
# saturated). Brightness (G) is left as it is.
BELT_BGR_OVER_G = (1.05, 1.0, 0.95)
# Colour object mask: the saturation level is at least this many robust spreads above
# the belt's saturation (see _object_mask).
BELT_SAT_SPREADS = 5.0


@dataclass(frozen=True)
class VisionSettings:
    """Vision part of a recipe.

    Attributes:
        classifier: ``svm`` or ``knn``.
        model_file: classifier model (skops); relative paths are from the repo root.
        model_sha256: pinned SHA-256 of ``model_file``.
        min_defect_diameter_mm: smallest defect reported (equivalent diameter; a
            region is kept from 0.7 x this, the measured size of a just-large-enough
            defect scatters).
        max_object_height_mm: top of the disparity search above the belt.
        max_object_length_mm: length of the B region searched behind the leading edge.
        max_object_halfwidth_mm: half width of the B region searched across the belt.
        l_offset_mm: goal standoff from the surface along the treatment direction.
        voxel_mm: the planner's voxel size; ``l_offset_mm`` must exceed sqrt(3) x it.
        treatments: class name -> ``water_jet`` | ``mill`` | ``ignore``.
        camera_kinds: per stereo module, ``colour`` or ``mono`` (the cell file's
            ``cameras.module_kinds``); empty: every module colour.
    """

    classifier: str = "svm"
    model_file: str = "config/models/potato_svm.skops"
    model_sha256: str = ""
    min_defect_diameter_mm: float = 3.0
    max_object_height_mm: float = 60.0
    max_object_length_mm: float = 120.0
    max_object_halfwidth_mm: float = 60.0
    l_offset_mm: float = 10.0
    voxel_mm: float = 4.0
    treatments: Mapping[str, str] = field(default_factory=lambda: dict(DEFAULT_TREATMENTS))
    camera_kinds: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for i, kind in enumerate(self.camera_kinds):
            if kind not in CAMERA_KINDS:
                raise ValueError(
                    f"cameras.module_kinds[{i}] = {kind!r}: must be {' or '.join(CAMERA_KINDS)}"
                )
        if self.classifier not in ("svm", "knn"):
            raise ValueError(f"vision.classifier = {self.classifier!r}: must be svm or knn")
        for name, val in (
            ("min_defect_diameter_mm", self.min_defect_diameter_mm),
            ("max_object_height_mm", self.max_object_height_mm),
            ("max_object_length_mm", self.max_object_length_mm),
            ("max_object_halfwidth_mm", self.max_object_halfwidth_mm),
            ("voxel_mm", self.voxel_mm),
        ):
            if not (val > 0 and math.isfinite(val)):
                raise ValueError(f"vision.{name} = {val}: must be > 0")
        if not goal_offset_ok(self.l_offset_mm, self.voxel_mm):
            raise ValueError(
                f"vision.l_offset_mm = {self.l_offset_mm}: must be > sqrt(3) x voxel_mm "
                f"= {min_goal_offset_mm(self.voxel_mm):.2f}"
            )
        for cls, tr in self.treatments.items():
            if tr not in {t.value for t in Treatment}:
                raise ValueError(
                    f"vision.treatments.{cls} = {tr!r}: must be water_jet, mill or ignore"
                )

    def model_path(self) -> Path:
        return resolve_model_path(self.model_file)

    def kind_of_module(self, module: int) -> str:
        """``colour`` or ``mono``: the cameras of stereo module ``module``."""
        return self.camera_kinds[module] if module < len(self.camera_kinds) else COLOUR

    def treatment_of(self, defect_class: str) -> Treatment:
        """What the tool does to ``defect_class``; a class not named is ignored."""
        return Treatment(self.treatments.get(defect_class, Treatment.IGNORE.value))

    @classmethod
    def from_recipe(
        cls,
        recipe: Recipe,
        *,
        classifier: str | None = None,
        model_file: str | None = None,
        model_sha256: str | None = None,
        treatments: Mapping[str, str] | None = None,
        camera_kinds: tuple[str, ...] = (),
    ) -> VisionSettings:
        """The vision settings of a recipe, the one mapping from a recipe to them:
        classifier and model, smallest defect, search box (height from ``vision``,
        length the longest product plus :data:`SEARCH_LENGTH_MARGIN_MM`), goal
        standoff, voxel and the treatment of each class. The keywords replace the
        recipe's classifier, model or treatments (benchmarks, training);
        ``camera_kinds`` are the cell file's (``cameras.module_kinds``)."""
        v = recipe.vision
        return cls(
            classifier=v.classifier.value if classifier is None else classifier,
            model_file=v.model_file if model_file is None else model_file,
            model_sha256=v.model_sha256 if model_sha256 is None else model_sha256,
            min_defect_diameter_mm=v.min_defect_diameter_mm,
            max_object_height_mm=v.max_object_height_mm,
            max_object_length_mm=recipe.product_size.length_mm[1] + SEARCH_LENGTH_MARGIN_MM,
            l_offset_mm=recipe.treatment.l_offset_mm,
            voxel_mm=recipe.planning.voxel_mm,
            treatments=(
                {k: str(dc.treatment) for k, dc in recipe.defects.items()}
                if treatments is None
                else treatments
            ),
            camera_kinds=tuple(str(k) for k in camera_kinds),
        )


def default_settings(classifier: str = "svm", recipe: str = "potato") -> VisionSettings:
    """Settings with the shipped model of ``recipe`` pinned by its sidecar checksum."""
    model = f"config/models/{recipe}_{classifier}.skops"
    sha = pinned_sha256(REPO_ROOT / model)
    return VisionSettings(classifier=classifier, model_file=model, model_sha256=sha)


@dataclass
class Detection:
    """A defect after merging the modules' candidates (B, mm)."""

    defect_class: str
    score: float
    centroid_b: FloatArray
    normal_b: FloatArray
    area_mm2: float
    candidates: list[Candidate]


@dataclass
class Analysis:
    """Intermediate results of one bundle (for training, benchmarks and tests)."""

    model: SurfaceModel
    points_b: FloatArray
    modules: list[ModuleResult]
    candidates: list[Candidate]
    detections: list[Detection]
    timings_ms: dict[str, float]
    dots: list[DotRelief] = field(default_factory=list)


class VisionPipeline:
    """Inspects capture bundles with one calibration, recipe settings and classifier.

    Args:
        calibration: cameras and modules (poses machine -> camera).
        settings: the recipe's vision settings.
        classifier: a fitted model (see :mod:`controller.vision.classifier`); when
            None the settings' model file is loaded (checksum-pinned); pass
            ``False``-like ``classifier=None`` with ``load_model=False`` to run
            without classification (every candidate is dropped).
    """

    def __init__(
        self,
        calibration: Calibration,
        settings: VisionSettings,
        classifier: Any | None = None,
        load_model: bool = True,
    ) -> None:
        self.calibration = calibration
        self.settings = settings
        n_mod = len(calibration.modules)
        if settings.camera_kinds and len(settings.camera_kinds) != n_mod:
            raise ValueError(
                f"cameras.module_kinds lists {len(settings.camera_kinds)} modules, the "
                f"calibration has {n_mod}: give one kind (colour or mono) per module"
            )
        if classifier is None and load_model:
            classifier = load_classifier(settings.model_path(), settings.model_sha256)
        self.classifier = classifier
        if classifier is not None:
            for m in range(n_mod):
                key = view_key(settings.kind_of_module(m), True)
                if classifier_for(classifier, key) is None:
                    raise ClassifierError(
                        f"{settings.model_file}: no classifier for {key} views (module {m} "
                        "of the cell file); retrain it with `controller vision train`"
                    )
        self.modules = [StereoModuleRig(calibration, m) for m in range(len(calibration.modules))]
        # One-time costs paid here rather than by the first object (~80 ms on the
        # reference VM): the disparity bounds of the search height, and OpenCV's
        # tables for the Lab conversion of the LED images.
        for rig in self.modules:
            rig.prepare(settings.max_object_height_mm)
        cv2.cvtColor(np.zeros((1, 1, 3), np.float32), cv2.COLOR_BGR2Lab)
        self.box = SearchBox(
            -(settings.max_object_length_mm + 5.0),
            5.0,
            settings.max_object_halfwidth_mm,
            settings.max_object_height_mm,
        )

    # --- public -------------------------------------------------------------------

    def inspect(self, bundle: CaptureBundle) -> ObjectInspection:
        """Inspect one bundle; never raises (a failure makes the object uninspected)."""
        t0 = time.perf_counter()
        oid = int(getattr(getattr(bundle, "meta", None), "object_id", -1))
        try:
            an = self.analyse(bundle)
            result = self._result(oid, an)
        except (BundleError, ValueError) as exc:
            return ObjectInspection(
                oid,
                InspectionStatus.UNINSPECTED,
                reason=f"bad bundle: {exc}",
                latency_ms=(time.perf_counter() - t0) * 1e3,
            )
        except Exception as exc:  # any failure of the vision code: uninspected
            return ObjectInspection(
                oid,
                InspectionStatus.UNINSPECTED,
                reason=f"vision error: {type(exc).__name__}: {exc}",
                latency_ms=(time.perf_counter() - t0) * 1e3,
            )
        lat = (time.perf_counter() - t0) * 1e3
        return ObjectInspection(
            result.object_id,
            result.status,
            result.goals,
            result.reason,
            result.source,
            lat,
            result.centroid_mm,
            result.size_mm,
            result.surface_mm,
        )

    def analyse(self, bundle: CaptureBundle) -> Analysis:
        """All intermediate results of one bundle.

        Raises:
            BundleError: the bundle does not fit the calibration.
            ValueError: no object found (too few surface points).
        """
        tm: dict[str, float] = {}
        t = time.perf_counter()
        cams = self.calibration.cameras
        bundle.validate(cams[0].size)
        if bundle.meta.camera_count != len(cams):
            raise BundleError(
                f"bundle has {bundle.meta.camera_count} cameras, calibration {len(cams)}"
            )
        self.check_camera_kinds(bundle)
        has_relief = bundle.meta.has_relief
        pat = bundle.meta.pattern_travel_mm
        led = bundle.meta.led_travel_mm
        relief = bundle.meta.relief_travel_mm if has_relief else led
        results: list[ModuleResult] = []
        masks: list[NDArray[np.bool_]] = []
        levels: list[float] = []
        pts_all: list[FloatArray] = []
        # Each module's white balance (applied to the registered windows: the
        # resampling is linear, so it is the same as on the whole images).
        gains = [belt_white_balance(bundle.led[mod.left]) for mod in self.calibration.modules]
        for rig in self.modules:
            mod = self.calibration.modules[rig.module]
            # Object region first: the LED image brought onto the rectified window at a
            # mean height (same camera, so a height error moves it by well under 2 px).
            x0, y0, x1, y1 = rig.window(self.box, pat)
            plane = self._plane_points(rig, x0, y0, x1 - x0, y1 - y0, pat, MASK_REF_HEIGHT_MM, 2)
            reg = self._register(rig, bundle.led[mod.left], plane, led, gains[rig.module])
            mask_half, level = _object_mask(reg, mono=reg.ndim == 2)
            mask_c = (
                cv2.resize(
                    mask_half.astype(np.uint8),
                    (2 * reg.shape[1], 2 * reg.shape[0]),
                    interpolation=cv2.INTER_NEAREST,
                )[: y1 - y0, : x1 - x0]
                > 0
            )
            if mask_c.shape != (y1 - y0, x1 - x0):  # odd window: the half-size mask is short
                full = np.zeros((y1 - y0, x1 - x0), dtype=bool)
                full[: mask_c.shape[0], : mask_c.shape[1]] = mask_c
                mask_c = full
            mask_u8 = mask_c.view(np.uint8)
            if cv2.countNonZero(mask_u8) < 200:
                raise ValueError(f"module {rig.module}: no object in the LED view")
            # Bounding box of the mask's pixels (bx, by: first column and row; bw, bh).
            bx, by, bw, bh = cv2.boundingRect(mask_u8)
            m = 10
            win = (
                max(x0 + bx - m, 0),
                max(y0 + by - m, 0),
                min(x0 + bx + bw + m, rig.size[0]),
                min(y0 + by + bh + m, rig.size[1]),
            )
            res = rig.compute(
                bundle.pattern[mod.left],
                bundle.pattern[mod.right],
                win,
                self.settings.max_object_height_mm,
                pat,
            )
            # The object mask over the stereo window (which may reach past the LED
            # window by the margin): outside the LED window nothing is object.
            mask = np.zeros((win[3] - win[1], win[2] - win[0]), dtype=bool)
            sy0, sx0 = max(win[1] - y0, 0), max(win[0] - x0, 0)
            sy1 = min(win[3] - y0, mask_c.shape[0])
            sx1 = min(win[2] - x0, mask_c.shape[1])
            if sy1 > sy0 and sx1 > sx0:
                dy, dx = sy0 - (win[1] - y0), sx0 - (win[0] - x0)
                mask[dy : dy + sy1 - sy0, dx : dx + sx1 - sx0] = mask_c[sy0:sy1, sx0:sx1]
            mask = cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            p = res.points_b
            ok = mask & np.isfinite(p[..., 0]) & (p[..., 2] > 1.5)
            results.append(res)
            masks.append(mask)
            levels.append(level)
            pts_all.append(p[ok].astype(np.float64))
        tm["stereo"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        points = np.concatenate(pts_all, axis=0) if pts_all else np.zeros((0, 3))
        model = fit_surface(points)
        tm["surface"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        candidates: list[Candidate] = []
        dots: list[DotRelief] = []
        for rig, res, mask, level in zip(self.modules, results, masks, levels, strict=True):
            mod = self.calibration.modules[rig.module]
            cands, dr = self._module_defects(
                rig,
                res,
                mask,
                level,
                (bundle.led[mod.left], bundle.relief[mod.left] if has_relief else None),
                model,
                pat,
                (led, relief),
                gains[rig.module],
            )
            candidates += cands
            dots.append(dr)
        tm["defects"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        detections = self._classify_and_merge(candidates, model, has_relief)
        tm["classify"] = (time.perf_counter() - t) * 1e3
        return Analysis(model, points, results, candidates, detections, tm, dots)

    def check_camera_kinds(self, bundle: CaptureBundle) -> None:
        """Refuse a bundle whose LED images are not of the cell's camera kinds.

        Raises:
            BundleError: naming the image, what it holds and what the cell file says.
        """
        for m, mod in enumerate(self.calibration.modules):
            want = self.settings.kind_of_module(m)
            for cam in (mod.left, mod.right):
                if cam >= len(bundle.led):
                    continue
                got = bundle.led_kind(cam)
                if got != want:
                    what = "grey (Mono8)" if got == MONO else "colour (BGR8)"
                    raise BundleError(
                        f"cam{cam}_led.png is {what} but the cell file gives module {m} "
                        f"{want} cameras (cameras.module_kinds[{m}] = {want})"
                    )

    # --- steps --------------------------------------------------------------------

    def _plane_points(
        self,
        rig: StereoModuleRig,
        x0: int,
        y0: int,
        w: int,
        h: int,
        travel: float,
        z: float,
        step: int = 1,
    ) -> FloatArray:
        """B points where the window's rays (every ``step`` px) meet the plane at z."""
        origin = rig.origin_m
        rays = rig.rays_window(x0, y0, x0 + w, y0 + h, step)
        t = (z - origin[2]) / np.minimum(rays[..., 2], -1e-6)
        p = origin + rays * t[..., None]
        p[..., 0] -= travel
        return np.asarray(p, dtype=np.float64)

    def _register(
        self,
        rig: StereoModuleRig,
        led_img: NDArray[np.uint8],
        points_b: FloatArray,
        led: float,
        gains: FloatArray | None = None,
    ) -> NDArray[np.uint8]:
        """The LED image resampled at the pixels of the rectified window whose B points
        are ``points_b`` (h, w, 3): undoes the belt travel between the exposures; its
        channels scaled by ``gains`` (white balance, see :func:`belt_white_balance`)."""
        qy = np.ascontiguousarray(points_b[..., 1])
        qz = np.ascontiguousarray(points_b[..., 2])
        u, v = rig.left.project_xyz(points_b[..., 0] + led, qy, qz)
        out = cv2.remap(led_img, u.astype(np.float32), v.astype(np.float32), cv2.INTER_LINEAR)
        return _balanced(np.asarray(out, dtype=np.uint8), gains)

    def _module_defects(
        self,
        rig: StereoModuleRig,
        res: ModuleResult,
        mask0: NDArray[np.bool_],
        level: float,
        images: tuple[NDArray[np.uint8], NDArray[np.uint8] | None],
        model: SurfaceModel,
        pat: float,
        travel: tuple[float, float],
        gains: FloatArray | None = None,
    ) -> tuple[list[Candidate], DotRelief]:
        """Candidates of one module: ``images`` its left camera's LED and relief
        images (None: a two-exposure bundle), ``travel`` the belt travel (mm) at those
        two exposures, ``gains`` their white balance."""
        led_img, relief_img = images
        led, relief = travel
        h, w = res.disparity.shape
        disp = res.disparity
        valid = np.isfinite(disp) & mask0
        d0 = np.where(valid, disp, 0.0).astype(np.float32)
        wv = valid.astype(np.float32)
        num = cv2.GaussianBlur(d0, (0, 0), 1.2)
        den = cv2.GaussianBlur(wv, (0, 0), 1.2)
        dsm = np.where(den > 0.3, num / np.maximum(den, 1e-6), np.nan)
        # Per-pixel work on the mask's pixels only (row-major, as ``inm`` selects).
        my, mx = np.nonzero(mask0)
        raw_in = rig.rect_pixels_to_b(
            (mx + res.x0).astype(np.float64), (my + res.y0).astype(np.float64), dsm[my, mx], pat
        )
        # Keep measured points that agree with the closed surface along their own ray;
        # elsewhere (holes, dark spots where the laser grid matched one period off) take
        # the closed surface's hit.
        inm = mask0.reshape(-1)
        origin_m = rig.origin_m
        rays = rig.rays_window(res.x0, res.y0, res.x0 + w, res.y0 + h)[my, mx]
        origin_b = origin_m - np.array([pat, 0.0, 0.0])
        t_raw = row_norm(raw_in - origin_b)
        # Radial deviation first: a point this close to the surface agrees with it along
        # its ray too (no ray cast needed); the others are cast against the surface.
        fin = np.flatnonzero(np.isfinite(t_raw))
        dev_in = np.full(t_raw.shape[0], np.nan)
        if fin.size:
            rm, rp = model.radius_at(raw_in[fin])
            dev_in[fin] = rp - rm
        close = np.abs(dev_in) < CLOSE_MM
        t_mod = t_raw.copy()
        far = ~close
        t_mod[far] = model.raycast(origin_b, rays[far], t_hint=t_raw[far])
        agree = np.abs(t_raw - t_mod) < MAX_DEVIATION_MM
        sel = np.where(agree, t_raw, t_mod)
        pts = np.full((h * w, 3), np.nan)
        pts[inm] = origin_b + rays * sel[:, None]
        good = np.zeros(h * w, bool)
        good[np.flatnonzero(inm)[agree]] = True
        dev = np.full(h * w, np.nan)
        dev[inm] = np.where(agree, dev_in, np.nan)
        pts = pts.reshape(h, w, 3)
        on_obj = mask0 & np.isfinite(pts[..., 0]) & (pts[..., 2] > 0.5)
        reg_pts = pts.copy()
        off_obj = ~on_obj
        reg_pts[off_obj] = rig.belt_points_b(res.x0, res.y0, w, h, pat, where=off_obj)
        reg = self._register(rig, led_img, reg_pts, led, gains)
        reg_relief = (
            None if relief_img is None else self._register(rig, relief_img, reg_pts, relief, gains)
        )
        mask = _object_mask(reg, level, mono=reg.ndim == 2)[0] & on_obj
        pts[~mask] = np.nan
        dev_img = np.where(good & mask.reshape(-1), dev, np.nan).reshape(h, w).astype(np.float32)
        # Normals, view directions and pixel footprints (NaN off the mask).
        okm = mask.reshape(-1)
        fm = pts.reshape(-1, 3)[okm]
        normals = np.full((h * w, 3), np.nan, np.float32)
        view = np.full((h * w, 3), np.nan, np.float32)
        area = np.full(h * w, np.nan, np.float32)
        if fm.shape[0]:
            nrm_m = model.normal_at(fm)
            cam_b = rig.left.centre_m - np.array([pat, 0.0, 0.0])
            view_m = cam_b - fm
            dist = row_norm(view_m)
            view_m /= np.maximum(dist, 1e-9)[:, None]
            cosv = np.abs(row_dot(nrm_m, view_m))
            # Footprint of a pixel: (range / f)^2 / cos(view, normal).
            area[okm] = (dist / rig.f) ** 2 / np.maximum(cosv, 0.2)
            normals[okm] = nrm_m
            view[okm] = view_m
        area_img = area.reshape(h, w)
        # Image direction of +Z at the object's centre.
        c = model.centre_b + np.array([pat, 0.0, 0.0])
        pr = rig.to_rect(np.stack([c, c + np.array([0.0, 0.0, 10.0])]))
        up = (pr[1, :2] / pr[1, 2]) - (pr[0, :2] / pr[0, 2])
        up = up / max(float(np.linalg.norm(up)), 1e-9)
        # ... and of -X (towards the raking LED, upstream).
        pr = rig.to_rect(np.stack([c, c - np.array([10.0, 0.0, 0.0])]))
        toward = (pr[1, :2] / pr[1, 2]) - (pr[0, :2] / pr[0, 2])
        toward = toward / max(float(np.linalg.norm(toward)), 1e-9)
        dr = self._dot_relief(rig, res, mask0, model, pat)
        relief_mm, relief_z, cover = relief_images(dr, (h, w))
        cands = find_candidates(
            reg,
            mask,
            pts.astype(np.float32),
            dev_img,
            area_img,
            normals.reshape(h, w, 3),
            view.reshape(h, w, 3),
            up,
            rig.module,
            relief_mm=relief_mm,
            relief_z=relief_z,
            dot_cover=cover,
            relief_bgr=reg_relief,
            toward_light=toward,
        )
        # Put each centroid back on the measured surface (the mean of a curved patch lies
        # inside it): keep its direction from the centre, take the measured radius of
        # the pixels whose points lie near that direction.
        for cand in cands:
            ys, xs = cand.pixels
            cand.centroid_b = _onto_surface(cand.centroid_b, pts, model.centre_b, (ys, xs))
            if cand.shading_centroid_b is not None:
                cand.shading_centroid_b = _onto_surface(
                    cand.shading_centroid_b, pts, model.centre_b, cand.shading_pixels
                )
        return cands, dr

    def _dot_relief(
        self,
        rig: StereoModuleRig,
        res: ModuleResult,
        mask: NDArray[np.bool_],
        model: SurfaceModel,
        pat: float,
    ) -> DotRelief:
        """The window's laser dots triangulated one by one and their relief
        (:mod:`controller.vision.dots`)."""
        h, w = res.disparity.shape
        lx, ly = detect_dots(res.rect_pattern)
        iy = np.clip(np.rint(ly).astype(np.int64), 0, h - 1)
        ix = np.clip(np.rint(lx).astype(np.int64), 0, w - 1)
        on = mask[iy, ix]
        lx, ly, iy, ix = lx[on], ly[on], iy[on], ix[on]
        if res.rect_right.size == 0 or lx.size == 0:
            none = np.zeros(0)
            return dot_relief(none, none, none, np.zeros((0, 3)), model)
        rx, ry = detect_dots(res.rect_right)
        rx = rx + (res.right_x0 - res.x0)
        disp = res.disparity
        valid = np.isfinite(disp)
        num = cv2.GaussianBlur(np.where(valid, disp, 0.0).astype(np.float32), (0, 0), 3.0)
        den = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), 3.0)
        num_d, den_d = num[iy, ix], den[iy, ix]
        prior = np.where(den_d > 0.1, num_d / np.maximum(den_d, 1e-6), np.nan)
        d = match_dots(lx, ly, rx, ry, prior)
        pts = rig.rect_pixels_to_b(lx + res.x0, ly + res.y0, d, pat)
        return dot_relief(lx, ly, d, pts, model)

    def classify(
        self, cands: list[Candidate], relief: bool
    ) -> tuple[list[str], NDArray[np.float64]]:
        """Class names and (N, classes) probabilities of candidates, each by the
        classifier of its view (its module's camera kind, and ``relief``: whether the
        bundle has the relief exposure) on that view's features.

        Raises:
            ValueError: the model has no classifier for a view the cell has.
        """
        assert self.classifier is not None
        keys = [view_key(self.settings.kind_of_module(c.module), relief) for c in cands]
        subs: dict[str, Any] = {}
        for key in dict.fromkeys(keys):
            sub = classifier_for(self.classifier, key)
            if sub is None:
                raise ValueError(
                    f"model {self.settings.model_file} has no classifier for {key} views "
                    "(retrain it with `controller vision train`)"
                )
            subs[key] = sub
        classes = sorted({str(c) for sub in subs.values() for c in sub.classes_})
        proba = np.zeros((len(cands), len(classes)))
        for key, sub in subs.items():
            rows = [i for i, k in enumerate(keys) if k == key]
            feats = np.stack([cands[i].features for i in rows])
            if key != VIEW_KEYS[0]:  # all features for colour views with the relief image
                feats = feats[:, feature_columns(key)]
            _, p = predict(sub, feats)
            cols = [classes.index(str(c)) for c in sub.classes_]
            proba[np.ix_(rows, cols)] = p
        return classes, proba

    def _classify_and_merge(
        self, cands: list[Candidate], model: SurfaceModel, relief: bool = True
    ) -> list[Detection]:
        if not cands or self.classifier is None:
            return []
        classes, proba = self.classify(cands, relief)
        shift = np.array([PRIOR_SHIFT.get(c, 1.0) for c in classes])
        proba = proba * shift[None, :]
        proba /= np.maximum(proba.sum(axis=1, keepdims=True), 1e-12)
        # Cluster candidates of the same defect (seen by both modules, or a bump's two
        # flanks in one view).
        n = len(cands)
        top = [classes[int(k)] for k in np.argmax(proba, axis=1)]
        parent = list(range(n))

        def find(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for i in range(n):
            for j in range(i + 1, n):
                same_view = cands[i].module == cands[j].module
                if same_view and not (top[i] in SAME_VIEW_MERGE and top[i] == top[j]):
                    continue
                di = 2 * math.sqrt(cands[i].area_mm2 / math.pi)
                dj = 2 * math.sqrt(cands[j].area_mm2 / math.pi)
                lim = SAME_VIEW_MERGE_SHARE * (di + dj) if same_view else max(3.0, 0.35 * (di + dj))
                if np.linalg.norm(cands[i].centroid_b - cands[j].centroid_b) < lim:
                    parent[find(i)] = find(j)
        groups: dict[int, list[int]] = {}
        for i in range(n):
            groups.setdefault(find(i), []).append(i)
        dets: list[Detection] = []
        min_d = 0.7 * self.settings.min_defect_diameter_mm
        for members in groups.values():
            wts = np.array([max(cands[i].view_cos, 0.05) ** 2 for i in members])
            pr = (proba[members] * wts[:, None]).sum(axis=0) / wts.sum()
            k = int(np.argmax(pr))
            cls = classes[k]
            if cls == NONE_CLASS:
                continue
            single_view = len({cands[i].module for i in members}) == 1
            if single_view and pr[k] < MIN_SINGLE_VIEW_SCORE:
                continue
            # The centroid leans harder to the module that sees the defect squarely
            # (weights view_cos^4): a grazing view's region is foreshortened, shifted.
            # Each member counts by its own probability of the class too: a group can
            # hold a region beside the defect that its classifier does not take for it
            # (see MEMBER_SUPPORT), which is not where the defect is.
            cw = wts * wts * _support(proba[members, k])
            cents = np.stack([_centroid_of(cands[i], cls) for i in members])
            cen = (cents * cw[:, None]).sum(0) / cw.sum()
            best = members[int(np.argmax(cw))]
            area = cands[best].area_mm2
            if 2.0 * math.sqrt(area / math.pi) < min_d:
                continue
            if cls in ON_CLOSED_SURFACE:
                q = cen - model.centre_b
                dq = q / max(float(np.linalg.norm(q)), 1e-9)
                cen = model.centre_b + dq * float(model.surface.radius_at(dq[None, :])[0])
            nrm = model.normal_at(cen[None, :])[0]
            if cls in ON_CLOSED_SURFACE:
                cen = cen + CLOSED_SURFACE_LIFT_MM * nrm
            # Stereo smooths relief: the measured surface lies above a dent's bottom and
            # below a bump's top.
            r_meas = math.sqrt(area / math.pi)
            off = RELIEF_OFFSET.get(cls, 0.0)
            if off:
                cen = cen + off * r_meas * nrm
            if cls == "dent":
                cen = cen - dent_depth_below_measured(r_meas) * nrm
            # The shaded flank of a relief defect pulls its region downstream (bump)
            # or upstream (dent) of the centre.
            up_shift = UPSTREAM_SHIFT.get(cls, 0.0)
            tx = np.array([1.0, 0.0, 0.0]) - nrm[0] * nrm
            ntx = float(np.linalg.norm(tx))
            if up_shift and ntx > 0.2:
                cen = cen - up_shift * r_meas * tx / ntx
            # ... and the overhead LED shades a dent's up-slope inner wall: on a flank
            # its region leans up the slope (see DOWNSLOPE_SHIFT).
            down = DOWNSLOPE_SHIFT.get(cls, 0.0)
            if down:
                tz = np.array([0.0, 0.0, 1.0]) - nrm[2] * nrm
                cen = cen - down * r_meas * float(np.linalg.norm(tz)) * tz
            dets.append(
                Detection(cls, float(pr[k]), cen, nrm, float(area), [cands[i] for i in members])
            )
        return [d for d in dets if not _dent_rim(d, dets)]

    def _result(self, oid: int, an: Analysis) -> ObjectInspection:
        goals: list[DefectGoal] = []
        lo = self.settings.l_offset_mm
        for det in an.detections:
            tr = self.settings.treatment_of(det.defect_class)
            if tr is Treatment.IGNORE:
                continue
            s = _v3(det.centroid_b)
            n = _v3(det.normal_b)
            goal, approach = goal_for(s, n, tr, lo)
            r = float(math.sqrt(det.area_mm2 / math.pi))
            goals.append(
                DefectGoal(
                    defect_id=len(goals),
                    defect_class=det.defect_class,
                    treatment=tr,
                    surface_mm=s,
                    normal=n,
                    goal_mm=goal,
                    approach_dir=approach,
                    radius_mm=r,
                    area_mm2=det.area_mm2,
                    score=det.score,
                    uncertainty_mm=location_uncertainty_mm(det),
                )
            )
        pts = an.model.sample_points()
        lo_p, hi_p = pts.min(axis=0), pts.max(axis=0)
        # One read-only float array, as ObjectInspection documents: the cell adds a belt
        # shift to it for the planner, and it adds no objects for the worker's garbage
        # collector to scan.
        surface = np.array(pts, dtype=np.float64, order="C")
        surface.flags.writeable = False
        return ObjectInspection(
            object_id=oid,
            status=InspectionStatus.OK,
            goals=tuple(goals),
            centroid_mm=_v3(pts.mean(axis=0)),
            size_mm=_v3(hi_p - lo_p),
            surface_mm=surface,
        )


def location_uncertainty_mm(det: Detection) -> float:
    """How far (mm) the true centre of ``det`` may be from its located one (see
    ``LOCATION_UNCERTAINTY`` and ``GRAZING_UNCERTAINTY_MM``)."""
    r = math.sqrt(det.area_mm2 / math.pi)
    share, plus = LOCATION_UNCERTAINTY.get(det.defect_class, (0.0, 0.0))
    unsure = share * r + plus if share or plus else 0.0
    if det.defect_class in GRAZING_CLASSES and det.candidates:
        one_view = len({c.module for c in det.candidates}) == 1
        if one_view and max(c.view_cos for c in det.candidates) < GRAZING_VIEW_COS:
            unsure = max(unsure, GRAZING_UNCERTAINTY_MM)
    return unsure


def dent_depth_below_measured(r_mm: float) -> float:
    """How far (mm) a dent of measured radius ``r_mm`` has its bottom below the
    measured surface (see ``DENT_DEPTH_SHARE``)."""
    w2 = STEREO_SMOOTHING_MM**2
    return DENT_DEPTH_SHARE * r_mm * w2 / (0.25 * r_mm * r_mm + w2)


def _support(p: FloatArray) -> FloatArray:
    """Weights of a group's members in its location and size from their own
    probabilities ``p`` of the group's class: ``p`` itself, members under
    ``MEMBER_SUPPORT`` of the best member's left out (all of them where none is sure)."""
    top = float(p.max())
    if top <= 0.0:
        return np.ones_like(p)
    return np.where(p >= MEMBER_SUPPORT * top, p, 0.0)


def _dent_rim(det: Detection, dets: list[Detection]) -> bool:
    """Whether the bump detection ``det`` is the rim of one of the dent detections in
    ``dets`` (see ``DENT_RIM_SHARE``)."""
    if det.defect_class != "bump":
        return False
    r = math.sqrt(det.area_mm2 / math.pi)
    mods = {c.module for c in det.candidates}
    for other in dets:
        if other.defect_class != "dent" or other.score < det.score:
            continue
        if not mods & {c.module for c in other.candidates}:
            continue
        reach = DENT_RIM_SHARE * (r + math.sqrt(other.area_mm2 / math.pi))
        if float(np.linalg.norm(other.centroid_b - det.centroid_b)) < reach:
            return True
    return False


def _centroid_of(cand: Candidate, cls: str) -> FloatArray:
    """A candidate's centroid for a detection of class ``cls``: for the classes of
    ``PEAK_CENTROID`` its response peak, else its shading centroid (where it has them)."""
    if cls in PEAK_CENTROID:
        if cand.peak_b is not None:
            return cand.peak_b
        if cand.shading_centroid_b is not None:
            return cand.shading_centroid_b
    return cand.centroid_b


def _onto_surface(
    p: FloatArray,
    pts: FloatArray,
    centre: FloatArray,
    pixels: tuple[NDArray[np.intp], NDArray[np.intp]] | None,
    cone_mm: float = 1.5,
) -> FloatArray:
    """``p`` moved along its direction from ``centre`` onto the measured points
    ``pts`` (h, w, 3): the median radius of the points within ``cone_mm`` of that ray
    (of ``pixels`` if given, else of all)."""
    cand = pts[pixels] if pixels is not None else pts.reshape(-1, 3)
    cand = cand[np.isfinite(cand[:, 0])]
    q = p - centre
    nq = float(np.linalg.norm(q))
    if nq < 1e-6 or cand.shape[0] == 0:
        return p
    d = q / nq
    rel = cand - centre
    along = rel @ d
    perp = row_norm(rel - along[:, None] * d)
    near = (perp < cone_mm) & (along > 0)
    if near.sum() < 3:
        near = perp < 2.0 * cone_mm
        if near.sum() < 3:
            return p
    return np.asarray(centre + d * float(np.median(along[near])), dtype=np.float64)


def _v3(v: FloatArray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def belt_white_balance(img: NDArray[np.uint8]) -> FloatArray | None:
    """Per-channel gains (B, G, R; G's 1) that give the belt in a colour LED image
    its colour (``BELT_BGR_OVER_G``); None for a grey image. The belt: the darker half
    of the image's pixels (every 4th row and column), by their median per channel."""
    if img.ndim == 2:
        return None
    sub = img[::4, ::4].reshape(-1, 3)
    s = sub.astype(np.int32).sum(axis=1)
    dark = sub[s <= np.median(s)].astype(np.float64)
    if dark.shape[0] < 100:
        return None
    med = np.maximum(np.median(dark, axis=0), 1.0)
    return np.asarray(BELT_BGR_OVER_G, np.float64) * med[1] / med


def _balanced(img: NDArray[np.uint8], gains: FloatArray | None) -> NDArray[np.uint8]:
    """``img`` with its channels scaled by ``gains`` (rounded, saturated); as it is
    for None or gains within 2 % of one."""
    if gains is None or np.all(np.abs(gains - 1.0) < 0.02):
        return img
    return np.asarray(cv2.transform(img, np.diag(gains).astype(np.float32)), np.uint8)


def _object_mask(
    reg_bgr: NDArray[np.uint8], level: float | None = None, mono: bool = False
) -> tuple[NDArray[np.bool_], float]:
    """The object in a registered LED window, by contour.

    Colour (BGR): the belt is dark and grey, skin (and its defects) coloured:
    threshold the colour saturation (Otsu over the window, and at least
    ``BELT_SAT_SPREADS`` robust spreads above the belt's, unless ``level`` is given),
    together with the brightness above twice the belt's. Grey (``mono``, or a 2-D
    image): threshold the brightness (Otsu over the window unless ``level`` is given:
    pass the level of the wide window for a tight one, whose pixels are mostly skin).
    Then close small gaps, fill the largest outer contour. Returns (mask, threshold
    used: saturation for colour, brightness for grey).
    """
    if mono or reg_bgr.ndim == 2:
        grey = reg_bgr if reg_bgr.ndim == 2 else cv2.cvtColor(reg_bgr, cv2.COLOR_BGR2GRAY)
        grey_b = np.asarray(cv2.GaussianBlur(grey, (5, 5), 1.2), np.uint8)
        if level is None:
            # Otsu splits belt from lit skin; the skin's shaded flanks near the belt
            # are darker than that split, so the level is the belt's brightness plus
            # MONO_BELT_SPREADS robust spreads of it (its texture), no higher than Otsu.
            otsu, _ = cv2.threshold(grey_b, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
            belt = grey_b[grey_b <= otsu].astype(np.float64)
            if belt.size:
                med = float(np.median(belt))
                mad = 1.4826 * float(np.median(np.abs(belt - med)))
                level = min(float(otsu), med + MONO_BELT_SPREADS * max(mad, 1.0))
            else:
                level = float(otsu)
        th_g = (grey_b > max(level, 12.0)).astype(np.uint8) * 255
        return _largest_filled(th_g), float(level)
    hsv = cv2.cvtColor(cv2.GaussianBlur(reg_bgr, (5, 5), 1.2), cv2.COLOR_BGR2HSV)
    sat = hsv[..., 1]
    val = hsv[..., 2]
    # The belt: the pixels darker than the brightness's Otsu split.
    otsu_v, _ = cv2.threshold(val, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    on_belt = val <= otsu_v
    if level is None:
        otsu, _ = cv2.threshold(sat, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        level = float(otsu)
        # A skin about as grey as the belt (a pale or tinted one) leaves Otsu splitting
        # the belt's own saturation: the level is at least BELT_SAT_SPREADS robust
        # spreads above the belt's saturation, and the brightness cue below finds
        # that skin.
        belt_s = sat[on_belt].astype(np.float64)
        if belt_s.size:
            med = float(np.median(belt_s))
            mad = 1.4826 * float(np.median(np.abs(belt_s - med)))
            level = max(level, med + BELT_SAT_SPREADS * max(mad, 1.0))
    dim = on_belt & (sat <= level)
    belt_v = float(np.median(val[dim])) if np.any(dim) else 0.0
    th0 = (((sat > level) & (val > 12)) | (val > 2.0 * belt_v + 20.0)).astype(np.uint8) * 255
    return _largest_filled(th0), float(level)


def _largest_filled(th0: NDArray[np.uint8]) -> NDArray[np.bool_]:
    """``th0`` (0 / 255) closed by a 5 px square, its largest outer contour filled."""
    th = np.asarray(cv2.morphologyEx(th0, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)), np.uint8)
    contours, _ = cv2.findContours(th, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = np.zeros(th0.shape, np.uint8)
    if contours:
        big = max(contours, key=cv2.contourArea)
        cv2.drawContours(out, [big], -1, 255, thickness=cv2.FILLED)
    return np.asarray(out > 0)
