"""``controller run``: the cell controller daemon on the machine controller (real time).

Start-up: load and validate the cell file and the recipe (the classifier model is
loaded, see :func:`~controller.configuration.recipe.check_against_cell`), take the
one-instance lock (:class:`InstanceLock`: a second ``controller run`` exits 2 with
"another controller holds LOCKFILE (pid N)" before it touches anything), check
everything else that needs no bus (:func:`preflight`: the socket group and folder,
the metrics port, the records database), open the production records (objects a
previous run left in flight become ``interrupted``), and only then open the bus,
bring every node up (CANopen start-up by SDO) and start the cyclic scheduler with
two tasks:

* ``scan`` (the cycle period, highest priority, its own real-time thread):
  ``master.read`` -> cell logic -> ``master.write``; nothing else.
* ``housekeeping`` (``cycle.housekeeping_period_us``): cell events -> records,
  the camera link, control-socket commands, the status snapshot, the systemd
  watchdog (pinged only while the scheduler is healthy), garbage collection.

The cell comes up STOPPED (drives disabled, belt still) and nothing moves until an
operator's Reset and Start (``cellctl``, or the I/O module's push buttons).

SIGTERM or SIGINT is a controlled stop: the cell goes to STOPPING (jet and spindle
off, axes brake to rest), then STOPPED (drives disabled, belt stopped); the master
disarms every node's heartbeat consumer and puts the nodes pre-operational, the
records are flushed and the process exits 0, within about 1 s. The systemd unit is in
``docs/systemd/cell-controller.service``.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import fcntl
import logging
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

from controller.cell.controller import CellController
from controller.cell.fieldbus_adapter import CommandBuilder, InputAdapter
from controller.cell.planner_service import ProcessPlanService
from controller.cell.records_bridge import RecordsBridge
from controller.cell.statemachine import CellState, UnitMode, packml_state
from controller.configuration.cell import BusInterface, CellConfig, load_cell, with_bus
from controller.configuration.recipe import Recipe, check_against_cell, load_recipe
from controller.configuration.schema import ConfigError
from controller.ops.camera_link import FileCameraLink, NoVision
from controller.ops.control import (
    CellHandler,
    CommandName,
    CommandQueue,
    ControlServer,
    ControlServerError,
)
from controller.ops.logs import log_event, setup_logging
from controller.ops.metrics import LOCALHOST, MetricsServer, start_metrics
from controller.ops.notify import Notifier, WatchdogPinger, watchdog_interval_s
from controller.ops.recipe_change import load_for_change
from controller.ops.records import EventRecord, RecordsError, RecordWriter
from controller.ops.snapshot import SnapshotBox
from controller.runtime import rtsetup
from controller.runtime.clock import MonotonicClock
from controller.runtime.scheduler import Scheduler, SchedulerConfig, TaskContext, TaskSpec
from drivers.bus import BusOpenError, TraceRecorder, open_bus
from drivers.canopen.master import CellMaster, StartupError

log = logging.getLogger("controller.daemon")

NS_PER_S = 1_000_000_000
SCAN_PRIORITY = 31
HOUSEKEEPING_PRIORITY = 5
DAEMON_HISTORY = 1000
"""Faults, transitions and plan times the running cell keeps (the records keep all)."""
STOP_TIMEOUT_S = 0.9
EVENT_LOG_LEVELS: dict[str, int] = {
    "transition": logging.INFO,
    "recipe_changed": logging.INFO,
    "mode_changed": logging.INFO,
    "command": logging.INFO,
    "uninspected": logging.INFO,
    "fault": logging.WARNING,
    "cycles_lost": logging.WARNING,
    "setpoint_limited": logging.WARNING,
    "abort": logging.ERROR,
}
"""The level each cell event is logged at (others go to the records only): faults at
warning and an abort at error, so ``journalctl -p warning`` shows every cause."""
REST_STATES = frozenset({CellState.STOPPED, CellState.IDLE, CellState.ABORTED})
"""States in which the drives are disabled and nothing moves."""
EXIT_CONFIG = 2
EXIT_STARTUP = 1
LOCK_NAME = "controller.lock"
"""The lock file's name in the socket's folder when ``ops.lock_path`` is empty."""


class StartupRefusedError(RuntimeError):
    """A start-up check that needs no bus failed; the message says which (exit 2)."""


class InstanceLock:
    """An exclusive ``flock`` on a lock file, held for the life of the process.

    The file holds the holder's pid (for the message of the next one); it is never
    removed, the lock goes with the process (also on ``kill -9``).
    """

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        self._fd: int | None = fd

    @classmethod
    def acquire(cls, path: str | Path) -> InstanceLock:
        """Take the lock or raise :class:`StartupRefusedError` naming the holder's pid."""
        p = Path(path)
        try:
            if not p.parent.is_dir():
                p.parent.mkdir(parents=True, mode=0o750)
            fd = os.open(p, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise StartupRefusedError(
                f"{p}: cannot open the lock file: {exc.strerror or exc}"
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = ""
            with contextlib.suppress(OSError, ValueError):
                holder = os.pread(fd, 32, 0).decode().strip()
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                pid = f"pid {holder}" if holder.isdigit() else "pid unknown"
                raise StartupRefusedError(f"another controller holds {p} ({pid})") from None
            raise StartupRefusedError(f"{p}: cannot lock: {exc.strerror or exc}") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        return cls(p, fd)

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def socket_path_of(cell: CellConfig, args: argparse.Namespace) -> Path:
    return Path(args.socket or cell.ops.socket_path)


def lock_path_of(cell: CellConfig, args: argparse.Namespace) -> Path:
    """``ops.lock_path``, or ``controller.lock`` next to the control socket."""
    if cell.ops.lock_path:
        return Path(cell.ops.lock_path)
    return socket_path_of(cell, args).parent / LOCK_NAME


def preflight(cell: CellConfig, args: argparse.Namespace) -> None:
    """Every start-up check that needs no bus; raise :class:`StartupRefusedError`.

    The socket group exists, the socket folder exists or can be made and no
    controller listens on the socket; the metrics port is free; the records
    database can be opened (that is done by :class:`Daemon` itself, before the bus).
    The recipe's model was loaded by the configuration check.
    """
    try:
        _control_probe(cell, args).preflight()
    except ControlServerError as exc:
        raise StartupRefusedError(str(exc)) from None
    port = cell.ops.metrics_port
    if port:
        probe = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server does
            probe.bind((LOCALHOST, port))
        except OSError as exc:
            raise StartupRefusedError(
                f"ops.metrics_port = {port}: cannot listen on {LOCALHOST}:{port}:"
                f" {exc.strerror or exc}"
            ) from None
        finally:
            probe.close()


def _no_handler(command: Any) -> dict[str, Any]:
    return {"ok": False, "error": "not serving"}


def _control_probe(cell: CellConfig, args: argparse.Namespace) -> ControlServer:
    """A control server that is never started: for the checks of :func:`preflight`."""
    return ControlServer(socket_path_of(cell, args), cell.ops.socket_group, _no_handler)


class Daemon:
    """The running controller: owns the bus, the scheduler and the ops parts."""

    def __init__(self, cell: CellConfig, recipe: Recipe, args: argparse.Namespace) -> None:
        self.cell = cell
        self.recipe = recipe
        self.args = args
        self.stop_event = threading.Event()
        self.t0_ns = 0
        records_path = Path(args.records or cell.ops.records_path)
        try:
            self.writer = RecordWriter(
                records_path, recipe=recipe.name, queue_size=cell.ops.records_queue
            )
        except (RecordsError, OSError) as exc:  # before the bus is opened
            raise StartupRefusedError(f"{exc}") from None
        self.interrupted = self.writer.mark_interrupted()
        self.bridge = RecordsBridge(self.writer.put)
        try:
            self.bus = open_bus(cell.bus)
        except BaseException:
            self.writer.close(2.0)
            raise
        self.trace = TraceRecorder(args.trace, start_ns=time.monotonic_ns()) if args.trace else None
        self.master = CellMaster(cell, self.bus, trace=self.trace)
        if args.vision == "oracle" and args.camera_dir:
            self.link: FileCameraLink | NoVision = FileCameraLink(
                args.camera_dir, self._recipe_named, cell.belt.encoder_counts_per_mm
            )
        else:
            self.link = NoVision()
        self.planner = ProcessPlanService()
        self.ctrl = CellController(
            cell, recipe, self.link, self.planner, self.link.on_capture, history=DAEMON_HISTORY
        )
        self.adapter = InputAdapter(cell)
        self.builder = CommandBuilder(cell)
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
        self.sched.add_task(TaskSpec("scan", cell.cycle.period_us, SCAN_PRIORITY, self._scan))
        self.sched.add_task(
            TaskSpec(
                "housekeeping",
                cell.cycle.housekeeping_period_us,
                HOUSEKEEPING_PRIORITY,
                self._housekeeping,
            )
        )
        self.commands = CommandQueue()
        self.snapshots = SnapshotBox()
        socket_path = args.socket or cell.ops.socket_path
        self.control = ControlServer(
            socket_path,
            cell.ops.socket_group,
            CellHandler(self.commands, self.snapshots),
            request_deadline_s=cell.ops.request_deadline_s,
        )
        self.notifier = Notifier.from_env()
        self.pinger = WatchdogPinger(self.notifier, watchdog_interval_s())
        self.metrics: MetricsServer | None = None
        self.bundles = False
        self.started_mono = time.monotonic()

    def _recipe_named(self, name: str) -> Recipe:
        return self.ctrl.recipes.get(name, self.ctrl.recipe)

    # -- tasks ----------------------------------------------------------------------

    def _scan(self, ctx: TaskContext) -> None:
        img = self.master.read(ctx.now_ns)
        faults = self.sched.drain_faults()
        text = tuple(f"{f.task}: {f.kind.value}: {f.detail}" for f in faults) if faults else ()
        out = self.ctrl.update(self.adapter(img, text))
        # The time the SYNC really goes out (a late scan sends it late): the master
        # measures the encoder's travel and the belt velocity between real SYNCs.
        self.master.write(self.builder(out), time.monotonic_ns())

    def _housekeeping(self, ctx: TaskContext) -> None:
        now_s = (ctx.now_ns - self.t0_ns) / NS_PER_S
        self.link.process(now_s)
        events = []
        while self.ctrl.events:
            events.append(self.ctrl.events.popleft())
        for ev in events:
            level = EVENT_LOG_LEVELS.get(ev.kind)
            if level is not None:
                fields = dict(ev.data)
                code = fields.get("code")
                if code is not None:
                    log_event(log, level, ev.kind, code=code, text=ev.text, object=ev.object_id)
                else:
                    log_event(log, level, ev.kind, text=ev.text, object=ev.object_id)
        self.bridge.feed(events)
        for pending in iter(self.commands.poll, None):
            pending.reply(self._command(pending.command))
        self.snapshots.publish(self._snapshot())
        # The watchdog follows the scheduler's health, not a timer thread of its own.
        self.pinger.tick(time.monotonic(), self.sched.healthy())
        rtsetup.collect_garbage(0)

    def _command(self, cmd: Any) -> dict[str, Any]:
        name = cmd.name
        c = self.ctrl
        if name is CommandName.START:
            err = c.request_start()
        elif name is CommandName.STOP:
            err = c.request_stop()
        elif name is CommandName.RESET:
            err = c.request_reset()
        elif name is CommandName.CLEAR:
            err = c.request_clear()
        elif name is CommandName.HOLD:
            err = c.request_hold()
        elif name is CommandName.UNHOLD:
            err = c.request_unhold()
        elif name is CommandName.ABORT:
            err = c.request_abort("abort command (control socket)")
        elif name is CommandName.MODE:
            err = c.request_mode(UnitMode(str(cmd.mode).upper()))
        elif name is CommandName.JOG:
            err = c.request_jog(str(cmd.axis), float(cmd.mm or 0.0))
        elif name is CommandName.HOME:
            err = c.request_home()
        elif name is CommandName.BUNDLES:
            self.bundles = bool(cmd.on)
            err = ""
        elif name is CommandName.RECIPE_LOAD:
            return self._recipe_load(str(cmd.recipe))
        else:
            err = f"unknown command {name}"
        log_event(log, logging.INFO, "command", command=name.value, ok=not err, text=err)
        if err:
            return {"ok": False, "error": err}
        return {"ok": True, "state": str(self.ctrl.sm.state)}

    def _recipe_load(self, name: str) -> dict[str, Any]:
        recipe, errors = load_for_change(self.cell, name)
        if recipe is None:
            self.ctrl.note_recipe_refused(name, errors)
            log_event(log, logging.WARNING, "recipe_refused", recipe=name, errors=len(errors))
            return {"ok": False, "error": "recipe refused", "errors": errors}
        self.ctrl.request_recipe(recipe)
        log_event(log, logging.INFO, "recipe_accepted", recipe=name, applies="next object")
        return {"ok": True, "recipe": name, "applies": "from the next object"}

    def _snapshot(self) -> dict[str, Any]:
        c = self.ctrl
        stats: Any = self.sched.stats()
        scan: Any = stats.get("tasks", {}).get("scan", {})
        w = self.writer.stats()
        active = c.snapshot()
        return {
            "state": active["state"],
            "packml_state": packml_state(c.sm.state),
            "unit_mode": str(c.mode),
            "recipe": active["recipe"],
            "pending_recipe": active["pending_recipe"],
            "current_object": active["active"][0] if active["active"] else None,
            "vision": self.args.vision if self.args.camera_dir else "none",
            "faults": {
                "active": [c.fault_text] if c.fault_text else [],
                "code": c.fault_code,
                "total": c.fault_count,
            },
            "cycle": {
                "count": scan.get("cycles", 0),
                "period_us": self.cell.cycle.period_us,
                "lost": scan.get("lost_cycles", 0),
                "overruns": scan.get("overruns", 0),
                "exec_mean_us": scan.get("exec_us", {}).get("mean", 0.0),
                "exec_max_us": scan.get("exec_us", {}).get("max", 0.0),
                "lateness_mean_us": scan.get("lateness_us", {}).get("mean", 0.0),
                "lateness_max_us": scan.get("lateness_us", {}).get("max", 0.0),
                "healthy": bool(stats.get("healthy", False)),
            },
            "belt": {"v_mm_s": round(c.belt.v_mm_s, 1), "s_mm": round(c.belt.s_mm, 1)},
            "objects": {
                "triggered": c.counters["objects"],
                "uninspected": c.counters["uninspected"],
                "in_flight": len(c.objects),
                "interrupted": self.interrupted,
            },
            "defects": {
                "treated": c.counters["treated"],
                "missed": c.counters["missed"],
                "ignored": c.counters["ignored"],
            },
            "queues": {
                "records": w.pending,
                "vision": self.link.depth,
                "commands": self.commands.depth(),
            },
            "records": {"written": w.written, "dropped": w.dropped, "alarm": w.alarm},
            "bundles": self.bundles,
            "uptime_s": time.monotonic() - self.started_mono,
        }

    # -- life cycle -----------------------------------------------------------------

    def run(self) -> int:
        report = self.master.start_up(time.monotonic_ns, time.sleep)
        log_event(
            log,
            logging.INFO,
            "startup",
            nodes=len(report.nodes),
            sdo=report.sdo_transfers,
            bus_load=f"{report.bus_load.load:.0%}",
            seconds=f"{(report.finished_ns - report.started_ns) / NS_PER_S:.3f}",
        )
        for w in report.warnings:
            log_event(log, logging.WARNING, "startup_warning", text=w)
        self.t0_ns = time.monotonic_ns()
        self.adapter.t0_ns = self.t0_ns
        self.control.start()
        if self.cell.ops.metrics_port:
            self.metrics = start_metrics(self.cell.ops.metrics_port, self.snapshots.latest)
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
        self.notifier.ready("cell controller running")
        log_event(log, logging.INFO, "running", recipe=self.recipe.name)
        deadline = time.monotonic() + self.args.duration if self.args.duration else None
        while not self.stop_event.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            self.stop_event.wait(0.05)
        return self.shutdown()

    def shutdown(self) -> int:
        """Controlled stop: jet off, axes to rest, drives disabled, records flushed."""
        t0 = time.monotonic()
        self.notifier.stopping("controlled stop")
        log_event(log, logging.INFO, "stopping", state=str(self.ctrl.sm.state))
        self.ctrl.request_stop()
        while time.monotonic() - t0 < STOP_TIMEOUT_S:
            if self.ctrl.sm.state in REST_STATES:
                break
            time.sleep(0.01)
        # A few more cycles so the DISABLE commands reach the drives.
        time.sleep(5 * self.cell.cycle.period_us / 1e6)
        self.sched.stop(1.0)
        # The drives are disabled; disarm their heartbeat consumers and put the nodes
        # pre-operational, so none goes to FAULT when this process ends.
        for problem in self.master.shut_down(time.monotonic_ns, time.sleep):
            log_event(log, logging.WARNING, "shutdown_warning", text=problem)
        self.control.stop(0.5)
        if self.metrics is not None:
            self.metrics.stop()
        self.planner.close()
        self.bridge.feed(list(self.ctrl.events))
        self.ctrl.events.clear()
        self.writer.put(EventRecord(time.time(), "info", f"stopped in state {self.ctrl.sm.state}"))
        self.writer.close(2.0)
        if self.trace is not None:
            self.trace.close()
        self.bus.shutdown()
        log_event(
            log,
            logging.INFO,
            "stopped",
            state=str(self.ctrl.sm.state),
            seconds=f"{time.monotonic() - t0:.3f}",
        )
        return 0


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cell", default="config/cell.yaml", help="cell file")
    parser.add_argument("--recipe", default="config/recipes/potato.yaml", help="recipe file")
    parser.add_argument(
        "--bus-interface", choices=[b.value for b in BusInterface if b.value != "lockstep"]
    )
    parser.add_argument("--bus-channel", help="override the cell file's bus channel")
    parser.add_argument("--socket", help="control socket path (default: ops.socket_path)")
    parser.add_argument("--records", help="production records database (default: ops.records_path)")
    parser.add_argument("--trace", help="record every CAN frame to this canutils .log file")
    parser.add_argument("--vision", choices=("oracle", "none"), default="none")
    parser.add_argument("--camera-dir", help="folder the camera side delivers exposures into")
    parser.add_argument("--duration", type=float, help="stop by itself after this many seconds")
    parser.add_argument("--log-format", choices=("kv", "json"), default="kv")


def run(args: argparse.Namespace) -> int:
    setup_logging("INFO", fmt=args.log_format)
    try:
        cell = load_cell(args.cell)
        recipe = load_recipe(args.recipe)
        check_against_cell(recipe, cell)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return EXIT_CONFIG
    cell = with_bus(cell, args.bus_interface, args.bus_channel)
    # Nothing below touches the bus until every check that needs none has passed, and
    # never while another controller runs (it would reset and configure its nodes).
    try:
        # The socket folder first (with its mode and group), where the lock usually is.
        _control_probe(cell, args).prepare_directory()
    except ControlServerError as exc:
        print(f"controller: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        lock = InstanceLock.acquire(lock_path_of(cell, args))
    except StartupRefusedError as exc:
        print(f"controller: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        return _run_locked(cell, recipe, args)
    finally:
        lock.release()


def _run_locked(cell: CellConfig, recipe: Recipe, args: argparse.Namespace) -> int:
    try:
        preflight(cell, args)
        daemon = Daemon(cell, recipe, args)
    except StartupRefusedError as exc:
        print(f"controller: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except BusOpenError as exc:
        print(f"controller: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except StartupError as exc:
        print(f"controller: start-up failed: {exc}", file=sys.stderr)
        return EXIT_STARTUP

    def on_signal(signum: int, frame: object) -> None:
        daemon.stop_event.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        return daemon.run()
    except StartupError as exc:
        log_event(log, logging.ERROR, "startup_failed", text=str(exc))
        daemon.writer.close(2.0)
        daemon.bus.shutdown()
        return EXIT_STARTUP
