"""Simulated scene: the camera rig and the renderer of capture bundles.

Public API:

* :class:`CameraRig` - ``CameraRig.default(x_cam_mm=50.0)`` (the rig of
  ``config/calibration/sim_rig.yaml``) and ``CameraRig.from_calibration(path)``.
* :func:`render_bundle` ``(tuber, object_id, s0_counts, pattern_counts, led_counts,
  counts_per_mm, rig, rng, *, beam_height_mm=10.0, velocity_mm_s=400.0,
  pattern_t_s=0.0, recipe="potato") -> (CaptureBundle, GroundTruth)``.
* :func:`render_scene` - the same with the exposures placed under the cameras.
* :class:`GroundTruth`, :class:`GtDefect` - the truth in the object's belt frame B,
  for scoring only.
* :func:`render_board_view` - a chessboard seen by one camera (calibration tests).
"""

from sim_hw.scene.board import render_board_view
from sim_hw.scene.render import GroundTruth, GtDefect, render_bundle, render_scene
from sim_hw.scene.rig import CameraRig

__all__ = [
    "CameraRig",
    "GroundTruth",
    "GtDefect",
    "render_board_view",
    "render_bundle",
    "render_scene",
]
