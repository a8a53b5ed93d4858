"""Training and benchmark scenes and settings come from the recipe they run for."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from harness.bench.vision import run_bench
from harness.training import product_for, recipe_named, scenes, settings_for
from sim_hw.scene import CameraRig


@pytest.mark.parametrize("name", ["potato", "apple"])
def test_product_and_search_box_follow_the_recipe(name: str) -> None:
    r = recipe_named(name)
    p = product_for(name)
    ps = r.product_size
    assert (p.length_mm, p.width_mm, p.height_mm) == (ps.length_mm, ps.width_mm, ps.height_mm)
    st = settings_for(name, "knn")
    assert st.max_object_height_mm == r.vision.max_object_height_mm
    assert st.max_object_height_mm >= ps.height_mm[1]
    assert st.max_object_length_mm > ps.length_mm[1]
    assert st.min_defect_diameter_mm == r.vision.min_defect_diameter_mm
    assert st.l_offset_mm == r.treatment.l_offset_mm
    assert st.model_file == f"config/models/{name}_knn.skops"
    # The recipe's own classifier and pin when none is asked for.
    own = settings_for(name)
    assert (own.classifier, own.model_sha256) == (r.vision.classifier.value, r.vision.model_sha256)


def test_rendered_apples_have_the_recipe_height() -> None:
    lo, hi = recipe_named("apple").product_size.height_mm
    heights = []
    for obj, _, gt in scenes("apple", 3, 17, CameraRig.default()):
        bot, top = obj.extent_body_in_b()
        heights.append(float(top[2] - bot[2]))
        # Resting on the belt: the body's centre is its resting height up.
        assert gt.centre_b[2] == pytest.approx(obj.resting_height(), abs=1e-6)
    # Deformation moves the extent by a little around the drawn height.
    assert all(lo - 1.5 <= h <= hi + 1.5 for h in heights), heights
    assert float(np.mean(heights)) > 60.0


def test_bench_runs_with_the_recipe_settings() -> None:
    args = argparse.Namespace(
        objects=1,
        seed=2,
        recipe="apple",
        calib=None,
        skip_middlebury=True,
        json=True,
        out=None,
        repeats=2,
    )
    res = run_bench(args)
    r = recipe_named("apple")
    assert res["max_object_height_mm"] == r.vision.max_object_height_mm
    assert res["product_height_mm"] == list(r.product_size.height_mm)
    assert res["latency_repeats"] == 2
    for c in res["classifiers"].values():
        assert c["uninspected"] == 0
        # The headline latency is each object's fastest run, never above its first.
        assert 0.0 < c["latency_p99_ms"] <= c["latency_first_p99_ms"]
        assert c["latency_spread_median"] >= 1.0
