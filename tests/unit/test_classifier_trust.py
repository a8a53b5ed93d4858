"""Model files are trusted type by type: a crafted skops file runs nothing at load."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import pytest

from controller.vision.classifier import (
    ALLOWED_MODEL_LOADERS,
    ALLOWED_MODEL_TYPES,
    ClassifierError,
    file_sha256,
    load_classifier,
    model_types,
    pinned_sha256,
)

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = sorted((ROOT / "config" / "models").glob("*.skops"))


def node(module: str, cls: str, loader: str, ident: int, **extra: Any) -> dict[str, Any]:
    return {"__class__": cls, "__module__": module, "__loader__": loader, "__id__": ident, **extra}


def json_str(text: str, ident: int) -> dict[str, Any]:
    return node("builtins", "str", "JsonNode", ident, content=json.dumps(text), is_json=True)


def write_skops(path: Path, schema: dict[str, Any]) -> str:
    schema = {**schema, "protocol": 2, "_skops_version": "0.16.0"}
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("schema.json", json.dumps(schema))
    return file_sha256(path)


def eval_payload(marker: Path) -> dict[str, Any]:
    """A skops schema whose constructor is ``builtins.eval`` of code writing ``marker``."""
    code = f"open({str(marker)!r}, 'w').write('ran')"
    args = node("builtins", "tuple", "TupleNode", 2, content=[json_str(code, 3)])
    return node("builtins", "eval", "ConstructorFromReduceNode", 1, content=args)


def test_constructor_calling_eval_runs_nothing(tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    model = tmp_path / "evil.skops"
    sha = write_skops(model, eval_payload(marker))
    with pytest.raises(ClassifierError) as info:
        load_classifier(model, sha)
    assert not marker.exists()
    text = str(info.value)
    assert str(model) in text
    assert "untrusted type builtins.eval" in text


def test_eval_inside_a_pipeline_runs_nothing(tmp_path: Path) -> None:
    # The payload hidden as a step of an otherwise ordinary Pipeline.
    marker = tmp_path / "marker"
    steps = node(
        "builtins",
        "list",
        "ListNode",
        10,
        content=[
            node(
                "builtins",
                "tuple",
                "TupleNode",
                11,
                content=[json_str("x", 12), eval_payload(marker)],
            )
        ],
    )
    attrs = node("builtins", "dict", "DictNode", 20, content={"steps": steps}, key_types={})
    model = tmp_path / "pipeline.skops"
    sha = write_skops(model, node("sklearn.pipeline", "Pipeline", "ObjectNode", 30, content=attrs))
    with pytest.raises(ClassifierError, match=r"untrusted type builtins\.eval"):
        load_classifier(model, sha)
    assert not marker.exists()


def test_an_allowed_type_through_a_calling_loader_is_refused(tmp_path: Path) -> None:
    args = node("builtins", "tuple", "TupleNode", 2, content=[json_str("1", 3)])
    model = tmp_path / "reduce.skops"
    sha = write_skops(model, node("builtins", "str", "ConstructorFromReduceNode", 1, content=args))
    with pytest.raises(ClassifierError, match="untrusted skops loader ConstructorFromReduceNode"):
        load_classifier(model, sha)


def test_a_function_named_as_a_type_is_refused(tmp_path: Path) -> None:
    model = tmp_path / "func.skops"
    sha = write_skops(model, node("os", "system", "FunctionNode", 1, content={}))
    with pytest.raises(ClassifierError, match=r"untrusted type os\.system"):
        load_classifier(model, sha)


def test_not_a_zip_is_refused(tmp_path: Path) -> None:
    model = tmp_path / "junk.skops"
    model.write_bytes(b"not a zip at all")
    with pytest.raises(ClassifierError, match="not a skops model file"):
        load_classifier(model, file_sha256(model))


def test_the_allowed_types_are_those_of_the_shipped_models() -> None:
    assert len(SHIPPED) == 4
    types: set[str] = set()
    loaders: set[str] = set()
    for f in SHIPPED:
        t, lo = model_types(f)
        types |= t
        loaders |= lo
    # Exactly what the shipped classifiers need: nothing more is trusted.
    assert types == ALLOWED_MODEL_TYPES
    assert loaders == ALLOWED_MODEL_LOADERS
    assert not any(t.endswith(".") or "*" in t for t in ALLOWED_MODEL_TYPES)
    builtins = {t for t in ALLOWED_MODEL_TYPES if t.startswith("builtins.")}
    assert builtins == {"builtins.dict", "builtins.list", "builtins.str", "builtins.tuple"}


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_models_load(path: Path) -> None:
    model = load_classifier(path, pinned_sha256(path))
    for clf in model.values() if isinstance(model, dict) else (model,):
        assert "none" in {str(c) for c in clf.classes_}
