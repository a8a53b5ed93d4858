"""Vision: calibration, stereo reconstruction, defect detection and 3D defect goals.

Modules (all positions in mm; results in the object's belt frame B):

* :mod:`~drivers.cameras.bundle` - capture bundles (``CaptureBundle``,
  ``save_bundle``, ``load_bundle``, ``BundleError``).
* :mod:`~controller.vision.calibration` - camera models and the calibration file,
  chessboard calibration; :mod:`~controller.vision.calibrate_cli`.
* :mod:`~controller.vision.stereo`, :mod:`~controller.vision.model3d`,
  :mod:`~controller.vision.surface` - rectification and bounded SGBM, the closed
  surface, star-shaped ray casting; :mod:`~controller.vision.dots` - the laser dots
  triangulated one by one and their relief.
* :mod:`~controller.vision.defects`, :mod:`~controller.vision.classifier` - candidate
  regions, features, specular highlights, SVM / KNN model files pinned by SHA-256
  (one classifier per camera kind and exposure set).
* :mod:`~controller.vision.pipeline` - ``VisionSettings``, ``VisionPipeline``.
* :mod:`~controller.vision.worker` - ``VisionWorker`` (the pipeline in a process).
* :mod:`~controller.vision.inspect_cli` - the pipeline on saved bundles.
* :mod:`~controller.vision.oracle` - the ``--vision oracle`` stand-in (ground truth
  documents as inspections).

Training on rendered scenes wires vision to the simulated plant and so lives in the
harness (:mod:`harness.training`, :mod:`harness.train_cli`; labelled captures:
:mod:`harness.labels`; the robustness suite: :mod:`harness.bench.vision_robust`).
"""
