"""Fuzzed recipes and cell files: the loaders give a valid config or a ConfigError.

Never another exception, never a hang. The number of examples per test is
``$CONFIG_FUZZ_EXAMPLES`` (default 300; the release check runs 10,000).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.configuration.cell import CellConfig, load_cell
from controller.configuration.recipe import Recipe, check_against_cell, load_recipe
from controller.configuration.schema import ConfigError

ROOT = Path(__file__).resolve().parents[2]
POTATO = (ROOT / "config" / "recipes" / "potato.yaml").read_text()
CELL = (ROOT / "config" / "cell-one-gantry.yaml").read_text()
EXAMPLES = int(os.environ.get("CONFIG_FUZZ_EXAMPLES", "300"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


@pytest.fixture(scope="module")
def project() -> Iterator[Path]:
    d = Path(tempfile.mkdtemp(prefix="config-fuzz-"))
    (d / "config" / "eds").mkdir(parents=True)
    for eds in ("sim_axis.eds", "sim_belt_drive.eds", "sim_encoder.eds", "sim_io.eds"):
        (d / "config" / "eds" / eds).write_text("[FileInfo]\n")
    yield d
    shutil.rmtree(d)


@pytest.fixture(scope="module")
def cell(project: Path) -> CellConfig:
    f = project / "config" / "cell.yaml"
    f.write_text(CELL)
    return load_cell(f)


# -- text mutations -------------------------------------------------------------------

YAML_CHARS = st.sampled_from([*":-[]{},#&*!|>'\"%@`?~ \t\n0123456789.eE+_abcxyz\\", "\x00", "é"])


@st.composite
def mutated_text(draw: st.DrawFn, base: str) -> str:
    text = base
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["delete", "insert", "dup_line", "swap_lines", "value"]))
        n = len(text)
        if op == "delete" and n:
            i = draw(st.integers(0, n - 1))
            j = draw(st.integers(i, min(n, i + 40)))
            text = text[:i] + text[j:]
        elif op == "insert":
            i = draw(st.integers(0, n))
            text = text[:i] + "".join(draw(st.lists(YAML_CHARS, min_size=1, max_size=8))) + text[i:]
        elif op in ("dup_line", "swap_lines"):
            lines = text.split("\n")
            a = draw(st.integers(0, len(lines) - 1))
            b = draw(st.integers(0, len(lines) - 1))
            if op == "dup_line":
                lines.insert(b, lines[a])
            else:
                lines[a], lines[b] = lines[b], lines[a]
            text = "\n".join(lines)
        else:
            lines = text.split("\n")
            idx = [
                k for k, ln in enumerate(lines) if ": " in ln and not ln.lstrip().startswith("#")
            ]
            if idx:
                k = draw(st.sampled_from(idx))
                key = lines[k].split(": ", 1)[0]
                value = draw(
                    st.sampled_from(
                        [
                            "-3",
                            "0",
                            "1e309",
                            ".nan",
                            "yes",
                            "off",
                            "~",
                            "''",
                            "[]",
                            "{}",
                            "0x10",
                            "010",
                            "1:30",
                            "!!binary aGk=",
                            "*nope",
                            "&a 1",
                            "9" * 400,
                            "[1, [2, [3]]]",
                            "2024-01-01",
                            "!!set {a, b}",
                            "!!float x",
                            '"\\u0000"',
                        ]
                    )
                )
                lines[k] = f"{key}: {value}"
                text = "\n".join(lines)
    return text


def load_or_error(path: Path, text: str) -> Recipe | None:
    path.write_text(text, encoding="utf-8")
    try:
        return load_recipe(path, "recipe.yaml")
    except ConfigError as exc:
        assert exc.issues
        for issue in exc.issues:
            line = str(issue)
            assert line.startswith("recipe.yaml: ")
            assert "\n" not in line
            assert len(line) < 2000
        return None


@FUZZ
@given(text=mutated_text(POTATO))
def test_mutated_recipe_text(project: Path, cell: CellConfig, text: str) -> None:
    recipe = load_or_error(project / "recipe.yaml", text)
    if recipe is not None:
        try:
            check_against_cell(recipe, cell)
        except ConfigError as exc:
            assert exc.issues


# -- structural mutations -------------------------------------------------------------

SCALARS = (
    st.none()
    | st.booleans()
    | st.integers(-(10**30), 10**30)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
)
VALUES = st.recursive(
    SCALARS,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)


def paths_of(data: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix] if prefix else []
    if isinstance(data, dict):
        for k, v in data.items():
            out += paths_of(v, (*prefix, k))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            out += paths_of(v, (*prefix, i))
    return out


@st.composite
def mutated_data(draw: st.DrawFn, base: str) -> Any:
    data = yaml.safe_load(base)
    for _ in range(draw(st.integers(1, 4))):
        paths = paths_of(data)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        node = data
        for key in path[:-1]:
            node = node[key]
        op = draw(st.sampled_from(["replace", "delete", "add"]))
        if op == "replace":
            node[path[-1]] = draw(VALUES)
        elif op == "delete":
            del node[path[-1]]
        elif isinstance(node, dict):
            node[draw(st.text(max_size=10))] = draw(VALUES)
    return data


@FUZZ
@given(data=mutated_data(POTATO))
def test_mutated_recipe_data(project: Path, cell: CellConfig, data: Any) -> None:
    text = yaml.safe_dump(data, allow_unicode=True)
    recipe = load_or_error(project / "recipe.yaml", text)
    if recipe is not None:
        try:
            check_against_cell(recipe, cell)
        except ConfigError as exc:
            assert exc.issues


@FUZZ
@given(data=mutated_data(CELL) | mutated_text(CELL).map(lambda t: {"__text__": t}))
def test_mutated_cell(project: Path, data: Any) -> None:
    f = project / "config" / "fuzz_cell.yaml"
    if isinstance(data, dict) and "__text__" in data:
        f.write_text(data["__text__"], encoding="utf-8")
    else:
        f.write_text(yaml.safe_dump(data, allow_unicode=True), encoding="utf-8")
    try:
        cell = load_cell(f, "cell.yaml")
    except ConfigError as exc:
        assert exc.issues
        assert all(str(i).startswith("cell.yaml: ") for i in exc.issues)
    else:
        assert isinstance(cell, CellConfig)


@FUZZ
@given(data=VALUES)
def test_any_yaml_document(project: Path, data: Any) -> None:
    load_or_error(project / "recipe.yaml", yaml.safe_dump(data, allow_unicode=True))
