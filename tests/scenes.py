"""The one tuber the vision and renderer unit tests draw, with the defects a test needs."""

from __future__ import annotations

from sim_hw.objects import DefectSpec, TuberSpec


def sample_tuber(defects: tuple[DefectSpec, ...] = (), seed: int = 3) -> TuberSpec:
    """A mid-sized tuber, slightly deformed and turned, ``defects`` on its skin;
    ``seed`` its skin texture."""
    return TuberSpec(
        object_index=0,
        semi_axes_mm=(36.0, 27.0, 21.0),
        deform=(0.03, -0.01, 0.01, 1.0, 0.01),
        yaw_deg=12.0,
        y_mm=-6.0,
        gap_before_mm=40.0,
        defects=defects,
        texture_seed=seed,
    )
