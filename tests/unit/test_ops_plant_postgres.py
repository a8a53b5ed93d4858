"""The plant database on a real PostgreSQL server (Debian's, private to these tests:
tests/postgres_server.py) fed by the plant's subscriber from a real mosquitto: the
same line report as SQLite for the same messages, each key stored once, a wrong
password refused with a line that names the database and never the password, and a
server stopped with nothing left behind."""

from __future__ import annotations

import argparse
import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import paho.mqtt.client as mqtt
import psycopg
import pytest

from controller.ops import plant
from controller.ops.plant import BrokerSettings, PlantError, PlantStore, Subscriber, format_report
from tests.mqtt_broker import Mosquitto, need_mosquitto
from tests.postgres_server import Postgres, need_postgres
from tests.unit.test_ops_mqtt import _object_msg, _state_msg


@pytest.fixture(scope="session")
def postgres() -> Iterator[Postgres]:
    server = Postgres(need_postgres()).start()
    try:
        yield server
    finally:
        server.stop()


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def line_messages() -> list[tuple[str, bytes]]:
    """Two lanes' messages: state changes, objects (diverted for each reason, one for
    both), a counters message; then QoS 1 redeliveries of some of them."""
    msgs: list[tuple[str, bytes]] = []
    for lane in ("lane-b", "Lane-A"):  # not in sorted order, and a capital
        msgs.append((f"cells/{lane}/state", _state_msg(lane, 1000.0, "Starting")))
        msgs.append((f"cells/{lane}/state", _state_msg(lane, 1001.0, "Execute")))
        for oid in range(1, 9):
            over: dict[str, object] = {}
            if oid == 3:
                over = {"diverted": True, "result": "uninspected", "defects": [],
                        "divert_reasons": ["uninspected"]}  # fmt: skip
            elif oid == 5:
                over = {"diverted": True, "defects_missed": 1, "divert_reasons": ["missed"]}
            elif oid == 7 and lane == "lane-b":
                over = {"diverted": True, "defects_missed": 1,
                        "divert_reasons": ["uninspected", "missed"]}  # fmt: skip
            msgs.append((f"cells/{lane}/object", _object_msg(lane, oid, **over)))
        msgs.append((f"cells/{lane}/state", _state_msg(lane, 1012.0, "Held")))
        counters = {"lane": lane, "run": 1, "time_s": 1015.0, "state": "HELD"}
        msgs.append((f"cells/{lane}/counters", json.dumps(counters).encode()))
    again = [m for m in msgs if m[0].endswith("/object")][::3]
    again += [m for m in msgs if m[0].endswith("/state")][:2]
    return msgs + again


def publish(port: int, messages: list[tuple[str, bytes]]) -> None:
    client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id="test-cells")
    client.connect("127.0.0.1", port)
    client.loop_start()
    try:
        for topic, payload in messages:
            client.publish(topic, payload, qos=1).wait_for_publish(10.0)
    finally:
        client.disconnect()
        client.loop_stop()


def test_the_subscriber_into_postgresql_gives_the_line_report_of_sqlite(
    tmp_path: Path, postgres: Postgres
) -> None:
    need_mosquitto()
    messages = line_messages()
    url = postgres.create_database("plant_report")
    stores = {"sqlite": PlantStore(tmp_path / "plant.sqlite"), "postgresql": PlantStore(url)}
    stop = threading.Event()
    with Mosquitto(tmp_path / "broker") as broker:
        subs = [
            Subscriber(BrokerSettings("127.0.0.1", broker.port, client_id=f"plant-{k}"), s)
            for k, s in stores.items()
        ]
        threads = [threading.Thread(target=s.run, args=(stop,), daemon=True) for s in subs]
        try:
            for t in threads:
                t.start()
            for s in subs:
                assert s.connected.wait(10.0), "a subscriber did not connect"
            publish(broker.port, messages)
            for name, store in stores.items():
                wait_for(
                    lambda store=store: store.stored + store.duplicates >= len(messages),  # type: ignore[misc]
                    30.0,
                    f"{len(messages)} messages in {name}",
                )
        finally:
            stop.set()
            for t in threads:
                t.join(10.0)
    unique = len(set(messages))
    for store in stores.values():
        assert (store.stored, store.duplicates, store.refused) == (
            unique, len(messages) - unique, 0
        )  # fmt: skip
    reports = {k: s.report({"*": 60.0, "lane-b": 30.0}) for k, s in stores.items()}
    for store in stores.values():
        store.close()
    assert reports["postgresql"] == reports["sqlite"]
    text = format_report(reports["postgresql"])
    assert text == format_report(reports["sqlite"])
    assert text.splitlines()[0].split() == ["Lane-A", "lane-b", "total"]
    total = reports["postgresql"]["total"]
    assert (total["objects"], total["diverted"]) == (16, 5)
    assert total["diverted_by_reason"] == {"uninspected": 3, "missed": 3}
    assert reports["postgresql"]["lanes"]["lane-b"]["diverted_by_reason"] == {
        "uninspected": 2, "missed": 2
    }  # fmt: skip
    assert total["duplicates"] == len(messages) - unique
    # each key once in the PostgreSQL tables themselves
    with psycopg.connect(url) as conn:
        rows = conn.execute(
            "SELECT (SELECT count(*) FROM objects), (SELECT count(*) FROM defects),"
            " (SELECT count(*) FROM states), (SELECT count(*) FROM diverts)"
        ).fetchone()
    assert rows == (16, 14, 6, 6)


def test_a_lost_database_connection_stops_the_subscriber_and_loses_no_message(
    tmp_path: Path, postgres: Postgres
) -> None:
    need_mosquitto()
    url = postgres.create_database("plant_outage")
    msgs = [("cells/a/object", _object_msg("a", oid)) for oid in range(1, 21)]
    with Mosquitto(tmp_path / "broker") as broker:
        settings = BrokerSettings("127.0.0.1", broker.port, client_id="plant-outage")
        store = PlantStore(url)
        sub = Subscriber(settings, store)
        thread = threading.Thread(target=sub.run, args=(threading.Event(),), daemon=True)
        thread.start()
        assert sub.connected.wait(10.0)
        publish(broker.port, msgs[:10])
        wait_for(lambda: store.stored == 10, 30.0, "the first 10 objects")
        # The server ends the subscriber's connection (as a restart of the server does).
        with psycopg.connect(postgres.url(), autocommit=True) as admin:
            admin.execute(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity"
                " WHERE datname = %s AND pid <> pg_backend_pid()",
                ("plant_outage",),
            )
        publish(broker.port, msgs[10:])
        thread.join(30.0)
        assert not thread.is_alive(), "the subscriber went on without its database"
        assert "terminating connection" in sub.failed, sub.failed
        assert store.stored == 10
        store.close()
        # The next start: the broker sends again what was not acknowledged, and the rest.
        again = PlantStore(url)
        stop = threading.Event()
        sub2 = Subscriber(settings, again)
        thread = threading.Thread(target=sub2.run, args=(stop,), daemon=True)
        thread.start()
        try:
            wait_for(lambda: again.stored >= 10, 30.0, "the other 10 objects")
        finally:
            stop.set()
            thread.join(10.0)
    assert (again.stored, again.duplicates, sub2.failed) == (10, 0, "")
    assert again.report()["lanes"]["a"]["objects"] == 20
    again.close()


def test_a_wrong_password_is_refused_with_the_database_named(
    postgres: Postgres, capsys: pytest.CaptureFixture[str]
) -> None:
    url = postgres.create_database("plant_login")
    PlantStore(url).close()  # the right password opens it
    wrong = postgres.url("plant_login", password="not-the-Password-42")
    with pytest.raises(PlantError) as err:
        PlantStore(wrong)
    text = str(err.value)
    assert f"PostgreSQL database 'plant_login' on {postgres.socket_dir}:5432" in text
    assert 'password authentication failed for user "plant"' in text
    assert "not-the-Password-42" not in text and postgres.password not in text
    parser = argparse.ArgumentParser()
    plant.configure(parser)
    assert plant.run(parser.parse_args(["--db", wrong, "--report-only"])) == 2
    out, errors = capsys.readouterr()
    assert out == "" and errors.count("\n") == 1
    assert errors.startswith("controller plant: PostgreSQL database 'plant_login'")
    assert "not-the-Password-42" not in errors
    missing = postgres.url("no_such_plant")
    with pytest.raises(PlantError, match='database "no_such_plant" does not exist'):
        PlantStore(missing)


def test_a_stopped_server_leaves_nothing_behind() -> None:
    server = Postgres(need_postgres()).start()
    try:
        assert server.running()
        socket = server.socket_dir / ".s.PGSQL.5432"
        assert socket.is_socket()
        PlantStore(server.url()).close()
    finally:
        server.stop()
    assert not server.running()
    assert not server.root.exists()  # data, socket and log went with it
