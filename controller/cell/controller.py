"""The cell logic: tracking, camera sequencing, goals, the state machine, motion.

:class:`CellController.update` is the body of the fast cyclic task: it takes one
scan's :class:`~controller.cell.io.CellInputs` and returns the scan's
:class:`~controller.cell.io.CellOutputs`. It steps on the scan time it is given,
never blocks, never reads a clock, and never raises for bad input: faults become
state. Slow work (vision, planning, records) happens elsewhere; results arrive
through sources it polls (``inspections.poll()``, ``planner.poll()``), and what it
did leaves as :class:`CellEvent` records in ``events`` for the host to drain.

:class:`CellController` is the facade and the state machine: the commands, the
transition table and its guards, the scan, faults and the belt and axes in each state.
The parts with a job of their own are in their own modules: the objects on the belt,
their inspections and defect tasks (:mod:`controller.cell.intake`), choosing, planning
and following an approach (:mod:`controller.cell.approach`), the treatment programs
(:mod:`controller.cell.treating`), the diverter (:mod:`controller.cell.sorting`), and
the events and counters (:mod:`controller.cell.events`).

States follow PackML (see :mod:`controller.cell.statemachine` and the state diagram
in docs/operations.md). The cell starts STOPPED with the drives disabled and the belt
still; nothing moves before a Start. Reset (STOPPED -> RESETTING -> IDLE) resets the
drives' faults and leaves them disabled; Start (IDLE -> STARTING) brings the drives to
operation enabled, the belt to the mode's speed, takes the tool's absolute position
and parks it. Execute is WAIT (tool parked at the upstream end of the window),
APPROACH (the planned corner points to the goal's offset point, tracking the belt),
PROCESS (the treatment relative to the object) and NEXT (the next defect, or back to
WAIT). Hold stops the belt and parks the tool (HOLDING -> HELD); Suspended is the
starved or blocked line. Stop (STOPPING -> STOPPED) brakes the axes from their
commanded motion and disables the drives. Abort (e-stop, guard door, any fault; ->
ABORTING -> ABORTED) stops the same way (a quick stop on the e-stop) with every
actuator in its safe state; Clear (CLEARING -> STOPPED) resets the drives' faults
once the cause is gone. A reset never resumes production by itself.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import Any, Final, Protocol

from controller.cell.approach import STATION_TICKETS, Approach, PlanService, retreat_point
from controller.cell.belt_speed import BeltSpeedPolicy
from controller.cell.capacity import Defect, StationWindow, approach_s
from controller.cell.events import (
    CellEvent,
    CellLog,
    EventKind,
    MissReason,
    UninspectedReason,
)
from controller.cell.intake import Intake, ObjectEntry
from controller.cell.io import AxisCommand, CellFault, CellInputs, CellOutputs
from controller.cell.selection import DefectTask, TaskStatus, Window, x_machine
from controller.cell.sequencer import CameraSequencer, CaptureRecord, SequencerSettings
from controller.cell.statemachine import (
    ABORTABLE,
    EXECUTE,
    STOPPABLE,
    CellState,
    StateMachine,
    Transition,
    TransitionLog,
    UnitMode,
)
from controller.cell.station import ToolStation
from controller.cell.tracking import ObjectTracker, TrackedObject, TrackEvent, TrackingSettings
from controller.cell.treating import (
    ActiveTreatment,
    advance_treatment,
    start_treatment,
)
from controller.configuration.cell import CellConfig
from controller.configuration.recipe import Recipe
from controller.goals import ObjectInspection, Treatment
from controller.motion.trajectory import AxisLimits, BeltEstimate, Frame, TrajectoryGenerator
from drivers.units import counts_to_mm

STARTUP_TIMEOUT_S = 10.0
FAULT_RESET_TIMEOUT_S = 0.1  # a drive still in FAULT this long after the reset: cause persists
ABORT_TIMEOUT_S = 2.0
"""ABORTING gives up waiting for the axes and the belt to come to rest after this long
(a drive in FAULT stops on its own; the cell disables what it can)."""
START_BUTTON_EDGE: Final = True
OUTSIDE_LIMITS_SPEED_FRACTION: Final = 0.1
"""An axis that starts outside its soft limits is brought in at this fraction of v_max."""
BELT_AT_SPEED_FRACTION = 0.95
ARRIVAL_TOLERANCE_MM = 0.05
RUNNING_STATES = frozenset(
    {
        CellState.STARTING,
        *EXECUTE,
        CellState.HOLDING,
        CellState.HELD,
        CellState.UNHOLDING,
        CellState.SUSPENDING,
        CellState.SUSPENDED,
        CellState.UNSUSPENDING,
    }
)
"""States with the drives enabled under the cell's motion (a fault here aborts)."""
CAPTURING_STATES = frozenset(
    {
        CellState.STARTING,
        *EXECUTE,
        CellState.HOLDING,
        CellState.HELD,
        CellState.UNHOLDING,
        CellState.SUSPENDING,
        CellState.SUSPENDED,
        CellState.UNSUSPENDING,
    }
)
"""States in which a new object is captured and inspected (in Production): the
cameras fire by belt position, so an object that crosses the barrier while the belt
ramps down for a hold is inspected too, and treated after the unhold."""
DRIVES_OFF_STATES = frozenset(
    {
        CellState.STOPPED,
        CellState.RESETTING,
        CellState.IDLE,
        CellState.ABORTED,
        CellState.CLEARING,
    }
)
"""States with the drives disabled and the belt still (or coasting to rest)."""
ABORT_STATES = frozenset({CellState.ABORTING, CellState.ABORTED, CellState.CLEARING})
AT_SPEED_STATES = frozenset(
    {CellState.STARTING, *EXECUTE, CellState.UNHOLDING, CellState.UNSUSPENDING}
)
"""States in which the belt runs at the unit mode's speed."""
BRAKING_STATES = frozenset(
    {CellState.ABORTING, CellState.STOPPING, CellState.ABORTED, *DRIVES_OFF_STATES}
)
"""States in which the belt stops at its own deceleration limit (not the recipe's ramp)."""
TASK_SWEEP_SCANS = 64
"""Finished tasks leave the task list when an object leaves, or every this many scans."""


class InspectionSource(Protocol):
    def poll(self) -> list[ObjectInspection]: ...


FAULT_CODES: Final = (
    "",
    "estop",
    "guard_open",
    "drive_fault",
    "field_device",
    "scans_lost",
    "scheduler",
    "barrier_stuck",
    "reset_failed",
    "abort",
)
"""The stable codes of an abort's cause (the index is the status record's number;
append-only); docs/operations.md lists what each means."""
MAX_LOST_SCANS_IN_TREATMENT: Final = 1
"""Scans a treatment may lose in a row and still count (beyond, it is stopped)."""
MOVING_STATES: Final = frozenset({*RUNNING_STATES, CellState.STOPPING})
"""States in which the trajectory generator streams the setpoints."""


class CellController:
    """The cyclic cell logic. Construct once; call :meth:`update` every scan."""

    def __init__(
        self,
        cell: CellConfig,
        recipe: Recipe,
        inspections: InspectionSource,
        planner: PlanService,
        on_capture: Callable[[CaptureRecord], None],
        dead_time_s: float | None = None,
        io_dead_time_s: float | None = None,
        history: int | None = None,
    ) -> None:
        """``history`` bounds the lists kept for reports (faults, transitions, plan
        times): a daemon that runs for months keeps the last ones, a simulated run
        (None) keeps them all."""
        self.cell = cell
        self.recipe = recipe
        self.recipes: dict[str, Recipe] = {recipe.name: recipe}
        self.period_s = cell.cycle.period_us / 1e6
        # From the encoder sample a scan reads (taken at the previous SYNC) to the drive
        # reaching the setpoint that scan sends: actuated at the next SYNC, reached one
        # cycle later (CSP interpolation) = 3 cycles. Outputs of the I/O module act at
        # the next SYNC = 2 cycles.
        self.dead_time_s = 3.0 * self.period_s if dead_time_s is None else dead_time_s
        self.io_dead_time_s = 2.0 * self.period_s if io_dead_time_s is None else io_dead_time_s
        self.inspections = inspections
        self.planner = planner
        self._on_capture = on_capture
        self.faults: deque[CellFault] = deque(maxlen=history)
        self.fault_count = 0
        self.fault_text = ""
        self.cycle = 0
        self.belt = BeltEstimate(dead_time_s=self.dead_time_s)
        self.log = CellLog(self.belt)
        self.events: deque[CellEvent] = self.log.events
        """What the cell did, for the host to drain (log, records, report)."""
        self.counters: dict[str, int] = self.log.counters
        self._v_filter = 0.0
        self._prev_s: float | None = None
        self.out = CellOutputs()
        self.mode = UnitMode.PRODUCTION
        self._start_requested = False
        self._stop_requested = False
        self._reset_requested = False
        self._clear_requested = False
        self._hold_requested = False
        self._unhold_requested = False
        self._abort_requested = ""
        self._mode_requested: UnitMode | None = None
        self._jog_target: tuple[float, float, float] | None = None
        self._buttons = (False, False)
        self._last_object_t = 0.0
        self._suspend_cause = ""
        self.fault_code = ""
        self._estop_abort = False
        self._lost_now = 0
        names = cell.tool_stations[0].axes.names()
        self._half_count = tuple(counts_to_mm(0.5, cell.axes[n].counts_per_mm) for n in names)
        self._regained = False
        self.setpoints_limited = 0
        self._pending_recipe: Recipe | None = None
        self._belt_cmd = 0.0
        self.speed_mm_s = recipe.belt.speed_mm_s
        """Production's belt speed setpoint (mm/s): the recipe's, or what
        :meth:`request_speed` set since the recipe was applied."""
        self._startup_started_t = 0.0
        """When the current timed state (STARTING, RESETTING, ABORTING, CLEARING) began."""
        self._last_inputs: CellInputs | None = None
        self._io_seen = False

        margins = recipe.scheduling
        cfgs = cell.tool_stations
        self.stations: list[ToolStation] = [
            ToolStation(
                k,
                st,
                cell,
                self.belt,
                planner,
                Window(
                    st.window_start_x_mm + margins.window_entry_margin_mm,
                    st.window_end_x_mm - margins.window_exit_margin_mm,
                ),
                self.period_s,
                self._miss,
                k == len(cfgs) - 1,
                history,
            )
            for k, st in enumerate(cfgs)
        ]
        """The tool stations, upstream first; the first one's Execute state is the
        cell's."""
        first = self.stations[0]
        for st in self.stations[1:]:
            st.approach.plan_ms = first.approach.plan_ms
        self.out.more = [st.o for st in self.stations[1:]]
        self.intake = Intake(cell, first.limits, self.log)
        self.tracker = ObjectTracker(self._tracking_settings(recipe), self._on_track)
        self.sequencer = CameraSequencer(
            self._sequencer_settings(recipe), self.period_s, self._captured, self._capture_skipped
        )
        self.sm = StateMachine(CellState.STOPPED, self._table(), self._on_transition)
        self.transitions: deque[TransitionLog] = deque(maxlen=history)
        self._station_approach_s = [approach_s(cell, k) for k in range(len(self.stations))]
        self.belt_policy: BeltSpeedPolicy | None = self._belt_policy(recipe)
        """The adaptive belt speed (the recipe's ``belt.adaptive``), or None."""

    # ------------------------------------------------------------------ settings

    def _belt_policy(self, r: Recipe) -> BeltSpeedPolicy | None:
        if r.belt.adaptive is None:
            return None
        wins = [
            StationWindow(st.window.start_mm, st.window.end_mm, self._station_approach_s[k])
            for k, st in enumerate(self.stations)
        ]
        return BeltSpeedPolicy(r.belt.adaptive, wins, r.scheduling.margin_s, self.period_s)

    def _tracking_settings(self, r: Recipe) -> TrackingSettings:
        p = r.product_size
        return TrackingSettings(
            p.min_length_mm, p.min_gap_mm, p.min_spacing_mm, stuck_length_mm=3.0 * p.length_mm[1]
        )

    def _sequencer_settings(self, r: Recipe) -> SequencerSettings:
        return SequencerSettings(
            camera_x_mm=self.cell.layout.camera_x_mm,
            trigger_offset_mm=r.cameras.trigger_offset_mm,
            frame_interval_s=r.cameras.frame_interval_s,
            pulse_cycles=r.cameras.trigger_pulse_cycles,
            idle_laser=r.cameras.idle_laser,
            idle_led=r.cameras.idle_led,
            dead_time_s=self.io_dead_time_s,
            trigger_delay_s=self.cell.cameras.trigger_delay_us / 1e6,
            counts_per_mm=self.cell.belt.encoder_counts_per_mm,
        )

    # ------------------------------------------------------------------ commands

    # ------------------------------------------------------------------ what it sees

    @property
    def last_inputs(self) -> CellInputs | None:
        """The inputs of the last :meth:`update` (None before the first)."""
        return self._last_inputs

    @property
    def t_s(self) -> float:
        """The time of the last scan (s)."""
        return self.log.t_s

    @t_s.setter
    def t_s(self, value: float) -> None:
        self.log.t_s = value

    @property
    def gen(self) -> TrajectoryGenerator:
        """The first station's trajectory generator."""
        return self.stations[0].gen

    @property
    def approach(self) -> Approach:
        """The first station's approach."""
        return self.stations[0].approach

    @property
    def window(self) -> Window:
        """The first station's usable window."""
        return self.stations[0].window

    @property
    def limits(self) -> AxisLimits:
        """The first station's soft limits (M)."""
        return self.stations[0].limits

    @property
    def park_m(self) -> tuple[float, float, float]:
        return self.stations[0].park_m

    def _miss(self, task: DefectTask, code: MissReason, reason: str) -> None:
        self.intake.miss(task, code, reason)

    @property
    def objects(self) -> dict[int, ObjectEntry]:
        """The objects in the cell, by object id."""
        return self.intake.objects

    @property
    def tasks(self) -> list[DefectTask]:
        """The defect tasks still to do."""
        return self.intake.tasks

    @property
    def plan_ms(self) -> deque[float]:
        """Planning times (ms) of the plans that came back, for the reports."""
        return self.approach.plan_ms

    @property
    def active_treatment(self) -> DefectTask | None:
        """The defect the first station treats now (its goal says how), None between
        treatments."""
        tr = self.stations[0].treat
        return tr.task if tr is not None else None

    def station_treatment(self, k: int) -> DefectTask | None:
        """The defect station ``k`` treats now, None between treatments."""
        tr = self.stations[k].treat
        return tr.task if tr is not None else None

    def request_start(self) -> str:
        """Start production (IDLE -> STARTING); refused with the reason elsewhere."""
        st = self.sm.state
        if st is not CellState.IDLE:
            hint = " (reset first)" if st is CellState.STOPPED else ""
            return f"cannot start in state {st}{hint}"
        cause = self._start_blocked()
        if cause:
            return f"start refused: {cause}"
        self._start_requested = True
        return ""

    def request_stop(self) -> str:
        st = self.sm.state
        if st not in STOPPABLE:
            return "" if st in (CellState.STOPPED, CellState.STOPPING) else f"cannot stop in {st}"
        self._stop_requested = True
        return ""

    def request_reset(self) -> str:
        """Reset (STOPPED -> RESETTING -> IDLE); refused (with the reason) while a cause
        of the last abort persists."""
        st = self.sm.state
        if st in (CellState.ABORTED, CellState.ABORTING):
            return f"cannot reset in state {st}: clear first"
        if st is not CellState.STOPPED:
            return f"nothing to reset in state {st}"
        cause = self._fault_cause_now()
        if cause:
            return f"reset refused: {cause}"
        self._reset_requested = True
        return ""

    def request_clear(self) -> str:
        """Clear an abort (ABORTED -> CLEARING -> STOPPED); refused while its cause persists."""
        st = self.sm.state
        if st not in (CellState.ABORTED, CellState.ABORTING):
            return f"nothing to clear in state {st}"
        cause = self._fault_cause_now()
        if cause:
            return f"clear refused: {cause}"
        if st is CellState.ABORTING:
            return "clear refused: still aborting (axes and belt coming to rest)"
        self._clear_requested = True
        return ""

    def request_abort(self, reason: str = "abort command") -> str:
        if self.sm.state not in ABORTABLE:
            return ""
        self._abort_requested = reason or "abort command"
        return ""

    def request_hold(self) -> str:
        if self.sm.state not in EXECUTE:
            return f"cannot hold in state {self.sm.state}"
        self._hold_requested = True
        return ""

    def request_unhold(self) -> str:
        if self.sm.state is not CellState.HELD:
            return f"cannot unhold in state {self.sm.state}"
        cause = self._start_blocked()
        if cause:
            return f"unhold refused: {cause}"
        self._unhold_requested = True
        return ""

    def request_mode(self, mode: UnitMode) -> str:
        """Change the unit mode; only while STOPPED or IDLE (nothing moves)."""
        if self.sm.state not in (CellState.STOPPED, CellState.IDLE):
            return f"cannot change the unit mode in state {self.sm.state} (stop first)"
        self._mode_requested = mode
        return ""

    def request_jog(self, axis: str, target_mm: float) -> str:
        """Maintenance: move one axis (axis coordinates, mm) at the jog speed limit."""
        if self.mode is not UnitMode.MAINTENANCE:
            return f"jog needs unit mode MAINTENANCE (now {self.mode})"
        if self.sm.state not in EXECUTE:
            return f"cannot jog in state {self.sm.state} (start first)"
        names = ("x", "y", "z")
        if axis not in names:
            return f"unknown axis {axis!r}: one of {', '.join(names)}"
        k = names.index(axis)
        a = self.cell.axes[axis]
        if not (a.min_mm <= target_mm <= a.max_mm):
            return f"axis {axis}: {target_mm} mm is outside its limits [{a.min_mm}, {a.max_mm}]"
        base = self._jog_target if self._jog_target is not None else tuple(self.gen.target)
        tgt = list(base)
        tgt[k] = target_mm + a.offset_mm
        self._jog_target = (tgt[0], tgt[1], tgt[2])
        return ""

    def request_home(self) -> str:
        """Maintenance: move to the park position at the jog speed (the drives' absolute
        encoders are the reference)."""
        if self.mode is not UnitMode.MAINTENANCE or self.sm.state not in EXECUTE:
            return "home needs unit mode MAINTENANCE in Execute"
        self._jog_target = self.park_m
        return ""

    def speed_range_mm_s(self) -> tuple[float, float]:
        """The belt speed setpoints :meth:`request_speed` takes (mm/s): the recipe's
        range (``belt.min_speed_mm_s``, ``belt.max_speed_mm_s``) within the cell's
        ``belt.max_speed_mm_s``."""
        lo, hi = self.recipe.belt.speed_range_mm_s()
        cell_max = self.cell.belt.max_speed_mm_s
        return min(lo, cell_max), min(hi, cell_max)

    def request_speed(self, mm_s: float) -> str:
        """Set production's belt speed (mm/s); the belt ramps to it at the recipe's
        ``belt.ramp_mm_s2`` wherever it runs at speed (Starting, Execute, Unholding,
        a starved Suspended). Refused outside :meth:`speed_range_mm_s` and while the
        cell stops or aborts. A recipe applied later sets its own speed again."""
        st = self.sm.state
        if st in ABORT_STATES or st is CellState.STOPPING:
            return f"cannot change the belt speed in state {st}"
        if not math.isfinite(mm_s):
            return "belt speed must be a finite number (mm/s)"
        lo, hi = self.speed_range_mm_s()
        if mm_s < lo or mm_s > hi:
            return f"speed {mm_s:g} mm/s outside [{lo:g}, {hi:g}] (recipe {self.recipe.name})"
        self.speed_mm_s = mm_s
        return ""

    def request_recipe(self, recipe: Recipe) -> None:
        """Switch recipe at the next object boundary (already validated)."""
        self._pending_recipe = recipe

    def note_recipe_refused(self, name: str, errors: list[str]) -> None:
        """Record a refused recipe change; the running recipe stays."""
        self.log.emit(
            EventKind.RECIPE_REFUSED,
            "\n".join(errors),
            recipe=name,
            current=self.recipe.name,
        )

    # ------------------------------------------------------------------ events

    def _on_transition(self, log: TransitionLog) -> None:
        self.transitions.append(log)
        self.log.emit(EventKind.TRANSITION, f"{log.source} -> {log.target}: {log.reason}")

    def _on_track(self, ev: TrackEvent, obj: TrackedObject | None, s_mm: float, text: str) -> None:
        if ev is TrackEvent.TRIGGERED and obj is not None:
            self._last_object_t = self.t_s
            self._apply_pending_recipe(obj.object_id)
            obj.recipe = self.recipe.name
            entry = self.intake.add(obj, self.recipe)
            self.counters["objects"] += 1
            self.log.emit(
                EventKind.TRIGGERED,
                text,
                obj.object_id,
                s0_mm=obj.s0_mm,
                s0_counts=obj.s0_counts,
                recipe=self.recipe.name,
                flags=",".join(sorted(obj.flags)),
            )
            if "too_close" in obj.flags:
                self.counters["too_close"] += 1
                self.intake.uninspected(
                    entry,
                    UninspectedReason.TOO_CLOSE,
                    "too_close: leading edge within min_spacing_mm of the previous",
                )
            elif self.mode is not UnitMode.PRODUCTION:
                self.intake.uninspected(
                    entry, UninspectedReason.NOT_PRODUCTION, f"unit mode {self.mode}"
                )
            elif self.sm.state not in CAPTURING_STATES:
                self.intake.uninspected(
                    entry, UninspectedReason.NOT_CAPTURING, f"cell in {self.sm.state}"
                )
            else:
                self.sequencer.add(obj.object_id, obj.s0_mm, obj.s0_counts, obj.recipe)
        elif ev is TrackEvent.LENGTH and obj is not None:
            self.log.emit(EventKind.LENGTH, text, obj.object_id, length_mm=obj.length_mm or 0.0)
        elif ev is TrackEvent.CHATTER:
            self.counters["chatter"] += 1
            self.log.emit(EventKind.CHATTER, text)
        elif ev is TrackEvent.STUCK:
            self.log.emit(EventKind.BARRIER_STUCK, text)
        elif ev is TrackEvent.RELEASED:
            self.log.emit(EventKind.BARRIER_RELEASED, text)

    def _apply_pending_recipe(self, first_object_id: int) -> None:
        r = self._pending_recipe
        if r is None:
            return
        self._pending_recipe = None
        old = self.recipe.name
        self.recipe = r
        self.recipes[r.name] = r
        self.speed_mm_s = r.belt.speed_mm_s
        self.belt_policy = self._belt_policy(r)
        self.tracker.set_settings(self._tracking_settings(r))
        self.sequencer.set_settings(self._sequencer_settings(r))
        self.log.emit(
            EventKind.RECIPE_CHANGED, f"{old} -> {r.name}", first_object_id, recipe=r.name
        )

    def _captured(self, rec: CaptureRecord) -> None:
        entry = self.objects.get(rec.object_id)
        if entry is not None:
            entry.captured = True
        self.log.emit(
            EventKind.CAPTURED,
            "",
            rec.object_id,
            pattern_counts=rec.pattern.counts,
            led_counts=rec.led.counts,
            relief_counts=rec.relief.counts,
        )
        self._on_capture(rec)

    def _capture_skipped(self, object_id: int, reason: str) -> None:
        entry = self.objects.get(object_id)
        if entry is not None:
            self.intake.uninspected(entry, UninspectedReason.TOO_CLOSE, reason)

    def _drive_diverter(self, state: CellState) -> None:
        is_open = self.intake.diverter.is_open(self.belt.s_mm)
        if state in ABORT_STATES:
            # Aborting (e-stop, guard door, faults): the recipe's safe state.
            self.out.diverter = self.recipe.sorting.divert_on_abort
            return
        # Sorting goes on while stopping or holding (the belt runs down with objects).
        self.out.diverter = is_open

    # ------------------------------------------------------------------ faults

    def _start_blocked(self) -> str:
        """Why the cell may not start (or unhold) now; empty when it may."""
        cause = self._fault_cause_now()
        if cause:
            return cause
        i = self._last_inputs
        if i is not None and (i.axes_fault or i.belt_fault):
            return "a drive is in fault (stop, then reset)"
        return ""

    def _fault_cause_now(self) -> str:
        i = self._last_inputs
        if i is None:
            return ""
        if not i.estop_ok and self._io_seen:
            return "e-stop chain still open"
        if not i.field_ok and not i.axes_fault:
            # A drive in FAULT is not a reason to refuse: only the fault reset that
            # CLEARING and RESETTING send can tell whether its cause is gone.
            now = "; ".join(str(f) for f in i.faults[:3]) or self.fault_text
            return "field bus fault still present: " + now
        if self.tracker.stuck:
            return "light barrier still blocked"
        if not i.guard_closed:
            return "guard door still open"
        return ""

    # ------------------------------------------------------------------ table

    def _table(self) -> list[Transition]:
        return [
            Transition(ABORTABLE, CellState.ABORTING, "e-stop chain open", self._estop_open),
            Transition(ABORTABLE, CellState.ABORTING, "fault", lambda: bool(self.fault_text)),
            Transition(
                ABORTABLE, CellState.ABORTING, "abort command", lambda: bool(self._abort_requested)
            ),
            Transition(
                STOPPABLE, CellState.STOPPING, "stop requested", lambda: self._stop_requested
            ),
            Transition(
                CellState.STOPPED,
                CellState.RESETTING,
                "reset requested",
                lambda: self._reset_requested,
            ),
            Transition(
                CellState.RESETTING,
                CellState.ABORTING,
                "drive fault persists after fault reset",
                self._drive_fault_persists,
            ),
            Transition(
                CellState.RESETTING, CellState.IDLE, "drives ready, belt still", self._reset_done
            ),
            Transition(
                CellState.IDLE, CellState.STARTING, "start requested", lambda: self._start_requested
            ),
            Transition(
                CellState.STARTING,
                CellState.WAIT,
                "drives enabled, belt at speed",
                self._startup_done,
            ),
            Transition(
                CellState.STARTING,
                CellState.ABORTING,
                "start-up timed out",
                lambda: self.t_s - self._startup_started_t > STARTUP_TIMEOUT_S,
            ),
            Transition(EXECUTE, CellState.HOLDING, "hold requested", lambda: self._hold_requested),
            Transition(
                CellState.WAIT,
                CellState.APPROACH,
                "defect chosen, path planned",
                self._approach_ready,
            ),
            Transition(CellState.WAIT, CellState.SUSPENDING, "downstream blocked", self._blocked),
            Transition(CellState.WAIT, CellState.SUSPENDING, "starved: no object", self._starved),
            Transition(
                CellState.APPROACH, CellState.PROCESS, "at the goal, tracking", self._arrived
            ),
            Transition(
                CellState.APPROACH, CellState.NEXT, "approach abandoned", self._approach_abandoned
            ),
            Transition(CellState.PROCESS, CellState.NEXT, "treatment done", self._treatment_done),
            Transition(
                CellState.NEXT,
                CellState.APPROACH,
                "next defect chosen, path planned",
                self._approach_ready,
            ),
            Transition(CellState.NEXT, CellState.WAIT, "nothing left in reach", self._nothing_next),
            Transition(
                CellState.HOLDING, CellState.HELD, "tool at rest, belt still", self._stopped
            ),
            Transition(
                CellState.HELD,
                CellState.UNHOLDING,
                "unhold requested",
                lambda: self._unhold_requested,
            ),
            Transition(CellState.UNHOLDING, CellState.WAIT, "belt at speed", self._belt_at_speed),
            Transition(CellState.SUSPENDING, CellState.SUSPENDED, "tool parked", self._suspended),
            Transition(
                CellState.SUSPENDED, CellState.UNSUSPENDING, "downstream free", self._unblocked
            ),
            Transition(CellState.SUSPENDED, CellState.UNSUSPENDING, "object arrived", self._fed),
            Transition(
                CellState.UNSUSPENDING, CellState.WAIT, "belt at speed", self._belt_at_speed
            ),
            Transition(
                CellState.STOPPING, CellState.STOPPED, "axes at rest, belt stopped", self._stopped
            ),
            Transition(
                CellState.ABORTING, CellState.ABORTED, "axes at rest, belt stopped", self._stopped
            ),
            Transition(
                CellState.ABORTING,
                CellState.ABORTED,
                "stop timed out: drives left to their own stop",
                lambda: self.t_s - self._startup_started_t > ABORT_TIMEOUT_S,
            ),
            Transition(
                CellState.ABORTED,
                CellState.CLEARING,
                "clear requested",
                lambda: self._clear_requested,
            ),
            Transition(
                CellState.CLEARING,
                CellState.ABORTED,
                "drive fault persists after fault reset",
                self._drive_fault_persists,
            ),
            Transition(CellState.CLEARING, CellState.STOPPED, "faults cleared", self._reset_done),
        ]

    # ------------------------------------------------------------------ guards

    @property
    def _inp(self) -> CellInputs:
        assert self._last_inputs is not None
        return self._last_inputs

    def _estop_open(self) -> bool:
        i = self._inp
        # Before the I/O module has reported once, its inputs mean nothing.
        if i.io_online:
            self._io_seen = True
        if not self._io_seen:
            return False
        return not i.estop_ok

    def _drive_fault_persists(self) -> bool:
        i = self._inp
        if (i.axes_fault or i.belt_fault) and (
            self.t_s - self._startup_started_t > FAULT_RESET_TIMEOUT_S
        ):
            self._set_fault(
                "reset_failed", "drive still in fault after fault reset: its cause persists"
            )
            return True
        return False

    def _reset_done(self) -> bool:
        i = self._inp
        return (
            not i.axes_fault
            and not i.belt_fault
            and abs(i.belt_v_mm_s) < 1.0
            and self.t_s - self._startup_started_t >= FAULT_RESET_TIMEOUT_S / 2
        )

    def _mode_belt_speed(self) -> float:
        if self.mode is UnitMode.MAINTENANCE:
            return 0.0
        if self.mode is UnitMode.MANUAL:
            return min(self.cell.modes.cleaning_speed_mm_s, self.cell.belt.max_speed_mm_s)
        return self.belt_target_mm_s

    @property
    def belt_target_mm_s(self) -> float:
        """Production's belt speed now (mm/s): the setpoint (:attr:`speed_mm_s`), or
        what the adaptive belt speed chose below it."""
        pol = self.belt_policy
        if pol is None:
            return self.speed_mm_s
        return min(self.speed_mm_s, pol.chosen_mm_s)

    def _adapt_belt(self, pol: BeltSpeedPolicy) -> None:
        """Let the belt-speed policy judge the known defect tasks (every ``every_s``)."""
        s_mm = self.belt.s_mm
        defects = [
            Defect(x_machine(t, s_mm), t.treat_s, t.passed + 1)
            for t in self.tasks
            if t.status is TaskStatus.PENDING and t.treat_s > 0.0
        ]
        free: list[float] = []
        for k, st in enumerate(self.stations):
            task = st.approach.active
            if task is None:
                free.append(0.0)
            elif st.treat is not None:
                free.append(task.treat_s)
            else:
                free.append(self._station_approach_s[k] + task.treat_s)
        before = pol.chosen_mm_s
        after = pol.decide(self.t_s, defects, free, self.speed_mm_s)
        if after != before:
            self.counters["belt_speed_changes"] += 1

    def _target_belt_speed(self, state: CellState) -> float:
        if state in AT_SPEED_STATES:
            return self._mode_belt_speed()
        if state in (CellState.SUSPENDING, CellState.SUSPENDED):
            return 0.0 if self._suspend_cause == "blocked" else self._mode_belt_speed()
        return 0.0

    def _belt_at_speed(self) -> bool:
        i = self._inp
        speed = self._mode_belt_speed()
        if speed <= 0.0:
            return True
        return i.belt_enabled and i.belt_v_mm_s >= BELT_AT_SPEED_FRACTION * speed

    def _startup_done(self) -> bool:
        homed = all(st.homed for st in self.stations)
        return self._inp.axes_enabled and homed and self._belt_at_speed()

    def _blocked(self) -> bool:
        if self._inp.downstream_blocked and self.mode is UnitMode.PRODUCTION:
            self._suspend_cause = "blocked"
            return True
        return False

    def _starved(self) -> bool:
        if (
            self.mode is UnitMode.PRODUCTION
            and not self.objects
            and self.t_s - max(self._last_object_t, self.sm.entered_t_s)
            > self.cell.modes.starved_after_s
        ):
            self._suspend_cause = "starved"
            return True
        return False

    def _suspended(self) -> bool:
        return all(st.gen.finished for st in self.stations) and (
            self._suspend_cause != "blocked" or abs(self._inp.belt_v_mm_s) < 1.0
        )

    def _unblocked(self) -> bool:
        return self._suspend_cause == "blocked" and not self._inp.downstream_blocked

    def _fed(self) -> bool:
        return self._suspend_cause == "starved" and bool(self.objects)

    def _approach_ready(self) -> bool:
        return self.approach.ready

    def _arrived(self) -> bool:
        return self.approach.arrived

    def _approach_abandoned(self) -> bool:
        return self.approach.active is None

    def _treatment_done(self) -> bool:
        return self.stations[0].treat is None

    def _nothing_next(self) -> bool:
        return self.approach.idle

    def _stopped(self) -> bool:
        i = self._inp
        return all(st.gen.finished for st in self.stations) and abs(i.belt_v_mm_s) < 1.0

    # ------------------------------------------------------------------ the scan

    def outputs_sent_late(self, slots: int) -> None:
        """This scan's outputs went out ``slots`` slots after the one it served (its
        SYNC reached the drives nearer to a later slot): that slot took them and is
        no gap, so the next scan counts the slots lost from there. The motion's own
        time runs that much behind the grid; it follows the belt by the encoder."""
        self.t_s += slots * self.period_s

    def update(self, inp: CellInputs) -> CellOutputs:
        """One scan. Never raises for bad input; faults become state."""
        self._last_inputs = inp
        self._buttons_pressed(inp)
        pending = self._requests()
        lost = 0
        if self.cycle:
            # Scan slots that did not run (the scheduler skipped them): no SYNC and no
            # setpoint went out, the drives held their last position.
            lost = max(0, round((inp.t_s - self.t_s) / self.period_s) - 1)
        self.cycle = inp.cycle
        self.t_s = inp.t_s
        self._belt_estimate(inp)
        if lost:
            # This scan's encoder sample answers the SYNC before the gap.
            self.belt.s_mm += self.belt.v_mm_s * lost * self.period_s
            self._after_lost_scans(lost)
        self._collect_faults(inp)
        self.tracker.scan(inp.light_barrier, inp.belt_s_mm, inp.belt_counts, self.recipe.name)
        lights = self.sequencer.scan(inp.t_s, inp.belt_s_mm, inp.belt_counts, self.belt.v_mm_s)
        self.intake.take_inspections(self.inspections.poll())
        self._take_plans()
        self.intake.update_window(self.belt.s_mm, self.cycle)
        prev = self.sm.state
        state = self.sm.step(inp.cycle, inp.t_s)
        if self.sm.changed:
            self._enter(prev, state)
        pol = self.belt_policy
        if (
            pol is not None
            and state in EXECUTE
            and self.mode is UnitMode.PRODUCTION
            and self.cycle % pol.every_scans == 0
        ):
            self._adapt_belt(pol)
        self._act(state)
        out = self.out
        self._limit_setpoint(state, inp)
        first = self.stations[0].o
        out.tool_setpoint_m = first.setpoint_m
        out.tool_velocity_m = first.velocity_m
        out.water_jet = first.water_jet
        out.spindle = first.spindle
        if state in ABORT_STATES:
            # Every actuator in its safe state: no trigger, laser and lights off.
            out.camera_trigger = out.laser = out.led = out.raking_led = False
        else:
            out.camera_trigger = lights.trigger
            out.laser = lights.laser
            out.led = lights.led
            out.raking_led = lights.raking
        self._drive_diverter(state)
        self._consume(pending)
        if self._mode_requested is not None and state in (CellState.STOPPED, CellState.IDLE):
            old, self.mode = self.mode, self._mode_requested
            self._mode_requested = None
            self.log.emit(EventKind.MODE_CHANGED, f"{old} -> {self.mode}", mode=str(self.mode))
        return out

    # ------------------------------------------------------------------ requests

    def _requests(self) -> tuple[bool, bool, bool, bool, bool, bool, str]:
        """The one-shot requests as this scan's step sees them."""
        return (
            self._start_requested,
            self._stop_requested,
            self._reset_requested,
            self._clear_requested,
            self._hold_requested,
            self._unhold_requested,
            self._abort_requested,
        )

    def _consume(self, seen: tuple[bool, bool, bool, bool, bool, bool, str]) -> None:
        """Drop the requests this scan saw (taken or not applicable); a request made
        after the scan began waits for the next one."""
        start, stop, reset, clear, hold, unhold, abort = seen
        if start:
            self._start_requested = False
        if stop:
            self._stop_requested = False
        if reset:
            self._reset_requested = False
        if clear:
            self._clear_requested = False
        if hold:
            self._hold_requested = False
        if unhold:
            self._unhold_requested = False
        if abort:
            self._abort_requested = ""

    def _buttons_pressed(self, inp: CellInputs) -> None:
        """The I/O module's push buttons, on their rising edges: Start resets a stopped
        cell, starts an idle one and unholds a held one; Stop stops."""
        start_was, stop_was = self._buttons
        self._buttons = (inp.start_button, inp.stop_button)
        if inp.stop_button and not stop_was:
            self._button("stop", self.request_stop())
        if inp.start_button and not start_was:
            st = self.sm.state
            if st is CellState.STOPPED:
                self._button("start (reset)", self.request_reset())
            elif st is CellState.HELD:
                self._button("start (unhold)", self.request_unhold())
            else:
                self._button("start", self.request_start())

    def _button(self, name: str, refused: str) -> None:
        self.log.emit(
            EventKind.COMMAND, refused or "accepted", command=name, source="io", ok=not refused
        )

    def _limit_setpoint(self, state: CellState, inp: CellInputs) -> None:
        """The last guard on what goes to the drives: no axis setpoint steps further than
        ``v_max`` covers since the last one sent (one period, more after lost scans),
        and none leaves the soft limits (an axis outside them may only come back in).
        Whatever the generator did; a limited setpoint becomes the generator's state
        and is counted (``setpoints_limited``, a ``setpoint_limited`` event)."""
        out = self.out
        # The slots since the last setpoint sent: one, or more after lost scans.
        dt = (self._lost_now + 1) * self.period_s
        self._lost_now = 0
        moving = out.axes is AxisCommand.ENABLE or out.axes is AxisCommand.HALT
        for st in self.stations:
            self._limit_station(st, state, dt, moving)

    def _limit_station(self, st: ToolStation, state: CellState, dt: float, moving: bool) -> None:
        o = st.o
        sp = o.setpoint_m
        if not moving or st.sent is None:
            st.sent = list(sp)
            return
        lim = st.limits
        prev = st.sent
        limited = False
        for k in range(3):
            # Half a count of slack: the generator runs at the limit exactly, up to
            # rounding; an RPDO carries whole counts.
            step = lim.velocity[k] * dt + self._half_count[k]
            lo = min(lim.min_mm[k], prev[k])
            hi = max(lim.max_mm[k], prev[k])
            v = min(max(sp[k], prev[k] - step, lo), prev[k] + step, hi)
            if v != sp[k]:
                limited = True
                sp[k] = v
        if limited:
            self.setpoints_limited += 1
            if self.setpoints_limited == 1 or not self.setpoints_limited % 1000:
                self.log.emit(
                    EventKind.SETPOINT_LIMITED,
                    f"setpoint held to the axis limits in {state}",
                    count=self.setpoints_limited,
                )
            # Only what is sent is held back: the trajectory goes on, and the output
            # catches up with it at the axis's speed limit (feeding the held value
            # back into the generator's state made it re-plan from a state the drives
            # never had).
            o.velocity_m = [(sp[k] - prev[k]) / dt for k in range(3)]
        st.sent = list(sp)

    def _belt_estimate(self, inp: CellInputs) -> None:
        self.belt.s_mm = inp.belt_s_mm
        self.belt.v_mm_s = inp.belt_v_mm_s

    def _after_lost_scans(self, lost: int) -> None:
        """Continue after ``lost`` scans that did not run (no SYNC, no setpoint).

        No SYNC went out; the drives went on along their last setpoint step (the
        drives' requirement, as sim_hw's do for up to 10 SYNCs), so the trajectory
        goes on where it would be without the gap (in the object's belt frame while
        tracking); the last limiter (:meth:`_limit_setpoint`) holds the step to what
        the axis's velocity limit covers in the slots since the last setpoint sent.
        A treatment that lost more than :data:`MAX_LOST_SCANS_IN_TREATMENT` scans did
        not follow its object: it stops
        (jet and spindle off, back to the goal point off the surface) and its defect
        is recorded as missed, never finished blind.
        """
        self.counters["lost_scans"] += lost
        self.log.emit(EventKind.CYCLES_LOST, f"{lost} scan(s) did not run", lost=lost)
        limit = self.cell.cycle.watchdog_sensitivity
        if lost > limit and not self.fault_text and self.sm.state in RUNNING_STATES:
            # Longer than the drives are required to bridge missing SYNCs: where they
            # are now is not where the motion would be. A controlled stop (FAULT).
            self._set_fault(
                "scans_lost",
                f"{lost} scans lost in a row (more than watchdog_sensitivity = {limit})",
            )
            return
        for st in self.stations:
            tr = st.treat
            if tr is not None and lost > MAX_LOST_SCANS_IN_TREATMENT:
                task = tr.task
                st.o.water_jet = False
                st.o.spindle = False
                st.treat = None
                st.approach.active = None
                self.intake.miss(
                    task,
                    MissReason.CYCLES_LOST,
                    f"cycles lost during treatment: {lost} scan(s) did not run",
                )
                st.gen.set_target_belt(task.s0_mm, task.goal.goal_mm)
            elif tr is not None and tr.kind is Treatment.WATER_JET:
                tr.step += lost  # the jet's path is indexed by scan
            if self.sm.state in MOVING_STATES and (
                tr is None or tr.kind is not Treatment.WATER_JET
            ):
                for _ in range(lost):
                    st.gen.step(self.belt)
        self._lost_now = lost

    def _belt_position_lost(self, why: str) -> None:
        """The encoder failed: where the objects now in the cell are is unknown, so
        none of them may be treated (their pending defects are missed on FAULT)."""
        for entry in self.objects.values():
            entry.obj.flags.add("position_lost")
            self.intake.uninspected(
                entry, UninspectedReason.BELT_LOST, f"belt position lost: {why}"
            )

    def _set_fault(self, code: str, text: str, **data: Any) -> None:
        """The abort cause (the first one wins): a stable code and its text, as an
        event the log writes at warning and the records keep."""
        if self.fault_text:
            return
        self.fault_count += 1
        self.fault_text = text
        self.fault_code = code
        self.log.emit(EventKind.FAULT, text, code=code, **data)

    def _collect_faults(self, inp: CellInputs) -> None:
        # Faults the drives report while the cell resets them are what the reset is
        # for: RESETTING and CLEARING judge them by whether they persist.
        quiet = self.sm.state in (CellState.STOPPED, CellState.RESETTING, CellState.CLEARING)
        for f in inp.faults:
            self.faults.append(f)
            self.fault_count += 1
            if not self.fault_text and not quiet:
                self.fault_text = str(f)
                self.fault_code = "field_device"
            self.log.emit(EventKind.FAULT, str(f), code="field_device", data_code=f.code)
            if f.device == self.cell.belt.encoder:
                self._belt_position_lost(str(f))
        for text in inp.scheduler_faults:
            self._set_fault("scheduler", text)
        running = self.sm.state in RUNNING_STATES
        if not running:
            return
        if not inp.guard_closed and self._io_seen:
            # An open guard door stops the cell like a fault: axes brake, jet and
            # spindle off; clearing is refused until the door is closed again.
            self._set_fault("guard_open", "guard door open")
        if inp.axes_fault:
            self._set_fault("drive_fault", "axis drive in fault")
        if self.tracker.stuck:
            self._set_fault("barrier_stuck", "light barrier stuck: objects cannot be tracked")

    def _enter(self, prev: CellState, state: CellState) -> None:
        if state in (CellState.ABORTING, CellState.STOPPING, CellState.HOLDING):
            for st in self.stations:
                st.o.water_jet = False
                st.o.spindle = False
                active = st.approach.active
                if active is not None:
                    reason, code = {
                        CellState.ABORTING: ("abort", MissReason.INTERRUPTED_BY_ABORT),
                        CellState.STOPPING: ("stop", MissReason.INTERRUPTED_BY_STOP),
                        CellState.HOLDING: ("hold", MissReason.INTERRUPTED_BY_HOLD),
                    }[state]
                    self.intake.miss(active, code, f"interrupted by {reason}")
                st.approach.clear()
                st.treat = None
                st.retracting = False
        if state in (CellState.ABORTING, CellState.STOPPING):
            for t in self.tasks:
                if t.status is TaskStatus.PENDING:
                    self.intake.miss(t, MissReason.CELL_STOPPED, f"cell in {state}")
            for st in self.stations:
                st.gen.brake()
        if state is CellState.ABORTING:
            self._startup_started_t = self.t_s
            # The e-stop's quick stop holds for the whole abort, even if the chain
            # closes again before the axes are at rest.
            self._estop_abort = not self._inp.estop_ok
            if not self.fault_text:
                cause = "e-stop chain open" if not self._inp.estop_ok else self._abort_requested
                self._set_fault("estop" if not self._inp.estop_ok else "abort", cause)
            self.log.emit(
                EventKind.ABORT, self.fault_text, code=self.fault_code, estop=not self._inp.estop_ok
            )
        if state in (CellState.RESETTING, CellState.CLEARING, CellState.STARTING):
            self._startup_started_t = self.t_s
        if state is CellState.CLEARING:
            self._estop_abort = False
            self.fault_text = ""
            self.fault_code = ""
        if state is CellState.STARTING:
            for st in self.stations:
                st.homed = False
            self._jog_target = None
        if state in (CellState.HOLDING, CellState.SUSPENDING):
            for st in self.stations:
                self._park(st)
        if state is CellState.WAIT:
            if prev in (CellState.UNHOLDING, CellState.UNSUSPENDING):
                self._last_object_t = self.t_s
            # From NEXT only the first station's Execute state changed; entering
            # Execute, every station starts waiting.
            for st in self.stations if prev not in EXECUTE else self.stations[:1]:
                st.state = CellState.WAIT
                st.approach.retreat = None
                self._park(st)

    def _park(self, st: ToolStation) -> None:
        clearance = self.cell.tool.clearance_z_mm
        gen = st.gen
        if gen.frame is Frame.BELT and gen.position[2] < clearance - 1.0:
            # Straight up first (from the retreat point), still moving with the object
            # just treated, so the way back to the park position passes above
            # everything on the belt.
            s0 = gen.frame_s0
            tgt = gen.target
            gen.set_target_belt(s0, (tgt[0], tgt[1], clearance))
            st.retracting = True
        else:
            gen.set_target_machine(st.park_m)

    def _act(self, state: CellState) -> None:
        i = self._inp
        out = self.out
        estop = state in ABORT_STATES and (self._estop_abort or not i.estop_ok)
        ramp = self.recipe.belt.ramp_mm_s2 * self.period_s
        target_speed = self._target_belt_speed(state)
        if estop:
            self._belt_cmd = 0.0
        if state in BRAKING_STATES:
            # Stopping: the belt's own limit, not the recipe's gentle production ramp.
            down = max(ramp, self.cell.belt.acceleration_mm_s2 * self.period_s)
        else:
            down = ramp
        self._belt_cmd += max(-down, min(ramp, target_speed - self._belt_cmd))
        out.belt_velocity_mm_s = self._belt_cmd
        moving = abs(i.belt_v_mm_s) > 1.0 or abs(self._belt_cmd) > 0.0
        out.belt_enable = state not in DRIVES_OFF_STATES or moving
        if estop:
            out.belt_enable = False
        resetting = state in (CellState.RESETTING, CellState.CLEARING)
        out.belt_fault_reset = resetting and i.belt_fault
        stations = self.stations
        tools = i.tools_m or (i.tool_m,)
        if state in DRIVES_OFF_STATES:
            out.axes = (
                AxisCommand.FAULT_RESET if resetting and i.axes_fault else AxisCommand.DISABLE
            )
            for k, st in enumerate(stations):
                st.o.water_jet = st.o.spindle = False
                self._hold_actual(st, tools[k])
            return
        if state is CellState.ABORTING:
            for st in stations:
                st.o.water_jet = st.o.spindle = False
            if estop or not i.axes_enabled:
                # estop: the drives stop on their own quick-stop ramp (0x605A, 0x6085).
                # Never (re-)enable a drive while aborting: what is not operation
                # enabled is disabled.
                out.axes = AxisCommand.QUICK_STOP if estop else AxisCommand.DISABLE
                for k, st in enumerate(stations):
                    self._hold_actual(st, tools[k])
                return
            # Halt, with setpoints that brake from the commanded motion (not a jump to
            # the stale actual position) within the limits.
            out.axes = AxisCommand.HALT
            for st in stations:
                self._step_motion(st)
            return
        out.axes = AxisCommand.ENABLE
        if state is CellState.STARTING:
            for k, st in enumerate(stations):
                st.o.water_jet = st.o.spindle = False
                if i.axes_enabled and not st.homed:
                    # Absolute encoders: take the actual position, then park (slowly
                    # when an axis starts outside its soft limits).
                    st.gen.reset(tools[k], self.belt)
                    st.gen.set_target_machine(st.park_m, self._start_speed_scale(st, tools[k]))
                    st.homed = True
                if st.homed:
                    self._step_motion(st)
                else:
                    self._hold_actual(st, tools[k])
            return
        if state is CellState.STOPPING:
            for st in stations:
                self._step_motion(st)
            return
        if state in EXECUTE and self.mode is not UnitMode.PRODUCTION:
            for st in stations:
                st.o.water_jet = st.o.spindle = False
            if self.mode is UnitMode.MAINTENANCE and self._jog_target is not None:
                tgt, self._jog_target = self._jog_target, None
                self.gen.set_target_machine(tgt, self.cell.modes.jog_speed_fraction)
            for st in stations:
                self._step_motion(st)
            return
        for k, st in enumerate(stations):
            sst: CellState = state
            if k and state in EXECUTE:
                sst = self._station_step(st)
            self._act_station(st, sst)

    def _station_step(self, st: ToolStation) -> CellState:
        """One step of a further station's own Execute state (the cell's transitions
        WAIT -> APPROACH -> PROCESS -> NEXT -> APPROACH or WAIT, on its own guards)."""
        a = st.approach
        now = st.state
        new = now
        if now is CellState.WAIT:
            if a.ready:
                new = CellState.APPROACH
        elif now is CellState.APPROACH:
            if a.arrived:
                new = CellState.PROCESS
            elif a.active is None:
                new = CellState.NEXT
        elif now is CellState.PROCESS:
            if st.treat is None:
                new = CellState.NEXT
        elif now is CellState.NEXT:
            if a.ready:
                new = CellState.APPROACH
            elif a.idle:
                new = CellState.WAIT
        if new is not now:
            st.state = new
            if new is CellState.WAIT:
                a.retreat = None
                self._park(st)
        return new

    def _act_station(self, st: ToolStation, state: CellState) -> None:
        """What one station does in an Execute state, holding or suspending."""
        if st.retracting and state in (CellState.WAIT, CellState.HOLDING, CellState.SUSPENDING):
            gen = st.gen
            up = gen.position[2] >= self.cell.tool.clearance_z_mm - 0.5
            if gen.finished or gen.held or up:
                st.retracting = False
                gen.set_target_machine(st.park_m)
        elif state in (CellState.WAIT, CellState.NEXT):
            st.approach.choose_and_plan(
                state,
                self.cycle,
                self.t_s,
                self.tasks,
                self.recipe,
                self.recipes,
                self.objects.values(),
            )
        elif state is CellState.APPROACH:
            st.approach.follow()
        elif state is CellState.PROCESS:
            self._process(st)
        self._step_motion(st)

    def _take_plans(self) -> None:
        """The plans that came back, each to the station that asked for it."""
        results = self.planner.poll()
        if not results:
            return
        stations = self.stations
        for res in results:
            self.plan_ms.append(res.plan_ms)
        if len(stations) == 1:
            stations[0].approach.take_plans(results)
            return
        for st in stations:
            mine = [r for r in results if r.ticket % STATION_TICKETS == st.index]
            if mine:
                st.approach.take_plans(mine)

    def _start_speed_scale(self, st: ToolStation, tool_m: tuple[float, float, float]) -> float:
        lim = st.limits
        outside = any(not (lim.min_mm[k] <= tool_m[k] <= lim.max_mm[k]) for k in range(3))
        return OUTSIDE_LIMITS_SPEED_FRACTION if outside else 1.0

    def _hold_actual(self, st: ToolStation, tool_m: tuple[float, float, float]) -> None:
        st.gen.reset(tool_m, self.belt)
        st.o.setpoint_m = list(tool_m)
        st.o.velocity_m = [0.0, 0.0, 0.0]

    def _step_motion(self, st: ToolStation) -> None:
        tr = st.treat
        gen = st.gen
        if tr is not None and tr.point is not None:
            # A streamed path point (the water-jet spiral), exact, no generator.
            p = gen.set_state_belt(tr.task.s0_mm, tr.point, tr.point_velocity, self.belt)
            tr.point = None
        else:
            errors = gen.errors
            p = gen.step(self.belt)
            if gen.errors != errors:
                self._trajectory_error(st)
        if gen.clamped:
            self.counters["setpoints_clamped"] += 1
        st.o.setpoint_m = p
        st.o.velocity_m = list(gen.velocity)

    def _trajectory_error(self, st: ToolStation) -> None:
        """Ruckig gave no position trajectory this scan (the generator came to rest
        relative to its frame instead): counted, and reported the first time and
        every thousandth."""
        n = self.counters["trajectory_errors"] = self.counters["trajectory_errors"] + 1
        if n == 1 or not n % 1000:
            self.log.emit(
                EventKind.TRAJECTORY_ERROR,
                st.gen.error or "no trajectory to the target",
                count=n,
            )

    # ------------------------------------------------------------------ process

    def _enter_process(self, st: ToolStation, task: DefectTask) -> None:
        tr = start_treatment(task, self.recipes[task.recipe], self.period_s)
        st.treat = tr
        self.log.emit(
            EventKind.TREATMENT_STARTED, str(tr.kind), task.object_id, task.goal.defect_id
        )

    def _process(self, st: ToolStation) -> None:
        tr = st.treat
        if tr is None:
            active = st.approach.active
            if active is not None:
                self._enter_process(st, active)
                tr = st.treat
            if tr is None:
                return
        task = tr.task
        g = task.goal.goal_mm
        out = st.o
        x_goal = task.frame.x_to_machine(g[0], self.belt.predicted())
        if x_goal > st.window_end_mm:
            # The object is leaving the window: stop treating, hold relative to it.
            out.water_jet = False
            out.spindle = False
            st.treat = None
            st.approach.active = None
            if st.last:
                self.intake.miss(task, MissReason.WINDOW_ENDED, "window ended during treatment")
            else:
                task.status = TaskStatus.PENDING  # the stations downstream take it
                task.passed = max(task.passed, st.index)
            p, _ = st.gen.state_in(Frame.BELT, task.s0_mm)
            st.gen.set_target_belt(task.s0_mm, (p[0], p[1], max(p[2], g[2])))
            return
        if advance_treatment(tr, st.gen, out, self.period_s):
            self._finish_treatment(st, tr)

    def _finish_treatment(self, st: ToolStation, tr: ActiveTreatment) -> None:
        task = tr.task
        self.intake.treated(task)
        st.treated += 1
        st.treat = None
        st.approach.active = None
        # Back out along the approach line to where the planner can start from, and
        # hold there relative to the object while the next defect is chosen.
        retreat = retreat_point(task.goal.goal_mm, task.goal.approach_dir)
        st.gen.set_target_belt(task.s0_mm, retreat)
        st.approach.retreat = (task.s0_mm, retreat)

    # ------------------------------------------------------------------ status

    def station_names(self) -> list[str]:
        """The tool stations, upstream first."""
        return [st.name for st in self.stations]

    def station_activity(self) -> list[tuple[bool, bool]]:
        """Per station: (a defect being approached or treated, a treatment running)."""
        return [(st.approach.active is not None, st.treat is not None) for st in self.stations]

    def station_treated(self) -> list[int]:
        """Per station: the defects it treated."""
        return [st.treated for st in self.stations]

    def snapshot(self) -> dict[str, Any]:
        """A JSON-ready status for the control socket and metrics."""
        return {
            "state": str(self.sm.state),
            "cycle": self.cycle,
            "t_s": self.t_s,
            "recipe": self.recipe.name,
            "pending_recipe": self._pending_recipe.name if self._pending_recipe else None,
            "belt_mm_s": self.belt.v_mm_s,
            "belt_set_mm_s": self.speed_mm_s,
            "belt_target_mm_s": self.belt_target_mm_s,
            "objects_in_cell": len(self.objects),
            "active": list(self.approach.active.key) if self.approach.active else None,
            "stations": [
                {
                    "name": st.name,
                    "state": str(self.sm.state if k == 0 else st.state),
                    "active": list(st.approach.active.key) if st.approach.active else None,
                    "treated": st.treated,
                }
                for k, st in enumerate(self.stations)
            ],
            "counters": dict(self.counters),
            "fault": self.fault_text,
            "pending_defects": sum(t.status is TaskStatus.PENDING for t in self.tasks),
        }
