"""The production records agree with docs/operations.md: Unix times, reason codes apart
from their text, event kinds as documented, the schema table and the live schema, and
the migration of schema 1 files."""

from __future__ import annotations

import re
import sqlite3
from pathlib import Path

from controller.cell.events import CellEvent, EventKind, MissReason, UninspectedReason
from controller.ops.records import (
    DEFECT_REASONS,
    EVENT_KINDS,
    OBJECT_REASONS,
    SCHEMA_VERSION,
    RecordWriter,
)
from controller.ops.records_bridge import RecordsBridge

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "operations.md"
WALL = 1_766_000_000.0  # a Unix time in 2025


def rows(path: Path, sql: str) -> list[tuple[object, ...]]:
    conn = sqlite3.connect(str(path))
    try:
        return conn.execute(sql).fetchall()
    finally:
        conn.close()


Reason = MissReason | UninspectedReason | None


def ev(kind: EventKind, t_s: float, obj: int = 0, defect: int = -1, text: str = "",
       reason: Reason = None, **data: object) -> CellEvent:  # fmt: skip
    return CellEvent(kind, t_s, 0.0, obj, defect, text, tuple(sorted(data.items())), reason)


def produce(db: Path) -> None:
    """Three objects through the bridge as the scan reports them (times on the scan's
    clock, seconds since its start; the wall clock is ``WALL`` + that)."""
    clock = [WALL]
    with RecordWriter(db, recipe="potato") as w:
        bridge = RecordsBridge(w.put, wall=lambda: clock[0])
        events: list[CellEvent] = []
        for i in (1, 2, 3):
            events.append(ev(EventKind.TRIGGERED, 1.0 * i, i, recipe="potato", s0_mm=10.0 * i))
        geo = {"defect_class": "dark_spot", "treatment": "water_jet"}
        events += [
            ev(EventKind.DEFECT_MISSED, 4.0, 1, 0, "infeasible: needs 1016 ms, 474 ms left",
               MissReason.INFEASIBLE, **geo),
            ev(EventKind.DEFECT_MISSED, 4.1, 1, 1, "infeasible: needs 980 ms, 402 ms left",
               MissReason.INFEASIBLE, **geo),
            ev(EventKind.DEFECT_MISSED, 4.2, 2, 0,
               "cycles lost during treatment: 3 scan(s) did not run", MissReason.CYCLES_LOST,
               **geo),
            ev(EventKind.DEFECT_TREATED, 4.3, 2, 1, **geo),
            ev(EventKind.DEFECT_IGNORED, 4.4, 2, 2, "class dent is not treated by recipe potato",
               defect_class="dent", treatment="ignore"),
            ev(EventKind.UNINSPECTED, 4.5, 3, text="vision worker crashed (restarted)",
               reason=UninspectedReason.VISION),
            ev(EventKind.LEFT_WINDOW, 5.0, 1, status="ok", seen=2, missed=2),
            ev(EventKind.LEFT_WINDOW, 5.1, 3, text="vision worker crashed (restarted)",
               status="uninspected"),
            ev(EventKind.DIVERTED, 5.2, 3, text="uninspected"),
            ev(EventKind.FAULT, 6.0, text="guard door open", code="guard_open"),
        ]  # fmt: skip
        for e in events:
            clock[0] = WALL + e.t_s
            bridge.feed((e,))
        assert w.flush(10.0)
        assert (bridge.done, bridge.left_uninspected) == (1, 1)


def test_defect_times_are_unix_seconds_and_the_scan_clock_is_kept_beside(tmp_path: Path) -> None:
    db = tmp_path / "p.sqlite"
    produce(db)
    got = rows(db, "SELECT object_id, defect_id, time_s, scan_t_s FROM defects ORDER BY 1, 2")
    assert [(o, d, round(t - WALL, 3), s) for o, d, t, s in got] == [  # type: ignore[operator]
        (1, 0, 4.0, 4.0), (1, 1, 4.1, 4.1), (2, 0, 4.2, 4.2), (2, 1, 4.3, 4.3), (2, 2, 4.4, 4.4),
    ]  # fmt: skip


def test_group_by_reason_gives_one_row_per_reason(tmp_path: Path) -> None:
    db = tmp_path / "p.sqlite"
    produce(db)
    sql = "SELECT outcome, reason, count(*) FROM defects GROUP BY 1, 2 ORDER BY 1, 2"
    assert rows(db, sql) == [
        ("ignored", "class_ignored", 1),
        ("missed", "cycles_lost", 1),
        ("missed", "infeasible", 2),
        ("treated", "", 1),
    ]
    assert rows(db, "SELECT detail FROM defects WHERE object_id = 1 AND defect_id = 0") == [
        ("infeasible: needs 1016 ms, 474 ms left",)
    ]
    assert rows(db, "SELECT object_id, status, reason, detail FROM objects ORDER BY 1") == [
        (1, "done", "", ""),
        (2, "interrupted", "daemon_stopped",
         "the daemon stopped while the object was on the belt"),
        (3, "uninspected", "vision", "vision worker crashed (restarted)"),
    ]  # fmt: skip
    assert rows(db, "SELECT kind, code, text, object_id FROM events ORDER BY id") == [
        ("uninspected", "vision", "vision worker crashed (restarted)", 3),
        ("diverted", "uninspected", "uninspected", 3),
        ("fault", "guard_open", "guard door open", None),
    ]
    for (r,) in rows(db, "SELECT DISTINCT reason FROM defects WHERE reason != ''"):
        assert r in DEFECT_REASONS
    for (r,) in rows(db, "SELECT DISTINCT reason FROM objects WHERE reason != ''"):
        assert r in OBJECT_REASONS


# -- the documentation ----------------------------------------------------------------


def doc_section(title: str) -> str:
    text = DOC.read_text()
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start : end if end > 0 else None]


def doc_tables() -> dict[str, list[str]]:
    """Table name -> its documented columns, from the "### Table `name`" blocks."""
    out: dict[str, list[str]] = {}
    sec = doc_section("Production records")
    for m in re.finditer(r"^### Table `(\w+)`\n(.*?)(?=^####? |\Z)", sec, re.S | re.M):
        cols: list[str] = []
        for cell in re.findall(r"^\| (`\w+`(?:, `\w+`)*) \|", m.group(2), re.M):
            cols += re.findall(r"`(\w+)`", cell)
        out[m.group(1)] = cols
    return out


def doc_codes(heading: str) -> list[str]:
    sec = doc_section("Production records")
    m = re.search(rf"^#### {re.escape(heading)}\n(.*?)(?=^###|\Z)", sec, re.S | re.M)
    assert m, heading
    return re.findall(r"^\| `(\w+)` \|", m.group(1), re.M)


def test_the_documented_schema_is_the_live_schema(tmp_path: Path) -> None:
    db = tmp_path / "p.sqlite"
    RecordWriter(db).close()
    conn = sqlite3.connect(str(db))
    try:
        live = {
            t: [c[1] for c in conn.execute(f"PRAGMA table_info({t})")]
            for (t,) in conn.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%'"
            )
        }
        (version,) = conn.execute("PRAGMA user_version").fetchone()
    finally:
        conn.close()
    assert doc_tables() == live
    assert version == SCHEMA_VERSION
    assert f"schema version {SCHEMA_VERSION}" in doc_section("Production records")


def test_the_documented_codes_are_the_codes_written() -> None:
    assert doc_codes("`events.kind`") == list(EVENT_KINDS)
    assert sorted(doc_codes("`defects.reason`")) == sorted(DEFECT_REASONS)
    assert sorted(doc_codes("`objects.reason`")) == sorted(OBJECT_REASONS)


# -- schema 1 files ----------------------------------------------------------------------

SCHEMA_1 = """
CREATE TABLE runs (run_id INTEGER PRIMARY KEY AUTOINCREMENT, started_at_s REAL NOT NULL,
    pid INTEGER NOT NULL, recipe TEXT NOT NULL DEFAULT '', ended_at_s REAL,
    clean_stop INTEGER NOT NULL DEFAULT 0, dropped INTEGER NOT NULL DEFAULT 0);
CREATE TABLE objects (run_id INTEGER NOT NULL, object_id INTEGER NOT NULL,
    recipe TEXT NOT NULL, status TEXT NOT NULL, triggered_at_mm REAL NOT NULL,
    latch_counts INTEGER NOT NULL, triggered_at_s REAL NOT NULL, length_mm REAL,
    flags TEXT NOT NULL DEFAULT '', defects_seen INTEGER NOT NULL DEFAULT 0,
    defects_treated INTEGER NOT NULL DEFAULT 0, defects_missed INTEGER NOT NULL DEFAULT 0,
    left_at_s REAL, reason TEXT NOT NULL DEFAULT '', PRIMARY KEY (run_id, object_id));
CREATE INDEX objects_status ON objects (status);
CREATE TABLE defects (run_id INTEGER NOT NULL, object_id INTEGER NOT NULL,
    defect_id INTEGER NOT NULL, class TEXT NOT NULL, treatment TEXT NOT NULL,
    x_mm REAL NOT NULL, y_mm REAL NOT NULL, z_mm REAL NOT NULL, outcome TEXT NOT NULL,
    reason TEXT NOT NULL DEFAULT '', time_s REAL NOT NULL,
    PRIMARY KEY (run_id, object_id, defect_id));
CREATE TABLE recipe_changes (id INTEGER PRIMARY KEY AUTOINCREMENT, run_id INTEGER NOT NULL,
    time_s REAL NOT NULL, old_recipe TEXT NOT NULL, new_recipe TEXT NOT NULL,
    accepted INTEGER NOT NULL, first_object_id INTEGER, text TEXT NOT NULL DEFAULT '');
CREATE TABLE events (id INTEGER PRIMARY KEY AUTOINCREMENT, run_id INTEGER NOT NULL,
    time_s REAL NOT NULL, kind TEXT NOT NULL, text TEXT NOT NULL);
INSERT INTO runs VALUES (1, 1766000000.0, 42, 'potato', 1766000100.0, 1, 0);
INSERT INTO objects VALUES (1, 1, 'potato', 'uninspected', 0, 0, 1766000001.0, 70, '',
    0, 0, 0, 1766000005.0, 'vision worker crashed (restarted)');
INSERT INTO objects VALUES (1, 2, 'potato', 'interrupted', 0, 0, 1766000002.0, 70, '',
    0, 0, 0, NULL, 'the run ended while the object was in the cell');
INSERT INTO defects VALUES (1, 3, 0, 'dent', 'mill', 1, 2, 3, 'missed',
    'infeasible: needs 1016 ms, 474 ms left', 12.5);
INSERT INTO events VALUES (1, 1, 1766000100.0, 'info', 'stopped in state STOPPED');
PRAGMA user_version = 1;
"""


def test_a_schema_1_file_is_migrated_in_place(tmp_path: Path) -> None:
    db = tmp_path / "old.sqlite"
    conn = sqlite3.connect(str(db))
    conn.executescript(SCHEMA_1)
    conn.close()
    RecordWriter(db).close()
    assert rows(db, "PRAGMA user_version") == [(SCHEMA_VERSION,)]
    assert rows(db, "SELECT object_id, reason, detail FROM objects WHERE run_id = 1") == [
        (1, "legacy", "vision worker crashed (restarted)"),
        (2, "daemon_died", "the run ended while the object was in the cell"),
    ]
    assert rows(db, "SELECT reason, detail, time_s, scan_t_s FROM defects") == [
        ("legacy", "infeasible: needs 1016 ms, 474 ms left", 1766000012.5, 12.5)
    ]
    assert rows(db, "SELECT kind, code, text FROM events WHERE run_id = 1") == [
        ("stopped", "", "stopped in state STOPPED")
    ]
    assert rows(db, "SELECT count(*) FROM runs") == [(2,)]


def test_a_schema_2_file_gains_the_quality_columns(tmp_path: Path) -> None:
    """A file of schema 2 (before the quality records) keeps its rows and gains the
    columns of the lot, shift, operator and of each defect's size and source."""
    db = tmp_path / "v2.sqlite"
    conn = sqlite3.connect(str(db))
    conn.executescript(SCHEMA_1)
    conn.close()
    RecordWriter(db).close()  # 1 -> 3; now strip it back to what schema 2 had
    conn = sqlite3.connect(str(db))
    for table, cols in (
        ("objects", ("lot", "shift", "operator")),
        ("defects", ("radius_mm", "area_mm2", "confidence", "source", "bundle")),
    ):
        for col in cols:
            conn.execute(f"ALTER TABLE {table} DROP COLUMN {col}")
    conn.execute("PRAGMA user_version = 2")
    conn.commit()
    conn.close()
    RecordWriter(db).close()
    assert rows(db, "PRAGMA user_version") == [(SCHEMA_VERSION,)]
    assert rows(db, "SELECT object_id, reason, lot, shift, operator FROM objects"
                " WHERE run_id = 1 ORDER BY 1") == [
        (1, "legacy", "", "", ""), (2, "daemon_died", "", "", "")
    ]  # fmt: skip
    assert rows(db, "SELECT radius_mm, area_mm2, confidence, source, bundle FROM defects") == [
        (None, None, None, "", "")
    ]


def test_diverted_objects_are_counted_per_reason(tmp_path: Path) -> None:
    """What OPC UA's Admin/DivertReason and the counters message report: an object
    diverted for both reasons counts under each, once."""
    with RecordWriter(tmp_path / "p.sqlite", recipe="potato") as w:
        bridge = RecordsBridge(w.put, wall=lambda: WALL)
        bridge.feed(
            (
                ev(EventKind.DIVERTED, 1.0, 1, text="uninspected"),
                ev(EventKind.DIVERTED, 2.0, 2, text="missed"),
                ev(EventKind.DIVERTED, 3.0, 3, text="uninspected, missed"),
            )
        )
        assert w.flush(10.0)
    assert bridge.diverted_by_reason == {"uninspected": 2, "missed": 2}
