"""Model files: pinned checksums are enforced."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from controller.vision.classifier import (
    NONE_CLASS,
    ClassifierError,
    file_sha256,
    load_classifier,
    pinned_sha256,
)

MODELS = Path(__file__).resolve().parents[2] / "config" / "models"


@pytest.mark.parametrize("name", ["potato_svm", "potato_knn", "apple_svm", "apple_knn"])
def test_shipped_models_load_with_their_pin(name: str) -> None:
    path = MODELS / f"{name}.skops"
    pin = pinned_sha256(path)
    assert pin == file_sha256(path)
    model = load_classifier(path, pin)
    classes = {str(c) for c in model.classes_}
    assert NONE_CLASS in classes
    assert {"dark_spot", "greening", "dent"} <= classes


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
