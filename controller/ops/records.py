"""Production records in SQLite, written off the cyclic task.

What the cell did to every object is recorded: one row per object (what was seen,
under which recipe, how it ended), one row per defect (treated, missed or ignored,
and why), every recipe change and every fault or event. The cyclic task hands
records to :meth:`RecordWriter.put`, which never blocks: a bounded queue feeds a
writer thread that commits them in batches.

Durability. The database is in WAL mode. A record counts as *committed* once its
transaction's COMMIT has returned (then :class:`RecordWriter` calls ``on_commit``).
Killing the process (``kill -9``) at any instant loses no committed record and
cannot corrupt the file: SQLite's WAL makes a commit atomic, and what a commit wrote
is in the kernel's page cache before COMMIT returns, which survives the death of
the process. ``synchronous=FULL`` (the default here) also fsyncs the WAL at every
commit, so committed records survive a power cut or a kernel crash too;
``synchronous=NORMAL`` would keep them through ``kill -9`` but may lose the last
commits on power loss. Commits are batched (up to ``batch_max`` records), so FULL
costs one fsync per batch, not per record.

Runs. Each :class:`RecordWriter` opens a *run* (a row in ``runs``); object and
defect rows are keyed by ``(run_id, object_id[, defect_id])``, so object ids may
restart with each run. :meth:`RecordWriter.mark_interrupted` marks objects a
previous run left ``in_flight`` (it was killed or crashed) as ``interrupted``.

A full disk. When a commit fails with an operational error ("database or disk is
full", an I/O error, a lock held too long) the batch stays in memory, the writer
raises an alarm (:attr:`WriterStats.alarm` and an ``alarm`` event from
:meth:`RecordWriter.take_events`), stops taking from the queue and retries every
``retry_s``. The queue fills up to its bound; further :meth:`RecordWriter.put`
calls return ``False`` and count the record as dropped. When a commit succeeds
again the alarm clears (an ``alarm_cleared`` event, also written to ``events``,
says how many were dropped). The cell keeps running throughout.

Schema (``PRAGMA user_version`` = :data:`SCHEMA_VERSION`) -- see
docs/operations.md ("Production records") for the column meanings; a test holds the
two together::

    runs(run_id, started_at_s, pid, recipe, ended_at_s, clean_stop, dropped)
    objects(run_id, object_id, recipe, status, triggered_at_mm, latch_counts,
            triggered_at_s, length_mm, flags, defects_seen, defects_treated,
            defects_missed, left_at_s, reason, detail, lot, shift, operator)
    defects(run_id, object_id, defect_id, class, treatment, x_mm, y_mm, z_mm,
            outcome, reason, detail, time_s, scan_t_s, radius_mm, area_mm2,
            confidence, source, bundle)
    recipe_changes(id, run_id, time_s, old_recipe, new_recipe, accepted,
                   first_object_id, text)
    events(id, run_id, time_s, kind, code, text, object_id)
    alarms(id, run_id, time_s, alarm_id, code, severity, action, state, text)

Every ``*_s`` time is Unix seconds (UTC) except ``defects.scan_t_s`` (the scan's own
clock). ``reason`` columns hold a stable code (``infeasible``, ``cycles_lost``, ...:
:data:`OBJECT_REASONS`, :data:`DEFECT_REASONS`), the text for a person with its
numbers is in ``detail`` beside it, so ``GROUP BY reason`` gives one row per reason.

Versions. Schema 1 (before the reason codes) is migrated in place when a writer
opens it: its free-text reasons move to ``detail`` with the code ``legacy``, its
``defects.time_s`` (then seconds on the scan's clock) moves to ``scan_t_s`` and
``time_s`` becomes the run's start plus that (Unix seconds, as close as the run's
start-up lets it be), ``events.kind = 'info'`` becomes ``stopped``. Schema 2 gains the
quality context of each object (``lot``, ``shift``, ``operator``: empty in old rows) and
each defect's size, confidence, source and bundle (null or empty in old rows). A file of a newer
schema than this program's is refused with a message that says so.

Clean ends. :meth:`RecordWriter.close` closes every object of its run still
``in_flight`` (on the belt when the cell stopped) as ``interrupted`` with the
reason it is given (``daemon_stopped`` by default, ``scan_died`` when the scan process
died); the next run marks what a killed run left as ``interrupted`` /
``daemon_died``.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import os
import queue
import sqlite3
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from controller.cell.events import MissReason, UninspectedReason

log = logging.getLogger(__name__)

SCHEMA_VERSION = 3


class ObjectStatus(enum.StrEnum):
    """Where an object's record stands."""

    IN_FLIGHT = "in_flight"  # triggered, still in the cell
    DONE = "done"  # left the cell after inspection (treated or not)
    UNINSPECTED = "uninspected"  # left the cell without a usable inspection
    INTERRUPTED = "interrupted"  # the run ended (crash, kill) while it was in the cell


class ObjectReason(enum.StrEnum):
    """Codes of ``objects.reason`` that are not the cell's :class:`UninspectedReason`."""

    DAEMON_STOPPED = "daemon_stopped"
    """The daemon stopped (SIGTERM, ``--duration``) while the object was on the belt."""
    SCAN_DIED = "scan_died"
    """The scan process died while the object was in the cell."""
    DAEMON_DIED = "daemon_died"
    """The run ended without closing its records (killed, crashed, power cut); marked
    by the next run."""
    LEGACY = "legacy"
    """A row of schema 1: its text is in ``detail``."""


class DefectReason(enum.StrEnum):
    """Codes of ``defects.reason`` that are not the cell's :class:`MissReason`."""

    CLASS_IGNORED = "class_ignored"
    """``ignored``: the recipe leaves this class untreated."""
    LEGACY = "legacy"
    """A row of schema 1: its text is in ``detail``."""


OBJECT_REASONS: Final[tuple[str, ...]] = (
    *(r.value for r in UninspectedReason),
    *(r.value for r in ObjectReason),
)
"""Every code ``objects.reason`` may hold besides ``""`` (done, or still in flight)."""
DEFECT_REASONS: Final[tuple[str, ...]] = (
    *(r.value for r in MissReason),
    *(r.value for r in DefectReason),
)
"""Every code ``defects.reason`` may hold besides ``""`` (treated)."""
EVENT_KINDS: Final[tuple[str, ...]] = (
    "transition",
    "fault",
    "abort",
    "command",
    "mode_changed",
    "uninspected",
    "chatter",
    "barrier_stuck",
    "barrier_released",
    "cycles_lost",
    "setpoint_limited",
    "trajectory_error",
    "diverted",
    "alarm",
    "alarm_cleared",
    "scan_died",
    "stopped",
    "opcua_login_refused",
    "lot_set",
    "shift_set",
    "operator_set",
)
"""Every ``events.kind`` the daemon and the lockstep rig write (docs/operations.md
lists the same, a test holds them together): the cell's events by their
:class:`~controller.cell.events.EventKind` name, then the records' own alarm and
``alarm_cleared`` (the disk), ``scan_died`` and ``stopped`` (the end of a run),
``opcua_login_refused``, and ``lot_set``, ``shift_set``, ``operator_set`` (the quality
context an operator set: the new value is the event's ``text``)."""

CONTEXT_KINDS: Final[dict[str, str]] = {
    "lot": "lot_set",
    "shift": "shift_set",
    "operator": "operator_set",
}
"""The quality context an operator sets (``cellctl lot|shift|operator``) -> the event
kind that records it."""


CONTEXT_MAX_CHARS = 64
"""The longest lot, shift or operator value."""


def context_problem(value: str) -> str | None:
    """Why ``value`` cannot be a lot, shift or operator (``None``: it can): at most 64
    printable characters without surrounding blanks (empty clears it)."""
    if len(value) > CONTEXT_MAX_CHARS:
        return f"must be at most {CONTEXT_MAX_CHARS} characters"
    if not value.isprintable() or value.strip() != value:
        return "must be printable, without surrounding blanks"
    return None


class DefectOutcome(enum.StrEnum):
    TREATED = "treated"
    MISSED = "missed"  # should have been treated, was not (``reason`` says why)
    IGNORED = "ignored"  # the recipe says to leave this class


@dataclass(frozen=True)
class ObjectRecord:
    """One object; put it when triggered (``in_flight``) and again when it leaves.

    Each put carries the object's whole current state and replaces the previous row.

    Attributes:
        object_id: the cell's object number (unique within a run).
        recipe: name of the recipe the object runs under.
        status: see :class:`ObjectStatus`.
        triggered_at_mm: belt travel s0 latched at the leading edge, mm.
        latch_counts: raw encoder counts latched at the leading edge.
        triggered_at_s: wall-clock time of the trigger, Unix seconds.
        length_mm: length seen by the light barrier, mm (``None`` until known).
        flags: short tags (``"chatter"``, ``"too_close"``, ``"diverted"``, ...).
        defects_seen / defects_treated / defects_missed: counts for this object.
        left_at_s: wall-clock time it left the working window, Unix seconds.
        reason: why it is uninspected or interrupted, a code of
            :data:`OBJECT_REASONS`, else empty.
        detail: the same for a person, with its numbers.
        lot, shift, operator: the quality context set by command when the object was
            triggered (``""``: none set).
    """

    object_id: int
    recipe: str
    status: ObjectStatus
    triggered_at_mm: float
    latch_counts: int
    triggered_at_s: float
    length_mm: float | None = None
    flags: tuple[str, ...] = ()
    defects_seen: int = 0
    defects_treated: int = 0
    defects_missed: int = 0
    left_at_s: float | None = None
    reason: str = ""
    detail: str = ""
    lot: str = ""
    shift: str = ""
    operator: str = ""


@dataclass(frozen=True)
class DefectRecord:
    """One defect of one object, when its outcome is decided.

    Attributes:
        object_id, defect_id: the object and the defect's index within it.
        defect_class: class name from the recipe (``dark_spot``, ``dent``, ...).
        treatment: ``water_jet``, ``mill`` or ``ignore``.
        x_mm, y_mm, z_mm: defect position (surface centroid) in the object's belt
            frame B, mm.
        outcome: see :class:`DefectOutcome`.
        reason: why it was missed or ignored, a code of :data:`DEFECT_REASONS`
            (``"infeasible"``, ``"cycles_lost"``, ...), empty when treated.
        time_s: wall-clock time of the outcome, Unix seconds.
        detail: the reason for a person, with its numbers.
        scan_t_s: the scan's clock at the outcome (seconds since the scan started).
        radius_mm, area_mm2: the defect region's size (equivalent disc radius, area on
            the surface), ``None`` when the inspection did not say.
        confidence: the classifier's confidence in its class, [0, 1] (``None``: unknown).
        source: where the result came from (``pipeline``, ``oracle``).
        bundle: the capture bundle the result came from: its folder name in
            ``ops.bundle_dir`` when it was saved, else ``""``.
    """

    object_id: int
    defect_id: int
    defect_class: str
    treatment: str
    x_mm: float
    y_mm: float
    z_mm: float
    outcome: DefectOutcome
    reason: str = ""
    time_s: float = 0.0
    detail: str = ""
    scan_t_s: float | None = None
    radius_mm: float | None = None
    area_mm2: float | None = None
    confidence: float | None = None
    source: str = ""
    bundle: str = ""


@dataclass(frozen=True)
class RecipeChangeRecord:
    """A recipe change, accepted or refused (``text`` holds the errors then).

    ``first_object_id`` is the first object that runs under the new recipe.
    ``time_s`` is wall-clock Unix seconds.
    """

    time_s: float
    old_recipe: str
    new_recipe: str
    accepted: bool
    first_object_id: int | None = None
    text: str = ""


@dataclass(frozen=True)
class EventRecord:
    """A fault, a state change or another event; ``time_s`` is wall-clock Unix seconds.

    ``kind`` is one of :data:`EVENT_KINDS`; ``code`` a stable code where the event has
    one (a fault's cause: ``estop``, ``drive_fault``, ...; an uninspected object's
    reason), else empty.
    """

    time_s: float
    kind: str
    text: str
    code: str = ""
    object_id: int | None = None
    """The object the event is about (``uninspected``, ``diverted``), else ``None``."""


@dataclass(frozen=True)
class AlarmRecord:
    """A change of an alarm's state (raised, acknowledged, cleared), see
    :mod:`controller.ops.alarms`; ``time_s`` is wall-clock Unix seconds."""

    time_s: float
    alarm_id: int
    code: str
    severity: str
    action: str
    state: str
    text: str


Record = ObjectRecord | DefectRecord | RecipeChangeRecord | EventRecord | AlarmRecord


@dataclass(frozen=True)
class WriterStats:
    """A snapshot of the writer's counters (all counts of records).

    Attributes:
        run_id: this run's id in the ``runs`` table.
        queued: records waiting in the queue.
        pending: records taken from the queue but not yet committed.
        written: records committed.
        dropped: records refused by :meth:`RecordWriter.put` (queue full or closed)
            or abandoned at close.
        rejected: records the database refused one by one (a bug, not the disk).
        commits: transactions committed.
        alarm: the writer cannot write (disk full, I/O error) and is buffering.
        last_error: text of the last error, empty when there was none.
    """

    run_id: int
    queued: int
    pending: int
    written: int
    dropped: int
    rejected: int
    commits: int
    alarm: bool
    last_error: str


class RecordsError(RuntimeError):
    """The records database cannot be opened or has an unknown schema."""


class _Flush:
    __slots__ = ("done",)

    def __init__(self) -> None:
        self.done = threading.Event()


_WAKE = object()
_INTERRUPTED_TEXT: Final = {
    ObjectReason.DAEMON_STOPPED: "the daemon stopped while the object was on the belt",
    ObjectReason.SCAN_DIED: "the scan process died while the object was in the cell",
}

_SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    run_id INTEGER PRIMARY KEY AUTOINCREMENT,
    started_at_s REAL NOT NULL,
    pid INTEGER NOT NULL,
    recipe TEXT NOT NULL DEFAULT '',
    ended_at_s REAL,
    clean_stop INTEGER NOT NULL DEFAULT 0,
    dropped INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS objects (
    run_id INTEGER NOT NULL,
    object_id INTEGER NOT NULL,
    recipe TEXT NOT NULL,
    status TEXT NOT NULL,
    triggered_at_mm REAL NOT NULL,
    latch_counts INTEGER NOT NULL,
    triggered_at_s REAL NOT NULL,
    length_mm REAL,
    flags TEXT NOT NULL DEFAULT '',
    defects_seen INTEGER NOT NULL DEFAULT 0,
    defects_treated INTEGER NOT NULL DEFAULT 0,
    defects_missed INTEGER NOT NULL DEFAULT 0,
    left_at_s REAL,
    reason TEXT NOT NULL DEFAULT '',
    detail TEXT NOT NULL DEFAULT '',
    lot TEXT NOT NULL DEFAULT '',
    shift TEXT NOT NULL DEFAULT '',
    operator TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (run_id, object_id)
);
CREATE INDEX IF NOT EXISTS objects_status ON objects (status);
CREATE TABLE IF NOT EXISTS defects (
    run_id INTEGER NOT NULL,
    object_id INTEGER NOT NULL,
    defect_id INTEGER NOT NULL,
    class TEXT NOT NULL,
    treatment TEXT NOT NULL,
    x_mm REAL NOT NULL,
    y_mm REAL NOT NULL,
    z_mm REAL NOT NULL,
    outcome TEXT NOT NULL,
    reason TEXT NOT NULL DEFAULT '',
    detail TEXT NOT NULL DEFAULT '',
    time_s REAL NOT NULL,
    scan_t_s REAL,
    radius_mm REAL,
    area_mm2 REAL,
    confidence REAL,
    source TEXT NOT NULL DEFAULT '',
    bundle TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (run_id, object_id, defect_id)
);
CREATE TABLE IF NOT EXISTS recipe_changes (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER NOT NULL,
    time_s REAL NOT NULL,
    old_recipe TEXT NOT NULL,
    new_recipe TEXT NOT NULL,
    accepted INTEGER NOT NULL,
    first_object_id INTEGER,
    text TEXT NOT NULL DEFAULT ''
);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER NOT NULL,
    time_s REAL NOT NULL,
    kind TEXT NOT NULL,
    code TEXT NOT NULL DEFAULT '',
    text TEXT NOT NULL,
    object_id INTEGER
);
CREATE TABLE IF NOT EXISTS alarms (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER NOT NULL,
    time_s REAL NOT NULL,
    alarm_id INTEGER NOT NULL,
    code TEXT NOT NULL,
    severity TEXT NOT NULL,
    action TEXT NOT NULL,
    state TEXT NOT NULL,
    text TEXT NOT NULL DEFAULT ''
);
"""

_MIGRATE_1_TO_2 = """
ALTER TABLE objects ADD COLUMN detail TEXT NOT NULL DEFAULT '';
UPDATE objects SET detail = reason,
    reason = CASE WHEN reason = '' THEN ''
                  WHEN reason = 'the run ended while the object was in the cell'
                      THEN 'daemon_died'
                  ELSE 'legacy' END;
ALTER TABLE defects ADD COLUMN detail TEXT NOT NULL DEFAULT '';
ALTER TABLE defects ADD COLUMN scan_t_s REAL;
UPDATE defects SET detail = reason,
    reason = CASE WHEN reason = '' THEN '' ELSE 'legacy' END,
    scan_t_s = time_s,
    time_s = time_s + coalesce(
        (SELECT started_at_s FROM runs WHERE runs.run_id = defects.run_id), 0.0);
ALTER TABLE events ADD COLUMN code TEXT NOT NULL DEFAULT '';
ALTER TABLE events ADD COLUMN object_id INTEGER;
UPDATE events SET kind = 'stopped' WHERE kind = 'info';
"""

_MIGRATE_2_TO_3 = """
ALTER TABLE objects ADD COLUMN lot TEXT NOT NULL DEFAULT '';
ALTER TABLE objects ADD COLUMN shift TEXT NOT NULL DEFAULT '';
ALTER TABLE objects ADD COLUMN operator TEXT NOT NULL DEFAULT '';
ALTER TABLE defects ADD COLUMN radius_mm REAL;
ALTER TABLE defects ADD COLUMN area_mm2 REAL;
ALTER TABLE defects ADD COLUMN confidence REAL;
ALTER TABLE defects ADD COLUMN source TEXT NOT NULL DEFAULT '';
ALTER TABLE defects ADD COLUMN bundle TEXT NOT NULL DEFAULT '';
"""

_UPSERT_OBJECT = """
INSERT INTO objects (run_id, object_id, recipe, status, triggered_at_mm, latch_counts,
    triggered_at_s, length_mm, flags, defects_seen, defects_treated, defects_missed,
    left_at_s, reason, detail, lot, shift, operator)
VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
ON CONFLICT (run_id, object_id) DO UPDATE SET
    recipe = excluded.recipe, status = excluded.status,
    triggered_at_mm = excluded.triggered_at_mm, latch_counts = excluded.latch_counts,
    triggered_at_s = excluded.triggered_at_s, length_mm = excluded.length_mm,
    flags = excluded.flags, defects_seen = excluded.defects_seen,
    defects_treated = excluded.defects_treated, defects_missed = excluded.defects_missed,
    left_at_s = excluded.left_at_s, reason = excluded.reason, detail = excluded.detail,
    lot = excluded.lot, shift = excluded.shift, operator = excluded.operator
"""

_UPSERT_DEFECT = """
INSERT INTO defects (run_id, object_id, defect_id, class, treatment, x_mm, y_mm, z_mm,
    outcome, reason, detail, time_s, scan_t_s, radius_mm, area_mm2, confidence, source,
    bundle)
VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
ON CONFLICT (run_id, object_id, defect_id) DO UPDATE SET
    class = excluded.class, treatment = excluded.treatment, x_mm = excluded.x_mm,
    y_mm = excluded.y_mm, z_mm = excluded.z_mm, outcome = excluded.outcome,
    reason = excluded.reason, detail = excluded.detail, time_s = excluded.time_s,
    scan_t_s = excluded.scan_t_s, radius_mm = excluded.radius_mm,
    area_mm2 = excluded.area_mm2, confidence = excluded.confidence,
    source = excluded.source, bundle = excluded.bundle
"""


def connect(
    path: str | Path, *, synchronous: str = "FULL", timeout_s: float = 5.0
) -> sqlite3.Connection:
    """Open ``path`` in WAL mode with the schema in place; raise :class:`RecordsError`.

    The connection is in autocommit mode (``isolation_level=None``): callers issue
    ``BEGIN``/``COMMIT`` themselves. ``timeout_s`` is SQLite's busy timeout.
    """
    if synchronous.upper() not in ("NORMAL", "FULL", "EXTRA"):
        raise RecordsError(f"{path}: synchronous = {synchronous!r}: must be NORMAL, FULL or EXTRA")
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(
            str(p), timeout=timeout_s, isolation_level=None, check_same_thread=False
        )
    except (OSError, sqlite3.Error) as exc:
        raise RecordsError(f"{path}: cannot open the records database: {exc}") from None
    try:
        mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            raise RecordsError(f"{path}: journal_mode = {mode}: WAL is required")
        conn.execute(f"PRAGMA synchronous={synchronous.upper()}")
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        if version > SCHEMA_VERSION:
            raise RecordsError(
                f"{path}: records of schema version {version}, newer than this program's"
                f" {SCHEMA_VERSION}; refusing to write them (use the program that wrote"
                " them, or another ops.records_path)"
            )
        conn.execute("BEGIN IMMEDIATE")
        # Read again inside the write lock: another process may have migrated meanwhile.
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        migrations = {1: _MIGRATE_1_TO_2, 2: _MIGRATE_2_TO_3}
        while 0 < version < SCHEMA_VERSION:
            for statement in migrations[version].split(";"):
                if statement.strip():
                    conn.execute(statement)
            version += 1
        for statement in _SCHEMA.split(";"):
            if statement.strip():
                conn.execute(statement)
        conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        conn.execute("COMMIT")
    except sqlite3.Error as exc:
        conn.close()
        raise RecordsError(f"{path}: cannot prepare the records database: {exc}") from None
    except RecordsError:
        conn.close()
        raise
    return conn


def latest_context(path: str | Path) -> dict[str, str]:
    """The quality context (lot, shift, operator) last set in the records at ``path``
    (any run): ``{"lot": ..., "shift": ..., "operator": ...}``, ``""`` for one never set.

    Raises :class:`RecordsError` when the database cannot be read.
    """
    out = dict.fromkeys(CONTEXT_KINDS, "")
    try:
        conn = sqlite3.connect(f"file:{Path(path)}?mode=ro", uri=True, timeout=5.0)
    except sqlite3.Error as exc:
        raise RecordsError(f"{path}: cannot read the records: {exc}") from None
    try:
        for key, kind in CONTEXT_KINDS.items():
            row = conn.execute(
                "SELECT text FROM events WHERE kind = ? ORDER BY id DESC LIMIT 1", (kind,)
            ).fetchone()
            if row is not None:
                out[key] = str(row[0])
    except sqlite3.Error as exc:
        raise RecordsError(f"{path}: cannot read the records: {exc}") from None
    finally:
        conn.close()
    return out


def integrity_check(path: str | Path) -> str:
    """``PRAGMA integrity_check`` of the database at ``path`` ("ok" when sound)."""
    conn = sqlite3.connect(str(path), timeout=5.0)
    try:
        rows = conn.execute("PRAGMA integrity_check").fetchall()
    finally:
        conn.close()
    return "\n".join(str(r[0]) for r in rows)


def _is_transient(exc: sqlite3.Error) -> bool:
    """Errors of the medium (full, I/O, locked): retry the same batch later."""
    return isinstance(exc, sqlite3.OperationalError)


class RecordWriter:
    """Writes records to SQLite from its own thread; :meth:`put` never blocks.

    Args:
        path: the database file (its folder is created).
        queue_size: bound of the in-memory queue, records.
        batch_max: records per transaction at most.
        retry_s: seconds between attempts while the database cannot be written.
        synchronous: SQLite ``synchronous`` (``FULL`` or ``NORMAL``, see the module doc).
        recipe: the recipe the run starts with (stored in ``runs``).
        max_page_count: cap the database at this many pages (``PRAGMA max_page_count``;
            ``None`` = SQLite's limit); see :meth:`set_size_limit`.
        on_commit: called from the writer thread after each commit with the records
            it committed; exceptions from it are logged and ignored.

    Raises:
        RecordsError: the database cannot be opened or prepared.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        queue_size: int = 10_000,
        batch_max: int = 256,
        retry_s: float = 1.0,
        synchronous: str = "FULL",
        recipe: str = "",
        max_page_count: int | None = None,
        on_commit: Callable[[Sequence[Record]], None] | None = None,
    ) -> None:
        if queue_size < 1 or batch_max < 1 or retry_s <= 0:
            raise ValueError("queue_size and batch_max must be >= 1 and retry_s > 0")
        self.path = Path(path)
        self._synchronous = synchronous
        self._conn = connect(self.path, synchronous=synchronous)
        self._default_max_pages = int(self._conn.execute("PRAGMA max_page_count").fetchone()[0])
        self._size_limit: int | None = max_page_count
        self._applied_limit: int | None = None
        try:
            cur = self._conn.execute(
                "INSERT INTO runs (started_at_s, pid, recipe) VALUES (?, ?, ?)",
                (time.time(), os.getpid(), recipe),
            )
        except sqlite3.Error as exc:
            self._conn.close()
            raise RecordsError(f"{path}: cannot start a run: {exc}") from None
        self.run_id = int(cur.lastrowid or 0)
        self._queue: queue.Queue[object] = queue.Queue(maxsize=queue_size)
        self._batch_max = batch_max
        self._retry_s = retry_s
        self._on_commit = on_commit
        self._lock = threading.Lock()
        self._dropped = 0
        self._rejected = 0
        self._written = 0
        self._commits = 0
        self._pending = 0
        self._alarm = False
        self._dropped_at_alarm = 0
        self._abandoned = 0
        self._last_error = ""
        self._events: deque[EventRecord] = deque(maxlen=256)
        self._closing = threading.Event()
        self._closed = False
        self._interrupted_reason = ObjectReason.DAEMON_STOPPED
        self._thread = threading.Thread(target=self._run, name="records-writer", daemon=True)
        self._thread.start()

    # -- the producer side (any thread, never blocks) -------------------------------

    def put(self, record: Record) -> bool:
        """Queue ``record``; ``False`` (and counted as dropped) when full or closed."""
        if not self._closed:
            try:
                self._queue.put_nowait(record)
                return True
            except queue.Full:
                pass
        with self._lock:
            self._dropped += 1
        return False

    def stats(self) -> WriterStats:
        """The counters now (cheap; safe from any thread)."""
        with self._lock:
            return WriterStats(
                run_id=self.run_id,
                queued=self._queue.qsize(),
                pending=self._pending,
                written=self._written,
                dropped=self._dropped,
                rejected=self._rejected,
                commits=self._commits,
                alarm=self._alarm,
                last_error=self._last_error,
            )

    @property
    def alarm(self) -> bool:
        """True while records cannot be written (disk full, I/O error)."""
        return self._alarm

    def take_events(self) -> list[EventRecord]:
        """Alarm events raised by the writer since the last call (for the cell to log)."""
        out: list[EventRecord] = []
        while True:
            try:
                out.append(self._events.popleft())
            except IndexError:
                return out

    def set_size_limit(self, max_page_count: int | None) -> None:
        """Cap the database at ``max_page_count`` pages (``None``: no cap); applied
        by the writer before its next transaction."""
        self._size_limit = max_page_count
        with contextlib.suppress(queue.Full):
            self._queue.put_nowait(_WAKE)

    # -- the owner side (not the cyclic task: these wait) ---------------------------

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until everything queued before the call is committed; ``False`` on timeout."""
        if self._closed:
            return self._queue.empty() and self._pending == 0
        marker = _Flush()
        deadline = time.monotonic() + timeout_s
        try:
            self._queue.put(marker, timeout=max(timeout_s, 0.0))
        except queue.Full:
            return False
        return marker.done.wait(max(deadline - time.monotonic(), 0.0))

    def close(
        self, timeout_s: float = 5.0, interrupted: ObjectReason = ObjectReason.DAEMON_STOPPED
    ) -> bool:
        """Commit what is queued, close the objects left in flight, end the run and
        stop the thread.

        Objects of this run still ``in_flight`` once everything is written (on the belt
        when the cell stopped) become ``interrupted`` with the reason ``interrupted``.
        Returns ``True`` when every accepted record was committed. Records still
        unwritten when the writer gives up (the disk stays full, or ``timeout_s``
        seconds pass) are counted as dropped. Idempotent.
        """
        if not self._closed:
            self._interrupted_reason = ObjectReason(interrupted)
            self._closed = True
            self._closing.set()
            with contextlib.suppress(queue.Full):
                self._queue.put_nowait(_WAKE)
        self._thread.join(timeout_s)
        return not self._thread.is_alive() and self._abandoned == 0

    def mark_interrupted(self) -> int:
        """Mark objects left ``in_flight`` by earlier runs as ``interrupted``.

        Uses its own connection (safe while the writer thread runs); returns how many
        objects were marked. Raises :class:`RecordsError` when the database fails.
        """
        conn = connect(self.path, synchronous=self._synchronous)
        try:
            conn.execute("BEGIN IMMEDIATE")
            cur = conn.execute(
                "UPDATE objects SET status = ?, reason = ?, detail = ?"
                " WHERE status = ? AND run_id < ?",
                (
                    ObjectStatus.INTERRUPTED.value,
                    ObjectReason.DAEMON_DIED.value,
                    "the run ended without closing its records while the object was in the cell",
                    ObjectStatus.IN_FLIGHT.value,
                    self.run_id,
                ),
            )
            conn.execute("COMMIT")
            return int(cur.rowcount)
        except sqlite3.Error as exc:
            raise RecordsError(f"{self.path}: cannot mark interrupted objects: {exc}") from None
        finally:
            conn.close()

    def __enter__(self) -> RecordWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the writer thread --------------------------------------------------------

    def _run(self) -> None:
        batch: list[Record] = []
        markers: list[_Flush] = []
        clean = True
        try:
            while True:
                if not batch and not markers:
                    if self._closing.is_set() and self._queue.empty():
                        break
                    self._gather(batch, markers, block=True)
                    continue
                if self._commit(batch):
                    batch.clear()
                    for m in markers:
                        m.done.set()
                    markers.clear()
                elif self._closing.is_set():
                    clean = False  # the last attempt failed: give up what is left
                    break
                else:
                    self._closing.wait(self._retry_s)
        except Exception as exc:  # never die silently: say why and stop
            log.exception("records writer failed")
            self._set_error(f"writer stopped: {exc}")
            clean = False
        finally:
            lost = len(batch) + self._drain_count()
            with self._lock:
                self._dropped += lost
                self._abandoned = lost
                self._pending = 0
            self._end_run(clean=clean and lost == 0)
            self._conn.close()

    def _gather(self, batch: list[Record], markers: list[_Flush], *, block: bool) -> None:
        """Move up to ``batch_max`` records from the queue into ``batch``.

        Stops early at a flush marker so that the flush covers exactly what was
        queued before it.
        """
        first = True
        while len(batch) < self._batch_max:
            try:
                item = (
                    self._queue.get(timeout=0.2) if (block and first) else self._queue.get_nowait()
                )
            except queue.Empty:
                break
            first = False
            if isinstance(item, _Flush):
                markers.append(item)
                break
            if item is _WAKE:
                continue
            batch.append(item)  # type: ignore[arg-type]
        with self._lock:
            self._pending = len(batch)

    def _apply_size_limit(self) -> None:
        want = self._size_limit if self._size_limit is not None else self._default_max_pages
        if want != self._applied_limit:
            self._conn.execute(f"PRAGMA max_page_count = {int(want)}")
            self._applied_limit = want

    def _commit(self, batch: list[Record]) -> bool:
        """Write ``batch`` in one transaction; ``False`` when the medium failed."""
        if not batch:
            return True
        try:
            self._apply_size_limit()
            self._conn.execute("BEGIN")
            for r in batch:
                self._write(r)
            self._conn.execute("COMMIT")
        except sqlite3.Error as exc:
            self._rollback()
            if _is_transient(exc):
                self._raise_alarm(exc)
                return False
            return self._commit_one_by_one(batch)
        except (TypeError, ValueError, OverflowError, AttributeError):
            self._rollback()
            return self._commit_one_by_one(batch)
        self._committed(batch)
        return True

    def _commit_one_by_one(self, batch: list[Record]) -> bool:
        """A record the database refuses must not hold up the others.

        On a medium error ``batch`` keeps only what is still unwritten.
        """
        good: list[Record] = []
        for i, r in enumerate(batch):
            try:
                self._conn.execute("BEGIN")
                self._write(r)
                self._conn.execute("COMMIT")
                good.append(r)
            except sqlite3.Error as exc:
                self._rollback()
                if _is_transient(exc):
                    self._committed(good)
                    del batch[:i]
                    with self._lock:
                        self._pending = len(batch)
                    self._raise_alarm(exc)
                    return False
                self._reject(r, exc)
            except (TypeError, ValueError, OverflowError, AttributeError) as exc:
                self._rollback()
                self._reject(r, exc)
        self._committed(good)
        with self._lock:
            self._pending = 0
        return True

    def _reject(self, record: object, exc: BaseException) -> None:
        log.error("record refused by the database: %r: %s", record, exc)
        with self._lock:
            self._rejected += 1
        self._set_error(f"record refused: {type(record).__name__}: {exc}")

    def _rollback(self) -> None:
        with contextlib.suppress(sqlite3.Error):
            if self._conn.in_transaction:
                self._conn.execute("ROLLBACK")

    def _committed(self, records: list[Record]) -> None:
        if not records:
            return
        with self._lock:
            self._written += len(records)
            self._commits += 1
            self._pending = 0
            was_alarm = self._alarm
            self._alarm = False
            dropped_meanwhile = self._dropped - self._dropped_at_alarm
        if was_alarm:
            text = (
                f"records: writing again; {dropped_meanwhile} record(s) dropped during the outage"
            )
            log.warning(text)
            ev = EventRecord(time.time(), "alarm_cleared", text, "records_write")
            self._events.append(ev)
            with contextlib.suppress(sqlite3.Error):
                self._conn.execute(
                    "INSERT INTO events (run_id, time_s, kind, code, text) VALUES (?, ?, ?, ?, ?)",
                    (self.run_id, ev.time_s, ev.kind, ev.code, ev.text),
                )
        if self._on_commit is not None:
            try:
                self._on_commit(records)
            except Exception:
                log.exception("records on_commit callback failed")

    def _raise_alarm(self, exc: sqlite3.Error) -> None:
        text = f"records: cannot write {self.path}: {exc}; buffering in memory"
        with self._lock:
            first = not self._alarm
            self._alarm = True
            self._last_error = str(exc)
            if first:
                self._dropped_at_alarm = self._dropped
        if first:
            log.error(text)
            self._events.append(EventRecord(time.time(), "alarm", text, "records_write"))

    def _set_error(self, text: str) -> None:
        with self._lock:
            self._last_error = text

    def _write(self, r: Record) -> None:
        c = self._conn
        if isinstance(r, ObjectRecord):
            c.execute(
                _UPSERT_OBJECT,
                (
                    self.run_id,
                    int(r.object_id),
                    r.recipe,
                    ObjectStatus(r.status).value,
                    float(r.triggered_at_mm),
                    int(r.latch_counts),
                    float(r.triggered_at_s),
                    None if r.length_mm is None else float(r.length_mm),
                    ",".join(r.flags),
                    int(r.defects_seen),
                    int(r.defects_treated),
                    int(r.defects_missed),
                    None if r.left_at_s is None else float(r.left_at_s),
                    r.reason,
                    r.detail,
                    r.lot,
                    r.shift,
                    r.operator,
                ),
            )
        elif isinstance(r, DefectRecord):
            c.execute(
                _UPSERT_DEFECT,
                (
                    self.run_id,
                    int(r.object_id),
                    int(r.defect_id),
                    r.defect_class,
                    str(r.treatment),
                    float(r.x_mm),
                    float(r.y_mm),
                    float(r.z_mm),
                    DefectOutcome(r.outcome).value,
                    r.reason,
                    r.detail,
                    float(r.time_s),
                    None if r.scan_t_s is None else float(r.scan_t_s),
                    None if r.radius_mm is None else float(r.radius_mm),
                    None if r.area_mm2 is None else float(r.area_mm2),
                    None if r.confidence is None else float(r.confidence),
                    r.source,
                    r.bundle,
                ),
            )
        elif isinstance(r, RecipeChangeRecord):
            c.execute(
                "INSERT INTO recipe_changes (run_id, time_s, old_recipe, new_recipe, accepted,"
                " first_object_id, text) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (
                    self.run_id,
                    float(r.time_s),
                    r.old_recipe,
                    r.new_recipe,
                    1 if r.accepted else 0,
                    r.first_object_id,
                    r.text,
                ),
            )
        elif isinstance(r, EventRecord):
            c.execute(
                "INSERT INTO events (run_id, time_s, kind, code, text, object_id)"
                " VALUES (?, ?, ?, ?, ?, ?)",
                (self.run_id, float(r.time_s), r.kind, r.code, r.text, r.object_id),
            )
        elif isinstance(r, AlarmRecord):
            c.execute(
                "INSERT INTO alarms (run_id, time_s, alarm_id, code, severity, action, state,"
                " text) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    self.run_id,
                    float(r.time_s),
                    int(r.alarm_id),
                    r.code,
                    r.severity,
                    r.action,
                    r.state,
                    r.text,
                ),
            )
        else:
            raise TypeError(f"not a record: {type(r).__name__}")

    def _drain_count(self) -> int:
        n = 0
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return n
            if isinstance(item, _Flush):
                continue
            if item is not _WAKE:
                n += 1

    def _end_run(self, *, clean: bool) -> None:
        with contextlib.suppress(sqlite3.Error):
            self._rollback()
            reason = self._interrupted_reason
            self._conn.execute(
                "UPDATE objects SET status = ?, reason = ?, detail = ?"
                " WHERE run_id = ? AND status = ?",
                (
                    ObjectStatus.INTERRUPTED.value,
                    reason.value,
                    _INTERRUPTED_TEXT.get(reason, reason.value),
                    self.run_id,
                    ObjectStatus.IN_FLIGHT.value,
                ),
            )
        with contextlib.suppress(sqlite3.Error):
            self._conn.execute(
                "UPDATE runs SET ended_at_s = ?, clean_stop = ?, dropped = ? WHERE run_id = ?",
                (time.time(), 1 if clean else 0, self._dropped, self.run_id),
            )
