"""Recipes: one YAML file per product, loaded into frozen, typed objects.

A recipe says how to run the cell for a product: belt speed, product size,
camera/light timing, which defect classes to treat and how, the classifier model
(pinned by its sha256), the goal offset, the voxel size and the scheduling policy.
:func:`load_recipe` checks each field's rule and the rules that tie fields together
(the paper's ``l_offset > sqrt(3) * voxel size``), and :func:`check_against_cell`
the rules that need the machine (belt speed within the belt's limit, the camera
sequence fitting between the light barrier and the window).
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controller.configuration.cell import CellConfig
from controller.configuration.schema import (
    NAME_RULE,
    ConfigError,
    ConfigIssue,
    at_least,
    cross_check,
    load,
    path_text,
    rule,
    safe_name,
)
from controller.goals import DefectGoal, Treatment, goal_offset_ok, min_goal_offset_mm


class Classifier(enum.StrEnum):
    SVM = "svm"
    KNN = "knn"


class SchedulingPolicy(enum.StrEnum):
    """How a tool station picks its next defect (docs/operations.md, "Scheduling")."""

    EDF = "edf"
    """Earliest deadline (end of the station's window) first."""
    FIFO = "fifo"
    """Oldest defect first, waiting for it."""
    TOUR = "tour"
    """The shortest approach that leaves the earliest-deadline defect its time."""


class DivertWhen(enum.StrEnum):
    """Which finished objects the diverter pushes off the line."""

    UNINSPECTED = "uninspected"
    """No vision result (worker crashed or hung, camera or bundle broken, too close)."""
    MISSED = "missed"
    """At least one defect to treat was not treated."""


@dataclass(frozen=True)
class SortingSettings:
    divert: tuple[DivertWhen, ...] = ()
    divert_on_abort: bool = field(
        default=False,
        metadata=rule(
            doc="the diverter's safe state while the cell aborts (e-stop, guard door, faults):"
            " false = closed, true = open (everything leaving the belt is rejected)"
        ),
    )


# Physical bounds (docs/operations.md, "Bounds"): what a potato or apple line can
# mean, with room to spare; beyond them a value is a typo or an attack.
MAX_PRODUCT_MM = 500.0
MAX_BELT_SPEED_MM_S = 2000.0
MAX_TIME_S = 10.0
MAX_FEED_MM_S = 2000.0


def _range_upto(limit: float) -> Callable[[tuple[float, float]], str | None]:
    def check(value: tuple[float, float]) -> str | None:
        lo, hi = value
        if lo <= 0:
            return "must be positive"
        if lo > hi:
            return "must be [min, max] with min <= max"
        if hi > limit:
            return f"must be <= {limit:g} (mm)"
        return None

    return check


_range = _range_upto(MAX_PRODUCT_MM)


@dataclass(frozen=True)
class AdaptiveSpeedSettings:
    """The belt-speed policy (docs/operations.md, "Adaptive belt speed"): the scan slows
    the belt while the tool stations cannot finish the defects they know of at the
    current speed, and speeds it up again when they can."""

    min_mm_s: float = field(
        metadata=rule(gt=0, le=MAX_BELT_SPEED_MM_S, doc="slowest speed the policy sets")
    )
    max_mm_s: float = field(
        metadata=rule(
            gt=0,
            le=MAX_BELT_SPEED_MM_S,
            doc="fastest speed the policy sets (an operator's lower setpoint caps it)",
        )
    )
    step_mm_s: float = field(
        default=25.0, metadata=rule(gt=0, le=500, doc="the speeds it chooses from, mm/s apart")
    )
    hold_s: float = field(
        default=2.0,
        metadata=rule(
            ge=0, le=MAX_TIME_S, doc="time after a change before the belt may speed up (s)"
        ),
    )
    every_s: float = field(
        default=0.1, metadata=rule(gt=0, le=MAX_TIME_S, doc="how often it decides (s)")
    )


@dataclass(frozen=True)
class BeltSettings:
    speed_mm_s: float = field(metadata=rule(gt=0, le=MAX_BELT_SPEED_MM_S))
    ramp_mm_s2: float = field(default=500.0, metadata=rule(gt=0, le=20_000))
    min_speed_mm_s: float | None = field(
        default=None,
        metadata=rule(
            gt=0,
            le=MAX_BELT_SPEED_MM_S,
            doc="slowest belt speed setpoint an operator may set at run time"
            " (default: a quarter of speed_mm_s)",
        ),
    )
    max_speed_mm_s: float | None = field(
        default=None,
        metadata=rule(
            gt=0,
            le=MAX_BELT_SPEED_MM_S,
            doc="fastest belt speed setpoint an operator may set at run time"
            " (default: speed_mm_s, the speed the recipe was checked at)",
        ),
    )
    adaptive: AdaptiveSpeedSettings | None = field(
        default=None,
        metadata=rule(doc="the belt-speed policy; absent: the belt runs at the setpoint"),
    )

    def speed_range_mm_s(self) -> tuple[float, float]:
        """The run-time belt speed setpoint's range (mm/s), before the cell's limit."""
        lo = self.min_speed_mm_s if self.min_speed_mm_s is not None else self.speed_mm_s / 4.0
        hi = self.max_speed_mm_s if self.max_speed_mm_s is not None else self.speed_mm_s
        return lo, hi


@dataclass(frozen=True)
class ProductSettings:
    """The product's size range (mm) and the light-barrier debounce."""

    length_mm: tuple[float, float] = field(metadata=rule(check=_range))
    width_mm: tuple[float, float] = field(metadata=rule(check=_range))
    height_mm: tuple[float, float] = field(metadata=rule(check=_range_upto(300.0)))
    min_length_mm: float = field(default=20.0, metadata=rule(gt=0, le=MAX_PRODUCT_MM))
    min_gap_mm: float = field(default=5.0, metadata=rule(gt=0, le=200))
    min_spacing_mm: float = field(default=30.0, metadata=rule(ge=0, le=2 * MAX_PRODUCT_MM))


@dataclass(frozen=True)
class CameraSettings:
    frame_interval_s: float = field(default=1.0 / 49.0, metadata=rule(gt=0, le=1.0))
    trigger_offset_mm: float = field(default=0.0, metadata=rule(ge=-1000, le=1000))
    idle_laser: bool = False
    idle_led: bool = False
    trigger_pulse_cycles: int = field(default=1, metadata=rule(ge=1, le=100))


@dataclass(frozen=True)
class VisionSettings:
    classifier: Classifier = Classifier.SVM
    model_file: str = field(default="", metadata=rule(check=path_text()))
    model_sha256: str = field(
        default="",
        metadata=rule(
            check=lambda v: (
                None
                if v == "" or (len(v) == 64 and all(c in "0123456789abcdef" for c in v))
                else "must be 64 lowercase hex digits (sha256)"
            )
        ),
    )
    min_defect_diameter_mm: float = field(default=3.0, metadata=rule(gt=0, le=100))
    max_object_height_mm: float = field(default=60.0, metadata=rule(gt=0, le=300))
    timeout_s: float = field(default=0.6, metadata=rule(gt=0, le=MAX_TIME_S))


@dataclass(frozen=True)
class DefectClass:
    treatment: Treatment


@dataclass(frozen=True)
class WaterJetSettings:
    """Water-jet cut: the jet (pointing down) spirals over the defect disc, out to its
    radius plus ``coverage_margin_mm``; with ``cover_uncertainty``, plus what the
    goal's ``uncertainty_mm`` exceeds the treatment tolerance by (at most
    ``uncertainty_max_mm``)."""

    feed_mm_s: float = field(default=150.0, metadata=rule(gt=0, le=MAX_FEED_MM_S))
    coverage_margin_mm: float = field(default=1.0, metadata=rule(ge=0, le=20))
    pitch_mm: float = field(default=2.0, metadata=rule(gt=0, le=20, check=at_least(0.1)))
    cover_uncertainty: bool = False
    uncertainty_max_mm: float = field(default=4.0, metadata=rule(gt=0, le=20))

    def spiral_radius_mm(self, goal: DefectGoal, tolerance_mm: float) -> float:
        """How far out the spiral goes for ``goal`` (mm)."""
        r = goal.radius_mm + self.coverage_margin_mm
        if self.cover_uncertainty:
            r += min(max(goal.uncertainty_mm - tolerance_mm, 0.0), self.uncertainty_max_mm)
        return r


@dataclass(frozen=True)
class MillSettings:
    """Milling plunge along the approach direction to the depth, then retract. With
    ``pocket``, a goal whose centre the vision is unsure of by more than the treatment
    tolerance (its ``uncertainty_mm``) is milled as a pocket at the depth: a spiral
    across the approach out to ``uncertainty - tolerance`` (at most ``pocket_max_mm``
    and the defect's radius), ``pocket_pitch_mm`` between turns."""

    depth_mm: float = field(default=3.0, metadata=rule(gt=0, le=20))
    feed_mm_s: float = field(default=60.0, metadata=rule(gt=0, le=500))
    dwell_s: float = field(default=0.03, metadata=rule(ge=0, le=5))
    pocket: bool = False
    pocket_pitch_mm: float = field(default=2.0, metadata=rule(ge=0.1, le=20))
    pocket_max_mm: float = field(default=3.0, metadata=rule(gt=0, le=20))

    def pocket_radius_mm(self, goal: DefectGoal, tolerance_mm: float) -> float:
        """The pocket's radius for ``goal`` (0: a plunge only)."""
        if not self.pocket:
            return 0.0
        r = min(goal.uncertainty_mm - tolerance_mm, self.pocket_max_mm, goal.radius_mm)
        return max(r, 0.0)


@dataclass(frozen=True)
class TreatmentSettings:
    l_offset_mm: float = field(metadata=rule(gt=0, le=100))
    tolerance_mm: float = field(default=1.0, metadata=rule(gt=0, le=20))
    water_jet: WaterJetSettings = field(default_factory=WaterJetSettings)
    mill: MillSettings = field(default_factory=MillSettings)


@dataclass(frozen=True)
class PlanningSettings:
    voxel_mm: float = field(default=4.0, metadata=rule(gt=0, le=50, check=at_least(0.1)))
    method: str = field(
        default="complete", metadata=rule(choices=("complete", "greedy", "three_move"))
    )
    timeout_s: float = field(default=0.1, metadata=rule(gt=0, le=MAX_TIME_S))


@dataclass(frozen=True)
class SchedulingSettings:
    policy: SchedulingPolicy = SchedulingPolicy.EDF
    margin_s: float = field(default=0.05, metadata=rule(ge=0, le=MAX_TIME_S))
    window_entry_margin_mm: float = field(default=0.0, metadata=rule(ge=-1000, le=1000))
    window_exit_margin_mm: float = field(default=20.0, metadata=rule(ge=0, le=1000))


@dataclass(frozen=True)
class Recipe:
    """A product recipe (``config/recipes/NAME.yaml``)."""

    name: str = field(metadata=rule(check=safe_name))
    product: str = field(metadata=rule(check=safe_name))
    belt: BeltSettings
    product_size: ProductSettings
    cameras: CameraSettings
    vision: VisionSettings
    defects: Mapping[str, DefectClass]
    treatment: TreatmentSettings
    planning: PlanningSettings = field(default_factory=PlanningSettings)
    scheduling: SchedulingSettings = field(default_factory=SchedulingSettings)
    sorting: SortingSettings = field(default_factory=SortingSettings)
    source_file: str = field(default="", metadata=rule(doc="the file it came from", internal=True))

    def treatment_of(self, defect_class: str) -> Treatment:
        dc = self.defects.get(defect_class)
        return dc.treatment if dc is not None else Treatment.IGNORE


MAX_DEFECT_CLASSES = 32


def load_recipe(path: str | Path, display: str | None = None) -> Recipe:
    """Load and validate a recipe; raise ConfigError naming file, path, value, rule."""
    p = Path(path)
    name = display or str(path)
    recipe = load(Recipe, p, name)
    problems: list[tuple[str, Any, str]] = []
    limit = min_goal_offset_mm(recipe.planning.voxel_mm)
    if not goal_offset_ok(recipe.treatment.l_offset_mm, recipe.planning.voxel_mm):
        problems.append(
            (
                "treatment.l_offset_mm",
                recipe.treatment.l_offset_mm,
                f"must be > sqrt(3) x planning.voxel_mm = {limit:.3f}"
                " (the goal must fall in a free voxel)",
            )
        )
    if not recipe.defects:
        problems.append(("defects", {}, "must name at least one defect class"))
    for cls in recipe.defects:
        if safe_name(cls) is not None:
            problems.append(("defects", cls, f"defect class names {NAME_RULE}"))
    if len(recipe.defects) > MAX_DEFECT_CLASSES:
        problems.append(("defects", None, f"must name at most {MAX_DEFECT_CLASSES} defect classes"))
    size = recipe.product_size
    if size.min_length_mm >= size.length_mm[0]:
        problems.append(
            (
                "product_size.min_length_mm",
                size.min_length_mm,
                f"must be < product_size.length_mm min = {size.length_mm[0]}"
                " (shorter pulses are chatter)",
            )
        )
    if recipe.vision.max_object_height_mm < size.height_mm[1]:
        problems.append(
            (
                "vision.max_object_height_mm",
                recipe.vision.max_object_height_mm,
                f"must be >= product_size.height_mm max = {size.height_mm[1]}",
            )
        )
    if recipe.vision.model_file and not recipe.vision.model_sha256:
        problems.append(("vision.model_sha256", "", "must pin the model file's sha256"))
    belt = recipe.belt
    lo, hi = belt.speed_range_mm_s()
    if belt.min_speed_mm_s is not None and lo > belt.speed_mm_s:
        problems.append(
            ("belt.min_speed_mm_s", lo, f"must be <= belt.speed_mm_s = {belt.speed_mm_s:g}")
        )
    if belt.max_speed_mm_s is not None and hi < belt.speed_mm_s:
        problems.append(
            ("belt.max_speed_mm_s", hi, f"must be >= belt.speed_mm_s = {belt.speed_mm_s:g}")
        )
    ad = belt.adaptive
    if ad is not None:
        if ad.min_mm_s >= ad.max_mm_s:
            problems.append(
                ("belt.adaptive.min_mm_s", ad.min_mm_s, f"must be < max_mm_s = {ad.max_mm_s:g}")
            )
        if ad.min_mm_s < lo:
            problems.append(
                (
                    "belt.adaptive.min_mm_s",
                    ad.min_mm_s,
                    f"must be >= the run-time range's minimum {lo:g} (belt.min_speed_mm_s)",
                )
            )
        if ad.max_mm_s > hi:
            problems.append(
                (
                    "belt.adaptive.max_mm_s",
                    ad.max_mm_s,
                    f"must be <= the run-time range's maximum {hi:g} (belt.max_speed_mm_s)",
                )
            )
    cross_check(name, problems)
    import dataclasses

    return dataclasses.replace(recipe, source_file=str(p))


def check_against_cell(recipe: Recipe, cell: CellConfig, display: str | None = None) -> None:
    """Rules that need the machine; raise ConfigError (file = the recipe)."""
    name = display or recipe.source_file or recipe.name
    problems: list[tuple[str, Any, str]] = []
    if recipe.sorting.divert and cell.layout.diverter_x_mm is None:
        problems.append(
            (
                "sorting.divert",
                [str(d) for d in recipe.sorting.divert],
                "the cell has no diverter (layout.diverter_x_mm, io.outputs.diverter)",
            )
        )
    if recipe.belt.speed_mm_s > cell.belt.max_speed_mm_s:
        problems.append(
            (
                "belt.speed_mm_s",
                recipe.belt.speed_mm_s,
                f"must be <= belt.max_speed_mm_s = {cell.belt.max_speed_mm_s} of the cell",
            )
        )
    fastest = recipe.belt.speed_range_mm_s()[1]
    if recipe.belt.max_speed_mm_s is not None and fastest > cell.belt.max_speed_mm_s:
        problems.append(
            (
                "belt.max_speed_mm_s",
                fastest,
                f"must be <= belt.max_speed_mm_s = {cell.belt.max_speed_mm_s} of the cell",
            )
        )
    # The camera rule holds at the fastest speed the recipe may run at.
    travel = max(recipe.belt.speed_mm_s, fastest) * recipe.cameras.frame_interval_s
    first = cell.layout.camera_x_mm + recipe.cameras.trigger_offset_mm
    if first <= 0:
        problems.append(
            (
                "cameras.trigger_offset_mm",
                recipe.cameras.trigger_offset_mm,
                "puts the first exposure upstream of the light barrier",
            )
        )
    # The relief exposure, the last of the three, is two frame intervals after the first.
    if first + 2.0 * travel >= cell.layout.window_start_x_mm:
        problems.append(
            (
                "cameras.frame_interval_s",
                recipe.cameras.frame_interval_s,
                "the relief exposure (two frame intervals after the first) would fall inside"
                " the working window",
            )
        )
    z_max = cell.axes["z"].max_mm + cell.axes["z"].offset_mm
    if recipe.product_size.height_mm[1] + recipe.treatment.l_offset_mm >= z_max:
        problems.append(
            (
                "product_size.height_mm",
                list(recipe.product_size.height_mm),
                f"with l_offset the tool cannot get above the object (z axis reaches {z_max} mm)",
            )
        )
    if recipe.vision.model_file:
        problems.extend(model_problems(recipe, cell))
    cross_check(name, problems)


def model_problems(recipe: Recipe, cell: CellConfig) -> list[tuple[str, Any, str]]:
    """The recipe's model file as the vision pipeline will load it: found where the
    pipeline looks (:func:`model_path`), inside the models folder unless the cell
    allows others (``vision.allow_models_outside``), matching its pinned sha256, and a
    fitted classifier of trusted types only (:func:`controller.vision.classifier.
    verify_model`). ``(path, value, rule)`` for each problem, empty when fine."""
    from controller.vision.classifier import MODELS_DIR, ClassifierError, verify_model

    v = recipe.vision
    model = model_path(recipe, cell)
    if not model.is_file():
        return [("vision.model_file", v.model_file, "file not found")]
    if not cell.vision.allow_models_outside and not inside_models_dir(model):
        return [
            (
                "vision.model_file",
                v.model_file,
                f"must lie in the models folder {MODELS_DIR} (the cell's"
                " vision.allow_models_outside is false)",
            )
        ]
    if not v.model_sha256:
        return []  # load_recipe already asks for the pin
    try:
        verify_model(model, v.model_sha256)
    except ClassifierError as exc:
        text = str(exc)
        key = "vision.model_sha256" if "differs from the pinned" in text else "vision.model_file"
        shown = v.model_sha256 if key == "vision.model_sha256" else v.model_file
        return [(key, shown, text)]
    return []


def validate(recipe_path: str | Path, cell: CellConfig) -> list[ConfigIssue]:
    """Every issue of a recipe file against a cell (empty when valid)."""
    try:
        recipe = load_recipe(recipe_path)
        check_against_cell(recipe, cell)
    except ConfigError as exc:
        return exc.issues
    return []


def model_path(recipe: Recipe, cell: CellConfig) -> Path:
    """The recipe's classifier model file, resolved exactly as the vision pipeline
    resolves it (:func:`controller.vision.classifier.resolve_model_path`: a relative
    path from the controller's project root). ``cell`` is kept for the callers."""
    from controller.vision.classifier import resolve_model_path

    return resolve_model_path(recipe.vision.model_file)


def inside_models_dir(path: Path) -> bool:
    """Whether ``path`` lies in the models folder (links and ``..`` resolved)."""
    from controller.vision.classifier import inside_models_dir as inside

    return inside(path)
