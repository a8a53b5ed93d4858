"""Broken configuration files: each gives one exact message, never a crash."""

from __future__ import annotations

from pathlib import Path

import pytest

from controller.configuration.recipe import load_recipe
from controller.configuration.schema import MAX_FILE_BYTES, ConfigError, parse_yaml

ROOT = Path(__file__).resolve().parents[2]
POTATO = (ROOT / "config" / "recipes" / "potato.yaml").read_text()
POTATO_LINES = POTATO.count("\n")
"""Lines of the shipped potato recipe (text appended to it starts after them)."""
SHOWN = "config/recipes/potato.yaml"


def messages(tmp_path: Path, text: str | bytes) -> list[str]:
    f = tmp_path / "potato.yaml"
    if isinstance(text, bytes):
        f.write_bytes(text)
    else:
        f.write_text(text)
    try:
        load_recipe(f, SHOWN)
    except ConfigError as exc:
        return [str(i) for i in exc.issues]
    return []


def edit(old: str, new: str) -> str:
    assert POTATO.count(old) == 1, old
    return POTATO.replace(old, new)


BROKEN: list[tuple[str, str, list[str]]] = [
    (
        "wrong type",
        edit("speed_mm_s: 500", "speed_mm_s: fast"),
        ["belt.speed_mm_s = fast: must be a number"],
    ),
    (
        "out of range",
        edit("speed_mm_s: 500", "speed_mm_s: -3"),
        ["belt.speed_mm_s = -3: must be > 0"],
    ),
    (
        "unknown key",
        edit("ramp_mm_s2: 500", "ramp_mm_s: 500"),
        [
            "belt.ramp_mm_s: unknown key (did you mean ramp_mm_s2? known keys at belt:"
            " adaptive, max_speed_mm_s, min_speed_mm_s, ramp_mm_s2, speed_mm_s)"
        ],
    ),
    (
        "missing key",
        edit("  speed_mm_s: 500\n", ""),
        ["belt.speed_mm_s: missing required key"],
    ),
    (
        "not YAML",
        edit("speed_mm_s: 500", "speed_mm_s: [500"),
        ["not valid YAML at line 8, column 13: expected ',' or ']', but got ':'"],
    ),
    ("empty", "", ["the file is empty"]),
    ("only comments", "# nothing here\n\n", ["the file is empty"]),
    ("a list at top level", "- belt\n- cameras\n", ["the file must hold a YAML mapping"]),
    ("a scalar at top level", "potato\n", ["the file must hold a YAML mapping"]),
    (
        "duplicate key",
        edit("speed_mm_s: 500", "speed_mm_s: 500\n  speed_mm_s: 300"),
        ["belt.speed_mm_s: duplicate key (line 7, again at line 8)"],
    ),
    (
        "duplicate section",
        POTATO + "\nbelt:\n  speed_mm_s: 300\n",
        [f"belt: duplicate key (line 6, again at line {POTATO_LINES + 2})"],
    ),
    (
        "two documents",
        POTATO + "---\nname: x\n",
        [
            f"not valid YAML at line {POTATO_LINES + 1}, column 1: expected a single document"
            " in the stream,"
            " but found another document"
        ],
    ),
    (
        "tab indentation",
        edit("  speed_mm_s: 500", "\tspeed_mm_s: 500"),
        ["not valid YAML at line 7, column 1: found character '\\t' that cannot start any token"],
    ),
    (
        "yaml 1.1 boolean is a string",
        edit("idle_laser: false", "idle_laser: off"),
        ["cameras.idle_laser = off: must be true or false"],
    ),
    (
        "sexagesimal is a string",
        edit("speed_mm_s: 500", "speed_mm_s: 8:20"),
        ["belt.speed_mm_s = 8:20: must be a number"],
    ),
    (
        "a python tag is refused",
        edit("speed_mm_s: 500", "speed_mm_s: !!python/object/apply:os.system [true]"),
        [
            "not valid YAML at line 7, column 15: could not determine a constructor for the"
            " tag 'tag:yaml.org,2002:python/object/apply:os.system'"
        ],
    ),
    (
        "undefined alias",
        edit("speed_mm_s: 500", "speed_mm_s: *fast"),
        ["not valid YAML at line 7, column 15: found undefined alias 'fast'"],
    ),
    (
        "a huge integer",
        edit("speed_mm_s: 500", "speed_mm_s: " + "9" * 2000),
        ["not valid YAML at line 7, column 15: integer with more than 1000 digits"],
    ),
    (
        "an integer too large for a float",
        edit("speed_mm_s: 500", "speed_mm_s: " + "9" * 400),
        ["belt.speed_mm_s = <integer of 1329 bits>: must be a finite number"],
    ),
    (
        "a null byte",
        "name: potato\x00\n",
        ["not valid YAML: unacceptable character #x0000: special characters are not allowed"],
    ),
]


@pytest.mark.parametrize(("case", "text", "expected"), BROKEN, ids=[c[0] for c in BROKEN])
def test_broken_file(tmp_path: Path, case: str, text: str, expected: list[str]) -> None:
    assert messages(tmp_path, text) == [f"{SHOWN}: {e}" for e in expected]


def test_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as err:
        load_recipe(tmp_path / "nope.yaml", "config/recipes/nope.yaml")
    assert str(err.value) == "config/recipes/nope.yaml: file not found"


def test_not_utf8(tmp_path: Path) -> None:
    msgs = messages(tmp_path, b"name: pomme de terre \xe9\n")
    assert len(msgs) == 1
    assert msgs[0].startswith(f"{SHOWN}: cannot be read: 'utf-8' codec can't decode byte 0xe9")


def test_utf8_bom_is_accepted(tmp_path: Path) -> None:
    assert messages(tmp_path, "\ufeff" + POTATO) == []


def test_too_large(tmp_path: Path) -> None:
    text = POTATO + "#" * MAX_FILE_BYTES
    assert messages(tmp_path, text) == [
        f"{SHOWN}: file too large (more than {MAX_FILE_BYTES} bytes)"
    ]


def test_a_directory(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as err:
        load_recipe(tmp_path, "d")
    assert str(err.value).startswith("d: cannot be read: ")


def test_deep_nesting_is_an_error_not_a_crash() -> None:
    with pytest.raises(ConfigError) as err:
        parse_yaml("a: " + "[" * 20000 + "]" * 20000, "f.yaml")
    assert str(err.value) == "f.yaml: not valid YAML: nested too deeply"


def test_alias_bomb_gives_a_short_message(tmp_path: Path) -> None:
    """10**11 leaves behind aliases: messages stay short and nothing walks them all."""
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    for i in range(1, 12):
        lines.append(f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]")
    text = "\n".join(lines) + "\n" + edit("speed_mm_s: 500", "speed_mm_s: *a11")
    msgs = messages(tmp_path, text)
    shown = "[[[[...], [...], [...], [...], [...], [...], ...], [[...]..."
    assert f"{SHOWN}: belt.speed_mm_s = {shown}: must be a number" in msgs
    assert all(len(m) < 300 for m in msgs)


@pytest.mark.parametrize(
    ("text", "value"),
    [
        ("a: yes", "yes"),
        ("a: no", "no"),
        ("a: on", "on"),
        ("a: off", "off"),
        ("a: y", "y"),
        ("a: true", True),
        ("a: False", False),
        ("a: 010", 10),
        ("a: 0x1A", 26),
        ("a: 0o17", 15),
        ("a: 1_000_000", 1_000_000),
        ("a: -7", -7),
        ("a: 1e3", 1000.0),
        ("a: -2.5E-1", -0.25),
        ("a: .5", 0.5),
        ("a: 1:30", "1:30"),
        ("a: 2024-01-01", "2024-01-01"),
        ("a: ~", None),
        ("a: null", None),
        ("a:", None),
        ("a: '010'", "010"),
        ("a: 0b101", "0b101"),
    ],
)
def test_scalars_follow_yaml_1_2_core(text: str, value: object) -> None:
    data = parse_yaml(text, "f.yaml")
    assert data == {"a": value}
    assert type(data["a"]) is type(value)


def test_yaml_1_1_boolean_keys_stay_strings() -> None:
    assert parse_yaml("on: 1\nno: 2", "f.yaml") == {"on": 1, "no": 2}


def test_merge_keys_may_override_without_a_duplicate_error() -> None:
    data = parse_yaml("base: &b {x: 1, y: 2}\nother:\n  <<: *b\n  y: 3\n", "f.yaml")
    assert data == {"base": {"x": 1, "y": 2}, "other": {"x": 1, "y": 3}}


def test_every_duplicate_is_reported() -> None:
    with pytest.raises(ConfigError) as err:
        parse_yaml("a:\n  b: 1\n  b: 2\nc: [{d: 1, d: 2}]\na: 3\n", "f.yaml")
    assert [str(i) for i in err.value.issues] == [
        "f.yaml: a.b: duplicate key (line 2, again at line 3)",
        "f.yaml: c[0].d: duplicate key (line 4, again at line 4)",
        "f.yaml: a: duplicate key (line 1, again at line 5)",
    ]


def test_keys_with_control_characters_are_quoted(tmp_path: Path) -> None:
    assert messages(tmp_path, POTATO + '"bad\\nkey": 1\n')[0].startswith(
        f"{SHOWN}: 'bad\\nkey': unknown key ("
    )
