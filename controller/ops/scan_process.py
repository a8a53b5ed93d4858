"""The scan process: the cyclic scheduler, the CANopen master and the cell, alone.

``controller run`` starts this process (``multiprocessing``, spawn) and meets it only
through the shared-memory blocks of :mod:`controller.ipc` that it created:

==============  ===========  ==============================================
block           direction    records
==============  ===========  ==============================================
``commands``    ops -> scan  :class:`~controller.ipc.records.CommandRecord`
``recipes``     ops -> scan  validated recipes (:mod:`controller.ipc.recipe`)
``events``      scan -> ops  cell events and command replies
``captures``    scan -> ops  capture requests (what each trigger took)
``inspections`` ops -> scan  inspections, their surfaces in ``surface``
``status``      scan -> ops  the latest :class:`~controller.ipc.records.StatusRecord`
==============  ===========  ==============================================

Two threads run Python here and nothing else: the scheduler's fast thread (the
scan: ``master.read`` -> cell -> ``master.write``) and its slow thread
(housekeeping: the rings above, garbage collection). No socket, no metrics server,
no records, no YAML, no model loading: a flood of status requests or a megabyte
recipe reaches the operations process, never this one. A ring that is full drops
and counts; nothing here ever waits for the other side.

If the operations process dies (its pid is no longer this process's parent, or
``PR_SET_PDEATHSIG`` delivers SIGTERM), the cell stops in a controlled way and the
process ends. SIGTERM, SIGINT and the SHUTDOWN command end it the same way: Stop,
the drives disabled, the master's :meth:`~drivers.canopen.master.CellMaster.shut_down`
(heartbeat consumers disarmed, nodes pre-operational), exit 0. Exit 1: a node failed
its start-up; 2: the bus could not be opened.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import logging
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

from controller.cell.controller import FAULT_CODES, CellController
from controller.cell.planner_service import ProcessPlanService
from controller.cell.scan import Scan
from controller.cell.sequencer import CaptureRecord
from controller.cell.statemachine import CellState, UnitMode
from controller.configuration.cell import CellConfig
from controller.configuration.recipe import Recipe
from controller.goals import InspectionStatus, ObjectInspection
from controller.ipc import records as rec
from controller.ipc.arena import SurfaceReader
from controller.ipc.latest import LatestWriter
from controller.ipc.recipe import decode_recipe
from controller.ipc.ring import RingReader, RingWriter
from controller.ops.logs import log_event, setup_logging
from controller.runtime import rtsetup
from controller.runtime.clock import MonotonicClock
from controller.runtime.scheduler import Scheduler, SchedulerConfig, TaskContext, TaskSpec
from drivers.bus import BusOpenError, TraceRecorder, open_bus
from drivers.canopen.master import CellMaster, StartupError
from drivers.units import NS_PER_S

log = logging.getLogger("controller.scan")

SCAN_PRIORITY: Final = 31
HOUSEKEEPING_PRIORITY: Final = 5
HISTORY: Final = 1000
"""Faults, transitions and plan times the running cell keeps (the records keep all)."""
STOP_TIMEOUT_S: Final = 0.9
REST_STATES: Final = frozenset({CellState.STOPPED, CellState.IDLE, CellState.ABORTED})
"""States in which the drives are disabled and nothing moves."""
EXIT_STARTUP: Final = 1
EXIT_BUS: Final = 2
BLOCKS: Final = ("commands", "recipes", "events", "captures", "inspections", "status", "surface")
PR_SET_PDEATHSIG: Final = 1
COMMANDS_PER_CYCLE: Final = 32
INSPECTIONS_PER_CYCLE: Final = 8
PACKML: Final[dict[CellState, rec.PackMLState]] = {
    CellState.STOPPED: rec.PackMLState.STOPPED,
    CellState.RESETTING: rec.PackMLState.RESETTING,
    CellState.IDLE: rec.PackMLState.IDLE,
    CellState.STARTING: rec.PackMLState.STARTING,
    CellState.WAIT: rec.PackMLState.EXECUTE,
    CellState.APPROACH: rec.PackMLState.EXECUTE,
    CellState.PROCESS: rec.PackMLState.EXECUTE,
    CellState.NEXT: rec.PackMLState.EXECUTE,
    CellState.HOLDING: rec.PackMLState.HOLDING,
    CellState.HELD: rec.PackMLState.HELD,
    CellState.UNHOLDING: rec.PackMLState.UNHOLDING,
    CellState.SUSPENDING: rec.PackMLState.SUSPENDING,
    CellState.SUSPENDED: rec.PackMLState.SUSPENDED,
    CellState.UNSUSPENDING: rec.PackMLState.UNSUSPENDING,
    CellState.STOPPING: rec.PackMLState.STOPPING,
    CellState.ABORTING: rec.PackMLState.ABORTING,
    CellState.ABORTED: rec.PackMLState.ABORTED,
    CellState.CLEARING: rec.PackMLState.CLEARING,
}
MODE_CODE: Final[dict[UnitMode, rec.UnitMode]] = {
    UnitMode.PRODUCTION: rec.UnitMode.PRODUCTION,
    UnitMode.MAINTENANCE: rec.UnitMode.MAINTENANCE,
    UnitMode.MANUAL: rec.UnitMode.MANUAL,
}
MODE_OF: Final[dict[int, UnitMode]] = {int(v): k for k, v in MODE_CODE.items()}
AXES: Final = ("x", "y", "z")


@dataclass(frozen=True)
class ScanSpec:
    """What the scan process is started with (pickled once, at its start)."""

    cell: CellConfig
    recipe: Recipe
    blocks: dict[str, str]
    """Shared-memory block names by :data:`BLOCKS` entry."""
    vision: str
    """``pipeline`` or ``oracle``: captures go to the operations process, which
    answers with inspections; ``none``: every captured object is uninspected at once."""
    trace: str | None
    log_format: str
    ops_pid: int


class RingInspections:
    """The cell's inspection source: what housekeeping took from the inspection ring
    (or, without vision, an uninspected result for each capture)."""

    def __init__(self) -> None:
        self.results: deque[ObjectInspection] = deque()

    def poll(self) -> list[ObjectInspection]:
        out: list[ObjectInspection] = []
        while self.results:
            out.append(self.results.popleft())
        return out


def _parent_death_signal(sig: int) -> None:
    """Ask the kernel for ``sig`` when the parent (the operations process) dies."""
    name = ctypes.util.find_library("c")
    if name is None:
        return
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, sig, 0, 0, 0)
    except (OSError, AttributeError):
        return


class ScanSide:
    """The scan process's parts: the master, the cell, the scheduler and the rings."""

    def __init__(
        self,
        spec: ScanSpec,
        buses: Sequence[Any],
        master: CellMaster,
        trace: TraceRecorder | None,
    ) -> None:
        self.spec = spec
        cell = spec.cell
        self.cell = cell
        b = spec.blocks
        schema = rec.SCHEMA_VERSION
        self.commands = RingReader.attach(b["commands"], schema)
        self.recipes = RingReader.attach(b["recipes"], schema)
        self.events = RingWriter.attach(b["events"], schema)
        self.captures_out = RingWriter.attach(b["captures"], schema)
        self.inspections_in = RingReader.attach(b["inspections"], schema)
        self.status = LatestWriter.attach(b["status"], schema)
        self.surfaces = SurfaceReader.attach(b["surface"], schema)
        self.buses = list(buses)
        """The cell's python-can buses (the master's), closed when the scan stops."""
        self.master = master
        self.trace = trace
        self.stop_event = threading.Event()
        self.source = RingInspections()
        self._captures: deque[CaptureRecord] = deque()
        self.planner = ProcessPlanService()
        self.ctrl = CellController(
            cell, spec.recipe, self.source, self.planner, self.on_capture, history=HISTORY
        )
        self._recipes: dict[int, Recipe] = {}
        self.recipe_generation = 0
        self.last_request_id = 0
        self.commands_taken = 0
        self.orphaned = False
        rt = cell.cycle.realtime
        self.sched = Scheduler(
            SchedulerConfig(
                base_tick_us=cell.cycle.period_us,
                spin_us=rt.spin_us,
                watchdog_sensitivity=cell.cycle.watchdog_sensitivity,
                fifo_priority=rt.fifo_priority if rt.fifo_priority > 0 else None,
                cpu_affinity=tuple(c for c in rt.cpu_affinity if c < (os.cpu_count() or 1)),
                mlockall=rt.mlockall,
            ),
            MonotonicClock(rt.spin_us),
        )
        # The time the SYNC really goes out (a late scan sends it late): the master
        # measures the encoder's travel and the belt velocity between real SYNCs.
        self.scan = Scan(
            cell,
            master,
            self.ctrl,
            faults=self.sched.drain_faults,
            write_clock=time.monotonic_ns,
        )
        self.sched.add_task(TaskSpec("scan", cell.cycle.period_us, SCAN_PRIORITY, self._scan))
        self.sched.add_task(
            TaskSpec(
                "housekeeping",
                cell.cycle.housekeeping_period_us,
                HOUSEKEEPING_PRIORITY,
                self._housekeeping,
            )
        )
        self.t0_ns = 0

    def on_capture(self, capture: CaptureRecord) -> None:
        """The cell's capture callback (in the scan): queued for housekeeping."""
        self._captures.append(capture)

    # -- tasks ----------------------------------------------------------------------

    def _scan(self, ctx: TaskContext) -> None:
        self.scan(ctx.now_ns)

    def _housekeeping(self, ctx: TaskContext) -> None:
        self.exchange()
        if os.getppid() != self.spec.ops_pid and not self.orphaned:
            # The operations process is gone: nobody records or commands any more.
            self.orphaned = True
            self.ctrl.request_stop()
            self.stop_event.set()
        rtsetup.collect_garbage(0)

    def exchange(self) -> None:
        """One round with the operations process (housekeeping, and at the end)."""
        for payload in self.recipes.drain(4):
            try:
                record = decode_recipe(payload)
            except (rec.RecordError, ValueError, TypeError) as exc:
                log_event(log, logging.ERROR, "recipe_record_refused", text=str(exc))
                continue
            self._recipes[record.generation] = record.recipe
        for payload in self.commands.drain(COMMANDS_PER_CYCLE):
            self.events.put_record(rec.REPLY, self._command(payload))
        for payload in self.inspections_in.drain(INSPECTIONS_PER_CYCLE):
            self._take_inspection(payload)
        while self._captures:
            capture = self._captures.popleft()
            if self.spec.vision != "none":
                self.captures_out.put_record(rec.CAPTURE, capture)
            else:
                self.source.results.append(
                    ObjectInspection(
                        capture.object_id,
                        InspectionStatus.UNINSPECTED,
                        reason="no vision configured",
                    )
                )
        events = self.ctrl.events
        while events:
            self.events.put_record(rec.EVENT, events.popleft())
        self.status.publish_record(rec.STATUS, self.status_record())

    def _take_inspection(self, payload: bytes) -> None:
        try:
            msg = rec.INSPECTION.unpack(payload)
        except rec.RecordError as exc:
            log_event(log, logging.ERROR, "inspection_record_refused", text=str(exc))
            return
        insp = msg.inspection
        if msg.surface is not None:
            pts = self.surfaces.get(msg.surface)
            insp = dataclasses.replace(insp, surface_mm=pts)
        self.source.results.append(insp)

    def _command(self, payload: bytes) -> rec.CommandReply:
        try:
            cmd = rec.COMMAND.unpack(payload)
        except rec.RecordError as exc:
            return rec.CommandReply(0, 0, rec.ReplyResult.BAD_RECORD, text=str(exc))
        self.last_request_id = cmd.request_id
        self.commands_taken += 1
        c = self.ctrl
        code = cmd.code
        cc = rec.CommandCode
        err = ""
        if code == cc.RESET:
            err = c.request_reset()
        elif code == cc.START:
            err = c.request_start()
        elif code == cc.STOP:
            err = c.request_stop()
        elif code == cc.HOLD:
            err = c.request_hold()
        elif code == cc.UNHOLD:
            err = c.request_unhold()
        elif code == cc.ABORT:
            err = c.request_abort("abort command (control socket)")
        elif code == cc.CLEAR:
            err = c.request_clear()
        elif code == cc.SET_MODE:
            mode = MODE_OF.get(cmd.arg)
            err = c.request_mode(mode) if mode is not None else f"unknown unit mode {cmd.arg}"
        elif code == cc.JOG:
            axis = AXES[cmd.arg] if 0 <= cmd.arg < len(AXES) else f"#{cmd.arg}"
            err = c.request_jog(axis, cmd.value)
        elif code == cc.HOME:
            err = c.request_home()
        elif code == cc.SPEED:
            err = c.request_speed(cmd.value)
        elif code == cc.RECIPE:
            recipe = self._recipes.pop(cmd.recipe_generation, None)
            if recipe is None or recipe.name != cmd.recipe:
                err = f"recipe {cmd.recipe!r} (generation {cmd.recipe_generation}) not received"
            else:
                c.request_recipe(recipe)
                self.recipe_generation = cmd.recipe_generation
        elif code == cc.SHUTDOWN:
            self.stop_event.set()
        else:
            return rec.CommandReply(cmd.request_id, code, rec.ReplyResult.UNKNOWN)
        state = PACKML[c.sm.state]
        if err:
            return rec.CommandReply(cmd.request_id, code, rec.ReplyResult.REFUSED, state, err)
        return rec.CommandReply(cmd.request_id, code, rec.ReplyResult.OK, state, str(c.sm.state))

    def status_record(self) -> rec.StatusRecord:
        c = self.ctrl
        stats: Any = self.sched.stats()
        scan: Any = stats.get("tasks", {}).get("scan", {})
        exec_us = scan.get("exec_us", {})
        late_us = scan.get("lateness_us", {})
        counters = dict(c.counters)
        counters["faults"] = c.fault_count
        counters["setpoints_limited"] = c.setpoints_limited
        counters["events_dropped"] = self.events.dropped
        counters["captures_dropped"] = self.captures_out.dropped
        counters["commands"] = self.commands_taken
        snap = c.snapshot()
        active = snap["active"]
        inp = c.last_inputs
        out = c.out
        # Every tool station, upstream first: its tool where the drives report it (M,
        # mm), treating while its jet or spindle is on.
        tools = ((inp.tools_m or (inp.tool_m,)) if inp is not None else ((0.0, 0.0, 0.0),))[
            : rec.MAX_STATIONS
        ]
        heads = [out.water_jet or out.spindle] + [o.water_jet or o.spindle for o in out.more]
        stations = tuple(
            rec.StationStatus(t[0], t[1], t[2], k < len(heads) and bool(heads[k]))
            for k, t in enumerate(tools)
        )
        pending = snap["pending_recipe"]
        return rec.StatusRecord(
            state=PACKML[c.sm.state],
            mode=MODE_CODE[c.mode],
            substate=str(c.sm.state),
            cycle=int(scan.get("cycles") or 0),
            t_s=c.t_s,
            published_ns=time.monotonic_ns(),
            belt_mm_s=c.belt.v_mm_s,
            belt_s_mm=c.belt.s_mm,
            belt_set_mm_s=c.speed_mm_s,
            belt_target_mm_s=c.belt_target_mm_s,
            period_us=self.cell.cycle.period_us,
            lost_cycles=int(scan.get("lost_cycles") or 0),
            overruns=int(scan.get("overruns") or 0),
            exec_mean_us=float(exec_us.get("mean") or 0.0),
            exec_max_us=float(exec_us.get("max") or 0.0),
            lateness_mean_us=float(late_us.get("mean") or 0.0),
            lateness_p99_us=float(late_us.get("p99") or 0.0),
            lateness_max_us=float(late_us.get("max") or 0.0),
            healthy=bool(stats.get("healthy", False)) and not self.orphaned,
            objects_in_cell=len(c.objects),
            pending_defects=snap["pending_defects"],
            active_object=int(active[0]) if active else -1,
            active_defect=int(active[1]) if active and len(active) > 1 else -1,
            recipe=c.recipe.name,
            pending_recipe=pending or "",
            recipe_generation=self.recipe_generation,
            last_request_id=self.last_request_id,
            fault_code=FAULT_CODES.index(c.fault_code) if c.fault_code in FAULT_CODES else 0,
            fault_text=c.fault_text,
            counters=counters,
            stations=stations,
        )

    def close_blocks(self) -> None:
        """Let go of the shared memory (the operations process removes it)."""
        for block in (
            self.commands,
            self.recipes,
            self.events,
            self.captures_out,
            self.inspections_in,
            self.status,
            self.surfaces,
        ):
            block.close()

    # -- life cycle -----------------------------------------------------------------

    def run(self) -> int:
        self.t0_ns = time.monotonic_ns()
        self.scan.t0_ns = self.t0_ns
        self.status.publish_record(rec.STATUS, self.status_record())
        self.sched.start()
        rt = self.sched.rt_report()
        if rt is not None:
            for step in rt.steps:
                log_event(
                    log,
                    logging.INFO,
                    "realtime",
                    step=step.name,
                    applied=step.applied,
                    detail=step.detail,
                )
        log_event(log, logging.INFO, "running", recipe=self.spec.recipe.name, pid=os.getpid())
        while not self.stop_event.wait(0.05):
            pass
        return self.shutdown()

    def shutdown(self) -> int:
        """Stop, drives disabled, nodes left defined, the last events handed over."""
        t0 = time.monotonic()
        self.ctrl.request_stop()
        while time.monotonic() - t0 < STOP_TIMEOUT_S:
            if self.ctrl.sm.state in REST_STATES:
                break
            time.sleep(0.01)
        # A few more cycles so the DISABLE commands reach the drives.
        time.sleep(5 * self.cell.cycle.period_us / 1e6)
        self.sched.stop(1.0)
        for problem in self.master.shut_down(time.monotonic_ns, time.sleep):
            log_event(log, logging.WARNING, "shutdown_warning", text=problem)
        self.planner.close()
        self.exchange()
        if self.trace is not None:
            self.trace.close()
        for bus in self.buses:
            bus.shutdown()
        self.close_blocks()
        log_event(
            log,
            logging.INFO,
            "scan_stopped",
            state=str(self.ctrl.sm.state),
            seconds=f"{time.monotonic() - t0:.3f}",
        )
        return 0


def scan_main(spec: ScanSpec) -> None:
    """The scan process's entry (``multiprocessing`` target); exits with its code."""
    _parent_death_signal(signal.SIGTERM)
    setup_logging("INFO", fmt=spec.log_format)
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    cell = spec.cell
    buses: list[Any] = []
    try:
        for b in cell.all_buses:  # one python-can bus per bus of the cell
            buses.append(open_bus(b))
    except BusOpenError as exc:
        print(f"controller: {exc}", file=sys.stderr, flush=True)
        for opened in buses:
            opened.shutdown()
        sys.exit(EXIT_BUS)
    trace = TraceRecorder(spec.trace, start_ns=time.monotonic_ns()) if spec.trace else None
    master = CellMaster(cell, buses, trace=trace)
    try:
        report = master.start_up(time.monotonic_ns, time.sleep)
    except StartupError as exc:
        log_event(log, logging.ERROR, "startup_failed", text=str(exc))
        print(f"controller: start-up failed: {exc}", file=sys.stderr, flush=True)
        for opened in buses:
            opened.shutdown()
        sys.exit(EXIT_STARTUP)
    log_event(
        log,
        logging.INFO,
        "startup",
        nodes=len(report.nodes),
        sdo=report.sdo_transfers,
        bus_load=", ".join(f"{e.load:.0%}" for e in report.bus_loads or (report.bus_load,)),
        seconds=f"{(report.finished_ns - report.started_ns) / NS_PER_S:.3f}",
    )
    for w in report.warnings:
        log_event(log, logging.WARNING, "startup_warning", text=w)
    side = ScanSide(spec, buses, master, trace)
    side.stop_event = stop
    sys.exit(side.run())
