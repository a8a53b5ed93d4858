"""Simulated cameras of the separate sim_hw process: exposures written to a folder.

Each rising edge of the camera trigger output is an exposure. With ``--camera-dir
DIR`` sim_hw writes one file per exposure, ``DIR/exp_000123.json``, written to a
temporary name and renamed, so a reader never sees half a file. In ``oracle`` mode
the file holds the ground truth in front of the cameras at that instant (see
:func:`sim_hw.oracle.truth_in_view`); the controller turns it into goals only when
it runs with ``--vision oracle``. The files play the frame grabber's role: the
controller pairs them with its own capture records in trigger order.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from sim_hw.oracle import truth_in_view
from sim_hw.plant import ExposureEvent, SimPlant


class TruthCameraWriter:
    """Hooks the plant's exposures and writes one JSON file per exposure."""

    def __init__(self, plant: SimPlant, out_dir: str | Path, camera_x_mm: float) -> None:
        self.plant = plant
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.camera_x_mm = camera_x_mm
        self.written = 0
        plant.on_exposure.append(self._on_exposure)

    def _on_exposure(self, ev: ExposureEvent) -> None:
        truth = truth_in_view(self.plant, ev, self.camera_x_mm)
        doc = {
            "exposure_index": ev.index,
            "t_ns": ev.t_ns,
            "encoder_count": ev.encoder_count,
            "laser": ev.laser,
            "led": ev.led,
            "truth": truth,
        }
        final = self.out / f"exp_{ev.index:06d}.json"
        tmp = self.out / f".exp_{ev.index:06d}.tmp"
        tmp.write_text(json.dumps(doc), encoding="utf-8")
        os.replace(tmp, final)
        self.written += 1
