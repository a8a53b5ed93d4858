"""The vision code's fast numerics give exactly what numpy's general routines give."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.vision.defects import _median
from controller.vision.surface import row_dot, row_norm


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(min_value=1000, max_value=20000),
    seed=st.integers(min_value=0, max_value=2**31 - 1),
    kind=st.sampled_from(["normal", "heavy", "ties", "skewed"]),
)
def test_selection_median_equals_numpy_median(n: int, seed: int, kind: str) -> None:
    # From 1024 values on, the median is selected from a bracket, not sorted.
    rng = np.random.default_rng(seed)
    if kind == "normal":
        v = rng.normal(0.0, 1.0, n)
    elif kind == "heavy":
        v = rng.standard_cauchy(n)
    elif kind == "ties":
        v = rng.integers(-3, 4, n).astype(np.float64)
    else:
        v = rng.exponential(1.0, n) ** 3
    v = v.astype(np.float32)
    got = _median(v)
    assert got == np.median(v)
    assert np.asarray(got).dtype == np.float32


def test_selection_median_falls_back_on_non_finite_values() -> None:
    v = np.random.default_rng(3).normal(size=5000).astype(np.float32)
    v[17] = np.nan
    assert np.isnan(_median(v)) and np.isnan(np.median(v))


@settings(max_examples=40, deadline=None)
@given(n=st.integers(min_value=0, max_value=500), seed=st.integers(0, 2**31 - 1))
def test_row_norm_and_dot_match_numpy_bit_for_bit(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = rng.normal(0.0, 100.0, (n, 3))
    b = rng.normal(0.0, 100.0, (n, 3))
    assert np.array_equal(row_norm(a), np.linalg.norm(a, axis=1))
    assert np.array_equal(row_dot(a, b), np.sum(a * b, axis=1))
