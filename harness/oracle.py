"""The oracle: sim_hw's ground truth published as goals through the vision interface.

Only behind an explicit option (``controller simulate --vision oracle``), named in
the report. It plays a perfect vision system: for each capture the controller made,
it finds the object that was in front of the cameras at the pattern exposure, and
reports its true defects and surface in the *controller's* belt frame of that
object, converted with the encoder counts the controller recorded in the capture
meta (as the real pipeline does). Results come back after a fixed virtual latency,
so lockstep runs stay repeatable.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

from controller.cell.sequencer import CaptureRecord
from controller.configuration.recipe import Recipe
from controller.goals import InspectionStatus, ObjectInspection
from controller.vision.oracle import inspection_from_truth
from sim_hw.plant import ExposureEvent, SimPlant
from sim_hw.truth import exposure_near, truth_arrays_in_view


class OracleVision:
    """An inspection source fed from captures; ``poll()`` releases after ``latency_s``."""

    def __init__(
        self,
        plant: SimPlant,
        recipes: Callable[[str], Recipe],
        camera_x_mm: float,
        latency_s: float = 0.06,
    ) -> None:
        self.plant = plant
        self.recipes = recipes
        self.camera_x_mm = camera_x_mm
        self.latency_s = latency_s
        self._pending: deque[tuple[float, ObjectInspection]] = deque()
        self._captures: deque[tuple[CaptureRecord, float]] = deque()
        self.now_s = 0.0
        self.t0_ns = 0
        self.matched: dict[int, int] = {}  # controller object id -> plant object index
        self.shifts: dict[int, float] = {}  # controller belt frame x - true belt frame x, mm
        self.observers: list[Callable[[CaptureRecord, ObjectInspection], None]] = []
        """Called with each capture and the inspection made of it (tests compare)."""

    def submit(self, rec: CaptureRecord, now_s: float) -> None:
        self._captures.append((rec, now_s))

    def _exposure_near(self, t_s: float) -> ExposureEvent | None:
        return exposure_near(self.plant, self.t0_ns, t_s)

    def _inspect(self, rec: CaptureRecord) -> ObjectInspection:
        ev = self._exposure_near(rec.pattern.t_s)
        if ev is None:
            return ObjectInspection(
                rec.object_id,
                InspectionStatus.UNINSPECTED,
                reason="camera gave no image",
                source="oracle",
            )
        truth = truth_arrays_in_view(self.plant, ev, self.camera_x_mm)
        if truth is None:
            return ObjectInspection(
                rec.object_id,
                InspectionStatus.UNINSPECTED,
                reason="no object in view",
                source="oracle",
            )
        self.matched[rec.object_id] = int(truth["object_index"])
        insp, shift = inspection_from_truth(truth, rec, self.recipes(rec.recipe), self.latency_s)
        self.shifts[rec.object_id] = shift
        return insp

    def process(self, now_s: float) -> None:
        """Inspect captures whose last (relief) exposure has happened."""
        self.now_s = now_s
        while self._captures:
            rec, t_sub = self._captures[0]
            if now_s < rec.relief.t_s + 0.002:
                break
            self._captures.popleft()
            insp = self._inspect(rec)
            for observe in self.observers:
                observe(rec, insp)
            self._pending.append((t_sub + self.latency_s, insp))

    def poll(self) -> list[ObjectInspection]:
        out = []
        while self._pending and self._pending[0][0] <= self.now_s + 1e-9:
            out.append(self._pending.popleft()[1])
        return out
