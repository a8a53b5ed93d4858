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

import contextlib
import json
import multiprocessing
import os
import signal
import struct
from pathlib import Path

from sim_hw.objects import TuberSpec
from sim_hw.plant import ExposureEvent, SimPlant
from sim_hw.truth import PlacedScene, truth_in_view

EVENT = struct.Struct("<qqq???d")
"""One exposure on the pipe to the writer process: index, t_ns, encoder count, laser,
LEDs, raking LED, belt travel (mm). 35 bytes, so a write is atomic (PIPE_BUF)."""
CLOSE_TIMEOUT_S = 30.0


class TruthCameraWriter:
    """Hooks the plant's exposures and writes one JSON file per exposure.

    Keys: ``exposure_index``, ``t_ns``, ``encoder_count``, the lights at the exposure
    (``laser``, ``led``: the modules' LEDs, ``raking``: the raking LED) and ``truth``.
    The truth (from the exposure's belt travel and the objects' placements) is worked
    out and the file written by a process of its own: the field devices' loop only
    writes the exposure's 35 bytes to a pipe that never blocks it, and shares no
    interpreter lock with the long numpy and JSON calls a truth takes (1500 surface
    points: milliseconds in one call, during which a thread of the loop's process
    could not run). An exposure that finds the pipe full (the writer 1,800 exposures
    behind) is counted in ``dropped`` and has no file.
    :meth:`close` lets the writer finish what is queued and waits for it.
    """

    def __init__(self, plant: SimPlant, out_dir: str | Path, camera_x_mm: float) -> None:
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.camera_x_mm = camera_x_mm
        self.sent = 0
        self.dropped = 0
        ctx = multiprocessing.get_context("spawn")
        reader, writer = ctx.Pipe(duplex=False)
        scene = PlacedScene(list(plant.placed), plant.beam_height_mm)
        self._proc = ctx.Process(
            target=_write_loop,
            args=(reader, scene, str(self.out), camera_x_mm),
            name="truth-files",
            daemon=True,
        )
        self._proc.start()
        reader.close()
        self._conn = writer
        self._fd: int | None = writer.fileno()
        os.set_blocking(self._fd, False)
        plant.on_exposure.append(self._on_exposure)

    def _on_exposure(self, ev: ExposureEvent) -> None:
        if self._fd is None:
            return
        rec = EVENT.pack(
            ev.index, ev.t_ns, ev.encoder_count, ev.laser, ev.led, ev.raking, ev.belt_travel_mm
        )
        try:
            os.write(self._fd, rec)
        except (BlockingIOError, BrokenPipeError):
            self.dropped += 1
        else:
            self.sent += 1

    @property
    def written(self) -> int:
        """Exposure files in the folder so far."""
        return sum(1 for _ in self.out.glob("exp_*.json"))

    @property
    def failed(self) -> str | None:
        """Why the writer process ended before its pipe did (None: it has not)."""
        code = self._proc.exitcode
        if code is None or (code == 0 and self._fd is None):
            return None
        return f"the exposure-file writer exited with code {code}"

    def close(self) -> str | None:
        """End the pipe; the writer writes every exposure sent, then exits. Returns
        what went wrong with the writer (None: every exposure sent was written)."""
        if self._fd is None:
            return self.failed
        self._fd = None
        self._conn.close()
        self._proc.join(CLOSE_TIMEOUT_S)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(1.0)
            return f"the exposure-file writer did not finish within {CLOSE_TIMEOUT_S:.0f} s"
        return self.failed


def _write_loop(conn: object, scene: PlacedScene, out_dir: str, camera_x_mm: float) -> None:
    """The writer process: one file per exposure record, until the pipe ends."""
    # Ended by its pipe only (sim_hw closes it, or it ends with sim_hw): a SIGTERM or
    # Ctrl-C to sim_hw's process group would lose the exposures still in the pipe.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Never at the loop's real-time priority (a child inherits it), never before it.
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.nice(5)
    fd = conn.fileno()  # type: ignore[attr-defined]
    out = Path(out_dir)
    buf = b""
    while chunk := os.read(fd, 64 * EVENT.size):
        buf += chunk
        n = len(buf) // EVENT.size
        for k in range(n):
            index, t_ns, count, laser, led, raking, travel = EVENT.unpack_from(buf, k * EVENT.size)
            ev = ExposureEvent(
                index=index,
                t_ns=t_ns,
                laser=laser,
                led=led,
                raking=raking,
                belt_travel_mm=travel,
                encoder_count=count,
            )
            doc = {
                "exposure_index": index,
                "t_ns": t_ns,
                "encoder_count": count,
                "laser": laser,
                "led": led,
                "raking": raking,
                "truth": truth_in_view(scene, ev, camera_x_mm),
            }
            final = out / f"exp_{index:06d}.json"
            tmp = out / f".exp_{index:06d}.tmp"
            tmp.write_text(json.dumps(doc), encoding="utf-8")
            os.replace(tmp, final)
        buf = buf[n * EVENT.size :]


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
