"""The recipe record: a recipe parsed and validated by the operations process,
carried to the scan process as a compact, bounded record.

The operations process loads the YAML, runs every rule (``load_recipe``,
``check_against_cell``), and sends :func:`encode_recipe` of the resulting
:class:`~controller.configuration.recipe.Recipe` on the recipe ring, followed by a
``CommandCode.RECIPE`` command that names it by generation. The scan process
never sees YAML.

Format: a 16-byte header (``<BBHIII``: tag 7, flags, reserved, generation, body
length, CRC-32 of the body) and a msgpack body of plain values (maps, lists,
strings, numbers, booleans: the recipe as its YAML would say it, enums as their
values). :func:`decode_recipe` is bounded: it refuses a body longer than
:data:`MAX_RECIPE_BYTES`, unpacks with msgpack's size limits (no ext types, no
binary, at most 1024 items per container), and rebuilds the frozen ``Recipe``
by its type hints (cached): lists become tuples, maps read-only mappings, enum
values enums, and every leaf's type is checked. The field rules are not run
again by default (the operations process ran them, and the CRC guards the bytes
in between); ``decode_recipe(..., validate=True)`` runs them with the same
builder that loads the files, about 20 times slower.

Decoding costs about 0.1 ms (1.2 ms validated; see ``controller bench ipc``). It
holds the interpreter lock for that long, so the scan process does it in its
low-priority task right after the scan body, or at the object boundary where the
recipe applies, never inside the 2 ms scan body.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import struct
import types
import typing
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

import msgpack

from controller.configuration.recipe import Recipe
from controller.configuration.schema import ConfigError, build
from controller.ipc.errors import RecordError
from controller.ipc.records import TAG_RECIPE

MAX_RECIPE_BYTES: Final = 16 * 1024
"""Largest recipe record (header + body); the recipe ring's slot size."""
MAX_CONTAINER_ITEMS: Final = 1024
_HEAD: Final = struct.Struct("<BBHIII")


@dataclass(frozen=True)
class RecipeRecord:
    """A decoded recipe record: the recipe and the generation that names it."""

    generation: int
    recipe: Recipe


def _plain(value: Any) -> Any:
    """``value`` as msgpack-able plain values, the way its YAML would say it."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: _plain(getattr(value, f.name))
            for f in dataclasses.fields(value)
            if f.init and not f.metadata.get("internal", False)
        }
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


def encode_recipe(recipe: Recipe, generation: int) -> bytes:
    """The record for ``recipe`` under ``generation`` (operations side).

    Raises:
        RecordError: the record would be longer than :data:`MAX_RECIPE_BYTES`.
    """
    body = msgpack.packb(
        {"recipe": _plain(recipe), "source_file": recipe.source_file}, use_bin_type=True
    )
    if _HEAD.size + len(body) > MAX_RECIPE_BYTES:
        raise RecordError(
            f"recipe {recipe.name!r}: record of {_HEAD.size + len(body)} bytes > {MAX_RECIPE_BYTES}"
        )
    return _HEAD.pack(TAG_RECIPE, 0, 0, generation, len(body), zlib.crc32(body)) + body


_LEAVES: Final = frozenset({float, int, str, bool})


@functools.cache
def _hints(cls: type[Any]) -> tuple[tuple[str, Any], ...]:
    hints = typing.get_type_hints(cls)
    return tuple(
        (f.name, hints[f.name])
        for f in dataclasses.fields(cls)
        if f.init and not f.metadata.get("internal", False)
    )


def _rebuild(tp: Any, value: Any, path: str) -> Any:
    """``value`` (plain) as an instance of ``tp``; raise RecordError naming ``path``."""
    kind = type(value)
    if tp is kind and kind in _LEAVES:
        return value
    if tp is float and kind is int:
        return float(value)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise RecordError(f"{path}: not a mapping")
        kwargs = {}
        for name, hint in _hints(tp):
            if name in value:
                kwargs[name] = _rebuild(hint, value[name], f"{path}.{name}")
        try:
            return tp(**kwargs)
        except (TypeError, ValueError) as exc:
            raise RecordError(f"{path}: {exc}") from exc
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        return _rebuild(next(a for a in typing.get_args(tp) if a is not type(None)), value, path)
    if origin is tuple:
        if not isinstance(value, list):
            raise RecordError(f"{path}: not a list")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_rebuild(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise RecordError(f"{path}: {len(value)} values, expected {len(args)}")
        return tuple(
            _rebuild(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if origin in (Mapping, dict) or tp is dict:
        if not isinstance(value, dict):
            raise RecordError(f"{path}: not a mapping")
        args = typing.get_args(tp)
        val_t = args[1] if args else Any
        return types.MappingProxyType(
            {str(k): _rebuild(val_t, v, f"{path}.{k}") for k, v in value.items()}
        )
    if tp is Any:
        return value
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError as exc:
            raise RecordError(f"{path}: {value!r} is not a {tp.__name__}") from exc
    raise RecordError(f"{path}: {value!r} is not a {getattr(tp, '__name__', tp)}")


def decode_recipe(payload: bytes | bytearray | memoryview, validate: bool = False) -> RecipeRecord:
    """Rebuild the recipe from a record (scan process, off the scan body).

    ``validate=True`` runs every field rule again (slower; see the module doc).

    Raises:
        RecordError: wrong tag, size or checksum, a body that does not unpack within
            the limits, or a recipe that breaks a field rule (the message names it).
    """
    n = len(payload)
    if n < _HEAD.size or n > MAX_RECIPE_BYTES:
        raise RecordError(
            f"recipe record: {n} bytes, must be in [{_HEAD.size}, {MAX_RECIPE_BYTES}]"
        )
    tag, _flags, _res, generation, length, crc = _HEAD.unpack_from(payload, 0)
    if tag != TAG_RECIPE:
        raise RecordError(f"recipe record: tag {tag}, expected {TAG_RECIPE}")
    if _HEAD.size + length != n:
        raise RecordError(f"recipe record {generation}: body of {length} bytes in {n}")
    body = bytes(memoryview(payload)[_HEAD.size :])
    if zlib.crc32(body) != crc:
        raise RecordError(f"recipe record {generation}: checksum does not match")
    try:
        data = msgpack.unpackb(
            body,
            raw=False,
            strict_map_key=True,
            max_str_len=MAX_RECIPE_BYTES,
            max_bin_len=0,
            max_ext_len=0,
            max_array_len=MAX_CONTAINER_ITEMS,
            max_map_len=MAX_CONTAINER_ITEMS,
        )
    except (ValueError, msgpack.UnpackException) as exc:
        raise RecordError(f"recipe record {generation}: body does not unpack: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("recipe"), dict):
        raise RecordError(f"recipe record {generation}: body is not a recipe")
    source = data.get("source_file", "")
    where = f"recipe record {generation}"
    if validate:
        try:
            recipe = build(Recipe, data["recipe"], where)
        except ConfigError as exc:
            raise RecordError(str(exc)) from exc
    else:
        recipe = _rebuild(Recipe, data["recipe"], where)
    if isinstance(source, str) and source:
        recipe = dataclasses.replace(recipe, source_file=source)
    return RecipeRecord(generation, recipe)
