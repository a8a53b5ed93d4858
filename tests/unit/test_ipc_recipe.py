"""The recipe record: a validated recipe crossing as bounded msgpack."""

from __future__ import annotations

import contextlib
import struct
import time
import zlib
from pathlib import Path

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.configuration.recipe import load_recipe
from controller.ipc.errors import RecordError
from controller.ipc.recipe import MAX_RECIPE_BYTES, decode_recipe, encode_recipe

RECIPES = Path(__file__).resolve().parents[2] / "config" / "recipes"


@pytest.mark.parametrize("name", ["potato.yaml", "apple.yaml"])
def test_recipe_record_round_trip(name: str) -> None:
    recipe = load_recipe(RECIPES / name)
    raw = encode_recipe(recipe, 7)
    assert len(raw) <= MAX_RECIPE_BYTES
    for validate in (False, True):
        back = decode_recipe(raw, validate=validate)
        assert back.generation == 7
        assert back.recipe == recipe
        assert back.recipe.source_file == recipe.source_file
    t0 = time.perf_counter()
    for _ in range(20):
        decode_recipe(raw)
    per_decode_s = (time.perf_counter() - t0) / 20
    assert per_decode_s < 0.02  # bounded: measured about 0.2 ms


def test_a_damaged_recipe_record_is_refused() -> None:
    raw = bytearray(encode_recipe(load_recipe(RECIPES / "potato.yaml"), 1))
    with pytest.raises(RecordError, match="bytes, must be in"):
        decode_recipe(raw[:8])
    with pytest.raises(RecordError, match="body of"):
        decode_recipe(raw[:-1])
    bad = bytearray(raw)
    bad[-3] ^= 0x20
    with pytest.raises(RecordError, match="checksum does not match"):
        decode_recipe(bad)
    with pytest.raises(RecordError, match="tag 4, expected 7"):
        decode_recipe(b"\x04" + bytes(raw[1:]))


def _recipe_record(body: bytes, generation: int = 2) -> bytes:
    return struct.pack("<BBHIII", 7, 0, 0, generation, len(body), zlib.crc32(body)) + body


def test_a_recipe_record_that_breaks_a_rule_is_refused() -> None:
    recipe = load_recipe(RECIPES / "potato.yaml")
    plain = msgpack.unpackb(encode_recipe(recipe, 2)[16:])
    plain["recipe"]["belt"]["speed_mm_s"] = -3.0
    raw = _recipe_record(msgpack.packb(plain))
    with pytest.raises(RecordError, match=r"belt.speed_mm_s = -3.0: must be > 0"):
        decode_recipe(raw, validate=True)
    plain["recipe"]["belt"]["speed_mm_s"] = "fast"
    with pytest.raises(RecordError, match=r"recipe record 2.belt.speed_mm_s: 'fast' is not a"):
        decode_recipe(_recipe_record(msgpack.packb(plain)))
    deep = [[[[1]]]] * 2000  # more items than a container may hold
    with pytest.raises(RecordError, match="does not unpack"):
        decode_recipe(_recipe_record(msgpack.packb({"recipe": deep})))


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600))
def test_any_body_decodes_or_raises_record_error(data: bytes) -> None:
    with contextlib.suppress(RecordError):
        decode_recipe(_recipe_record(data))
