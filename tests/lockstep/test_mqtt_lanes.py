"""MQTT with a real broker (Debian's mosquitto on a free loopback port): two lockstep
lanes publish into one broker through their store-and-forward queues; the broker is
restarted in the middle of the first lane's 60-object run; a second start of the
other lane that lost its queue's ledger sends every object again. The plant's
subscriber stores each object once, and its aggregate equals the records of both
lanes; every per-object message has the documented fields."""

from __future__ import annotations

import dataclasses
import json
import sqlite3
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt

from controller.configuration.cell import load_cell
from controller.configuration.recipe import DivertWhen, SortingSettings, load_recipe
from controller.ops.mqtt import MqttPublisher, MqttSettings, Outbox, reconcile
from controller.ops.plant import BrokerSettings, PlantStore, Subscriber
from harness.simulate import LockstepRun
from tests.mqtt_broker import Mosquitto, need_mosquitto
from tests.unit.test_ops_mqtt import doc_fields

ROOT = Path(__file__).resolve().parents[2]
PREFIX = "plant/line1"
ALL: list[MqttPublisher] = []


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}: {[p.stats() for p in ALL]}")
        time.sleep(0.05)


class Collector:
    """A plain MQTT client that keeps every object message (persistent session)."""

    def __init__(self, port: int) -> None:
        self.messages: list[dict[str, Any]] = []
        self.client = mqtt.Client(
            mqtt.CallbackAPIVersion.VERSION2, client_id="test-collector", clean_session=False
        )
        self.client.on_connect = lambda c, u, f, r, p: c.subscribe(f"{PREFIX}/+/object", 1)
        self.client.on_message = lambda c, u, m: self.messages.append(json.loads(m.payload))
        self.client.reconnect_delay_set(1, 2)
        self.client.connect_async("127.0.0.1", port)
        self.client.loop_start()

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def lane(
    tmp: Path, name: str, port: int, objects: int, seed: int, lot: str
) -> tuple[LockstepRun, MqttPublisher]:
    cell = load_cell(ROOT / "config" / "cell-one-gantry.yaml")
    recipe = load_recipe(ROOT / "config" / "recipes" / "potato.yaml")
    # Send uninspected and missed objects off the line: the lanes have diverted ones.
    recipe = dataclasses.replace(
        recipe, sorting=SortingSettings((DivertWhen.UNINSPECTED, DivertWhen.MISSED))
    )
    settings = MqttSettings("127.0.0.1", port, f"cell-{name}", name, PREFIX)
    outbox = Outbox(tmp / name / "mqtt-outbox.sqlite")
    holder: list[LockstepRun] = []

    def run_id() -> int:
        w = holder[0].writer
        assert w is not None
        return w.run_id

    pub = MqttPublisher(settings, outbox, run_id)
    ALL.append(pub)
    run = LockstepRun(
        cell, recipe, objects, seed, tmp / name, vision="oracle", on_commit=pub.on_commit
    )
    holder.append(run)
    assert run.bridge is not None
    run.bridge.set_context("lot", lot)
    run.bridge.set_context("shift", "B")
    return run, pub


def records(db: Path) -> tuple[dict[int, tuple[Any, ...]], dict[tuple[int, int], tuple[Any, ...]]]:
    con = sqlite3.connect(db)
    try:
        objs = {
            int(r[0]): tuple(r[1:])
            for r in con.execute(
                "SELECT object_id, status, lot, shift, defects_seen, defects_treated,"
                " defects_missed, instr(flags, 'diverted') > 0 FROM objects"
            )
        }
        defs = {
            (int(r[0]), int(r[1])): tuple(r[2:])
            for r in con.execute(
                "SELECT object_id, defect_id, class, outcome, reason, radius_mm, area_mm2,"
                " confidence FROM defects"
            )
        }
    finally:
        con.close()
    return objs, defs


def plant_rows(
    db: Path, lane_name: str
) -> tuple[dict[int, tuple[Any, ...]], dict[tuple[int, int], tuple[Any, ...]]]:
    con = sqlite3.connect(db)
    try:
        objs = {
            int(r[0]): tuple(r[1:])
            for r in con.execute(
                "SELECT object_id, result, lot, shift, defects_seen, defects_treated,"
                " defects_missed, diverted FROM objects WHERE lane = ?",
                (lane_name,),
            )
        }
        defs = {
            (int(r[0]), int(r[1])): tuple(r[2:])
            for r in con.execute(
                "SELECT object_id, defect_id, class, outcome, reason, radius_mm, area_mm2,"
                " confidence FROM defects WHERE lane = ?",
                (lane_name,),
            )
        }
    finally:
        con.close()
    return objs, defs


def plant_objects(db: Path) -> int:
    con = sqlite3.connect(db, timeout=5.0)
    try:
        (n,) = con.execute("SELECT count(*) FROM objects").fetchone()
    finally:
        con.close()
    return int(n)


def test_two_lanes_through_a_restarted_broker_aggregate_to_their_records(tmp_path: Path) -> None:
    need_mosquitto()
    broker = Mosquitto(tmp_path / "broker").start()
    store = PlantStore(tmp_path / "plant.sqlite")
    stop = threading.Event()
    sub = Subscriber(BrokerSettings("127.0.0.1", broker.port, PREFIX), store)
    sub_thread = threading.Thread(target=sub.run, args=(stop,), daemon=True)
    collector: Collector | None = None
    pubs: list[MqttPublisher] = []
    try:
        sub_thread.start()
        assert sub.connected.wait(10.0), "the plant's subscriber did not connect"
        collector = Collector(broker.port)
        run_a, pub_a = lane(tmp_path, "lane-a", broker.port, 60, 11, "LA-17")
        pubs.append(pub_a)
        pub_a.start()
        wait_for(lambda: pub_a.stats().connected, 10.0, "lane a to connect")

        restart: dict[str, int] = {}

        def restart_the_broker() -> None:
            # A third of the way through lane a's run: the broker goes away for 1.5 s.
            wait_for(lambda: pub_a.stats().published >= 20, 120.0, "20 messages of lane a")
            restart["published_before"] = pub_a.stats().published
            broker.stop()
            t_down = time.monotonic()
            while time.monotonic() - t_down < 1.5:  # the queue grows on disk meanwhile
                restart["queued_max"] = max(restart.get("queued_max", 0), pub_a.stats().queued)
                time.sleep(0.05)
            broker.start()
            restart["triggered_during"] = len(run_a.events)
            restarted.set()

        restarted = threading.Event()

        def hold_half_way(frac: float) -> None:
            # Lane a does not finish before the broker is back, however fast it runs.
            if frac >= 0.5 and not restarted.is_set():
                restarted.wait(120.0)

        run_a.progress = hold_half_way
        restarter = threading.Thread(target=restart_the_broker, daemon=True)
        restarter.start()
        run_a.run()
        restarter.join(60.0)
        assert restart, "the broker was not restarted"
        # ... while lane a was still producing: events came after the restart.
        assert len(run_a.events) > restart["triggered_during"]

        run_b, pub_b = lane(tmp_path, "lane-b", broker.port, 20, 12, "LB-3")
        pubs.append(pub_b)
        pub_b.start()
        run_b.run()

        for p in pubs:
            wait_for(
                lambda p=p: p.stats().queued == 0, 60.0, f"the queue of {p.settings.lane} to empty"
            )  # type: ignore[misc]
        stats_a = pub_a.stats()
        assert stats_a.connects >= 2, stats_a  # it did lose the broker, and came back
        assert stats_a.dropped == 0
        assert restart["queued_max"] > 0  # messages waited on disk during the outage
        print(
            f"lane a: {restart['published_before']} acknowledged before the restart,"
            f" up to {restart['queued_max']} queued during it, {stats_a.published} in all"
        )

        rec_a = records(tmp_path / "lane-a" / "production.sqlite")
        rec_b = records(tmp_path / "lane-b" / "production.sqlite")
        assert len(rec_a[0]) == 60 and len(rec_b[0]) == 20
        wait_for(lambda: plant_objects(tmp_path / "plant.sqlite") == 80, 30.0, "all objects")

        # Lane b starts again with a queue that lost its ledger: every object of its
        # run goes out a second time. The plant must not count them twice.
        pub_b.stop(flush_s=0.0)
        run_b_id = run_b.writer.run_id if run_b.writer else 0
        settings_b = pub_b.settings
        again = Outbox(tmp_path / "lane-b" / "second-outbox.sqlite")
        assert (
            reconcile(tmp_path / "lane-b" / "production.sqlite", run_b_id, settings_b, again) == 20
        )
        pub_b2 = MqttPublisher(settings_b, again, lambda: run_b_id)
        pubs.append(pub_b2)
        pub_b2.start()
        wait_for(lambda: pub_b2.stats().published >= 20, 30.0, "lane b's second sending")
        wait_for(lambda: store.duplicates >= 20, 30.0, "the duplicates to arrive")
        stop.set()
        sub_thread.join(10.0)

        # The aggregate equals the records of both lanes, object by object.
        for name, rec in (("lane-a", rec_a), ("lane-b", rec_b)):
            objs, defs = plant_rows(tmp_path / "plant.sqlite", name)
            assert objs == rec[0], name
            assert defs == rec[1], name
        report = store.report()
        for name, rec in (("lane-a", rec_a), ("lane-b", rec_b)):
            lane_rep = report["lanes"][name]
            assert lane_rep["objects"] == len(rec[0])
            assert lane_rep["removed"] == sum(1 for d in rec[1].values() if d[1] == "treated")
            assert lane_rep["diverted"] == sum(1 for o in rec[0].values() if o[6])
            classes: dict[str, int] = {}
            for d in rec[1].values():
                classes[d[0]] = classes.get(d[0], 0) + 1
            assert {c: v["defects"] for c, v in lane_rep["defect_classes"].items()} == classes
            assert lane_rep["availability"] is not None and lane_rep["execute_s"] > 0
        assert report["total"]["objects"] == 80
        assert report["lanes"]["lane-b"]["duplicates"] >= 20
        assert any(o[6] for o in rec_a[0].values()) or any(o[6] for o in rec_b[0].values())

        # Every per-object message has the documented fields, with the lane's lot.
        assert collector is not None
        wanted = sorted(f for f in doc_fields("`object`") if "." not in f)
        wanted_defect = sorted(
            f.split(".", 1)[1] for f in doc_fields("`object`") if f.startswith("defects[].")
        )
        got_a = [m for m in collector.messages if m["lane"] == "lane-a"]
        assert {m["object_id"] for m in got_a} == set(rec_a[0])
        for m in collector.messages:
            assert sorted(m) == wanted
            assert m["lot"] == ("LA-17" if m["lane"] == "lane-a" else "LB-3")
            for d in m["defects"]:
                assert sorted(d) == wanted_defect
                assert d["source"] == "oracle" and d["confidence"] is not None
    finally:
        for p in pubs:
            p.stop(flush_s=0.0)
        if collector is not None:
            collector.close()
        stop.set()
        sub_thread.join(10.0)
        store.close()
        broker.stop()


def test_a_message_sent_as_the_connection_drops_is_sent_after_the_reconnection(
    tmp_path: Path,
) -> None:
    """paho keeps a message published while it is disconnected and sends it after the
    reconnection; the publisher must see its PUBACK then and delete it from the queue."""
    need_mosquitto()
    broker = Mosquitto(tmp_path / "broker").start()
    settings = MqttSettings("127.0.0.1", broker.port, "cell-x", "x", PREFIX)
    pub = MqttPublisher(settings, Outbox(tmp_path / "o.sqlite"), lambda: 1)
    try:
        pub.start()
        wait_for(lambda: pub.stats().connected, 10.0, "the connection")
        broker.stop()
        wait_for(lambda: not pub.stats().connected, 10.0, "the disconnection")
        pub.outbox.put([(settings.topic("object"), b'{"n": 1}', (1, 1))])
        pub._pump()  # as if the pump had seen the connection up an instant before
        assert pub.stats().in_flight == 1 and pub.stats().queued == 1
        broker.start()
        wait_for(lambda: pub.stats().queued == 0, 20.0, "the PUBACK after the reconnection")
        assert pub.stats().published == 1 and pub.stats().in_flight == 0
    finally:
        pub.stop(flush_s=0.0)
        broker.stop()
