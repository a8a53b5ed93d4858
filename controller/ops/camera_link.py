"""Camera link of the daemon: exposures from the camera side, paired with captures.

The cell's sequencer records a :class:`~controller.cell.sequencer.CaptureRecord`
for every object it triggers (predicted encoder counts of its three exposures:
pattern, LED, relief); the camera side delivers one file per exposure into a folder
(sim_hw's :mod:`sim_hw.cameras`, or a frame grabber writing the same layout). The
link pairs the record's pattern exposure with the file of a laser-on exposure by
encoder count (32-bit, wrap-safe; files with the laser off, the LED and relief
exposures, are not used for matching), turns the pair into an inspection and
queues it for the cyclic task, which only calls :meth:`poll` (never blocks).

``oracle`` mode turns the ground truth in the file into goals (only behind the
explicit ``--vision oracle`` option, which the status names). An exposure that does
not arrive within ``timeout_s`` of the record's last (relief) exposure makes its
object uninspected.
"""

from __future__ import annotations

import contextlib
import json
import logging
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from controller.cell.sequencer import CaptureRecord
from controller.configuration.recipe import Recipe
from controller.goals import InspectionStatus, ObjectInspection

log = logging.getLogger(__name__)

COUNT_MODULUS = 1 << 32
MATCH_TOLERANCE_MM = 20.0


class FileCameraLink:
    """Pairs capture records with exposure files; results for the cyclic task."""

    def __init__(
        self,
        folder: str | Path,
        recipes: Callable[[str], Recipe],
        counts_per_mm: float,
        timeout_s: float = 1.0,
        latency_s: float = 0.0,
    ) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.recipes = recipes
        self.counts_per_mm = counts_per_mm
        self.timeout_s = timeout_s
        self.latency_s = latency_s
        self._captures: deque[CaptureRecord] = deque()  # appended by the cyclic task
        self._waiting: list[CaptureRecord] = []
        self._exposures: list[dict[str, Any]] = []
        self._seen: set[str] = set()
        self._results: deque[ObjectInspection] = deque()
        self.captured = 0
        self.inspected = 0
        self.uninspected = 0

    # -- the cyclic task's side (never blocks) -------------------------------------------

    def on_capture(self, rec: CaptureRecord) -> None:
        self.captured += 1
        self._captures.append(rec)

    def poll(self) -> list[ObjectInspection]:
        out: list[ObjectInspection] = []
        while self._results:
            out.append(self._results.popleft())
        return out

    # -- the housekeeping side ------------------------------------------------------------

    def _read_new(self) -> None:
        try:
            names = sorted(p.name for p in self.folder.glob("exp_*.json"))
        except OSError as exc:
            log.warning("camera folder %s: %s", self.folder, exc)
            return
        for name in names:
            if name in self._seen:
                continue
            self._seen.add(name)
            path = self.folder / name
            try:
                doc = json.loads(path.read_text(encoding="utf-8"))
                int(doc["encoder_count"])
            except (OSError, ValueError, KeyError, TypeError) as exc:
                log.warning("camera file %s unreadable: %s", path, exc)
                continue
            if doc.get("laser"):
                self._exposures.append(doc)
            with contextlib.suppress(OSError):
                path.unlink()
        # Bound what is kept: exposures nobody asked for are dropped after a while.
        if len(self._exposures) > 64:
            del self._exposures[:-64]

    def _match(self, rec: CaptureRecord) -> dict[str, Any] | None:
        tol = MATCH_TOLERANCE_MM * self.counts_per_mm
        for i, doc in enumerate(self._exposures):
            d = (rec.pattern.counts - int(doc["encoder_count"])) % COUNT_MODULUS
            if d > COUNT_MODULUS // 2:
                d -= COUNT_MODULUS
            if abs(d) <= tol:
                return self._exposures.pop(i)
        return None

    def process(self, now_s: float) -> None:
        """Pair what arrived; ``now_s`` on the cell's time base (s since start)."""
        while self._captures:
            self._waiting.append(self._captures.popleft())
        self._read_new()
        keep: list[CaptureRecord] = []
        for rec in self._waiting:
            doc = self._match(rec)
            if doc is not None:
                self._results.append(self._inspect(rec, doc))
            elif now_s - rec.relief.t_s > self.timeout_s:
                self.uninspected += 1
                self._results.append(
                    ObjectInspection(
                        rec.object_id,
                        InspectionStatus.UNINSPECTED,
                        reason=f"camera gave no image within {self.timeout_s:.1f} s",
                        source="oracle",
                    )
                )
            else:
                keep.append(rec)
        self._waiting = keep

    def _inspect(self, rec: CaptureRecord, doc: dict[str, Any]) -> ObjectInspection:
        truth = doc.get("truth")
        if not truth:
            self.uninspected += 1
            return ObjectInspection(
                rec.object_id,
                InspectionStatus.UNINSPECTED,
                reason="no object in view",
                source="oracle",
            )
        from controller.vision.oracle import inspection_from_truth

        try:
            insp, _shift = inspection_from_truth(
                truth, rec, self.recipes(rec.recipe), self.latency_s
            )
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            self.uninspected += 1
            return ObjectInspection(
                rec.object_id,
                InspectionStatus.UNINSPECTED,
                reason=f"broken camera data: {exc!r}",
                source="oracle",
            )
        self.inspected += 1
        return insp

    @property
    def depth(self) -> int:
        return len(self._waiting) + len(self._captures)


class NoVision:
    """No camera side configured: every captured object is uninspected."""

    def __init__(self) -> None:
        self._results: deque[ObjectInspection] = deque()

    def on_capture(self, rec: CaptureRecord) -> None:
        self._results.append(
            ObjectInspection(
                rec.object_id, InspectionStatus.UNINSPECTED, reason="no vision configured"
            )
        )

    def poll(self) -> list[ObjectInspection]:
        out: list[ObjectInspection] = []
        while self._results:
            out.append(self._results.popleft())
        return out

    def process(self, now_s: float) -> None:
        return None

    @property
    def depth(self) -> int:
        return 0
