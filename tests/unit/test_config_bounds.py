"""Every number and string of a recipe or cell file has physical bounds.

Values without bounds used to pass the check and fault the cell later (``min_gap_mm:
1e300`` in simulation); each case here edits one value of a shipped file and asserts
the exact message, which names the file, the key path and the limit.
"""

from __future__ import annotations

import dataclasses
import enum
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest
import yaml

from controller.configuration.cell import CellConfig, load_cell
from controller.configuration.recipe import Recipe, load_recipe
from controller.configuration.schema import ConfigError

ROOT = Path(__file__).resolve().parents[2]
SHOWN = "config/recipes/potato.yaml"
CELL_SHOWN = "config/cell-one-gantry.yaml"
EDS_FILES = ("sim_axis.eds", "sim_belt_drive.eds", "sim_encoder.eds", "sim_io.eds")


def _fields(cls: type[Any], prefix: str = "") -> list[tuple[str, Any, Mapping[str, Any]]]:
    """``(path, type, metadata)`` of every field the file can set, recursively."""
    out: list[tuple[str, Any, Mapping[str, Any]]] = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.metadata.get("internal"):
            continue
        tp = hints[f.name]
        if typing.get_origin(tp) in (typing.Union, __import__("types").UnionType):
            tp = next(a for a in typing.get_args(tp) if a is not type(None))
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(tp) and isinstance(tp, type):
            out += _fields(tp, path + ".")
        elif typing.get_origin(tp) is tuple and dataclasses.is_dataclass(typing.get_args(tp)[0]):
            out += _fields(typing.get_args(tp)[0], path + "[].")
        elif typing.get_origin(tp) in (Mapping, dict) and dataclasses.is_dataclass(
            typing.get_args(tp)[1]
        ):
            out += _fields(typing.get_args(tp)[1], path + ".*.")
        else:
            out.append((path, tp, f.metadata))
    return out


@pytest.mark.parametrize("cls", [Recipe, CellConfig], ids=["recipe", "cell"])
def test_every_number_and_string_is_bounded(cls: type[Any]) -> None:
    unbounded = []
    for path, tp, meta in _fields(cls):
        if tp in (int, float):
            low = meta.get("gt") is not None or meta.get("ge") is not None
            high = meta.get("lt") is not None or meta.get("le") is not None
            if not (low and high):
                unbounded.append(path)
        elif tp is str or typing.get_origin(tp) is tuple:
            if typing.get_origin(tp) is tuple and issubclass(typing.get_args(tp)[0], enum.Enum):
                continue  # a list of choices
            if meta.get("check") is None and meta.get("choices") is None:
                unbounded.append(path)
    assert unbounded == []


def potato() -> dict[str, Any]:
    data = yaml.safe_load((ROOT / "config" / "recipes" / "potato.yaml").read_text())
    data["vision"]["model_file"] = str(ROOT / data["vision"]["model_file"])
    assert isinstance(data, dict)
    return data


def set_path(data: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, last = dotted.split(".")
    node: Any = data
    for key in parents:
        node = node[int(key)] if isinstance(node, list) else node[key]
    node[last] = value


def recipe_messages(tmp_path: Path, edits: dict[str, Any]) -> list[str]:
    data = potato()
    for k, v in edits.items():
        set_path(data, k, v)
    f = tmp_path / "recipe.yaml"
    f.write_text(yaml.safe_dump(data, sort_keys=False))
    try:
        load_recipe(f, SHOWN)
    except ConfigError as exc:
        return [str(i) for i in exc.issues]
    return []


LONG = "p" * 500_000
NAME = "must be 1-64 letters, digits, '_', '.' or '-' (not starting with '.' or '-')"

RECIPE_CASES: list[tuple[str, Any, str]] = [
    ("product_size.min_gap_mm", 1e300, "product_size.min_gap_mm = 1e+300: must be <= 200"),
    ("planning.voxel_mm", 1e-9, "planning.voxel_mm = 1e-09: must be >= 0.1"),
    ("treatment.water_jet.pitch_mm", 1e-9, "treatment.water_jet.pitch_mm = 1e-09: must be >= 0.1"),
    ("treatment.water_jet.pitch_mm", 50, "treatment.water_jet.pitch_mm = 50: must be <= 20"),
    (
        "treatment.water_jet.feed_mm_s",
        1e300,
        "treatment.water_jet.feed_mm_s = 1e+300: must be <= 2000.0",
    ),
    ("treatment.mill.feed_mm_s", 1e300, "treatment.mill.feed_mm_s = 1e+300: must be <= 500"),
    ("treatment.mill.dwell_s", 1e300, "treatment.mill.dwell_s = 1e+300: must be <= 5"),
    ("vision.timeout_s", 1e300, "vision.timeout_s = 1e+300: must be <= 10.0"),
    ("planning.timeout_s", 1e300, "planning.timeout_s = 1e+300: must be <= 10.0"),
    ("scheduling.margin_s", 1e300, "scheduling.margin_s = 1e+300: must be <= 10.0"),
    ("belt.speed_mm_s", 1e300, "belt.speed_mm_s = 1e+300: must be <= 2000.0"),
    ("belt.ramp_mm_s2", 1e300, "belt.ramp_mm_s2 = 1e+300: must be <= 20000"),
    ("product_size.min_length_mm", 1e300, "product_size.min_length_mm = 1e+300: must be <= 500.0"),
    (
        "product_size.min_spacing_mm",
        1e300,
        "product_size.min_spacing_mm = 1e+300: must be <= 1000.0",
    ),
    (
        "product_size.length_mm",
        [55, 1e300],
        "product_size.length_mm = [55, 1e+300]: must be <= 500 (mm)",
    ),
    (
        "product_size.height_mm",
        [35, 400],
        "product_size.height_mm = [35, 400]: must be <= 300 (mm)",
    ),
    ("cameras.trigger_offset_mm", -1e300, "cameras.trigger_offset_mm = -1e+300: must be >= -1000"),
    (
        "vision.min_defect_diameter_mm",
        1e300,
        "vision.min_defect_diameter_mm = 1e+300: must be <= 100",
    ),
    ("treatment.l_offset_mm", 1e300, "treatment.l_offset_mm = 1e+300: must be <= 100"),
    ("treatment.tolerance_mm", 1e300, "treatment.tolerance_mm = 1e+300: must be <= 20"),
    (
        "scheduling.window_entry_margin_mm",
        1e300,
        "scheduling.window_entry_margin_mm = 1e+300: must be <= 1000",
    ),
    (
        "scheduling.window_exit_margin_mm",
        1e300,
        "scheduling.window_exit_margin_mm = 1e+300: must be <= 1000",
    ),
    ("name", LONG, f"name = {'p' * 57}...: {NAME}"),
    ("name", "potato fast", f"name = potato fast: {NAME}"),
    ("name", "../potato", f"name = ../potato: {NAME}"),
    ("name", "p" * 65, f"name = {'p' * 57}...: {NAME}"),
    ("product", "pot\u00e4to", f"product = pot\u00e4to: {NAME}"),
    (
        "vision.model_file",
        LONG,
        f"vision.model_file = {'p' * 57}...: must be a path of at most 4096 bytes",
    ),
    (
        "vision.model_file",
        "config/models/\x07.skops",
        "vision.model_file = 'config/models/\\x07.skops': must be a path without control"
        " characters or surrounding blanks",
    ),
]


@pytest.mark.parametrize(("key", "value", "expected"), RECIPE_CASES)
def test_recipe_bounds(tmp_path: Path, key: str, value: Any, expected: str) -> None:
    assert recipe_messages(tmp_path, {key: value}) == [f"{SHOWN}: {expected}"]


def test_a_64_character_name_is_fine(tmp_path: Path) -> None:
    assert recipe_messages(tmp_path, {"name": "p" * 64, "product": "apple.v2-x_1"}) == []


def test_defect_class_names(tmp_path: Path) -> None:
    data = potato()
    data["defects"]["black heart"] = {"treatment": "mill"}
    f = tmp_path / "recipe.yaml"
    f.write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(ConfigError) as err:
        load_recipe(f, SHOWN)
    assert [str(i) for i in err.value.issues] == [
        f"{SHOWN}: defects = black heart: defect class names {NAME}"
    ]


# -- the cell -------------------------------------------------------------------------


def cell_messages(tmp_path: Path, edits: dict[str, Any]) -> list[str]:
    cfg = tmp_path / "config"
    (cfg / "eds").mkdir(parents=True, exist_ok=True)
    for eds in EDS_FILES:
        (cfg / "eds" / eds).write_text("[FileInfo]\n")
    data = yaml.safe_load((ROOT / "config" / "cell-one-gantry.yaml").read_text())
    for k, v in edits.items():
        set_path(data, k, v)
    f = cfg / "cell.yaml"
    f.write_text(yaml.safe_dump(data, sort_keys=False))
    try:
        load_cell(f, CELL_SHOWN)
    except ConfigError as exc:
        return [str(i) for i in exc.issues]
    return []


CELL_CASES: list[tuple[str, Any, str]] = [
    ("name", LONG, f"name = {'p' * 57}...: {NAME}"),
    ("axes.x.max_velocity_mm_s", 1e300, "axes.x.max_velocity_mm_s = 1e+300: must be <= 10000.0"),
    ("axes.x.max_mm", 1e300, "axes.x.max_mm = 1e+300: must be <= 10000.0"),
    (
        "axes.y.counts_per_mm",
        1e300,
        "axes.y.counts_per_mm = 1e+300: must be <= 1000000.0",
    ),
    ("axes.z.max_jerk_mm_s3", 1e300, "axes.z.max_jerk_mm_s3 = 1e+300: must be <= 1000000000.0"),
    ("belt.max_speed_mm_s", 1e300, "belt.max_speed_mm_s = 1e+300: must be <= 2000"),
    ("belt.frozen_cycles", 10**12, "belt.frozen_cycles = 1000000000000: must be <= 100000"),
    ("layout.belt_width_mm", 1e300, "layout.belt_width_mm = 1e+300: must be <= 2000"),
    ("tool.radius_mm", 1e300, "tool.radius_mm = 1e+300: must be <= 50"),
    ("master.boot_timeout_s", 1e300, "master.boot_timeout_s = 1e+300: must be <= 600"),
    ("master.sdo_timeout_s", 1e300, "master.sdo_timeout_s = 1e+300: must be <= 10"),
    (
        "cycle.housekeeping_period_us",
        10**12,
        "cycle.housekeeping_period_us = 1000000000000: must be <= 10000000",
    ),
    ("ops.records_queue", 10**12, "ops.records_queue = 1000000000000: must be <= 10000000"),
    ("nodes.0.name", "axis x", f"nodes[0].name = axis x: {NAME}"),
    (
        "bus.channel",
        "can0; rm",
        "bus.channel = can0; rm: must be 1-64 letters, digits, '.', '_', ':', '-' or '/'",
    ),
    (
        "cycle.realtime.cpu_affinity",
        [1, 5000],
        "cycle.realtime.cpu_affinity = [1, 5000]: must be CPU numbers 0..1023",
    ),
    (
        "ops.socket_path",
        "/run/" + "s" * 200 + ".sock",
        f"ops.socket_path = /run/{'s' * 52}...: must be a path of at most 107 bytes",
    ),
    (
        "ops.socket_group",
        "cell ops",
        "ops.socket_group = cell ops: must be a group name of 1-32 letters, digits, '.', '_'"
        " or '-' (or empty)",
    ),
    (
        "bus.options",
        {"receive_own_messages": 1e300},
        "bus.options.receive_own_messages = 1e+300: must be within -1e9..1e9",
    ),
    (
        "bus.options",
        {"x": [1, 2]},
        "bus.options.x = [1, 2]: must be a string, number, true/false or null",
    ),
]


@pytest.mark.parametrize(("key", "value", "expected"), CELL_CASES)
def test_cell_bounds(tmp_path: Path, key: str, value: Any, expected: str) -> None:
    assert cell_messages(tmp_path, {key: value}) == [f"{CELL_SHOWN}: {expected}"]


def test_the_shipped_cell_is_within_bounds(tmp_path: Path) -> None:
    assert cell_messages(tmp_path, {}) == []
