"""Typed, frozen configuration from YAML, with errors that say where and why.

A configuration class is a frozen dataclass whose fields carry their rules in
``field(metadata=rule(...))``. :func:`build` turns a parsed YAML mapping into such
an object, recursing into nested dataclasses, tuples, mappings and enums, and
collects every problem as a :class:`ConfigIssue` naming the file, the YAML path,
the value and the rule::

    config/recipes/potato.yaml: belt.speed_mm_s = -3: must be > 0

Unknown keys are errors (a typo must not pass silently), missing required keys are
errors, and YAML is read with the safe loader only.

The loader (:class:`StrictLoader`) resolves plain scalars by the YAML 1.2 core
schema rather than PyYAML's YAML 1.1 defaults, so that ``yes``/``no``/``on``/``off``
stay strings (only ``true``/``false`` are booleans), ``010`` is ten (not octal
eight), ``1:30`` is a string (not the sexagesimal 90), ``1e3`` is a number and
``2024-01-01`` is a string. Hexadecimal ``0x1A`` and octal ``0o17`` integers and
``_`` between digits (``1_000_000``) are accepted. A key given twice in one mapping
is an error (PyYAML would silently keep the last one). Fields marked
``rule(internal=True)`` are filled in by the loader, never by the file.
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import math
import re
import reprlib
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


class RuleError(ValueError):
    """Raised by a config dataclass's ``__post_init__`` for a rule that ties fields.

    ``key`` is the field (relative to the dataclass) the message is attached to, so
    the error reads ``file: cycle.housekeeping_period_us = 150: must be ...``.
    """

    def __init__(self, key: str, value: Any, text: str) -> None:
        self.key = key
        self.value = value
        self.text = text
        super().__init__(f"{key} = {_fmt(value)}: {text}")


MAX_FILE_BYTES = 1 << 20
"""Configuration files larger than this (1 MiB) are refused unread."""

MAX_STRING_CHARS = 4096
"""No string value of a configuration file may be longer (PATH_MAX); most have tighter rules."""

NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
NAME_RULE = "must be 1-64 letters, digits, '_', '.' or '-' (not starting with '.' or '-')"


def safe_name(value: str) -> str | None:
    """The rule of names (recipes, products, cells, nodes, defect classes): at most 64
    characters of ``A-Z a-z 0-9 _ . -``, not starting with ``.`` or ``-``."""
    if not value.strip():
        return "must not be empty"
    return None if NAME_RE.match(value) else NAME_RULE


def path_text(max_chars: int = MAX_STRING_CHARS, empty: bool = True) -> Callable[[str], str | None]:
    """The rule of a file path: printable, at most ``max_chars`` UTF-8 bytes."""

    def check(value: str) -> str | None:
        if not value:
            return None if empty else "must not be empty"
        if len(value.encode("utf-8")) > max_chars:
            return f"must be a path of at most {max_chars} bytes"
        if not value.isprintable() or value.strip() != value:
            return "must be a path without control characters or surrounding blanks"
        return None

    return check


def at_least(bound: float) -> Callable[[float], str | None]:
    """A lower bound checked after the field's ``gt``/``ge`` (its message comes first)."""
    return lambda value: None if value >= bound else f"must be >= {_fmt(bound)}"


def rule(
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    choices: tuple[str, ...] | None = None,
    check: Callable[[Any], str | None] | None = None,
    doc: str = "",
    internal: bool = False,
) -> dict[str, Any]:
    """Field metadata: numeric bounds, allowed strings, or a custom check.

    ``check(value)`` returns ``None`` when fine, else the rule text ("must be ...").
    ``internal`` fields are set by the loader; a file that names one gets
    "unknown key".
    """
    return {
        "gt": gt,
        "ge": ge,
        "lt": lt,
        "le": le,
        "choices": choices,
        "check": check,
        "doc": doc,
        "internal": internal,
    }


_SHORT = reprlib.Repr()
_SHORT.maxlevel = 3
_SHORT.maxlist = 6
_SHORT.maxdict = 6
_SHORT.maxstring = 40
_SHORT.maxother = 40
_SHORT.maxlong = 40


def _fmt(value: Any) -> str:
    """A value as shown in a message: short, bounded in time and length."""
    if isinstance(value, str):
        if len(value) > 60:
            value = value[:57] + "..."
        plain = value and value.strip() == value and value.isprintable()
        return value if plain else repr(value)
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int) and value.bit_length() > 190:
        return f"<integer of {value.bit_length()} bits>"
    if isinstance(value, (int, float)):
        return str(value)
    try:
        text = _SHORT.repr(value)
    except Exception:  # a value built by YAML always has a repr; be safe anyway
        text = f"<{type(value).__name__}>"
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
            return self.check_rules(tuple(out), path, meta, shown=value)
        if origin in (Mapping, dict, typing.Mapping) or tp is dict:
            if not isinstance(value, dict):
                self.fail(path, value, "must be a mapping")
                return _INVALID
            _key_t, val_t = args if args else (str, Any)
            result: dict[Any, Any] = {}
            for k, v in value.items():
                if not isinstance(k, str):
                    self.fail(f"{path}.{_fmt(k)}", k, "key must be a string")
                    continue
                conv = self.convert(val_t, v, f"{path}.{_fmt(k)}", {})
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
            try:
                number = float(value)
            except OverflowError:
                number = math.inf
            if not math.isfinite(number):
                self.fail(path, value, "must be a finite number")
                return _INVALID
            return self.check_rules(number, path, meta, shown=value)
        if tp is str:
            if not isinstance(value, str):
                self.fail(path, value, "must be a string")
                return _INVALID
            if len(value) > MAX_STRING_CHARS and meta.get("check") is None:
                self.fail(path, value, f"must be at most {MAX_STRING_CHARS} characters")
                return _INVALID
            return self.check_rules(value, path, meta)
        raise TypeError(f"configuration type {tp!r} at {path} is not supported")

    def check_rules(
        self, value: Any, path: str, meta: Mapping[str, Any], shown: Any = _MISSING
    ) -> Any:
        """Apply the field's bounds, choices and check to the converted ``value``.

        Messages show ``shown`` (the value as written in the file) when given.
        """
        display = value if shown is _MISSING else shown
        ok = True
        for key, op, text in (
            ("gt", lambda a, b: a > b, "must be > {}"),
            ("ge", lambda a, b: a >= b, "must be >= {}"),
            ("lt", lambda a, b: a < b, "must be < {}"),
            ("le", lambda a, b: a <= b, "must be <= {}"),
        ):
            bound = meta.get(key)
            if bound is not None and isinstance(value, (int, float)) and not op(value, bound):
                self.fail(path, display, text.format(_fmt(bound)))
                ok = False
        choices = meta.get("choices")
        if choices is not None and value not in choices:
            self.fail(path, display, "must be one of " + ", ".join(choices))
            ok = False
        check = meta.get("check")
        if ok and check is not None:
            problem = check(value)
            if problem:
                self.fail(path, display, problem)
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
        fields = {
            f.name: f
            for f in dataclasses.fields(cls)
            if f.init and not f.metadata.get("internal", False)
        }
        kwargs: dict[str, Any] = {}
        bad = False
        for key in value:
            if not isinstance(key, str) or key not in fields:
                sub = f"{path}.{_fmt(key)}" if path else _fmt(key)
                known = ", ".join(sorted(fields))
                close = difflib.get_close_matches(str(key), list(fields), n=1)
                hint = f"did you mean {close[0]}? " if close else ""
                self.fail(sub, None, f"unknown key ({hint}known keys at {where}: {known})", False)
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
        except RuleError as exc:  # cross-field rule raised by __post_init__
            self.fail(f"{path}.{exc.key}" if path else exc.key, exc.value, exc.text)
            return _INVALID
        except ValueError as exc:  # an older-style rule: the message names the field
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


class StrictLoader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2 core-schema scalars (see the module doc).

    Only ``null``/``~``/empty, ``true``/``false``, decimal/``0x``/``0o`` integers and
    decimal floats (``1.5``, ``1e3``, ``.inf``, ``.nan``) are resolved; every other
    plain scalar is a string. Integers longer than :data:`MAX_INT_DIGITS` digits
    are a YAML error rather than a crash in ``int()``.
    """


# Start from no implicit resolvers at all (not PyYAML's YAML 1.1 set), then add the
# YAML 1.2 core schema's. add_implicit_resolver copies the dict into the subclass.
StrictLoader.yaml_implicit_resolvers = {}
MAX_INT_DIGITS = 1000

_INT_RE = re.compile(
    r"^(?:[-+]?[0-9]+(?:_[0-9]+)*|0o[0-7]+(?:_[0-7]+)*|0x[0-9a-fA-F]+(?:_[0-9a-fA-F]+)*)$"
)
_FLOAT_RE = re.compile(
    r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
    r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$"
)

StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:null", re.compile(r"^(?:~|null|Null|NULL|)$"), ["~", "n", "N", ""]
)
StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:bool", re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF")
)
StrictLoader.add_implicit_resolver("tag:yaml.org,2002:int", _INT_RE, list("-+0123456789"))
StrictLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_RE, list("-+0123456789."))
StrictLoader.add_implicit_resolver("tag:yaml.org,2002:merge", re.compile(r"^(?:<<)$"), ["<"])


def _construct_int(loader: yaml.SafeLoader, node: yaml.Node) -> int:
    text = str(loader.construct_scalar(node)).replace("_", "")  # type: ignore[arg-type]
    sign = -1 if text.startswith("-") else 1
    text = text.lstrip("+-")
    if len(text) > MAX_INT_DIGITS:
        raise yaml.constructor.ConstructorError(
            None, None, f"integer with more than {MAX_INT_DIGITS} digits", node.start_mark
        )
    try:
        if text.startswith("0x"):
            return sign * int(text[2:], 16)
        if text.startswith("0o"):
            return sign * int(text[2:], 8)
        return sign * int(text, 10)
    except ValueError as exc:  # explicit !!int on a non-integer
        raise yaml.constructor.ConstructorError(
            None, None, f"not an integer: {exc}", node.start_mark
        ) from None


def _construct_float(loader: yaml.SafeLoader, node: yaml.Node) -> float:
    text = str(loader.construct_scalar(node)).replace("_", "")  # type: ignore[arg-type]
    low = text.lower()
    if low in (".inf", "+.inf"):
        return math.inf
    if low == "-.inf":
        return -math.inf
    if low == ".nan":
        return math.nan
    try:
        return float(text)
    except ValueError as exc:  # explicit !!float on a non-number
        raise yaml.constructor.ConstructorError(
            None, None, f"not a number: {exc}", node.start_mark
        ) from None


StrictLoader.add_constructor("tag:yaml.org,2002:int", _construct_int)
StrictLoader.add_constructor("tag:yaml.org,2002:float", _construct_float)


def _key_text(node: yaml.Node) -> str:
    if isinstance(node, yaml.ScalarNode):
        return _fmt(str(node.value))
    return f"<{getattr(node, 'id', 'node')}>"


def duplicate_keys(root: yaml.Node) -> list[tuple[str, int, int]]:
    """Every key given twice in one mapping: ``(yaml path, first line, again line)``.

    Lines count from 1. Keys compare by their resolved tag and text, so ``1`` and
    ``"1"`` differ but two ``speed_mm_s`` do not. Merge keys (``<<``) are skipped
    (a merged mapping may be overridden on purpose). Walks iteratively and visits
    each node once (aliases share nodes), so deep or self-referencing documents
    cannot blow the stack or the time.
    """
    found: list[tuple[str, int, int]] = []
    seen: set[int] = set()
    stack: list[tuple[yaml.Node, str]] = [(root, "")]
    while stack:
        node, path = stack.pop()
        if id(node) in seen:
            continue
        seen.add(id(node))
        if isinstance(node, yaml.MappingNode):
            first: dict[tuple[str, str], int] = {}
            for key_node, value_node in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                text = _key_text(key_node)
                sub = f"{path}.{text}" if path else text
                ident = (key_node.tag, text)
                line = key_node.start_mark.line + 1
                if ident in first and isinstance(key_node, yaml.ScalarNode):
                    found.append((sub, first[ident], line))
                else:
                    first.setdefault(ident, line)
                stack.append((value_node, sub))
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                stack.append((item, f"{path}[{i}]"))
    found.sort(key=lambda d: d[2])
    return found


def parse_yaml(text: str, name: str) -> Any:
    """Parse one YAML document with :class:`StrictLoader`; raise :class:`ConfigError`.

    ``name`` is the file name used in messages. Refuses invalid YAML (with line and
    column), several documents, duplicate keys and an empty document.
    """
    try:
        loader = StrictLoader(text)  # the reader checks the characters here
        try:
            node = loader.get_single_node()
            if node is None:
                raise ConfigError([ConfigIssue(name, "", "", "the file is empty")])
            dups = duplicate_keys(node)
            if dups:
                raise ConfigError(
                    [
                        ConfigIssue(name, path, "", f"duplicate key (line {a}, again at line {b})")
                        for path, a, b in dups
                    ]
                )
            data = loader.construct_document(node)
        finally:
            loader.dispose()
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        context = getattr(exc, "context", None)
        if context and not str(context).startswith("while "):
            problem = f"{context}, {problem}"
        raise ConfigError(
            [ConfigIssue(name, "", "", f"not valid YAML{where}: {problem}")]
        ) from None
    except RecursionError:
        raise ConfigError(
            [ConfigIssue(name, "", "", "not valid YAML: nested too deeply")]
        ) from None
    if data is None:
        raise ConfigError([ConfigIssue(name, "", "", "the file is empty")])
    return data


def read_yaml(path: Path, display: str | None = None) -> Any:
    """Read and parse ``path`` (see :func:`parse_yaml`); raise :class:`ConfigError`.

    Also refuses a missing or unreadable file, one that is not UTF-8 and one larger
    than :data:`MAX_FILE_BYTES`.
    """
    name = display or str(path)
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError([ConfigIssue(name, "", "", "file not found")]) from None
    except OSError as exc:
        raise ConfigError([ConfigIssue(name, "", "", f"cannot be read: {exc}")]) from None
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(
            [ConfigIssue(name, "", "", f"file too large (more than {MAX_FILE_BYTES} bytes)")]
        )
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError([ConfigIssue(name, "", "", f"cannot be read: {exc}")]) from None
    return parse_yaml(text, name)


def load(cls: type[T], path: Path, display: str | None = None) -> T:
    """Read and build ``cls`` from the YAML file at ``path``."""
    return build(cls, read_yaml(path, display), display or str(path))


def cross_check(file: str, problems: list[tuple[str, Any, str]]) -> None:
    """Raise :class:`ConfigError` for cross-field problems ``(path, value, rule)``."""
    if problems:
        raise ConfigError(
            [ConfigIssue(file, p, "" if v is None else _fmt(v), r) for p, v, r in problems]
        )
