"""Typed, frozen configuration from YAML, with errors that say where and why.

A configuration class is a frozen dataclass whose fields carry their rules in
``field(metadata=rule(...))``. :func:`build` turns a parsed YAML mapping into such
an object, recursing into nested dataclasses, tuples, mappings and enums, and
collects every problem as a :class:`ConfigIssue` naming the file, the YAML path,
the value and the rule::

    config/recipes/potato.yaml: belt.speed_mm_s = -3: must be > 0

Unknown keys are errors (a typo must not pass silently), missing required keys are
errors, and YAML is read with the safe loader only.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")

_MISSING = dataclasses.MISSING


@dataclass(frozen=True)
class ConfigIssue:
    """One problem: ``file: path = value: rule``."""

    file: str
    path: str
    value: str
    rule: str

    def __str__(self) -> str:
        if self.value:
            return f"{self.file}: {self.path} = {self.value}: {self.rule}"
        if self.path:
            return f"{self.file}: {self.path}: {self.rule}"
        return f"{self.file}: {self.rule}"


class ConfigError(ValueError):
    """A configuration file is invalid; ``issues`` lists every problem found."""

    def __init__(self, issues: list[ConfigIssue]) -> None:
        self.issues = list(issues)
        super().__init__("\n".join(str(i) for i in self.issues))


def rule(
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    choices: tuple[str, ...] | None = None,
    check: Callable[[Any], str | None] | None = None,
    doc: str = "",
) -> dict[str, Any]:
    """Field metadata: numeric bounds, allowed strings, or a custom check.

    ``check(value)`` returns ``None`` when fine, else the rule text ("must be ...").
    """
    return {"gt": gt, "ge": ge, "lt": lt, "le": le, "choices": choices, "check": check, "doc": doc}


def _fmt(value: Any) -> str:
    if isinstance(value, str):
        return repr(value) if value == "" or value.strip() != value else value
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    text = repr(value) if not isinstance(value, (int, float)) else str(value)
    return text if len(text) <= 60 else text[:57] + "..."


class _Builder:
    def __init__(self, file: str) -> None:
        self.file = file
        self.issues: list[ConfigIssue] = []

    def fail(self, path: str, value: Any, text: str, show_value: bool = True) -> None:
        self.issues.append(ConfigIssue(self.file, path, _fmt(value) if show_value else "", text))

    # -- the recursion ------------------------------------------------------------

    def convert(self, tp: Any, value: Any, path: str, meta: Mapping[str, Any]) -> Any:
        origin = typing.get_origin(tp)
        args = typing.get_args(tp)
        if origin in (typing.Union, types.UnionType):
            if value is None and type(None) in args:
                return None
            inner = [a for a in args if a is not type(None)]
            return self.convert(inner[0], value, path, meta)
        if dataclasses.is_dataclass(tp) and isinstance(tp, type):
            return self.build_dataclass(tp, value, path)
        if origin is tuple:
            if not isinstance(value, list):
                self.fail(path, value, "must be a list")
                return _INVALID
            if len(args) == 2 and args[1] is Ellipsis:
                out = [self.convert(args[0], v, f"{path}[{i}]", {}) for i, v in enumerate(value)]
            else:
                if len(value) != len(args):
                    self.fail(path, value, f"must be a list of {len(args)} values")
                    return _INVALID
                out = [
                    self.convert(a, v, f"{path}[{i}]", {})
                    for i, (a, v) in enumerate(zip(args, value, strict=True))
                ]
            if any(o is _INVALID for o in out):
                return _INVALID
            return self.check_rules(tuple(out), path, meta)
        if origin in (Mapping, dict, typing.Mapping) or tp is dict:
            if not isinstance(value, dict):
                self.fail(path, value, "must be a mapping")
                return _INVALID
            _key_t, val_t = args if args else (str, Any)
            result: dict[Any, Any] = {}
            for k, v in value.items():
                if not isinstance(k, str):
                    self.fail(f"{path}.{k}", k, "key must be a string")
                    continue
                conv = self.convert(val_t, v, f"{path}.{k}", {})
                if conv is not _INVALID:
                    result[k] = conv
            return types.MappingProxyType(result)
        if tp is Any:
            return value
        if isinstance(tp, type) and issubclass(tp, enum.Enum):
            allowed = [str(m.value) for m in tp]
            if not isinstance(value, str) or value not in allowed:
                self.fail(path, value, "must be one of " + ", ".join(allowed))
                return _INVALID
            return tp(value)
        if tp is bool:
            if not isinstance(value, bool):
                self.fail(path, value, "must be true or false")
                return _INVALID
            return value
        if tp is int:
            if isinstance(value, bool) or not isinstance(value, int):
                self.fail(path, value, "must be an integer")
                return _INVALID
            return self.check_rules(value, path, meta)
        if tp is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                self.fail(path, value, "must be a number")
                return _INVALID
            if not math.isfinite(float(value)):
                self.fail(path, value, "must be a finite number")
                return _INVALID
            return self.check_rules(float(value), path, meta)
        if tp is str:
            if not isinstance(value, str):
                self.fail(path, value, "must be a string")
                return _INVALID
            return self.check_rules(value, path, meta)
        raise TypeError(f"configuration type {tp!r} at {path} is not supported")

    def check_rules(self, value: Any, path: str, meta: Mapping[str, Any]) -> Any:
        ok = True
        for key, op, text in (
            ("gt", lambda a, b: a > b, "must be > {}"),
            ("ge", lambda a, b: a >= b, "must be >= {}"),
            ("lt", lambda a, b: a < b, "must be < {}"),
            ("le", lambda a, b: a <= b, "must be <= {}"),
        ):
            bound = meta.get(key)
            if bound is not None and isinstance(value, (int, float)) and not op(value, bound):
                self.fail(path, value, text.format(_fmt(bound)))
                ok = False
        choices = meta.get("choices")
        if choices is not None and value not in choices:
            self.fail(path, value, "must be one of " + ", ".join(choices))
            ok = False
        check = meta.get("check")
        if ok and check is not None:
            problem = check(value)
            if problem:
                self.fail(path, value, problem)
                ok = False
        return value if ok else _INVALID

    def build_dataclass(self, cls: type[Any], value: Any, path: str) -> Any:
        where = path or "(top level)"
        if not isinstance(value, dict):
            if path:
                self.fail(path, value, "must be a mapping")
            else:
                self.fail("", value, "the file must hold a YAML mapping", show_value=False)
            return _INVALID
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
        kwargs: dict[str, Any] = {}
        bad = False
        for key in value:
            if key not in fields:
                sub = f"{path}.{key}" if path else str(key)
                known = ", ".join(sorted(fields))
                self.fail(sub, None, f"unknown key (known keys at {where}: {known})", False)
                bad = True
        for name, f in fields.items():
            sub = f"{path}.{name}" if path else name
            if name not in value:
                if f.default is _MISSING and f.default_factory is _MISSING:
                    self.fail(sub, None, "missing required key", show_value=False)
                    bad = True
                continue
            conv = self.convert(hints[name], value[name], sub, f.metadata)
            if conv is _INVALID:
                bad = True
            else:
                kwargs[name] = conv
        if bad:
            return _INVALID
        try:
            obj = cls(**kwargs)
        except ValueError as exc:  # cross-field rule raised by __post_init__
            self.fail(path, None, str(exc), show_value=False)
            return _INVALID
        return obj


class _Invalid:
    def __repr__(self) -> str:
        return "<invalid>"


_INVALID: Any = _Invalid()


def build(cls: type[T], data: Any, file: str) -> T:
    """Build ``cls`` from parsed YAML ``data``; raise :class:`ConfigError` listing issues."""
    builder = _Builder(file)
    obj = builder.build_dataclass(cls, data, "")
    if builder.issues or obj is _INVALID:
        raise ConfigError(builder.issues or [ConfigIssue(file, "", "", "invalid")])
    return typing.cast(T, obj)


def read_yaml(path: Path, display: str | None = None) -> Any:
    """Parse ``path`` with the safe loader; raise :class:`ConfigError` naming the file."""
    name = display or str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError([ConfigIssue(name, "", "", "file not found")]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([ConfigIssue(name, "", "", f"cannot be read: {exc}")]) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(
            [ConfigIssue(name, "", "", f"not valid YAML{where}: {problem}")]
        ) from None
    if data is None:
        raise ConfigError([ConfigIssue(name, "", "", "the file is empty")])
    return data


def load(cls: type[T], path: Path, display: str | None = None) -> T:
    """Read and build ``cls`` from the YAML file at ``path``."""
    return build(cls, read_yaml(path, display), display or str(path))


def cross_check(file: str, problems: list[tuple[str, Any, str]]) -> None:
    """Raise :class:`ConfigError` for cross-field problems ``(path, value, rule)``."""
    if problems:
        raise ConfigError([ConfigIssue(file, p, _fmt(v), r) for p, v, r in problems])
