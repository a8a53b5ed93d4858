"""Simulated cameras of the separate sim_hw process: exposures written to a folder.

Each rising edge of the camera trigger output is an exposure. With ``--camera-dir
DIR`` sim_hw writes one file per exposure, ``DIR/exp_000123.json``, written to a
temporary name and renamed, so a reader never sees half a file. In ``oracle`` mode
the file holds the ground truth in front of the cameras at that instant (see
:func:`sim_hw.truth.truth_in_view`); the controller turns it into goals only when
it runs with ``--vision oracle``. The files play the frame grabber's role: the
controller pairs them with its own capture records in trigger order.
"""

from __future__ import annotations

import json
import os
import queue
import threading
from pathlib import Path

from sim_hw.objects import TuberSpec
from sim_hw.plant import ExposureEvent, SimPlant
from sim_hw.truth import truth_in_view


class TruthCameraWriter:
    """Hooks the plant's exposures and writes one JSON file per exposure.

    Keys: ``exposure_index``, ``t_ns``, ``encoder_count``, the lights at the exposure
    (``laser``, ``led``: the modules' LEDs, ``raking``: the raking LED) and ``truth``.
    The truth (from the exposure's belt travel and the objects' placements) is worked
    out and the file written by a thread of its own, so the field devices' loop never
    waits for either.
    :meth:`close` writes what is queued and ends the thread.
    """

    def __init__(self, plant: SimPlant, out_dir: str | Path, camera_x_mm: float) -> None:
        self.plant = plant
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.camera_x_mm = camera_x_mm
        self.written = 0
        self._queue: queue.SimpleQueue[ExposureEvent | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._write_loop, name="truth-files", daemon=True)
        self._thread.start()
        plant.on_exposure.append(self._on_exposure)

    def _on_exposure(self, ev: ExposureEvent) -> None:
        # The truth depends only on the event (belt travel at the exposure) and the
        # objects' placements: the writer thread works it out.
        self._queue.put(ev)

    def _write_loop(self) -> None:
        while (ev := self._queue.get()) is not None:
            doc = {
                "exposure_index": ev.index,
                "t_ns": ev.t_ns,
                "encoder_count": ev.encoder_count,
                "laser": ev.laser,
                "led": ev.led,
                "raking": ev.raking,
                "truth": truth_in_view(self.plant, ev, self.camera_x_mm),
            }
            index = ev.index
            final = self.out / f"exp_{index:06d}.json"
            tmp = self.out / f".exp_{index:06d}.tmp"
            tmp.write_text(json.dumps(doc), encoding="utf-8")
            os.replace(tmp, final)
            self.written += 1

    def close(self) -> None:
        """Write every queued exposure, then end the writer thread."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()


def render_capture(
    plant: SimPlant,
    rig: object,
    pattern: ExposureEvent,
    led: ExposureEvent,
    relief: ExposureEvent | None,
    object_index: int,
    seed: int,
    recipe: str,
) -> object:
    """Render the bundle the four cameras took at these exposures (lockstep): the
    laser grid, the LEDs with the raking LED, and (``relief``, if given) the LEDs
    without it.

    The images show the object where it truly was at each exposure; the bundle's
    meta is left for the controller to fill with its own capture record (the
    encoder counts it latched and predicted), as a real frame grabber's images
    carry no belt position. Returns the :class:`drivers.cameras.bundle.CaptureBundle`.
    """
    placed = plant.placed[object_index]
    cpm = plant.cell.belt.encoder_counts_per_mm
    return render_object(
        placed.spec,
        object_index,
        lead_counts(pattern.belt_travel_mm, placed.d_mm, cpm),
        lead_counts(led.belt_travel_mm, placed.d_mm, cpm),
        None if relief is None else lead_counts(relief.belt_travel_mm, placed.d_mm, cpm),
        cpm,
        rig,
        seed,
        beam_height_mm=plant.cell.layout.light_barrier_height_mm,
        velocity_mm_s=max(plant.belt_velocity_mm_s, 1.0),
        pattern_t_s=pattern.t_ns / 1e9,
        recipe=recipe,
    )


def lead_counts(belt_travel_mm: float, d_mm: float, counts_per_mm: float) -> int:
    """Encoder counts of belt travel from an object's light-barrier instant (``d_mm``)
    to ``belt_travel_mm``: the position the renderer draws the object at."""
    return round((belt_travel_mm - d_mm) * counts_per_mm)


def render_object(
    spec: TuberSpec,
    object_index: int,
    pattern_counts: int,
    led_counts: int,
    relief_counts: int | None,
    counts_per_mm: float,
    rig: object,
    seed: int,
    *,
    beam_height_mm: float,
    velocity_mm_s: float = 500.0,
    pattern_t_s: float = 0.0,
    recipe: str = "potato",
) -> object:
    """The bundle of object ``object_index`` with its exposures at these counts of
    belt travel since its light-barrier instant (:func:`lead_counts`): what
    :func:`render_capture` renders, and sim_hw's camera workers too (the images
    depend on the counts, the object, ``seed`` and the recipe's palette only;
    ``velocity_mm_s`` and ``pattern_t_s`` go into the meta)."""
    import numpy as np

    from sim_hw.scene.render import render_bundle

    bundle, _gt = render_bundle(
        spec,
        object_index,
        0,
        pattern_counts,
        led_counts,
        counts_per_mm,
        rig,  # type: ignore[arg-type]
        np.random.default_rng(seed * 100_003 + object_index),
        beam_height_mm=beam_height_mm,
        velocity_mm_s=velocity_mm_s,
        pattern_t_s=pattern_t_s,
        recipe=recipe,
        relief_counts=relief_counts,
    )
    return bundle
