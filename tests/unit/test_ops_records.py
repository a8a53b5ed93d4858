"""Production records: schema, upserts, interrupted runs, kill -9 durability, disk full."""

from __future__ import annotations

import os
import random
import re
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from controller.ops.records import (
    DefectOutcome,
    DefectRecord,
    EventRecord,
    ObjectReason,
    ObjectRecord,
    ObjectStatus,
    RecipeChangeRecord,
    RecordsError,
    RecordWriter,
    integrity_check,
)

ROOT = Path(__file__).resolve().parents[2]


def obj(i: int, status: ObjectStatus = ObjectStatus.IN_FLIGHT, **kw: object) -> ObjectRecord:
    return ObjectRecord(
        object_id=i,
        recipe="potato",
        status=status,
        triggered_at_mm=100.0 * i,
        latch_counts=10_000 * i,
        triggered_at_s=1_700_000_000.0 + i,
        **kw,  # type: ignore[arg-type]
    )


def rows(path: Path, sql: str) -> list[tuple[object, ...]]:
    conn = sqlite3.connect(str(path))
    try:
        return conn.execute(sql).fetchall()
    finally:
        conn.close()


def wait_until(cond: object, what: str, limit_s: float = 30.0) -> None:
    """Poll ``cond()`` (a safety limit only: the tests assert outcomes, not durations)."""
    end = time.monotonic() + limit_s
    while not cond():  # type: ignore[operator]
        if time.monotonic() > end:
            raise AssertionError(f"never happened: {what}")
        time.sleep(0.01)


def test_an_object_life_and_its_defects(tmp_path: Path) -> None:
    db = tmp_path / "records" / "production.sqlite"
    with RecordWriter(db, recipe="potato") as w:
        assert w.put(obj(1, length_mm=70.0))
        assert w.put(obj(2))
        assert w.put(
            DefectRecord(1, 0, "dark_spot", "water_jet", 10.0, 2.0, 30.0, DefectOutcome.TREATED)
        )
        assert w.put(
            DefectRecord(
                1, 1, "dent", "mill", 40.0, -5.0, 20.0, DefectOutcome.MISSED, "unreachable", 5.0
            )
        )
        assert w.put(
            obj(
                1,
                ObjectStatus.DONE,
                length_mm=70.0,
                flags=("diverted", "late"),
                defects_seen=2,
                defects_treated=1,
                defects_missed=1,
                left_at_s=1_700_000_009.5,
            )
        )
        assert w.put(RecipeChangeRecord(3.0, "potato", "apple", True, 3, "at object boundary"))
        assert w.put(RecipeChangeRecord(4.0, "apple", "broken", False, None, "x: must be > 0"))
        assert w.put(EventRecord(5.0, "fault", "axis_x: following error 2.5 mm"))
        assert w.flush(10.0)
        st = w.stats()
        assert (st.written, st.dropped, st.rejected, st.alarm) == (8, 0, 0, False)
    assert integrity_check(db) == "ok"
    assert rows(db, "PRAGMA journal_mode") == [("wal",)]
    assert rows(
        db,
        "SELECT object_id, recipe, status, length_mm, flags, defects_seen, defects_treated,"
        " defects_missed, left_at_s FROM objects ORDER BY object_id",
    ) == [
        (1, "potato", "done", 70.0, "diverted,late", 2, 1, 1, 1_700_000_009.5),
        # still on the belt when the writer closed: closed with a defined outcome
        (2, "potato", "interrupted", None, "", 0, 0, 0, None),
    ]
    assert rows(db, "SELECT reason FROM objects WHERE object_id = 2") == [("daemon_stopped",)]
    assert rows(db, "SELECT object_id, defect_id, class, outcome, reason FROM defects") == [
        (1, 0, "dark_spot", "treated", ""),
        (1, 1, "dent", "missed", "unreachable"),
    ]
    assert rows(
        db, "SELECT old_recipe, new_recipe, accepted, first_object_id FROM recipe_changes"
    ) == [
        ("potato", "apple", 1, 3),
        ("apple", "broken", 0, None),
    ]
    assert rows(db, "SELECT kind, text FROM events") == [
        ("fault", "axis_x: following error 2.5 mm")
    ]
    assert rows(db, "SELECT run_id, recipe, clean_stop, dropped FROM runs") == [(1, "potato", 1, 0)]


def test_next_run_marks_objects_in_flight_as_interrupted(tmp_path: Path) -> None:
    db = tmp_path / "p.sqlite"
    with RecordWriter(db) as first:
        first.put(obj(1))
        first.put(obj(2))
        first.put(obj(1, ObjectStatus.DONE))
    # what a killed run leaves: a row still in flight (its writer never closed)
    conn = sqlite3.connect(str(db))
    conn.execute(
        "INSERT INTO objects (run_id, object_id, recipe, status, triggered_at_mm,"
        " latch_counts, triggered_at_s) VALUES (1, 3, 'potato', 'in_flight', 0, 0, 0)"
    )
    conn.commit()
    conn.close()
    with RecordWriter(db) as second:
        assert second.run_id == 2
        second.put(obj(1))  # the same object id in the new run is another object
        assert second.flush(10.0)
        assert second.mark_interrupted() == 1
        assert rows(db, "SELECT run_id, object_id, status, reason FROM objects"
                    " ORDER BY run_id, object_id") == [
            (1, 1, "done", ""),
            (1, 2, "interrupted", "daemon_stopped"),  # closed by the first run's close
            (1, 3, "interrupted", "daemon_died"),  # marked by the next run
            (2, 1, "in_flight", ""),
        ]  # fmt: skip
    # a clean close leaves nothing in flight
    assert rows(db, "SELECT count(*) FROM objects WHERE status = 'in_flight'") == [(0,)]


def test_a_scan_death_closes_the_objects_with_its_own_reason(tmp_path: Path) -> None:
    db = tmp_path / "p.sqlite"
    w = RecordWriter(db)
    w.put(obj(1))
    assert w.close(5.0, ObjectReason.SCAN_DIED)
    assert rows(db, "SELECT status, reason, detail FROM objects") == [
        ("interrupted", "scan_died", "the scan process died while the object was in the cell")
    ]


def test_a_bad_record_is_rejected_without_holding_up_the_others(tmp_path: Path) -> None:
    db = tmp_path / "p.sqlite"
    with RecordWriter(db) as w:
        w.put(obj(1))
        w.put(obj(2, "exploded"))  # type: ignore[arg-type]
        w.put("not a record")  # type: ignore[arg-type]
        w.put(obj(3))
        assert w.flush(10.0)
        st = w.stats()
        assert (st.written, st.rejected) == (2, 2)
        assert "ObjectRecord" in st.last_error or "str" in st.last_error
    assert rows(db, "SELECT object_id FROM objects ORDER BY object_id") == [(1,), (3,)]


def test_put_after_close_is_a_counted_drop(tmp_path: Path) -> None:
    w = RecordWriter(tmp_path / "p.sqlite")
    assert w.close()
    assert not w.put(obj(1))
    assert w.stats().dropped == 1
    assert w.close()  # idempotent


def test_unusable_path_raises_records_error(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("")
    with pytest.raises(RecordsError, match="cannot open the records database"):
        RecordWriter(tmp_path / "file" / "p.sqlite")


def test_newer_schema_is_refused(tmp_path: Path) -> None:
    db = tmp_path / "p.sqlite"
    conn = sqlite3.connect(str(db))
    conn.execute("PRAGMA user_version = 99")
    conn.close()
    with pytest.raises(RecordsError, match="schema version 99, newer than this program's 3"):
        RecordWriter(db)


# -- a full disk --------------------------------------------------------------------


def fill_until_alarm(w: RecordWriter) -> tuple[set[int], int, int]:
    """Put objects with long reasons until the writer raises its alarm and the queue
    refuses records; returns the ids put() accepted, how many it refused, and how
    many of those it refused while the alarm was already up (on a slow machine the
    queue can also overflow before the disk fills)."""
    accepted: set[int] = set()
    refused = 0
    refused_in_alarm = 0
    i = 0
    end = time.monotonic() + 60.0
    while not (w.alarm and refused_in_alarm > 0):
        assert time.monotonic() < end, "the size limit never filled the database"
        i += 1
        alarm = w.alarm
        if w.put(obj(i, reason="x" * 2000)):
            accepted.add(i)
        else:
            refused += 1
            refused_in_alarm += alarm
        if i % 20 == 0:
            time.sleep(0.005)
    return accepted, refused, refused_in_alarm


def test_disk_full_raises_an_alarm_buffers_and_recovers(tmp_path: Path) -> None:
    db = tmp_path / "p.sqlite"
    w = RecordWriter(db, queue_size=50, batch_max=8, retry_s=0.05, max_page_count=40)
    accepted, refused, refused_in_alarm = fill_until_alarm(w)
    st = w.stats()
    assert st.alarm
    assert "full" in st.last_error
    assert st.dropped == refused
    assert st.queued + st.pending > 0  # buffered in memory, waiting
    events = w.take_events()
    assert [e.kind for e in events] == ["alarm"]
    assert "database or disk is full" in events[0].text
    assert not w.flush(0.2)  # cannot be committed while the disk is full

    w.set_size_limit(None)  # room again
    assert w.flush(30.0)
    st = w.stats()
    assert not st.alarm
    assert st.written == len(accepted)
    cleared = w.take_events()
    assert [e.kind for e in cleared] == ["alarm_cleared"]
    # Counted from the alarm on: at least those refused with the alarm up, at most all.
    counted = re.search(r"(\d+) record\(s\) dropped during the outage", cleared[0].text)
    assert counted is not None, cleared[0].text
    assert refused_in_alarm <= int(counted.group(1)) <= refused
    assert w.close()
    ids = {r[0] for r in rows(db, "SELECT object_id FROM objects")}
    assert ids == accepted
    assert rows(db, "SELECT kind FROM events") == [("alarm_cleared",)]
    assert rows(db, "SELECT dropped, clean_stop FROM runs") == [(refused, 1)]
    assert integrity_check(db) == "ok"


def test_close_while_the_disk_stays_full_gives_up_and_counts(tmp_path: Path) -> None:
    db = tmp_path / "p.sqlite"
    w = RecordWriter(db, queue_size=20, batch_max=4, retry_s=0.05, max_page_count=30)
    accepted, refused, _ = fill_until_alarm(w)
    before = w.stats()
    assert not w.close(30.0)
    st = w.stats()
    assert st.written + st.dropped == len(accepted) + refused
    assert st.dropped > before.dropped
    assert integrity_check(db) == "ok"


# -- kill -9 at random points -------------------------------------------------------

WRITER_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from controller.ops.records import (
        DefectOutcome, DefectRecord, EventRecord, ObjectRecord, ObjectStatus, RecordWriter,
    )

    path, batch_max = sys.argv[1], int(sys.argv[2])

    def emit(records):
        lines = []
        for r in records:
            if isinstance(r, ObjectRecord):
                lines.append(f"c object {r.object_id} {r.status}")
            elif isinstance(r, DefectRecord):
                lines.append(f"c defect {r.object_id} {r.defect_id}")
            else:
                lines.append(f"c event {r.text}")
        sys.stdout.write("\\n".join(lines) + "\\n")
        sys.stdout.flush()

    w = RecordWriter(path, batch_max=batch_max, queue_size=2000, on_commit=emit)
    n = w.mark_interrupted()
    print(f"run {w.run_id} {n}", flush=True)
    i = 0
    while True:
        i += 1
        w.put(ObjectRecord(i, "potato", ObjectStatus.IN_FLIGHT, 1.0 * i, 100 * i, time.time()))
        if i % 3 == 0:
            j = i - 2
            w.put(DefectRecord(j, 0, "dent", "mill", 1.0, 2.0, 3.0, DefectOutcome.TREATED))
            w.put(ObjectRecord(j, "potato", ObjectStatus.DONE, 1.0 * j, 100 * j, time.time(),
                               defects_seen=1, defects_treated=1, left_at_s=time.time()))
        if i % 50 == 0:
            w.put(EventRecord(time.time(), "stopped", f"e{i}"))
        while w.stats().queued > 1000:
            time.sleep(0.001)
    """
)


def test_kill_9_loses_no_committed_record(tmp_path: Path) -> None:
    db = tmp_path / "production.sqlite"
    script = tmp_path / "writer.py"
    script.write_text(WRITER_SCRIPT)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    rng = random.Random(7)
    runs = 12
    for _ in range(runs):
        kill_after = rng.choice([0, 1, 2, 5, 40, 300, 1000, 2500])
        proc = subprocess.Popen(
            [sys.executable, str(script), str(db), str(rng.choice([1, 7, 64, 256]))],
            env=env,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert proc.stdout is not None
        lines: list[str] = []
        if kill_after > 0:
            lines.append(proc.stdout.readline())
            assert lines[0].startswith("run "), lines
            while len(lines) <= kill_after:
                line = proc.stdout.readline()
                assert line, "the writer died by itself"
                lines.append(line)
        os.kill(proc.pid, signal.SIGKILL)
        rest, _ = proc.communicate()
        lines += rest.splitlines(keepends=True)
        assert proc.returncode == -signal.SIGKILL

        assert integrity_check(db) == "ok"
        committed = [ln.split() for ln in lines if ln.endswith("\n") and ln.startswith("c ")]
        headers = [ln.split() for ln in lines if ln.startswith("run ") and ln.endswith("\n")]
        if not headers:  # killed while starting: nothing was committed to check
            assert committed == []
            continue
        this_run = int(headers[0][1])
        objects = {
            (oid, status)
            for oid, status in rows(
                db, f"SELECT object_id, status FROM objects WHERE run_id = {this_run}"
            )
        }
        ids = {oid for oid, _ in objects}
        defects = {
            (o, d)
            for o, d in rows(
                db, f"SELECT object_id, defect_id FROM defects WHERE run_id = {this_run}"
            )
        }
        events = {t for (t,) in rows(db, f"SELECT text FROM events WHERE run_id = {this_run}")}
        for c in committed:
            if c[1] == "object":
                assert int(c[2]) in ids, c
                if c[3] == "done":
                    assert (int(c[2]), "done") in objects, c
            elif c[1] == "defect":
                assert (int(c[2]), int(c[3])) in defects, c
            else:
                assert c[2] in events, c

    # A last start marks every object a killed run left in the cell.
    with RecordWriter(db) as w:
        marked = w.mark_interrupted()
    left = rows(db, "SELECT count(*) FROM objects WHERE status = 'in_flight'")
    assert left == [(0,)]
    assert marked >= 0
    started = rows(db, "SELECT count(*) FROM runs")[0][0]
    assert rows(db, "SELECT count(*) FROM runs WHERE clean_stop = 0") == [(started - 1,)]
    assert integrity_check(db) == "ok"
