"""The short robustness suite: the pipeline on held-out scenes whose look varies (mono
cameras, randomised appearance, gloss, the second scene style, two exposures).

The long suite is ``controller bench vision-robust`` (docs/benchmarks.md); this one
runs a few objects per family so that a regression that blinds a family (as the mono
cameras were blind before: 0 % recall) fails CI.
"""

from __future__ import annotations

import pytest

from harness.bench.vision_robust import evaluate, families

HELD_OUT_SEED = 502
"""A reporting seed, never used for training (1000 up) or tuning."""

FAMILIES = (
    "nominal_mono",
    "randomised",
    "randomised_mono",
    "gloss_2",
    "style2_mono",
    "two_exposure",
)


@pytest.fixture(scope="module")
def scores() -> dict[str, dict[str, object]]:
    return evaluate("potato", list(FAMILIES), 4, HELD_OUT_SEED)


def test_every_family_is_reported(scores: dict[str, dict[str, object]]) -> None:
    assert set(scores) == set(FAMILIES)
    assert set(FAMILIES) <= set(families())
    for name, s in scores.items():
        assert s["uninspected"] == 0, name
        assert s["true_defects"] > 0, name
        assert s["camera"] == ("mono" if "mono" in name else "colour")


@pytest.mark.parametrize("family", FAMILIES)
def test_no_family_is_blind(scores: dict[str, dict[str, object]], family: str) -> None:
    """Every family finds defects (the accuracy targets are the bench's, on many more
    objects: docs/benchmarks.md); the monochrome cameras and the two-exposure bundles,
    blind and uninspected before, find at least half of theirs."""
    s = scores[family]
    recall = s["recall"]
    assert isinstance(recall, float), s
    assert recall >= (0.5 if family in ("nominal_mono", "two_exposure") else 0.25), s
    assert s["detections"] > 0, s


def test_training_seeds_are_refused() -> None:
    with pytest.raises(ValueError, match="training seeds"):
        evaluate("potato", ["nominal"], 1, 1000)
