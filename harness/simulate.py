"""``controller simulate``: a whole production run in lockstep with sim_hw.

Controller and plant share one process and one thread on a virtual clock: the
cyclic scheduler steps one base tick at a time and runs, in priority order, the
plant (physics up to now, frames received so far), the cell's field-bus scan
(read -> update -> write) and the housekeeping task (records, vision results). The
bus between them is the lockstep hub (python-can ``BusABC``), so the controller's
real CANopen master and the plant's CANopen slaves exchange real frames. The same
seed gives a byte-identical report (wall-clock figures aside: ``wall_s``,
``plan_ms``, ``cycle.exec_us``, ``vision_latency_ms`` in pipeline mode) and trace,
with the compiled modules (``compiled``: true, see :mod:`drivers.native`) or without.

Outputs in ``--out``: ``report.json``, ``trace.log`` (canutils format,
``can.LogReader`` reads it), ``production.sqlite``, ``run_data.json`` (what the report
needs beyond records and trace, :func:`write_run_data`) and the report's plots and page
(:mod:`harness.report`; ``controller report DIR`` redraws them).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import itertools
import json
import math
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.cell.controller import CellController
from controller.cell.events import CellEvent, EventKind, MissReason
from controller.cell.io import CellInputs
from controller.cell.planner_service import InlinePlanService, PlanRequest, PlanResult, run_plan
from controller.cell.scan import Scan
from controller.cell.selection import DefectTask
from controller.cell.sequencer import CaptureRecord
from controller.cell.statemachine import EXECUTE, CellState
from controller.configuration.cell import CellConfig, load_cell
from controller.configuration.recipe import (
    Recipe,
    SchedulingPolicy,
    check_against_cell,
    load_recipe,
)
from controller.configuration.schema import ConfigError
from controller.goals import InspectionStatus, ObjectInspection, Treatment
from controller.ops.records import Record, RecordWriter
from controller.ops.records_bridge import DIVERT_CODES, RecordsBridge
from controller.runtime import rtsetup
from controller.runtime.clock import VirtualClock
from controller.runtime.scheduler import Scheduler, SchedulerConfig, TaskContext, TaskSpec
from drivers import native
from drivers.bus import TraceRecorder
from drivers.canopen.master import CellMaster, StartupError
from drivers.config import bus_label
from drivers.units import NS_PER_S
from harness.lockstep import LockstepBuses
from harness.oracle import OracleVision
from harness.report import HTML, PLOTS, RUN_DATA_FORMAT, ReportError, cell_params, write_report
from harness.scoring import (
    CycleLog,
    TrueObject,
    jet_removed,
    match_true_defect,
    mill_removed,
    tracking_errors,
)
from sim_hw.objects import DefectMix, ProductRange, generate_objects
from sim_hw.plant import ExposureEvent, SimPlant
from sim_hw.truth import exposure_near

HOUSEKEEPING_PRIORITY = 5
SCAN_PRIORITY = 30
PLANT_PRIORITY = 31
BOOT_DELAY_NS = 100_000_000
RUN_DATA = "run_data.json"
"""The file beside the records and the trace with what the report needs besides them."""
TAIL_MM = 150.0  # run on until the last object is this far past the window end
MAX_SIM_S_PER_OBJECT = 6.0
STUCK_STATES = frozenset({CellState.ABORTED})
STUCK_STOP_S = 3.0
UNTREATABLE = frozenset({MissReason.INFEASIBLE, MissReason.LEFT_WINDOW, MissReason.OBJECT_LEFT})
"""Misses that no tool could have avoided: not counted as feasible defects."""


class Operator:
    """The person at the panel of a simulated run.

    At the start of the shift, and whenever the cell is Stopped, it presses Reset and,
    once the cell is Idle, Start: the cell never starts by itself. After an abort it
    does nothing until :meth:`recover` (Clear; then Reset and Start again), and after
    :meth:`stop` nothing at all. Deterministic: it acts on the state each scan sees.
    """

    def __init__(self, ctrl: Callable[[], CellController]) -> None:
        self._ctrl = ctrl
        self.produce = True

    @property
    def ctrl(self) -> CellController:
        return self._ctrl()

    def scan(self) -> None:
        if not self.produce:
            return
        st = self.ctrl.sm.state
        if st is CellState.STOPPED:
            self.ctrl.request_reset()
        elif st is CellState.IDLE:
            self.ctrl.request_start()

    def recover(self) -> str:
        """Clear an abort; the cell then resets and starts again. The refusal, if any."""
        refused = self.ctrl.request_clear()
        if not refused:
            self.produce = True
        return refused

    def stop(self) -> str:
        self.produce = False
        return self.ctrl.request_stop()


@dataclass
class TreatmentTrace:
    object_id: int
    defect_id: int
    kind: str
    surface_b: tuple[float, float, float]
    approach: tuple[float, float, float]
    radius_mm: float
    defect_class: str
    t_start: float
    t_end: float = math.inf
    station: int = 0
    """The tool station that treated it."""
    cmd_t: list[float] = field(default_factory=list)
    cmd_offset: list[tuple[float, float, float]] = field(default_factory=list)


class PlanProbe:
    """The planner of a lockstep run, keeping one plan for the run's report.

    It plans with :func:`~controller.cell.planner_service.run_plan` as the inline
    service would and keeps the request and result of the plan with the most corners
    (the first of those; a detour among obstacles rather than a straight move), with the
    object it was for (``object_of`` asks the cell at the moment the plan is made).
    """

    def __init__(self) -> None:
        self.object_of: Callable[[], tuple[int, int] | None] = lambda: None
        self.kept: tuple[PlanRequest, PlanResult, tuple[int, int] | None, float] | None = None
        self.now_s: Callable[[], float] = lambda: 0.0

    def __call__(self, req: PlanRequest) -> PlanResult:
        res = run_plan(req)
        if req.ticket > 0 and res.ok and req.obstacles:
            best = self.kept
            if best is None or len(res.corners) > len(best[1].corners):
                self.kept = (req, res, self.object_of(), self.now_s())
        return res


@dataclass
class RunResult:
    report: dict[str, Any]
    trace_sha256: str
    transitions: list[str]


def _grey_of(images: tuple[Any, ...], cams: set[int]) -> tuple[Any, ...]:
    """``images`` with those of cameras ``cams`` converted to grey (Mono8)."""
    import cv2

    return tuple(
        cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if i in cams and img.ndim == 3 else img
        for i, img in enumerate(images)
    )


class PipelineVision:
    """The real vision pipeline on images sim_hw renders for each capture (lockstep).

    sim_hw renders the four cameras' images at the true exposures; the bundle's meta
    is the controller's capture record; the vision pipeline inspects it in this
    thread (so runs stay repeatable) and the result is released after a fixed
    virtual latency. The wall time each inspection took is measured and reported.
    """

    def __init__(
        self, plant: SimPlant, recipe: Recipe, cell: CellConfig, seed: int, latency_s: float = 0.15
    ) -> None:
        from controller.vision.pipeline import VisionPipeline, VisionSettings
        from drivers.cameras.model import Calibration
        from sim_hw.scene.rig import CameraRig

        calib_path = cell.resolve(cell.cameras.calibration_file)
        self.rig = CameraRig.from_calibration(calib_path)
        kinds = tuple(str(k) for k in cell.cameras.module_kinds)
        settings = VisionSettings.from_recipe(recipe, camera_kinds=kinds)
        calib = Calibration.load(calib_path)
        self.pipeline = VisionPipeline(calib, settings)
        # Cameras of mono modules deliver grey LED images (Mono8, as sim_hw's camera
        # server converts them).
        self.mono_cams = {
            cam
            for m, mod in enumerate(calib.modules)
            if settings.kind_of_module(m) == "mono"
            for cam in (mod.left, mod.right)
        }
        self.plant = plant
        self.cell = cell
        self.seed = seed
        self.latency_s = latency_s
        self.now_s = 0.0
        self.t0_ns = 0
        self._captures: deque[CaptureRecord] = deque()
        self._pending: deque[tuple[float, ObjectInspection]] = deque()
        self.matched: dict[int, int] = {}
        self.shifts: dict[int, float] = {}
        self.wall_ms: list[float] = []

    def submit(self, rec: CaptureRecord, now_s: float) -> None:
        self._captures.append(rec)

    def _exposure(self, t_s: float) -> ExposureEvent | None:
        return exposure_near(self.plant, self.t0_ns, t_s)

    def process(self, now_s: float) -> None:
        from drivers.cameras.bundle import BundleMeta
        from sim_hw.cameras import render_capture
        from sim_hw.truth import truth_in_view

        self.now_s = now_s
        while self._captures:
            rec = self._captures[0]
            if now_s < rec.relief.t_s + 0.002:
                break
            self._captures.popleft()
            pat = self._exposure(rec.pattern.t_s)
            led = self._exposure(rec.led.t_s)
            relief = self._exposure(rec.relief.t_s)
            truth = truth_in_view(self.plant, pat, self.cell.layout.camera_x_mm) if pat else None
            missing = [
                name
                for name, ev in (("pattern", pat), ("LED", led), ("relief", relief))
                if ev is None
            ]
            if missing:
                insp = ObjectInspection(
                    rec.object_id,
                    InspectionStatus.UNINSPECTED,
                    reason="camera gave no image (no " + ", ".join(missing) + " exposure)",
                )
            elif truth is None:
                insp = ObjectInspection(
                    rec.object_id, InspectionStatus.UNINSPECTED, reason="no object in view"
                )
            else:
                assert pat is not None and led is not None
                idx = int(truth["object_index"])
                self.matched[rec.object_id] = idx
                placed = self.plant.placed[idx]
                self.shifts[rec.object_id] = (pat.belt_travel_mm - placed.d_mm) - rec.frame.travel(
                    rec.pattern.s_mm
                )
                bundle: Any = render_capture(
                    self.plant, self.rig, pat, led, relief, idx, self.seed, rec.recipe
                )
                bundle = dataclasses.replace(
                    bundle,
                    meta=BundleMeta(
                        object_id=rec.object_id,
                        recipe=rec.recipe,
                        counts_per_mm=self.cell.belt.encoder_counts_per_mm,
                        s0_counts=rec.s0_counts,
                        pattern_counts=rec.pattern.counts,
                        led_counts=rec.led.counts,
                        pattern_t_s=rec.pattern.t_s,
                        led_t_s=rec.led.t_s,
                        velocity_mm_s=rec.belt_velocity_mm_s,
                        camera_count=bundle.meta.camera_count,
                        relief_counts=rec.relief.counts,
                        relief_t_s=rec.relief.t_s,
                    ),
                )
                if self.mono_cams:
                    bundle = dataclasses.replace(
                        bundle,
                        led=_grey_of(bundle.led, self.mono_cams),
                        relief=_grey_of(bundle.relief, self.mono_cams),
                    )
                t0 = time.perf_counter()
                insp = self.pipeline.inspect(bundle)
                self.wall_ms.append((time.perf_counter() - t0) * 1000.0)
            self._pending.append((now_s + self.latency_s, insp))

    def poll(self) -> list[ObjectInspection]:
        out = []
        while self._pending and self._pending[0][0] <= self.now_s + 1e-9:
            out.append(self._pending.popleft()[1])
        return out


class CameraLink:
    """Captures from the cell -> the vision side (oracle or pipeline), and back."""

    def __init__(self, vision: OracleVision | PipelineVision) -> None:
        self.vision = vision
        self.captures = 0
        self.delivered: list[ObjectInspection] = []

    def on_capture(self, rec: CaptureRecord) -> None:
        self.captures += 1
        self.vision.submit(rec, self.vision.now_s)

    def poll(self) -> list[ObjectInspection]:
        out = self.vision.poll()
        self.delivered.extend(out)
        return out


class LockstepRun:
    """One lockstep production run; :meth:`run` returns the report."""

    def __init__(
        self,
        cell: CellConfig,
        recipe: Recipe,
        objects: int,
        seed: int,
        out: Path,
        *,
        vision: str = "oracle",
        policy: str | None = None,
        gap_mm: tuple[float, float] = (60.0, 200.0),
        progress: Callable[[float], None] | None = None,
        write_files: bool = True,
        on_commit: Callable[[Sequence[Record]], None] | None = None,
    ) -> None:
        if policy is not None:
            recipe = dataclasses.replace(
                recipe,
                scheduling=dataclasses.replace(recipe.scheduling, policy=SchedulingPolicy(policy)),
            )
        self.cell = cell
        self.recipe = recipe
        self.seed = seed
        self.out = out
        self.vision = vision
        self.progress = progress
        self.write_files = write_files
        self.period_ns = cell.cycle.period_us * 1000
        rng = np.random.default_rng(seed)
        ps = recipe.product_size
        product = ProductRange(ps.length_mm, ps.width_mm, ps.height_mm)
        self.specs = generate_objects(rng, objects, product, DefectMix(), gap_mm)
        self.clock = VirtualClock()
        self.buses = LockstepBuses(cell, self.clock.now_ns)
        """One lockstep hub per bus of the cell."""
        self.hub = self.buses.hubs[0]
        out.mkdir(parents=True, exist_ok=True)
        self.trace = TraceRecorder(out / "trace.log") if write_files else None
        self.plant = SimPlant(
            cell, self.buses.plant, objects=self.specs, boot_delay_ns=BOOT_DELAY_NS
        )
        self.master = CellMaster(cell, self.buses.master, trace=self.trace)
        self.oracle: OracleVision | PipelineVision
        if vision == "pipeline":
            self.oracle = PipelineVision(self.plant, recipe, cell, seed)
        else:
            self.oracle = OracleVision(
                self.plant,
                self._recipe_named,
                cell.layout.camera_x_mm + recipe.cameras.trigger_offset_mm,
            )
        self.link = CameraLink(self.oracle)
        self.plan_probe = PlanProbe()
        self.planner = InlinePlanService(self.plan_probe)
        self.ctrl = CellController(cell, recipe, self.link, self.planner, self.link.on_capture)
        self.plan_probe.object_of = self._planning_for
        self.plan_probe.now_s = lambda: self.time_s(self.clock.now_ns())
        self.operator = Operator(lambda: self.ctrl)
        self.log = CycleLog()
        """The first station's tool, jet and spindle, every cycle."""
        self.station_logs = [self.log] + [CycleLog() for _ in self.plant.stations[1:]]
        """The same for every station (the first is :attr:`log`)."""
        self.events: list[CellEvent] = []
        self.treatments: dict[tuple[int, int], TreatmentTrace] = {}
        self.tracking: dict[tuple[int, int], np.ndarray] = {}
        """Tracking error (mm) of each scored treatment, one per commanded setpoint."""
        self.exec_us: list[float] = []
        self.execute_scans = 0
        """Scans in Execute (WAIT, APPROACH, PROCESS, NEXT)."""
        self.station_scans: list[list[int]] = [[0, 0] for _ in self.ctrl.station_activity()]
        """Per station: Execute scans with a defect being approached or treated, and
        with a treatment running."""
        self.first_scan_s: float | None = None
        self.writer: RecordWriter | None = None
        self.bridge: RecordsBridge | None = None
        self._inspections_fed = 0
        if write_files:
            db = out / "production.sqlite"
            for suffix in ("", "-wal", "-shm"):
                Path(str(db) + suffix).unlink(missing_ok=True)
            self.writer = RecordWriter(
                db, recipe=recipe.name, synchronous="NORMAL", on_commit=on_commit
            )
            self.bridge = RecordsBridge(self.writer.put)
        self.sched = Scheduler(
            SchedulerConfig(
                base_tick_us=cell.cycle.period_us,
                spin_us=0,
                watchdog_sensitivity=cell.cycle.watchdog_sensitivity,
                fifo_priority=None,
                mlockall=False,
                gc_policy="default",
                switch_interval_us=0,
            ),
            self.clock,
        )
        self.scan = Scan(
            cell,
            self.master,
            self.ctrl,
            faults=self.sched.drain_faults,
            before_update=self._before_update,
        )
        self.sched.add_task(
            TaskSpec("plant", cell.cycle.period_us, PLANT_PRIORITY, self._plant_task)
        )
        self.sched.add_task(TaskSpec("scan", cell.cycle.period_us, SCAN_PRIORITY, self._scan_task))
        self.sched.add_task(
            TaskSpec(
                "housekeeping",
                cell.cycle.housekeeping_period_us,
                HOUSEKEEPING_PRIORITY,
                self._housekeeping,
            )
        )
        self.time_limit_s: float | None = None
        """End the run after this much simulated time (default: from the objects)."""
        self.after_plant_step: list[Callable[[], None]] = []
        """Called after every plant step (tests watch the truth with these)."""
        self._t0_ns = 0
        self._last_d = self.plant.placed[-1].d_mm if self.plant.placed else 0.0
        self._done = False
        self._gc_controlled = False

    def _recipe_named(self, name: str) -> Recipe:
        return self.ctrl.recipes.get(name, self.recipe)

    def _planning_for(self) -> tuple[int, int] | None:
        """(object id, defect id) of the approach being planned now."""
        task = self.ctrl.approach.active
        return None if task is None else task.key

    # ------------------------------------------------------------------ tasks

    def time_s(self, now_ns: int) -> float:
        """Seconds of the run at virtual time ``now_ns`` (0 at the start of production)."""
        return (now_ns - self._t0_ns) / NS_PER_S

    def _plant_task(self, ctx: TaskContext) -> None:
        p = self.plant
        now_ns = ctx.now_ns
        p.step(now_ns)
        t = (now_ns - self._t0_ns) / NS_PER_S
        self.log.append(t, p.travel_mm, p.tool_position_m(), p.water_jet, p.spindle)
        logs = self.station_logs
        for k in range(1, len(logs)):
            jet, spindle = p.station_heads(k)
            logs[k].append(t, p.travel_mm, p.station_tool_m(k), jet, spindle)
        if self.after_plant_step:
            for hook in self.after_plant_step:
                hook()

    def _scan_task(self, ctx: TaskContext) -> None:
        t0 = time.perf_counter()
        inp = self.scan(ctx.now_ns)
        self._probe(inp.t_s)
        self.exec_us.append((time.perf_counter() - t0) * 1e6)
        if self.first_scan_s is None:
            self.first_scan_s = inp.t_s

    def _before_update(self, inp: CellInputs) -> None:
        """Between the scan's inputs and the cell's update: the oracle's clock, the
        operator's commands."""
        self.oracle.now_s = inp.t_s
        self.operator.scan()

    def _probe(self, t_s: float) -> None:
        c = self.ctrl
        if c.sm.state in EXECUTE:
            self.execute_scans += 1
            for k, (busy, treating) in enumerate(c.station_activity()):
                use = self.station_scans[k]
                use[0] += busy
                use[1] += treating
        for k in range(len(c.stations)):
            task = c.station_treatment(k)
            if task is not None:
                self._probe_station(t_s, k, task)

    def _probe_station(self, t_s: float, station: int, task: DefectTask) -> None:
        c = self.ctrl
        key = task.key
        trace = self.treatments.get(key)
        if trace is None or trace.station != station:
            # (a treatment an upstream station left when its window ended is done
            # again downstream: the one scored is the last)
            g = task.goal
            kind = "water_jet" if g.treatment is Treatment.WATER_JET else "mill"
            trace = TreatmentTrace(
                task.object_id,
                g.defect_id,
                kind,
                g.surface_mm,
                g.approach_dir,
                g.radius_mm,
                g.defect_class,
                t_s,
                station=station,
            )
            self.treatments[key] = trace
        pos = c.stations[station].gen.position
        pred = c.belt.predicted()
        cmd_b = task.frame.to_belt(pos, pred)
        surf = task.goal.surface_mm
        trace.cmd_t.append(t_s)
        trace.cmd_offset.append((cmd_b[0] - surf[0], cmd_b[1] - surf[1], cmd_b[2] - surf[2]))

    def _housekeeping(self, ctx: TaskContext) -> None:
        self.oracle.process(self.time_s(ctx.now_ns))
        self._drain_events()
        if self._gc_controlled:
            if self.trace is not None:
                # the trace's pending frames die here rather than go through the collection
                self.trace.spill()
            rtsetup.collect_garbage(0)

    def _drain_events(self) -> None:
        evs = list(self.ctrl.events)
        self.ctrl.events.clear()
        for ev in evs:
            if ev.kind == EventKind.DEFECT_TREATED:
                tr = self.treatments.get((ev.object_id, ev.defect_id))
                if tr is not None:
                    tr.t_end = ev.t_s
        self.events.extend(evs)
        if self.bridge is not None:
            delivered = self.link.delivered
            for i in range(self._inspections_fed, len(delivered)):
                self.bridge.inspection(delivered[i])
            self._inspections_fed = len(delivered)
            self.bridge.feed(evs)

    # ------------------------------------------------------------------ run

    def wait(self, seconds: float) -> None:
        """Let the plant run on for ``seconds`` of virtual time, the scheduler still."""
        steps = max(1, math.ceil(seconds * NS_PER_S / self.period_ns))
        for _ in range(steps):
            self.clock.advance(self.period_ns)
            self.plant.step(self.clock.now_ns())

    def run(self) -> RunResult:
        """The production run, with the daemon's garbage-collection policy: start-up
        objects frozen, automatic collection off, a young-generation collection in
        each housekeeping cycle (:class:`controller.runtime.rtsetup.ProcessRt`)."""
        gc_rt = rtsetup.ProcessRt()
        gc_rt.apply(mlockall=False, gc_policy="freeze_disable", switch_interval_us=0)
        self._gc_controlled = True
        try:
            return self._run()
        finally:
            self._gc_controlled = False
            gc_rt.restore()

    def _run(self) -> RunResult:
        wall0 = time.perf_counter()
        # The controller of the run, also when a test put another in its place.
        self.scan.ctrl = self.ctrl
        self.plant.step(0)
        report_start = self.master.start_up(self.clock.now_ns, self.wait)
        startup_s = (self.clock.now_ns() - BOOT_DELAY_NS) / NS_PER_S
        self._t0_ns = self.clock.now_ns()
        if self.trace is not None:
            self.trace.tally_from(self._t0_ns)
        self.scan.t0_ns = self._t0_ns
        self.oracle.t0_ns = self._t0_ns
        lay = self.cell.layout
        v = self.recipe.belt.speed_mm_s
        end_travel = (
            self._last_d + lay.window_end_x_mm + TAIL_MM + self.recipe.product_size.length_mm[1]
        )
        max_s = MAX_SIM_S_PER_OBJECT * max(1, len(self.specs)) + 10.0
        if self.time_limit_s is not None:
            max_s = self.time_limit_s
        last_frac = -1.0
        ticks = 0
        plant, clock, t0_ns = self.plant, self.clock, self._t0_ns
        while True:
            self.sched.step()
            ticks += 1
            travel = plant.travel_mm
            t_now = (clock.now_ns() - t0_ns) / NS_PER_S
            if travel >= end_travel or t_now > max_s:
                break
            sm = self.ctrl.sm
            if sm.state in STUCK_STATES and t_now - sm.entered_t_s > STUCK_STOP_S:
                break  # the belt has stopped in a fault: nothing more will happen
            if self.progress is not None and ticks % 250 == 0:
                frac = min(1.0, travel / end_travel)
                if frac - last_frac >= 0.01:
                    self.progress(frac)
                    last_frac = frac
        self._drain_events()
        if self.progress is not None:
            self.progress(1.0)
        sim_s = self.time_s(self.clock.now_ns())
        if self.trace is not None:
            self.trace.close()
        if self.writer is not None:
            self.writer.flush(10.0)
            self.writer.close(10.0)
        report = self._report(
            sim_s, time.perf_counter() - wall0, startup_s, v, report_start.warnings
        )
        sha = ""
        if self.write_files:
            sha = hashlib.sha256((self.out / "trace.log").read_bytes()).hexdigest()
            write_run_data(self, self.out / RUN_DATA)
        trans = [f"{t.cycle} {t.source}->{t.target} {t.reason}" for t in self.ctrl.transitions]
        return RunResult(report, sha, trans)

    # ------------------------------------------------------------------ scoring

    def _report(
        self, sim_s: float, wall_s: float, startup_s: float, v: float, warnings: tuple[str, ...]
    ) -> dict[str, Any]:
        cell, plant = self.cell, self.plant
        beam = cell.layout.light_barrier_height_mm
        trues = [TrueObject(p.spec, -p.d_mm, beam) for p in plant.placed]
        # Objects that went all the way through the window.
        end_x = cell.layout.window_end_x_mm
        passed = [
            i for i, p in enumerate(plant.placed) if plant.belt_travel_mm - p.d_mm > end_x + 50.0
        ]
        matched = self.oracle.matched  # controller object id -> plant index
        shifts = self._frame_shifts()
        rcp = self.recipe
        tol = rcp.treatment.tolerance_mm
        reach = rcp.treatment.water_jet.pitch_mm / 2.0 + tol
        min_d = rcp.vision.min_defect_diameter_mm

        # Per true defect: treatable? detected? treated? removed?
        true_treatable = 0
        detected = 0
        removed = 0
        treated_true: set[tuple[int, int]] = set()
        false_treatments = 0
        errors: list[np.ndarray] = []
        station_errors: list[list[np.ndarray]] = [[] for _ in self.station_logs]
        removed_keys: set[tuple[int, int]] = set()
        for key, tr in self.treatments.items():
            oid = key[0]
            pidx = matched.get(oid)
            if pidx is None:
                false_treatments += 1
                continue
            obj = trues[pidx]
            surf_true = np.asarray(tr.surface_b) - np.array([shifts.get(oid, 0.0), 0.0, 0.0])
            k, _dist = match_true_defect(obj, surf_true, tr.radius_mm + 3.0)
            if k < 0:
                false_treatments += 1
                continue
            dfc, p, _n = obj.spec.defects_in_b(beam)[k]
            if rcp.treatment_of(dfc.defect_class) is Treatment.IGNORE:
                false_treatments += 1
                continue
            treated_true.add((pidx, k))
            t_end = tr.t_end if math.isfinite(tr.t_end) else sim_s
            log = self.station_logs[tr.station]
            ts = log.t_s[: log.n]
            sel_window = (ts >= tr.t_start - 0.01) & (ts <= t_end + 0.02)
            if tr.kind == "water_jet":
                sel = sel_window & log.jet[: log.n]
                ok = jet_removed(obj, p, dfc.radius_mm, log, sel, reach)
            else:
                sel = sel_window & log.spindle[: log.n]
                ok = mill_removed(
                    obj, p, np.asarray(tr.approach), rcp.treatment.mill.depth_mm, tol, log, sel
                )
            if ok:
                removed_keys.add((pidx, k))
            # Tracking error while treating (offsets are relative to the goal's surface point).
            e = tracking_errors(obj, _as_treated(tr), p, log, 2 * cell.cycle.period_us / 1e6)
            errors.append(e)
            station_errors[tr.station].append(e)
            self.tracking[key] = e
        # Which true defects a reported goal points at (within its radius + 3 mm).
        seen: set[tuple[int, int]] = set()
        for insp in self.link.delivered:
            pidx = matched.get(insp.object_id)
            if pidx is None:
                continue
            for g in insp.goals:
                surf_true = np.asarray(g.surface_mm) - np.array(
                    [shifts.get(insp.object_id, 0.0), 0.0, 0.0]
                )
                k, _d = match_true_defect(trues[pidx], surf_true, g.radius_mm + 3.0)
                if k >= 0:
                    seen.add((pidx, k))
        for i in passed:
            obj = trues[i]
            for k, (dfc, _p, _n) in enumerate(obj.spec.defects_in_b(beam)):
                if 2 * dfc.radius_mm < min_d:
                    continue
                if rcp.treatment_of(dfc.defect_class) is Treatment.IGNORE:
                    continue
                true_treatable += 1
                if (i, k) in seen:
                    detected += 1
                if (i, k) in removed_keys:
                    removed += 1
        # What left the line: objects past the gate (or the window's end where the cell
        # has none) that it did not push off, with a true defect of a treated class
        # (of the recipe's minimum size) that was not removed.
        gate_x = cell.layout.diverter_x_mm
        left_x = gate_x if gate_x is not None else end_x + 50.0
        diverted_true = set(plant.diverted)
        shipped = [
            i
            for i in range(len(plant.placed))
            if plant.object_centre_m(i)[0] > left_x and i not in diverted_true
        ]
        shipped_defective: list[int] = []
        for i in shipped:
            for k, (dfc, _p, _n) in enumerate(trues[i].spec.defects_in_b(beam)):
                if 2 * dfc.radius_mm < min_d:
                    continue
                if rcp.treatment_of(dfc.defect_class) is Treatment.IGNORE:
                    continue
                if (i, k) not in removed_keys:
                    shipped_defective.append(i)
                    break
        diverted_by: dict[str, int] = {}
        for ev in self.events:
            if ev.kind == EventKind.DIVERTED:
                for why in str(ev.text).split(", "):
                    code = DIVERT_CODES.get(why, why)
                    diverted_by[code] = diverted_by.get(code, 0) + 1
        missed_reasons: dict[str, int] = {}
        missed = 0
        infeasible = 0
        for ev in self.events:
            if ev.kind == EventKind.DEFECT_MISSED:
                missed += 1
                reason = str(ev.reason)
                missed_reasons[reason] = missed_reasons.get(reason, 0) + 1
                if ev.reason in UNTREATABLE:
                    infeasible += 1
        feasible = max(true_treatable - infeasible, 0)
        all_err = np.concatenate(errors) if errors else np.zeros(0)
        tasks_stats: Any = self.sched.stats().get("tasks", {})
        scan_stats: Any = tasks_stats.get("scan", {})
        exec_arr = np.asarray(self.exec_us) if self.exec_us else np.zeros(1)
        c = self.ctrl.counters
        bus_loads = self._bus_loads()
        bus_bits = max((v for v in bus_loads.values() if v is not None), default=None)
        report: dict[str, Any] = {
            "seed": self.seed,
            "recipe": rcp.name,
            "policy": rcp.scheduling.policy.value,
            "vision": self.vision,
            "objects": c["objects"],
            "objects_generated": len(self.specs),
            "objects_uninspected": c["uninspected"],
            # Sorting: objects the cell decided to divert, and those sim_hw's gate
            # really pushed off (truth).
            "objects_diverted": {
                "decided": c["diverted"],
                "truth": len(self.plant.diverted),
                "by_reason": dict(sorted(diverted_by.items())),
            },
            "objects_shipped": len(shipped),
            "objects_shipped_defective": len(shipped_defective),
            "shipped_defective_objects": shipped_defective[:20],
            "treatable_removed_pct": round(100.0 * removed / true_treatable, 3)
            if true_treatable
            else None,
            "stations": self._station_report(station_errors),
            "defects": {
                "true": true_treatable,
                "detected": detected,
                "treated": c["treated"],
                "removed": removed,
                "missed": missed,
                "missed_reasons": dict(sorted(missed_reasons.items())),
                "false_treatments": false_treatments,
                "ignored": c["ignored"],
                "feasible": feasible,
                "removed_of_feasible_pct": round(100.0 * removed / feasible, 3)
                if feasible
                else None,
                "removed_of_treated_pct": round(100.0 * removed / c["treated"], 3)
                if c["treated"]
                else None,
            },
            # Scans the generator had no Ruckig trajectory, and setpoints it clamped to
            # the software limits (both 0 in a healthy run).
            "motion": {
                "trajectory_errors": c["trajectory_errors"],
                "setpoints_clamped": c["setpoints_clamped"],
            },
            "tracking_error_mm": {
                "samples": int(all_err.size),
                "rms": _r(float(np.sqrt(np.mean(all_err**2)))) if all_err.size else None,
                "p99": _r(float(np.percentile(all_err, 99))) if all_err.size else None,
                "max": _r(float(all_err.max())) if all_err.size else None,
            },
            "cycle": {
                "period_us": cell.cycle.period_us,
                "cycles": int(scan_stats.get("cycles", 0)) if isinstance(scan_stats, dict) else 0,
                "lateness_us": {
                    "p99": 0.0,
                    "max": 0.0,
                    "note": "virtual clock: lockstep cycles are never late",
                },
                "exec_us": {
                    "p50": _r(float(np.percentile(exec_arr, 50))),
                    "p99": _r(float(np.percentile(exec_arr, 99))),
                    "max": _r(float(exec_arr.max())),
                    "note": "wall time of the scan body (read, update, write) in lockstep",
                },
                "overruns": int(scan_stats.get("overruns", 0))
                if isinstance(scan_stats, dict)
                else 0,
                "lost": int(scan_stats.get("lost_cycles", 0))
                if isinstance(scan_stats, dict)
                else 0,
            },
            "bus_load_pct": bus_bits,
            "bus_load_pct_per_bus": bus_loads,
            "vision_latency_ms": {
                "mode": self.vision,
                "virtual_ms": self.oracle.latency_s * 1000.0,
                **(
                    {"wall": _pcts(self.oracle.wall_ms)}
                    if isinstance(self.oracle, PipelineVision)
                    else {}
                ),
            },
            "plan_ms": _pcts(list(self.ctrl.plan_ms)),
            "belt_speed_mm_s": v,
            "belt": self._belt_report(v),
            "startup_s": _r(startup_s),
            "startup_warnings": list(warnings),
            "state_transitions": len(self.ctrl.transitions),
            "faults": [str(f) for f in itertools.islice(self.ctrl.faults, 20)],
            "final_state": str(self.ctrl.sm.state),
            "sim_duration_s": _r(sim_s),
            "wall_s": _r(wall_s),
            "realtime_factor": _r(sim_s / wall_s) if wall_s > 0 else None,
            "compiled": native.status().active,
            "records": self.bridge.records if self.bridge else 0,
        }
        return report

    def _belt_report(self, v: float) -> dict[str, Any]:
        """The belt over the production (first to last object through the light
        barrier): its mean speed, objects per minute, and what the adaptive belt speed
        did (``belt.adaptive``)."""
        trig = [ev for ev in self.events if ev.kind == EventKind.TRIGGERED]
        pol = self.ctrl.belt_policy
        out: dict[str, Any] = {
            "adaptive": pol is not None,
            "setpoint_mm_s": v,
            "slowest_target_mm_s": pol.slowest_mm_s if pol is not None else v,
            "speed_changes": self.ctrl.counters["belt_speed_changes"],
            "mean_mm_s": None,
            "objects_per_min": None,
        }
        if len(trig) >= 2 and trig[-1].t_s > trig[0].t_s:
            dt = trig[-1].t_s - trig[0].t_s
            out["mean_mm_s"] = _r((trig[-1].s_mm - trig[0].s_mm) / dt)
            out["objects_per_min"] = _r(60.0 * (len(trig) - 1) / dt)
        return out

    def _station_report(self, errors: list[list[np.ndarray]]) -> list[dict[str, Any]]:
        """Per station: its name, the share of the Execute time it was busy
        (approaching or treating a defect) and treating, what it treated, and its
        tracking error while treating (mm)."""
        n = max(self.execute_scans, 1)
        out = []
        for name, use, treated, errs in zip(
            self.ctrl.station_names(),
            self.station_scans,
            self.ctrl.station_treated(),
            errors,
            strict=True,
        ):
            e = np.concatenate(errs) if errs else np.zeros(0)
            out.append(
                {
                    "name": name,
                    "busy_pct": round(100.0 * use[0] / n, 2),
                    "treating_pct": round(100.0 * use[1] / n, 2),
                    "treated": treated,
                    "tracking_rms_mm": _r(float(np.sqrt(np.mean(e**2)))) if e.size else None,
                    "tracking_max_mm": _r(float(e.max())) if e.size else None,
                }
            )
        return out

    def _frame_shifts(self) -> dict[int, float]:
        """Per controller object id: controller belt frame minus true belt frame (X, mm)."""
        return dict(self.oracle.shifts)

    def _bus_loads(self) -> dict[str, float | None]:
        """Worst-case load (%, with full bit stuffing) of each bus, by its name, over the
        cyclic phase of the trace, tallied by the trace recorder as it wrote the frames
        (``bus_load_pct`` is the highest)."""
        if self.trace is None:
            return {}
        buses = self.cell.all_buses
        loads: dict[str, float | None] = {}
        for b, channel in zip(buses, self.master.link.trace_channels, strict=True):
            load = self.trace.tally(channel).load_pct(b.bitrate)
            loads[bus_label(b)] = None if load is None else _r(load)
        return loads


def _as_treated(tr: TreatmentTrace) -> Any:
    from harness.scoring import Treated

    t = Treated(
        tr.object_id, tr.defect_id, tr.kind, tr.surface_b, tr.surface_b, tr.approach, tr.radius_mm
    )
    t.cmd_t = tr.cmd_t
    t.cmd_offset = tr.cmd_offset
    return t


def _r(x: float) -> float:
    return round(x, 4)


def _pcts(values: list[float]) -> dict[str, Any]:
    if not values:
        return {"count": 0}
    a = np.asarray(values)
    return {
        "count": int(a.size),
        "p50": _r(float(np.percentile(a, 50))),
        "p99": _r(float(np.percentile(a, 99))),
        "max": _r(float(a.max())),
    }


# ------------------------------------------------------------ what the report reads


def write_run_data(run: LockstepRun, path: Path) -> None:
    """What the run's report (:mod:`harness.report`) needs beyond the records and the
    trace, in a file of its own (the trace stays what the bus carried):

    * ``t0_trace_s``: the trace time of run time 0 (start of production);
    * ``cell``: what decodes the trace (node ids, counts per mm, offsets, output bits)
      and the layout, :func:`harness.report.cell_params`;
    * ``target_mm``: the tracking target (the recipe's ``treatment.tolerance_mm``);
    * ``transitions``: every state change with its run time (the records stamp wall
      time, at the housekeeping that wrote them);
    * ``tracking``: per scored treatment, run times and tracking error (mm) against
      sim_hw's true defect (the samples the report's ``tracking_error_mm`` sums up);
    * ``scan_work_us``: wall-clock work of each scan body, from ``scan_first_s`` on, one
      per period;
    * ``plan``: the kept plan (:class:`PlanProbe`) with its obstacle voxels;
    * ``outlines``: per object, its outline from above as its inspection gave it.
    """
    delay = 2 * run.cell.cycle.period_us / 1e6
    tracking = []
    for (oid, did), err in sorted(run.tracking.items()):
        tr = run.treatments[(oid, did)]
        t = (np.asarray(tr.cmd_t) + delay)[: err.size]
        tracking.append(
            {
                "object_id": oid,
                "defect_id": did,
                "kind": tr.kind,
                "t_s": [round(float(x), 4) for x in t],
                "error_mm": [round(float(x), 4) for x in err],
            }
        )
    transitions = []
    for ev in run.events:
        if ev.kind == EventKind.TRANSITION:
            arrow, _, reason = ev.text.partition(": ")
            src, _, dst = arrow.partition(" -> ")
            transitions.append([round(ev.t_s, 4), src, dst, reason])
    data: dict[str, Any] = {
        "format": RUN_DATA_FORMAT,
        "t0_trace_s": run._t0_ns / NS_PER_S,
        "period_us": run.cell.cycle.period_us,
        "cell": cell_params(run.cell),
        "recipe": run.recipe.name,
        "target_mm": run.recipe.treatment.tolerance_mm,
        "transitions": transitions,
        "tracking": tracking,
        "scan_first_s": run.first_scan_s,
        "scan_work_us": [round(x, 1) for x in run.exec_us],
        "plan": _plan_data(run),
        "outlines": _outlines(run),
    }
    path.write_text(json.dumps(data, separators=(",", ":")) + "\n")


def _outlines(run: LockstepRun) -> dict[str, list[list[float]]]:
    """Per object id: the outline from above (convex hull in x, y of B, mm) of the
    surface its inspection gave the cell, the one the planner took as its obstacle."""
    from scipy.spatial import ConvexHull, QhullError

    out: dict[str, list[list[float]]] = {}
    for insp in run.link.delivered:
        pts = insp.surface_mm
        if pts is None or len(pts) < 3:
            continue
        xy = np.asarray(pts, dtype=np.float64)[:, :2]
        try:
            hull = xy[ConvexHull(xy).vertices]
        except (QhullError, ValueError):
            continue
        out[str(insp.object_id)] = [[round(float(x), 1), round(float(y), 1)] for x, y in hull]
    return out


def _plan_data(run: LockstepRun) -> dict[str, Any] | None:
    """The kept plan and the voxels its planner saw
    (:func:`~controller.cell.planner_service.plan_workspace`)."""
    kept = run.plan_probe.kept
    if kept is None:
        return None
    req, res, key, t_s = kept
    from controller.cell.planner_service import plan_workspace

    ws = plan_workspace(req)
    belt = ws.names.index("belt")
    objects = ws.occupied & (ws.owner != belt)
    return {
        "object_id": None if key is None else key[0],
        "defect_id": None if key is None else key[1],
        "t_s": round(t_s, 4),
        "method": res.method,
        "start_b": list(req.start_b),
        "goal_b": list(req.final_b if req.final_b is not None else req.goal_b),
        "corners_b": [list(c) for c in res.corners],
        "cell_mm": ws.cell_mm,
        "inflation_mm": ws.inflation_mm,
        "origin_mm": ws.origin_mm.tolist(),
        "shape": list(ws.shape),
        "solid": np.argwhere(ws.raw & objects).tolist(),
        "inflated": np.argwhere(objects & ~ws.raw).tolist(),
    }


# ---------------------------------------------------------------------- CLI


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cell", default="config/cell.yaml", help="cell file")
    parser.add_argument("--recipe", default="config/recipes/potato.yaml", help="recipe file")
    parser.add_argument("--objects", type=int, default=20, help="objects on the belt")
    parser.add_argument("--seed", type=int, default=1, help="seed of the plant")
    parser.add_argument("--out", default="runs/sim", help="output folder")
    parser.add_argument(
        "--vision",
        choices=("pipeline", "oracle"),
        default="pipeline",
        help="goals from the vision pipeline on rendered images (default), or sim_hw's"
        " ground truth through the same interface (oracle; the report names it)",
    )
    parser.add_argument(
        "--policy",
        choices=("edf", "fifo", "tour", "both", "all"),
        default=None,
        help="defect selection of every station; both: edf and fifo, all: edf, fifo, tour",
    )
    parser.add_argument(
        "--gap-mm", type=float, nargs=2, default=(60.0, 200.0), metavar=("MIN", "MAX")
    )
    parser.add_argument(
        "--no-plots", action="store_true", help="skip the plots and report.html (see report)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _bar(label: str) -> Callable[[float], None]:
    def show(frac: float) -> None:
        width = 40
        filled = int(width * frac)
        sys.stderr.write(f"\r{label} [{'#' * filled}{'.' * (width - filled)}] {frac * 100:5.1f}%")
        if frac >= 1.0:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return show


def run(args: argparse.Namespace) -> int:
    try:
        cell = load_cell(args.cell)
        recipe = load_recipe(args.recipe)
        check_against_cell(recipe, cell)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    out = Path(args.out)
    policies = {"both": ["edf", "fifo"], "all": ["edf", "fifo", "tour"]}.get(
        args.policy, [args.policy]
    )
    reports = {}
    main: RunResult | None = None
    main_run: LockstepRun | None = None
    for i, pol in enumerate(policies):
        sub = out if i == 0 else out / f"policy_{pol}"
        try:
            lr = LockstepRun(
                cell,
                recipe,
                args.objects,
                args.seed,
                sub,
                vision=args.vision,
                policy=pol,
                gap_mm=tuple(args.gap_mm),
                progress=None
                if args.quiet
                else _bar(f"simulate {pol or recipe.scheduling.policy.value}"),
            )
            res = lr.run()
        except StartupError as exc:
            print(f"start-up failed: {exc}", file=sys.stderr)
            return 1
        except Exception as exc:  # e.g. a model file whose checksum differs: say so, cleanly
            print(f"simulate: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 2
        reports[pol or recipe.scheduling.policy.value] = res.report
        if i == 0:
            main, main_run = res, lr
    assert main is not None and main_run is not None
    report = main.report
    if len(reports) > 1:
        report["policy_comparison"] = {
            k: {
                "removed": r["defects"]["removed"],
                "treated": r["defects"]["treated"],
                "missed": r["defects"]["missed"],
            }
            for k, r in reports.items()
        }
    report["trace_sha256"] = main.trace_sha256
    if not args.no_plots:
        report["plots"] = [*PLOTS, HTML]
    (out / "report.json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    if not args.no_plots:
        try:
            write_report(out)
        except ReportError as exc:
            print(f"simulate: report: {exc}", file=sys.stderr)
            return 2
    print(json.dumps(report, indent=2, sort_keys=True))
    return 0
