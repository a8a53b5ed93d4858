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
import copyreg
import dataclasses
import errno
import fcntl
import logging
import multiprocessing
import os
import signal
import socket
import sys
import threading
import time
import types
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any, Final

from controller.cell.controller import FAULT_CODES
from controller.cell.events import CellEvent, EventKind
from controller.cell.sequencer import CaptureRecord, Exposure
from controller.cell.statemachine import UnitMode
from controller.configuration.cell import BusInterface, CellConfig, load_cell, with_bus
from controller.configuration.recipe import Recipe, check_against_cell, load_recipe
from controller.configuration.schema import ConfigError
from controller.goals import ObjectInspection
from controller.hmi.child import HmiChild, HmiStartupError
from controller.hmi.child import preflight as hmi_preflight
from controller.hmi.view import CellView
from controller.ipc import RING_SLOTS
from controller.ipc import records as rec
from controller.ipc.arena import SurfaceWriter
from controller.ipc.latest import LatestReader, LatestWriter
from controller.ipc.recipe import encode_recipe
from controller.ipc.ring import RingReader, RingWriter
from controller.ops.alarms import AckError, Alarm, AlarmAction, AlarmManager, Severity
from controller.ops.camera_link import FileCameraLink
from controller.ops.control import (
    CellHandler,
    Command,
    CommandName,
    CommandQueue,
    ControlServer,
    ControlServerError,
    PendingCommand,
)
from controller.ops.logs import log_event, setup_logging
from controller.ops.metrics import LOCALHOST, MetricsServer, start_metrics
from controller.ops.mqtt import (
    PAYLOAD_SCHEMA,
    MqttConfigError,
    MqttPublisher,
    MqttSettings,
    Outbox,
    OutboxError,
    outbox_path_of,
    reconcile,
    settings_from_cell,
)
from controller.ops.notify import (
    Notifier,
    StatusLine,
    WatchdogPinger,
    cell_status,
    watchdog_interval_s,
)
from controller.ops.oee import OeeCounter
from controller.ops.recipe_change import load_for_change
from controller.ops.records import (
    EventRecord,
    ObjectReason,
    Record,
    RecordsError,
    RecordWriter,
    latest_context,
)
from controller.ops.records_bridge import RecordsBridge
from controller.ops.scan_process import AXES, MODE_CODE, ScanSpec, scan_main
from controller.ops.snapshot import SnapshotBox
from controller.ops.vision_service import (
    VisionService,
    camera_kinds,
    deadline_s,
    parse_cameras,
)
from drivers.cameras.interface import CameraError
from drivers.units import NS_PER_S

log = logging.getLogger("controller.daemon")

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
EXIT_CONFIG: Final = 2
EXIT_STARTUP: Final = 1
EXIT_SCAN_DIED: Final = 3
LOCK_NAME: Final = "controller.lock"
"""The lock file's name in the socket's folder when ``ops.lock_path`` is empty."""
OPS_PERIOD_S: Final = 0.02
"""The operations loop's period: events, commands, the status, the watchdog."""
EVENTS_PER_ROUND: Final = 512
MAX_WAITING: Final = 256
SCAN_START_S: Final = 20.0
"""Beyond the nodes' boot time, how long the scan process may take to come up."""
SCAN_STOP_S: Final = 3.0
STATUS_STALE_NS: Final = 1_000_000_000
"""A status older than this is not a healthy scan (no watchdog ping)."""
COMMAND_CODES: Final[dict[CommandName, rec.CommandCode]] = {
    CommandName.RESET: rec.CommandCode.RESET,
    CommandName.START: rec.CommandCode.START,
    CommandName.STOP: rec.CommandCode.STOP,
    CommandName.HOLD: rec.CommandCode.HOLD,
    CommandName.UNHOLD: rec.CommandCode.UNHOLD,
    CommandName.ABORT: rec.CommandCode.ABORT,
    CommandName.CLEAR: rec.CommandCode.CLEAR,
    CommandName.MODE: rec.CommandCode.SET_MODE,
    CommandName.JOG: rec.CommandCode.JOG,
    CommandName.HOME: rec.CommandCode.HOME,
    CommandName.SPEED: rec.CommandCode.SPEED,
}


def _read_only(d: dict[Any, Any]) -> types.MappingProxyType[Any, Any]:
    return types.MappingProxyType(d)


def _pickle_mapping(m: types.MappingProxyType[Any, Any]) -> tuple[Any, tuple[dict[Any, Any]]]:
    return _read_only, (dict(m),)


# The configuration's mappings are read-only views; the scan process gets its own.
copyreg.pickle(types.MappingProxyType, _pickle_mapping)


class ScanStartError(RuntimeError):
    """The scan process ended before it ran (its exit code: 1 start-up, 2 bus)."""

    def __init__(self, code: int, text: str = "") -> None:
        super().__init__(text or f"the scan process ended with exit code {code}")
        self.code = code if code in (EXIT_STARTUP, EXIT_CONFIG) else EXIT_STARTUP


@dataclass
class Blocks:
    """The shared-memory blocks between this process and the scan process; this
    process creates them and unlinks them at the end."""

    names: dict[str, str]
    commands: RingWriter
    recipes: RingWriter
    events: RingReader
    captures: RingReader
    inspections: RingWriter
    status: LatestReader
    surface: SurfaceWriter
    _status_writer: LatestWriter

    @classmethod
    def create(cls, prefix: str) -> Blocks:
        schema = rec.SCHEMA_VERSION
        names = {
            n: f"{prefix}-{n}"
            for n in ("commands", "recipes", "events", "captures", "inspections", "status")
        }
        names["surface"] = f"{prefix}-surface"

        def ring(kind: str) -> tuple[int, int]:
            return RING_SLOTS[kind]

        commands = RingWriter.create(names["commands"], *ring("commands"), schema, replace=True)
        recipes = RingWriter.create(names["recipes"], *ring("recipes"), schema, replace=True)
        events = RingReader.create(names["events"], *ring("events"), schema, replace=True)
        captures = RingReader.create(names["captures"], *ring("captures"), schema, replace=True)
        inspections = RingWriter.create(
            names["inspections"], *ring("inspections"), schema, replace=True
        )
        status_writer = LatestWriter.create(names["status"], rec.STATUS.size, schema, replace=True)
        status = LatestReader.attach(names["status"], schema)
        surface = SurfaceWriter.create(names["surface"], schema, replace=True)
        return cls(
            names, commands, recipes, events, captures, inspections, status, surface, status_writer
        )

    def close(self) -> None:
        block: Any
        for block in (
            self.commands,
            self.recipes,
            self.events,
            self.captures,
            self.inspections,
            self.status,
            self.surface,
        ):
            with contextlib.suppress(Exception):
                block.close()
        for block in (
            self.commands,
            self.recipes,
            self.events,
            self.captures,
            self.inspections,
            self._status_writer,
            self.surface,
        ):
            with contextlib.suppress(Exception):
                block.unlink()
        with contextlib.suppress(Exception):
            self._status_writer.close()


def _capture_record(c: rec.CaptureRequest) -> CaptureRecord:
    def exp(e: rec.ExposureRecord) -> Exposure:
        return Exposure(e.s_mm, e.counts, e.t_s)

    return CaptureRecord(
        c.object_id,
        c.s0_mm,
        c.s0_counts,
        exp(c.pattern),
        exp(c.led),
        exp(c.relief),
        c.belt_velocity_mm_s,
        c.recipe,
    )


def _opcua_users(cell: CellConfig) -> dict[str, str]:
    """The OPC UA users' file (``ops.opcua_users``); :class:`StartupRefusedError`."""
    if not cell.ops.opcua_port or not cell.ops.opcua_users:
        return {}
    from controller.ops.opcua import UsersFileError, load_users

    try:
        return load_users(cell.ops.opcua_users)
    except UsersFileError as exc:
        raise StartupRefusedError(str(exc)) from None


def _fault_name(code: int) -> str:
    """The status record's fault number as its code (``""`` for none)."""
    return FAULT_CODES[code] if 0 <= code < len(FAULT_CODES) else ""


def _log_alarm(alarm: Alarm, action: AlarmAction) -> None:
    """An alarm's transition in the journal: a raise at warning (error when high)."""
    if action is AlarmAction.RAISED:
        level = logging.ERROR if alarm.spec.severity is Severity.HIGH else logging.WARNING
    else:
        level = logging.INFO
    log_event(
        log,
        level,
        "alarm",
        action=str(action),
        id=alarm.spec.alarm_id,
        code=alarm.spec.code,
        severity=str(alarm.spec.severity),
        state=str(alarm.state),
        text=alarm.text,
    )


def _refused_event(name: str, errors: list[str], current: str) -> CellEvent:
    """A refused recipe change as a cell event, for the records bridge."""
    return CellEvent(
        EventKind.RECIPE_REFUSED,
        0.0,
        0.0,
        text="\n".join(errors),
        data=(("current", current), ("recipe", name)),
    )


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
    opcua = cell.ops.opcua_port
    if opcua:
        probe = socket.socket(socket.AF_INET6 if ":" in cell.ops.opcua_host else socket.AF_INET)
        try:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind((cell.ops.opcua_host, opcua))
        except OSError as exc:
            raise StartupRefusedError(
                f"ops.opcua_port = {opcua}: cannot listen on {cell.ops.opcua_host}:{opcua}:"
                f" {exc.strerror or exc}"
            ) from None
        finally:
            probe.close()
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
    try:
        hmi_preflight(cell)
    except HmiStartupError as exc:
        raise StartupRefusedError(str(exc)) from None


def _no_handler(command: Any) -> dict[str, Any]:
    return {"ok": False, "error": "not serving"}


def _control_probe(cell: CellConfig, args: argparse.Namespace) -> ControlServer:
    """A control server that is never started: for the checks of :func:`preflight`."""
    return ControlServer(socket_path_of(cell, args), cell.ops.socket_group, _no_handler)


class Daemon:
    """The operations process: records, control socket, metrics, recipes, systemd,
    the oracle camera link; it starts the scan process and supervises it.

    It meets the scan only through the shared-memory blocks of :mod:`controller.ipc`
    (see :mod:`controller.ops.scan_process`); nothing it does, however long, can hold
    up a scan: they are two processes with two interpreter locks.
    """

    def __init__(self, cell: CellConfig, recipe: Recipe, args: argparse.Namespace) -> None:
        self.cell = cell
        self.recipe = recipe
        self.args = args
        self.stop_event = threading.Event()
        records_path = Path(args.records or cell.ops.records_path)
        self.mqtt: MqttPublisher | None = None
        mqtt_settings: MqttSettings | None = None
        if cell.mqtt.host:
            try:
                mqtt_settings = settings_from_cell(cell)
            except MqttConfigError as exc:  # before the bus is opened
                raise StartupRefusedError(f"{args.cell}: {exc}") from None
        try:
            self.writer = RecordWriter(
                records_path,
                recipe=recipe.name,
                queue_size=cell.ops.records_queue,
                on_commit=self._records_committed,
            )
        except (RecordsError, OSError) as exc:  # before the bus is opened
            raise StartupRefusedError(f"{exc}") from None
        self.interrupted = self.writer.mark_interrupted()
        if mqtt_settings is not None:
            self._open_mqtt(mqtt_settings, records_path)
        self.recipes: dict[str, Recipe] = {recipe.name: recipe}
        self.vision = "none"
        self.service: VisionService | None = None
        if args.vision == "oracle" and args.camera_dir:
            self.vision = "oracle"
        elif args.vision == "pipeline" and args.cameras:
            self.vision = "pipeline"
        elif args.vision == "pipeline":
            log_event(
                log,
                logging.WARNING,
                "vision_unconfigured",
                text="--vision pipeline without --cameras: every object is uninspected",
            )
        # The test stand-in says so in every record it writes.
        self.bridge = RecordsBridge(
            self.writer.put, tag="oracle" if self.vision == "oracle" else ""
        )
        try:
            # The lot, shift and operator stay what they were last set to.
            for key, value in latest_context(records_path).items():
                self.bridge.set_context(key, value, record=False)
        except (RecordsError, ValueError) as exc:
            log_event(log, logging.WARNING, "quality_context_lost", text=str(exc))
        if self.vision == "pipeline":
            try:
                openers = parse_cameras(args.cameras, kinds=camera_kinds(cell))
                self.service = VisionService(
                    cell,
                    recipe,
                    self._recipe_named,
                    openers,
                    workers=vision_workers(cell),
                    hang_s=cell.vision.hang_s,
                    quota_bytes=int(cell.ops.bundle_quota_mb * 1024 * 1024),
                )
                self.service.open_cameras()
            except (CameraError, ValueError) as exc:  # before the bus is opened
                self.writer.close(2.0)
                raise StartupRefusedError(f"--cameras {args.cameras}: {exc}") from None
        if self.vision == "oracle":
            self.link: FileCameraLink | None = FileCameraLink(
                args.camera_dir, self._recipe_named, cell.belt.encoder_counts_per_mm
            )
        else:
            self.link = None
        self.blocks = Blocks.create(f"cell{os.getpid()}")
        self.commands = CommandQueue()
        self.snapshots = SnapshotBox()
        socket_path = args.socket or cell.ops.socket_path
        self.handler = CellHandler(
            self.commands,
            self.snapshots,
            on_command=self._record_command,
            last_inspection=self._last_inspection,
        )
        self.control = ControlServer(
            socket_path,
            cell.ops.socket_group,
            self.handler,
            request_deadline_s=cell.ops.request_deadline_s,
        )
        self.opcua: Any = None
        self._opcua_users = _opcua_users(cell)  # a bad file is refused before the bus
        self.notifier = Notifier.from_env()
        self.pinger = WatchdogPinger(self.notifier, watchdog_interval_s())
        self.alarms = AlarmManager(self.writer.put, on_change=_log_alarm)
        self.oee = OeeCounter(cell.ops.oee_period_s)
        self.status_line = StatusLine(self.notifier)
        self.metrics: MetricsServer | None = None
        self.view = CellView()
        self.hmi = HmiChild.for_cell(cell, args.cell, socket_path)
        self.bundles = False
        self.started_mono = time.monotonic()
        self.status: rec.StatusRecord | None = None
        self._waiting: dict[int, PendingCommand] = {}
        self._request_id = 0
        self._generation = 0
        self._loads: deque[tuple[PendingCommand, Recipe | None, list[str], str]] = deque()
        self.scan: BaseProcess | None = None
        self._closed = False
        self._t0_ns: int | None = None
        """The scan's time origin on this process's monotonic clock (estimated)."""

    def _recipe_named(self, name: str) -> Recipe:
        return self.recipes.get(name, self.recipe)

    # -- MQTT -------------------------------------------------------------------------

    def _open_mqtt(self, settings: MqttSettings, records_path: Path) -> None:
        """The outbox and the publisher (not connected yet); what the previous run left
        unqueued (objects it closed or a kill left) is queued now."""
        path = outbox_path_of(self.cell, records_path)
        try:
            outbox = Outbox(path, settings.outbox_max)
        except OutboxError as exc:
            self.writer.close(2.0)
            raise StartupRefusedError(f"mqtt.outbox_path: {exc}") from None
        run_id = self.writer.run_id
        self.mqtt = MqttPublisher(settings, outbox, lambda: run_id, self._mqtt_counters)
        if run_id > 1:
            queued = reconcile(records_path, run_id - 1, settings, outbox)
            if queued:
                log_event(log, logging.INFO, "mqtt_reconciled", run=run_id - 1, objects=queued)
        outbox.prune_ledger(run_id - 1)

    def _records_committed(self, records: Sequence[Record]) -> None:
        """From the records writer's thread: committed records -> the MQTT queue."""
        if self.mqtt is not None:
            self.mqtt.on_commit(records)

    def _mqtt_counters(self) -> dict[str, Any] | None:
        """The counters message (the publisher's thread, every counters_period_s)."""
        snap = self.snapshots.latest()
        if not snap or self.mqtt is None:
            return None
        return {
            "schema": PAYLOAD_SCHEMA,
            "lane": self.mqtt.settings.lane,
            "run": self.writer.run_id,
            "time_s": time.time(),
            "state": snap.get("state"),
            "packml": snap.get("packml_state"),
            "recipe": snap.get("recipe"),
            "objects": snap.get("objects"),
            "defects": snap.get("defects"),
            "defect_classes": snap.get("defect_classes"),
            "production": snap.get("production"),
            "quality": snap.get("quality"),
        }

    # -- the scan process -----------------------------------------------------------

    def start_scan(self) -> None:
        """Start the scan process and wait for its first status (after the bus start-up);
        raise :class:`ScanStartError` with its exit code if it ends first."""
        spec = ScanSpec(
            cell=self.cell,
            recipe=self.recipe,
            blocks=self.blocks.names,
            vision=self.vision,
            trace=self.args.trace,
            log_format=self.args.log_format,
            ops_pid=os.getpid(),
        )
        ctx = multiprocessing.get_context("spawn")
        self.scan = ctx.Process(target=scan_main, args=(spec,), name="cell-scan")
        self.scan.start()
        deadline = time.monotonic() + self.cell.master.boot_timeout_s + SCAN_START_S
        while time.monotonic() < deadline:
            st = self._read_status()
            if st is not None:
                return
            if not self.scan.is_alive():
                self.scan.join(1.0)
                raise ScanStartError(self.scan.exitcode or EXIT_STARTUP)
            time.sleep(0.02)
        raise ScanStartError(EXIT_STARTUP, "the scan process did not start in time")

    def _read_status(self) -> rec.StatusRecord | None:
        raw = self.blocks.status.read()
        if raw is None:
            return None
        try:
            st = rec.STATUS.unpack(raw)
        except rec.RecordError:
            return None
        self.status = st
        return st

    # -- the loop -------------------------------------------------------------------

    def step(self) -> None:
        """One round: events and replies in, commands out, the oracle link, status."""
        for payload in self.blocks.events.drain(EVENTS_PER_ROUND):
            self._take(payload)
        for pending in iter(self.commands.poll, None):
            self._command(pending)
        while self._loads:
            self._recipe_loaded(*self._loads.popleft())
        st = self._read_status()
        if st is not None:
            t0 = st.published_ns - int(st.t_s * NS_PER_S)
            self._t0_ns = t0 if self._t0_ns is None else min(self._t0_ns, t0)
            rated = self._speed_range(st.recipe)[1]
            self.oee.sample(st.t_s, st.state, st.mode, st.belt_s_mm, rated)
        if self.service is not None and st is not None:
            self._pipeline_step()
        if self.link is not None and st is not None:
            for payload in self.blocks.captures.drain(32):
                try:
                    cap = rec.CAPTURE.unpack(payload)
                except rec.RecordError:
                    continue
                self.link.on_capture(_capture_record(cap))
            # The scan's time now, from its last status.
            now_s = st.t_s + (time.monotonic_ns() - st.published_ns) / NS_PER_S
            self.link.process(now_s)
            for insp in self.link.poll():
                self._send_inspection(insp)
        self._alarms_round(st)
        self.snapshots.publish(self._snapshot())
        fresh = st is not None and time.monotonic_ns() - st.published_ns < STATUS_STALE_NS
        # The watchdog follows the scan process's health, not a timer of its own.
        self.pinger.tick(time.monotonic(), fresh and st is not None and st.healthy)

    def _pipeline_step(self) -> None:
        """Captures to the vision service with their deadlines; its results and its
        camera faults back."""
        svc = self.service
        assert svc is not None and self._t0_ns is not None
        t0 = self._t0_ns
        for payload in self.blocks.captures.drain(32):
            try:
                cap = _capture_record(rec.CAPTURE.unpack(payload))
            except rec.RecordError as exc:
                log_event(log, logging.ERROR, "capture_record_refused", text=str(exc))
                continue
            due = deadline_s(cap, self.cell, self._recipe_named(cap.recipe))
            trig = tuple(t0 + int(e.t_s * NS_PER_S) for e in (cap.pattern, cap.led, cap.relief))
            svc.on_capture(cap, t0 + int(due * NS_PER_S), (trig[0], trig[1], trig[2]))
        for insp in svc.poll():
            self._send_inspection(insp)
        for camera, text in svc.take_faults():
            # No images, no inspection: stop the cell (a controlled stop) and say why.
            log_event(log, logging.ERROR, "camera_fault", camera=camera, text=text)
            self.writer.put(EventRecord(time.time(), "fault", f"camera_fault: {text}"))
            self._request_id += 1
            self.blocks.commands.put_record(
                rec.COMMAND, rec.CommandRecord(int(rec.CommandCode.STOP), self._request_id)
            )

    def _take(self, payload: bytes) -> None:
        try:
            item = rec.decode(payload)
        except rec.RecordError as exc:
            log_event(log, logging.ERROR, "event_record_refused", text=str(exc))
            return
        if isinstance(item, rec.CommandReply):
            pending = self._waiting.pop(item.request_id, None)
            if pending is None:
                return
            if item.result == rec.ReplyResult.OK:
                pending.reply({"ok": True, "state": item.text})
            else:
                pending.reply({"ok": False, "error": item.text or "refused"})
            return
        ev = item
        level = EVENT_LOG_LEVELS.get(ev.kind)
        if level is not None:
            code = dict(ev.data).get("code")
            if code is not None:
                log_event(log, level, ev.kind, code=code, text=ev.text, object=ev.object_id)
            else:
                log_event(log, level, ev.kind, text=ev.text, object=ev.object_id)
        if ev.kind == "recipe_changed":
            pass
        self.view.feed(ev)
        self.bridge.feed((ev,))
        if ev.kind == EventKind.LEFT_WINDOW:
            d = dict(ev.data)
            self.oee.object_left(ev.t_s, d.get("status") == "ok" and int(d.get("missed", 0)) == 0)
        self.alarms.on_event(ev.kind, str(dict(ev.data).get("code", "")), ev.text, ev.t_s)

    def _alarms_round(self, st: rec.StatusRecord | None) -> None:
        """Alarms from the status and the records; ``STATUS=`` for systemd."""
        w = self.writer.stats()
        self.alarms.set_level("records_write", w.alarm, f"records: {w.last_error}")
        if st is None:
            return
        self.alarms.on_status(
            _fault_name(st.fault_code),
            st.fault_text,
            st.t_s,
            st.healthy,
            st.counters.get("events_dropped", 0),
        )
        shown = self.alarms.shown()
        self.status_line.update(
            cell_status(
                rec.PackMLState(st.state).name.capitalize(),
                st.substate,
                rec.UnitMode(st.mode).name,
                st.recipe,
                shown[0].as_dict() if shown else None,
                len(shown) - 1 if shown else 0,
            )
        )

    def _send(self, pending: PendingCommand, record: rec.CommandRecord) -> None:
        if not self.blocks.commands.put_record(rec.COMMAND, record):
            pending.reply({"ok": False, "error": "the scan's command ring is full"})
            return
        self._waiting[record.request_id] = pending
        if len(self._waiting) > MAX_WAITING:  # answered by a timeout long ago
            self._waiting.pop(next(iter(self._waiting)))

    def _command(self, pending: PendingCommand) -> None:
        cmd = pending.command
        name = cmd.name
        self._request_id += 1
        rid = self._request_id
        log_event(log, logging.INFO, "command", command=name.value)
        if name is CommandName.BUNDLES:
            self.bundles = bool(cmd.on)
            if self.service is not None:
                self.service.set_bundles(self.bundles)
                pending.reply({"ok": True, "bundles": self.bundles})
            else:
                pending.reply({"ok": True, "bundles": self.bundles, "note": "no vision pipeline"})
            return
        if name is CommandName.SET:
            try:
                for key, text in cmd.context:
                    self.bridge.set_context(key, text)
            except ValueError as exc:
                pending.reply({"ok": False, "error": str(exc)})
                return
            for key, text in cmd.context:
                log_event(log, logging.INFO, f"{key}_set", value=text)
            pending.reply({"ok": True, "quality": dict(self.bridge.context)})
            return
        if name is CommandName.ACK:
            try:
                acked = self.alarms.acknowledge(str(cmd.alarm), by=cmd.user or "the control socket")
            except AckError as exc:
                pending.reply({"ok": False, "error": str(exc)})
                return
            pending.reply({"ok": True, "acknowledged": [a.as_dict() for a in acked]})
            return
        if name is CommandName.RECIPE_LOAD:
            # Parsing and validating (a large file takes seconds) in a thread of this
            # process: the loop goes on meanwhile, the scan never sees the YAML.
            threading.Thread(
                target=self._load_recipe, args=(pending, str(cmd.recipe)), daemon=True
            ).start()
            return
        code = COMMAND_CODES.get(name)
        if code is None:
            pending.reply({"ok": False, "error": f"unknown command {name}"})
            return
        arg = 0
        value = 0.0
        if name is CommandName.MODE:
            arg = int(MODE_CODE[UnitMode(str(cmd.mode).upper())])
        elif name is CommandName.JOG:
            arg = AXES.index(str(cmd.axis))
            value = float(cmd.mm or 0.0)
        elif name is CommandName.SPEED:
            value = float(cmd.mm_s or 0.0)
        self._send(pending, rec.CommandRecord(int(code), rid, arg, value=value))

    def _load_recipe(self, pending: PendingCommand, name: str) -> None:
        recipe, errors = load_for_change(self.cell, name)
        self._loads.append((pending, recipe, errors, name))

    def _recipe_loaded(
        self, pending: PendingCommand, recipe: Recipe | None, errors: list[str], name: str
    ) -> None:
        if recipe is None:
            self.bridge.feed((_refused_event(name, errors, self.recipe.name),))
            log_event(log, logging.WARNING, "recipe_refused", recipe=name, errors=len(errors))
            pending.reply({"ok": False, "error": "recipe refused", "errors": errors})
            return
        self._generation += 1
        try:
            payload = encode_recipe(recipe, self._generation)
        except (ValueError, TypeError) as exc:
            pending.reply({"ok": False, "error": f"recipe {name}: {exc}"})
            return
        if not self.blocks.recipes.put(payload):
            pending.reply({"ok": False, "error": "the scan's recipe ring is full"})
            return
        self.recipes[recipe.name] = recipe
        self._request_id += 1
        log_event(log, logging.INFO, "recipe_accepted", recipe=name, applies="next object")
        inner = PendingCommand(pending.command)
        self._send(
            inner,
            rec.CommandRecord(
                int(rec.CommandCode.RECIPE),
                self._request_id,
                recipe=recipe.name,
                recipe_generation=self._generation,
            ),
        )
        pending.reply({"ok": True, "recipe": name, "applies": "from the next object"})

    def _record_command(self, command: Command, reply: Mapping[str, Any]) -> None:
        """Every control-socket command, with its user and its outcome (socket thread)."""
        outcome = "accepted" if reply.get("ok") else f"refused: {reply.get('error', '')}"
        text = f"{command.name.value} by {command.user or 'an unnamed client'}: {outcome}"
        self.writer.put(EventRecord(time.time(), "command", text[:400]))

    def _last_inspection(self) -> Mapping[str, Any]:
        """``last_inspection`` (control-socket thread): the last inspected object's
        LED images with its detections drawn (:mod:`controller.ops.inspection_images`)."""
        if self.service is None:
            return {
                "ok": False,
                "error": f"no camera images with --vision {self.vision} (only with pipeline)",
            }
        return self.service.last.reply()

    def _send_inspection(self, insp: ObjectInspection) -> None:
        self.view.inspection(insp)
        bundle = self.service.bundle_name(insp.object_id) if self.service is not None else ""
        self.bridge.inspection(insp, bundle)
        surface = None
        if insp.surface_mm is not None and len(insp.surface_mm):
            surface = self.blocks.surface.put(insp.surface_mm)
        msg = rec.InspectionMessage(dataclasses.replace(insp, surface_mm=None), surface)
        if not self.blocks.inspections.put_record(rec.INSPECTION, msg):
            log_event(log, logging.WARNING, "inspection_dropped", object=insp.object_id)

    def _speed_range(self, recipe: str) -> tuple[float, float]:
        """The belt speed setpoints ``speed`` takes under ``recipe`` (as the cell's
        ``CellController.speed_range_mm_s``)."""
        lo, hi = self._recipe_named(recipe).belt.speed_range_mm_s()
        top = self.cell.belt.max_speed_mm_s
        return min(lo, top), min(hi, top)

    def _snapshot(self) -> dict[str, Any]:
        st = self.status
        w = self.writer.stats()
        if st is None:
            return {}
        c = st.counters
        fault_code = _fault_name(st.fault_code)
        return {
            "state": st.substate,
            "packml_state": rec.PackMLState(st.state).name.capitalize(),
            "packml_state_number": int(st.state),
            "unit_mode": rec.UnitMode(st.mode).name,
            "unit_mode_number": int(st.mode),
            "recipe": st.recipe,
            "pending_recipe": st.pending_recipe or None,
            "current_object": st.active_object if st.active_object >= 0 else None,
            "vision": self.vision,
            "faults": {
                "active": [st.fault_text] if st.fault_text else [],
                "code": fault_code,
                "total": c.get("faults", 0),
            },
            "cycle": {
                "count": st.cycle,
                "period_us": st.period_us,
                "lost": st.lost_cycles,
                "overruns": st.overruns,
                "exec_mean_us": st.exec_mean_us,
                "exec_max_us": st.exec_max_us,
                "lateness_mean_us": st.lateness_mean_us,
                "lateness_p99_us": st.lateness_p99_us,
                "lateness_max_us": st.lateness_max_us,
                "healthy": st.healthy,
            },
            "belt": {
                "v_mm_s": round(st.belt_mm_s, 1),
                "s_mm": round(st.belt_s_mm, 1),
                "set_mm_s": st.belt_set_mm_s,
                "target_mm_s": st.belt_target_mm_s,
                "speed_changes": c.get("belt_speed_changes", 0),
                "range_mm_s": list(self._speed_range(st.recipe)),
            },
            "production": {
                "processed": self.bridge.done + self.bridge.left_uninspected,
                "defective": self.bridge.defective,
                "diverted": c.get("diverted", 0),
                "diverted_by_reason": dict(self.bridge.diverted_by_reason),
            },
            "defect_classes": {k: dict(v) for k, v in self.bridge.by_class.items()},
            "objects": {
                "triggered": c.get("objects", 0),
                "done": self.bridge.done,
                "uninspected": c.get("uninspected", 0),
                "in_flight": st.objects_in_cell,
                "interrupted": self.interrupted,
            },
            "defects": {
                "seen": self.bridge.seen,
                "treated": c.get("treated", 0),
                "missed": c.get("missed", 0),
                "ignored": c.get("ignored", 0),
            },
            "queues": {
                "records": w.pending,
                "vision": (
                    self.link.depth
                    if self.link is not None
                    else self.service.depth
                    if self.service is not None
                    else 0
                ),
                "commands": self.commands.depth(),
            },
            "records": {"written": w.written, "dropped": w.dropped, "alarm": w.alarm},
            "ipc": {
                "events_dropped": c.get("events_dropped", 0),
                "captures_dropped": c.get("captures_dropped", 0),
                "commands_dropped": self.blocks.commands.dropped,
            },
            "alarms": self.alarms.snapshot(),
            "oee": self.oee.figures(),
            "quality": dict(self.bridge.context),
            "mqtt": self.mqtt.stats().as_dict() if self.mqtt is not None else None,
            "bundles": self.bundles,
            "vision_service": self.service.stats() if self.service is not None else None,
            "stations": [
                {
                    "x_mm": round(t.x_mm, 2),
                    "y_mm": round(t.y_mm, 2),
                    "z_mm": round(t.z_mm, 2),
                    "treating": t.treating,
                }
                for t in st.stations
            ],
            "view": {
                **self.view.snapshot(
                    st.belt_s_mm, st.substate, (st.active_object, st.active_defect)
                ),
                "last_inspection": (
                    self.service.last.summary() if self.service is not None else None
                ),
            },
            "scan_pid": self.scan.pid if self.scan is not None else None,
            "uptime_s": time.monotonic() - self.started_mono,
        }

    # -- life cycle -----------------------------------------------------------------

    def run(self) -> int:
        self.start_scan()
        self._leave_the_scan_core()
        if self.service is not None:
            self.service.start()  # the workers inherit this process's CPUs
        self.control.start()
        if self.hmi is not None:
            self.hmi.start()
        if self.cell.ops.metrics_port:
            self.metrics = start_metrics(self.cell.ops.metrics_port, self.snapshots.latest)
        if self.cell.ops.opcua_port:
            self._start_opcua(records_path=Path(self.writer.path))
        if self.mqtt is not None:
            self.mqtt.start()
        self.notifier.ready("cell controller running")
        log_event(log, logging.INFO, "ops_running", recipe=self.recipe.name)
        deadline = time.monotonic() + self.args.duration if self.args.duration else None
        assert self.scan is not None
        while not self.stop_event.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            self.step()
            if self.hmi is not None and (code := self.hmi.tick()) is not None:
                log_event(log, logging.WARNING, "hmi_restarted", code=code)
            if not self.scan.is_alive():
                return self._scan_died()
            self.stop_event.wait(OPS_PERIOD_S)
        return self.shutdown()

    def _start_opcua(self, records_path: Path) -> None:
        """The OPC UA server (PackTags) in a thread of this process, never the scan's."""
        from controller.ops.opcua import OpcUaServer

        ops = self.cell.ops
        self.opcua = OpcUaServer(
            ops.opcua_host,
            ops.opcua_port,
            self.cell.name,
            self.snapshots.latest,
            self.handler,
            users=self._opcua_users,
            pki_dir=ops.opcua_pki_dir or records_path.parent / "opcua-pki",
            on_login_refused=self._opcua_login_refused,
        )
        # Not waited for: asyncua builds its address space for seconds, and this loop
        # pings the watchdog. A failure (the port was checked free before the bus) is
        # logged from the server's thread; production goes on without it.
        self.opcua.start(wait=False)

    def _opcua_login_refused(self, user: str) -> None:
        """From the OPC UA thread: a wrong user name or password, logged and recorded."""
        text = f"OPC UA login refused for user {user[:64]!r}"
        log_event(log, logging.WARNING, "opcua_login_refused", text=text)
        self.writer.put(EventRecord(time.time(), "opcua_login_refused", text))

    def _leave_the_scan_core(self) -> None:
        """Keep this process (and the threads and processes it starts from now on)
        off the CPUs the scan is pinned to, where other CPUs remain; the scan process,
        started before, keeps them."""
        scan_cpus = set(self.cell.cycle.realtime.cpu_affinity)
        try:
            allowed = os.sched_getaffinity(0)
        except (AttributeError, OSError):
            return
        rest = allowed - scan_cpus
        if scan_cpus & allowed and rest:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, rest)
                log_event(log, logging.INFO, "ops_affinity", cpus=",".join(map(str, sorted(rest))))

    def _scan_died(self) -> int:
        """The scan process ended on its own: its drives stop on their heartbeat
        watchdog; record it and end (systemd restarts the service, which comes up
        STOPPED)."""
        assert self.scan is not None
        self.scan.join(1.0)
        code = self.scan.exitcode
        for payload in self.blocks.events.drain(1 << 16):
            self._take(payload)
        text = f"scan process ended unexpectedly (exit code {code})"
        log_event(log, logging.ERROR, "scan_died", text=text)
        self.writer.put(EventRecord(time.time(), "scan_died", text))
        self.writer.close(2.0, ObjectReason.SCAN_DIED)
        self.close()
        return EXIT_SCAN_DIED

    def shutdown(self) -> int:
        """Controlled stop: the scan stops the cell, leaves its drives and nodes in a
        defined state and ends; then the records are flushed."""
        t0 = time.monotonic()
        self.notifier.stopping("controlled stop")
        st = self.status
        log_event(log, logging.INFO, "stopping", state=st.substate if st else "")
        self.blocks.commands.put_record(
            rec.COMMAND, rec.CommandRecord(int(rec.CommandCode.SHUTDOWN), 0)
        )
        assert self.scan is not None
        while self.scan.is_alive() and time.monotonic() - t0 < SCAN_STOP_S:
            for payload in self.blocks.events.drain(EVENTS_PER_ROUND):
                self._take(payload)
            self.scan.join(0.02)
        if self.scan.is_alive():
            log_event(log, logging.ERROR, "scan_kill", text="the scan did not end; killed")
            self.scan.kill()
            self.scan.join(1.0)
        for payload in self.blocks.events.drain(1 << 16):
            self._take(payload)
        st = self._read_status() or self.status
        state = st.substate if st else ""
        self.writer.put(EventRecord(time.time(), "stopped", f"stopped in state {state}"))
        self.close()
        log_event(log, logging.INFO, "stopped", state=state, seconds=f"{time.monotonic() - t0:.3f}")
        return 0

    def close(self) -> None:
        """Stop serving, flush the records, remove the shared memory (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self.scan is not None and self.scan.is_alive():
            self.scan.kill()
            self.scan.join(1.0)
        if self.service is not None:
            self.service.close()
        self.control.stop(0.5)
        if self.hmi is not None:
            self.hmi.stop()
        if self.metrics is not None:
            self.metrics.stop()
        if self.opcua is not None:
            self.opcua.stop()
        self.writer.close(2.0)
        if self.mqtt is not None:
            # The objects the writer closed as interrupted, then a last chance to send.
            reconcile(self.writer.path, self.writer.run_id, self.mqtt.settings, self.mqtt.outbox)
            self.mqtt.stop(flush_s=0.5)
        self.blocks.close()


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cell", default="config/cell.yaml", help="cell file")
    parser.add_argument("--recipe", default="config/recipes/potato.yaml", help="recipe file")
    parser.add_argument(
        "--bus-interface", choices=[b.value for b in BusInterface if b.value != "lockstep"]
    )
    parser.add_argument(
        "--bus-channel",
        help="override the cell file's bus channel; several buses: one channel per bus"
        " (comma-separated), or the first one's, the others counting up from its last"
        " number (239.74.163.2 -> .3, .4 ...; vcan0 -> vcan1 ...)",
    )
    parser.add_argument("--socket", help="control socket path (default: ops.socket_path)")
    parser.add_argument("--records", help="production records database (default: ops.records_path)")
    parser.add_argument("--trace", help="record every CAN frame to this canutils .log file")
    parser.add_argument(
        "--vision",
        choices=("pipeline", "oracle", "none"),
        default="pipeline",
        help="pipeline: the vision pipeline on the cameras' frames (default); oracle: the"
        " ground-truth files of --camera-dir (a test stand-in, named in every record); none",
    )
    parser.add_argument(
        "--cameras",
        help="the cameras of --vision pipeline: sim:DIR (sim_hw's sockets DIR/camN.sock) or"
        " aravis:ID,ID,... (GigE Vision / USB3 Vision ids or addresses, camera 0 first)",
    )
    parser.add_argument("--camera-dir", help="folder the camera side delivers exposures into")
    parser.add_argument("--duration", type=float, help="stop by itself after this many seconds")
    parser.add_argument("--log-format", choices=("kv", "json"), default="kv")


def vision_workers(cell: CellConfig) -> int:
    """``vision.workers``, or the CPUs this process may use less the scan's (at least 1)."""
    if cell.vision.workers:
        return cell.vision.workers
    try:
        allowed = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        allowed = os.cpu_count() or 1
    scan = len(set(cell.cycle.realtime.cpu_affinity))
    return max(1, allowed - scan)


def run(args: argparse.Namespace) -> int:
    setup_logging("INFO", fmt=args.log_format)
    try:
        cell = load_cell(args.cell)
        recipe = load_recipe(args.recipe)
        check_against_cell(recipe, cell)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return EXIT_CONFIG
    try:
        cell = with_bus(cell, args.bus_interface, args.bus_channel)
    except ValueError as exc:
        print(f"controller: {exc}", file=sys.stderr)
        return EXIT_CONFIG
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

    def on_signal(signum: int, frame: object) -> None:
        daemon.stop_event.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        return daemon.run()
    except ScanStartError as exc:
        # The scan process printed why (the bus, a node's start-up) on stderr.
        log_event(log, logging.ERROR, "startup_failed", text=str(exc), code=exc.code)
        return exc.code
    finally:
        daemon.close()
