"""Recipe validation: every field's rule, cross-field rules and rules against the cell.

Each case edits one value of the shipped potato recipe and asserts the exact
message(s) ``file: path = value: rule``.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from typing import Any

import pytest
import yaml

from controller.configuration.cell import CellConfig, load_cell
from controller.configuration.recipe import Recipe, check_against_cell, load_recipe
from controller.configuration.schema import ConfigError

ROOT = Path(__file__).resolve().parents[2]
SHOWN = "config/recipes/potato.yaml"
EDS_FILES = ("sim_axis.eds", "sim_belt_drive.eds", "sim_encoder.eds", "sim_io.eds")


def make_project(tmp_path: Path) -> Path:
    """A copy of the project's config/ under tmp_path with dummy EDS files."""
    cfg = tmp_path / "config"
    (cfg / "eds").mkdir(parents=True)
    (cfg / "recipes").mkdir()
    shutil.copy(ROOT / "config" / "cell-one-gantry.yaml", cfg / "cell.yaml")
    for name in ("potato.yaml", "apple.yaml"):
        shutil.copy(ROOT / "config" / "recipes" / name, cfg / "recipes" / name)
    for eds in EDS_FILES:
        (cfg / "eds" / eds).write_text("[FileInfo]\n")
    return tmp_path


@pytest.fixture
def project(tmp_path: Path) -> Path:
    return make_project(tmp_path)


@pytest.fixture
def cell(project: Path) -> CellConfig:
    return load_cell(project / "config" / "cell.yaml")


def potato() -> dict[str, Any]:
    data = yaml.safe_load((ROOT / "config" / "recipes" / "potato.yaml").read_text())
    assert isinstance(data, dict)
    model = data.get("vision", {}).get("model_file")
    if model:  # the copy is written elsewhere: keep pointing at the shipped model
        data["vision"]["model_file"] = str(ROOT / model)
    return data


def set_path(data: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, last = dotted.split(".")
    node = data
    for key in parents:
        node = node[key]
    if value is DELETE:
        del node[last]
    else:
        node[last] = value


DELETE = object()


def messages_for(tmp_path: Path, data: Any) -> list[str]:
    f = tmp_path / "recipe.yaml"
    f.write_text(yaml.safe_dump(data, sort_keys=False))
    try:
        load_recipe(f, SHOWN)
    except ConfigError as exc:
        return [str(i) for i in exc.issues]
    return []


def test_shipped_recipes_are_valid(cell: CellConfig) -> None:
    for name in ("potato", "apple"):
        recipe = load_recipe(ROOT / "config" / "recipes" / f"{name}.yaml")
        assert isinstance(recipe, Recipe)
        assert recipe.name == name
        check_against_cell(recipe, cell)


def test_loaded_recipe_is_typed_and_frozen() -> None:
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    assert recipe.belt.speed_mm_s == 500.0
    assert isinstance(recipe.belt.speed_mm_s, float)
    assert recipe.product_size.length_mm == (55.0, 90.0)
    assert recipe.treatment_of("dent") == "mill"
    assert recipe.treatment_of("unknown class") == "ignore"
    assert recipe.source_file.endswith("potato.yaml")
    with pytest.raises(AttributeError):
        recipe.belt.speed_mm_s = 1.0  # type: ignore[misc]


# (yaml path, bad value, expected rule text after "path = value: ") -- one per rule.
FIELD_RULES: list[tuple[str, Any, str]] = [
    ("name", "  ", "name = '  ': must not be empty"),
    ("name", 7, "name = 7: must be a string"),
    ("product", ["x"], "product = ['x']: must be a string"),
    ("belt.speed_mm_s", -3, "belt.speed_mm_s = -3: must be > 0"),
    ("belt.speed_mm_s", 0, "belt.speed_mm_s = 0: must be > 0"),
    ("belt.speed_mm_s", "fast", "belt.speed_mm_s = fast: must be a number"),
    ("belt.speed_mm_s", True, "belt.speed_mm_s = true: must be a number"),
    ("belt.speed_mm_s", math.inf, "belt.speed_mm_s = inf: must be a finite number"),
    ("belt.speed_mm_s", math.nan, "belt.speed_mm_s = nan: must be a finite number"),
    ("belt.ramp_mm_s2", 0, "belt.ramp_mm_s2 = 0: must be > 0"),
    ("product_size.length_mm", [0, 90], "product_size.length_mm = [0, 90]: must be positive"),
    (
        "product_size.width_mm",
        [60, 40],
        "product_size.width_mm = [60, 40]: must be [min, max] with min <= max",
    ),
    ("product_size.height_mm", [35], "product_size.height_mm = [35]: must be a list of 2 values"),
    ("product_size.height_mm", 35, "product_size.height_mm = 35: must be a list"),
    (
        "product_size.length_mm",
        ["a", 90],
        "product_size.length_mm[0] = a: must be a number",
    ),
    ("product_size.min_length_mm", 0, "product_size.min_length_mm = 0: must be > 0"),
    ("product_size.min_gap_mm", -1, "product_size.min_gap_mm = -1: must be > 0"),
    ("product_size.min_spacing_mm", -1, "product_size.min_spacing_mm = -1: must be >= 0"),
    ("cameras.frame_interval_s", 0, "cameras.frame_interval_s = 0: must be > 0"),
    ("cameras.frame_interval_s", 1.5, "cameras.frame_interval_s = 1.5: must be <= 1.0"),
    ("cameras.trigger_offset_mm", "a", "cameras.trigger_offset_mm = a: must be a number"),
    ("cameras.idle_laser", "yes", "cameras.idle_laser = yes: must be true or false"),
    ("cameras.idle_led", 1, "cameras.idle_led = 1: must be true or false"),
    ("cameras.trigger_pulse_cycles", 0, "cameras.trigger_pulse_cycles = 0: must be >= 1"),
    ("cameras.trigger_pulse_cycles", 101, "cameras.trigger_pulse_cycles = 101: must be <= 100"),
    ("cameras.trigger_pulse_cycles", 1.5, "cameras.trigger_pulse_cycles = 1.5: must be an integer"),
    ("vision.classifier", "cnn", "vision.classifier = cnn: must be one of svm, knn"),
    ("vision.model_file", 3, "vision.model_file = 3: must be a string"),
    (
        "vision.model_sha256",
        "ABC",
        "vision.model_sha256 = ABC: must be 64 lowercase hex digits (sha256)",
    ),
    ("vision.min_defect_diameter_mm", 0, "vision.min_defect_diameter_mm = 0: must be > 0"),
    ("vision.timeout_s", -0.5, "vision.timeout_s = -0.5: must be > 0"),
    (
        "defects.dent.treatment",
        "laser",
        "defects.dent.treatment = laser: must be one of water_jet, mill, ignore",
    ),
    ("defects.dent", "mill", "defects.dent = mill: must be a mapping"),
    ("defects", ["dent"], "defects = ['dent']: must be a mapping"),
    ("treatment.l_offset_mm", 0, "treatment.l_offset_mm = 0: must be > 0"),
    ("treatment.tolerance_mm", 0, "treatment.tolerance_mm = 0: must be > 0"),
    ("treatment.water_jet.feed_mm_s", -1, "treatment.water_jet.feed_mm_s = -1: must be > 0"),
    (
        "treatment.water_jet.coverage_margin_mm",
        -1,
        "treatment.water_jet.coverage_margin_mm = -1: must be >= 0",
    ),
    ("treatment.water_jet.pitch_mm", 0, "treatment.water_jet.pitch_mm = 0: must be > 0"),
    ("treatment.mill.depth_mm", 0, "treatment.mill.depth_mm = 0: must be > 0"),
    ("treatment.mill.depth_mm", 25, "treatment.mill.depth_mm = 25: must be <= 20"),
    ("treatment.mill.feed_mm_s", 0, "treatment.mill.feed_mm_s = 0: must be > 0"),
    ("treatment.mill.dwell_s", -0.1, "treatment.mill.dwell_s = -0.1: must be >= 0"),
    ("planning.voxel_mm", 60, "planning.voxel_mm = 60: must be <= 50"),
    (
        "planning.method",
        "astar",
        "planning.method = astar: must be one of complete, greedy, three_move",
    ),
    ("planning.timeout_s", 0, "planning.timeout_s = 0: must be > 0"),
    ("scheduling.policy", "lifo", "scheduling.policy = lifo: must be one of edf, fifo, tour"),
    ("scheduling.margin_s", -1, "scheduling.margin_s = -1: must be >= 0"),
    (
        "scheduling.window_exit_margin_mm",
        -5,
        "scheduling.window_exit_margin_mm = -5: must be >= 0",
    ),
    ("belt", 500, "belt = 500: must be a mapping"),
    ("belt.speed_mm_s", None, "belt.speed_mm_s = null: must be a number"),
]


@pytest.mark.parametrize(
    ("path", "value", "expected"), FIELD_RULES, ids=[c[0] for c in FIELD_RULES]
)
def test_field_rule(tmp_path: Path, path: str, value: Any, expected: str) -> None:
    data = potato()
    set_path(data, path, value)
    assert messages_for(tmp_path, data) == [f"{SHOWN}: {expected}"]


def test_voxel_zero_reports_the_bound_only(tmp_path: Path) -> None:
    data = potato()
    set_path(data, "planning.voxel_mm", 0)
    assert messages_for(tmp_path, data) == [f"{SHOWN}: planning.voxel_mm = 0: must be > 0"]


def test_missing_required_keys(tmp_path: Path) -> None:
    data = potato()
    set_path(data, "belt.speed_mm_s", DELETE)
    set_path(data, "treatment.l_offset_mm", DELETE)
    del data["vision"]
    assert messages_for(tmp_path, data) == [
        f"{SHOWN}: belt.speed_mm_s: missing required key",
        f"{SHOWN}: vision: missing required key",
        f"{SHOWN}: treatment.l_offset_mm: missing required key",
    ]


def test_optional_sections_take_defaults(tmp_path: Path) -> None:
    data = potato()
    del data["planning"]
    del data["scheduling"]
    set_path(data, "belt.ramp_mm_s2", DELETE)
    f = tmp_path / "r.yaml"
    f.write_text(yaml.safe_dump(data))
    recipe = load_recipe(f)
    assert recipe.belt.ramp_mm_s2 == 500.0
    assert recipe.planning.voxel_mm == 4.0


def test_unknown_keys_name_the_known_ones(tmp_path: Path) -> None:
    data = potato()
    data["belt"]["speeed_mm_s"] = 300
    data["colour"] = "brown"
    assert messages_for(tmp_path, data) == [
        f"{SHOWN}: colour: unknown key (known keys at (top level): belt, cameras, defects,"
        " name, planning, product, product_size, scheduling, sorting, treatment, vision)",
        f"{SHOWN}: belt.speeed_mm_s: unknown key (did you mean speed_mm_s? known keys at belt:"
        " adaptive, max_speed_mm_s, min_speed_mm_s, ramp_mm_s2, speed_mm_s)",
    ]


def test_internal_field_cannot_be_set_from_the_file(tmp_path: Path) -> None:
    data = potato()
    data["source_file"] = "/etc/passwd"
    msgs = messages_for(tmp_path, data)
    assert len(msgs) == 1
    assert msgs[0].startswith(f"{SHOWN}: source_file: unknown key (")


def test_every_problem_is_reported_at_once(tmp_path: Path) -> None:
    data = potato()
    set_path(data, "belt.speed_mm_s", -3)
    set_path(data, "planning.method", "x")
    set_path(data, "cameras.idle_led", "no")
    assert messages_for(tmp_path, data) == [
        f"{SHOWN}: belt.speed_mm_s = -3: must be > 0",
        f"{SHOWN}: cameras.idle_led = no: must be true or false",
        f"{SHOWN}: planning.method = x: must be one of complete, greedy, three_move",
    ]


# -- the rules that tie fields together ---------------------------------------


def test_l_offset_must_exceed_sqrt3_voxel(tmp_path: Path) -> None:
    data = potato()
    set_path(data, "planning.voxel_mm", 4.0)
    set_path(data, "treatment.l_offset_mm", 6.9)  # sqrt(3) * 4 = 6.928
    assert messages_for(tmp_path, data) == [
        f"{SHOWN}: treatment.l_offset_mm = 6.9: must be > sqrt(3) x planning.voxel_mm = 6.928"
        " (the goal must fall in a free voxel)"
    ]


def test_l_offset_equal_to_the_bound_is_refused(tmp_path: Path) -> None:
    data = potato()
    set_path(data, "planning.voxel_mm", 5.0)
    set_path(data, "treatment.l_offset_mm", math.sqrt(3.0) * 5.0)
    msgs = messages_for(tmp_path, data)
    assert len(msgs) == 1
    assert "treatment.l_offset_mm" in msgs[0]
    assert "must be > sqrt(3) x planning.voxel_mm = 8.660" in msgs[0]


def test_l_offset_just_above_the_bound_is_accepted(tmp_path: Path) -> None:
    data = potato()
    set_path(data, "planning.voxel_mm", 4.0)
    set_path(data, "treatment.l_offset_mm", 6.93)
    assert messages_for(tmp_path, data) == []


def test_no_defect_classes(tmp_path: Path) -> None:
    data = potato()
    data["defects"] = {}
    assert messages_for(tmp_path, data) == [
        f"{SHOWN}: defects = {{}}: must name at least one defect class"
    ]


def test_model_file_needs_its_checksum(tmp_path: Path) -> None:
    data = potato()
    set_path(data, "vision.model_file", "models/potato.skops")
    set_path(data, "vision.model_sha256", "")
    assert messages_for(tmp_path, data) == [
        f"{SHOWN}: vision.model_sha256 = '': must pin the model file's sha256"
    ]


def test_chatter_filter_shorter_than_the_product(tmp_path: Path) -> None:
    data = potato()
    set_path(data, "product_size.min_length_mm", 60)
    assert messages_for(tmp_path, data) == [
        f"{SHOWN}: product_size.min_length_mm = 60.0: must be < product_size.length_mm min"
        " = 55.0 (shorter pulses are chatter)"
    ]


def test_vision_height_covers_the_product(tmp_path: Path) -> None:
    data = potato()
    set_path(data, "vision.max_object_height_mm", 40)
    assert messages_for(tmp_path, data) == [
        f"{SHOWN}: vision.max_object_height_mm = 40.0: must be >= product_size.height_mm max = 50.0"
    ]


# -- the rules against the cell ---------------------------------------------------


def cell_messages(tmp_path: Path, cell: CellConfig, data: dict[str, Any]) -> list[str]:
    f = tmp_path / "recipe.yaml"
    f.write_text(yaml.safe_dump(data, sort_keys=False))
    recipe = load_recipe(f, SHOWN)
    try:
        check_against_cell(recipe, cell, SHOWN)
    except ConfigError as exc:
        return [str(i) for i in exc.issues]
    return []


def test_belt_speed_beyond_the_cell(tmp_path: Path, cell: CellConfig) -> None:
    data = potato()
    set_path(data, "belt.speed_mm_s", 700)
    set_path(data, "belt.max_speed_mm_s", 700)
    assert cell_messages(tmp_path, cell, data) == [
        f"{SHOWN}: belt.speed_mm_s = 700.0: must be <= belt.max_speed_mm_s = 600.0 of the cell",
        f"{SHOWN}: belt.max_speed_mm_s = 700.0: must be <= belt.max_speed_mm_s = 600.0 of the cell",
    ]


def test_run_time_speed_range_around_the_recipe_speed(tmp_path: Path) -> None:
    data = potato()
    set_path(data, "belt.min_speed_mm_s", 550)
    set_path(data, "belt.max_speed_mm_s", 450)
    assert messages_for(tmp_path, data) == [
        f"{SHOWN}: belt.min_speed_mm_s = 550.0: must be <= belt.speed_mm_s = 500",
        f"{SHOWN}: belt.max_speed_mm_s = 450.0: must be >= belt.speed_mm_s = 500",
    ]
    del data["belt"]["min_speed_mm_s"], data["belt"]["max_speed_mm_s"]
    f = tmp_path / "defaults.yaml"
    f.write_text(yaml.safe_dump(data, sort_keys=False))
    # Without the keys: down to a quarter of the recipe's speed, never above it.
    assert load_recipe(f).belt.speed_range_mm_s() == (125.0, 500.0)


def test_camera_rule_holds_at_the_fastest_run_time_speed(tmp_path: Path, cell: CellConfig) -> None:
    data = potato()
    set_path(data, "cameras.frame_interval_s", 0.35)
    set_path(data, "belt.speed_mm_s", 250)
    set_path(data, "belt.min_speed_mm_s", 100)
    assert cell_messages(tmp_path, cell, data) == []  # 2 x 0.35 s x 500 mm/s: in the window
    set_path(data, "belt.max_speed_mm_s", 600)
    assert cell_messages(tmp_path, cell, data) == [
        f"{SHOWN}: cameras.frame_interval_s = 0.35: the relief exposure (two frame intervals"
        " after the first) would fall inside the working window"
    ]


def test_first_exposure_upstream_of_the_barrier(tmp_path: Path, cell: CellConfig) -> None:
    data = potato()
    set_path(data, "cameras.trigger_offset_mm", -60)
    assert cell_messages(tmp_path, cell, data) == [
        f"{SHOWN}: cameras.trigger_offset_mm = -60.0: puts the first exposure upstream of the"
        " light barrier"
    ]


def test_relief_exposure_inside_the_window(tmp_path: Path, cell: CellConfig) -> None:
    # First exposure at camera_x_mm = 50, window from 450: 500 mm/s x 0.5 s = 250 mm puts
    # the LED exposure at 300 (outside) but the relief exposure at 550 (inside).
    data = potato()
    set_path(data, "cameras.frame_interval_s", 0.5)
    assert cell_messages(tmp_path, cell, data) == [
        f"{SHOWN}: cameras.frame_interval_s = 0.5: the relief exposure (two frame intervals"
        " after the first) would fall inside the working window"
    ]
    set_path(data, "cameras.frame_interval_s", 0.39)  # relief at 50 + 390 = 440
    assert cell_messages(tmp_path, cell, data) == []


def test_tool_cannot_clear_a_tall_object(tmp_path: Path, cell: CellConfig) -> None:
    data = potato()
    set_path(data, "product_size.height_mm", [35, 195])
    set_path(data, "vision.max_object_height_mm", 200)
    assert cell_messages(tmp_path, cell, data) == [
        f"{SHOWN}: product_size.height_mm = [35.0, 195.0]: with l_offset the tool cannot get"
        " above the object (z axis reaches 200.0 mm)"
    ]


def test_model_file_must_exist(tmp_path: Path, cell: CellConfig) -> None:
    data = potato()
    set_path(data, "vision.model_file", "models/none.skops")
    set_path(data, "vision.model_sha256", "0" * 64)
    assert cell_messages(tmp_path, cell, data) == [
        f"{SHOWN}: vision.model_file = models/none.skops: file not found"
    ]


ADAPTIVE_RULES = [
    (
        {"min_mm_s": 300, "max_mm_s": 300},
        "belt.adaptive.min_mm_s = 300.0: must be < max_mm_s = 300",
    ),
    (
        {"min_mm_s": 100, "max_mm_s": 500},
        "belt.adaptive.min_mm_s = 100.0: must be >= the run-time range's minimum 200"
        " (belt.min_speed_mm_s)",
    ),
    (
        {"min_mm_s": 200, "max_mm_s": 600},
        "belt.adaptive.max_mm_s = 600.0: must be <= the run-time range's maximum 500"
        " (belt.max_speed_mm_s)",
    ),
    (
        {"min_mm_s": 200, "max_mm_s": 500, "step_mm_s": 0},
        "belt.adaptive.step_mm_s = 0: must be > 0",
    ),
    ({"min_mm_s": 200, "max_mm_s": 500, "every_s": 0}, "belt.adaptive.every_s = 0: must be > 0"),
]


@pytest.mark.parametrize(("adaptive", "expected"), ADAPTIVE_RULES)
def test_adaptive_belt_rules(tmp_path: Path, adaptive: dict[str, Any], expected: str) -> None:
    data = potato()
    data["belt"]["adaptive"] = adaptive
    assert messages_for(tmp_path, data) == [f"{SHOWN}: {expected}"]


def test_adaptive_belt_loads_with_defaults(tmp_path: Path) -> None:
    data = potato()
    data["belt"]["adaptive"] = {"min_mm_s": 250, "max_mm_s": 450}
    f = tmp_path / "recipe.yaml"
    f.write_text(yaml.safe_dump(data, sort_keys=False))
    ad = load_recipe(f).belt.adaptive
    assert ad is not None
    assert (ad.min_mm_s, ad.max_mm_s, ad.step_mm_s, ad.hold_s, ad.every_s) == (
        250.0,
        450.0,
        25.0,
        2.0,
        0.1,
    )
    assert load_recipe(ROOT / "config" / "recipes" / "potato.yaml").belt.adaptive is None
