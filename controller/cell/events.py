"""What the cell reports: its events, and the reason codes of what it could not do.

A :class:`CellEvent` goes to the log, the production records and the report. Its
``kind`` is an :class:`EventKind`, a ``StrEnum``: it compares equal to the plain
string (``ev.kind == "defect_missed"``), hashes like it and formats as it, so the
records codec, the daemon's log table and older readers keep working on strings.
A missed defect carries a :class:`MissReason`, an uninspected object an
:class:`UninspectedReason`, in ``reason``; ``text`` says the same for a person, with
the numbers. :class:`CellLog` keeps the events until the host drains them, and the
cell's counters.
"""

from __future__ import annotations

import enum
from collections import deque
from dataclasses import dataclass
from typing import Any, Protocol


class EventKind(enum.StrEnum):
    TRANSITION = "transition"
    FAULT = "fault"
    ABORT = "abort"
    TRIGGERED = "triggered"
    LENGTH = "length"
    CHATTER = "chatter"
    BARRIER_STUCK = "barrier_stuck"
    BARRIER_RELEASED = "barrier_released"
    CAPTURED = "captured"
    UNINSPECTED = "uninspected"
    GOALS_RECEIVED = "goals_received"
    ENTERED_WINDOW = "entered_window"
    LEFT_WINDOW = "left_window"
    TREATMENT_STARTED = "treatment_started"
    DEFECT_TREATED = "defect_treated"
    DEFECT_MISSED = "defect_missed"
    DEFECT_IGNORED = "defect_ignored"
    DIVERTED = "diverted"
    CYCLES_LOST = "cycles_lost"
    SETPOINT_LIMITED = "setpoint_limited"
    TRAJECTORY_ERROR = "trajectory_error"
    RECIPE_CHANGED = "recipe_changed"
    RECIPE_REFUSED = "recipe_refused"
    MODE_CHANGED = "mode_changed"
    COMMAND = "command"


class MissReason(enum.StrEnum):
    """Why a defect was not treated."""

    OUTSIDE_LIMITS = "outside_limits"
    """Its goal is outside the software limits of the axes."""
    LEFT_WINDOW = "left_window"
    """It left the working window before its treatment could start."""
    NO_TRAJECTORY = "no_trajectory"
    """The trajectory generator has no move to its goal."""
    INFEASIBLE = "infeasible"
    """Approach, treatment and margin no longer fit before it leaves the window."""
    OBJECT_LEFT = "object_left"
    """Its object left the window while it was still pending."""
    PLAN_LATE = "plan_late"
    """The planner did not answer within the recipe's planning timeout."""
    PLANNER_FULL = "planner_full"
    NO_PATH = "no_path"
    APPROACH_TOO_SLOW = "approach_too_slow"
    WINDOW_ENDED = "window_ended"
    """The window ended during its treatment."""
    CYCLES_LOST = "cycles_lost"
    """Scans did not run during its treatment."""
    INTERRUPTED_BY_ABORT = "interrupted_by_abort"
    INTERRUPTED_BY_STOP = "interrupted_by_stop"
    INTERRUPTED_BY_HOLD = "interrupted_by_hold"
    CELL_STOPPED = "cell_stopped"
    """Still pending when the cell stopped or aborted."""


class UninspectedReason(enum.StrEnum):
    """Why an object was not inspected."""

    TOO_CLOSE = "too_close"
    """Too close to the previous object to be tracked or imaged on its own."""
    NOT_PRODUCTION = "not_production"
    """The unit mode was not production."""
    NOT_CAPTURING = "not_capturing"
    """The cell was in a state that does not capture."""
    VISION = "vision"
    """The vision reported it uninspected (its reason is in the text)."""
    NO_RESULT = "no_result"
    """No vision result before the object left the window."""
    BELT_LOST = "belt_lost"
    """The belt position was lost."""


Reason = MissReason | UninspectedReason


@dataclass(frozen=True)
class CellEvent:
    """Something the cell did or saw, for the log, the records and the report."""

    kind: EventKind
    t_s: float
    s_mm: float
    object_id: int = 0
    defect_id: int = -1
    text: str = ""
    data: tuple[tuple[str, Any], ...] = ()
    reason: Reason | None = None
    """The code of a miss (``defect_missed``) or an ``uninspected`` object."""


class BeltPosition(Protocol):
    @property
    def s_mm(self) -> float: ...


class CellLog:
    """What the cell did: its events (for the host to drain) and its counters.

    Every event carries the scan time ``t_s`` (set by the cell each scan) and the belt
    travel at the moment it is emitted.
    """

    def __init__(self, belt: BeltPosition) -> None:
        self.events: deque[CellEvent] = deque()
        self.counters: dict[str, int] = {
            "objects": 0,
            "uninspected": 0,
            "treated": 0,
            "missed": 0,
            "ignored": 0,
            "chatter": 0,
            "too_close": 0,
            "lost_scans": 0,
            "diverted": 0,
            "trajectory_errors": 0,
            "setpoints_clamped": 0,
            "belt_speed_changes": 0,
        }
        """The cell's counters (the status carries those ``STATUS_COUNTERS`` names)."""
        self.t_s = 0.0
        self._belt = belt

    def emit(
        self,
        kind: EventKind,
        text: str = "",
        obj: int = 0,
        defect: int = -1,
        reason: Reason | None = None,
        **data: Any,
    ) -> None:
        self.events.append(
            CellEvent(
                kind,
                self.t_s,
                self._belt.s_mm,
                obj,
                defect,
                text,
                tuple(sorted(data.items())),
                reason,
            )
        )
