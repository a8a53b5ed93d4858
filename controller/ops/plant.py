"""``controller plant``: the plant's subscriber and its line report.

It subscribes to the messages every cell (a *lane* of the line) publishes to the
plant broker (:mod:`controller.ops.mqtt`; docs/operations.md, "MQTT"), stores them in a
plant database and prints the line report per lane and in total: objects, defects
per class, defects removed, objects diverted, and OEE.

Idempotent. QoS 1 delivers at least once: a cell that lost its connection before the
PUBACK, or restarted with messages on its queue, sends them again. Every row has its
key (an object: lane, run, object id; a defect: and its defect id; a state change:
lane, run, time and state), inserted with ``ON CONFLICT DO NOTHING``: a message that
comes twice is stored once and counted as a duplicate. The subscriber's session is
persistent (``clean_session`` false, a fixed client id) and each message is committed
before paho acknowledges it, so neither a restart of the subscriber nor one of the
broker (with its persistence on) loses a message.

The database is SQLite (``--db FILE``, the default ``plant.sqlite``) or PostgreSQL
(``--db postgresql://USER@HOST[:PORT]/DATABASE``, psycopg 3). Both take the same schema
text (:data:`PLANT_SCHEMA`: ``DOUBLE PRECISION``, ``ON CONFLICT``), the same statements
and the same report queries; what differs (the parameter marker, how a transaction
begins, SQLite's pragmas) is in :class:`_Sqlite` and :class:`_Postgres` alone. A
PostgreSQL server that cannot be reached, a wrong password or a database that does not
exist is one :class:`PlantError` line naming the user, host, port and database, never
the password.

Diverted objects per reason: an object message's ``divert_reasons`` (the codes of the
recipe's ``sorting.divert``, :data:`DIVERT_REASONS`, as the records' ``diverted`` event
holds them) is stored in ``diverts``, one row per object and reason; the report counts
the diverted objects of each reason (an object diverted for two reasons counts in
both, and once in ``diverted``).

OEE, per lane (the total adds the times and counts of the lanes up):

* availability = time in Execute / planned time; planned time is every state but
  Stopped and Idle (the cell was meant to produce: Held, Suspended, Aborted, Clearing
  and the transitional states count as lost time). A state lasts until the lane's
  next state change, the last one until the newest time the lane reported (an object
  that left, a state change or a counters message).
* performance = objects processed (left the cell: ``done`` or ``uninspected``) /
  (time in Execute x the nominal rate, ``--nominal-per-min``, 60 objects/min unless
  told). Above 1 means faster than nominal.
* quality = good / processed; good: inspected (``done``), no defect missed, not
  diverted.
* OEE = availability x performance x quality.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import signal
import sqlite3
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from controller.configuration.recipe import DivertWhen

log = logging.getLogger("controller.plant")

DEFAULT_NOMINAL_PER_MIN: Final = 60.0
NOT_PLANNED: Final = frozenset({"Stopped", "Idle"})
"""PackML states in which the line is not meant to produce."""
EXECUTE: Final = "Execute"
LEAVES: Final = ("object", "state", "counters")
DIVERT_REASONS: Final[tuple[str, ...]] = tuple(w.value for w in DivertWhen)
"""The stable codes of why an object was diverted (``sorting.divert``), in report order."""
POSTGRES_CONNECT_TIMEOUT_S: Final = 10
"""How long a PostgreSQL connection may take unless the URL says (``connect_timeout``)."""

PLANT_SCHEMA: Final = """
CREATE TABLE IF NOT EXISTS lanes (
    lane TEXT PRIMARY KEY,
    last_seen_s DOUBLE PRECISION,
    counters TEXT NOT NULL DEFAULT ''
);
CREATE TABLE IF NOT EXISTS objects (
    lane TEXT NOT NULL,
    run INTEGER NOT NULL,
    object_id INTEGER NOT NULL,
    recipe TEXT NOT NULL,
    result TEXT NOT NULL,
    reason TEXT NOT NULL,
    lot TEXT NOT NULL,
    shift TEXT NOT NULL,
    operator TEXT NOT NULL,
    triggered_at_s DOUBLE PRECISION NOT NULL,
    left_at_s DOUBLE PRECISION,
    length_mm DOUBLE PRECISION,
    flags TEXT NOT NULL,
    diverted INTEGER NOT NULL,
    defects_seen INTEGER NOT NULL,
    defects_treated INTEGER NOT NULL,
    defects_missed INTEGER NOT NULL,
    received_at_s DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (lane, run, object_id)
);
CREATE TABLE IF NOT EXISTS diverts (
    lane TEXT NOT NULL,
    run INTEGER NOT NULL,
    object_id INTEGER NOT NULL,
    reason TEXT NOT NULL,
    PRIMARY KEY (lane, run, object_id, reason)
);
CREATE TABLE IF NOT EXISTS defects (
    lane TEXT NOT NULL,
    run INTEGER NOT NULL,
    object_id INTEGER NOT NULL,
    defect_id INTEGER NOT NULL,
    class TEXT NOT NULL,
    treatment TEXT NOT NULL,
    outcome TEXT NOT NULL,
    reason TEXT NOT NULL,
    radius_mm DOUBLE PRECISION,
    area_mm2 DOUBLE PRECISION,
    confidence DOUBLE PRECISION,
    x_mm DOUBLE PRECISION NOT NULL,
    y_mm DOUBLE PRECISION NOT NULL,
    z_mm DOUBLE PRECISION NOT NULL,
    source TEXT NOT NULL,
    bundle TEXT NOT NULL,
    PRIMARY KEY (lane, run, object_id, defect_id)
);
CREATE TABLE IF NOT EXISTS states (
    lane TEXT NOT NULL,
    run INTEGER NOT NULL,
    time_s DOUBLE PRECISION NOT NULL,
    state TEXT NOT NULL,
    packml TEXT NOT NULL,
    previous TEXT NOT NULL,
    reason TEXT NOT NULL,
    PRIMARY KEY (lane, run, time_s, state)
);
CREATE TABLE IF NOT EXISTS receipts (
    lane TEXT NOT NULL,
    kind TEXT NOT NULL,
    stored INTEGER NOT NULL DEFAULT 0,
    duplicates INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (lane, kind)
);
"""


class PlantError(RuntimeError):
    """The plant database cannot be opened (or is a kind this program cannot write)."""


class MessageError(ValueError):
    """A message that is not what the cells publish (stored nowhere, counted)."""


def _lane_of(topic: str) -> tuple[str, str]:
    parts = topic.split("/")
    if len(parts) < 3:
        raise MessageError(f"topic {topic!r}: not PREFIX/LANE/LEAF")
    return parts[-2], parts[-1]


class _Sqlite:
    """SQLite: ``?`` markers, ``BEGIN IMMEDIATE``, WAL and ``synchronous=FULL``."""

    def __init__(self, path: Path) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            # Used by one thread at a time: paho's network thread while it
            # receives, the caller's for the report.
            self.conn = sqlite3.connect(
                str(path), timeout=10.0, isolation_level=None, check_same_thread=False
            )
            self.conn.execute("PRAGMA journal_mode=WAL")
            self.conn.execute("PRAGMA synchronous=FULL")
            self.conn.executescript(PLANT_SCHEMA)
        except (OSError, sqlite3.Error) as exc:
            raise PlantError(f"{path}: cannot open the plant database: {exc}") from None
        self.where = str(path)
        self.errors: tuple[type[Exception], ...] = (sqlite3.Error,)

    def execute(self, sql: str, params: Sequence[Any] = ()) -> Any:
        return self.conn.execute(sql, params)

    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            yield
        except BaseException:
            if self.conn.in_transaction:
                self.conn.execute("ROLLBACK")
            raise
        self.conn.execute("COMMIT")

    def close(self) -> None:
        self.conn.close()


class _Postgres:
    """PostgreSQL through psycopg 3: the statements' ``?`` become ``%s``; autocommit,
    and psycopg's ``transaction()`` (BEGIN ... COMMIT, ROLLBACK on an exception)."""

    def __init__(self, url: str) -> None:
        shown = _without_password(url)
        try:
            import psycopg
            from psycopg.conninfo import conninfo_to_dict, make_conninfo
        except ImportError as exc:  # a dependency of the package; not there: say so
            raise PlantError(f"{shown}: PostgreSQL needs psycopg ({exc})") from None
        try:
            params = conninfo_to_dict(url)
        except psycopg.Error as exc:
            # libpq may quote the whole URL in its message
            text = _one_line(exc).replace(url, shown)
            raise PlantError(f"{shown}: not a PostgreSQL URL: {text}") from None
        password = str(params.get("password") or "")
        user = params.get("user") or "(the login user)"
        host = params.get("host") or "(the default socket)"
        database = params.get("dbname") or user
        self.where = (
            f"PostgreSQL database {database!r} on {host}:{params.get('port') or 5432}"
            f" as user {user!r}"
        )
        if "connect_timeout" not in params:
            url = make_conninfo(url, connect_timeout=POSTGRES_CONNECT_TIMEOUT_S)
        self.errors: tuple[type[Exception], ...] = (psycopg.Error,)
        try:
            self.conn = psycopg.connect(url, autocommit=True)
        except psycopg.Error as exc:
            text = _one_line(exc).replace(password, "***") if password else _one_line(exc)
            raise PlantError(f"{self.where}: cannot connect: {text}") from None
        try:
            self.conn.execute(PLANT_SCHEMA)
        except psycopg.Error as exc:
            self.conn.close()
            raise PlantError(
                f"{self.where}: cannot create the plant tables: {_one_line(exc)}"
            ) from None

    def execute(self, sql: str, params: Sequence[Any] = ()) -> Any:
        return self.conn.execute(sql.replace("?", "%s"), params)

    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        with self.conn.transaction():
            yield

    def close(self) -> None:
        self.conn.close()


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _without_password(url: str) -> str:
    """``url`` with the password of its user part and of a ``password=`` parameter out."""
    head, sep, rest = url.partition("://")
    if sep:
        auth, at, tail = rest.rpartition("@")
        if at and "/" not in auth:
            rest = f"{auth.partition(':')[0]}@{tail}"
    text = f"{head}{sep}{rest}"
    parts = [
        "password=***" if p.startswith("password=") else p
        for p in text.replace("?", "&").split("&")
    ]
    if len(parts) == 1:
        return text
    return parts[0] + "?" + "&".join(parts[1:])


class PlantStore:
    """The plant database (SQLite, or PostgreSQL by URL). :meth:`take` stores one
    message, once."""

    def __init__(self, url: str | Path) -> None:
        text = str(url)
        if text.startswith(("postgresql:", "postgres:")):
            self._db: _Sqlite | _Postgres = _Postgres(text)
        else:
            self._db = _Sqlite(Path(text.removeprefix("sqlite:///")))
        self.where = self._db.where
        """The database for a person (a path, or PostgreSQL's database, host and user)."""
        self.errors = self._db.errors
        """What the database raises when it cannot store (disk full, connection lost)."""
        self.refused = 0
        self.stored = 0
        self.duplicates = 0

    def close(self) -> None:
        self._db.close()

    # -- storing ----------------------------------------------------------------------

    def take(self, topic: str, payload: bytes, now_s: float | None = None) -> str:
        """Store one message; ``stored``, ``duplicate`` or ``ignored`` (a leaf this
        program does not store). Raises :class:`MessageError` for a malformed one."""
        lane, leaf = _lane_of(topic)
        if leaf not in LEAVES:
            return "ignored"
        try:
            msg = json.loads(payload.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise MessageError(f"{topic}: not JSON: {exc}") from None
        if not isinstance(msg, dict):
            raise MessageError(f"{topic}: not a JSON object")
        if str(msg.get("lane", lane)) != lane:
            raise MessageError(f"{topic}: lane {msg.get('lane')!r} differs from the topic's")
        now = time.time() if now_s is None else now_s
        db = self._db
        try:
            with db.transaction():
                if leaf == "object":
                    new = self._object(lane, msg, now)
                    seen = float(msg.get("left_at_s") or msg["triggered_at_s"])
                elif leaf == "state":
                    new = self._state(lane, msg)
                    seen = float(msg["time_s"])
                else:
                    db.execute(
                        "INSERT INTO lanes (lane, last_seen_s, counters) VALUES (?, ?, ?)"
                        " ON CONFLICT (lane) DO UPDATE SET counters = excluded.counters",
                        (lane, float(msg.get("time_s") or 0.0), json.dumps(msg)),
                    )
                    new = True
                    seen = float(msg.get("time_s") or 0.0)
                db.execute(
                    "INSERT INTO lanes (lane, last_seen_s) VALUES (?, ?) ON CONFLICT (lane) DO"
                    " UPDATE SET last_seen_s = CASE WHEN excluded.last_seen_s >"
                    " coalesce(lanes.last_seen_s, 0) THEN excluded.last_seen_s"
                    " ELSE coalesce(lanes.last_seen_s, 0) END",
                    (lane, seen),
                )
                db.execute(
                    "INSERT INTO receipts (lane, kind, stored, duplicates) VALUES (?, ?, ?, ?)"
                    " ON CONFLICT (lane, kind) DO UPDATE SET stored = receipts.stored +"
                    " excluded.stored, duplicates = receipts.duplicates + excluded.duplicates",
                    (lane, leaf, 1 if new else 0, 0 if new else 1),
                )
        except (KeyError, TypeError, ValueError) as exc:
            raise MessageError(f"{topic}: missing or wrong field: {exc}") from None
        if new:
            self.stored += 1
        else:
            self.duplicates += 1
        return "stored" if new else "duplicate"

    def _object(self, lane: str, m: Mapping[str, Any], now: float) -> bool:
        run, oid = int(m["run"]), int(m["object_id"])
        reasons = m.get("divert_reasons") or []
        if not isinstance(reasons, list) or not all(isinstance(r, str) and r for r in reasons):
            raise TypeError("divert_reasons must be a list of reason codes")
        cur = self._db.execute(
            "INSERT INTO objects (lane, run, object_id, recipe, result, reason, lot, shift,"
            " operator, triggered_at_s, left_at_s, length_mm, flags, diverted, defects_seen,"
            " defects_treated, defects_missed, received_at_s)"
            " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)"
            " ON CONFLICT (lane, run, object_id) DO NOTHING",
            (
                lane,
                run,
                oid,
                str(m["recipe"]),
                str(m["result"]),
                str(m.get("reason") or ""),
                str(m.get("lot") or ""),
                str(m.get("shift") or ""),
                str(m.get("operator") or ""),
                float(m["triggered_at_s"]),
                _opt(m.get("left_at_s")),
                _opt(m.get("length_mm")),
                ",".join(str(f) for f in m.get("flags") or ()),
                1 if m.get("diverted") else 0,
                int(m.get("defects_seen") or 0),
                int(m.get("defects_treated") or 0),
                int(m.get("defects_missed") or 0),
                now,
            ),
        )
        if cur.rowcount != 1:
            return False
        if m.get("diverted"):
            for reason in dict.fromkeys(reasons):
                self._db.execute(
                    "INSERT INTO diverts (lane, run, object_id, reason) VALUES (?, ?, ?, ?)"
                    " ON CONFLICT (lane, run, object_id, reason) DO NOTHING",
                    (lane, run, oid, reason),
                )
        for d in m.get("defects") or ():
            self._db.execute(
                "INSERT INTO defects (lane, run, object_id, defect_id, class, treatment,"
                " outcome, reason, radius_mm, area_mm2, confidence, x_mm, y_mm, z_mm, source,"
                " bundle) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)"
                " ON CONFLICT (lane, run, object_id, defect_id) DO NOTHING",
                (
                    lane,
                    run,
                    oid,
                    int(d["defect_id"]),
                    str(d["class"]),
                    str(d["treatment"]),
                    str(d["outcome"]),
                    str(d.get("reason") or ""),
                    _opt(d.get("radius_mm")),
                    _opt(d.get("area_mm2")),
                    _opt(d.get("confidence")),
                    float(d["x_mm"]),
                    float(d["y_mm"]),
                    float(d["z_mm"]),
                    str(d.get("source") or ""),
                    str(d.get("bundle") or ""),
                ),
            )
        return True

    def _state(self, lane: str, m: Mapping[str, Any]) -> bool:
        cur = self._db.execute(
            "INSERT INTO states (lane, run, time_s, state, packml, previous, reason)"
            " VALUES (?, ?, ?, ?, ?, ?, ?) ON CONFLICT (lane, run, time_s, state) DO NOTHING",
            (
                lane,
                int(m["run"]),
                float(m["time_s"]),
                str(m["state"]),
                str(m.get("packml") or m["state"]),
                str(m.get("previous") or ""),
                str(m.get("reason") or ""),
            ),
        )
        return cur.rowcount == 1

    # -- the report --------------------------------------------------------------------

    def report(self, nominal_per_min: Mapping[str, float] | None = None) -> dict[str, Any]:
        """The line report: ``{"lanes": {LANE: figures}, "total": figures}`` (see the
        module doc for the OEE). ``nominal_per_min`` maps a lane (or ``"*"``, every
        lane) to its nominal objects per minute."""
        nominal = dict(nominal_per_min or {})
        default = nominal.get("*", DEFAULT_NOMINAL_PER_MIN)
        # sorted here: PostgreSQL's collation need not order text as SQLite does
        lanes = sorted(str(r[0]) for r in self._db.execute("SELECT lane FROM lanes"))
        out: dict[str, Any] = {}
        for lane in lanes:
            out[lane] = self._lane_figures(lane, nominal.get(lane, default))
        return {"lanes": out, "total": _total(list(out.values()))}

    def _lane_figures(self, lane: str, nominal_per_min: float) -> dict[str, Any]:
        c = self._db
        by_result = {
            str(r): int(n)
            for r, n in c.execute(
                "SELECT result, count(*) FROM objects WHERE lane = ? GROUP BY 1", (lane,)
            )
        }
        (good,) = c.execute(
            "SELECT count(*) FROM objects WHERE lane = ? AND result = 'done'"
            " AND defects_missed = 0 AND diverted = 0",
            (lane,),
        ).fetchone()
        (diverted,) = c.execute(
            "SELECT count(*) FROM objects WHERE lane = ? AND diverted = 1", (lane,)
        ).fetchone()
        by_reason = dict.fromkeys(DIVERT_REASONS, 0)
        for reason, n in sorted(
            c.execute("SELECT reason, count(*) FROM diverts WHERE lane = ? GROUP BY 1", (lane,))
        ):
            by_reason[str(reason)] = int(n)
        classes: dict[str, dict[str, int]] = {}
        for cls, outcome, n in c.execute(
            "SELECT class, outcome, count(*) FROM defects WHERE lane = ? GROUP BY 1, 2", (lane,)
        ):
            row = classes.setdefault(
                str(cls), {"defects": 0, "treated": 0, "missed": 0, "ignored": 0}
            )
            row["defects"] += int(n)
            row[str(outcome)] = row.get(str(outcome), 0) + int(n)
        removed = sum(v.get("treated", 0) for v in classes.values())
        (last_seen,) = c.execute("SELECT last_seen_s FROM lanes WHERE lane = ?", (lane,)).fetchone()
        states = c.execute(
            "SELECT time_s, packml FROM states WHERE lane = ? ORDER BY time_s, run", (lane,)
        ).fetchall()
        execute_s, planned_s = state_times(
            [(float(t), str(p)) for t, p in states], float(last_seen or 0.0)
        )
        processed = by_result.get("done", 0) + by_result.get("uninspected", 0)
        (dups,) = c.execute(
            "SELECT coalesce(sum(duplicates), 0) FROM receipts WHERE lane = ?", (lane,)
        ).fetchone()
        return {
            "objects": sum(by_result.values()),
            "by_result": by_result,
            "processed": processed,
            "good": int(good),
            "defects": sum(v["defects"] for v in classes.values()),
            "defect_classes": classes,
            "removed": removed,
            "diverted": int(diverted),
            "diverted_by_reason": by_reason,
            "execute_s": round(execute_s, 6),
            "planned_s": round(planned_s, 6),
            "nominal_per_min": nominal_per_min,
            "duplicates": int(dups),
            **oee(execute_s, planned_s, processed, int(good), nominal_per_min),
        }


def _opt(value: Any) -> float | None:
    return None if value is None else float(value)


def state_times(states: Sequence[tuple[float, str]], end_s: float) -> tuple[float, float]:
    """(seconds in Execute, planned seconds) from state changes ``(time, PackML state)``
    in time order; the last state lasts until ``end_s``."""
    execute = planned = 0.0
    for i, (t, packml) in enumerate(states):
        t_next = states[i + 1][0] if i + 1 < len(states) else max(end_s, t)
        d = max(0.0, t_next - t)
        if packml not in NOT_PLANNED:
            planned += d
        if packml == EXECUTE:
            execute += d
    return execute, planned


def oee(
    execute_s: float, planned_s: float, processed: int, good: int, nominal_per_min: float
) -> dict[str, float | None]:
    """Availability, performance, quality and their product (``None`` where the
    denominator is zero)."""
    availability = execute_s / planned_s if planned_s > 0 else None
    expected = execute_s * nominal_per_min / 60.0
    performance = processed / expected if expected > 0 else None
    quality = good / processed if processed > 0 else None
    parts = (availability, performance, quality)
    product = None
    if all(p is not None for p in parts):
        product = float(availability or 0.0) * float(performance or 0.0) * float(quality or 0.0)
    return {
        "availability": _r(availability),
        "performance": _r(performance),
        "quality": _r(quality),
        "oee": _r(product),
    }


def _r(v: float | None) -> float | None:
    return None if v is None else round(v, 4)


def _total(lanes: list[dict[str, Any]]) -> dict[str, Any]:
    classes: dict[str, dict[str, int]] = {}
    by_result: dict[str, int] = {}
    by_reason = dict.fromkeys(DIVERT_REASONS, 0)
    for f in lanes:
        for reason, n in f["diverted_by_reason"].items():
            by_reason[reason] = by_reason.get(reason, 0) + n
        for cls, row in f["defect_classes"].items():
            tot = classes.setdefault(cls, {})
            for k, v in row.items():
                tot[k] = tot.get(k, 0) + v
        for k, v in f["by_result"].items():
            by_result[k] = by_result.get(k, 0) + v
    s = {
        k: sum(f[k] for f in lanes)
        for k in ("objects", "processed", "good", "defects", "removed", "diverted", "duplicates")
    }
    execute_s = sum(f["execute_s"] for f in lanes)
    planned_s = sum(f["planned_s"] for f in lanes)
    expected = sum(f["execute_s"] * f["nominal_per_min"] / 60.0 for f in lanes)
    figures = oee(execute_s, planned_s, s["processed"], s["good"], 60.0)
    figures["performance"] = _r(s["processed"] / expected) if expected > 0 else None
    parts = (figures["availability"], figures["performance"], figures["quality"])
    figures["oee"] = (
        _r(float(parts[0] or 0) * float(parts[1] or 0) * float(parts[2] or 0))
        if all(p is not None for p in parts)
        else None
    )
    return {
        **s,
        "by_result": by_result,
        "defect_classes": classes,
        "diverted_by_reason": by_reason,
        "execute_s": round(execute_s, 3),
        "planned_s": round(planned_s, 3),
        **figures,
    }


def format_report(report: Mapping[str, Any]) -> str:
    """The line report as a text table: one column per lane and the total."""
    lanes = dict(report["lanes"])
    cols = [*lanes, "total"]
    figures = [*lanes.values(), report["total"]]
    classes = sorted({c for f in figures for c in f["defect_classes"]})
    reasons = list(DIVERT_REASONS) + sorted(
        {r for f in figures for r in f["diverted_by_reason"]} - set(DIVERT_REASONS)
    )

    def pct(v: Any) -> str:
        return "-" if v is None else f"{100.0 * float(v):.1f} %"

    rows: list[tuple[str, list[str]]] = [
        ("objects", [str(f["objects"]) for f in figures]),
        ("processed", [str(f["processed"]) for f in figures]),
        ("good", [str(f["good"]) for f in figures]),
        ("defects", [str(f["defects"]) for f in figures]),
    ]
    for cls in classes:
        rows.append(
            (f"  {cls}", [str(f["defect_classes"].get(cls, {}).get("defects", 0)) for f in figures])
        )
    rows += [
        ("removed (defects treated)", [str(f["removed"]) for f in figures]),
        ("diverted (objects)", [str(f["diverted"]) for f in figures]),
        *(
            (f"  {reason}", [str(f["diverted_by_reason"].get(reason, 0)) for f in figures])
            for reason in reasons
        ),
        ("time in Execute", [f"{f['execute_s']:.1f} s" for f in figures]),
        ("planned time", [f"{f['planned_s']:.1f} s" for f in figures]),
        ("availability", [pct(f["availability"]) for f in figures]),
        ("performance", [pct(f["performance"]) for f in figures]),
        ("quality", [pct(f["quality"]) for f in figures]),
        ("OEE", [pct(f["oee"]) for f in figures]),
        ("duplicates received", [str(f["duplicates"]) for f in figures]),
    ]
    width0 = max(len(r[0]) for r in rows)
    widths = [max(len(c), *(len(r[1][i]) for r in rows)) for i, c in enumerate(cols)]
    head = " " * width0 + "  " + "  ".join(c.rjust(w) for c, w in zip(cols, widths, strict=True))
    lines = [head]
    for name, vals in rows:
        cells = "  ".join(v.rjust(w) for v, w in zip(vals, widths, strict=True))
        lines.append(f"{name:<{width0}}  {cells}")
    return "\n".join(lines)


# -- the subscriber ----------------------------------------------------------------------


@dataclass(frozen=True)
class BrokerSettings:
    host: str
    port: int
    prefix: str = "cells"
    client_id: str = "plant-subscriber"
    username: str = ""
    password: str = ""
    tls: bool = False
    ca_file: str = ""


class Subscriber:
    """Subscribes to ``PREFIX/+/object|state|counters`` (QoS 1, persistent session) and
    stores every message in ``store`` before it is acknowledged.

    A message the database cannot store (its server went away, its disk is full) is
    not acknowledged: the subscriber stops receiving (``failed`` says why) and the
    broker keeps that message and the ones after it in the session for the next
    start."""

    def __init__(self, settings: BrokerSettings, store: PlantStore) -> None:
        import paho.mqtt.client as mqtt

        self.settings = settings
        self.store = store
        self.last_message = time.monotonic()
        self.connected = threading.Event()
        """Set once the broker has taken the subscription (cleared on a disconnect)."""
        self.stopping = False
        self.failed = ""
        """Why the database could not store a message (``""``: it stored them all)."""
        client = mqtt.Client(
            mqtt.CallbackAPIVersion.VERSION2,
            client_id=settings.client_id,
            clean_session=False,
            protocol=mqtt.MQTTv311,
        )
        if settings.username:
            client.username_pw_set(settings.username, settings.password or None)
        if settings.tls:
            client.tls_set(ca_certs=settings.ca_file or None)
        client.reconnect_delay_set(min_delay=1, max_delay=5)
        client.manual_ack_set(True)  # acknowledged once stored (or refused for good)
        client.on_connect = self._on_connect
        client.on_subscribe = self._on_subscribe
        client.on_message = self._on_message
        client.on_disconnect = self._on_disconnect
        self.client = client

    def _on_connect(self, client: Any, userdata: Any, flags: Any, reason: Any, props: Any) -> None:
        if getattr(reason, "is_failure", False):
            log.warning("plant: broker refused the connection: %s", reason)
            return
        client.subscribe([(f"{self.settings.prefix}/+/{leaf}", 1) for leaf in LEAVES])
        log.info("plant: connected to %s:%d", self.settings.host, self.settings.port)

    def _on_subscribe(self, client: Any, userdata: Any, mid: Any, reasons: Any, props: Any) -> None:
        # Receiving from here on: a message published before the broker took the
        # subscription would not reach this session.
        failed = [r for r in reasons if getattr(r, "is_failure", False)]
        if failed:
            log.warning("plant: broker refused the subscription: %s", failed[0])
            return
        self.connected.set()

    def _on_disconnect(
        self, client: Any, userdata: Any, flags: Any, reason: Any, props: Any
    ) -> None:
        self.connected.clear()
        if not self.stopping:
            log.warning("plant: disconnected (%s); reconnecting", reason)

    def _on_message(self, client: Any, userdata: Any, message: Any) -> None:
        self.last_message = time.monotonic()
        if self.failed:
            return  # not acknowledged: the broker sends it again next time
        try:
            self.store.take(message.topic, bytes(message.payload))
        except MessageError as exc:
            self.store.refused += 1
            log.warning("plant: message refused: %s", exc)
        except self.store.errors as exc:
            self.failed = _one_line(exc)
            log.error("plant: %s: cannot store a message: %s", self.store.where, self.failed)
            return
        client.ack(message.mid, message.qos)

    def run(
        self,
        stop: threading.Event,
        duration_s: float | None = None,
        idle_s: float | None = None,
    ) -> None:
        """Receive until ``stop`` is set, ``duration_s`` passed, or no message came for
        ``idle_s`` (after the first connection)."""
        self.client.connect_async(self.settings.host, self.settings.port, keepalive=30)
        self.client.loop_start()
        t0 = time.monotonic()
        self.last_message = t0
        try:
            while not stop.is_set() and not self.failed:
                now = time.monotonic()
                if duration_s is not None and now - t0 >= duration_s:
                    break
                if idle_s is not None and now - self.last_message >= idle_s:
                    break
                stop.wait(0.05)
        finally:
            self.stopping = True
            self.client.disconnect()
            self.client.loop_stop()


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit():
        return text, 1883
    return host.strip("[]"), int(port)


def _nominal(values: Sequence[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for v in values:
        lane, sep, rate = v.rpartition("=")
        try:
            r = float(rate)
        except ValueError:
            raise SystemExit(f"controller plant: --nominal-per-min {v!r}: not a number") from None
        if not r > 0:
            raise SystemExit(f"controller plant: --nominal-per-min {v!r}: must be > 0")
        out[lane if sep else "*"] = r
    return out


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--broker", default="127.0.0.1:1883", help="the plant broker HOST[:PORT] (1883)"
    )
    parser.add_argument("--prefix", default="cells", help="the cells' mqtt.topic_prefix")
    parser.add_argument(
        "--db",
        default="plant.sqlite",
        help="the plant database: a SQLite file, or postgresql://USER@HOST[:PORT]/DATABASE"
        " (a password in the URL, or in ~/.pgpass or PGPASSWORD)",
    )
    parser.add_argument(
        "--client-id",
        default="plant-subscriber",
        help="the subscriber's client id (its session on the broker is kept)",
    )
    parser.add_argument("--credentials", help="a file of one line USER:PASSWORD")
    parser.add_argument("--tls", action="store_true", help="TLS to the broker")
    parser.add_argument("--ca-file", default="", help="TLS: the CA certificates")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    parser.add_argument(
        "--until-idle", type=float, help="stop when no message came for this many seconds"
    )
    parser.add_argument(
        "--nominal-per-min",
        action="append",
        default=[],
        metavar="[LANE=]N",
        help=f"nominal objects per minute, of every lane or of LANE (default"
        f" {DEFAULT_NOMINAL_PER_MIN:g})",
    )
    parser.add_argument(
        "--report-only", action="store_true", help="print the report of --db, subscribe to nothing"
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    nominal = _nominal(args.nominal_per_min)
    try:
        store = PlantStore(args.db)
    except PlantError as exc:
        print(f"controller plant: {exc}", file=sys.stderr)
        return 2
    try:
        if not args.report_only:
            user, password = "", ""
            if args.credentials:
                from controller.ops.mqtt import MqttConfigError, read_credentials

                try:
                    user, password = read_credentials(args.credentials, "--credentials")
                except MqttConfigError as exc:
                    print(f"controller plant: {exc}", file=sys.stderr)
                    return 2
            host, port = _host_port(args.broker)
            settings = BrokerSettings(
                host, port, args.prefix, args.client_id, user, password, args.tls, args.ca_file
            )
            stop = threading.Event()

            def on_signal(signum: int, frame: object) -> None:
                stop.set()

            signal.signal(signal.SIGTERM, on_signal)
            signal.signal(signal.SIGINT, on_signal)
            sub = Subscriber(settings, store)
            sub.run(stop, args.duration, args.until_idle)
            log.info(
                "plant: %d message(s) stored, %d duplicate(s), %d refused",
                store.stored,
                store.duplicates,
                store.refused,
            )
            if sub.failed:
                print(
                    f"controller plant: {store.where}: cannot store: {sub.failed}; stopped"
                    " (the broker keeps what was not stored for the next start)",
                    file=sys.stderr,
                )
                return 1
        report = store.report(nominal)
    finally:
        store.close()
    if args.json:
        print(json.dumps(report, indent=2, sort_keys=True))
    else:
        print(format_report(report))
    return 0
