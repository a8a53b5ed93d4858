"""Ground-truth tubers: the dense surface samplings are computed once per object."""

from __future__ import annotations

import numpy as np

from sim_hw.objects import DefectMix, ProductRange, generate_objects


def _specs():  # type: ignore[no-untyped-def]
    product = ProductRange((60.0, 90.0), (40.0, 60.0), (35.0, 55.0))
    mix = DefectMix(defect_free_fraction=0.0)
    return generate_objects(np.random.default_rng(3), 3, product, mix, (100.0, 200.0))


def test_defects_are_computed_once_and_handed_out_as_copies() -> None:
    spec = _specs()[0]
    assert spec.defects
    first = spec.defects_in_b(40.0)
    # the samplings are kept on the object (also when the class is compiled, where a
    # cached_property had nowhere to keep them and recomputed on every call)
    assert ("defects", 40.0) in spec._cache and ("centre", 40.0) in spec._cache
    first[0][1][:] = 1e9  # a caller scribbling on its copy
    again = spec.defects_in_b(40.0)
    assert all(np.isfinite(p).all() and np.abs(p).max() < 500.0 for _d, p, _n in again)
    assert spec.centre_b(40.0)[2] == spec.resting_height()


def test_the_cache_is_not_part_of_equality_or_hashing() -> None:
    a, b = _specs()[0], _specs()[0]
    a.defects_in_b(40.0)
    assert a == b and hash(a) == hash(b) and not b._cache
    assert "_cache" not in repr(a)
