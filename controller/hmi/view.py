"""What the operator's page shows beyond the scan's status: the belt seen from above
(tracked objects and their defects), counters by defect class and the state
timeline, built in the operations process from the cell events and the inspections
it already handles.

The scan publishes no list of its objects; it does not need to: every object's
place follows from its latch (``triggered``: ``s0_mm``) and the belt travel of the
status (a point ``x_b`` of the object's belt frame is at machine X ``x_b + s - s0``),
its defects from the inspection the operations side sends to the scan, their
outcomes from the ``defect_*`` events. Nothing here is called from the scan process.
"""

from __future__ import annotations

import time
from collections import OrderedDict, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from controller.goals import ObjectInspection
from controller.ipc.records import EventLike

TIMELINE_S = 600.0
"""How far back the state timeline reaches (s)."""
MAX_TIMELINE = 2000
MAX_OBJECTS = 64
"""Objects kept for the belt view (tracked ones and those that left lately)."""
KEEP_AFTER_LEFT_MM = 400.0
"""An object that left the window stays on the view this far of belt travel."""
OUTCOMES = ("treated", "missed", "ignored")
CLASS_COLOURS: dict[str, str] = {
    "dark_spot": "#7c3aed",
    "greening": "#16a34a",
    "dent": "#2563eb",
    "bump": "#ea580c",
}
"""The colour of each defect class of the shipped recipes, on the page and in the
drawn camera images alike; other classes take one of :data:`PALETTE` by name."""
PALETTE = ("#db2777", "#0891b2", "#ca8a04", "#4b5563", "#65a30d", "#9333ea")


def class_colour(name: str) -> str:
    """``#rrggbb`` of a defect class (the same on every call and in every process)."""
    known = CLASS_COLOURS.get(name)
    if known is not None:
        return known
    return PALETTE[sum(name.encode()) % len(PALETTE)]


@dataclass
class _Defect:
    defect_class: str
    treatment: str
    x_mm: float
    y_mm: float
    radius_mm: float = 2.0
    outcome: str = "pending"
    reason: str = ""


@dataclass
class _Object:
    object_id: int
    s0_mm: float
    length_mm: float | None = None
    status: str = "tracked"
    """tracked, inspected, uninspected, left."""
    flags: set[str] = field(default_factory=set)
    defects: dict[int, _Defect] = field(default_factory=dict)
    left_at_s_mm: float | None = None
    reason: str = ""


class CellView:
    """Fed from the operations loop (:meth:`feed`, :meth:`inspection`); read by
    :meth:`snapshot` for the status the control socket serves."""

    def __init__(self, wall: Callable[[], float] = time.time) -> None:
        self._wall = wall
        self._objects: OrderedDict[int, _Object] = OrderedDict()
        self._timeline: deque[tuple[float, str, str]] = deque(maxlen=MAX_TIMELINE)
        self.classes: dict[str, dict[str, int]] = {}
        self.diverted = 0
        self.left = 0
        """Objects that left the working window."""
        self.shipped_untreated = 0
        """Objects that left undiverted with a defect the vision found and the tool
        did not treat (missed): shipped with a known untreated defect."""
        self.shipped_uninspected = 0
        """Objects that left undiverted without an inspection (their defects unknown)."""
        self._active: tuple[int, int] | None = None

    # -- in ----------------------------------------------------------------------------

    def feed(self, ev: EventLike) -> None:
        d = dict(ev.data)
        kind = str(ev.kind)
        oid = ev.object_id
        if kind == "transition":
            _source, _, rest = ev.text.partition(" -> ")
            target, _, reason = rest.partition(": ")
            if target:
                self._timeline.append((self._wall(), target.strip(), reason.strip()))
            return
        if kind == "triggered":
            new = _Object(oid, float(d.get("s0_mm", ev.s_mm)))
            new.flags.update(f for f in str(d.get("flags", "")).split(",") if f)
            self._objects[oid] = new
            while len(self._objects) > MAX_OBJECTS:
                self._objects.popitem(last=False)
            return
        obj = self._objects.get(oid)
        if obj is None:
            return
        if kind == "length":
            length = float(d.get("length_mm", 0.0))
            obj.length_mm = length if length > 0 else None
        elif kind == "uninspected":
            obj.status = "uninspected"
            obj.reason = ev.text
        elif kind == "goals_received" and obj.status == "tracked":
            obj.status = "inspected"
        elif kind == "treatment_started":
            self._active = (oid, ev.defect_id)
        elif kind in ("defect_treated", "defect_missed", "defect_ignored"):
            outcome = kind.removeprefix("defect_")
            cls = str(d.get("defect_class", "")) or "unknown"
            counts = self.classes.setdefault(cls, dict.fromkeys(OUTCOMES, 0))
            counts[outcome] += 1
            defect = obj.defects.get(ev.defect_id)
            if defect is None:
                defect = _Defect(
                    cls,
                    str(d.get("treatment", "")),
                    float(d.get("x_mm", 0.0)),
                    float(d.get("y_mm", 0.0)),
                )
                obj.defects[ev.defect_id] = defect
            defect.outcome = outcome
            defect.reason = ev.text
            if self._active == (oid, ev.defect_id):
                self._active = None
        elif kind == "diverted":
            obj.flags.add("diverted")
            self.diverted += 1
        elif kind == "left_window":
            self._shipped(obj, d)
            obj.status = "left" if obj.status != "uninspected" else obj.status
            obj.left_at_s_mm = ev.s_mm
            length = float(d.get("length_mm", -1.0))
            if length > 0:
                obj.length_mm = length

    def _shipped(self, obj: _Object, d: Mapping[str, Any]) -> None:
        """Count an object leaving the window by what is known of it (its event's
        flags and outcome counts, as the records take them)."""
        self.left += 1
        flags = set(str(d.get("flags", "")).split(",")) | obj.flags
        if "diverted" in flags:
            return
        if str(d.get("status", "")) != "ok":
            self.shipped_uninspected += 1
        elif int(d.get("missed", 0) or 0) > 0:
            self.shipped_untreated += 1

    def inspection(self, insp: ObjectInspection) -> None:
        """The goals of an inspection as the object's pending defects."""
        obj = self._objects.get(insp.object_id)
        if obj is None or obj.status == "uninspected":
            return  # the cell does not take an inspection of an object it gave up
        for g in insp.goals:
            obj.defects.setdefault(
                g.defect_id,
                _Defect(
                    g.defect_class,
                    str(g.treatment),
                    float(g.surface_mm[0]),
                    float(g.surface_mm[1]),
                    float(getattr(g, "radius_mm", 2.0) or 2.0),
                ),
            )

    # -- out ---------------------------------------------------------------------------

    def snapshot(
        self, belt_s_mm: float, state: str = "", active: tuple[int, int] | None = None
    ) -> dict[str, Any]:
        """Objects with their machine-frame X (leading edge) at belt travel ``belt_s_mm``,
        the counters by class and the state timeline of the last :data:`TIMELINE_S`
        (``state``: the current one, the first entry until a transition comes)."""
        now = self._wall()
        if not self._timeline and state:
            self._timeline.append((now, state, "when the page's view began"))
        for oid in [
            o.object_id
            for o in self._objects.values()
            if o.left_at_s_mm is not None and belt_s_mm - o.left_at_s_mm > KEEP_AFTER_LEFT_MM
        ]:
            del self._objects[oid]
        act = active if active is not None and active[0] >= 0 else self._active
        objects = []
        for o in self._objects.values():
            objects.append(
                {
                    "id": o.object_id,
                    "x_mm": round(belt_s_mm - o.s0_mm, 1),
                    "length_mm": None if o.length_mm is None else round(o.length_mm, 1),
                    "status": o.status,
                    "flags": sorted(o.flags),
                    "defects": [
                        {
                            "id": did,
                            "class": df.defect_class,
                            "treatment": df.treatment,
                            "x_mm": round(df.x_mm, 1),
                            "y_mm": round(df.y_mm, 1),
                            "r_mm": round(df.radius_mm, 1),
                            "outcome": "active"
                            if act == (o.object_id, did) and df.outcome == "pending"
                            else df.outcome,
                        }
                        for did, df in sorted(o.defects.items())
                    ],
                }
            )
        tl = self._timeline
        while len(tl) > 1 and now - tl[1][0] > TIMELINE_S:
            tl.popleft()  # the first kept entry still covers the start of the span
        return {
            "now_s": now,
            "objects": objects,
            "classes": {k: dict(v) for k, v in sorted(self.classes.items())},
            "diverted": self.diverted,
            "left": self.left,
            "shipped_untreated": self.shipped_untreated,
            "shipped_uninspected": self.shipped_uninspected,
            "timeline": [
                {"t_s": round(t, 3), "state": s, "reason": r} for t, s, r in self._timeline
            ],
        }


def class_totals(classes: Mapping[str, Mapping[str, int]]) -> dict[str, int]:
    """Seen per class (every outcome)."""
    return {k: sum(v.values()) for k, v in classes.items()}
