"""MQTT to a plant broker: per-object messages, state changes and counters, with a
store-and-forward queue on disk so that neither a broker outage nor a restart of the
daemon loses a message.

Where it runs. In the operations process, never the scan's: :class:`MqttPublisher`
is a thread of its own plus paho-mqtt's network thread. Messages are made from the
production records *after* they are committed (the records writer's ``on_commit``,
:meth:`MqttPublisher.on_commit`), so that what the plant receives is what the records
hold.

Topics (``PREFIX`` is ``mqtt.topic_prefix``, ``LANE`` is ``mqtt.lane`` or the cell's
name; every payload is one UTF-8 JSON object, ``"schema": 1``; docs/operations.md,
"MQTT")::

    PREFIX/LANE/object     QoS 1        one per object when it left the cell (or was
                                        closed as interrupted), with its defects
    PREFIX/LANE/state      QoS 1        one per state change (time, from, to, PackML)
    PREFIX/LANE/counters   QoS 1 retain the cell's counters, every mqtt.counters_period_s
    PREFIX/LANE/online     QoS 1 retain "1" while connected, "0" (the will) after

Delivery. Object and state messages go into the :class:`Outbox` (SQLite, WAL,
``synchronous=FULL``) in the records writer's thread; the publisher sends them in
order with QoS 1 and deletes each only when the broker's PUBACK for it has come. While
the broker is away they wait on disk (the oldest one's age is in the status); what
was sent but not acknowledged when the connection dropped is sent again after the
reconnection, and everything left at a restart is sent by the next start. A message
may therefore arrive twice (QoS 1 is *at least once*): every message carries its key
(``lane``, ``run``, ``object_id``; a state change's ``time_s``) and the plant's
subscriber (``controller plant``) stores each key once.

Counters are a snapshot, the newest one wins: they are published only while
connected, retained, and never queued.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import sqlite3
import ssl
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from paho.mqtt.enums import MQTTErrorCode

from controller.cell.statemachine import CellState, packml_state
from controller.configuration.cell import CellConfig
from controller.ops.records import (
    DefectRecord,
    EventRecord,
    ObjectRecord,
    ObjectStatus,
    Record,
)

log = logging.getLogger(__name__)

PAYLOAD_SCHEMA: Final = 1
"""The ``schema`` of every payload; a change that breaks a reader increments it."""
OUTBOX_NAME: Final = "mqtt-outbox.sqlite"
IN_FLIGHT_MAX: Final = 64
"""Messages sent and not yet acknowledged at most (paho's ``max_inflight_messages``)."""
PUMP_PERIOD_S: Final = 0.05


class MqttConfigError(ValueError):
    """A file the ``mqtt`` section names cannot be used; the text names the key."""


@dataclass(frozen=True)
class MqttSettings:
    """What the publisher needs, from the cell file's ``mqtt`` section."""

    host: str
    port: int
    client_id: str
    lane: str
    topic_prefix: str
    username: str = ""
    password: str = ""
    tls: bool = False
    ca_file: str = ""
    cert_file: str = ""
    key_file: str = ""
    keepalive_s: int = 30
    counters_period_s: float = 10.0
    outbox_max: int = 1_000_000

    def topic(self, leaf: str) -> str:
        return f"{self.topic_prefix}/{self.lane}/{leaf}"


def read_credentials(
    path: str | Path, key: str = "mqtt.credentials_file", shown: str = ""
) -> tuple[str, str]:
    """``USER:PASSWORD`` from the first line of ``path``; :class:`MqttConfigError`
    naming ``key`` (and ``shown``, the value as written) when it cannot be read or has
    no user."""
    what = f"{key} = {shown or path}"
    try:
        line = Path(path).read_text(encoding="utf-8").splitlines()[0].strip()
    except (OSError, UnicodeDecodeError, IndexError) as exc:
        reason = (
            exc.strerror if isinstance(exc, OSError) and exc.strerror else "empty or unreadable"
        )
        raise MqttConfigError(f"{what}: cannot read the credentials ({path}): {reason}") from None
    user, sep, password = line.partition(":")
    if not sep or not user:
        raise MqttConfigError(f"{what}: must hold one line USER:PASSWORD")
    return user, password


def settings_from_cell(cell: CellConfig) -> MqttSettings:
    """The publisher's settings; raises :class:`MqttConfigError` naming the key of a
    credentials or TLS file that cannot be read."""
    m = cell.mqtt
    lane = m.lane or cell.name
    user, password = ("", "")
    if m.credentials_file:
        user, password = read_credentials(
            cell.resolve(m.credentials_file), shown=m.credentials_file
        )
    files: dict[str, str] = {}
    for key in ("ca_file", "cert_file", "key_file"):
        value = getattr(m, key)
        if value:
            path = cell.resolve(value)
            if not path.is_file():
                raise MqttConfigError(f"mqtt.{key} = {value}: file not found")
            files[key] = str(path)
    return MqttSettings(
        host=m.host,
        port=m.port,
        client_id=m.client_id or f"cell-{lane}",
        lane=lane,
        topic_prefix=m.topic_prefix,
        username=user,
        password=password,
        tls=m.tls,
        ca_file=files.get("ca_file", ""),
        cert_file=files.get("cert_file", ""),
        key_file=files.get("key_file", ""),
        keepalive_s=m.keepalive_s,
        counters_period_s=m.counters_period_s,
        outbox_max=m.outbox_max,
    )


def outbox_path_of(cell: CellConfig, records_path: str | Path) -> Path:
    """``mqtt.outbox_path``, or ``mqtt-outbox.sqlite`` next to the records."""
    if cell.mqtt.outbox_path:
        return cell.resolve(cell.mqtt.outbox_path)
    return Path(records_path).parent / OUTBOX_NAME


# -- the messages ------------------------------------------------------------------------


def _clean(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def encode(payload: Mapping[str, Any]) -> bytes:
    """One payload as compact UTF-8 JSON (non-finite numbers become null)."""
    return json.dumps(
        {k: _clean(v) for k, v in payload.items()}, separators=(",", ":"), sort_keys=True
    ).encode("utf-8")


def defect_payload(d: Mapping[str, Any]) -> dict[str, Any]:
    """A defect of an object message, from a ``defects`` row (column names)."""
    return {
        "defect_id": int(d["defect_id"]),
        "class": str(d["class"]),
        "treatment": str(d["treatment"]),
        "outcome": str(d["outcome"]),
        "reason": str(d["reason"] or ""),
        "radius_mm": _clean(d.get("radius_mm")),
        "area_mm2": _clean(d.get("area_mm2")),
        "confidence": _clean(d.get("confidence")),
        "x_mm": float(d["x_mm"]),
        "y_mm": float(d["y_mm"]),
        "z_mm": float(d["z_mm"]),
        "source": str(d.get("source") or ""),
        "bundle": str(d.get("bundle") or ""),
    }


def object_payload(
    lane: str,
    run: int,
    o: Mapping[str, Any],
    defects: Sequence[Mapping[str, Any]],
    divert_reasons: Sequence[str] = (),
) -> dict[str, Any]:
    """The message of one object, from its ``objects`` row and ``defects`` rows, and
    why it was diverted (the codes of its ``diverted`` event, ``DivertWhen`` values)."""
    flags = [f for f in str(o.get("flags") or "").split(",") if f]
    diverted = "diverted" in flags
    return {
        "schema": PAYLOAD_SCHEMA,
        "lane": lane,
        "run": int(run),
        "object_id": int(o["object_id"]),
        "recipe": str(o["recipe"]),
        "lot": str(o.get("lot") or ""),
        "shift": str(o.get("shift") or ""),
        "operator": str(o.get("operator") or ""),
        "result": str(o["status"]),
        "reason": str(o.get("reason") or ""),
        "triggered_at_s": float(o["triggered_at_s"]),
        "left_at_s": _clean(o.get("left_at_s")),
        "length_mm": _clean(o.get("length_mm")),
        "flags": flags,
        "diverted": diverted,
        "divert_reasons": list(dict.fromkeys(divert_reasons)) if diverted else [],
        "defects_seen": int(o.get("defects_seen") or 0),
        "defects_treated": int(o.get("defects_treated") or 0),
        "defects_missed": int(o.get("defects_missed") or 0),
        "defects": [defect_payload(d) for d in sorted(defects, key=lambda d: d["defect_id"])],
    }


def _object_row(r: ObjectRecord) -> dict[str, Any]:
    return {
        "object_id": r.object_id,
        "recipe": r.recipe,
        "status": ObjectStatus(r.status).value,
        "reason": r.reason,
        "triggered_at_s": r.triggered_at_s,
        "left_at_s": r.left_at_s,
        "length_mm": r.length_mm,
        "flags": ",".join(r.flags),
        "defects_seen": r.defects_seen,
        "defects_treated": r.defects_treated,
        "defects_missed": r.defects_missed,
        "lot": r.lot,
        "shift": r.shift,
        "operator": r.operator,
    }


def _defect_row(r: DefectRecord) -> dict[str, Any]:
    return {
        "defect_id": r.defect_id,
        "class": r.defect_class,
        "treatment": str(r.treatment),
        "outcome": str(r.outcome),
        "reason": r.reason,
        "radius_mm": r.radius_mm,
        "area_mm2": r.area_mm2,
        "confidence": r.confidence,
        "x_mm": r.x_mm,
        "y_mm": r.y_mm,
        "z_mm": r.z_mm,
        "source": r.source,
        "bundle": r.bundle,
    }


def _codes(code: str) -> list[str]:
    """A ``diverted`` event's codes (``uninspected,missed``) as a list."""
    return [c.strip() for c in code.split(",") if c.strip()]


def state_payload(lane: str, run: int, ev: EventRecord) -> dict[str, Any] | None:
    """A ``transition`` event (``SOURCE -> TARGET: reason``) as a state message."""
    head, _, reason = ev.text.partition(": ")
    source, arrow, target = head.partition(" -> ")
    if not arrow:
        return None
    try:
        packml = packml_state(CellState(target.strip()))
    except ValueError:
        packml = target.strip()
    return {
        "schema": PAYLOAD_SCHEMA,
        "lane": lane,
        "run": int(run),
        "time_s": float(ev.time_s),
        "state": target.strip(),
        "packml": packml,
        "previous": source.strip(),
        "reason": reason,
    }


Message = tuple[str, bytes, tuple[int, int] | None]
"""(topic, payload, the (run, object id) an object message is about)."""


class MessageMaker:
    """Committed records -> messages: an object's message when its final row is
    committed (with the defect rows committed before it), a state message per
    ``transition`` event."""

    def __init__(self, settings: MqttSettings, run_id: Callable[[], int]) -> None:
        self.settings = settings
        self.run_id = run_id
        self._defects: dict[int, list[dict[str, Any]]] = {}
        self._diverted: dict[int, list[str]] = {}
        """Object id -> the codes of its ``diverted`` event (it comes before the
        object's final row)."""

    def messages(self, records: Sequence[Record]) -> list[Message]:
        s = self.settings
        run = self.run_id()
        out: list[Message] = []
        for r in records:
            if isinstance(r, DefectRecord):
                rows = self._defects.setdefault(r.object_id, [])
                rows[:] = [d for d in rows if d["defect_id"] != r.defect_id]
                rows.append(_defect_row(r))
            elif isinstance(r, ObjectRecord) and r.status is not ObjectStatus.IN_FLIGHT:
                defects = self._defects.pop(r.object_id, [])
                reasons = self._diverted.pop(r.object_id, [])
                payload = object_payload(s.lane, run, _object_row(r), defects, reasons)
                out.append((s.topic("object"), encode(payload), (run, r.object_id)))
            elif isinstance(r, EventRecord) and r.kind == "diverted" and r.object_id is not None:
                self._diverted.setdefault(r.object_id, []).extend(_codes(r.code))
            elif isinstance(r, EventRecord) and r.kind == "transition":
                sp = state_payload(s.lane, run, r)
                if sp is not None:
                    out.append((s.topic("state"), encode(sp), None))
        return out


# -- the store-and-forward queue ----------------------------------------------------------

_OUTBOX_SCHEMA = """
CREATE TABLE IF NOT EXISTS messages (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    topic TEXT NOT NULL,
    payload BLOB NOT NULL,
    queued_at_s REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS ledger (
    run_id INTEGER NOT NULL,
    object_id INTEGER NOT NULL,
    PRIMARY KEY (run_id, object_id)
);
"""


class OutboxError(RuntimeError):
    """The store-and-forward queue cannot be opened."""


@dataclass(frozen=True)
class OutboxStats:
    queued: int
    oldest_queued_s: float | None
    """Age of the oldest message waiting, seconds (``None``: none waits)."""
    dropped: int


class Outbox:
    """Messages waiting for the broker's PUBACK, on disk (SQLite, WAL, FULL).

    ``ledger`` remembers which objects' messages were queued (the runs of the last
    two daemon starts), so that a start can queue what a killed run committed to the
    records but not to the queue (:func:`reconcile`). Safe from any thread.
    """

    def __init__(self, path: str | Path, max_messages: int = 1_000_000) -> None:
        self.path = Path(path)
        self.max_messages = max_messages
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._conn = sqlite3.connect(
                str(self.path), timeout=5.0, isolation_level=None, check_same_thread=False
            )
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute("PRAGMA synchronous=FULL")
            self._conn.executescript(_OUTBOX_SCHEMA)
            (self._count,) = self._conn.execute("SELECT count(*) FROM messages").fetchone()
        except (OSError, sqlite3.Error) as exc:
            raise OutboxError(f"{path}: cannot open the MQTT queue: {exc}") from None
        self._lock = threading.Lock()
        self.dropped = 0

    def put(self, messages: Sequence[Message]) -> int:
        """Queue ``messages`` in one transaction; returns how many were queued (the rest,
        beyond ``max_messages``, are dropped and counted)."""
        if not messages:
            return 0
        now = time.time()
        with self._lock:
            room = max(0, self.max_messages - self._count)
            take = list(messages[:room])
            self.dropped += len(messages) - len(take)
            if len(take) < len(messages):
                log.error("mqtt: queue full (%d); %d message(s) dropped", self._count,
                          len(messages) - len(take))  # fmt: skip
            try:
                self._conn.execute("BEGIN IMMEDIATE")
                self._conn.executemany(
                    "INSERT INTO messages (topic, payload, queued_at_s) VALUES (?, ?, ?)",
                    [(t, p, now) for t, p, _ in take],
                )
                self._conn.executemany(
                    "INSERT OR IGNORE INTO ledger (run_id, object_id) VALUES (?, ?)",
                    [key for _, _, key in messages if key is not None],
                )
                self._conn.execute("COMMIT")
            except sqlite3.Error as exc:
                with contextlib.suppress(sqlite3.Error):
                    self._conn.execute("ROLLBACK")
                self.dropped += len(take)
                log.error("mqtt: cannot queue %d message(s): %s", len(take), exc)
                return 0
            self._count += len(take)
            return len(take)

    def after(self, seq: int, limit: int) -> list[tuple[int, str, bytes]]:
        """Up to ``limit`` messages after ``seq``, oldest first."""
        with self._lock:
            rows = self._conn.execute(
                "SELECT seq, topic, payload FROM messages WHERE seq > ? ORDER BY seq LIMIT ?",
                (seq, limit),
            ).fetchall()
        return [(int(a), str(b), bytes(c)) for a, b, c in rows]

    def delete(self, seqs: Sequence[int]) -> None:
        """Forget acknowledged messages."""
        if not seqs:
            return
        with self._lock:
            try:
                self._conn.execute("BEGIN IMMEDIATE")
                cur = self._conn.executemany(
                    "DELETE FROM messages WHERE seq = ?", [(s,) for s in seqs]
                )
                self._conn.execute("COMMIT")
                self._count = max(0, self._count - max(cur.rowcount, 0))
            except sqlite3.Error as exc:
                with contextlib.suppress(sqlite3.Error):
                    self._conn.execute("ROLLBACK")
                log.error("mqtt: cannot delete acknowledged messages: %s", exc)

    def queued_keys(self, run_id: int) -> set[int]:
        """Objects of ``run_id`` whose message was queued (now or before)."""
        with self._lock:
            rows = self._conn.execute(
                "SELECT object_id FROM ledger WHERE run_id = ?", (run_id,)
            ).fetchall()
        return {int(r[0]) for r in rows}

    def prune_ledger(self, keep_from_run: int) -> None:
        with self._lock, contextlib.suppress(sqlite3.Error):
            self._conn.execute("DELETE FROM ledger WHERE run_id < ?", (keep_from_run,))

    def stats(self) -> OutboxStats:
        with self._lock:
            row = self._conn.execute("SELECT count(*), min(queued_at_s) FROM messages").fetchone()
        count, oldest = int(row[0]), row[1]
        return OutboxStats(
            count, None if oldest is None else max(0.0, time.time() - float(oldest)), self.dropped
        )

    def close(self) -> None:
        with self._lock, contextlib.suppress(sqlite3.Error):
            self._conn.close()


def reconcile(records_path: str | Path, run_id: int, settings: MqttSettings, outbox: Outbox) -> int:
    """Queue the message of every object of ``run_id`` in the records that is no longer
    in flight and was never queued: those a run closed as ``interrupted`` in the
    records (at its end, or marked by the next start), and any whose row was committed
    by a run killed before it could queue the message. Returns how many."""
    done = outbox.queued_keys(run_id)
    try:
        conn = sqlite3.connect(f"file:{Path(records_path)}?mode=ro", uri=True, timeout=5.0)
    except sqlite3.Error as exc:
        log.error("mqtt: cannot read %s: %s", records_path, exc)
        return 0
    conn.row_factory = sqlite3.Row
    try:
        objects = conn.execute(
            "SELECT * FROM objects WHERE run_id = ? AND status != ? ORDER BY object_id",
            (run_id, ObjectStatus.IN_FLIGHT.value),
        ).fetchall()
        missing = [dict(o) for o in objects if int(o["object_id"]) not in done]
        messages: list[Message] = []
        for o in missing:
            defects = conn.execute(
                "SELECT * FROM defects WHERE run_id = ? AND object_id = ?",
                (run_id, o["object_id"]),
            ).fetchall()
            diverts = conn.execute(
                "SELECT code FROM events WHERE run_id = ? AND kind = 'diverted'"
                " AND object_id = ? ORDER BY id",
                (run_id, o["object_id"]),
            ).fetchall()
            reasons = [c for (code,) in diverts for c in _codes(str(code or ""))]
            payload = object_payload(settings.lane, run_id, o, [dict(d) for d in defects], reasons)
            messages.append(
                (settings.topic("object"), encode(payload), (run_id, int(o["object_id"])))
            )
    except sqlite3.Error as exc:
        log.error("mqtt: cannot read %s: %s", records_path, exc)
        return 0
    finally:
        conn.close()
    return outbox.put(messages)


# -- the publisher --------------------------------------------------------------------------


@dataclass(frozen=True)
class PublisherStats:
    connected: bool
    queued: int
    in_flight: int
    published: int
    """Messages the broker acknowledged (PUBACK) since the start."""
    oldest_queued_s: float | None
    dropped: int
    connects: int
    last_error: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "connected": self.connected,
            "queued": self.queued,
            "in_flight": self.in_flight,
            "published": self.published,
            "oldest_queued_s": (
                None if self.oldest_queued_s is None else round(self.oldest_queued_s, 1)
            ),
            "dropped": self.dropped,
            "connects": self.connects,
            "last_error": self.last_error,
        }


class MqttPublisher:
    """Sends the outbox to the broker (QoS 1) and the counters (retained).

    Args:
        settings: broker, topics, credentials, TLS.
        outbox: the store-and-forward queue.
        run_id: the records' run of this daemon (the messages' ``run``).
        counters: returns the counters payload (``None``: nothing to say yet); called
            from the publisher's thread every ``settings.counters_period_s``.
    """

    def __init__(
        self,
        settings: MqttSettings,
        outbox: Outbox,
        run_id: Callable[[], int],
        counters: Callable[[], Mapping[str, Any] | None] | None = None,
    ) -> None:
        import paho.mqtt.client as mqtt

        self.settings = settings
        self.outbox = outbox
        self.maker = MessageMaker(settings, run_id)
        self._counters = counters
        self._lock = threading.Lock()
        self._in_flight: list[tuple[int, Any]] = []
        """(outbox seq, paho's MQTTMessageInfo) of what was sent and not acknowledged."""
        self._last_seq = 0
        self._connected = False
        self._published = 0
        self._connects = 0
        self._last_error = ""
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        client = mqtt.Client(
            mqtt.CallbackAPIVersion.VERSION2,
            client_id=settings.client_id,
            clean_session=True,
            protocol=mqtt.MQTTv311,
        )
        client.max_inflight_messages_set(IN_FLIGHT_MAX)
        client.max_queued_messages_set(0)
        client.reconnect_delay_set(min_delay=1, max_delay=10)
        if settings.username:
            client.username_pw_set(settings.username, settings.password or None)
        if settings.tls:
            client.tls_set(
                ca_certs=settings.ca_file or None,
                certfile=settings.cert_file or None,
                keyfile=settings.key_file or None,
                cert_reqs=ssl.CERT_REQUIRED,
                tls_version=ssl.PROTOCOL_TLS_CLIENT,
            )
        client.will_set(settings.topic("online"), b"0", qos=1, retain=True)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_publish = self._on_publish
        self.client = client

    # -- from the records writer's thread ---------------------------------------------

    def on_commit(self, records: Sequence[Record]) -> None:
        """The records writer committed ``records``: queue their messages (on disk)."""
        messages = self.maker.messages(records)
        if messages and self.outbox.put(messages):
            self._wake.set()

    # -- life cycle ------------------------------------------------------------------

    def start(self) -> None:
        """Connect in the background (a broker away now is tried again, every 1-10 s)."""
        s = self.settings
        self.client.connect_async(s.host, s.port, keepalive=s.keepalive_s)
        self.client.loop_start()
        self._thread = threading.Thread(target=self._run, name="mqtt-publisher", daemon=True)
        self._thread.start()
        log.info("mqtt: publishing to %s:%d as %s under %s/%s", s.host, s.port, s.client_id,
                 s.topic_prefix, s.lane)  # fmt: skip

    def stop(self, flush_s: float = 1.0) -> None:
        """Wait up to ``flush_s`` for the queue to be acknowledged, then disconnect; what
        is left stays on disk for the next start."""
        deadline = time.monotonic() + flush_s
        while time.monotonic() < deadline:
            st = self.stats()
            if not st.connected or (st.queued == 0 and st.in_flight == 0):
                break
            self._wake.set()
            time.sleep(0.02)
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(2.0)
        connected = self._connected
        with contextlib.suppress(Exception):
            if connected:
                self.client.publish(self.settings.topic("online"), b"0", qos=1, retain=True)
            self.client.disconnect()
        if connected:
            self.client.loop_stop()
        # else paho's (daemon) thread may sit in its reconnection wait for up to a
        # second; a controlled stop does not wait for it: it ends after that wait.
        self._flush_acks()
        self.outbox.close()

    def stats(self) -> PublisherStats:
        o = self.outbox.stats()
        with self._lock:
            return PublisherStats(
                connected=self._connected,
                queued=o.queued,
                in_flight=len(self._in_flight),
                published=self._published,
                oldest_queued_s=o.oldest_queued_s,
                dropped=o.dropped,
                connects=self._connects,
                last_error=self._last_error,
            )

    # -- paho's callbacks (its network thread) --------------------------------------------

    def _on_connect(self, client: Any, userdata: Any, flags: Any, reason: Any, props: Any) -> None:
        if getattr(reason, "is_failure", False):
            with self._lock:
                self._last_error = f"connection refused: {reason}"
            log.warning("mqtt: %s:%d refused the connection: %s", self.settings.host,
                        self.settings.port, reason)  # fmt: skip
            return
        with self._lock:
            self._connected = True
            self._connects += 1
        client.publish(self.settings.topic("online"), b"1", qos=1, retain=True)
        log.info("mqtt: connected to %s:%d", self.settings.host, self.settings.port)
        self._wake.set()

    def _on_disconnect(
        self, client: Any, userdata: Any, flags: Any, reason: Any, props: Any
    ) -> None:
        with self._lock:
            was = self._connected
            self._connected = False
            if getattr(reason, "is_failure", False) or was:
                self._last_error = f"disconnected: {reason}"
        if was and not self._stop.is_set():
            log.warning("mqtt: disconnected from %s:%d (%s); messages wait on disk",
                        self.settings.host, self.settings.port, reason)  # fmt: skip

    def _on_publish(self, client: Any, userdata: Any, mid: int, reason: Any, props: Any) -> None:
        self._wake.set()  # the publisher's thread reads which messages were acknowledged

    # -- the publisher's thread ----------------------------------------------------------

    def _flush_acks(self) -> None:
        """Delete what the broker acknowledged (paho marks a QoS 1 message published
        when its PUBACK came)."""
        with self._lock:
            acked = [seq for seq, info in self._in_flight if _acknowledged(info)]
            if acked:
                done = set(acked)
                self._in_flight = [(q, i) for q, i in self._in_flight if q not in done]
                self._published += len(acked)
        self.outbox.delete(acked)

    def _run(self) -> None:
        next_counters = time.monotonic()
        while not self._stop.is_set():
            self._wake.wait(PUMP_PERIOD_S)
            self._wake.clear()
            try:
                self._flush_acks()
                if self._connected:
                    self._pump()
                    if self._counters is not None and time.monotonic() >= next_counters:
                        next_counters = time.monotonic() + self.settings.counters_period_s
                        payload = self._counters()
                        if payload is not None:
                            self.client.publish(
                                self.settings.topic("counters"), encode(payload), qos=0,
                                retain=True,
                            )  # fmt: skip
            except Exception as exc:  # never die silently: say why, go on
                log.exception("mqtt: publisher round failed")
                with self._lock:
                    self._last_error = f"publisher: {exc}"

    def _pump(self) -> None:
        """Send the next messages of the outbox, keeping at most IN_FLIGHT_MAX unacked.

        What paho sent and the broker did not acknowledge before a disconnection paho
        sends again after the reconnection; a message is read from the outbox once
        per process (``_last_seq``), so it is not sent twice by this side."""
        with self._lock:
            room = IN_FLIGHT_MAX - len(self._in_flight)
        if room <= 0:
            return
        for seq, topic, payload in self.outbox.after(self._last_seq, room):
            info = self.client.publish(topic, payload, qos=1)
            if info.rc not in (MQTT_ERR_SUCCESS, MQTT_ERR_NO_CONN):
                with self._lock:
                    self._last_error = f"publish: rc {info.rc}"
                return  # try again later, from the same seq
            # Sent, or (the connection just dropped) held by paho until the reconnection,
            # when it sends it without touching ``info.rc``: mark it queued, as paho's
            # is_published() raises for any other non-zero rc forever.
            if info.rc == MQTT_ERR_NO_CONN:
                info.rc = MQTT_ERR_SUCCESS
            with self._lock:
                self._in_flight.append((seq, info))
            self._last_seq = seq


MQTT_ERR_SUCCESS: Final = MQTTErrorCode.MQTT_ERR_SUCCESS
MQTT_ERR_NO_CONN: Final = MQTTErrorCode.MQTT_ERR_NO_CONN


def _acknowledged(info: Any) -> bool:
    try:
        return bool(info.is_published())
    except (ValueError, RuntimeError):
        return False
