"""Model files: pinned checksums are enforced."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from controller.vision.classifier import (
    NONE_CLASS,
    VIEW_KEYS,
    ClassifierError,
    feature_columns,
    file_sha256,
    load_classifier,
    make_classifier,
    pinned_sha256,
    save_classifier,
)
from controller.vision.defects import FEATURE_NAMES

MODELS = Path(__file__).resolve().parents[2] / "config" / "models"


@pytest.mark.parametrize("name", ["potato_svm", "potato_knn", "apple_svm", "apple_knn"])
def test_shipped_models_load_with_their_pin(name: str) -> None:
    path = MODELS / f"{name}.skops"
    pin = pinned_sha256(path)
    assert pin == file_sha256(path)
    model = load_classifier(path, pin)
    # The potato models: one classifier per view (colour and mono cameras, with and
    # without the relief exposure), each on its view's features; the apple models
    # hold the colour classifier of three-exposure bundles alone.
    views = model if isinstance(model, dict) else {VIEW_KEYS[0]: model}
    assert set(views) == (set(VIEW_KEYS) if name.startswith("potato") else {VIEW_KEYS[0]})
    for key, clf in views.items():
        classes = {str(c) for c in clf.classes_}
        assert NONE_CLASS in classes
        assert {"dark_spot", "dent"} <= classes, key
        assert clf.n_features_in_ == feature_columns(key).size
    assert feature_columns("mono/no_relief").size == len(FEATURE_NAMES) - 6


def test_wrong_checksum_refused(tmp_path: Path) -> None:
    src = MODELS / "potato_svm.skops"
    dst = tmp_path / "m.skops"
    shutil.copy(src, dst)
    with pytest.raises(ClassifierError, match="differs from the pinned"):
        load_classifier(dst, "0" * 64)
    with dst.open("ab") as f:
        f.write(b"tampered")
    with pytest.raises(ClassifierError, match="refusing to load"):
        load_classifier(dst, pinned_sha256(src))


def test_no_pin_refused() -> None:
    with pytest.raises(ClassifierError, match="no sha256 pinned"):
        load_classifier(MODELS / "potato_svm.skops", "")


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ClassifierError, match="model file not found"):
        load_classifier(tmp_path / "none.skops", "ab")


def _fitted(n_features: int, classes: tuple[str, ...]) -> object:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(60, n_features))
    y = np.array([classes[i % len(classes)] for i in range(60)])
    model = make_classifier("knn")
    model.fit(x, y)
    return model


def test_model_of_another_feature_set_refused(tmp_path: Path) -> None:
    path = tmp_path / "old.skops"
    digest = save_classifier(_fitted(len(FEATURE_NAMES) - 4, (NONE_CLASS, "dent")), path)
    with pytest.raises(ClassifierError, match=f"trained on {len(FEATURE_NAMES) - 4} features"):
        load_classifier(path, digest)


def test_model_without_skin_class_refused(tmp_path: Path) -> None:
    path = tmp_path / "noskin.skops"
    digest = save_classifier(_fitted(len(FEATURE_NAMES), ("dent", "bump")), path)
    with pytest.raises(ClassifierError, match="lack 'none'"):
        load_classifier(path, digest)


def test_model_of_the_pipeline_features_loads(tmp_path: Path) -> None:
    path = tmp_path / "ok.skops"
    digest = save_classifier(_fitted(len(FEATURE_NAMES), (NONE_CLASS, "dent")), path)
    model = load_classifier(path, digest)
    assert int(model.n_features_in_) == len(FEATURE_NAMES)
