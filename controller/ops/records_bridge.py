"""Cell events -> production records (one row per object and per defect).

The cell logic emits :class:`~controller.cell.events.CellEvent` records; in the
daemon they cross from the scan process on the event ring and arrive here as
:class:`~controller.ipc.records.EventRecord` (the same fields); the lockstep harness
hands the cell's own events. The bridge turns them into :mod:`controller.ops.records`
rows and puts them on the bounded writer queue (never blocking).

Codes and text. A missed defect's row takes the event's reason code
(:class:`~controller.cell.events.MissReason`) as ``reason`` and its text as
``detail``; an uninspected object's row the code of its ``uninspected`` event
(:class:`~controller.cell.events.UninspectedReason`); an event row its fault code
(``estop``, ...) or reason code as ``code``. Times on the rows are wall-clock Unix
seconds from ``wall``; a defect also keeps the scan's clock (``scan_t_s``).

Quality records. :meth:`RecordsBridge.set_context` sets the lot, shift or operator
(recorded as a ``lot_set``/``shift_set``/``operator_set`` event); each object row
carries the context of the moment it was triggered. :meth:`RecordsBridge.inspection`
is given every inspection the cell is sent, so that each defect row carries its size,
the classifier's confidence, the result's source and the bundle it came from.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable

from controller.cell.events import EventKind
from controller.goals import ObjectInspection
from controller.ipc.records import EventLike
from controller.ops.records import (
    CONTEXT_KINDS,
    EVENT_KINDS,
    DefectOutcome,
    DefectReason,
    DefectRecord,
    EventRecord,
    ObjectRecord,
    ObjectStatus,
    RecipeChangeRecord,
    Record,
    context_problem,
)

_OUTCOME: dict[str, DefectOutcome] = {
    EventKind.DEFECT_TREATED: DefectOutcome.TREATED,
    EventKind.DEFECT_MISSED: DefectOutcome.MISSED,
    EventKind.DEFECT_IGNORED: DefectOutcome.IGNORED,
}
_LOGGED: frozenset[str] = frozenset(
    {
        EventKind.FAULT,
        EventKind.TRANSITION,
        EventKind.CHATTER,
        EventKind.BARRIER_STUCK,
        EventKind.BARRIER_RELEASED,
        EventKind.UNINSPECTED,
        EventKind.CYCLES_LOST,
        EventKind.ABORT,
        EventKind.COMMAND,
        EventKind.MODE_CHANGED,
        EventKind.SETPOINT_LIMITED,
        EventKind.TRAJECTORY_ERROR,
        EventKind.DIVERTED,
    }
)
DIVERT_CODES: dict[str, str] = {"uninspected": "uninspected", "defect missed": "missed"}
"""The diverter's reasons (``controller.cell.sorting``) as the recipe's
``sorting.divert`` codes."""
assert frozenset(EVENT_KINDS) >= _LOGGED
_CONTEXT_EVENTS: frozenset[str] = frozenset(CONTEXT_KINDS.values())


def reason_of(ev: EventLike) -> str:
    """The event's reason code (``CellEvent.reason`` or the ring's), ``""`` for none."""
    why = getattr(ev, "reason", None)
    return str(why) if why else ""


class RecordsBridge:
    """Keeps per-object state between events and produces records.

    ``put`` is the writer's non-blocking put; ``wall`` gives the wall-clock time
    (Unix s) stamped on object rows (``time.time`` by default).
    """

    def __init__(
        self, put: Callable[[Record], bool], wall: Callable[[], float] = time.time, tag: str = ""
    ) -> None:
        self._put = put
        self.tag = tag
        """Named in every record (``oracle``: the goals came from the ground truth): a
        flag of every object row, a ``(tag)`` prefix of every defect's detail and of
        every event's text."""
        self._wall = wall
        self._triggered_at: dict[int, float] = {}
        self.context: dict[str, str] = dict.fromkeys(CONTEXT_KINDS, "")
        """The lot, shift and operator now (see :meth:`set_context`)."""
        self._context_of: dict[int, dict[str, str]] = {}
        self._goals: dict[tuple[int, int], tuple[float, float, float]] = {}
        self._source: dict[int, tuple[str, str]] = {}
        self._uninspected: dict[int, str] = {}
        self.records = 0
        self.rejected = 0
        self.done = 0
        """Objects that left the cell inspected (``done`` rows)."""
        self.left_uninspected = 0
        """Objects that left the cell uninspected."""
        self.seen = 0
        """Defects the vision reported (goals received)."""
        self.defective = 0
        """Objects that left uninspected or with a missed defect."""
        self.by_class: dict[str, dict[str, int]] = {}
        """Defect outcomes per class: {class: {treated, missed, ignored}}."""
        self.diverted_by_reason: dict[str, int] = {}
        """Diverted objects per reason code (``uninspected``, ``missed``) since the start."""

    def set_context(self, key: str, value: str, *, record: bool = True) -> None:
        """Set the lot, shift or operator (``key``) for the objects triggered from now
        on; recorded as an event unless ``record`` is false (restored at a start).

        Raises ``ValueError`` for an unknown key or a value :func:`context_problem`
        refuses.
        """
        if key not in CONTEXT_KINDS:
            raise ValueError(f"unknown quality context {key!r} (one of {', '.join(CONTEXT_KINDS)})")
        problem = context_problem(value)
        if problem is not None:
            raise ValueError(f"{key} {value[:80]!r}: {problem}")
        self.context[key] = value
        if record:
            self._send(EventRecord(self._wall(), CONTEXT_KINDS[key], value))

    def inspection(self, insp: ObjectInspection, bundle: str = "") -> None:
        """An inspection the cell was sent: its defects' size and confidence, its
        source and ``bundle`` (the saved bundle's folder name, ``""`` when none) go
        into the rows of those defects."""
        self._source[insp.object_id] = (insp.source, bundle)
        for g in insp.goals:
            self._goals[(insp.object_id, g.defect_id)] = (g.radius_mm, g.area_mm2, g.score)

    def _forget(self, object_id: int) -> None:
        self._source.pop(object_id, None)
        for key in [k for k in self._goals if k[0] == object_id]:
            del self._goals[key]

    def _send(self, rec: Record) -> None:
        if self.tag:
            rec = self._tagged(rec)
        self.records += 1
        if not self._put(rec):
            self.rejected += 1

    def _tagged(self, rec: Record) -> Record:
        if isinstance(rec, ObjectRecord):
            return dataclasses.replace(rec, flags=(*rec.flags, self.tag))
        mark = f"({self.tag})"
        if isinstance(rec, DefectRecord):
            # The reason stays a code (GROUP BY reason); the text for a person says it.
            return dataclasses.replace(rec, detail=f"{mark} {rec.detail}".rstrip())
        if isinstance(rec, EventRecord) and rec.kind not in _CONTEXT_EVENTS:
            # (A quality context event's text is the value itself.)
            return dataclasses.replace(rec, text=f"{mark} {rec.text}".rstrip())
        if isinstance(rec, RecipeChangeRecord):
            return dataclasses.replace(rec, text=f"{mark} {rec.text}".rstrip())
        return rec

    def feed(self, events: Iterable[EventLike]) -> None:
        for ev in events:
            d = dict(ev.data)
            if ev.kind == EventKind.TRIGGERED:
                now = self._wall()
                self._triggered_at[ev.object_id] = now
                ctx = dict(self.context)
                self._context_of[ev.object_id] = ctx
                self._send(
                    ObjectRecord(
                        object_id=ev.object_id,
                        recipe=str(d.get("recipe", "")),
                        status=ObjectStatus.IN_FLIGHT,
                        triggered_at_mm=float(d.get("s0_mm", ev.s_mm)),
                        latch_counts=int(d.get("s0_counts", 0)),
                        triggered_at_s=now,
                        flags=tuple(f for f in str(d.get("flags", "")).split(",") if f),
                        lot=ctx["lot"],
                        shift=ctx["shift"],
                        operator=ctx["operator"],
                    )
                )
            elif ev.kind == EventKind.LEFT_WINDOW:
                status = ObjectStatus.DONE if d.get("status") == "ok" else ObjectStatus.UNINSPECTED
                code = self._uninspected.pop(ev.object_id, "")
                if status is ObjectStatus.DONE:
                    self.done += 1
                    code = ""
                else:
                    self.left_uninspected += 1
                if status is not ObjectStatus.DONE or int(d.get("missed", 0)) > 0:
                    self.defective += 1
                length = float(d.get("length_mm", -1.0))
                ctx = self._context_of.pop(ev.object_id, dict(self.context))
                self._forget(ev.object_id)
                self._send(
                    ObjectRecord(
                        object_id=ev.object_id,
                        recipe=str(d.get("recipe", "")),
                        status=status,
                        triggered_at_mm=float(d.get("s0_mm", 0.0)),
                        latch_counts=int(d.get("s0_counts", 0)),
                        triggered_at_s=self._triggered_at.pop(ev.object_id, self._wall()),
                        length_mm=None if length < 0 else length,
                        flags=tuple(f for f in str(d.get("flags", "")).split(",") if f),
                        defects_seen=int(d.get("seen", 0)),
                        defects_treated=int(d.get("treated", 0)),
                        defects_missed=int(d.get("missed", 0)),
                        left_at_s=self._wall(),
                        reason=code,
                        detail=ev.text,
                        lot=ctx["lot"],
                        shift=ctx["shift"],
                        operator=ctx["operator"],
                    )
                )
            elif ev.kind == EventKind.GOALS_RECEIVED:
                self.seen += int(d.get("goals", 0))
            elif ev.kind in _OUTCOME:
                outcome = _OUTCOME[ev.kind]
                counts = self.by_class.setdefault(
                    str(d.get("defect_class", "")), {"treated": 0, "missed": 0, "ignored": 0}
                )
                counts[outcome.value] += 1
                if outcome is DefectOutcome.MISSED:
                    why = reason_of(ev)
                elif outcome is DefectOutcome.IGNORED:
                    why = DefectReason.CLASS_IGNORED.value
                else:
                    why = ""
                size = self._goals.pop((ev.object_id, ev.defect_id), None)
                source, bundle = self._source.get(ev.object_id, ("", ""))
                self._send(
                    DefectRecord(
                        object_id=ev.object_id,
                        defect_id=ev.defect_id,
                        defect_class=str(d.get("defect_class", "")),
                        treatment=str(d.get("treatment", "")),
                        x_mm=float(d.get("x_mm", 0.0)),
                        y_mm=float(d.get("y_mm", 0.0)),
                        z_mm=float(d.get("z_mm", 0.0)),
                        outcome=outcome,
                        reason=why,
                        time_s=self._wall(),
                        detail=ev.text,
                        scan_t_s=ev.t_s,
                        radius_mm=None if size is None else size[0],
                        area_mm2=None if size is None else size[1],
                        confidence=None if size is None else size[2],
                        source=source,
                        bundle=bundle,
                    )
                )
            elif ev.kind == EventKind.RECIPE_CHANGED:
                old, _, new = ev.text.partition(" -> ")
                self._send(
                    RecipeChangeRecord(self._wall(), old, new, True, ev.object_id or None, ev.text)
                )
            elif ev.kind == EventKind.RECIPE_REFUSED:
                self._send(
                    RecipeChangeRecord(
                        self._wall(),
                        str(d.get("current", "")),
                        str(d.get("recipe", "")),
                        False,
                        None,
                        ev.text,
                    )
                )
            elif ev.kind in _LOGGED:
                if ev.kind == EventKind.UNINSPECTED:
                    self._uninspected[ev.object_id] = reason_of(ev)
                given = d.get("code")
                code = str(given) if given is not None else reason_of(ev)
                if ev.kind == EventKind.DIVERTED:
                    parts = [p.strip() for p in ev.text.split(",") if p.strip()]
                    codes = [DIVERT_CODES.get(p, p) for p in parts]
                    code = ",".join(codes)
                    for why in dict.fromkeys(codes):
                        self.diverted_by_reason[why] = self.diverted_by_reason.get(why, 0) + 1
                about = ev.kind in (EventKind.UNINSPECTED, EventKind.DIVERTED)
                self._send(
                    EventRecord(
                        self._wall(), str(ev.kind), ev.text, code, ev.object_id if about else None
                    )
                )
