"""Alarms after ISA-18.2, kept by the operations process.

Every fault and warning the cell reports is an *alarm* with a stable number and code
(:data:`ALARMS`), a severity and a message, in one of the four states of ISA-18.2's
alarm state diagram:

==================  ==========  ============  ====================================
state               condition   acknowledged  shown
==================  ==========  ============  ====================================
``normal``          gone        yes           no
``unack_active``    present     no            yes (needs an operator)
``ack_active``      present     yes           yes
``unack_cleared``   gone        no            yes (returned to normal, unacknowledged)
==================  ==========  ============  ====================================

Transitions: the condition appears (``raised``: normal -> unack_active, unack_cleared
-> unack_active), an operator acknowledges (``acknowledged``: unack_active ->
ack_active, unack_cleared -> normal), the condition goes (``cleared``: unack_active ->
unack_cleared, ack_active -> normal). Each transition is handed to ``put`` as an
:class:`~controller.ops.records.AlarmRecord` (the ``alarms`` table), so the history
is in the production records.

Where the conditions come from. Nothing here runs in the scan process: the alarms are
derived from what the scan already sends, the cell events on the event ring and the
status block.

* A fault (:data:`~controller.cell.controller.FAULT_CODES`) is raised by its ``fault``
  event and stays active while the status names it as the cell's active fault (until
  Clear). The status and the event carry the scan's clock, so a status published
  before the event cannot clear it. A fault that never became the cell's cause (one
  reported while Stopped, or after the first cause) returns to normal at once and
  waits for its acknowledgement. A status that names a fault whose event was lost
  raises it from the status.
* A warning event (``cycles_lost``, ``setpoint_limited``, ``trajectory_error``) is
  momentary: raised and cleared at once; a repetition while it waits for its
  acknowledgement counts (``count``) without new history rows, so a burst is one alarm.
* ``records_write`` is active while the records cannot be written;
  ``events_lost`` is raised when the scan's event ring dropped events (momentary);
  ``scan_unhealthy`` is active while the scan reports an unhealthy scheduler (after it
  was healthy once) and until it has been healthy for :data:`HEALTHY_CLEAR_S`.

An :class:`AlarmManager` is used from one thread (the operations loop); its
:meth:`~AlarmManager.snapshot` is what ``cellctl status``/``alarms`` and the metrics
show.
"""

from __future__ import annotations

import enum
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Final

from controller.ops.records import AlarmRecord, Record

log = logging.getLogger("controller.alarms")


class Severity(enum.StrEnum):
    """ISA-18.2 priorities; :data:`OPCUA_SEVERITY` gives OPC UA's 1-1000 number."""

    HIGH = "high"
    MEDIUM = "medium"
    LOW = "low"


OPCUA_SEVERITY: Final = {Severity.HIGH: 800, Severity.MEDIUM: 500, Severity.LOW: 200}
_RANK: Final = {Severity.HIGH: 0, Severity.MEDIUM: 1, Severity.LOW: 2}


class AlarmState(enum.StrEnum):
    NORMAL = "normal"
    UNACK_ACTIVE = "unack_active"
    ACK_ACTIVE = "ack_active"
    UNACK_CLEARED = "unack_cleared"


class AlarmAction(enum.StrEnum):
    RAISED = "raised"
    ACKNOWLEDGED = "acknowledged"
    CLEARED = "cleared"


class Source(enum.StrEnum):
    """How an alarm's condition is known (see the module doc)."""

    FAULT = "fault"
    """A fault event, held by the status's active fault code."""
    MOMENTARY = "momentary"
    """An event: raised and cleared at once."""
    LEVEL = "level"
    """A condition the operations process sees (records, the scan's health)."""


@dataclass(frozen=True)
class AlarmDef:
    """One alarm: its stable number and code, severity, message and source."""

    alarm_id: int
    code: str
    severity: Severity
    message: str
    source: Source


_H, _M, _L = Severity.HIGH, Severity.MEDIUM, Severity.LOW
_FAULT, _EVENT, _LEVEL = Source.FAULT, Source.MOMENTARY, Source.LEVEL
ALARMS: Final[tuple[AlarmDef, ...]] = (
    AlarmDef(1001, "estop", _H, "e-stop chain open", _FAULT),
    AlarmDef(1002, "guard_open", _H, "guard door open", _FAULT),
    AlarmDef(1003, "drive_fault", _H, "an axis drive in FAULT", _FAULT),
    AlarmDef(1004, "field_device", _H, "field device fault", _FAULT),
    AlarmDef(1005, "scans_lost", _H, "too many scans lost in a row", _FAULT),
    AlarmDef(1006, "scheduler", _H, "scheduler watchdog", _FAULT),
    AlarmDef(1007, "barrier_stuck", _H, "light barrier stuck", _FAULT),
    AlarmDef(1008, "reset_failed", _H, "a drive still in FAULT after the reset", _FAULT),
    AlarmDef(1009, "abort", _M, "aborted by command", _FAULT),
    AlarmDef(2001, "cycles_lost", _M, "scans did not run", _EVENT),
    AlarmDef(2002, "setpoint_limited", _L, "setpoint held to the axis limits", _EVENT),
    AlarmDef(2003, "trajectory_error", _M, "trajectory generator failed", _EVENT),
    AlarmDef(2004, "events_lost", _M, "cell events lost on the event ring", _EVENT),
    AlarmDef(3001, "records_write", _H, "production records cannot be written", _LEVEL),
    AlarmDef(3002, "scan_unhealthy", _H, "the scan's scheduler is not healthy", _LEVEL),
)  # fmt: skip
"""Every alarm (append-only: a number, once given, keeps its meaning);
docs/operations.md lists the same ("Alarms"), a test holds them together."""
BY_CODE: Final = {a.code: a for a in ALARMS}
BY_ID: Final = {a.alarm_id: a for a in ALARMS}
HEALTHY_CLEAR_S: Final = 1.0
"""``scan_unhealthy`` clears once the scan has been healthy this long (scan clock)."""
WARNING_EVENTS: Final = frozenset({"cycles_lost", "setpoint_limited", "trajectory_error"})
"""Cell event kinds that raise the momentary alarm of the same code."""


@dataclass
class Alarm:
    """An alarm's live state (one per :class:`AlarmDef`)."""

    spec: AlarmDef
    state: AlarmState = AlarmState.NORMAL
    text: str = ""
    """The message of its last raise (the event's text, else the definition's)."""
    raised_at_s: float = 0.0
    changed_at_s: float = 0.0
    count: int = 0
    """Raises since it was last normal."""
    raised_scan_t_s: float = 0.0

    @property
    def active(self) -> bool:
        return self.state in (AlarmState.UNACK_ACTIVE, AlarmState.ACK_ACTIVE)

    @property
    def acknowledged(self) -> bool:
        return self.state in (AlarmState.NORMAL, AlarmState.ACK_ACTIVE)

    def as_dict(self) -> dict[str, Any]:
        s = self.spec
        return {
            "id": s.alarm_id,
            "code": s.code,
            "severity": str(s.severity),
            "state": str(self.state),
            "active": self.active,
            "acknowledged": self.acknowledged,
            "message": self.text or s.message,
            "raised_at_s": self.raised_at_s,
            "changed_at_s": self.changed_at_s,
            "count": self.count,
        }


class AckError(ValueError):
    """An acknowledgement that cannot be done; the message says why."""


class AlarmManager:
    """The alarms of one cell and their history.

    Args:
        put: takes each :class:`AlarmRecord` (the records writer's non-blocking put).
        wall: the wall clock (Unix s).
        on_change: called after every transition with the alarm (logging).
    """

    def __init__(
        self,
        put: Callable[[Record], bool],
        wall: Callable[[], float] = time.time,
        on_change: Callable[[Alarm, AlarmAction], None] | None = None,
    ) -> None:
        self._put = put
        self._wall = wall
        self._on_change = on_change
        self.alarms: dict[str, Alarm] = {a.code: Alarm(a) for a in ALARMS}
        self.raised_total = 0
        self._events_dropped = 0
        self._was_healthy = False
        self._unhealthy_t_s = -HEALTHY_CLEAR_S

    # -- what raises and clears -------------------------------------------------------

    def on_event(self, kind: str, code: str, text: str, scan_t_s: float) -> None:
        """A cell event: ``fault`` with its ``code``, or a warning kind."""
        if kind == "fault":
            spec = BY_CODE.get(code)
            if spec is not None and spec.source is Source.FAULT:
                self.raise_(code, text, scan_t_s)
        elif kind in WARNING_EVENTS:
            self.raise_(kind, text, scan_t_s)
            self.clear(kind)

    def on_status(
        self,
        fault_code: str,
        fault_text: str,
        scan_t_s: float,
        healthy: bool,
        events_dropped: int,
    ) -> None:
        """The scan's status: its active fault (``""`` for none), its health and the
        event ring's drop counter."""
        for alarm in self.alarms.values():
            s = alarm.spec
            if s.source is not Source.FAULT or not alarm.active:
                continue
            if s.code != fault_code and scan_t_s >= alarm.raised_scan_t_s:
                self.clear(s.code)
        if fault_code in BY_CODE and not self.alarms[fault_code].active:
            self.raise_(fault_code, fault_text, scan_t_s)
        if healthy:
            self._was_healthy = True
        elif self._was_healthy:
            self._unhealthy_t_s = scan_t_s
        # Off-delay: cleared once healthy for HEALTHY_CLEAR_S of scan time, so that a
        # scan that keeps slipping is one alarm, not one per status.
        calm = scan_t_s - self._unhealthy_t_s >= HEALTHY_CLEAR_S
        unhealthy = self._was_healthy and (not healthy or not calm)
        self.set_level("scan_unhealthy", unhealthy)
        if events_dropped > self._events_dropped:
            lost = events_dropped - self._events_dropped
            self.raise_("events_lost", f"{lost} cell event(s) lost on the event ring", scan_t_s)
            self.clear("events_lost")
        self._events_dropped = events_dropped

    def set_level(self, code: str, present: bool, text: str = "") -> None:
        """A condition the operations process sees itself (``records_write``, ...)."""
        alarm = self.alarms[code]
        if present and not alarm.active:
            self.raise_(code, text, 0.0)
        elif not present and alarm.active:
            self.clear(code)

    def raise_(self, code: str, text: str = "", scan_t_s: float = 0.0) -> None:
        """The condition of ``code`` is present (again)."""
        alarm = self.alarms[code]
        now = self._wall()
        alarm.raised_scan_t_s = max(alarm.raised_scan_t_s, scan_t_s)
        if alarm.active:
            return
        alarm.count += 1
        if alarm.state is AlarmState.UNACK_CLEARED and alarm.spec.source is Source.MOMENTARY:
            # A repetition still waiting for its acknowledgement: counted, no new row.
            alarm.changed_at_s = now
            return
        if alarm.state is AlarmState.NORMAL:
            alarm.count = 1
        alarm.text = text or alarm.spec.message
        alarm.raised_at_s = now
        self.raised_total += 1
        self._move(alarm, AlarmState.UNACK_ACTIVE, AlarmAction.RAISED, now)

    def clear(self, code: str) -> None:
        """The condition of ``code`` is gone."""
        alarm = self.alarms[code]
        now = self._wall()
        if alarm.state is AlarmState.UNACK_ACTIVE:
            self._move(alarm, AlarmState.UNACK_CLEARED, AlarmAction.CLEARED, now)
        elif alarm.state is AlarmState.ACK_ACTIVE:
            self._move(alarm, AlarmState.NORMAL, AlarmAction.CLEARED, now)

    # -- the operator --------------------------------------------------------------

    def acknowledge(self, which: str, by: str = "") -> list[Alarm]:
        """Acknowledge the alarm named by number or code, or ``all``; returns those
        acknowledged. Raise :class:`AckError` when there is nothing to acknowledge."""
        if which == "all":
            targets = [a for a in self.alarms.values() if not a.acknowledged]
            if not targets:
                raise AckError("no alarm waits for an acknowledgement")
        else:
            alarm = self.find(which)
            if alarm.acknowledged:
                raise AckError(
                    f"alarm {alarm.spec.alarm_id} {alarm.spec.code} is {alarm.state}:"
                    " nothing to acknowledge"
                )
            targets = [alarm]
        now = self._wall()
        for alarm in targets:
            new = (
                AlarmState.ACK_ACTIVE
                if alarm.state is AlarmState.UNACK_ACTIVE
                else AlarmState.NORMAL
            )
            self._move(alarm, new, AlarmAction.ACKNOWLEDGED, now, by)
        return targets

    def find(self, which: str) -> Alarm:
        """The alarm of number or code ``which``; :class:`AckError` when there is none."""
        spec = BY_CODE.get(which)
        if spec is None and which.isdigit():
            spec = BY_ID.get(int(which))
        if spec is None:
            raise AckError(f"no alarm {which[:40]!r} (a number or code of `cellctl alarms`)")
        return self.alarms[spec.code]

    # -- what is shown ------------------------------------------------------------------

    def shown(self) -> list[Alarm]:
        """Alarms not normal: active before cleared, then by severity, then oldest."""
        out = [a for a in self.alarms.values() if a.state is not AlarmState.NORMAL]
        out.sort(key=lambda a: (not a.active, _RANK[a.spec.severity], a.raised_at_s))
        return out

    def top(self) -> Alarm | None:
        shown = self.shown()
        return shown[0] if shown else None

    def snapshot(self) -> dict[str, Any]:
        shown = self.shown()
        return {
            "shown": [a.as_dict() for a in shown],
            "active": sum(a.active for a in shown),
            "unacknowledged": sum(not a.acknowledged for a in shown),
            "raised_total": self.raised_total,
        }

    # -- inside ---------------------------------------------------------------------------

    def _move(
        self, alarm: Alarm, state: AlarmState, action: AlarmAction, now: float, by: str = ""
    ) -> None:
        alarm.state = state
        alarm.changed_at_s = now
        s = alarm.spec
        text = alarm.text if action is AlarmAction.RAISED else (f"by {by}" if by else "")
        self._put(
            AlarmRecord(now, s.alarm_id, s.code, str(s.severity), str(action), str(state), text)
        )
        if self._on_change is not None:
            self._on_change(alarm, action)


def describe(alarm: Mapping[str, Any]) -> str:
    """One line for a person: ``1002 guard_open (high, unacknowledged): guard door open``."""
    state = {
        "unack_active": "active, unacknowledged",
        "ack_active": "active, acknowledged",
        "unack_cleared": "cleared, unacknowledged",
        "normal": "normal",
    }.get(str(alarm.get("state")), str(alarm.get("state")))
    return (
        f"{alarm.get('id')} {alarm.get('code')} ({alarm.get('severity')}, {state}):"
        f" {alarm.get('message')}"
    )
